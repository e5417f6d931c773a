"""Every metric of ../shared/PROTOCOL.md, implemented once.

Loop closure / place recognition (in-sequence and cross-traversal):
  `evaluate_candidates(candidates_M, scores_M, gt_MxN, in_sequence=, tolerance=)`
  `evaluate_similarity(S_MxN, dataset)`  (argmax candidate + max score, then the above)
Pair classification (the Siamese protocol):
  `pair_metrics(scores, labels, threshold)`, `choose_threshold(scores, labels)`,
  `balanced_pairs(gt, neg_gap=, in_sequence=, rng=)`.
"""

from __future__ import annotations

import numpy as np

from lcd_jax.data.dataset import CROSS_TRAVERSAL, IN_SEQUENCE, Dataset
from lcd_jax.errors import LcdError, require

NO_CANDIDATE = -1
FIRST_FALSE = 10   # false alarms listed per ranking (`first_false`)


# --------------------------------------------------------------------------- loop closure

def true_positive_mask(candidates_M: np.ndarray, gt_MxN: np.ndarray, tolerance: int) -> np.ndarray:
  """(M,) bool: candidate j*(i) >= 0 and gt[i, k] for some |k - j*(i)| <= tolerance."""
  candidates_M = np.asarray(candidates_M, np.int64)
  m, n = gt_MxN.shape
  offsets = np.arange(-tolerance, tolerance + 1)
  k_MxK = candidates_M[:, None] + offsets[None, :]
  valid_MxK = (candidates_M[:, None] >= 0) & (k_MxK >= 0) & (k_MxK < n)
  hit_MxK = gt_MxN[np.arange(m)[:, None], np.clip(k_MxK, 0, n - 1)] & valid_MxK
  return hit_MxK.any(axis=1)


def evaluate_candidates(candidates_M, scores_M, gt, *, in_sequence: bool, tolerance: int) -> dict:
  """PROTOCOL.md metrics from one candidate and one score per query.

  candidates_M: (M,) int, database index of the best match or -1 for none.
  scores_M: (M,) float, higher = more confident (ignored where candidate is -1).
  gt: (M, N) bool; for in-sequence data only its strictly lower triangle is used.
  Returns r_at_1, r_at_100p, ap, n_queries, n_frames, n_declared, the PR curve
  (`thresholds` descending, `precision`, `recall`, `tp`, `fp`, one entry per
  distinct score: queries with equal scores enter together) and `first_false`: the
  FIRST_FALSE highest-scoring false alarms, best first, each {query, match, score,
  true_above: true loops scored strictly higher}.
  """
  gt = np.asarray(gt, bool)
  candidates_M = np.asarray(candidates_M, np.int64).reshape(-1)
  scores_M = np.asarray(scores_M, np.float64).reshape(-1)
  require(gt.ndim == 2, f"ground truth must be a 2-D matrix, got shape {gt.shape}")
  m, n = gt.shape
  require(candidates_M.shape == (m,) and scores_M.shape == (m,),
          f"need one candidate and one score per ground-truth row ({m}), got "
          f"{candidates_M.shape[0]} candidates and {scores_M.shape[0]} scores")
  require(bool(np.all((candidates_M >= NO_CANDIDATE) & (candidates_M < n))),
          f"candidates must be -1 (none) or database indices in [0, {n})")
  if in_sequence:
    require(m == n, f"in-sequence ground truth must be square, got {m}x{n}")
    gt = np.tril(gt, -1)
  declared_M = candidates_M >= 0
  require(bool(np.all(np.isfinite(scores_M[declared_M]))),
          "scores of queries with a candidate must be finite (got NaN or inf): the method is broken")

  positive_M = gt.any(axis=1)
  n_pos = int(positive_M.sum())
  tp_M = true_positive_mask(candidates_M, gt, tolerance)

  # Sweep: sort declared queries by descending score; a threshold t = a distinct
  # score declares every query with s >= t, so ties enter together.
  idx = np.flatnonzero(declared_M)
  order = idx[np.argsort(-scores_M[idx], kind="stable")]
  s_sorted = scores_M[order]
  tp_cum = np.cumsum(tp_M[order])
  fp_cum = np.cumsum(~tp_M[order])
  last_of_group = np.flatnonzero(np.r_[s_sorted[1:] != s_sorted[:-1], True]) if len(order) else np.zeros(0, int)
  thresholds = s_sorted[last_of_group]
  tp = tp_cum[last_of_group].astype(np.int64)
  fp = fp_cum[last_of_group].astype(np.int64)
  precision = tp / np.maximum(tp + fp, 1)
  # With no positive queries recall is undefined; we report 0 everywhere (and n_queries = 0).
  recall = tp / n_pos if n_pos else np.zeros(len(tp))

  at_full_precision = recall[precision == 1.0]
  r_at_100p = float(at_full_precision.max()) if len(at_full_precision) else 0.0
  ap = float(np.sum(precision * np.diff(np.r_[0.0, recall])))
  r_at_1 = float(tp_M[positive_M].sum() / n_pos) if n_pos else 0.0
  # The highest-scoring false alarms set R@100P, so they are what to look at first.
  false_order = order[~tp_M[order]][:FIRST_FALSE]
  true_scores = scores_M[declared_M & tp_M]
  first_false = [{"query": int(i), "match": int(candidates_M[i]), "score": float(scores_M[i]),
                  "true_above": int(np.sum(true_scores > scores_M[i]))} for i in false_order]
  return {
      "r_at_1": r_at_1, "r_at_100p": r_at_100p, "ap": ap,
      "n_queries": n_pos, "n_frames": int(n), "n_declared": int(declared_M.sum()),
      "thresholds": thresholds, "precision": precision, "recall": recall, "tp": tp, "fp": fp,
      "first_false": first_false,
  }


def best_candidates(S_MxN: np.ndarray, *, exclude: int | None, chunk: int = 1024):
  """Argmax candidate and max score per row of a similarity matrix.

  exclude=None: every column allowed (cross-traversal). exclude=w: row i may
  only use columns j <= i - w (in-sequence). Rows with no allowed column, or
  whose allowed entries are all -inf (a method's "no descriptor"), get -1.
  """
  S_MxN = np.asarray(S_MxN)
  m, n = S_MxN.shape
  candidates = np.full(m, NO_CANDIDATE, np.int64)
  scores = np.full(m, -np.inf, np.float64)
  for lo in range(0, m, chunk):
    rows = np.arange(lo, min(lo + chunk, m))
    block = np.array(S_MxN[rows], np.float64)
    if exclude is not None:
      block[np.arange(n)[None, :] > (rows[:, None] - exclude)] = -np.inf
    if np.isnan(block).any():
      bad = rows[np.isnan(block).any(axis=1)][0]
      raise LcdError(f"similarity row {bad} contains NaN: the method produced invalid descriptors")
    if np.isposinf(block).any():
      raise LcdError("similarity matrix contains +inf: the method produced invalid descriptors")
    j = block.argmax(axis=1)
    s = block[np.arange(len(rows)), j]
    ok = np.isfinite(s)
    candidates[rows[ok]] = j[ok]
    scores[rows[ok]] = s[ok]
  return candidates, scores


def effective_exclude(dataset: Dataset, exclude: int | None = None) -> int:
  """The exclusion window used for an in-sequence dataset.

  PROTOCOL.md allows j <= i - w; w = 0 would let every frame match itself
  (never a TP, as GT is strictly lower-triangular), so w is at least 1.
  """
  w = dataset.exclude if exclude is None else int(exclude)
  require(w >= 0, f"exclusion window must be >= 0 frames, got {w}")
  return max(w, 1)


def require_longer_than_window(name: str, n_frames: int, exclude: int) -> None:
  """A one-line error for an in-sequence dataset in which no frame may match an earlier one."""
  require(n_frames > exclude, f"{name}: {n_frames} frames are not more than the exclusion window ({exclude}), "
                              "so no frame could match an earlier one; pass a longer sequence or a smaller --exclude")


def evaluate_similarity(S_MxN: np.ndarray, dataset: Dataset, *, exclude: int | None = None,
                        tolerance: int | None = None) -> dict:
  """PROTOCOL.md metrics from a similarity matrix (higher = more similar).

  In-sequence: S is frames x frames; query i uses only j <= i - w (w =
  `exclude` or `dataset.exclude`), tolerance = `tolerance` or `dataset.tolerance`.
  Cross-traversal: S is queries x database, every column allowed, tol = 0.
  """
  require(dataset.gt is not None,
          f"{dataset.name}: no ground truth, so nothing can be scored; pass gt=FILE in the dataset spec")
  S_MxN = np.asarray(S_MxN)
  require(S_MxN.shape == dataset.gt.shape,
          f"{dataset.name}: similarity matrix is {S_MxN.shape} but ground truth is {dataset.gt.shape}")
  if dataset.protocol == IN_SEQUENCE:
    w = effective_exclude(dataset, exclude)
    tol = dataset.tolerance if tolerance is None else int(tolerance)
    require(tol >= 0, f"tolerance must be >= 0 frames, got {tol}")
    cand, score = best_candidates(S_MxN, exclude=w)
    out = evaluate_candidates(cand, score, dataset.gt, in_sequence=True, tolerance=tol)
    out.update(exclude=w, tolerance=tol)
  elif dataset.protocol == CROSS_TRAVERSAL:
    require(exclude in (None, 0) and dataset.exclude == 0,
            f"{dataset.name}: cross-traversal data has no exclusion window (PROTOCOL.md); drop --exclude")
    require(tolerance in (None, 0),
            f"{dataset.name}: cross-traversal data uses tol = 0 (the |t-i|<=1 band is in the GT); drop --tolerance")
    cand, score = best_candidates(S_MxN, exclude=None)
    out = evaluate_candidates(cand, score, dataset.gt, in_sequence=False, tolerance=0)
    out.update(exclude=0, tolerance=0)
  else:
    raise LcdError(f"{dataset.name}: unknown protocol {dataset.protocol!r}")
  out.update(candidates=cand, scores=score)
  return out


# --------------------------------------------------------------------------- pair classification

def roc_auc(scores, labels) -> float:
  """Area under the ROC curve (Mann-Whitney U; tied scores count one half)."""
  scores = np.asarray(scores, np.float64).reshape(-1)
  labels = np.asarray(labels, bool).reshape(-1)
  n_pos, n_neg = int(labels.sum()), int((~labels).sum())
  require(n_pos > 0 and n_neg > 0, f"ROC-AUC needs both positive and negative pairs (got {n_pos} / {n_neg})")
  r = average_ranks(scores)
  u = r[labels].sum() - n_pos * (n_pos + 1) / 2.0
  return float(u / (n_pos * n_neg))


def average_ranks(x_N: np.ndarray) -> np.ndarray:
  """1-based ranks of x, tied values sharing their mean rank (scipy's rankdata "average", which
  this replaces: importing scipy.stats costs every process 0.7 s)."""
  order = np.argsort(x_N, kind="stable")
  _, first, counts = np.unique(x_N[order], return_index=True, return_counts=True)
  ranks = np.empty(len(x_N), np.float64)
  ranks[order] = np.repeat(first + (counts + 1) / 2.0, counts)
  return ranks


def pair_metrics(scores, labels, threshold: float) -> dict:
  """Accuracy, precision, recall, F1 of `score >= threshold` as "same place", plus ROC-AUC."""
  scores = np.asarray(scores, np.float64).reshape(-1)
  labels = np.asarray(labels, bool).reshape(-1)
  require(len(scores) == len(labels) and len(scores) > 0,
          f"need as many labels as scores (got {len(scores)} scores, {len(labels)} labels, at least one)")
  pred = scores >= threshold
  tp = int(np.sum(pred & labels))
  fp = int(np.sum(pred & ~labels))
  fn = int(np.sum(~pred & labels))
  tn = int(np.sum(~pred & ~labels))
  precision = tp / (tp + fp) if tp + fp else 0.0
  recall = tp / (tp + fn) if tp + fn else 0.0
  f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
  both = labels.any() and (~labels).any()
  return {"accuracy": (tp + tn) / len(labels), "precision": precision, "recall": recall, "f1": f1,
          "roc_auc": roc_auc(scores, labels) if both else float("nan"), "threshold": float(threshold),
          "tp": tp, "fp": fp, "tn": tn, "fn": fn}


def choose_threshold(scores, labels) -> float:
  """Threshold with the highest accuracy on (validation) pairs.

  Candidates are midpoints between consecutive distinct scores, plus one below
  the lowest and one above the highest. Ties in accuracy: the middle one of
  the best candidates (the widest safety margin for equal accuracy).
  """
  scores = np.asarray(scores, np.float64).reshape(-1)
  labels = np.asarray(labels, bool).reshape(-1)
  require(len(scores) == len(labels) and len(scores) > 0, "choose_threshold needs scores and labels of equal length")
  u = np.unique(scores)
  cands = np.r_[u[0] - 1.0, 0.5 * (u[1:] + u[:-1]), u[-1] + 1.0]
  order = np.argsort(scores)
  s, lab = scores[order], labels[order]
  # For threshold c: predicted positive = s >= c. Count via searchsorted on sorted scores.
  k = np.searchsorted(s, cands, side="left")          # number predicted negative
  neg_cum = np.r_[0, np.cumsum(~lab)]                  # negatives among the lowest k
  pos_total = int(lab.sum())
  pos_below = k - neg_cum[k]
  correct = neg_cum[k] + (pos_total - pos_below)
  best = np.flatnonzero(correct == correct.max())
  return float(cands[best[len(best) // 2]])


def balanced_pairs(gt: np.ndarray, *, neg_gap: int, in_sequence: bool, rng: np.random.Generator,
                   max_pairs: int | None = None) -> tuple[np.ndarray, np.ndarray]:
  """Balanced (i, j) pairs and labels from a GT matrix, per PROTOCOL.md.

  Positives: true entries (in-sequence: strictly lower triangle). Negatives:
  pairs at least `neg_gap` columns away from every true entry of their row
  (cross-traversal also |i - j| >= neg_gap; in-sequence also j < i), one
  negative per positive drawn from the same row when possible.
  Returns pairs_Px2 (int64) and labels_P (bool).
  """
  gt = np.asarray(gt, bool)
  if in_sequence:
    gt = np.tril(gt, -1)
  m, n = gt.shape
  pos = np.argwhere(gt)
  require(len(pos) > 0, "the ground truth has no true entries, so no positive pairs can be drawn")
  if max_pairs is not None and len(pos) > max_pairs // 2:
    pos = pos[rng.choice(len(pos), max_pairs // 2, replace=False)]
  # near_MxN: within neg_gap-1 columns of a true entry (dilate each row)
  cs = np.concatenate([np.zeros((m, 1), np.int32), np.cumsum(gt, axis=1, dtype=np.int32)], axis=1)
  cols = np.arange(n)
  lo = np.clip(cols - (neg_gap - 1), 0, n)
  hi = np.clip(cols + neg_gap, 0, n)
  allowed_MxN = (cs[:, hi] - cs[:, lo]) == 0
  rows = np.arange(m)[:, None]
  if in_sequence:
    allowed_MxN &= cols[None, :] < rows
  else:
    allowed_MxN &= np.abs(rows - cols[None, :]) >= neg_gap
  neg = []
  for i, _ in pos:
    row = np.flatnonzero(allowed_MxN[i])
    if len(row) == 0:
      continue
    neg.append((i, rng.choice(row)))
  if len(neg) < len(pos):  # rows with no allowed negative: draw from anywhere allowed
    flat = np.flatnonzero(allowed_MxN)
    require(len(flat) > 0, f"no negative pair is at least {neg_gap} frames from every true entry; lower neg_gap")
    extra = rng.choice(flat, len(pos) - len(neg), replace=len(flat) < len(pos) - len(neg))
    neg.extend(zip(*np.unravel_index(extra, (m, n))))
  neg = np.asarray(neg, np.int64)
  pairs = np.concatenate([pos.astype(np.int64), neg])
  labels = np.r_[np.ones(len(pos), bool), np.zeros(len(neg), bool)]
  return pairs, labels
