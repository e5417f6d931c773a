"""The Nordland recipe: a Siamese embedding trained on summer / winter frame pairs, from scratch,
fused with two training-free descriptors: high-passed pixels and HOG.

lcd train --config configs/nordland_siamese.py --workdir DIR \\
    --config.data=nordland:/work/shared/datasets/nordland64/nordland64_A.npz
lcd eval --workdir DIR --dataset nordland:/work/shared/datasets/nordland64/nordland64_A.npz,split=val

Chosen on a tuning slice held out of the training split (--config.tune_fraction=0.25:
trained on frames 0-1608 of section A, scored on 1609-2145; the validation fifth
2146-2681 was not looked at while choosing). On that slice, 500 steps of the
small encoder ((8,), (16,), (32,)) gave R@1 (HOG 0.351):
  exact-frame positives instead of GT's |t-i|<=1 ........ 0.526 vs 0.410
  no shift augmentation (frames are aligned) ............ 0.526 vs 0.483 (shift 1), 0.17 (shift 4, 600 steps)
  triplet semi-hard vs batch-hard / batch-all / contrastive  0.526 / 0.530 / 0.476 / 0.319
  autoencoder encoder as the start (500 AE steps) ....... 0.459 (scratch 0.526)
  per-image standardisation, dropout 0.2, shift-free stronger photometric jitter,
  look-alike hard batches: 0.504, 0.479, 0.489, 0.506 (none helped)
  wider encoder ((16,), (32,), (64,)) ................... 0.558; with weight decay 0.05: 0.567
and with the wider encoder and weight decay 0.05:
  800 steps: 0.576 (seed 0), 0.560 (seed 1); batch 128: 0.567 (500 steps)
  lca_dim 16 + embed_dim 256: 0.584 (500 steps, seed 0), 0.571 (800 steps, seed 1)
  a fourth stage (128): 0.528; the pre-LCA maps as the branch feature: 0.556;
  mirrored pairs 0.554, cutout 0.3: 0.528 (none helped)
So: the wider encoder from scratch (no pretraining), semi-hard triplets on
exact cross-season pairs, brightness / contrast jitter, weight decay.
That recipe (800 steps, seed 0): tune slice 0.575 (AP 0.446); val R@1 0.438 (HOG 0.274).

Issue #5 (2x HOG), same tuning slice, 800 steps, seed 0 unless said; R@1 (AP):
  input normalisation inside the model: patch (SeqSLAM-style, 8x8 window, eps 0.05)
  0.565 (0.435); local high-pass (4x4 local mean removed) 0.526 (0.377): none helped.
  Training-free pixel descriptors on the slice: raw 0.254, patch-normalised 8x8 eps 0.02
  0.396, high-passed 4x4 (local mean removed, no std division) 0.588 (0.458);
  windows 2 / 6 / 8: 0.562 / 0.584 / 0.575. The learned embedding and that descriptor
  fail on different frames, so the descriptor fuses them (model.pixel_weight w:
  squared distance = (1 - w) x embedding's + w x pixel descriptor's); with the 0.575 net:
    w 0.8 / 0.7 / 0.6 / 0.5 .............................. 0.681 / 0.683 / 0.688 / 0.681
    + the embedding averaged over 1-pixel horizontal shifts (model.tta_shifts=(-1, 0, 1);
      net alone 0.575 -> 0.595): w 0.6 0.701 (0.593), w 0.5 0.683
    trained on the fused distance (pixel_in_loss, w 0.6, no shifts): 0.664 (post-hoc 0.688)
  then with w 0.6 and the shifts:
    gamma 0.3 + blur 0.5 augmentation 0.696 (net alone 0.562); 1500 steps 0.675 (net 0.552);
    500 steps 0.685; weight decay 0.2 0.687
    PCA whitening of the embedding fitted on the training frames: net alone 0.575 -> 0.627
      (256 dims, eigenvalues ^ -0.5), not used (the loop's checkpoint cannot carry it)
    an ensemble of two encoders + heads (model.members=2, each trained on its own triplet
      loss, same batches): net alone 0.612 (shifts 0.632); fused w 0.6 0.701 (0.582),
      w 0.5 0.709 (0.590)
  that recipe (two members, w 0.5, shifts) run as it is: tune 0.709 (0.590); val R@1
  0.511 (AP 0.278) = 1.87x HOG. The val figure was looked at here, once; the step below
  was still chosen on the tuning slice only (with the ensemble's weights):
    HOG (model.hog_weight v, a JAX port of the HOG baseline) fused in as a third part:
    net / pixels / HOG 0.5 / 0.5 / 0 0.709; 0.45 / 0.45 / 0.1 0.713; 0.4 / 0.4 / 0.2 0.722;
    0.5 / 0.3 / 0.2 0.720; 0.4 / 0.3 / 0.3 0.726; 0.35 / 0.35 / 0.3 0.733 (0.627; 0.731 with
    the numpy HOG); 0.3 / 0.35 / 0.35 0.729; 0.35 / 0.4 / 0.25 0.726. Also, without HOG:
    2-D shifts (dx, dy in -1..1) for the embedding 0.713 instead of 0.709 (not worth 3x
    the encoding); shifts -2..2 0.703.
So now: two members, each as above, embeddings averaged over shifts -1, 0, 1, fused
with the 4x4 high-passed pixels and HOG (squared distance 0.35 net + 0.35 pixels + 0.3 HOG).
Tuning slice: R@1 0.733, AP 0.627 (HOG 0.351, AP 0.130) = 2.09x. Validation fifth,
after choosing: R@1 0.5485 (294 of 536 queries), AP 0.314, vs HOG 0.2743 (147), AP 0.084:
2.00x, exactly at the goal with no margin (seed-to-seed spread on the slice is about
+-0.015). The run takes 4.5 min (4 m 28 s wall, 4.2 min of it training) on this
2-core machine shared with other work (load average 2.3-3.6 during the run); 7 ms / query.

Learned whitening (2026-12-13e; same tuning slice: that recipe trained once with
--config.tune_fraction=0.25, then linear maps fitted on the training frames' summer / winter
pairs and scored post hoc; R@1 (AP)):
  the recipe as it was ........................................ 0.733 (0.627), net alone 0.632
  PCA whitening of the net part (256 dims, eigenvalues ^ -1/4) . fused 0.746-0.748, net alone 0.668-0.675
  learned whitening of the net part (within-pair covariance ^ -1/2, shrink 0.3 / 1.0):
    net alone 0.683 / 0.685; fused 0.750 / 0.737 (0.756 with weights 0.45 / 0.3 / 0.25)
  learned whitening of HOG alone: 0.351 -> 0.586; of the pixels alone: 0.591 -> 0.618
  net and HOG whitened 0.787; net and pixels 0.772; all three (shrink 1.0, weights unchanged)
    0.785 (0.678); other shrinks (0.3-3), weights and 256 / 512 kept dimensions: 0.776-0.789
So now: all three parts whitened, one rule for every part (shrink 1.0, fusion weights as
before): model.whiten = "pairs". Fitted inside the run (train/siamese.py after_training;
training itself is bit-identical, the same loss at every step): tuning slice R@1 0.785
(AP 0.677) = 2.24x HOG.
"""

import os

import ml_collections

from lcd_jax.config_utils import load_module


def get_config() -> ml_collections.ConfigDict:
  c = load_module(os.path.join(os.path.dirname(os.path.abspath(__file__)), "siamese.py")).get_config()
  c.data = "nordland:../shared/datasets/nordland64/nordland64_A.npz"
  c.model.input_size = (32, 64)             # Nordland64 frames as they are
  c.model.stages = ((16,), (32,), (64,))    # -> 4 x 8 x 64 before the LCA
  c.model.lca_dim = 16                      # code 64 x 16 = 1024 values
  c.model.head = "embedding"
  c.model.embed_dim = 256
  c.model.distance = "euclidean"
  c.model.members = 2                       # an ensemble of two encoders + heads (embeddings joined)
  c.model.pixel_weight = 0.35               # fused with the high-passed pixels (no parameters) ...
  c.model.pixel_window = 4                  # (local mean over 4 x 4 removed)
  c.model.hog_weight = 0.3                  # ... and HOG: squared distance 0.35 net + 0.35 pix + 0.3 HOG
  c.model.tta_shifts = (-1, 0, 1)           # describe: embeddings averaged over 1-pixel horizontal shifts
  c.model.whiten = "pairs"                  # each of the three parts whitened by a map fitted on the training
  c.model.whiten_shrink = 1.0               # pairs after training (models/whitening.py)
  c.loss = "triplet"
  c.mining = "semi_hard"
  c.margin = 0.3
  c.pairs.neg_gap = 5                       # negatives >= 5 frames (50 s of the ride) from any match
  c.pairs.positive_radius = 0               # summer i <-> winter i only
  c.pairs.per_group = 2
  c.init = "scratch"                        # the autoencoder start scored lower on the tuning slice
  c.augment.enabled = True
  c.augment.brightness = 0.2
  c.augment.contrast = 0.2
  c.augment.shift = 0
  c.optimizer = "adamw"
  c.weight_decay = 0.05
  c.learning_rate = 1e-3
  c.batch_size = 64                         # 32 places x (summer, winter)
  c.num_steps = 800
  c.warmup_steps = 50
  c.eval.neg_gap = 5
  c.log_every = 50
  c.checkpoint_every = 200
  return c
