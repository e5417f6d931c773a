"""Bags of binary words (lcd_jax/words.py) and the detector's word row (detector/word_row.py)."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from lcd_jax import geometry, words
from lcd_jax.detector import LoopDetector, load_map, word_row
from lcd_jax.detector.encoder import FeatureEncoder
from lcd_jax.errors import LcdError
from lcd_jax.models.deconvnet import DeconvNetAE


def test_hamming_kmedians_recovers_clusters():
  rng = np.random.default_rng(0)
  centres = rng.integers(0, 2, (4, 256)).astype(np.uint8)
  members = np.repeat(centres, 50, axis=0)
  flips = rng.random(members.shape) < 0.05
  packed = np.packbits(members ^ flips, axis=1)
  C = words.hamming_kmedians(packed, 4, np.random.default_rng(1))
  ids = words.assign_words(packed, C)
  for c in range(4):
    assert len(np.unique(ids[c * 50:(c + 1) * 50])) == 1
  assert len(np.unique(ids)) == 4
  assert np.array_equal(np.sort(np.packbits(centres, axis=1), axis=0), np.sort(C, axis=0))


def _descriptor_lists(seed=0, n_images=6, per=40):
  """Images whose descriptors are noisy copies of their own 4 of 12 prototypes."""
  rng = np.random.default_rng(seed)
  protos = rng.integers(0, 256, (12, 32), dtype=np.uint8)
  out = []
  for i in range(n_images):
    mine = protos[[(2 * i + k) % 12 for k in range(4)]]
    d = mine[rng.integers(0, 4, per)]
    flip = np.packbits(rng.random((per, 256)) < 0.03, axis=1)
    out.append(d ^ flip)
  return out


def test_vectors_are_l1_tf_idf_and_an_image_scores_itself_highest(tmp_path):
  descs = _descriptor_lists()
  vocab = words.fit(descs, size=12, settings={"what": "test"})
  V = words.vectors(vocab, descs + [None])
  assert V.shape == (7, len(vocab)) and np.all(V >= 0)
  np.testing.assert_allclose(V[:6].sum(1), 1.0, atol=1e-5)
  assert not V[6].any()                                   # no keypoint: the zero vector
  S = words.scores(V, V)
  assert np.all(np.argmax(S[:6, :6], axis=1) == np.arange(6))
  np.testing.assert_allclose(np.diag(S)[:6], 1.0, atol=1e-5)
  assert np.all(S[6] == -np.inf) and np.all(S[:, 6] == -np.inf)
  ref = 1 - 0.5 * np.abs(V[:6, None] - V[None, :6]).sum(-1)   # DBoW2's L1 score
  np.testing.assert_allclose(S[:6, :6], ref, atol=1e-5)
  path = str(tmp_path / "vocab.npz")
  words.save(path, vocab)
  back = words.load(path)
  assert back.settings == {"what": "test"}
  np.testing.assert_array_equal(back.centres, vocab.centres)
  np.testing.assert_array_equal(words.vectors(back, descs), V[:6])


def test_a_bad_vocabulary_file_is_a_one_line_error(tmp_path):
  path = str(tmp_path / "v.npz")
  np.savez(path, centres=np.zeros((3, 16), np.uint8), idf=np.zeros(3, np.float32), settings=np.array("{}"))
  with pytest.raises(LcdError, match="malformed word vocabulary"):
    words.load(path)
  np.savez(path, something=np.zeros(2))
  with pytest.raises(LcdError, match="not a word vocabulary"):
    words.load(path)
  with pytest.raises(LcdError, match="has an ORB keypoint"):
    words.fit([None, np.zeros((0, 32), np.uint8)])


# ---------------------------------------------------------------- the word row

def test_the_weight_follows_agreement_from_a_prior_that_depends_on_the_traversals():
  across = lambda hits, n: word_row.weight((hits, n), 1.0, 0.30, 0.45, in_sequence=False)
  assert across(0, 0) == 0.0                              # across traversals the words must earn it
  assert across(3, 3) == 0.0                              # 3 / (3 + 10): the prior holds it back
  assert across(90, 100) == 1.0 and across(20, 100) == 0.0
  assert 0.0 < across(40, 100) < 1.0
  within = lambda hits, n: word_row.weight((hits, n), 1.0, 0.30, 0.45, in_sequence=True)
  assert within(0, 0) == 1.0                              # one sequence: full weight until queries disagree
  assert within(4, 6) == 1.0                              # (4 + 4.5) / 16 = 0.53
  assert 0.0 < within(3, 8) < 1.0                         # (3 + 4.5) / 18 = 0.42
  assert within(1, 12) == 0.0                             # (1 + 4.5) / 22 = 0.25
  assert within(20, 100) == 0.0 and within(90, 100) == 1.0   # a long stream: its own agreement


def test_fuse_counts_only_sure_queries_and_restandardises():
  rng = np.random.default_rng(0)
  n = 400
  flat = rng.normal(size=n).astype(np.float32)
  flat = (flat - flat.mean()) / flat.std()
  wq = np.zeros(8, np.float32)
  wq[0] = 1.0
  db = np.zeros((n, 8), np.float32)
  db[:, 1] = 1.0
  db[100, :] = [0.9, 0.1, 0, 0, 0, 0, 0, 0]               # the words' best frame is 100
  kw = dict(max_weight=1.0, low=0.30, high=0.45, in_sequence=True)
  # A flat model row (no sure peak): nothing counted; across traversals, at agreement 0, the row is the model's.
  row, agreement = word_row.fuse(flat, wq, db, (0, 0), **{**kw, "in_sequence": False})
  assert agreement == (0, 0) and row is flat
  # Within one sequence the prior gives the words their full weight before any sure query.
  row, agreement = word_row.fuse(flat, wq, db, (0, 0), **kw)
  assert agreement == (0, 0) and row[100] > flat[100] + 1.0
  row, _ = word_row.fuse(flat, wq, db, (1, 12), **kw)     # ... until the sure queries disagree
  assert row is flat
  # A clear model peak 2 frames from the words' best: an agreeing sure query.
  peaked = flat.copy()
  peaked[102] = 8.0
  _, agreement = word_row.fuse(peaked, wq, db, (0, 0), **kw)
  assert agreement == (1, 1)
  peaked_far = flat.copy()
  peaked_far[300] = 8.0
  _, agreement = word_row.fuse(peaked_far, wq, db, (5, 9), **kw)
  assert agreement == (5, 10)
  _, agreement = word_row.fuse(peaked, wq, db, (0, 0), **{**kw, "in_sequence": False})
  assert agreement == (0, 1)                               # across traversals only the same frame agrees
  # Earned (agreement 0.9): the words' best frame rises, and the row is standardised again.
  row, _ = word_row.fuse(flat, wq, db, (90, 100), **kw)
  assert row[100] > flat[100] + 1.0
  assert abs(float(row.mean())) < 1e-4 and abs(float(row.std()) - 1.0) < 1e-3


# ---------------------------------------------------------------- in the detector

SEQ = "synthetic:frames=120,seed=0,blocks=2,loops=2,speed=0.5,size=48x96,exclude=20"


@pytest.fixture(scope="module")
def encoder():
  size = (16, 32)
  module = DeconvNetAE(input_size=size, stages=((2,), (3,)), lca_dim=4)
  variables = jax.jit(module.init)(jax.random.key(0), np.zeros((1,) + size + (1,), np.float32))
  return FeatureEncoder((module, variables))


@pytest.fixture(scope="module")
def stream():
  from lcd_jax.data.specs import load_dataset
  frames = load_dataset(SEQ).frames
  vocab = words.fit([geometry.orb_features(f).descriptors for f in frames[::3]], size=64)
  return frames, vocab


CFG = {"mode": "sequence", "center": "none", "exclude": 20, "sequence": 5, "threshold": 1.0, "words_weight": 1.0,
       "words_agree_low": 0.0, "words_agree_high": 0.05}


def test_the_detector_keeps_word_vectors_and_the_words_move_its_scores(encoder, stream, monkeypatch):
  monkeypatch.setattr(word_row, "PEAK_MARGIN", -10.0)   # the untrained encoder's rows never peak clearly
  frames, vocab = stream
  low, high = encoder.many(frames)
  with_words = LoopDetector(CFG, encoder, vocabulary=vocab)
  without = LoopDetector(CFG, encoder)
  a = [with_words.add_features(low[i], high[i], image=frames[i]) for i in range(len(frames))]
  b = [without.add_features(low[i], high[i], image=frames[i]) for i in range(len(frames))]
  s = with_words.state
  assert s.words.view.shape == (len(frames), len(vocab)) and without.state.words is None
  np.testing.assert_allclose(s.words.view[7], words.vectors(vocab, [geometry.orb_features(frames[7]).descriptors])[0])
  hits, n = s.agreement
  assert n > 10 and 0 < hits <= n
  scores_a = np.array([r.score for r in a[40:]])
  scores_b = np.array([r.score for r in b[40:]])
  assert np.isfinite(scores_a).all() and np.abs(scores_a - scores_b).max() > 0.05
  # Off by config, or without verification (the words are the verification's ORB): no word row.
  assert LoopDetector({**CFG, "words_weight": 0.0}, encoder, vocabulary=vocab).vocabulary is None
  assert LoopDetector({**CFG, "geometric.enabled": False}, encoder, vocabulary=vocab).state.words is None


def test_add_equals_add_features_with_words_and_the_map_keeps_them(encoder, stream, tmp_path, monkeypatch):
  monkeypatch.setattr(word_row, "PEAK_MARGIN", -10.0)
  frames, vocab = stream
  feed = lambda det, i: det.add_features(*encoder.one(frames[i]), image=frames[i],
                                         shifted_low=det.shifted_descriptors(frames[i])).detection
  streamed = LoopDetector(CFG, encoder, vocabulary=vocab)
  found = [streamed.add(frames[i]) for i in range(90)]
  direct = LoopDetector(CFG, encoder, vocabulary=vocab)
  ref = [feed(direct, i) for i in range(90)]
  key = lambda ds: [None if d is None else (d.query, d.match, round(d.score, 4)) for d in ds]
  assert key(found) == key(ref) and sum(d is not None for d in ref) >= 5
  assert streamed.state.agreement == direct.state.agreement and direct.state.agreement[1] > 10
  path = str(tmp_path / "map.npz")
  direct.save(path)
  resumed = load_map(path, encoder)
  assert resumed.n_words == len(vocab) and resumed.state.agreement == direct.state.agreement
  np.testing.assert_array_equal(resumed.state.words.view, direct.state.words.view)
  rest = [feed(resumed, i) for i in range(90, len(frames))]
  unbroken = [feed(direct, i) for i in range(90, len(frames))]
  assert key(rest) == key(unbroken)
  # A version-3 map (before the word row) loads without one.
  with np.load(path) as z:
    arrays = {k: z[k] for k in z.files}
  header = json.loads(str(arrays.pop("header")))
  header["version"] = 3
  for k in ("words", "word_centres", "word_idf"):
    arrays.pop(k)
  np.savez(path, header=np.array(json.dumps(header)), **arrays)
  old = load_map(path, encoder)
  assert old.n_words == 0 and old.state.words is None
  assert np.isfinite(old.add_features(*encoder.one(frames[100]), image=frames[100]).score)


def test_a_refilled_buffer_gets_its_own_orb_features_and_bad_word_input_is_refused(encoder, stream):
  """The ORB memo that lets a frame's verification reuse its words' features goes by content: a
  caller that refills one buffer gets each frame's own features, and the stored frames are copies."""
  from lcd_jax.detector import state as S
  frames, vocab = stream
  det = LoopDetector(CFG, encoder, vocabulary=vocab)
  buf = frames[0].copy()
  first = det.word_vector(buf)
  buf[:] = frames[50]
  np.testing.assert_allclose(det.word_vector(buf), words.vectors(vocab, [geometry.orb_features(frames[50]).descriptors])[0])
  assert not np.allclose(first, det.word_vector(buf))
  cache = S.FrameFeatures(geometry.GeometricParams())
  a = cache.of_image(buf)
  buf[:] = frames[80]
  b = cache.of_image(buf)
  assert len(a.points_Nx2) != len(b.points_Nx2) or not np.array_equal(a.points_Nx2, b.points_Nx2)
  det.insert_features(*encoder.one(buf), image=buf)
  buf[:] = 0
  assert det.state.images.view[0].any()                       # the map kept its own copy
  low, high = encoder.one(frames[1])
  with pytest.raises(LcdError, match="words has 3 values"):
    det.insert_features(low, high, image=frames[1], words=np.ones(3))
  with pytest.raises(LcdError, match="must exceed words_agree_low"):
    LoopDetector({**CFG, "words_agree_high": 0.0}, encoder)
  with pytest.raises(LcdError, match="words_weight=-1"):
    LoopDetector({**CFG, "words_weight": -1.0}, encoder)
  with pytest.raises(LcdError, match="must be a lcd_jax.words.Vocabulary"):
    LoopDetector(CFG, encoder, vocabulary="vocab.npz")
