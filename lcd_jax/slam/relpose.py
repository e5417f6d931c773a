"""Relative pose of a loop from its two images: ORB matches + depth -> PnP + RANSAC (OpenCV).

The older frame's keypoints are lifted to 3D with its depth, the current frame's
matching keypoints are their images, and `cv2.solvePnPRansac` finds the camera motion.
The robot moves on a plane, so the 6-DoF result is reduced to (forward, right, turn),
and its covariance comes from the reprojection residual and the Jacobian of the
inliers' projections with respect to those three numbers.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from lcd_jax import se2
from lcd_jax.geometry import Features, GeometricParams, match_indices


@dataclasses.dataclass(frozen=True)
class PnPParams:
  reprojection_px: float = 3.0     # RANSAC inlier threshold (source-image pixels)
  iterations: int = 300
  min_inliers: int = 20            # as geometric verification; aliased facades reach 16
  max_depth_jump: float = 0.1      # keypoints whose 3 x 3 depth varies more than this fraction sit on an edge
  sigma_floor: tuple[float, float, float] = (0.02, 0.02, 0.005)   # model error the residual does not show


@dataclasses.dataclass(frozen=True)
class RelativePose:
  """The pose of the current frame in the older frame's frame (`se2.between(old, current)`)."""
  ok: bool
  pose: np.ndarray            # (3,) forward, right, turn
  sigma: np.ndarray           # (3,) standard deviations of the same
  inliers: int
  matches: int
  residual_px: float          # RMS reprojection error of the inliers
  reason: str = ""


def _failed(reason: str, matches: int = 0, inliers: int = 0) -> RelativePose:
  return RelativePose(False, np.zeros(3), np.full(3, np.inf), inliers, matches, float("nan"), reason)


def lift(points_Nx2: np.ndarray, depth_HxW: np.ndarray, K: np.ndarray, max_jump: float):
  """3D camera points (X right, Y down, Z forward) of keypoints with a reliable depth, and a mask."""
  h, w = depth_HxW.shape
  uv = np.rint(points_Nx2).astype(np.int64)
  inside = (uv[:, 0] >= 1) & (uv[:, 0] < w - 1) & (uv[:, 1] >= 1) & (uv[:, 1] < h - 1)
  uv = np.clip(uv, 1, [w - 2, h - 2])
  d = depth_HxW.astype(np.float64)
  win = np.stack([d[uv[:, 1] + dy, uv[:, 0] + dx] for dy in (-1, 0, 1) for dx in (-1, 0, 1)], -1)
  z = d[uv[:, 1], uv[:, 0]]
  ok = inside & (win.min(-1) > 0) & (win.max(-1) <= win.min(-1) * (1 + max_jump))
  x = (points_Nx2[:, 0] - K[0, 2]) * z / K[0, 0]
  y = (points_Nx2[:, 1] - K[1, 2]) * z / K[1, 1]
  return np.stack([x, y, z], -1), ok


def _project_planar(pose_3, P_old_Nx3, K):
  """Pixels of old-camera points in the current camera, the current pose given as se2.between(old, current)."""
  local = se2.between(pose_3, np.stack([P_old_Nx3[:, 2], P_old_Nx3[:, 0], np.zeros(len(P_old_Nx3))], -1))
  z, x = local[:, 0], local[:, 1]
  return np.stack([K[0, 0] * x / z + K[0, 2], K[1, 1] * P_old_Nx3[:, 1] / z + K[1, 2]], -1)


def planar_covariance(pose_3, P_old_Nx3, uv_Nx2, K, floor) -> tuple[np.ndarray, float]:
  """(sigma (3,), RMS residual px) of a planar pose from its inliers (Gauss-Newton covariance)."""
  r = (_project_planar(pose_3, P_old_Nx3, K) - uv_Nx2).reshape(-1)
  rms = float(np.sqrt(np.mean(r ** 2)))
  J = np.zeros((len(r), 3))
  for k, eps in enumerate((1e-4, 1e-4, 1e-5)):
    d = np.zeros(3)
    d[k] = eps
    J[:, k] = (_project_planar(pose_3 + d, P_old_Nx3, K) - _project_planar(pose_3 - d, P_old_Nx3, K)).reshape(-1) / (2 * eps)
  dof = max(len(r) - 3, 1)
  s2 = float(np.sum(r ** 2)) / dof
  cov = s2 * np.linalg.pinv(J.T @ J)
  sigma = np.sqrt(np.maximum(np.diag(cov), 0.0)) + np.asarray(floor)
  return sigma, rms


def relative_pose(current: Features, old: Features, old_depth_HxW: np.ndarray, K_current: np.ndarray,
                  K_old: np.ndarray, geo: GeometricParams = GeometricParams(),
                  params: PnPParams = PnPParams()) -> RelativePose:
  """The current frame's pose relative to the older one, from ORB features (`geometry.orb_features`)."""
  pairs = match_indices(current, old, geo)
  if len(pairs) < params.min_inliers:
    return _failed(f"{len(pairs)} ORB matches, fewer than {params.min_inliers}", len(pairs))
  P, ok = lift(old.source_points()[pairs[:, 1]], old_depth_HxW, K_old, params.max_depth_jump)
  uv = current.source_points()[pairs[:, 0]].astype(np.float64)
  P, uv = P[ok], uv[ok]
  if len(P) < params.min_inliers:
    return _failed(f"{len(P)} matches with a valid depth, fewer than {params.min_inliers}", len(pairs))
  try:
    found, rvec, tvec, inl = cv2.solvePnPRansac(P, uv, K_current, None, iterationsCount=params.iterations,
                                                reprojectionError=params.reprojection_px, confidence=0.999,
                                                flags=cv2.SOLVEPNP_EPNP)
  except cv2.error as e:                       # degenerate point sets (all on one line) fail inside OpenCV
    return _failed(f"PnP failed on degenerate matches ({str(e).strip().splitlines()[-1][:80]})", len(pairs))
  n_in = 0 if inl is None else len(inl)
  if not found or n_in < params.min_inliers:
    return _failed(f"{n_in} PnP inliers, fewer than {params.min_inliers}", len(pairs), n_in)
  inl = inl.reshape(-1)
  rvec, tvec = cv2.solvePnPRefineLM(P[inl], uv[inl], K_current, None, rvec, tvec)
  R, _ = cv2.Rodrigues(rvec)
  # [R | t] maps old-camera points into the current camera: the old camera's pose seen from the
  # current one, i.e. se2.between(current, old), in the same camera axes as KITTI's poses.
  old_in_current = se2.from_camera_poses(np.c_[R, tvec.reshape(3)])[0]
  pose = se2.between(old_in_current, np.zeros(3))
  sigma, rms = planar_covariance(pose, P[inl], uv[inl], K_current, params.sigma_floor)
  return RelativePose(True, pose, sigma, n_in, len(pairs), rms)
