"""Sequence matching over any descriptor's similarity matrix (SeqSLAM's idea, for every method).

A query rarely stands alone: the frames before it (and, across traversals, after it)
revisit the neighbours of its match in order. `sequence_similarity(S, ...)` scores
each (query q, database frame d) by the mean similarity along a straight trajectory
of `length` queries q + k through database frames d + round(v k), best over the
velocities v. In-sequence data is matched causally (k <= 0: an online system sees
only past frames) and with negative velocities too (a loop driven backwards);
cross-traversal data centres the window on q, as PROTOCOL.md allows.

Before matching, every query row is standardised (its mean over the allowed
database frames subtracted, divided by its std): a query whose frames all look alike
(a tunnel, a blank wall) then cannot dominate the sum. Entries a query may not use
(the exclusion window) are missing, not zeros: they neither help nor hurt a
trajectory, which needs at least `min_fraction` of its steps.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from lcd_jax.errors import require

FORWARD = (0.8, 1.0, 1.25)
# Why a stage or the detector matches single frames on a dataset whose list order is not motion.
UNORDERED = ("its frames are not in capture order (ordered=0, e.g. a VPR-Bench set of place pairs), so "
             "sequence matching is skipped; pass ordered=1 in the spec if they are")
BOTH_WAYS = (-1.25, -1.0, -0.8, 0.8, 1.0, 1.25)

@dataclasses.dataclass(frozen=True)
class SequenceParams:
  length: int = 15                 # queries per trajectory (1 = off); the detector's default
  velocities: tuple | None = None  # database frames per query; None: BOTH_WAYS in-sequence, FORWARD across
  min_fraction: float = 0.5        # a trajectory needs at least this share of its steps inside the data

  def __post_init__(self):
    require(int(self.length) >= 1, f"sequence length must be >= 1 query, got {self.length}")
    require(0.0 < float(self.min_fraction) <= 1.0, f"sequence min_fraction must be in (0, 1], got {self.min_fraction}")


def allowed_mask(m: int, n: int, exclude: int | None) -> np.ndarray | None:
  """(M, N) bool of the entries a query may use: j <= i - exclude in-sequence, None (all) across."""
  if exclude is None:
    return None
  return np.arange(n)[None, :] <= (np.arange(m)[:, None] - int(exclude))


def standardize_rows(S_MxN: np.ndarray, allowed_MxN: np.ndarray | None) -> np.ndarray:
  """(S - row mean) / row std over each row's allowed, finite entries; the others NaN."""
  S = np.array(S_MxN, np.float32)
  S[~np.isfinite(S)] = np.nan   # a method's "no score" (-inf) is missing, like an excluded entry
  if allowed_MxN is not None:
    S[~allowed_MxN] = np.nan
  with np.errstate(invalid="ignore", divide="ignore"):
    count = np.sum(~np.isnan(S), axis=1, keepdims=True)
    mean = np.nansum(S, axis=1, keepdims=True) / np.maximum(count, 1)
    var = np.nansum((S - mean) ** 2, axis=1, keepdims=True) / np.maximum(count, 1)
  return (S - mean) / np.where(var > 1e-12, np.sqrt(var), np.inf).astype(np.float32)


def _trajectories(params: SequenceParams, *, in_sequence: bool, causal: bool):
  """(query steps k, the distinct database offset patterns round(v k), steps a trajectory needs)."""
  L = int(params.length)
  steps = np.arange(-(L - 1), 1) if causal else np.arange(L) - L // 2
  velocities = params.velocities or (BOTH_WAYS if in_sequence else FORWARD)
  patterns = sorted({tuple(int(np.floor(v * k + 0.5)) for k in steps) for v in velocities})
  return steps, patterns, max(1, int(np.ceil(float(params.min_fraction) * L)))


def standardize_row(s_N: np.ndarray) -> np.ndarray:
  """One query's row, standardised as `standardize_rows` does (all entries allowed)."""
  s = np.asarray(s_N, np.float32)
  if len(s) == 0:
    return s
  std = float(s.std())
  return ((s - s.mean()) / (std if std > 1e-6 else np.inf)).astype(np.float32)


def expected_best(scores_N: np.ndarray) -> float:
  """What the best of these N scores would reach by chance: their spread x sqrt(2 ln N), the
  expected maximum of N Gaussian draws. Subtracted from a query's scores, it makes the scores of
  queries with no loop nearly independent of how many frames they search."""
  n = len(scores_N)
  return float(np.std(scores_N) * np.sqrt(2.0 * np.log(max(n, 2)))) if n else 0.0


def size_corrected_rows(Z_MxN: np.ndarray) -> np.ndarray:
  """Each row minus `expected_best` of its finite entries (NaN / -inf entries stay missing)."""
  Z = np.array(Z_MxN, np.float32)
  for row in Z:
    ok = np.isfinite(row)
    row[ok] -= expected_best(row[ok])
  return Z


def online_sequence_row(history: list[np.ndarray], *, in_sequence: bool,
                        params: SequenceParams = SequenceParams()) -> np.ndarray:
  """The newest query's sequence-matched row, from the standardised rows of the last
  `length` queries (`history[-1]` the newest; each row as long as the database it could use
  then). Causal: equals `sequence_similarity`'s row in-sequence, where it is causal too."""
  require(len(history) > 0, "online_sequence_row: no query yet")
  newest = history[-1]
  n = len(newest)
  if int(params.length) == 1 or n == 0:
    return np.array(newest, np.float32)
  steps, patterns, need = _trajectories(params, in_sequence=in_sequence, causal=True)
  best = np.full(n, -np.inf, np.float32)
  for offsets in patterns:
    total = np.zeros(n, np.float32)
    count = np.zeros(n, np.int32)
    for k, off in zip(steps, offsets):
      if -k >= len(history):
        continue
      row = history[len(history) - 1 + int(k)]
      lo, hi = max(0, -int(off)), min(n, len(row) - int(off))   # j with 0 <= j + off < len(row)
      if lo < hi:
        total[lo:hi] += row[lo + off:hi + off]
        count[lo:hi] += 1
    np.maximum(best, np.where(count >= need, total / np.maximum(count, 1), -np.inf), out=best)
  return best


def _shifted(A_MxN: np.ndarray, dk: int, dj: int) -> np.ndarray:
  """B[i, j] = A[i + dk, j + dj] where that exists, else NaN."""
  m, n = A_MxN.shape
  B = np.full((m, n), np.nan, np.float32)
  i0, i1 = max(0, -dk), min(m, m - dk)
  j0, j1 = max(0, -dj), min(n, n - dj)
  if i0 < i1 and j0 < j1:
    B[i0:i1, j0:j1] = A_MxN[i0 + dk:i1 + dk, j0 + dj:j1 + dj]
  return B


def sequence_similarity(S_MxN: np.ndarray, *, in_sequence: bool, exclude: int | None = None,
                        params: SequenceParams = SequenceParams()) -> np.ndarray:
  """Sequence-matched similarity (queries x database, higher = more similar; -inf = no trajectory).

  in_sequence: causal windows, both directions, and `exclude` (the window) marks the entries
  each query may not use; across traversals the window is centred and nothing is excluded.
  """
  S_MxN = np.asarray(S_MxN)
  require(S_MxN.ndim == 2, f"sequence matching needs a 2-D similarity matrix, got shape {S_MxN.shape}")
  m, n = S_MxN.shape
  L = int(params.length)
  if in_sequence:
    require(exclude is not None and exclude >= 1, "in-sequence sequence matching needs an exclusion window >= 1")
    require(m > exclude, f"sequence of {m} frames is not longer than the exclusion window ({exclude}): "
                         "no query can match anything; use a longer sequence or a smaller --exclude")
  allowed = allowed_mask(m, n, exclude if in_sequence else None)
  Z = standardize_rows(S_MxN, allowed)
  if L == 1:
    return np.nan_to_num(Z, nan=-np.inf)
  steps, patterns, need = _trajectories(params, in_sequence=in_sequence, causal=in_sequence)
  best = np.full((m, n), -np.inf, np.float32)
  for offsets in patterns:
    total = np.zeros((m, n), np.float32)
    count = np.zeros((m, n), np.int32)
    for k, off in zip(steps, offsets):
      B = _shifted(Z, int(k), int(off))
      ok = ~np.isnan(B)
      total += np.where(ok, B, 0.0)
      count += ok
    mean = np.where(count >= need, total / np.maximum(count, 1), -np.inf)
    np.maximum(best, mean, out=best)
  if allowed is not None:
    best[~allowed] = -np.inf
  return best
