"""The online loop detector; the defaults live in `lcd_jax/detector/config.py` so that an
installed package has them too.

lcd detect --workdir runs/ae --dataset synthetic:frames=2000,seed=1 --out loops.csv \
    [--config configs/detector.py] [--config.top_k=8] [--alpha 0.9 --beta 0.9 --gamma 0.9]

Fields (all similarities are cosines of L2-normalised features, in [-1, 1]):
  mode            sequence (default: Data(L) over every frame, sequence-matched, verified) |
                  two_tier (seed 001: Data(H) ranges, then Data(L)) | single (Data(L) argmax)
  sequence        mode sequence: queries per trajectory; 0 (default) = 15, 8 or 5, picked from how
                  fast the stream's last 100 frames change (15 across traversals)
  threshold       mode sequence: the score a loop needs (z-units); `lcd detect` uses the model's
                  calibrated one
  alpha           Data(H) gate: key frames at least this similar open their frame ranges
  beta            key-frame rule: a frame less similar than beta to the reference frame is a key frame
  gamma           Data(L) gate: the best frame of the open ranges is a loop when at least this similar
  exclude         exclusion window (frames); `lcd detect` uses the dataset's window when it has one
  top_k           key frames fetched from Data(H) per query
  range_margin    frames added on both sides of a key frame's range
  consistency     k: consecutive agreeing candidates needed before a loop is reported (1 = off)
  consistency_tol frames: consecutive matches agree when |j_t - j_(t-1)| <= tol
  data_h          high (seed 001: the pre-bottleneck maps) | low (ablation: the Data(L) descriptor)
  keyframe_feature low | high: the descriptor compared with beta
  center          mean: features centred on a mean feature (calibrate() or the first center_frames) | none
  index           exact | faiss | hamming (Data(H) and single-stage Data(L) search, lcd_jax.index)
  data_h_dtype    int8 (default: per-row scale, a quarter of the memory, ~2x faster search, scores
                  within ~1e-3) | float16 | float32: how the exact index stores Data(H)
  mask, fill      none | motion | segmenter:WORKDIR; masked pixels filled with mean | inpaint
  motion.*        motion-mask knobs (ego-motion model, residual threshold, working scale, ...)
  geometric.*     ORB + RANSAC verification (enabled, required, n_features, ratio, ...)
  verify_top_k, verify_weight
                  mode sequence: candidates checked per query, and what a full inlier score adds (z-units)
  local_weight    mode sequence, within one sequence: what a full local HOG-block score adds beside it
                  (lcd_jax/local_match.py; 0 = off)
  shift_steps     mode sequence: each query also matched slid sideways by up to this many steps
                  of shift_fraction of the width, less shift_penalty x its row's spread a step (0 = off)
  words_weight    mode sequence: the ORB-word row's largest weight, given as the words agree with the model (0 = off)
  words_agree_low, words_agree_high
                  the agreement of words and model at which the word row starts to count, and counts fully
"""

import ml_collections

from lcd_jax.detector.config import default_config


def get_config() -> ml_collections.ConfigDict:
  return default_config()
