"""The procedural loop-closure world: the project's built-in data set.

A city of blocks and 2-cell-wide streets, drawn by a jitted JAX column ray caster
(`world_render.py`), seen by a camera that drives several loops, some of them
again and in reverse (`world_traj.py`), under changing seasons, light and sensor
noise, with people and vehicles walking and driving by (billboard sprites).

Public functions:
  WorldConfig.from_options(dict) / parse_config(spec)  the knobs below, validated (LcdError)
  make_world(config) -> World                          the static world (map, textures, objects)
  make_sequence(config) -> Sequence                    world + poses + per-frame looks, no pixels
  render_frames(seq, indices, dynamic=True) -> (frames, labels)   chosen frames of a sequence
  render(world, poses_Nx3, t_N, dynamic=True, looks=None, size=(96, 336))
      -> (frames_NxHxW uint8, labels_NxHxW uint8)       any poses; labels 0 sky 1 floor 2 wall 3 dynamic
  iter_frames(spec_or_config, chunk=1024) -> Iterator[FrameChunk]   bounded memory, any length
  Sequence.odometry / .intrinsics                      drifting odometry (N, 3), pinhole K per frame (N, 3, 3)
  gt_pairs(poses, radius, max_angle, gap) -> (K, 2) [i, j]  sparse GT (spatial grid)
  gt_matrix(...) -> N x N bool                         dense GT (strictly lower triangular)
  load_synthetic(spec) -> Dataset                      the `synthetic:` scheme of lcd_jax.data.specs
      (extras: poses, odometry, intrinsics, labels, traversal, season, and depth with depth=1)
  measure_render_speed(size, batch, seconds) -> frames per second

Spec: synthetic:frames=2000,seed=0,size=96x336,dynamic=48,... (every knob has a default;
see KNOBS). Same seed and knobs -> the same frames, whatever the chunking.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Iterator

import numpy as np

from lcd_jax.data import world_map, world_render, world_traj
from lcd_jax.data.dataset import IN_SEQUENCE, Dataset
from lcd_jax.data.images import parse_size
from lcd_jax.data.spec_text import CAMERA_OPTIONS, COMMON_OPTIONS, parse_spec
from lcd_jax.data.world_map import World
from lcd_jax.data.world_traj import gt_matrix, gt_pairs, pairs_to_matrix  # noqa: F401 (re-exported)
from lcd_jax.errors import LcdError, require

DEFAULT_BATCH = 256
MAX_DENSE_FRAMES = 25_000   # load_synthetic builds an N x N matrix; longer runs stream (iter_frames)

# name: (type, default, low, high, help). Bounds are inclusive.
KNOBS = {
    "frames": (int, 2000, 1, 10_000_000, "number of frames"),
    "seed": (int, 0, 0, 2**31 - 1, "world, route and appearance seed"),
    "dynamic": (int, 48, 0, 4096, "moving people / vehicles in the world (0 = none)"),
    "blocks": (int, 6, 2, 64, "city blocks per side"),
    "loops": (int, 4, 1, 64, "distinct loops the route revisits"),
    "reverse": (float, 0.3, 0.0, 1.0, "probability that a revisit drives its loop backwards"),
    "alias": (float, 0.3, 0.0, 1.0, "fraction of blocks that copy another block's facades"),
    "textures": (int, 40, 2, 1024, "distinct facade textures"),
    "season": (float, 0.6, 0.0, 1.0, "strength of the seasonal texture change between traversals"),
    "light": (float, 0.5, 0.0, 1.0, "strength of exposure / gamma / sun changes between traversals"),
    "noise": (float, 4.0, 0.0, 64.0, "sensor noise std (grey levels)"),
    "pose_noise": (float, 1.0, 0.0, 3.0, "scale of lateral, heading, pitch and speed noise"),
    "speed": (float, 0.25, 0.02, 2.0, "camera advance per frame (cells)"),
    "radius": (float, 1.0, 0.05, 100.0, "GT: max distance between revisiting poses (cells)"),
    "max_angle": (float, 35.0, 0.0, 180.0, "GT: max heading difference (degrees)"),
    "gap": (int, -1, -1, 10_000_000, "GT: min frame distance i - j of a revisit (-1 = exclude)"),
    "exclude": (int, 50, 0, 10_000_000, "exclusion window of the evaluation (frames)"),
    "fov": (float, 90.0, 20.0, 170.0, "horizontal field of view (degrees)"),
    "vfov": (float, 50.0, 10.0, 120.0, "vertical field of view (degrees)"),
    "steps": (int, 48, 4, 512, "ray-casting steps per ray (view distance in cells)"),
    "depth": (int, 0, 0, 1, "1 = also render per-pixel depth (an RGB-D camera; float16, units)"),
    "odom_noise": (float, 0.05, 0.0, 1.0, "odometry: translation noise (fraction of each step)"),
    "odom_heading": (float, 0.003, 0.0, 1.0, "odometry: heading noise per frame (radians)"),
    "odom_bias": (float, 0.004, -1.0, 1.0, "odometry: heading bias (radians per unit driven)"),
}
# Options of every spec scheme, handled by lcd_jax.data.specs (size is also used here).
COMMON = ("size", "split", "val_fraction", "exclude", "limit")


@dataclasses.dataclass(frozen=True)
class WorldConfig:
  frames: int = 2000
  seed: int = 0
  size: tuple[int, int] = (96, 336)
  dynamic: int = 48
  blocks: int = 6
  loops: int = 4
  reverse: float = 0.3
  alias: float = 0.3
  textures: int = 40
  season: float = 0.6
  light: float = 0.5
  noise: float = 4.0
  pose_noise: float = 1.0
  speed: float = 0.25
  radius: float = 1.0
  max_angle: float = 35.0
  gap: int = -1
  exclude: int = 50
  fov: float = 90.0
  vfov: float = 50.0
  steps: int = 48
  depth: int = 0
  odom_noise: float = 0.05
  odom_heading: float = 0.003
  odom_bias: float = 0.004

  @property
  def gt_gap(self) -> int:
    return self.exclude if self.gap < 0 else self.gap

  @classmethod
  def from_options(cls, options: dict, where: str = "synthetic") -> "WorldConfig":
    """Validates string options (as in a spec) into a config; bad input raises LcdError."""
    values = {}
    for key, text in options.items():
      # Applied by data.specs to every scheme; size and exclude are also world knobs, camera options are refused.
      if key in COMMON_OPTIONS and key not in ("size", "exclude") + CAMERA_OPTIONS:
        continue
      if key == "size":
        size = parse_size(text)
        require(8 <= size[0] <= 2048 and 8 <= size[1] <= 4096,
                f"{where}: size={text} out of range; use HxW with 8 <= H <= 2048 and 8 <= W <= 4096")
        values["size"] = size
        continue
      require(key in KNOBS, f"{where}: unknown option {key!r}; synthetic options are "
                            f"{', '.join(list(KNOBS) + ['size'])}")
      typ, _, lo, hi, _ = KNOBS[key]
      try:
        v = typ(text) if typ is float else int(str(text), 10)
      except ValueError:
        raise LcdError(f"{where}: {key}={text!r} is not {'an integer' if typ is int else 'a number'}; "
                       f"give e.g. {key}={KNOBS[key][1]}") from None
      require(math.isfinite(v) and lo <= v <= hi, f"{where}: {key}={text} out of range; use {lo} <= {key} <= {hi}")
      values[key] = v
    return cls(**values)


def parse_config(spec) -> WorldConfig:
  """WorldConfig of a `lcd_jax.data.specs.Spec` (or of a spec string)."""
  if isinstance(spec, str):
    spec = parse_spec(spec)
  require(spec.path is None, f"{spec.text}: the synthetic scheme takes no path, only key=value options")
  return WorldConfig.from_options(spec.options, where=spec.text)


def make_world(config: WorldConfig) -> World:
  """The static world of a config (map, facade textures, moving objects)."""
  return world_map.make_world(config.seed, blocks=config.blocks, n_textures=config.textures,
                              alias=config.alias, n_objects=config.dynamic, season=config.season)


@dataclasses.dataclass(frozen=True)
class Sequence:
  """Everything about a sequence except its pixels."""
  config: WorldConfig
  world: World
  poses: np.ndarray        # (N, 3) float32: x, y (cells), heading (radians)
  t: np.ndarray            # (N,) float32: time of each frame (moves the objects)
  traversal: np.ndarray    # (N,) int32: which traversal (lap) each frame belongs to
  looks: dict              # per-frame appearance arrays (see world_traj.make_looks)
  odometry: np.ndarray     # (N, 3) float32: the drifting odometry trajectory (world_traj.make_odometry)

  @property
  def intrinsics(self) -> np.ndarray:
    """(N, 3, 3) pinhole K of every frame (the principal point follows the pitch)."""
    c = self.config
    return world_render.intrinsics(c.size[0], c.size[1], c.fov, c.vfov, self.looks["pitch"])


def make_sequence(config: WorldConfig) -> Sequence:
  world = make_world(config)
  poses, trav, pitch = world_traj.make_poses(world, config.frames, config.seed, n_loops=config.loops,
                                             reverse=config.reverse, speed=config.speed,
                                             pose_noise=config.pose_noise)
  looks = world_traj.make_looks(trav, config.seed, light=config.light, noise=config.noise, pitch_N=pitch)
  t = np.arange(config.frames, dtype=np.float32)
  odometry = world_traj.make_odometry(poses, config.seed, noise=config.odom_noise,
                                      heading_noise=config.odom_heading, bias=config.odom_bias)
  return Sequence(config, world, poses, t, trav, looks, odometry)


def render(world: World, poses_Nx3, t_N, dynamic: bool = True, looks: dict | None = None,
           size: tuple[int, int] = (96, 336), fov: float = 90.0, vfov: float = 50.0, steps: int = 48,
           batch: int = DEFAULT_BATCH, with_depth: bool = False, _arrays=None):
  """Renders any poses -> (frames_NxHxW uint8, labels_NxHxW uint8[, depth_NxHxW float16]).

  `t_N` (frame times) places the moving objects; `dynamic=False` leaves them out, and
  everything else (noise included) stays identical, so two renders differ exactly
  where the labels say 3. `looks` defaults to a neutral summer look without noise.
  `with_depth` adds the depth along the optical axis (units; 0 = no return, e.g. sky).
  """
  poses = np.asarray(poses_Nx3, np.float32)
  t = np.asarray(t_N, np.float32).reshape(-1)
  require(poses.ndim == 2 and poses.shape[1] == 3, f"render: poses must be (N, 3) x, y, heading, got {poses.shape}")
  require(len(t) == len(poses), f"render: {len(t)} times for {len(poses)} poses; give one time per pose")
  n = len(poses)
  looks = world_traj.neutral_looks(n, world.seed) if looks is None else looks
  dynamic = bool(dynamic) and world.n_objects > 0
  fn = world_render.jitted_renderer(int(size[0]), int(size[1]), float(fov), float(vfov), dynamic, int(steps),
                                    bool(with_depth))
  arrays = world_render.device_arrays(world) if _arrays is None else _arrays
  out = [np.empty((n, size[0], size[1]), np.uint8), np.empty((n, size[0], size[1]), np.uint8)]
  if with_depth:
    out.append(np.empty((n, size[0], size[1]), np.float16))
  for a in range(0, n, batch):
    b = min(n, a + batch)
    # Pad every batch to the same size: one compile per shape, and chunking never changes pixels.
    idx = np.minimum(np.arange(a, a + batch), b - 1)
    lk = {k: v[idx] for k, v in looks.items()}
    for dst, src in zip(out, fn(arrays, poses[idx], t[idx], lk)):
      dst[a:b] = np.asarray(src)[:b - a]
  return tuple(out)


def render_frames(seq: Sequence, indices, dynamic: bool = True, arrays=None, batch: int = DEFAULT_BATCH,
                  with_depth: bool = False):
  """Frames `indices` of a sequence exactly as the full sequence has them (or without the moving
  objects when dynamic=False) -> (frames, labels[, depth])."""
  idx = np.asarray(indices, np.int64).reshape(-1)
  require(idx.size == 0 or (idx.min() >= 0 and idx.max() < len(seq.poses)),
          f"render_frames: indices must lie in 0..{len(seq.poses) - 1}")
  c = seq.config
  looks = {k: v[idx] for k, v in seq.looks.items()}
  return render(seq.world, seq.poses[idx], seq.t[idx], dynamic=dynamic and c.dynamic > 0, looks=looks,
                size=c.size, fov=c.fov, vfov=c.vfov, steps=c.steps, batch=batch, with_depth=with_depth,
                _arrays=arrays)


@dataclasses.dataclass(frozen=True)
class FrameChunk:
  start: int               # index of the first frame of the chunk
  frames: np.ndarray       # (n, H, W) uint8
  labels: np.ndarray       # (n, H, W) uint8
  poses: np.ndarray        # (n, 3) float32


def iter_frames(spec_or_config, chunk: int = 1024, batch: int = DEFAULT_BATCH,
                progress: bool = False) -> Iterator[FrameChunk]:
  """Yields the sequence in chunks of `chunk` frames; memory is bounded by one chunk.

  For the ground truth of long sequences use `gt_pairs(make_sequence(cfg).poses, ...)`.
  """
  cfg = spec_or_config if isinstance(spec_or_config, WorldConfig) else parse_config(spec_or_config)
  require(chunk >= 1, f"iter_frames: chunk must be positive, got {chunk}")
  seq = make_sequence(cfg)
  arrays = world_render.device_arrays(seq.world)
  starts = range(0, cfg.frames, chunk)
  if progress:
    from tqdm import tqdm
    starts = tqdm(starts, desc="render", unit="chunk")
  for a in starts:
    b = min(cfg.frames, a + chunk)
    frames, labels = render_frames(seq, np.arange(a, b), arrays=arrays, batch=batch)
    yield FrameChunk(a, frames, labels, seq.poses[a:b])


def load_synthetic(spec) -> Dataset:
  """synthetic:frames=2000,seed=0,size=96x336,... -> in-sequence Dataset with poses and labels."""
  cfg = parse_config(spec)
  require(cfg.frames <= MAX_DENSE_FRAMES,
          f"synthetic:frames={cfg.frames}: a dense in-memory data set holds at most {MAX_DENSE_FRAMES} frames "
          "(N x N ground truth); stream longer sequences with lcd_jax.data.world.iter_frames and gt_pairs")
  seq = make_sequence(cfg)
  frames, labels, *depth = render_frames(seq, np.arange(cfg.frames), with_depth=bool(cfg.depth))
  gt = gt_matrix(seq.poses, cfg.radius, cfg.max_angle, cfg.gt_gap)
  name = spec if isinstance(spec, str) else spec.text
  extras = {"poses": seq.poses, "odometry": seq.odometry, "intrinsics": seq.intrinsics, "labels": labels,
            "traversal": seq.traversal, "season": seq.looks["season"], "config": dataclasses.asdict(cfg)}
  if depth:
    extras["depth"] = depth[0]
  return Dataset(name=name, protocol=IN_SEQUENCE, frames=frames, gt=gt, exclude=cfg.exclude, tolerance=2,
                 extras=extras)


def measure_render_speed(size: tuple[int, int] = (96, 336), batch: int = DEFAULT_BATCH, seconds: float = 3.0,
                         dynamic: bool = True) -> float:
  """Frames per second of the jitted renderer (default world and route), compile excluded."""
  import jax
  cfg = WorldConfig(frames=batch, size=tuple(size))
  seq = make_sequence(cfg)
  fn = world_render.jitted_renderer(cfg.size[0], cfg.size[1], cfg.fov, cfg.vfov, dynamic, cfg.steps)
  arrays = world_render.device_arrays(seq.world)
  args = (jax.device_put(seq.poses), jax.device_put(seq.t), jax.device_put(seq.looks))
  jax.block_until_ready(fn(arrays, *args))       # compile and warm up
  n, t0 = 0, time.perf_counter()
  while True:
    jax.block_until_ready(fn(arrays, *args))
    n += 1
    dt = time.perf_counter() - t0
    if dt >= seconds:
      return n * batch / dt
