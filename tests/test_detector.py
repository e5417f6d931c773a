"""The online two-tier detector: key frames, alpha / gamma gates, exclusion window,
temporal consistency, geometric check, map save / load (atomic), latency helper.

Most tests drive `add_features` / `insert_features` with hand-made descriptors of
a tiny model's dimensions, so every decision is known in advance."""

from __future__ import annotations

import os

import jax
import numpy as np
import pytest

from lcd_jax.detector import LoopDetector, load_map, mapstore
from lcd_jax.detector.encoder import FeatureEncoder
from lcd_jax.errors import LcdError
from lcd_jax.models.deconvnet import DeconvNetAE

SIZE = (16, 32)


@pytest.fixture(scope="module")
def encoder():
  module = DeconvNetAE(input_size=SIZE, stages=((2,), (3,)), lca_dim=4)
  variables = jax.jit(module.init)(jax.random.key(0), np.zeros((1,) + SIZE + (1,), np.float32))  # one compile
  return FeatureEncoder((module, variables))


def unit(v):
  v = np.asarray(v, np.float32)
  return v / np.linalg.norm(v)


def basis(dim, i, mix=None, w=0.0):
  """Unit vector e_i, optionally tilted towards e_mix by weight w."""
  v = np.zeros(dim, np.float32)
  v[i] = 1.0
  if mix is not None:
    v[mix] = w
  return unit(v)


def make(encoder, **overrides):
  # Seed 001's pipeline with Data(H) on the high-dim maps: the tests build high and low features apart.
  cfg = {"mode": "two_tier", "data_h": "high", "exclude": 3, "alpha": 0.8, "beta": 0.5, "gamma": 0.9,
         "consistency": 1, "top_k": 4, "range_margin": 0, "center": "none"}
  cfg.update(overrides)
  return LoopDetector(cfg, encoder)


def test_encoder_dims_and_features(encoder):
  d_low, d_high = encoder.dims
  assert (d_low, d_high) == (3 * 4, 4 * 8 * 3)
  low, high = encoder.one(np.random.default_rng(0).integers(0, 255, (40, 70), dtype=np.uint8))
  assert low.shape == (d_low,) and high.shape == (d_high,)
  np.testing.assert_allclose(np.linalg.norm(low), 1.0, rtol=1e-4)


def test_keyframe_rule_follows_seed_001(encoder):
  """First frame = key frame, the next = reference; a frame below beta vs the reference = key frame;
  a would-be reference below beta vs its key frame = key frame."""
  d_low, d_high = encoder.dims
  det = make(encoder, beta=0.5)
  h = basis(d_high, 0)
  a, b, c = basis(d_low, 0), basis(d_low, 1), basis(d_low, 2)
  lows = [a,   # 0: first frame -> key frame
          a,   # 1: reference (a)
          a,   # 2: sim 1 to ref -> no
          b,   # 3: sim 0 < beta -> key frame
          b,   # 4: new reference (b)
          basis(d_low, 1, 0, 0.5),   # 5: sim 0.89 -> no
          a,   # 6: sim 0 -> key frame
          a,   # 7: reference
          c,   # 8: sim 0 -> key frame
          b,   # 9: would be the reference, but sim 0 to key frame 8 -> key frame itself
          b,   # 10: reference (b)
          b]   # 11: sim 1 -> no
  for lo in lows:
    det.insert_features(lo, h)
  np.testing.assert_array_equal(det.keyframes, [0, 3, 6, 8, 9])
  assert len(det) == 12


def test_a_forced_key_frame_is_what_the_next_frame_is_compared_with(encoder):
  d_low, d_high = encoder.dims
  det = make(encoder, beta=0.5)
  h = basis(d_high, 0)
  a, b = basis(d_low, 0), basis(d_low, 1)
  det.insert_features(a, h)                  # 0: first frame -> key frame
  det.insert_features(a, h)                  # 1: reference (a)
  det.insert_features(b, h, keyframe=True)   # 2: forced key frame (b)
  det.insert_features(a, h)                  # 3: sim 0 to key frame 2 -> key frame
  det.insert_features(a, h)                  # 4: reference (a)
  det.insert_features(a, h)                  # 5: sim 1 -> no
  np.testing.assert_array_equal(det.keyframes, [0, 2, 3])


def test_centring_warmup_holds_frames_until_the_mean_is_known(encoder):
  d_low, d_high = encoder.dims
  rng = np.random.default_rng(5)
  lows = np.stack([unit(v) for v in rng.standard_normal((8, d_low)) + 3.0])    # a shared offset
  highs = np.stack([unit(v) for v in rng.standard_normal((8, d_high)) + 3.0])
  det = make(encoder, center="mean", center_frames=4, exclude=6)
  for i in range(3):
    det.add_features(lows[i], highs[i])
  assert len(det) == 3 and det.center is None and det.n_keyframes == 0
  det.add_features(lows[3], highs[3])            # 4th frame: the mean is fixed, the 4 frames go in
  mu_low, mu_high = det.center
  np.testing.assert_allclose(mu_low, lows[:4].mean(0), rtol=1e-6)
  stored = det.state.low.view
  expect = (lows[:4] - mu_low) / np.linalg.norm(lows[:4] - mu_low, axis=1, keepdims=True)
  np.testing.assert_allclose(stored, expect, rtol=1e-5, atol=1e-6)
  assert abs(float(stored[0] @ stored[1])) < 0.9    # the shared offset is gone
  # The warm-up ends early when a query needs the map (exclude < center_frames).
  det = make(encoder, center="mean", center_frames=50, exclude=2)
  for i in range(3):
    det.add_features(lows[i], highs[i])
  np.testing.assert_allclose(det.center[0], lows[:2].mean(0), rtol=1e-6)
  assert det.state.low.n == 3
  # calibrate() sets the mean from frames up front, and only before the first frame.
  det = make(encoder, center="mean")
  frames = rng.integers(0, 255, (6, 16, 32), dtype=np.uint8)
  det.calibrate(frames)
  np.testing.assert_allclose(det.center[0], encoder.many(frames)[0].mean(0), rtol=1e-5)
  det.add_features(lows[0], highs[0])
  assert det.state.low.n == 1
  with pytest.raises(LcdError, match="before the first frame"):
    det.calibrate(frames)


def _scene(encoder, det, n=10):
  """Frames 0..n-1 with low e_(i % D) and high = e_0 for frames 0-4, e_1 for frames 5-9;
  key frames forced at 0 and 5 (so key frame 0 covers frames 0-4, key frame 1 frames 5-9)."""
  d_low, d_high = encoder.dims
  for i in range(n):
    det.insert_features(basis(d_low, i), basis(d_high, 0 if i < 5 else 1), keyframe=i in (0, 5))


def test_alpha_opens_only_similar_keyframe_ranges(encoder):
  d_low, d_high = encoder.dims
  det = make(encoder, alpha=0.8, gamma=0.5)
  _scene(encoder, det)
  # high close to key frame 1 (cos 0.89 >= alpha), low equal to frame 2 (in key frame 0's range).
  lk = det.query_features(basis(d_low, 2), basis(d_high, 1, 2, 0.5))
  assert lk.n_ranges == 1 and lk.detection is None       # frame 2 is not in the open range 5-9
  assert 5 <= lk.match <= 9
  # Now the high feature points at key frame 0: its range holds frame 2.
  lk = det.query_features(basis(d_low, 2), basis(d_high, 0))
  assert lk.detection is not None and lk.detection.match == 2 and lk.detection.score == pytest.approx(1.0)
  # Below alpha for both key frames: no range, no candidate at all.
  lk = det.query_features(basis(d_low, 2), basis(d_high, 2))
  assert lk.n_ranges == 0 and lk.match == -1 and lk.detection is None


def test_gamma_gates_the_range_match(encoder):
  d_low, d_high = encoder.dims
  det = make(encoder, alpha=0.8, gamma=0.9)
  _scene(encoder, det)
  h0 = basis(d_high, 0)
  weak = basis(d_low, 2, 11, 0.75)       # cos 0.8 with frame 2: below gamma
  strong = basis(d_low, 2, 11, 0.3)      # cos 0.96: above gamma
  lk = det.query_features(weak, h0)
  assert lk.match == 2 and lk.score == pytest.approx(0.8, abs=1e-5) and lk.detection is None
  lk = det.query_features(strong, h0)
  assert lk.detection is not None and lk.detection.match == 2
  assert lk.detection.score == pytest.approx(1 / np.sqrt(1 + 0.09), abs=1e-5)
  assert lk.detection.verified is None


def test_exclusion_window_and_frame_ids(encoder):
  d_low, d_high = encoder.dims
  det = make(encoder, exclude=3, alpha=0.5, gamma=0.5, beta=-1.0)
  h = basis(d_high, 0)
  found = []
  for i in range(6):                   # all identical frames: every allowed frame matches
    lk = det.add_features(basis(d_low, 0), h, t=100 + 10 * i)
    found.append(lk.detection)
  assert found[:3] == [None, None, None]     # frames 0-2 have no frame j <= i - 3
  assert [d.query for d in found[3:]] == [130, 140, 150]
  for i, d in zip(range(3, 6), found[3:]):
    assert d.match <= 100 + 10 * (i - 3)     # frame ids of frames older than the window
  with pytest.raises(LcdError, match="must increase"):
    det.add_features(basis(d_low, 0), h, t=150)


def test_temporal_consistency_needs_k_agreeing_queries(encoder):
  d_low, d_high = encoder.dims
  det = make(encoder, consistency=3, consistency_tol=1, alpha=0.8, gamma=0.9)
  _scene(encoder, det)
  h = lambda j: basis(d_high, 0 if j < 5 else 1)
  q = lambda j: det.query_features(basis(d_low, j), h(j)).detection
  assert q(1) is None and q(2) is None          # streak 1, 2
  assert q(3) is not None                       # third agreeing query (|3 - 2| <= 1)
  assert q(4) is not None                       # keeps going
  assert q(8) is None                           # jump of 4 frames: streak restarts
  assert q(9) is None
  assert q(9) is not None                       # |9 - 9| <= 1: third in a row
  det.query_features(basis(d_low, 0), basis(d_high, 5))   # no candidate: streak broken
  assert q(9) is None


def test_single_stage_mode_searches_every_frame(encoder):
  d_low, d_high = encoder.dims
  det = make(encoder, mode="single", gamma=0.9)
  _scene(encoder, det)
  lk = det.query_features(basis(d_low, 7), basis(d_high, 3))   # high matches no key frame
  assert lk.detection is not None and lk.detection.match == 7


def test_add_streams_images_end_to_end(encoder):
  rng = np.random.default_rng(0)
  frames = rng.integers(0, 255, (12, 20, 40), dtype=np.uint8)
  det = make(encoder, exclude=5, alpha=-1.0, gamma=-1.0)
  out = [det.add(f) for f in frames]
  assert out[:5] == [None] * 5
  assert all(d is not None and 0 <= d.match <= d.query - 5 for d in out[5:])
  assert len(det) == 12 and det.n_keyframes >= 1
  with pytest.raises(LcdError, match="grey"):
    det.add(np.zeros((2, 20, 40), np.uint8))


@pytest.mark.parametrize("mode,center,exclude", [("two_tier", "none", 1), ("two_tier", "mean", 3), ("single", "mean", 1)])
def test_add_equals_add_features_of_the_frames_encodings(encoder, mode, center, exclude, tmp_path):
  # add() queues the first-stage search on the device and stores each frame during the next
  # frame's encoding; what it reports and stores must equal the plain feature path's.
  rng = np.random.default_rng(3)
  base = rng.integers(0, 255, (5, 20, 40)).astype(np.float32)
  frames = np.clip(base[np.arange(30) % 5] + rng.normal(0, 12, (30, 20, 40)), 0, 255).astype(np.uint8)
  cfg = dict(mode=mode, center=center, exclude=exclude, center_frames=4, alpha=0.2, beta=0.95, gamma=0.3)
  a, b = make(encoder, **cfg), make(encoder, **cfg)
  got, want = [], []
  for i, f in enumerate(frames):
    got.append(a.add(f, t=10 * i))
    want.append(b.add_features(*encoder.one(f), t=10 * i, shifted_low=b.shifted_descriptors(f)).detection)
    if i == 17:   # saving or reading the map in between sees every frame
      a.save(str(tmp_path / "a.npz"))
      assert len(a) == len(b) == 18 and a.n_keyframes == b.n_keyframes
  # Scores of a device search use the query centred on the device: equal to float32 rounding.
  key = lambda ds: [None if d is None else (d.query, d.match, d.verified, round(d.score, 5)) for d in ds]
  assert key(got) == key(want) and sum(d is not None for d in got) >= 5
  np.testing.assert_array_equal(a.keyframes, b.keyframes)
  np.testing.assert_array_equal(a.frame_ids, b.frame_ids)
  np.testing.assert_allclose(a.state.low.view, b.state.low.view, rtol=0, atol=1e-6)
  resumed = load_map(str(tmp_path / "a.npz"), encoder)
  assert len(resumed) == 18
  assert key([resumed.add(f, t=10 * i) for i, f in enumerate(frames[18:], 18)]) == key(got[18:])


def test_cross_traversal_insert_then_query(encoder):
  from lcd_jax.detector import run_sequence
  rng = np.random.default_rng(1)
  db = rng.integers(0, 255, (8, 16, 32), dtype=np.uint8)
  det = make(encoder, alpha=-1.0, gamma=0.99, beta=1.0)   # every frame a key frame
  cand, score = run_sequence(det, db, db[::-1].copy(), progress=False)
  np.testing.assert_array_equal(cand, np.arange(8)[::-1])      # each query finds its own frame
  assert np.all(score > 0.99)
  # Mode sequence: queries of another traversal use the longest automatic length, or the config's.
  from lcd_jax.detector.evaluate import process_sequence
  for length, used in ((0, 15), (4, 4)):
    det = make(encoder, mode="sequence", sequence=length, threshold=-100.0, center="none",
               **{"geometric.enabled": False})
    r = process_sequence(det, db, db[::-1].copy(), progress=False)
    assert r.sequence == used == det.sequence_length(in_sequence=False)


def test_geometric_verification_accepts_same_scene_rejects_other():
  from lcd_jax.geometry import GeometricParams, verify_pair
  rng = np.random.default_rng(0)
  import cv2
  scene = (np.clip(cv2.resize(rng.random((24, 48)).astype(np.float32), (192, 96)), 0, 1) * 255).astype(np.uint8)
  scene = cv2.GaussianBlur(scene, (3, 3), 0)
  shifted = np.roll(scene, 6, axis=1)
  other = (np.clip(cv2.resize(rng.random((24, 48)).astype(np.float32), (192, 96)), 0, 1) * 255).astype(np.uint8)
  same = verify_pair(scene, shifted, GeometricParams(min_inliers=12))
  diff = verify_pair(scene, other, GeometricParams(min_inliers=12))
  assert same.verified and same.inliers >= 12
  assert not diff.verified and diff.inliers < same.inliers


def test_geometric_flag_and_required(encoder):
  rng = np.random.default_rng(2)
  frames = rng.integers(0, 255, (6, 16, 32), dtype=np.uint8)
  small = {"geometric.enabled": True, "geometric.min_inliers": 10_000, "geometric.min_source_height": 8}
  det = make(encoder, exclude=1, alpha=-1.0, gamma=-1.0, beta=-1.0, **small)
  out = [det.add(f) for f in frames]
  assert all(d.verified is False for d in out[1:])
  det = make(encoder, exclude=1, alpha=-1.0, gamma=-1.0, beta=-1.0, **small, **{"geometric.required": True})
  assert all(det.add(f) is None for f in frames)
  # Frames under min_source_height (48 by default) are reported unverified, with the reason recorded.
  det = make(encoder, exclude=1, alpha=-1.0, gamma=-1.0, beta=-1.0, **{"geometric.enabled": True})
  out = [det.add(f) for f in frames]
  assert all(d.verified is None for d in out[1:]) and "16 pixels high" in det.geometry_skipped


def _stream(det, lows, highs, start, stop):
  return [det.add_features(lows[i], highs[i], t=i).detection for i in range(start, stop)]


def _smooth_walk(rng, n, dim, k=6):
  """n unit vectors along a smooth random curve (consecutive frames similar)."""
  A = rng.standard_normal((dim, 2 * k))
  w = rng.uniform(0.05, 0.3, k)
  i = np.arange(n)[:, None]
  basis_NxK = np.concatenate([np.cos(w * i), np.sin(w * i)], axis=1)
  z = basis_NxK @ A.T
  return z / np.linalg.norm(z, axis=1, keepdims=True)


# Thresholds for `_revisited_route`'s 60 frames.
ROUTE_CFG = dict(exclude=5, alpha=0.9, beta=0.9, gamma=0.95, consistency=2)


def _revisited_route(encoder, seed):
  """(lows, highs): a smooth route of 30 frames, then frames 30.. drive frames 0.. again with a
  little noise."""
  rng = np.random.default_rng(seed)
  d_low, d_high = encoder.dims
  lows, highs = _smooth_walk(rng, 30, d_low), _smooth_walk(rng, 30, d_high)
  noisy = lambda z: np.stack([unit(v) for v in z + 0.02 * rng.standard_normal(z.shape)])
  return np.concatenate([lows, noisy(lows)]), np.concatenate([highs, noisy(highs)])


def test_save_load_round_trip_resumes_identically(encoder, tmp_path):
  lows, highs = _revisited_route(encoder, 3)
  cfg = ROUTE_CFG
  ref = make(encoder, **cfg)
  expected = _stream(ref, lows, highs, 0, 60)
  assert 10 < sum(d is not None for d in expected[30:]) and 5 < ref.n_keyframes < 30
  assert all(abs(d.match - (d.query - 30)) <= 2 for d in expected[30:] if d is not None)

  det = make(encoder, **cfg)
  first = _stream(det, lows, highs, 0, 40)
  path = str(tmp_path / "map.npz")
  det.save(path)
  resumed = load_map(path, encoder)
  assert len(resumed) == 40 and resumed.n_keyframes == det.n_keyframes
  np.testing.assert_array_equal(resumed.keyframes, det.keyframes)
  assert float(resumed.config.gamma) == 0.95
  rest = _stream(resumed, lows, highs, 40, 60)
  assert first + rest == expected                  # same detections as the uninterrupted run
  again = LoopDetector.load(path, encoder, config_overrides={"gamma": 0.97})
  assert float(again.config.gamma) == 0.97


def test_data_h_storage_dtype_and_maps_across_dtypes_and_versions(encoder, tmp_path):
  """Data(H) is int8 by default and saved as such; a map resumes under another Data(H) dtype
  (dequantised), and a version-1 map (float32 Data(H)) still loads."""
  import json
  lows, highs = _revisited_route(encoder, 5)
  cfg = ROUTE_CFG
  expected = _stream(make(encoder, **cfg), lows, highs, 0, 60)
  assert sum(d is not None for d in expected) > 10
  det = make(encoder, **cfg)
  assert det._high_index.dtype == "int8"
  _stream(det, lows, highs, 0, 40)
  path = str(tmp_path / "map.npz")
  det.save(path)
  with np.load(path) as z:
    assert z["high"].dtype == np.int8 and z["high_scales"].shape == (det.n_keyframes,)
  as_f32 = load_map(path, encoder, config_overrides={"data_h_dtype": "float32"})
  assert as_f32._high_index.dtype == "float32"
  assert _stream(as_f32, lows, highs, 40, 60) == expected[40:]
  # A version-1 file: float32 Data(H), no scales.
  f32 = make(encoder, data_h_dtype="float32", **cfg)
  _stream(f32, lows, highs, 0, 40)
  f32.save(path)
  with np.load(path) as z:
    arrays = {k: z[k] for k in z.files}
  header = json.loads(str(arrays.pop("header")))
  header["version"] = 1
  header["config"].pop("data_h_dtype")
  np.savez(path, header=np.array(json.dumps(header)), **arrays)
  old = load_map(path, encoder)
  assert old._high_index.dtype == "int8" and old.n_keyframes == f32.n_keyframes
  assert _stream(old, lows, highs, 40, 60) == expected[40:]
  from lcd_jax.index import quantize
  arrays["high"] = quantize(arrays["high"], "int8")[0]              # int8 rows without their scales
  header["version"] = 2
  np.savez(path, header=np.array(json.dumps(header)), **arrays)
  with pytest.raises(LcdError, match="no per-row scales"):
    load_map(path, encoder)


def test_a_version_2_map_pending_a_reference_compares_with_its_key_frame(encoder, tmp_path):
  """Version 2 kept the previous reference while one was pending; it loads with the key frame's row."""
  import json
  d_low, d_high = encoder.dims
  h = basis(d_high, 0)
  a, b = basis(d_low, 0), basis(d_low, 1)
  det = make(encoder, beta=0.5)
  for lo in (a, a, b):                       # key frame, reference, key frame: a reference is pending
    det.insert_features(lo, h)
  path = str(tmp_path / "map.npz")
  det.save(path)
  with np.load(path) as z:
    arrays = {k: z[k] for k in z.files}
  header = json.loads(str(arrays.pop("header")))
  assert header["version"] == mapstore.VERSION and header["ref_pending"]
  np.testing.assert_allclose(arrays["ref"], b, atol=1e-6)
  header["version"], arrays["ref"] = 2, a    # what version 2 wrote: the reference before
  np.savez(path, header=np.array(json.dumps(header)), **arrays)
  old = load_map(path, encoder)
  np.testing.assert_allclose(old.state.ref, b, atol=1e-6)
  old.insert_features(a, h)                  # sim 0 to key frame 2 -> key frame
  np.testing.assert_array_equal(old.keyframes, [0, 2, 3])


def test_save_during_warmup_keeps_the_held_back_frames(encoder, tmp_path):
  rng = np.random.default_rng(4)
  d_low, d_high = encoder.dims
  lows, highs = _smooth_walk(rng, 40, d_low), _smooth_walk(rng, 40, d_high)
  cfg = dict(exclude=12, alpha=-1.0, beta=0.9, gamma=-1.0, center="mean", center_frames=10)
  ref = make(encoder, **cfg)
  expected = _stream(ref, lows, highs, 0, 40)
  assert sum(d is not None for d in expected) >= 5
  det = make(encoder, **cfg)
  _stream(det, lows, highs, 0, 6)
  det.save(str(tmp_path / "warm.npz"))
  resumed = load_map(str(tmp_path / "warm.npz"), encoder)
  assert len(resumed) == 6 and resumed.center is None
  assert _stream(resumed, lows, highs, 6, 40) == expected[6:]
  np.testing.assert_allclose(resumed.center[0], ref.center[0])


def test_crash_during_save_keeps_previous_map(encoder, tmp_path, monkeypatch):
  d_low, d_high = encoder.dims
  det = make(encoder)
  _scene(encoder, det)
  path = str(tmp_path / "map.npz")
  det.save(path)
  before = open(path, "rb").read()
  for i in range(10, 20):
    det.insert_features(basis(d_low, i % d_low), basis(d_high, i))

  def crash(*a, **k):
    raise OSError("disk full (simulated)")
  for target in ("fsync", "replace"):   # mid-write (temp file written, not flushed) and at the rename
    with monkeypatch.context() as m:
      m.setattr(os, target, crash)
      with pytest.raises(OSError, match="simulated"):
        det.save(path)
    assert open(path, "rb").read() == before
    assert sorted(os.listdir(tmp_path)) == ["map.npz"]     # no temp file left behind
    assert len(load_map(path, encoder)) == 10
  det.save(path)
  assert len(load_map(path, encoder)) == 20


def test_map_from_another_model_or_garbage_is_refused(encoder, tmp_path):
  det = make(encoder)
  _scene(encoder, det)
  path = str(tmp_path / "map.npz")
  det.save(path)
  module = encoder.module
  other = jax.jit(module.init)(jax.random.key(1), np.zeros((1,) + SIZE + (1,), np.float32))
  with pytest.raises(LcdError, match="different model"):
    load_map(path, (module, other))
  bad = tmp_path / "bad.npz"
  bad.write_bytes(b"not a zip")
  with pytest.raises(LcdError, match="not a readable map"):
    load_map(str(bad), encoder)
  with pytest.raises(LcdError, match="no such map"):
    load_map(str(tmp_path / "missing.npz"), encoder)


def test_bad_config_is_one_line_error(encoder):
  with pytest.raises(LcdError, match="alpha"):
    make(encoder, alpha=1.5)
  with pytest.raises(LcdError, match="data_h_dtype"):
    make(encoder, data_h_dtype="int4")
  with pytest.raises(LcdError, match="exclusion"):
    make(encoder, exclude=0)
  with pytest.raises(LcdError, match="mask"):
    make(encoder, mask="bogus")


def test_measure_latency_reports_percentiles(encoder):
  from lcd_jax.detector import measure_latency
  det = make(encoder)
  out = measure_latency(det, n_map=300, n_queries=20, warmup=3)
  assert 0 < out["p50_ms"] <= out["p95_ms"]
  assert out["n_map"] == 300 and out["n_keyframes"] >= 60


SEQ_WORLD = "synthetic:frames=160,seed=0,blocks=2,loops=2,speed=0.5,size=48x96,exclude=20"


@pytest.fixture(scope="module")
def seq_world():
  from lcd_jax.data.specs import load_dataset
  return load_dataset(SEQ_WORLD)


def test_sequence_mode_equals_offline_sequence_and_verification(encoder, seq_world):
  """The online default pipeline (row, shift search, sequence, top-k re-rank by ORB and the local block
  check) picks the same candidate with the same score as `lcd eval --shift 2 --seq 5 --verify 3` on
  the same descriptors."""
  from lcd_jax.detector.evaluate import process_sequence
  from lcd_jax.eval import runner
  from lcd_jax.eval.baselines import query_images
  from lcd_jax.eval.sequence import expected_best
  cfg = {"mode": "sequence", "center": "none", "exclude": 20, "sequence": 5, "verify_top_k": 3, "threshold": -1e9,
         "size_correction": False, "shift_steps": 2}
  det = LoopDetector(cfg, encoder)
  online = process_sequence(det, seq_world.frames, progress=False)
  low, _ = encoder.many(seq_world.frames)
  method = runner.Method("encoder", lambda ds: encoder.many(query_images(ds))[0] @ low.T)
  S = runner.shift_searched(method, seq_world, low @ low.T, 2)
  assert np.all(S >= low @ low.T - 1e-6) and np.mean(S > low @ low.T + 1e-6) > 0.1   # the shifts won somewhere
  res, Z, skipped = runner.staged_result(S, seq_world, runner.Stages(seq=5, verify=3, size_correction=False),
                                         verbose=False)
  assert skipped is None and det.geometry_skipped is None
  ok = res["candidates"] >= 0
  assert ok.sum() > 100
  np.testing.assert_array_equal(online.raw_candidates, res["candidates"])
  np.testing.assert_allclose(online.raw_scores[ok], res["scores"][ok], rtol=0, atol=1e-4)
  assert np.all(online.candidates == online.raw_candidates)     # threshold -1e9: every best match is reported
  # The size correction lowers each query's scores by the expected best of its row, nothing else.
  corrected = process_sequence(LoopDetector({**cfg, "size_correction": True}, encoder), seq_world.frames,
                               progress=False)
  np.testing.assert_array_equal(corrected.raw_candidates, online.raw_candidates)
  offsets = np.array([expected_best(z[np.isfinite(z)]) for z in Z[ok]])
  assert np.median(offsets) > 0.5
  np.testing.assert_allclose(corrected.raw_scores[ok], online.raw_scores[ok] - offsets, rtol=0, atol=1e-4)
  # ... and equals the staged rows with the same correction (`lcd eval --shift --seq --verify`, the default).
  res_c, _, _ = runner.staged_result(S, seq_world, runner.Stages(seq=5, verify=3), verbose=False)
  np.testing.assert_array_equal(corrected.raw_candidates, res_c["candidates"])
  np.testing.assert_allclose(corrected.raw_scores[ok], res_c["scores"][ok], rtol=0, atol=1e-4)


def test_detector_metrics_rank_every_query_and_report_the_operating_point(encoder, seq_world):
  """The detector row ranks every query's best match (PROTOCOL.md's sweep, as `lcd eval --seq --verify`
  does) and reports the loops declared at its threshold beside it."""
  from lcd_jax.detector.evaluate import evaluate_result, metrics_row, process_sequence
  from lcd_jax.eval import protocol, runner
  det = LoopDetector({"mode": "sequence", "center": "none", "exclude": 20, "sequence": 5, "verify_top_k": 3,
                      "threshold": 2.5, "size_correction": False, "shift_steps": 0}, encoder)
  result = process_sequence(det, seq_world.frames, progress=False)
  m = evaluate_result(result, seq_world, exclude=20, curve=True)
  low, _ = encoder.many(seq_world.frames)
  staged, _, _ = runner.staged_result(low @ low.T, seq_world, runner.Stages(seq=5, verify=3, size_correction=False),
                                      verbose=False)
  declared = result.candidates >= 0
  assert 0 < declared.sum() < (result.raw_candidates >= 0).sum()   # the threshold drops some best matches
  assert m["r_at_1"] == pytest.approx(staged["r_at_1"]) and m["ap"] == pytest.approx(staged["ap"], abs=1e-3)
  gt = np.tril(seq_world.gt, -1)
  tp = protocol.true_positive_mask(result.candidates, gt, seq_world.tolerance)
  assert m["precision"] == pytest.approx(tp.sum() / declared.sum())
  assert m["recall"] == pytest.approx(tp.sum() / gt.any(1).sum()) == pytest.approx(m["reported_r_at_1"])
  assert m["reported_ap"] <= m["recall"] + 1e-9 < m["r_at_1"]     # the reported curve stops at the threshold
  row = metrics_row(m, det)
  assert row["method"] == "detector" and row["threshold"] == 2.5 and row["n_declared"] == int(declared.sum())
  assert m["ranking"]["ap"] == m["ap"] and len(m["ranking"]["recall"]) > 1


def test_sequence_mode_resumes_from_a_saved_map_identically(encoder, seq_world, tmp_path):
  """The last queries' rows travel with the map: a resumed stream reports what an unbroken one does."""
  cfg = {"mode": "sequence", "center": "none", "exclude": 20, "sequence": 6, "threshold": 1.0}
  low, high = encoder.many(seq_world.frames)
  frames = seq_world.frames

  def stream(det, lo, hi):
    return [det.add_features(low[i], high[i], t=i, image=frames[i]).detection for i in range(lo, hi)]

  key = lambda ds: [None if d is None else (d.query, d.match, d.verified, round(d.score, 5)) for d in ds]
  expected = stream(LoopDetector(cfg, encoder), 0, 160)
  assert sum(d is not None for d in expected) >= 5
  det = LoopDetector(cfg, encoder)
  first = stream(det, 0, 90)
  det.save(str(tmp_path / "map.npz"))
  resumed = load_map(str(tmp_path / "map.npz"), encoder)
  assert key(first + stream(resumed, 90, 160)) == key(expected)


def test_the_local_block_check_is_off_across_traversals_online_and_offline(encoder, seq_world):
  """Two traversals of ORB-sized frames: a local weight of 3 or 0 scores them alike, in the detector
  and in `lcd eval`'s re-rank; within one sequence it moves the scores."""
  import dataclasses
  from lcd_jax.data.dataset import CROSS_TRAVERSAL
  from lcd_jax.detector.evaluate import process_sequence
  from lcd_jax.eval import runner
  db, queries = seq_world.frames[:60], seq_world.frames[60:120]
  runs = {}
  for weight in (0.0, 3.0):
    det = LoopDetector({"mode": "sequence", "center": "none", "exclude": 20, "sequence": 5, "verify_top_k": 3,
                        "threshold": -1e9, "shift_steps": 0, "local_weight": weight}, encoder)
    runs[weight] = (process_sequence(det, db, queries, progress=False), process_sequence(
        LoopDetector(det.config, encoder), seq_world.frames, progress=False))
  across, within = zip(*runs.values())
  np.testing.assert_array_equal(across[0].raw_scores, across[1].raw_scores)
  ok = np.isfinite(within[0].raw_scores)
  assert np.abs(within[1].raw_scores[ok] - within[0].raw_scores[ok]).max() > 0.05
  cross = dataclasses.replace(seq_world, protocol=CROSS_TRAVERSAL, frames=db, queries=queries, exclude=0,
                              gt=np.eye(60, dtype=bool))
  low_db, _ = encoder.many(db)
  low_q, _ = encoder.many(queries)
  rows = [runner.staged_result(low_q @ low_db.T, cross, runner.Stages(verify=3, local_weight=w), verbose=False)[0]
          for w in (0.0, 3.0)]
  np.testing.assert_array_equal(rows[0]["scores"], rows[1]["scores"])
