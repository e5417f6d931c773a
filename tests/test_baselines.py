"""Classic baselines (lcd_jax/eval/baselines.py) against slow reference loops, and on Nordland A."""

import dataclasses
import math

import cv2
import numpy as np
import pytest

from lcd_jax.data.dataset import CROSS_TRAVERSAL, IN_SEQUENCE, Dataset
from lcd_jax.errors import LcdError
from lcd_jax.eval import baselines as B
from lcd_jax.eval import protocol as P
from tests.conftest import NORDLAND_A, need_shared


def textures(n, h=32, w=64, seed=0, cells=(4, 8)):
  """Smooth random grey images (n, h, w) uint8."""
  rng = np.random.default_rng(seed)
  base = rng.random((n,) + cells).astype(np.float32)
  return np.stack([(np.clip(cv2.resize(b, (w, h), interpolation=cv2.INTER_CUBIC), 0, 1) * 255).astype(np.uint8)
                   for b in base])


def cross_dataset(db, q):
  idx = np.arange(len(db))
  return Dataset(name="toy", protocol=CROSS_TRAVERSAL, frames=db, queries=q,
                 gt=np.abs(idx[:, None] - idx[None, :]) <= 1, tolerance=0)


# ---------------------------------------------------------------- raw, patch normalisation, L1

def test_raw_is_zero_mean_cosine():
  x = textures(3)
  brighter = np.clip(x.astype(np.float32) * 0.5 + 60, 0, 255).astype(np.uint8)  # gain + offset
  d = B.RawPixels().describe(np.concatenate([x, brighter]))
  S = d @ d.T
  np.testing.assert_allclose(np.diag(S[:3, 3:]), 1.0, atol=2e-3)
  assert S[0, 1] < 0.9
  f = x[0].astype(np.float64).ravel() - x[0].mean()
  g = x[1].astype(np.float64).ravel() - x[1].mean()
  assert S[0, 1] == pytest.approx(f @ g / np.linalg.norm(f) / np.linalg.norm(g), abs=1e-5)


def test_block_patch_normalize():
  x = textures(2, 16, 24).astype(np.float32)
  x[1, :8, :8] = 42.0  # a flat patch
  z = B.block_patch_normalize(x.astype(np.uint8))
  assert z.shape == (2, 16, 24)
  for i in range(2):
    for r in range(0, 16, 8):
      for c in range(0, 24, 8):
        p = z[i, r:r + 8, c:c + 8]
        if i == 1 and r == 0 and c == 0:
          assert np.all(p == 0)
        else:
          assert abs(p.mean()) < 1e-4 and p.std(ddof=1) == pytest.approx(1.0, abs=1e-4)
  # partial patches are cropped (SeqSLAM normalises whole patches only)
  assert B.block_patch_normalize(np.zeros((1, 20, 30), np.uint8)).shape == (1, 16, 24)


def test_l1_distances_matches_numpy_and_pads_last_chunk():
  rng = np.random.default_rng(0)
  a, b = rng.random((70, 33)).astype(np.float32), rng.random((9, 33)).astype(np.float32)
  ref = np.abs(a[:, None] - b[None]).sum(-1)
  np.testing.assert_allclose(B.l1_distances(a, b, chunk=16), ref, rtol=1e-5)
  np.testing.assert_allclose(B.l1_distances(a[:1], b), ref[:1], rtol=1e-5)


def test_patchnorm_sad_and_cosine():
  x = textures(6)
  ds = cross_dataset(x, x)
  S = B.PatchNorm(metric="sad").similarity(ds)
  pn = B.block_patch_normalize(x).reshape(6, -1)
  np.testing.assert_allclose(S, -np.abs(pn[:, None] - pn[None]).mean(-1), rtol=1e-4, atol=1e-5)
  assert np.all(S.argmax(1) == np.arange(6))
  Sc = B.PatchNorm().similarity(ds, centre=False)   # cosine by default: its strongest setting
  unit = pn / np.linalg.norm(pn, axis=1, keepdims=True)
  np.testing.assert_allclose(Sc, unit @ unit.T, rtol=1e-4, atol=1e-5)
  np.testing.assert_allclose(np.diag(Sc), 1.0, atol=1e-5)
  mu_db, mu_q = B.traversal_means(unit, unit)   # across traversals, by default, each centred on its mean
  centred_q, centred_db = B.l2_normalize(unit - mu_q), B.l2_normalize(unit - mu_db)
  np.testing.assert_allclose(B.PatchNorm().similarity(ds), centred_q @ centred_db.T, rtol=1e-4, atol=1e-5)
  with pytest.raises(LcdError, match="metric"):
    B.PatchNorm(metric="l2")


def test_fit_pixels_downsamples_large_images():
  x = textures(2, 96, 336)
  y = B.fit_pixels(x, 2048, multiple=8)
  assert y.shape[1] % 8 == 0 and y.shape[2] % 8 == 0 and y.shape[1] * y.shape[2] <= 2048 + 400
  assert B.fit_pixels(x[:, :32, :64], 2048).shape == (2, 32, 64)  # small enough: untouched


# ---------------------------------------------------------------- HOG

def hog_reference(im, orientations=9, cell=8, block=2, eps=1e-5):
  """skimage.feature.hog(block_norm='L2-Hys') written as plain loops."""
  im = im.astype(np.float64)
  h, w = im.shape
  gr, gc = np.zeros_like(im), np.zeros_like(im)
  gr[1:-1, :] = im[2:, :] - im[:-2, :]
  gc[:, 1:-1] = im[:, 2:] - im[:, :-2]
  ch, cw = h // cell, w // cell
  hist = np.zeros((ch, cw, orientations))
  for r in range(ch * cell):
    for c in range(cw * cell):
      mag = math.hypot(gc[r, c], gr[r, c])
      ang = math.degrees(math.atan2(gr[r, c], gc[r, c])) % 180.0
      b = min(int(ang // (180.0 / orientations)), orientations - 1)
      hist[r // cell, c // cell, b] += mag / (cell * cell)
  out = []
  for r in range(ch - block + 1):
    for c in range(cw - block + 1):
      v = hist[r:r + block, c:c + block].ravel()
      v = v / math.sqrt((v ** 2).sum() + eps ** 2)
      v = np.minimum(v, 0.2)
      v = v / math.sqrt((v ** 2).sum() + eps ** 2)
      out.append(v)
  return np.concatenate(out)


def test_hog_matches_reference_loops():
  x = textures(2, 24, 40, seed=3, cells=(6, 10))
  mine = B.hog(x)
  assert mine.shape == (2, 2 * 4 * 2 * 2 * 9)
  for i in range(2):
    np.testing.assert_allclose(mine[i], hog_reference(x[i]), rtol=1e-4, atol=1e-5)


def test_hog_too_small_image_is_a_clear_error():
  with pytest.raises(LcdError, match="too small"):
    B.hog(np.zeros((1, 8, 8), np.uint8))


# ---------------------------------------------------------------- SeqSLAM

def enhance_reference(D, R=10):
  """OpenSeqSLAM's enhanceContrast (without the final global shift), 0-based."""
  out = np.zeros_like(D, dtype=np.float64)
  n = D.shape[1]
  for d in range(n):
    a, b = max(0, d - R // 2), min(n, d + R // 2 + 1)
    v = D[:, a:b]
    out[:, d] = (D[:, d] - v.mean(1)) / v.std(1, ddof=1)
  return out


def test_enhance_contrast_matches_reference():
  D = np.random.default_rng(0).random((5, 30))
  np.testing.assert_allclose(B.enhance_contrast(D), enhance_reference(D), rtol=1e-4, atol=1e-5)


def sequence_reference(DD, steps, velocities):
  """Brute force: min over v of the mean DD along q + k -> d + round(v k); leaving the database = inf."""
  m, n = DD.shape
  best = np.full((m, n), np.inf)
  for q in range(m):
    for d in range(n):
      for v in velocities:
        tot, cnt = 0.0, 0
        for k in steps:
          qq = q + k
          if not 0 <= qq < m:
            continue
          dd = d + int(math.floor(v * k + 0.5))
          tot += DD[qq, dd] if 0 <= dd < n else np.inf
          cnt += 1
        best[q, d] = min(best[q, d], tot / cnt)
  return best


@pytest.mark.parametrize("causal", [True, False])
def test_sequence_costs_match_brute_force(causal):
  rng = np.random.default_rng(1)
  DD = rng.random((14, 17)).astype(np.float32)
  s = B.SeqSlam(length=4, velocities=(0.8, 1.0, 1.25), causal=causal, partial=True)
  ds = cross_dataset(np.zeros((14, 8, 8), np.uint8), np.zeros((14, 8, 8), np.uint8))
  steps = s._steps(ds)
  assert steps.tolist() == ([-3, -2, -1, 0] if causal else [-2, -1, 0, 1])
  ref = sequence_reference(DD, steps, s.velocities)
  np.testing.assert_allclose(s.sequence_costs(s.padded(DD, steps), steps, len(DD)), ref, rtol=1e-5)
  # default: queries without a full trajectory get no candidate (inf cost, -inf score)
  full = dataclasses.replace(s, partial=False)
  got = full.sequence_costs(full.padded(DD, steps), steps, len(DD))
  short = [0, 1, 2] if causal else [0, 1, 13]
  assert np.all(np.isinf(got[short]))
  keep = np.setdiff1d(np.arange(14), short)
  np.testing.assert_allclose(got[keep], ref[keep], rtol=1e-5)
  assert np.all(np.isneginf(full.match(DD, ds)[short]))


def drive(n_places, laps, seed=0, noise=6.0):
  """A route driven `laps` times: each lap the same smooth places, with pixel noise."""
  places = textures(n_places, seed=seed, cells=(4, 8))
  rng = np.random.default_rng(seed + 1)
  frames = [np.clip(places + rng.normal(0, noise, places.shape), 0, 255).astype(np.uint8) for _ in range(laps)]
  return places, np.concatenate(frames)


def test_seqslam_finds_the_aligned_traversal():
  places, both = drive(40, 2)
  ds = cross_dataset(both[:40], both[40:])
  S = B.SeqSlam().similarity(ds)
  r = P.evaluate_similarity(S, ds)
  # centred 10-frame window: queries 0-4 and 36-39 have no full trajectory, hence no candidate
  has = r["candidates"] >= 0
  np.testing.assert_array_equal(np.flatnonzero(~has), [0, 1, 2, 3, 4, 36, 37, 38, 39])
  np.testing.assert_array_equal(r["candidates"][has], np.flatnonzero(has))
  assert r["r_at_1"] == pytest.approx(31 / 40) and r["r_at_100p"] == pytest.approx(31 / 40)
  # the ratio score keeps the argmax and gives max = -(best / second best)
  Sr = B.SeqSlam(score="ratio").similarity(ds)
  np.testing.assert_array_equal(Sr[has].argmax(1), S[has].argmax(1))
  assert np.all(Sr[has].max(1) > -1.0 - 1e-6) and np.all(Sr[has].max(1) < 0)
  assert np.all(np.isneginf(Sr[~has]))


def test_seqslam_in_sequence_is_causal():
  # query i's scores for j <= i - w must not change when frames after i change
  _, frames = drive(30, 2, noise=4.0)
  n, w, i = len(frames), 12, 40
  gt = np.zeros((n, n), bool)
  ds = Dataset(name="loop", protocol=IN_SEQUENCE, frames=frames, gt=gt, exclude=w)
  s = B.SeqSlam()
  S1 = s.similarity(ds)
  changed = frames.copy()
  changed[i + 1:] = np.random.default_rng(9).integers(0, 255, changed[i + 1:].shape, dtype=np.uint8)
  S2 = s.similarity(dataclasses.replace(ds, frames=changed))
  np.testing.assert_allclose(S1[i, :i - w + 1], S2[i, :i - w + 1], rtol=1e-5, atol=1e-6)
  with pytest.raises(LcdError, match="cross-traversal data only"):
    B.SeqSlam(score="ratio").similarity(ds)


def test_seqslam_query_timer_agrees_with_matrix():
  places, both = drive(25, 2)
  ds = cross_dataset(both[:25], both[25:])
  s = B.SeqSlam(causal=True)
  S = s.similarity(ds)
  step = s.query_timer(ds)
  for i in (0, 5, 24):
    assert step(i) == S[i].argmax()


# ---------------------------------------------------------------- bag of words

def test_bow_l1_score_identity():
  rng = np.random.default_rng(0)
  a = rng.random((3, 20)) * (rng.random((3, 20)) < 0.3)
  b = rng.random((4, 20)) * (rng.random((4, 20)) < 0.3)
  a /= a.sum(1, keepdims=True)
  b /= b.sum(1, keepdims=True)
  S = B.BagOfWords().compare(a.astype(np.float32), b.astype(np.float32))
  ref = 1 - 0.5 * np.abs(a[:, None] - b[None]).sum(-1)
  np.testing.assert_allclose(S, ref, atol=1e-5)


def test_bow_retrieves_identical_textured_frames():
  x = textures(12, 64, 128, seed=2, cells=(32, 64))
  ds = cross_dataset(x, x)
  bow = B.BagOfWords(vocab_size=64, n_features=200, min_side=64)
  S = bow.similarity(ds)
  assert np.all(S.argmax(1) == np.arange(12))


def test_bow_on_featureless_frames_says_so():
  flat = np.full((5, 32, 64), 128, np.uint8)
  with pytest.raises(LcdError, match="no keypoints"):
    B.BagOfWords().similarity(cross_dataset(flat, flat))


def test_registry():
  assert B.parse_baselines("raw,hog") == ["raw", "hog"]
  assert B.parse_baselines("none") == [] and B.parse_baselines("all") == list(B.ALL_BASELINES)
  with pytest.raises(LcdError, match="unknown baseline"):
    B.parse_baselines("raw,sift")
  with pytest.raises(LcdError, match="unknown baseline"):
    B.make_baseline("sift")


# ---------------------------------------------------------------- Nordland A (shared data)

# The issue author measured R@1 raw 0.114, patch-normalised 0.160, HOG 0.214, SeqSLAM 0.636.
# Our defaults reproduce raw; patchnorm (cosine, the default) reproduces 0.160 (SeqSLAM's SAD
# gives 0.086); HOG as specified (2x2 blocks, L2-Hys, == skimage) gives 0.271, and
# skimage's default 3x3 blocks give 0.198 (near 0.214); SeqSLAM with length 10 gives 0.774,
# with length 6 0.632. If a golden value below moves, a baseline changed: find out why
# before updating it (and the README table).
@pytest.mark.slow
def test_nordland_a_baselines_near_reference_numbers():
  from lcd_jax.data.specs import load_dataset
  ds = load_dataset("nordland:" + need_shared(NORDLAND_A))

  def r1(S):
    return P.evaluate_similarity(S, ds)["r_at_1"]

  # The descriptors as published (centre=False), then as `lcd eval` compares two traversals.
  assert r1(B.RawPixels().similarity(ds, centre=False)) == pytest.approx(0.114, abs=0.03)
  assert r1(B.PatchNorm().similarity(ds, centre=False)) == pytest.approx(0.160, abs=0.03)
  assert r1(B.PatchNorm(metric="sad").similarity(ds)) == pytest.approx(0.086, abs=0.02)
  assert r1(B.Hog().similarity(ds, centre=False)) == pytest.approx(0.271, abs=0.02)
  assert r1(B.Hog(block=3).similarity(ds, centre=False)) == pytest.approx(0.214, abs=0.03)
  assert r1(B.RawPixels().similarity(ds)) == pytest.approx(0.301, abs=0.03)
  assert r1(B.PatchNorm().similarity(ds)) == pytest.approx(0.192, abs=0.03)
  assert r1(B.Hog().similarity(ds)) == pytest.approx(0.381, abs=0.02)
  seq = B.SeqSlam()
  DD = seq.differences(ds)  # shares the memoised SAD matrix with PatchNorm above
  assert r1(seq.match(DD, ds)) == pytest.approx(0.774, abs=0.02)
  assert r1(B.SeqSlam(causal=True).match(DD, ds)) == pytest.approx(0.774, abs=0.02)
  assert r1(B.SeqSlam(length=6).match(DD, ds)) == pytest.approx(0.636, abs=0.06)
