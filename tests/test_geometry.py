"""Geometric verification and re-ranking (lcd_jax.geometry): ORB + RANSAC on synthetic textures."""

import cv2
import ml_collections
import numpy as np
import pytest

from lcd_jax import geometry, local_match
from lcd_jax.errors import LcdError
from lcd_jax.geometry import (FeatureCache, GeometricParams, inlier_score, orb_features, rerank, usable,
                              verify_features, verify_pair)


def texture(rng, h=96, w=192):
  """A smooth random grey texture (ORB finds plenty of corners in it)."""
  s = cv2.resize(rng.random((h // 4, w // 4)).astype(np.float32), (w, h))
  return cv2.GaussianBlur((np.clip(s, 0, 1) * 255).astype(np.uint8), (3, 3), 0)


def test_rotated_brighter_view_verifies_and_small_frames_are_upscaled():
  """A rotated, rescaled, brighter view of one scene verifies with many inliers, an unrelated texture
  gets a small fraction of them; 48-pixel frames are upscaled to min_height before ORB."""
  rng = np.random.default_rng(0)
  scene, other = texture(rng), texture(rng)
  M = cv2.getRotationMatrix2D((96, 48), 2.0, 1.03)
  view = np.clip(cv2.warpAffine(scene, M, (192, 96), borderMode=cv2.BORDER_REFLECT).astype(int) + 25,
                 0, 255).astype(np.uint8)
  same, diff = verify_pair(scene, view), verify_pair(scene, other)
  assert same.verified and same.inliers >= 100 and same.inliers <= same.matches
  assert diff.inliers * 5 < same.inliers
  assert verify_pair(scene, view) == same             # deterministic
  small = cv2.resize(scene, (96, 48), interpolation=cv2.INTER_AREA)
  f = orb_features(small)
  assert f.points_Nx2[:, 1].max() > 100                # keypoints in the 192-high upscaled image
  assert orb_features(small, GeometricParams(min_height=48)).points_Nx2[:, 1].max() < 48
  moved = verify_pair(small, np.roll(small, 3, axis=1))
  assert moved.verified and moved.inliers >= 100


def test_featureless_and_colour_frames():
  """A blank frame has no keypoints and never verifies (no error); colour frames are refused."""
  blank = np.full((96, 192), 128, np.uint8)
  f = orb_features(blank)
  assert f.points_Nx2.shape == (0, 2) and f.descriptors is None
  r = verify_features(f, orb_features(texture(np.random.default_rng(1))))
  assert r == geometry.GeometryResult(False, 0, 0)
  with pytest.raises(LcdError, match="grey"):
    orb_features(np.zeros((96, 192, 3), np.uint8))


def test_usable_names_the_height():
  """Frames under min_source_height are refused with a reason naming their height and the limit."""
  ok, why = usable((47, 200))
  assert not ok and "47 pixels high" in why and "min_source_height=48" in why
  assert usable((48, 64)) == (True, "")
  assert usable((32, 64), GeometricParams(min_source_height=16)) == (True, "")
  assert not usable((15, 64), GeometricParams(min_source_height=16))[0]


def test_params_of_reads_a_subset():
  """GeometricParams.of takes the fields present (cast to their types), ignores the others."""
  p = GeometricParams.of({"min_inliers": "20", "ratio": "0.7", "enabled": True})
  assert p.min_inliers == 20 and isinstance(p.min_inliers, int)
  assert p.ratio == 0.7 and isinstance(p.ratio, float)
  assert p.n_features == GeometricParams().n_features and p.min_source_height == 48
  c = ml_collections.ConfigDict({"min_source_height": 16, "ransac_threshold": 3, "required": False})
  q = GeometricParams.of(c)
  assert q.min_source_height == 16 and q.ransac_threshold == 3.0 and q.min_inliers == 20
  assert GeometricParams.of({}) == GeometricParams()


def test_inlier_score_is_a_saturating_confidence():
  """0 at no inliers, 0.5 at min_inliers, increasing and below 1."""
  p = GeometricParams(min_inliers=10)
  assert inlier_score(0, p) == 0.0 and inlier_score(10, p) == 0.5
  s = [inlier_score(n, p) for n in (1, 5, 50, 500, 5000)]
  assert all(a < b for a, b in zip(s, s[1:])) and s[-1] < 1.0


def _rerank_case():
  """Query 0 views scene A (shifted); the database holds unrelated B, A, unrelated C.
  S ranks B first and A second; query 1 has no allowed candidate."""
  rng = np.random.default_rng(2)
  a, b, c = texture(rng), texture(rng), texture(rng)
  db = np.stack([b, a, c])
  queries = np.stack([np.roll(a, 6, axis=1), c])
  S = np.array([[1.0, 0.9, 0.0], [-np.inf, -np.inf, -np.inf]], np.float32)
  return S, queries, db


def test_rerank_promotes_the_geometrically_consistent_candidate():
  """With k=2 the second-ranked but consistent candidate wins; with k=1 or both weights 0 S's top stays."""
  S, queries, db = _rerank_case()
  cand, score, inl = rerank(S, queries, db, k=2, weight=2.0, local_weight=0.0)
  assert cand[0] == 1 and inl[0] >= 100
  assert score[0] == pytest.approx(0.9 + 2.0 * inlier_score(int(inl[0])), rel=1e-6)
  assert cand[1] == -1 and score[1] == -np.inf and inl[1] == 0   # nothing allowed: no candidate
  assert rerank(S, queries, db, k=1)[0][0] == 0
  assert rerank(S, queries, db, k=2, weight=0.0, local_weight=0.0)[0][0] == 0
  # The local block check alone promotes it too.
  cand, score, inl = rerank(S, queries, db, k=2, weight=0.0, local_weight=3.0)
  local, unrelated = (local_match.score(local_match.blocks_of(queries[0]), local_match.blocks_of(d)) for d in db[1::-1])
  assert cand[0] == 1 and local > 3 * unrelated and score[0] == pytest.approx(0.9 + 3.0 * local, rel=1e-6)
  assert rerank(S, queries, db, k=50)[0][0] == 1                # k larger than the database: all of it
  with pytest.raises(LcdError, match="at least one candidate"):
    rerank(S, queries, db, k=0)


def test_feature_cache_computes_each_frame_once(monkeypatch):
  """FeatureCache calls orb_features once per frame; in-sequence re-ranking (queries are the database)
  shares one cache, so no frame is described twice however often it is compared."""
  calls = []
  real = geometry.orb_features

  def counting(image, params=GeometricParams()):
    calls.append(image.tobytes())
    return real(image, params)

  monkeypatch.setattr(geometry, "orb_features", counting)
  rng = np.random.default_rng(3)
  frames = np.stack([texture(rng, 48, 96) for _ in range(8)])
  cache = FeatureCache(frames)
  assert cache[2] is cache[np.int64(2)] and cache[2] is cache[2]
  assert len(calls) == 1
  calls.clear()
  n = len(frames)
  S = rng.random((n, n)).astype(np.float32)
  S[np.arange(n)[None, :] > np.arange(n)[:, None] - 2] = -np.inf   # exclusion window 2
  pairs = []
  real_verify = geometry.verify_features
  monkeypatch.setattr(geometry, "verify_features", lambda a, b, p: pairs.append(1) or real_verify(a, b, p))
  cand, _, _ = rerank(S, frames, frames, k=3)
  assert len(pairs) > n                      # more comparisons than frames ...
  assert len(calls) == len(set(calls)) <= n  # ... yet every frame described at most once
  assert (cand[:2] == -1).all() and (cand[2:] >= 0).all()
  assert all(cand[i] <= i - 2 for i in range(2, n))


def test_a_shared_verifier_checks_each_pair_once_across_rankings(monkeypatch):
  """Two rankings of the same frames through one Verifier (the staged rows of `lcd eval`): the second
  checks only the pairs the first did not, and both equal rankings with fresh verifiers."""
  rng = np.random.default_rng(5)
  frames = np.stack([texture(rng, 48, 96) for _ in range(8)])
  n = len(frames)
  allowed = np.arange(n)[None, :] <= np.arange(n)[:, None] - 2
  S1 = np.where(allowed, rng.random((n, n)), -np.inf).astype(np.float32)
  S2 = np.where(allowed, rng.random((n, n)), -np.inf).astype(np.float32)
  fresh = [rerank(S, frames, frames, k=2) for S in (S1, S2)]
  checked = []
  real_verify = geometry.verify_features
  monkeypatch.setattr(geometry, "verify_features", lambda a, b, p: checked.append(1) or real_verify(a, b, p))
  verifier = geometry.Verifier(frames, frames)
  shared = [rerank(S, frames, frames, k=2, verifier=verifier) for S in (S1, S2)]
  for a, b in zip(fresh, shared):
    for x, y in zip(a, b):
      np.testing.assert_array_equal(x, y)
  top = lambda S: {(i, int(j)) for i in range(n) for j in np.argsort(-S[i])[:2] if np.isfinite(S[i, j])}
  assert len(checked) == len(top(S1) | top(S2)) < len(top(S1)) + len(top(S2))
