"""Odometry files: one pose per frame, in the formats SLAM tools write.

Recognised by the number of columns:
  3   x y heading                    (planar, radians)
  4   timestamp x y heading
  8   timestamp x y z qx qy qz qw    (TUM; z up, the yaw is kept)
  12  r11 r12 r13 tx ... r33 tz      (KITTI 3 x 4 camera-to-world, camera axes; the ground is x-z)
Lines starting with # are comments. Poses are reduced to planar (x, y, heading) (`lcd_jax.se2`).
"""

from __future__ import annotations

import os

import numpy as np

from lcd_jax import se2
from lcd_jax.errors import LcdError, require
from lcd_jax.io_utils import atomic_write_text

FORMATS = {3: "x y heading", 4: "timestamp x y heading", 8: "TUM: timestamp x y z qx qy qz qw",
           12: "KITTI: 12 numbers of a 3 x 4 pose"}


def read_odometry(path: str, n_frames: int | None = None) -> tuple[np.ndarray, np.ndarray | None]:
  """(planar poses (N, 3), timestamps (N,) or None). Bad files raise LcdError naming the fix."""
  require(os.path.isfile(path), f"{path}: odometry file not found; pass --odometry FILE with one pose per frame")
  try:
    a = np.loadtxt(path, ndmin=2, comments="#")
  except ValueError as e:
    raise LcdError(f"{path}: not a table of numbers ({str(e).splitlines()[0]}); expected one pose per line as "
                   f"{'; or '.join(FORMATS.values())}") from None
  require(a.size > 0, f"{path}: no poses; expected one pose per frame")
  cols = a.shape[1]
  require(cols in FORMATS, f"{path}: {cols} numbers per line; expected "
                           + "; or ".join(f"{k} ({v})" for k, v in FORMATS.items()))
  require(np.all(np.isfinite(a)), f"{path}: holds NaN or infinite values; every pose must be finite")
  if n_frames is not None:
    require(len(a) == n_frames, f"{path}: {len(a)} poses for {n_frames} frames; give exactly one pose per frame "
                                "(the same frames, in the same order)")
  stamps = None
  if cols in (4, 8):
    stamps = a[:, 0]
    bad = np.nonzero(np.diff(stamps) <= 0)[0]
    if len(bad):
      k = int(bad[0])
      raise LcdError(f"{path}: timestamps out of order at line {k + 2} ({stamps[k]} then {stamps[k + 1]}); "
                     "sort the file by time and drop repeated stamps")
  if cols == 3:
    poses = a
  elif cols == 4:
    poses = a[:, 1:4]
  elif cols == 8:
    poses = se2.from_yaw_poses(a[:, 1:4], a[:, 4:8])
  else:
    poses = se2.from_camera_poses(a.reshape(-1, 3, 4))
  return np.asarray(poses, np.float64), stamps


def write_planar(path: str, poses_Nx3) -> None:
  """Writes the 3-column form (what `read_odometry` reads back), atomically."""
  lines = ["# x y heading (one pose per frame)"] + [f"{x:.6f} {y:.6f} {h:.6f}" for x, y, h in np.asarray(poses_Nx3)]
  atomic_write_text(path, "\n".join(lines) + "\n")
