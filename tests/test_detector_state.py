"""The detector's state and its pure steps (lcd_jax/detector/state.py): a step leaves the state it
was given as it was, the steps without any index equal `LoopDetector` (which hands them its
indexes' hits), and a state survives the map file's arrays."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from lcd_jax.detector import LoopDetector
from lcd_jax.errors import LcdError
from lcd_jax.detector import auto_length
from lcd_jax.detector import mapstore
from lcd_jax.detector import state as S
from tests.test_detector import ROUTE_CFG, _revisited_route, encoder, make  # noqa: F401 (fixture)


def test_rows_share_a_buffer_but_never_change_an_older_value():
  a = S.Rows.empty((2,), capacity=2)
  b = a.append([1, 2])
  c = b.append([3, 4])
  d = c.append([5, 6])                     # grows past the capacity: a new buffer
  assert (a.n, b.n, c.n, d.n) == (0, 1, 2, 3) and b.buffer is c.buffer and d.buffer is not c.buffer
  np.testing.assert_array_equal(d.view, [[1, 2], [3, 4], [5, 6]])
  other = b.append([9, 9])                 # b appended to twice: a copy, so c still reads [3, 4]
  np.testing.assert_array_equal(c.view, [[1, 2], [3, 4]])
  np.testing.assert_array_equal(other.view, [[1, 2], [9, 9]])
  frames = S.Rows.empty((), object).append(None).append(np.zeros((2, 2), np.uint8))
  assert frames.view[0] is None and frames.view[1].shape == (2, 2)


def _snapshot(state: S.DetectorState) -> dict:
  out = {}
  for f in dataclasses.fields(state):
    v = getattr(state, f.name)
    out[f.name] = v.view.copy() if isinstance(v, S.Rows) else v
  return out


def _same(a: dict, b: dict) -> bool:
  for k in a:
    x, y = a[k], b[k]
    if isinstance(x, np.ndarray) and x.dtype != object:
      if not np.array_equal(x, y):
        return False
    elif isinstance(x, tuple) and x and isinstance(x[0], np.ndarray):
      if len(x) != len(y) or not all(np.array_equal(p, q) for p, q in zip(x, y)):
        return False
    elif isinstance(x, np.ndarray):
      if len(x) != len(y) or any(p is not q for p, q in zip(x, y)):
        return False
    elif not (x is y or x == y):
      return False
  return True


@pytest.mark.parametrize("mode", ["two_tier", "sequence"])
def test_steps_are_pure_and_equal_the_detector(encoder, mode):
  """Streaming the route through the pure steps (no index, no encoder) gives the detector's
  lookups; each step leaves its input state unchanged; an old state can be stepped again."""
  lows, highs = _revisited_route(encoder, 5)
  overrides = dict(ROUTE_CFG, mode=mode, data_h_dtype="float32", threshold=-100.0, center="mean", center_frames=6)
  det = make(encoder, **overrides)
  params = det.params
  state = S.empty(params, *encoder.dims)
  states, found = [], []
  for i in range(len(lows)):
    before = _snapshot(state)
    new, lk = S.add(params, state, lows[i], highs[i], t=i)
    assert _same(before, _snapshot(state)), f"step {i} changed the state it was given"
    states.append(state)
    state = new
    found.append(lk)
  want = [det.add_features(lows[i], highs[i], t=i) for i in range(len(lows))]
  key = lambda lks: [(lk.match, round(lk.score, 4), None if lk.detection is None else lk.detection.match)
                     for lk in lks]
  assert key(found) == key(want) and sum(lk.detection is not None for lk in want) >= 5
  np.testing.assert_array_equal(state.keyframes.view, det.state.keyframes.view)
  # Stepping an older state again gives the same lookup as the first time, and leaves the newer states alone.
  last = _snapshot(state)
  again, lk = S.add(params, states[40], lows[40], highs[40], t=40)
  assert key([lk]) == key([found[40]]) and _same(last, _snapshot(state))


def test_state_survives_the_map_arrays(encoder):
  """mapstore.to_arrays / from_arrays: the restored state continues the stream exactly (warm-up frames,
  sequence rows, int8 Data(H) with its scales included)."""
  lows, highs = _revisited_route(encoder, 3)
  det = make(encoder, **dict(ROUTE_CFG, mode="sequence", threshold=1.0, center="mean", center_frames=8))
  params = det.params
  state = S.empty(params, *encoder.dims)
  for i in range(5):   # still warming up: the frames are pending
    state, _ = S.add(params, state, lows[i], highs[i], t=i)
  header, arrays = mapstore.to_arrays(state)
  assert header["n_pending"] == 5
  restored = mapstore.from_arrays(params, header, arrays, "mem", *encoder.dims)
  a, b = state, restored
  for i in range(5, 40):
    a, la = S.add(params, a, lows[i], highs[i], t=i)
    b, lb = S.add(params, b, lows[i], highs[i], t=i)
    assert (la.match, la.score) == (lb.match, lb.score)
  header, arrays = mapstore.to_arrays(a)
  assert arrays["high"].dtype == np.int8 and arrays["high_scales"].shape == (a.n_keyframes,)
  assert len(arrays["rows_sequence_lengths"]) == params.history_length
  assert len(header["change_1"]) == len(header["change_lag"]) == 40 - auto_length.CHANGE_LAG   # picks the length
  c = mapstore.from_arrays(params, header, arrays, "mem", *encoder.dims)
  for i in range(40, 60):
    a, la = S.add(params, a, lows[i], highs[i], t=i)
    c, lc = S.add(params, c, lows[i], highs[i], t=i)
    assert (la.match, la.score) == (lc.match, lc.score)


def test_detector_state_is_the_state_after_every_stored_frame(encoder):
  lows, highs = _revisited_route(encoder, 2)
  det = LoopDetector(dict(ROUTE_CFG, center="none"), encoder)
  det.add_features(lows[0], highs[0])
  assert det.state.low.n == 1 and det.state.n_queries == 1
  det.insert_features(lows[1], highs[1])
  assert det.state.low.n == 2 and det.state.t.view.tolist() == [0, 1]


def _images(n, seed=0):
  rng = np.random.default_rng(seed)
  base = rng.integers(0, 255, (6, 64, 96), dtype=np.uint8)
  return [base[i % 6].copy() for i in range(n)]   # a place every 6 frames: ORB finds matches


def test_candidates_without_a_stored_frame_are_not_verified(encoder):
  """A frame stored without its image (features only) can still be a candidate: it is scored
  unverified instead of crashing the check."""
  images = _images(20)
  det = LoopDetector(dict(ROUTE_CFG, exclude=3, center="none", threshold=-100.0), encoder)
  for i, im in enumerate(images):
    low, high = encoder.one(im)
    det.add_features(low, high, t=i, image=None if i == 7 else im)
  assert det.state.images.view[7] is None and det.state.low.n == 20


def test_one_orb_cache_serves_several_lines_of_states(encoder):
  """Two branches from one state store different frames at index 6; a cache shared by both gives
  each branch the features of its own frame 6."""
  from lcd_jax import geometry
  images = _images(7, seed=1)
  other = np.random.default_rng(9).integers(0, 255, (64, 96), dtype=np.uint8)
  det = LoopDetector(dict(ROUTE_CFG, exclude=3, center="none", threshold=-100.0), encoder)
  params = det.params
  state = S.empty(params, *encoder.dims)
  shared = S.FrameFeatures(params.geometry)
  for i in range(6):
    state, _ = S.add(params, state, *encoder.one(images[i]), t=i, image=images[i], frame_features=shared)
  branch_b, _ = S.add(params, state, *encoder.one(images[6]), t=6, image=images[6], frame_features=shared)
  branch_a, _ = S.add(params, state, *encoder.one(other), t=6, image=other, frame_features=shared)   # the last one kept
  for branch, image in ((branch_b, images[6]), (branch_a, other)):
    want = geometry.orb_features(image, params.geometry)
    np.testing.assert_array_equal(shared.of_frame(branch, 6).descriptors, want.descriptors)


def test_mean_during_warm_up_and_a_forced_first_frame(encoder):
  lows, highs = _revisited_route(encoder, 4)
  det = LoopDetector(dict(ROUTE_CFG, center="mean", center_frames=5), encoder)
  det.add_features(lows[0], highs[0])
  with pytest.raises(LcdError, match="warm-up frames are waiting"):
    det.set_center(lows[0], highs[0])
  det = LoopDetector(dict(ROUTE_CFG, center="none"), encoder)
  det.insert_features(lows[0], highs[0], keyframe=False)   # no key frame, so no reference yet
  det.insert_features(lows[1], highs[1])
  det.insert_features(lows[20], highs[20])
  assert det.state.low.n == 3 and det.state.ref is not None


def test_a_map_loaded_with_another_data_h_is_a_one_line_error(encoder, tmp_path):
  from lcd_jax.detector import load_map
  lows, highs = _revisited_route(encoder, 6)
  det = LoopDetector(dict(ROUTE_CFG, center="none", data_h="low"), encoder)
  for i in range(8):
    det.add_features(lows[i], highs[i])
  path = str(tmp_path / "map.npz")
  det.save(path)
  with pytest.raises(LcdError, match="load it with the data_h it was built with") as e:
    load_map(path, encoder, config_overrides={"data_h": "high"})
  assert len(str(e.value).splitlines()) == 1 and path in str(e.value)


def test_auto_length_follows_how_fast_the_frames_change():
  """sequence = 0: a stream whose neighbouring frames are alike gets the longest trajectories and
  the same route 8x sparser the shortest; the last CHANGE_FRAMES frames decide, and a fixed
  length ignores the changes."""
  from lcd_jax.detector.config import default_config
  from tests.test_sequence import _smooth_walk
  route = _smooth_walk(np.random.default_rng(0), 8 * 120, 16).astype(np.float32)
  c = default_config()
  c.update(sequence=0, center="none", exclude=5, shift_steps=0, threshold=2.0)
  c.geometric.enabled = False
  params = S.DetectorParams.of(c)

  def stream(frames, p):
    state, lengths = S.empty(p, 16, 16), []
    for i, z in enumerate(frames):
      state, found = S.add(p, state, z, z, t=i)
      lengths.append(found.sequence)
    return state, lengths

  dense, lengths = stream(route[:120], params)
  assert S.sequence_length(params, dense) == auto_length.AUTO_LENGTHS[0] == lengths[-1]
  assert len(dense.change_1) == auto_length.CHANGE_FRAMES
  sparse, lengths = stream(route[::8], params)
  assert S.sequence_length(params, sparse) == auto_length.AUTO_LENGTHS[-1] == lengths[-1]
  fixed = S.DetectorParams.of(_with(c, sequence=8))
  state, lengths = stream(route[::8], fixed)
  assert set(lengths) == {8} and state.change_1 == ()
  assert S.sequence_length(params, S.empty(params, 16, 16), in_sequence=False) == auto_length.AUTO_LENGTHS[0]


def _with(config, **changes):
  c = config.copy_and_resolve_references()
  c.update(**changes)
  return c



def test_a_camera_that_idles_first_gets_its_length_once_it_moves():
  """The change ratio slides over the last CHANGE_FRAMES frames: frames that differ only by noise
  (ratio near 1) pick the shortest length, and the same stream once it drives slowly the longest."""
  from lcd_jax.detector.config import default_config
  from tests.test_sequence import _smooth_walk
  rng = np.random.default_rng(1)
  route = _smooth_walk(rng, 300, 16).astype(np.float32)
  idle = route[0] + 0.02 * rng.standard_normal((60, 16)).astype(np.float32)
  c = default_config()
  c.update(sequence=0, center="none", exclude=5, shift_steps=0)
  c.geometric.enabled = False
  params = S.DetectorParams.of(c)
  state = S.empty(params, 16, 16)
  for i, z in enumerate(np.concatenate([idle, route])):
    state, _ = S.add(params, state, z / np.linalg.norm(z), z / np.linalg.norm(z), t=i)
    if i == len(idle) - 1:
      assert S.sequence_length(params, state) == auto_length.AUTO_LENGTHS[-1]
  assert S.sequence_length(params, state) == auto_length.AUTO_LENGTHS[0]
  assert len(state.change_1) == len(state.change_lag) == auto_length.CHANGE_FRAMES


@pytest.mark.parametrize("mode", ["single", "sequence"])
def test_queries_of_another_traversal_are_centred_on_their_own_running_mean(encoder, mode):
  """A condition that adds one vector to every query (night, winter) hides the places when the
  queries are centred on the map's mean; on the queries' running mean they are found again. The
  pure steps equal the detector, and the running sums survive the map file."""
  d_low, d_high = encoder.dims
  rng = np.random.default_rng(0)
  places_low, places_high = rng.standard_normal((10, d_low)), rng.standard_normal((10, d_high))
  shift_low, shift_high = 1.5 * rng.standard_normal(d_low), 1.5 * rng.standard_normal(d_high)
  order = np.tile(np.arange(10), 3)
  noise = lambda d: 0.05 * rng.standard_normal((len(order), d))
  q_low, q_high = places_low[order] + shift_low + noise(d_low), places_high[order] + shift_high + noise(d_high)
  det = LoopDetector(dict(ROUTE_CFG, mode=mode, center="mean", gamma=-1.0, consistency=1, sequence=1,
                          shift_steps=0, threshold=-100.0, data_h="low", **{"geometric.enabled": False}), encoder)
  det.set_center(places_low.mean(0), places_high.mean(0))
  for i in range(10):
    det.insert_features(places_low[i], places_high[i], t=i)
  params, state = det.params, det.state
  on_map_mean = lambda z: (z - places_low.mean(0)) / np.linalg.norm(z - places_low.mean(0), axis=1, keepdims=True)
  stored = det.state.low.view
  assert (np.argmax(on_map_mean(q_low) @ stored.T, 1) == order).mean() < 0.5   # the condition hides the places
  matches, saved = [], None
  for i in range(len(order)):
    lk = det.query_features(q_low[i], q_high[i], query_t=i)
    state, pure = S.query(params, state, q_low[i], q_high[i], max_frame=9, query_t=i, in_sequence=False)
    assert pure.match == lk.match and pure.score == pytest.approx(lk.score, abs=1e-4)
    matches.append(lk.match)
    if i == 14:
      saved = mapstore.to_arrays(state)
  assert (np.array(matches[20:]) == order[20:]).all()
  assert state.query_sums[2] == len(order)
  np.testing.assert_allclose(S.query_mean(params, S.with_query(params, state, q_low[0], q_high[0]))[0],
                             (q_low.sum(0) + q_low[0] + 10 * places_low.mean(0)) / (len(order) + 11), rtol=1e-5)
  fresh = S.new_query_traversal(state)   # another traversal's queries: a running mean of their own
  assert fresh.query_sums is None and fresh.query_history == () and fresh.low is state.low
  restored = mapstore.from_arrays(params, *saved, "mem", d_low, d_high)
  for i in range(15, len(order)):
    restored, lk = S.query(params, restored, q_low[i], q_high[i], max_frame=9, query_t=i, in_sequence=False)
    assert lk.match == matches[i]
