"""The detector's automatic sequence length (`sequence = 0`): how many queries a trajectory spans,
read from how fast the stream's frames change. A policy of the detector's, over any descriptor."""

from __future__ import annotations

import numpy as np

# For in-sequence streams: frames far apart share
# only a short stretch with their revisit, so they are matched over fewer queries. The stream's
# change ratio (`change_ratio`) picks AUTO_LENGTHS[i] for the first bound it is below (the last
# length above every bound). Worlds 1-6 at four frame rates: 0.62-0.74 at the two densest rates
# (15 best), 0.75-0.87 at 4x sparser (8 best), 0.88-0.97 at 8x (5 best); across traversals
# AUTO_LENGTHS[0] (experiments/2026-12-22_sequence_length_from_the_stream.md).
AUTO_LENGTHS = (15, 8, 5)
AUTO_BOUNDS = (0.76, 0.88)
CHANGE_FRAMES = 100   # the last frames of a stream whose changes pick the length
CHANGE_LAG = 4        # frames: the ratio compares the change to the previous frame with the change over this lag


def change_ratio(change_1: np.ndarray, change_lag: np.ndarray) -> float | None:
  """Median cosine distance of each frame to the previous one over the median distance to the frame
  CHANGE_LAG back: near 1 when neighbouring frames are already unrelated, lower the more slowly the
  view changes. Free of the descriptor's scale. None before 3 frames have both."""
  if min(len(change_1), len(change_lag)) < 3:
    return None
  far = float(np.median(change_lag))
  return float(np.median(change_1)) / far if far > 1e-9 else 1.0


def auto_length(ratio: float | None, *, in_sequence: bool = True) -> int:
  """The detector's sequence length for a stream of this change ratio (see AUTO_LENGTHS)."""
  if not in_sequence or ratio is None:
    return AUTO_LENGTHS[0]
  for length, bound in zip(AUTO_LENGTHS, AUTO_BOUNDS):
    if ratio < bound:
      return length
  return AUTO_LENGTHS[-1]
