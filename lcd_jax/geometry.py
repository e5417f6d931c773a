"""Geometric verification of loop candidates: ORB matches + RANSAC fundamental matrix (OpenCV).

Two views of one place share many features that agree on one epipolar geometry; two
look-alike places rarely do. Used by the detector (each reported loop) and by
`lcd eval --verify K` (the top-K candidates of every query re-ranked by their inliers and, within
one sequence, by the local block check of local_match.py).

Frames smaller than `min_source_height` carry too little detail for ORB (Nordland's
64 x 32): `usable(shape)` says so and callers skip verification, the local check too, with that reason.
"""

from __future__ import annotations

import dataclasses
import os
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np

from tqdm import tqdm

from lcd_jax import local_match
from lcd_jax.errors import require


@dataclasses.dataclass(frozen=True)
class GeometricParams:
  n_features: int = 500
  ratio: float = 0.8               # Lowe's ratio test
  ransac_threshold: float = 2.0    # pixels (of the upscaled image)
  min_inliers: int = 20            # verified when at least this many matches agree (unrelated textures reach 11-15)
  min_height: int = 192            # small frames are upscaled to this height before ORB
  min_source_height: int = 48      # frames lower than this are not verified (too little detail)

  @classmethod
  def of(cls, config) -> "GeometricParams":
    """From a ConfigDict / dict with (a subset of) these fields."""
    names = {f.name: f.type for f in dataclasses.fields(cls)}
    cast = {"int": int, "float": float}
    return cls(**{k: cast[t](config[k]) for k, t in names.items() if k in config})


@dataclasses.dataclass(frozen=True)
class GeometryResult:
  verified: bool
  inliers: int
  matches: int


@dataclasses.dataclass(frozen=True)
class Features:
  points_Nx2: np.ndarray           # float32 keypoint positions (of the upscaled image)
  descriptors: np.ndarray | None   # (N, 32) uint8, None when no keypoint was found
  scale: float = 1.0               # upscaled / source size

  def source_points(self) -> np.ndarray:
    """Keypoints in source-image pixels (OpenCV's resize aligns pixel centres)."""
    return (self.points_Nx2 + 0.5) / self.scale - 0.5


def usable(image_shape, params: GeometricParams = GeometricParams()) -> tuple[bool, str]:
  """(True, "") when frames of this (H, W) can be verified, else (False, the reason)."""
  h = int(image_shape[0])
  if h < params.min_source_height:
    return False, (f"frames are {h} pixels high, below geometric.min_source_height={params.min_source_height}: "
                   "too little detail for ORB, so loops are not verified")
  return True, ""


def _prepare(image_HxW: np.ndarray, min_height: int) -> tuple[np.ndarray, float]:
  h, w = image_HxW.shape
  if h >= min_height:
    return image_HxW, 1.0
  f = min_height / h
  return cv2.resize(image_HxW, (int(round(w * f)), min_height), interpolation=cv2.INTER_LINEAR), f


def orb_features(image_HxW: np.ndarray, params: GeometricParams = GeometricParams()) -> Features:
  """ORB keypoints and descriptors of one grey image."""
  image_HxW = np.asarray(image_HxW)
  require(image_HxW.ndim == 2, f"geometric verification needs grey (H, W) frames, got shape {image_HxW.shape}")
  img, scale = _prepare(np.ascontiguousarray(image_HxW, np.uint8), params.min_height)
  orb = cv2.ORB_create(nfeatures=params.n_features, edgeThreshold=15, patchSize=15, fastThreshold=10)
  kps, des = orb.detectAndCompute(img, None)
  return Features(np.array([k.pt for k in kps], np.float32).reshape(-1, 2), des, scale)


def match_indices(a: Features, b: Features, params: GeometricParams = GeometricParams()) -> np.ndarray:
  """(K, 2) indices [i in a, j in b] of the ORB matches that pass Lowe's ratio test."""
  if a.descriptors is None or b.descriptors is None or len(a.descriptors) < 2 or len(b.descriptors) < 2:
    return np.zeros((0, 2), np.int64)
  knn = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(a.descriptors, b.descriptors, k=2)
  good = [(m[0].queryIdx, m[0].trainIdx) for m in knn if len(m) == 2 and m[0].distance < params.ratio * m[1].distance]
  return np.array(good, np.int64).reshape(-1, 2)


def verify_features(a: Features, b: Features, params: GeometricParams = GeometricParams()) -> GeometryResult:
  """How many ORB matches of two frames agree on one fundamental matrix."""
  pairs = match_indices(a, b, params)
  if len(pairs) < 8:
    return GeometryResult(False, 0, len(pairs))
  src, dst = a.points_Nx2[pairs[:, 0]], b.points_Nx2[pairs[:, 1]]
  # 100 iterations: world 1's re-ranked R@1 / AP as with 300 (0.658 / 0.631 vs 0.660 / 0.633) in two
  # thirds of the time; LO-RANSAC (USAC) is faster still but fits ~14 inliers to unrelated matches.
  F, inl = cv2.findFundamentalMat(src, dst, cv2.FM_RANSAC, params.ransac_threshold, 0.99, 100)
  n_in = int(inl.sum()) if F is not None and inl is not None else 0
  return GeometryResult(n_in >= params.min_inliers, n_in, len(pairs))


def verify_pair(image_a: np.ndarray, image_b: np.ndarray, params: GeometricParams = GeometricParams()) -> GeometryResult:
  return verify_features(orb_features(image_a, params), orb_features(image_b, params), params)


class FeatureCache:
  """ORB features (or `describe(frame)`, e.g. local_match.blocks_of) of a frame array, computed once
  per frame on first use."""

  def __init__(self, frames_NxHxW: np.ndarray, params: GeometricParams = GeometricParams(), describe=None):
    self.frames, self.params = frames_NxHxW, params
    self._describe = describe or (lambda frame: orb_features(frame, self.params))
    self._cache: dict[int, object] = {}

  def __getitem__(self, i: int):
    i = int(i)
    if i not in self._cache:
      self._cache[i] = self._describe(self.frames[i])
    return self._cache[i]


class Verifier:
  """Checks (query i, database frame j) pairs, each once: the ORB features and HOG blocks
  (local_match.py) of both frame arrays, the inliers and local scores of every pair checked, kept so
  that several rankings of one dataset share them."""

  def __init__(self, query_frames: np.ndarray, db_frames: np.ndarray, params: GeometricParams = GeometricParams()):
    self.params = params
    self.queries = FeatureCache(query_frames, params)
    self.db = self.queries if query_frames is db_frames else FeatureCache(db_frames, params)
    blocks = lambda frames: FeatureCache(frames, describe=local_match.blocks_of)
    self.query_blocks = blocks(query_frames)
    self.db_blocks = self.query_blocks if query_frames is db_frames else blocks(db_frames)
    self._inliers: dict[tuple[int, int], int] = {}
    self._local: dict[tuple[int, int], float] = {}

  def local(self, i: int, j: int) -> float:
    key = (int(i), int(j))
    if key not in self._local:
      self._local[key] = local_match.score(self.query_blocks[key[0]], self.db_blocks[key[1]])
    return self._local[key]

  def inliers(self, i: int, j: int) -> int:
    key = (int(i), int(j))
    if key not in self._inliers:
      self._inliers[key] = verify_features(self.queries[key[0]], self.db[key[1]], self.params).inliers
    return self._inliers[key]


# What a full inlier score adds to a standardised score (z-units). 3 rather than 2: AP +0.003 to
# +0.04 on same-condition streams, SPED val and the procedural worlds; 4 lost R@1 on SPED
# (experiments/2026-12-22_two_tier_key_frames_demo_and_test_time.md).
VERIFY_WEIGHT = 3.0


def inlier_score(inliers: int, params: GeometricParams = GeometricParams()) -> float:
  """Inliers as a confidence in [0, 1): 0 at none, 0.5 at min_inliers (saturating)."""
  return float(inliers) / (float(inliers) + float(params.min_inliers))


def rerank(S_MxN: np.ndarray, query_frames: np.ndarray, db_frames: np.ndarray, *, k: int = 5,
           weight: float = VERIFY_WEIGHT, local_weight: float = 0.0, params: GeometricParams = GeometricParams(),
           progress: bool = False, workers: int | None = None, verifier: Verifier | None = None):
  """Each query's top-k candidates of S (-inf = not allowed) re-scored by geometry.

  score = S[q, j] + weight * inlier_score(inliers(q, j)) + local_weight * local_match.score(q, j);
  the best of the k is the query's candidate (local_weight: the caller's, 0 across traversals,
  local_match.LOCAL_WEIGHT within one sequence). S should be on a per-query standardised scale
  (`eval.sequence`), so that the weights mean the same for every descriptor. OpenCV releases the GIL, so the
  queries are checked on `workers` threads (default: one per core). verifier: the features and
  checked pairs of another ranking of the same frames, and its params (None: a new one).
  Returns (candidates_M with -1 for none, scores_M, inliers_M of the chosen candidate).
  """
  S_MxN = np.asarray(S_MxN)
  m = len(S_MxN)
  require(int(k) >= 1, f"verify k={k}: re-rank at least one candidate")
  k = min(int(k), S_MxN.shape[1])
  top = np.argpartition(-S_MxN, k - 1, axis=1)[:, :k]
  top_s = np.take_along_axis(S_MxN, top, 1)
  verifier = verifier or Verifier(query_frames, db_frames, params)
  require(verifier.params == params and verifier.queries.frames is query_frames and verifier.db.frames is db_frames,
          "rerank: the verifier was made for other frames or other geometric params")
  workers = workers or os.cpu_count() or 1

  def one(i: int):
    best = (-1, -np.inf, 0)
    for j, s in zip(top[i], top_s[i]):
      if not np.isfinite(s):
        continue
      n_in = verifier.inliers(i, j)
      fused = float(s) + weight * inlier_score(n_in, verifier.params)
      if local_weight:
        fused += local_weight * verifier.local(i, j)
      if fused > best[1]:
        best = (int(j), fused, n_in)
    return best

  needed = np.unique(top[np.isfinite(top_s)])
  with ThreadPoolExecutor(workers) as pool:
    # Every frame's features first, each by one thread (then the checks only read the feature caches).
    caches = [(verifier.db, verifier.queries)]
    if local_weight:
      caches.append((verifier.db_blocks, verifier.query_blocks))
    for db, queries in caches:
      list(pool.map(lambda j: db[j], needed))
      if queries is not db:
        list(pool.map(lambda i: queries[i], range(m)))
    results = list(tqdm(pool.map(one, range(m)), total=m, desc="verify", unit="query", disable=not progress,
                        dynamic_ncols=True))
  candidates = np.array([r[0] for r in results], np.int64).reshape(m)
  scores = np.array([r[1] for r in results], np.float64).reshape(m)
  inliers = np.array([r[2] for r in results], np.int64).reshape(m)
  return candidates, scores, inliers
