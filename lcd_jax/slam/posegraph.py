"""The SLAM back end: a gtsam factor graph of odometry and loop edges over planar poses.

Odometry edges chain consecutive frames; loop edges join a frame to the earlier frame
it revisits, with the relative pose measured from the images (`relpose`). A false loop
is an edge that disagrees with everything else, so loop edges get a robust loss (Cauchy
by default): their weight falls once their residual passes a few sigmas and a handful
of wrong loops cannot bend the map. `OnlinePoseGraph` adds edges one frame at a time
with iSAM2; `optimise` solves a whole graph in one go (Levenberg-Marquardt, or GNC with
a truncated quadratic, which also names the loops it rejected).
"""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np

from lcd_jax import se2
from lcd_jax.errors import require

ROBUST_LOSSES = ("cauchy", "huber", "none")


@dataclasses.dataclass(frozen=True)
class LoopEdge:
  """Frame i revisits the earlier frame j; `pose` = se2.between(pose_j, pose_i), `sigma` its std."""
  i: int
  j: int
  pose: np.ndarray
  sigma: np.ndarray


@dataclasses.dataclass(frozen=True)
class GraphParams:
  odometry_sigma: tuple[float, float, float] = (0.05, 0.05, 0.003)  # per unit driven (x, y) and per frame (turn)
  odometry_floor: float = 1e-3     # sigma of a standing-still step
  robust: str = "cauchy"           # loss on loop edges: cauchy | huber | none (plain least squares)
  robust_k: float = 1.0            # the loss's scale, in sigmas of the edge's own noise model

  def __post_init__(self):
    require(self.robust in ROBUST_LOSSES, f"pose graph: robust={self.robust!r}; use one of {', '.join(ROBUST_LOSSES)}")


def _pose2(p) -> gtsam.Pose2:
  return gtsam.Pose2(float(p[0]), float(p[1]), float(p[2]))


def odometry_sigma(step_3, params: GraphParams) -> np.ndarray:
  """Noise of one odometry step: translation noise grows with the distance driven."""
  d = float(np.hypot(step_3[0], step_3[1]))
  s = np.asarray(params.odometry_sigma, np.float64)
  return np.maximum(np.array([s[0] * d, s[1] * d, s[2]]), params.odometry_floor)


def loop_noise(sigma_3, params: GraphParams):
  base = gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigma_3, np.float64))
  if params.robust == "none":
    return base
  loss = {"cauchy": gtsam.noiseModel.mEstimator.Cauchy, "huber": gtsam.noiseModel.mEstimator.Huber}[params.robust]
  return gtsam.noiseModel.Robust.Create(loss.Create(params.robust_k), base)


def odometry_factor(i: int, step_3, params: GraphParams) -> gtsam.BetweenFactorPose2:
  noise = gtsam.noiseModel.Diagonal.Sigmas(odometry_sigma(step_3, params))
  return gtsam.BetweenFactorPose2(i - 1, i, _pose2(step_3), noise)


def loop_factor(edge: LoopEdge, params: GraphParams) -> gtsam.BetweenFactorPose2:
  return gtsam.BetweenFactorPose2(int(edge.j), int(edge.i), _pose2(edge.pose), loop_noise(edge.sigma, params))


def prior_factor(pose_3) -> gtsam.PriorFactorPose2:
  """Pins the first pose (the map's origin is where the robot started)."""
  return gtsam.PriorFactorPose2(0, _pose2(pose_3), gtsam.noiseModel.Diagonal.Sigmas(np.full(3, 1e-6)))


def values_to_array(values: gtsam.Values, n: int) -> np.ndarray:
  return np.array([[p.x(), p.y(), p.theta()] for p in (values.atPose2(k) for k in range(n))], np.float64)


def build_graph(odometry_Nx3, loops: list[LoopEdge], params: GraphParams = GraphParams()):
  """(graph, initial values from the odometry) of a whole sequence."""
  odo = np.asarray(odometry_Nx3, np.float64)
  graph, initial = gtsam.NonlinearFactorGraph(), gtsam.Values()
  graph.add(prior_factor(odo[0]))
  steps = se2.between(odo[:-1], odo[1:])
  for k, p in enumerate(odo):
    initial.insert(k, _pose2(p))
    if k:
      graph.add(odometry_factor(k, steps[k - 1], params))
  for e in loops:
    graph.add(loop_factor(e, params))
  return graph, initial


def optimise(odometry_Nx3, loops: list[LoopEdge], params: GraphParams = GraphParams(),
             method: str = "lm") -> tuple[np.ndarray, np.ndarray]:
  """Batch solution -> (poses (N, 3), inlier mask over `loops`).

  method "lm": Levenberg-Marquardt with the params' loss on loop edges; a loop counts as an
  inlier when its whitened residual is within 3 sigmas. "gnc": graduated non-convexity with
  a truncated quadratic (odometry known to be right), whose weights name the inliers.
  """
  require(method in ("lm", "gnc"), f"pose graph: method={method!r}; use lm or gnc")
  odo = np.asarray(odometry_Nx3, np.float64)
  n = len(odo)
  if method == "gnc":
    graph, initial = build_graph(odo, loops, dataclasses.replace(params, robust="none"))
    gnc = gtsam.GncLMParams(gtsam.LevenbergMarquardtParams())
    gnc.setLossType(gtsam.GncLossType.TLS)
    gnc.setKnownInliers(list(range(n)))          # the prior and the odometry edges come first
    optimizer = gtsam.GncLMOptimizer(graph, initial, gnc)
    result = optimizer.optimize()
    weights = np.asarray(optimizer.getWeights(), np.float64)
    return values_to_array(result, n), weights[n:] > 0.5
  graph, initial = build_graph(odo, loops, params)
  result = gtsam.LevenbergMarquardtOptimizer(graph, initial, gtsam.LevenbergMarquardtParams()).optimize()
  poses = values_to_array(result, n)
  return poses, loop_inliers(poses, loops)


def loop_inliers(poses_Nx3, loops: list[LoopEdge], n_sigma: float = 3.0) -> np.ndarray:
  """Loops whose measurement agrees with the solution within n_sigma on every axis."""
  if not loops:
    return np.zeros(0, bool)
  poses = np.asarray(poses_Nx3, np.float64)
  i = np.array([e.i for e in loops])
  j = np.array([e.j for e in loops])
  r = se2.between(np.stack([e.pose for e in loops]), se2.between(poses[j], poses[i]))
  return np.all(np.abs(r) <= n_sigma * np.stack([e.sigma for e in loops]), axis=1)


@dataclasses.dataclass
class OnlinePoseGraph:
  """iSAM2 over a growing sequence: `add_frame(odometry_pose)` per frame, `add_loop(edge)` per loop."""
  params: GraphParams = dataclasses.field(default_factory=GraphParams)
  isam: gtsam.ISAM2 = dataclasses.field(default=None)
  n: int = 0
  last_odometry: np.ndarray | None = None
  last_estimate: np.ndarray | None = None
  pending: gtsam.NonlinearFactorGraph = dataclasses.field(default_factory=gtsam.NonlinearFactorGraph)
  pending_values: gtsam.Values = dataclasses.field(default_factory=gtsam.Values)

  def __post_init__(self):
    if self.isam is None:
      p = gtsam.ISAM2Params()
      p.setRelinearizeThreshold(0.01)
      p.relinearizeSkip = 1
      self.isam = gtsam.ISAM2(p)

  def add_frame(self, odometry_pose_3) -> None:
    """The next frame, with its odometry pose (only its change since the last frame is used)."""
    odo = np.asarray(odometry_pose_3, np.float64)
    k = self.n
    if k == 0:
      self.pending.add(prior_factor(odo))
      guess = odo
    else:
      step = se2.between(self.last_odometry, odo)
      self.pending.add(odometry_factor(k, step, self.params))
      guess = se2.compose(self.last_estimate, step)
    self.pending_values.insert(k, _pose2(guess))
    self.last_odometry, self.last_estimate, self.n = odo, guess, k + 1

  def add_loop(self, edge: LoopEdge) -> None:
    require(0 <= edge.j < edge.i < self.n, f"loop edge {edge.i} -> {edge.j}: both frames must be added first")
    self.pending.add(loop_factor(edge, self.params))

  def update(self, extra_iterations: int = 0) -> None:
    """Folds the pending edges into the estimate (a loop may need a few more iterations to settle)."""
    self.isam.update(self.pending, self.pending_values)
    for _ in range(extra_iterations):
      self.isam.update()
    self.pending, self.pending_values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    p = self.isam.calculateEstimatePose2(self.n - 1)
    self.last_estimate = np.array([p.x(), p.y(), p.theta()])

  def estimate(self) -> np.ndarray:
    """(n, 3) current poses of every frame."""
    return values_to_array(self.isam.calculateEstimate(), self.n)
