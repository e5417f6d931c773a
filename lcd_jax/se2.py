"""Planar poses (x, y, heading) as numpy arrays: composition, relative pose, integration.

A pose maps its local coordinates (forward, right) to the map: p = t + R(heading) @ local,
the convention of the world's camera (forward = heading, right = heading + 90 degrees).
Every function takes (..., 3) arrays, so one call handles a whole trajectory.
"""

from __future__ import annotations

import numpy as np


def wrap(angle):
  """Angles to (-pi, pi]."""
  return np.pi - np.mod(np.pi - np.asarray(angle, np.float64), 2 * np.pi)


def compose(a_x3, b_x3) -> np.ndarray:
  """a (+) b: the pose b, given in a's frame, expressed in a's parent frame."""
  a, b = np.asarray(a_x3, np.float64), np.asarray(b_x3, np.float64)
  c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
  x = a[..., 0] + c * b[..., 0] - s * b[..., 1]
  y = a[..., 1] + s * b[..., 0] + c * b[..., 1]
  return np.stack([x, y, wrap(a[..., 2] + b[..., 2])], -1)


def between(a_x3, b_x3) -> np.ndarray:
  """a^-1 (+) b: the pose b seen from a (what odometry and loop edges measure)."""
  a, b = np.asarray(a_x3, np.float64), np.asarray(b_x3, np.float64)
  c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
  dx, dy = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
  return np.stack([c * dx + s * dy, -s * dx + c * dy, wrap(b[..., 2] - a[..., 2])], -1)


def integrate(start_3, deltas_Kx3) -> np.ndarray:
  """Poses (K + 1, 3) from a start pose and K successive relative poses."""
  out = [np.asarray(start_3, np.float64)]
  for d in np.asarray(deltas_Kx3, np.float64):
    out.append(compose(out[-1], d))
  return np.stack(out)


def from_camera_poses(P_Nx3x4) -> np.ndarray:
  """Planar poses of camera-to-world 3 x 4 poses in camera axes (x right, y down, z forward, as
  KITTI's): the ground plane is world (z, x), so forward = z, right = x."""
  P = np.asarray(P_Nx3x4, np.float64).reshape(-1, 3, 4)
  return np.stack([P[:, 2, 3], P[:, 0, 3], np.arctan2(P[:, 0, 2], P[:, 2, 2])], -1)


def from_yaw_poses(xyz_Nx3, quat_xyzw_Nx4) -> np.ndarray:
  """Planar poses of 3D poses with z up (TUM files): position (x, y) and the yaw of the rotation."""
  q = np.asarray(quat_xyzw_Nx4, np.float64)
  x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
  yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
  p = np.asarray(xyz_Nx3, np.float64)
  return np.stack([p[:, 0], p[:, 1], yaw], -1)
