"""PROTOCOL.md metrics on hand-computed cases (lcd_jax/eval/protocol.py)."""

import numpy as np
import pytest

from lcd_jax.data.dataset import CROSS_TRAVERSAL, IN_SEQUENCE, Dataset
from lcd_jax.errors import LcdError
from lcd_jax.eval import protocol as P


def diag_gt(n):
  return np.eye(n, dtype=bool)


def run(cands, scores, gt, in_sequence=False, tolerance=0):
  return P.evaluate_candidates(np.asarray(cands), np.asarray(scores, float), gt,
                               in_sequence=in_sequence, tolerance=tolerance)


def test_ties_enter_together():
  # queries 0 (TP) and 1 (FP) share the top score: precision is 1/2 at the first threshold,
  # never 1 (an implementation that breaks ties by order would report R@100P = 0.25).
  r = run([0, 0, 2, 3], [0.9, 0.9, 0.5, 0.5], diag_gt(4))
  np.testing.assert_allclose(r["thresholds"], [0.9, 0.5])
  np.testing.assert_array_equal(r["tp"], [1, 3])
  np.testing.assert_array_equal(r["fp"], [1, 1])
  np.testing.assert_allclose(r["precision"], [0.5, 0.75])
  np.testing.assert_allclose(r["recall"], [0.25, 0.75])
  assert r["r_at_100p"] == 0.0
  assert r["ap"] == pytest.approx(0.5 * 0.25 + 0.75 * 0.5)
  assert r["r_at_1"] == pytest.approx(0.75)
  assert r["n_queries"] == 4 and r["n_frames"] == 4


def test_r_at_100p_and_ap_distinct_scores():
  # TP, TP, FP, TP in descending score order; 4 positive queries
  r = run([0, 1, 0, 3], [0.9, 0.8, 0.7, 0.6], diag_gt(4))
  np.testing.assert_allclose(r["precision"], [1, 1, 2 / 3, 0.75])
  np.testing.assert_allclose(r["recall"], [0.25, 0.5, 0.5, 0.75])
  assert r["r_at_100p"] == pytest.approx(0.5)
  assert r["ap"] == pytest.approx(0.25 + 0.25 + 0.0 + 0.75 * 0.25)
  assert r["r_at_1"] == pytest.approx(0.75)


def test_r_at_100p_zero_when_top_score_is_false_positive():
  r = run([1, 1, 2], [1.0, 0.8, 0.6], diag_gt(3))
  assert r["precision"][0] == 0.0
  assert r["r_at_100p"] == 0.0
  assert r["ap"] == pytest.approx(0.5 * (1 / 3) + (2 / 3) * (1 / 3))
  assert r["r_at_1"] == pytest.approx(2 / 3)


def test_all_positives():
  r = run([0, 1, 2, 3, 4], [0.1, 0.5, 0.3, 0.9, 0.2], diag_gt(5))
  assert r["r_at_1"] == 1.0 and r["r_at_100p"] == 1.0 and r["ap"] == pytest.approx(1.0)
  np.testing.assert_allclose(r["precision"], 1.0)


def test_no_positives():
  # no GT row has a true entry: every declared query is an FP, recall-based numbers are 0
  r = run([0, 1, 2], [0.3, 0.2, 0.1], np.zeros((3, 3), bool))
  assert r["n_queries"] == 0
  assert r["r_at_1"] == 0.0 and r["r_at_100p"] == 0.0 and r["ap"] == 0.0
  np.testing.assert_array_equal(r["fp"], [1, 2, 3])
  np.testing.assert_allclose(r["precision"], 0.0)


def test_empty_gt_rows_are_false_positives_and_not_queries():
  gt = diag_gt(4)
  gt[1] = False  # query 1 has no match anywhere
  r = run([0, 1, 2, 3], [0.5, 0.9, 0.4, 0.3], gt)
  assert r["n_queries"] == 3
  assert r["precision"][0] == 0.0  # the top-scored query has an empty row: FP
  assert r["r_at_100p"] == 0.0
  assert r["r_at_1"] == 1.0        # all three queries with a match found it
  np.testing.assert_allclose(r["recall"], [0, 1 / 3, 2 / 3, 1])


def test_no_candidate_is_never_declared():
  r = run([-1, 1, -1], [99.0, 0.5, 99.0], diag_gt(3))
  assert r["n_declared"] == 1
  np.testing.assert_allclose(r["thresholds"], [0.5])
  assert r["r_at_1"] == pytest.approx(1 / 3)
  assert r["r_at_100p"] == pytest.approx(1 / 3)


def test_tolerance():
  gt = np.zeros((10, 10), bool)
  gt[9, 5] = True
  gt[8, 0] = True
  for tol, expect in [(0, 0.0), (1, 0.0), (2, 0.5)]:
    # query 9 picks 3 (true match 5, two away); query 8 picks 2 (true 0, two away)
    cands = np.full(10, -1)
    cands[9], cands[8] = 3, 2
    r = run(cands, np.linspace(0, 1, 10), gt, in_sequence=True, tolerance=tol)
    assert r["r_at_1"] == pytest.approx(expect if tol < 2 else 1.0), tol
  # the tolerance window is clipped at the borders (candidate 0, true match 1, tol 1)
  gt2 = np.zeros((3, 3), bool)
  gt2[2, 1] = True
  assert run([-1, -1, 0], [0, 0, 1.0], gt2, in_sequence=True, tolerance=1)["r_at_1"] == 1.0


def test_in_sequence_uses_strict_lower_triangle_only():
  gt = np.zeros((4, 4), bool)
  gt[1, 3] = True   # upper triangle: ignored
  gt[2, 2] = True   # diagonal: ignored
  gt[3, 0] = True
  r = run([-1, 3, 2, 0], [0, 0.9, 0.8, 0.7], gt, in_sequence=True)
  assert r["n_queries"] == 1
  assert r["r_at_1"] == 1.0
  np.testing.assert_allclose(r["precision"], [0.0, 0.0, 1 / 3])


def test_bad_inputs_raise_one_line_errors():
  with pytest.raises(LcdError, match="one candidate and one score"):
    run([0, 1], [0.1, 0.2, 0.3], diag_gt(3))
  with pytest.raises(LcdError, match="finite"):
    run([0, 1, 2], [0.1, np.nan, 0.3], diag_gt(3))
  with pytest.raises(LcdError, match="database indices"):
    run([0, 1, 5], [0.1, 0.2, 0.3], diag_gt(3))


def seq_dataset(n, gt, exclude, tolerance=0):
  return Dataset(name="t", protocol=IN_SEQUENCE, frames=np.zeros((n, 8, 8), np.uint8), gt=gt,
                 exclude=exclude, tolerance=tolerance)


def test_exclusion_window():
  n, w = 8, 3
  S = np.arange(n * n, dtype=np.float32).reshape(n, n)  # larger j always better
  S[7, 2] = 1000.0  # the best allowed entry of row 7 (j <= 4) ... once 3 and 4 are lower
  S[7, 3:5] = -5.0
  gt = np.zeros((n, n), bool)
  gt[7, 2] = True
  r = P.evaluate_similarity(S, seq_dataset(n, gt, exclude=w))
  # rows 0..2 have no j <= i - 3: no candidate; row i otherwise picks j = i - 3 (largest allowed)
  np.testing.assert_array_equal(r["candidates"], [-1, -1, -1, 0, 1, 2, 3, 2])
  assert r["scores"][7] == 1000.0 and np.isinf(r["scores"][0])
  assert r["r_at_1"] == 1.0 and r["r_at_100p"] == 1.0
  assert r["exclude"] == 3
  # an override of the window
  r1 = P.evaluate_similarity(S, seq_dataset(n, gt, exclude=w), exclude=1)
  np.testing.assert_array_equal(r1["candidates"][:3], [-1, 0, 1])


def test_exclusion_window_zero_never_matches_self():
  n = 4
  S = np.eye(n, dtype=np.float32) * 10
  r = P.evaluate_similarity(S, seq_dataset(n, np.zeros((n, n), bool), exclude=0))
  assert r["candidates"][0] == -1
  assert np.all(r["candidates"][1:] < np.arange(1, n))


def test_minus_inf_rows_get_no_candidate():
  S = np.array([[0.2, 0.9], [-np.inf, -np.inf]], np.float32)
  ds = Dataset(name="x", protocol=CROSS_TRAVERSAL, frames=np.zeros((2, 4, 4), np.uint8),
               queries=np.zeros((2, 4, 4), np.uint8), gt=np.eye(2, dtype=bool), tolerance=0)
  r = P.evaluate_similarity(S, ds)
  np.testing.assert_array_equal(r["candidates"], [1, -1])
  assert r["r_at_1"] == 0.0 and r["n_declared"] == 1


def test_cross_traversal_band_and_overrides():
  n = 5
  idx = np.arange(n)
  gt = np.abs(idx[:, None] - idx[None, :]) <= 1
  ds = Dataset(name="nl", protocol=CROSS_TRAVERSAL, frames=np.zeros((n, 4, 4), np.uint8),
               queries=np.zeros((n, 4, 4), np.uint8), gt=gt, tolerance=0)
  S = np.zeros((n, n), np.float32)
  best = [1, 1, 4, 2, 0]  # |t - i| <= 1 for queries 0, 1, 3
  S[idx, best] = [0.9, 0.8, 0.7, 0.6, 0.5]
  r = P.evaluate_similarity(S, ds)
  assert r["r_at_1"] == pytest.approx(3 / 5)
  assert r["r_at_100p"] == pytest.approx(2 / 5)
  assert r["tolerance"] == 0
  with pytest.raises(LcdError, match="tolerance"):
    P.evaluate_similarity(S, ds, tolerance=2)
  with pytest.raises(LcdError, match="exclusion"):
    P.evaluate_similarity(S, ds, exclude=3)
  with pytest.raises(LcdError, match="similarity matrix is"):
    P.evaluate_similarity(S[:, :3], ds)
  S[2, 0] = np.nan
  with pytest.raises(LcdError, match="NaN"):
    P.evaluate_similarity(S, ds)


def test_pair_metrics_hand_computed():
  scores = np.array([0.9, 0.8, 0.6, 0.4, 0.3, 0.1])
  labels = np.array([1, 0, 1, 1, 0, 0], bool)
  m = P.pair_metrics(scores, labels, 0.5)
  # predicted positive: 0.9 (TP), 0.8 (FP), 0.6 (TP); negatives 0.4 (FN), 0.3, 0.1 (TN)
  assert (m["tp"], m["fp"], m["fn"], m["tn"]) == (2, 1, 1, 2)
  assert m["accuracy"] == pytest.approx(4 / 6)
  assert m["precision"] == pytest.approx(2 / 3)
  assert m["recall"] == pytest.approx(2 / 3)
  assert m["f1"] == pytest.approx(2 / 3)
  # AUC: positive/negative pairs ranked correctly: (0.9>0.8,0.3,0.1), (0.6>0.3,0.1), (0.4>0.3,0.1) = 7 of 9
  assert m["roc_auc"] == pytest.approx(7 / 9)


def test_roc_auc_ties_count_half():
  assert P.roc_auc([0.5, 0.5], [True, False]) == pytest.approx(0.5)
  assert P.roc_auc([1, 0.5, 0.5], [True, True, False]) == pytest.approx(0.75)
  with pytest.raises(LcdError, match="both positive and negative"):
    P.roc_auc([0.1, 0.2], [True, True])


def test_average_ranks_equal_scipys_rankdata_with_ties():
  import scipy.stats
  rng = np.random.default_rng(0)
  for _ in range(50):
    x = rng.integers(0, rng.integers(1, 20), rng.integers(1, 40)).astype(np.float64)
    np.testing.assert_array_equal(P.average_ranks(x), scipy.stats.rankdata(x, method="average"))
  np.testing.assert_array_equal(P.average_ranks(np.array([3.0, 1.0, 3.0, 2.0])), [3.5, 1.0, 3.5, 2.0])


def test_choose_threshold_maximises_accuracy():
  scores = np.array([0.1, 0.2, 0.35, 0.4, 0.7, 0.8])
  labels = np.array([0, 0, 0, 1, 1, 1], bool)
  t = P.choose_threshold(scores, labels)
  assert 0.35 < t <= 0.4
  assert P.pair_metrics(scores, labels, t)["accuracy"] == 1.0
  # all one class: a threshold below everything (all positive) is as good as any
  t_all = P.choose_threshold(np.array([0.2, 0.3]), np.array([True, True]))
  assert P.pair_metrics([0.2, 0.3], [True, True], t_all)["accuracy"] == 1.0
  # noisy data: the chosen threshold is at least as accurate as every candidate
  rng = np.random.default_rng(0)
  s = rng.random(200)
  lab = rng.random(200) < s
  t = P.choose_threshold(s, lab)
  best = max(P.pair_metrics(s, lab, c)["accuracy"] for c in np.r_[s, -1, 2])
  assert P.pair_metrics(s, lab, t)["accuracy"] == pytest.approx(best)


def test_balanced_pairs_respect_neg_gap():
  n = 60
  gt = np.zeros((n, n), bool)
  for i in range(30, n):
    gt[i, i - 30] = True  # the second lap revisits the first
  rng = np.random.default_rng(0)
  pairs, labels = P.balanced_pairs(gt, neg_gap=5, in_sequence=True, rng=rng)
  assert labels.sum() == (~labels).sum() == 30
  for (i, j), lab in zip(pairs, labels):
    if lab:
      assert gt[i, j]
    else:
      assert j < i and abs(j - (i - 30)) >= 5 if i >= 30 else j < i
  # cross-traversal: negatives also |i - j| >= neg_gap
  idx = np.arange(40)
  band = np.abs(idx[:, None] - idx[None, :]) <= 1
  pairs, labels = P.balanced_pairs(band, neg_gap=4, in_sequence=False, rng=rng)
  neg = pairs[~labels]
  assert np.all(np.abs(neg[:, 0] - neg[:, 1]) >= 4)
  assert labels.sum() == len(neg)


def test_first_false_alarms_are_listed_best_first_with_the_true_loops_above_them():
  # descending: TP 0.9, FP 0.8 (query 4 -> 1, an empty GT row), TP 0.7, FP 0.7 (query 2 -> 0, tied with the TP)
  gt = diag_gt(5)
  gt[4, 4] = False
  r = run([0, 1, 0, 3, 1], [0.9, 0.7, 0.7, 0.5, 0.8], gt)
  assert r["first_false"] == [{"query": 4, "match": 1, "score": 0.8, "true_above": 1},
                              {"query": 2, "match": 0, "score": 0.7, "true_above": 1}]
  assert r["r_at_100p"] == pytest.approx(0.25)   # the first false alarm's true_above, over 4 queries
  assert run([0, 1], [0.9, 0.8], diag_gt(2))["first_false"] == []
  # A tie with a true loop: they enter together, so no true loop lies above it (R@100P 0).
  assert run([0, 0, 2, 3], [0.9, 0.9, 0.5, 0.5], diag_gt(4))["first_false"][0]["true_above"] == 0
  many = run(np.zeros(30, int), np.linspace(1, 0, 30), diag_gt(30))["first_false"]
  assert len(many) == P.FIRST_FALSE and [f["query"] for f in many] == list(range(1, P.FIRST_FALSE + 1))
