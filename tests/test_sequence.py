"""Sequence matching over a similarity matrix (lcd_jax.eval.sequence)."""

import numpy as np
import pytest

from lcd_jax.errors import LcdError
from lcd_jax.eval.sequence import (SequenceParams, allowed_mask, online_sequence_row, sequence_similarity,
                                   standardize_row, standardize_rows)


def _revisit(n=120, start=70, base=10, length=40, slope=1, signal=1.5, seed=0):
  """Noise S (n x n) where queries start..start+length-1 revisit database frames
  base + slope * t in order; returns (S, the true database frame of each revisiting query)."""
  rng = np.random.default_rng(seed)
  S = rng.standard_normal((n, n)).astype(np.float32)
  q = np.arange(start, start + length)
  d = base + slope * np.arange(length)
  S[q, d] += signal
  return S, dict(zip(q.tolist(), d.tolist()))


def test_planted_diagonal_beats_a_single_frame_distractor():
  """A revisit run is found by seq 10 where single-frame argmax takes a planted high spike."""
  S, truth = _revisit()
  q0 = 100
  assert truth[q0] == 40
  S[q0, 55] = 8.0                     # one look-alike far from the true match
  single = sequence_similarity(S, in_sequence=True, exclude=20, params=SequenceParams(length=1))
  seq = sequence_similarity(S, in_sequence=True, exclude=20, params=SequenceParams(length=10))
  assert single[q0].argmax() == 55    # fooled
  assert seq[q0].argmax() == truth[q0]
  # along the revisit (past its first 10 queries) seq 10 finds nearly every match; single frames rarely
  qs = [q for q in truth if q >= 80]
  hit_seq = np.mean([abs(seq[q].argmax() - truth[q]) <= 1 for q in qs])
  hit_single = np.mean([abs(single[q].argmax() - truth[q]) <= 1 for q in qs])
  assert hit_seq >= 0.9 and hit_single < 0.5


def test_reverse_revisit_needs_negative_velocities():
  """A loop driven backwards is found in-sequence (both directions), not with forward velocities only."""
  S, truth = _revisit(start=70, base=60, length=45, slope=-1)
  qs = [q for q in truth if q >= 80]
  both = sequence_similarity(S, in_sequence=True, exclude=20, params=SequenceParams(length=10))
  fwd = sequence_similarity(S, in_sequence=True, exclude=20,
                            params=SequenceParams(length=10, velocities=(0.8, 1.0, 1.25)))
  hit = lambda Z: np.mean([abs(Z[q].argmax() - truth[q]) <= 1 for q in qs])
  assert hit(both) >= 0.9
  assert hit(fwd) < 0.5


def test_cross_traversal_window_is_centred():
  """Across traversals, out[q, d] = mean of Z[q + k, d + k] over the centred steps k = -2..2 (velocity 1),
  needing at least 3 of the 5 inside the matrix."""
  rng = np.random.default_rng(1)
  S = rng.standard_normal((30, 40)).astype(np.float32)
  out = sequence_similarity(S, in_sequence=False, params=SequenceParams(length=5, velocities=(1.0,)))
  Z = standardize_rows(S, None)
  m, n = S.shape
  for q in (0, 1, 15, 29):
    for d in (0, 3, 20, 39):
      vals = [Z[q + k, d + k] for k in range(-2, 3) if 0 <= q + k < m and 0 <= d + k < n]
      want = np.mean(vals) if len(vals) >= 3 else -np.inf
      np.testing.assert_allclose(out[q, d], want, rtol=1e-5, atol=1e-6)
  # the first query already sees a forward revisit through the queries after it
  S2 = rng.standard_normal((30, 40)).astype(np.float32)
  S2[np.arange(30), np.arange(30) + 5] += 2.0
  S2[0, 30] = 6.0
  assert sequence_similarity(S2, in_sequence=False, params=SequenceParams(length=7))[0].argmax() == 5


def test_exclusion_window_is_respected():
  """No finite score at j > i - exclude, and changing S there (even to huge values) changes nothing."""
  S, _ = _revisit(n=80, start=50, base=5, length=25)
  w = 20
  out = sequence_similarity(S, in_sequence=True, exclude=w, params=SequenceParams(length=8))
  forbidden = ~allowed_mask(80, 80, w)
  assert not np.isfinite(out[forbidden]).any()
  assert np.isfinite(out[~forbidden]).any()
  assert not np.isfinite(out[:w]).any()     # the first w queries may use nothing
  S2 = S.copy()
  S2[forbidden] = np.random.default_rng(3).uniform(50, 100, int(forbidden.sum()))
  out2 = sequence_similarity(S2, in_sequence=True, exclude=w, params=SequenceParams(length=8))
  np.testing.assert_array_equal(out, out2)


def test_length_one_is_the_standardised_matrix():
  """length=1: each query's allowed entries standardised (mean 0, std 1), the rest -inf."""
  rng = np.random.default_rng(2)
  S = rng.uniform(0, 10, (50, 50)).astype(np.float32)
  w = 5
  out = sequence_similarity(S, in_sequence=True, exclude=w, params=SequenceParams(length=1))
  ok = allowed_mask(50, 50, w)
  assert (out[~ok] == -np.inf).all()
  for i in range(w + 2, 50):
    row = out[i, ok[i]]
    assert abs(row.mean()) < 1e-4 and abs(row.std() - 1.0) < 1e-4
    np.testing.assert_allclose(row, standardize_row(S[i, ok[i]]), rtol=1e-4, atol=1e-5)
  # a constant row carries no information: all zeros, not NaN
  flat = standardize_row(np.full(7, 3.0))
  np.testing.assert_array_equal(flat, np.zeros(7, np.float32))


def test_bad_input_raises_clear_errors():
  """Too short a sequence, length 0, no window and a 1-D matrix each raise LcdError saying why."""
  S = np.zeros((20, 20), np.float32)
  with pytest.raises(LcdError, match="not longer than the exclusion window"):
    sequence_similarity(S, in_sequence=True, exclude=20)
  with pytest.raises(LcdError, match="sequence length must be >= 1"):
    SequenceParams(length=0)
  with pytest.raises(LcdError, match="min_fraction"):
    SequenceParams(min_fraction=0.0)
  with pytest.raises(LcdError, match="exclusion window >= 1"):
    sequence_similarity(S, in_sequence=True, exclude=None)
  with pytest.raises(LcdError, match="2-D"):
    sequence_similarity(np.zeros(20), in_sequence=False)
  with pytest.raises(LcdError, match="no query yet"):
    online_sequence_row([], in_sequence=True)


def _smooth_walk(rng, n, dim, k=6):
  """n unit vectors along a smooth random curve (consecutive frames similar)."""
  A = rng.standard_normal((dim, 2 * k))
  w = rng.uniform(0.05, 0.3, k)
  i = np.arange(n)[:, None]
  z = np.concatenate([np.cos(w * i), np.sin(w * i)], axis=1) @ A.T
  return z / np.linalg.norm(z, axis=1, keepdims=True)


@pytest.mark.parametrize("length", [1, 6, 10])
def test_online_rows_equal_the_offline_matcher(length):
  """Fed one standardised row per query (each as long as the database it may use), the online
  matcher reproduces sequence_similarity's in-sequence rows exactly (up to float rounding)."""
  rng = np.random.default_rng(4)
  n, w = 120, 20
  z = _smooth_walk(rng, n, 16)
  z[80:] = z[10:50] + 0.05 * rng.standard_normal((40, 16))   # a revisit of frames 10..49
  S = (z @ z.T).astype(np.float32)
  params = SequenceParams(length=length)
  offline = sequence_similarity(S, in_sequence=True, exclude=w, params=params)
  history = []
  for i in range(n):
    history.append(standardize_row(S[i, :max(0, i - w + 1)]))
    row = online_sequence_row(history, in_sequence=True, params=params)
    assert row.shape == (max(0, i - w + 1),)
    np.testing.assert_allclose(row, offline[i, :len(row)], rtol=1e-4, atol=1e-4)
    assert not np.isfinite(offline[i, len(row):]).any()
  # the revisit is found: the last query's best match is near frame 49
  assert abs(int(row.argmax()) - 49) <= 2


def test_expected_best_makes_the_best_of_unrelated_scores_independent_of_their_number():
  from lcd_jax.eval.sequence import expected_best
  rng = np.random.default_rng(0)
  excess = {n: np.mean([(lambda x: x.max() - expected_best(x))(rng.normal(0.0, 0.6, n)) for _ in range(200)])
            for n in (100, 1000, 10000)}
  raw = {n: np.mean([rng.normal(0.0, 0.6, n).max() for _ in range(200)]) for n in (100, 10000)}
  assert raw[10000] - raw[100] > 0.5                     # uncorrected, the best grows with N
  assert max(excess.values()) - min(excess.values()) < 0.15 and abs(excess[1000]) < 0.3
  assert expected_best(np.zeros(0)) == 0.0 and expected_best(np.ones(5)) == 0.0


def test_size_corrected_rows_subtract_each_rows_expected_best():
  from lcd_jax.eval.sequence import expected_best, size_corrected_rows
  rng = np.random.default_rng(1)
  Z = rng.normal(size=(5, 40)).astype(np.float32)
  Z[1, 10:] = np.nan
  Z[2, :] = -np.inf
  out = size_corrected_rows(Z)
  for i in (0, 1, 3):
    row = Z[i][np.isfinite(Z[i])]
    np.testing.assert_allclose(out[i][np.isfinite(Z[i])], row - expected_best(row), rtol=1e-5, atol=1e-5)
  assert np.isnan(out[1, 10:]).all() and np.isneginf(out[2]).all()
