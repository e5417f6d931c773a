"""From detected loops to a corrected map: relative poses, the online pose graph, errors.

`SlamInput` is what a robot logs (frames, odometry, and where it has them depth,
intrinsics, ground truth). `correct_map(inputs, loops)` measures each loop's relative
pose from its images (PnP with depth; without depth, or where PnP finds too few inliers, a
loop says only "the same place": a position-only edge of `proximity_sigma`), runs the graph
online with iSAM2 (robust loop edges) and, for comparison, solves the same edges by plain least squares. With ground
truth it scores all three trajectories with evo (PROTOCOL.md's trajectory section).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from tqdm import tqdm

from lcd_jax import geometry
from lcd_jax.errors import require
from lcd_jax.slam import posegraph, relpose, trajectory

FREE_HEADING_SIGMA = 10.0   # radians: a position-only edge leaves the heading to the odometry


@dataclasses.dataclass(frozen=True)
class SlamInput:
  frames: np.ndarray                   # (N, H, W) uint8
  odometry: np.ndarray                 # (N, 3) planar odometry poses
  depth: np.ndarray | None = None      # (N, H, W) depth along the optical axis, 0 = none
  intrinsics: np.ndarray | None = None  # (N, 3, 3) or (3, 3) pinhole K
  ground_truth: np.ndarray | None = None  # (N, 3) planar poses
  timestamps: np.ndarray | None = None   # (N,) seconds (TUM output), default the frame index

  def __post_init__(self):
    n = len(self.frames)
    require(self.odometry.shape == (n, 3), f"odometry has shape {self.odometry.shape}; give one (x, y, heading) "
                                           f"per frame: ({n}, 3)")
    require(self.depth is None or self.depth.shape == self.frames.shape,
            f"depth has shape {self.depth.shape if self.depth is not None else None}, frames {self.frames.shape}")
    require(self.depth is None or self.intrinsics is not None, "depth needs intrinsics (K) to lift keypoints to 3D")
    require(self.ground_truth is None or self.ground_truth.shape == (n, 3),
            f"ground truth has shape {None if self.ground_truth is None else self.ground_truth.shape}; need ({n}, 3)")

  def K(self, i: int) -> np.ndarray:
    K = np.asarray(self.intrinsics, np.float64)
    return K if K.ndim == 2 else K[i]


@dataclasses.dataclass(frozen=True)
class SlamParams:
  graph: posegraph.GraphParams = posegraph.GraphParams()
  pnp: relpose.PnPParams = relpose.PnPParams()
  geometric: geometry.GeometricParams = geometry.GeometricParams()
  proximity_sigma: float = 1.0         # position-only edges: how far apart "the same place" can be
  loop_iterations: int = 3             # extra iSAM2 iterations after a loop edge (it moves many poses)
  unposed: str = "position"            # loops PnP cannot pose: position (a position-only edge; world 4's ATE
                                       # 6.66 -> 0.58, world 1's 0.136 -> 0.127) | none (dropped)

  def __post_init__(self):
    require(self.unposed in ("position", "none"), f"slam: unposed={self.unposed!r}; use position or none")


@dataclasses.dataclass(frozen=True)
class LoopRecord:
  i: int
  j: int
  score: float
  kind: str            # "pnp" (relative pose from the images), "position" (no depth or no PnP pose: a
                       # position-only edge), "none" (no pose, dropped: unposed = "none")
  inliers: int
  reason: str = ""
  injected: bool = False


@dataclasses.dataclass(frozen=True)
class SlamResult:
  odometry: np.ndarray         # (N, 3)
  optimised: np.ndarray        # (N, 3) online iSAM2 estimate with robust loop edges
  least_squares: np.ndarray    # (N, 3) the same edges, plain least squares (no robust loss)
  loops: list[LoopRecord]
  edges: list[posegraph.LoopEdge]
  accepted: np.ndarray         # (len(edges),) bool: loops the robust solution agrees with


def loop_edges(inputs: SlamInput, loops, params: SlamParams = SlamParams(), progress: bool = False):
  """(records, edges) of detected loops [(i, j, score), ...]: a relative pose for each that has one."""
  cache = geometry.FeatureCache(inputs.frames, params.geometric)
  records, edges = [], []
  position_sigma = np.array([params.proximity_sigma, params.proximity_sigma, FREE_HEADING_SIGMA])
  for i, j, score in tqdm(loops, desc="loop poses", unit="loop", disable=not progress, dynamic_ncols=True):
    i, j = int(i), int(j)
    if inputs.depth is None:
      edges.append(posegraph.LoopEdge(i, j, np.zeros(3), position_sigma))
      records.append(LoopRecord(i, j, float(score), "position", 0, "no depth: position-only edge"))
      continue
    r = relpose.relative_pose(cache[i], cache[j], inputs.depth[j], inputs.K(i), inputs.K(j), params.geometric,
                              params.pnp)
    if r.ok:
      edges.append(posegraph.LoopEdge(i, j, r.pose, r.sigma))
      records.append(LoopRecord(i, j, float(score), "pnp", r.inliers))
    elif params.unposed == "position":
      edges.append(posegraph.LoopEdge(i, j, np.zeros(3), position_sigma))
      records.append(LoopRecord(i, j, float(score), "position", r.inliers, f"no PnP pose ({r.reason}): position-only edge"))
    else:
      records.append(LoopRecord(i, j, float(score), "none", r.inliers, r.reason))
  return records, edges


def inject_false_loops(n: int, n_frames: int, exclude: int, seed: int = 0):
  """n wrong loop edges between random far-apart frames, each claiming a confident small motion
  (as a PnP fit to a look-alike facade would): a robustness test."""
  rng = np.random.default_rng(seed)
  require(n == 0 or n_frames > exclude + 1, f"inject false loops: {n_frames} frames leave no pair beyond exclude={exclude}")
  out = []
  for _ in range(n):
    i = int(rng.integers(exclude + 1, n_frames))
    j = int(rng.integers(0, i - exclude))
    pose = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.3, 0.3), rng.uniform(-0.1, 0.1)])
    out.append(posegraph.LoopEdge(i, j, pose, np.array([0.03, 0.03, 0.01])))
  return out


def run_online(odometry_Nx3, edges, params: SlamParams = SlamParams(), progress: bool = False) -> np.ndarray:
  """iSAM2 over the sequence: each frame's odometry, then the loops it closes, as a robot would."""
  graph = posegraph.OnlinePoseGraph(params.graph)
  by_frame: dict[int, list] = {}
  for e in edges:
    by_frame.setdefault(int(e.i), []).append(e)
  for k in tqdm(range(len(odometry_Nx3)), desc="pose graph", unit="frame", disable=not progress, dynamic_ncols=True):
    graph.add_frame(odometry_Nx3[k])
    for e in by_frame.get(k, []):
      graph.add_loop(e)
    graph.update(params.loop_iterations if k in by_frame else 0)
  return graph.estimate()


def correct_map(inputs: SlamInput, loops, params: SlamParams = SlamParams(), *, false_loops: float = 0.0,
                exclude: int = 50, seed: int = 0, progress: bool = False) -> SlamResult:
  """Loops [(i, j, score)] -> the corrected trajectory (and the plain least-squares one).

  `false_loops` F adds F x len(loops) wrong loop edges (`inject_false_loops`), to test robustness.
  """
  records, edges = loop_edges(inputs, loops, params, progress)
  fake = inject_false_loops(int(round(false_loops * len(loops))), len(inputs.frames), exclude, seed)
  records += [LoopRecord(e.i, e.j, float("nan"), "pnp", 0, "injected", True) for e in fake]
  edges = edges + fake
  odo = np.asarray(inputs.odometry, np.float64)
  optimised = run_online(odo, edges, params, progress)
  plain, _ = posegraph.optimise(odo, edges, dataclasses.replace(params.graph, robust="none"))
  return SlamResult(odo, optimised, plain, records, edges, posegraph.loop_inliers(optimised, edges))


def loop_truth(result: SlamResult, ground_truth_Nx3, radius: float) -> np.ndarray:
  """Per edge: True when its two frames are within `radius` of each other in the ground truth."""
  gt = np.asarray(ground_truth_Nx3, np.float64)
  return np.array([np.hypot(*(gt[e.i, :2] - gt[e.j, :2])) <= radius for e in result.edges], bool)


def metrics(result: SlamResult, ground_truth_Nx3, radius: float) -> dict:
  """PROTOCOL.md's trajectory keys (and the least-squares comparison)."""
  odo = trajectory.errors(result.odometry, ground_truth_Nx3)
  opt = trajectory.errors(result.optimised, ground_truth_Nx3)
  plain = trajectory.errors(result.least_squares, ground_truth_Nx3)
  true = loop_truth(result, ground_truth_Nx3, radius)
  return {"ate_rmse_odometry": odo["ate_rmse"], "ate_rmse_optimised": opt["ate_rmse"],
          "ate_rmse_least_squares": plain["ate_rmse"],
          "rpe_rmse_odometry": odo["rpe_rmse"], "rpe_rmse_optimised": opt["rpe_rmse"],
          "rpe_rmse_least_squares": plain["rpe_rmse"],
          "n_loops": len(result.edges), "n_false_loops": int((~true).sum()),
          "n_injected_loops": int(sum(r.injected for r in result.loops)),
          "n_detected_loops": int(sum(not r.injected for r in result.loops)),
          "n_loops_without_pose": int(sum(r.kind == "none" for r in result.loops)),
          "n_loops_accepted": int(result.accepted.sum()),
          "n_false_loops_accepted": int((result.accepted & ~true).sum())}
