"""The detector's word row: a bag-of-words row fused with the model's, weighted by how often the
two agree on this stream.

Under one condition (indoor loops within one sequence) the ORB words of the frames find places
that the learned descriptor misses; across seasons or day and night they find few and only add
noise. Which case a stream is needs no labels: among the queries whose model row peaks clearly
(its best standardised score at least `PEAK_MARGIN` above the expected best of that many unrelated
frames, sqrt(2 ln N)), count how often the words' best frame lies within `AGREE_FRAMES` of the
model's (the same frame across traversals). With `hits` of `n` such queries so far,

    a = (hits + PRIOR_QUERIES * a0) / (n + PRIOR_QUERIES)
    lambda = words_weight * clip((a - words_agree_low) / (words_agree_high - words_agree_low), 0, 1)
    row = standardise(model_z + lambda * words_z)

The prior's agreement a0 is `words_agree_high` within one sequence, which is mostly one condition,
so a short stream (the 100-frame stand-ins for indoor loops have 5-14 sure queries) starts with the
words at full weight until its sure queries disagree; it is 0 across traversals (another season,
day and night), where the words must earn their weight.

The fused row is standardised again, so the calibrated threshold keeps its meaning whatever
lambda is. The words are those of the frame's verification ORB features (geometry.py), which
the verification then reuses.
"""

from __future__ import annotations

import numpy as np

from lcd_jax import words
from lcd_jax.eval import sequence

PEAK_MARGIN = 1.0     # z-units above sqrt(2 ln N): a query the model is sure of
AGREE_FRAMES = 3      # in-sequence: frames between the two best matches that still agree
PRIOR_QUERIES = 10    # sure queries of prior: at words_agree_high in one sequence, at 0 across traversals


def weight(agreement: tuple[int, int], max_weight: float, low: float, high: float, *, in_sequence: bool) -> float:
  """lambda for the next query, from (hits, sure queries) so far."""
  hits, n = agreement
  prior = high if in_sequence else 0.0
  a = (hits + PRIOR_QUERIES * prior) / (n + PRIOR_QUERIES)
  return max_weight * min(1.0, max(0.0, (a - low) / (high - low)))


def fuse(model_z: np.ndarray, words_q: np.ndarray, words_db: np.ndarray, agreement: tuple[int, int], *,
         max_weight: float, low: float, high: float, in_sequence: bool) -> tuple[np.ndarray, tuple[int, int]]:
  """(the fused standardised row, the agreement counts after this query).

  model_z: the query's standardised model row (finite, not empty); words_q (K,), words_db (N, K):
  word vectors. The word row is scored only when it counts or the query is sure (3 ms at 10k frames)."""
  lam = weight(agreement, max_weight, low, high, in_sequence=in_sequence)
  j_model = int(np.argmax(model_z))
  sure = model_z[j_model] - sequence.expected_best(model_z) >= PEAK_MARGIN
  if lam <= 0.0 and not sure:
    return model_z, agreement
  word_z = sequence.standardize_rows(words.scores(words_q, words_db), None)[0]   # NaN: a frame without words
  usable = np.isfinite(word_z)
  if not usable.any():
    return model_z, agreement
  if sure:
    j_words = int(np.argmax(np.where(usable, word_z, -np.inf)))
    found = word_z[j_words] > 0   # a flat row (no word shared with any frame) found nothing
    close = found and abs(j_model - j_words) <= (AGREE_FRAMES if in_sequence else 0)
    agreement = (agreement[0] + int(close), agreement[1] + 1)
  if lam <= 0.0:
    return model_z, agreement
  return sequence.standardize_row(model_z + lam * np.where(usable, word_z, 0.0)), agreement
