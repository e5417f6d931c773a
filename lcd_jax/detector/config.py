"""Default configuration of the online loop detector (`configs/detector.py` returns it).

Kept inside the package so that `LoopDetector(None, model)` and `lcd detect`
work from an installed wheel too; every field is typed and set.
"""

from __future__ import annotations

import ml_collections

from lcd_jax import geometry, local_match


def default_config() -> ml_collections.ConfigDict:
  c = ml_collections.ConfigDict()
  # Two-tier pipeline (seed 001). Scores are cosine similarities of the model's
  # L2-normalised features, so every threshold lives in [-1, 1].
  c.mode = "sequence"          # sequence: Data(L) over every allowed frame, sequence-matched and geometrically
                               # verified | two_tier (seed 001): Data(H) ranges, then Data(L) | single: Data(L) argmax
  # mode = sequence: score = the mean standardised similarity along the best trajectory of the last
  # `sequence` (or the automatic number of) queries (eval/sequence.py), + verify_weight x inliers / (inliers + min_inliers)
  # + local_weight x the local block score for the best of its top `verify_top_k` candidates (geometry.py,
  # local_match.py); a loop when score >= threshold.
  c.sequence = 0              # queries; 0 = auto: in-sequence 15, 8 or 5 as neighbouring frames change slowly or
                               # fast (detector/auto_length.py: 15 suits video rates, 5 frames 8x further apart; worlds
                               # 4 and 6, experiments/), across traversals 15 (best on Nordland val)
  c.verify_top_k = 5
  c.verify_weight = geometry.VERIFY_WEIGHT   # z-units that a full inlier score adds
  c.local_weight = local_match.LOCAL_WEIGHT  # z-units that a full local block score adds, in-sequence, beside ORB (0 = off)
  c.threshold = 2.5            # z-units; `lcd detect` uses the model's calibrated one (detector_calibration.json)
  c.words_weight = 1.0         # mode = sequence: the ORB word row's largest weight, reached as the words agree with
                               # the model on this stream's clear queries (one condition, e.g. indoors); 0 = off (word_row.py)
  c.words_agree_low = 0.30     # agreement at which the word row starts to count (seasons and light: 0.14-0.49)
  c.words_agree_high = 0.45    # ... and at which it counts fully (one condition: 0.50-0.65; experiments/)
  c.shift_steps = 2            # mode = sequence: each query is also matched slid sideways by up to this many
                               # steps each way, the best kept less a penalty (eval/shifts.py; 0 = off): world 4
                               # R@1 0.651 -> 0.760 with 15 queries, Nordland val within 0.005 (experiments/)
  c.shift_fraction = 1 / 16    # of the image width per step
  c.shift_penalty = 0.5        # per step, in units of the unshifted row's standard deviation
  c.size_correction = True     # minus the expected best of N unrelated candidates (the sequence row's spread x
                               # sqrt(2 ln N)), so a threshold fitted on short sequences holds on long ones
  c.alpha = 0.0                # Data(H): a key frame whose Data(H) similarity >= alpha opens its frame range
  c.beta = 0.6                 # key frames: a frame whose similarity to the reference frame (for the frame after a key
                               # frame: to that key frame) < beta is a new key frame
  c.gamma = 0.4                # Data(L): a frame of an open range with low-dim similarity >= gamma is a loop
                               # (whitened models, model.whiten=pairs, score true revisits lower: ~0.2 suits
                               # them, e.g. Nordland R@1 0.138 vs 0.037 at 0.4; experiments/2026-12-13_results.md)
  c.exclude = 50               # exclusion window: query i may match only frames j <= i - exclude
  c.top_k = 16                 # key frames fetched from Data(H) per query (those >= alpha open ranges)
  c.range_margin = 2           # frames added on both sides of a key frame's range
  c.consistency = 2            # two_tier / single: report a loop once k consecutive queries agree (1 = off)
  c.consistency_tol = 4        # frames: consecutive matches agree when |j_t - j_(t-1)| <= tol
  c.data_h = "low"             # features of Data(H): low (the metric-trained descriptor: two_tier then matches
                               # single-stage search on worlds 1 and 4, 35% cheaper) | high (pre-bottleneck
                               # maps, seed 001: R@1 0.447 vs 0.567 on world 1; experiments/2026-12-16_map_correction.md)
  c.keyframe_feature = "low"   # descriptor compared with beta: low | high
  c.center = "mean"            # mean: centre features on a mean feature (calibrate() or warm-up) | none
  c.center_frames = 50         # warm-up frames that give the mean when calibrate() was not called
  c.index = "exact"            # Data(H) / Data(L) search backend: exact | faiss | hamming (approximate)
  c.data_h_dtype = "int8"      # Data(H) storage in the exact index: int8 (per-row scale; 1/4 of the memory,
                               # ~2x faster search, scores within ~1e-3) | float16 | float32

  # Dynamic-object masking before encoding (seed 001's preprocessing).
  c.mask = "none"              # none | motion | segmenter:WORKDIR
  c.fill = "mean"              # how masked pixels are filled: mean | inpaint
  c.motion = ml_collections.ConfigDict()
  c.motion.model = "fundamental"   # ego-motion fitted to the flow: fundamental | homography | affine
  c.motion.threshold = 1.5         # residual flow (working pixels) above which a pixel is dynamic
  c.motion.scale = 0.5             # flow computed at this fraction of the image size
  c.motion.dilate = 2
  c.motion.min_area = 12

  # Geometric verification (ORB + RANSAC fundamental matrix; skipped, with the reason in
  # `LoopDetector.geometry_skipped`, for frames under min_source_height).
  c.geometric = ml_collections.ConfigDict()
  c.geometric.enabled = True
  c.geometric.required = False     # drop loops that fail the check (else report them with verified=False)
  c.geometric.n_features = 500
  c.geometric.ratio = 0.8          # Lowe ratio test
  c.geometric.ransac_threshold = 2.0
  c.geometric.min_inliers = 20     # unrelated textures reach 11-15 inliers by chance
  c.geometric.min_height = 192     # small frames are upscaled to this height before ORB
  c.geometric.min_source_height = 48
  return c
