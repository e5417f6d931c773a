"""Geometric verification of a loop candidate: ORB matches + RANSAC fundamental matrix (OpenCV)."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np


@dataclasses.dataclass(frozen=True)
class GeometryResult:
  verified: bool
  inliers: int
  matches: int


def _prepare(image_HxW: np.ndarray, min_height: int) -> np.ndarray:
  h, w = image_HxW.shape
  if h >= min_height:
    return image_HxW
  f = min_height / h
  return cv2.resize(image_HxW, (int(round(w * f)), min_height), interpolation=cv2.INTER_LINEAR)


def orb_features(image_HxW: np.ndarray, n_features: int = 500, min_height: int = 192):
  """(keypoints_Nx2 float32, descriptors_Nx32 uint8 or None) of a grey image."""
  img = _prepare(np.ascontiguousarray(image_HxW, np.uint8), min_height)
  orb = cv2.ORB_create(nfeatures=int(n_features), edgeThreshold=15, patchSize=15, fastThreshold=10)
  kps, des = orb.detectAndCompute(img, None)
  pts = np.array([k.pt for k in kps], np.float32).reshape(-1, 2)
  return pts, des


def verify_pair(image_a: np.ndarray, image_b: np.ndarray, *, n_features: int = 500, ratio: float = 0.8,
                ransac_threshold: float = 2.0, min_inliers: int = 12, min_height: int = 192) -> GeometryResult:
  """True when enough ORB matches between the images agree on one epipolar geometry."""
  pa, da = orb_features(image_a, n_features, min_height)
  pb, db = orb_features(image_b, n_features, min_height)
  if da is None or db is None or len(da) < 2 or len(db) < 2:
    return GeometryResult(False, 0, 0)
  knn = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(da, db, k=2)
  good = [m[0] for m in knn if len(m) == 2 and m[0].distance < ratio * m[1].distance]
  if len(good) < 8:
    return GeometryResult(False, 0, len(good))
  src = pa[[m.queryIdx for m in good]]
  dst = pb[[m.trainIdx for m in good]]
  F, inl = cv2.findFundamentalMat(src, dst, cv2.FM_RANSAC, ransac_threshold, 0.99)
  n_in = int(inl.sum()) if F is not None and inl is not None else 0
  return GeometryResult(n_in >= min_inliers, n_in, len(good))
