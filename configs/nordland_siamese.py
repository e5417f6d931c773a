"""The Nordland recipe: a Siamese embedding trained on summer / winter frame pairs, from scratch.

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
So: the wider encoder from scratch (no pretraining), semi-hard triplets on
exact cross-season pairs, brightness / contrast jitter, weight decay.
"""

import os

import ml_collections

from lcd_jax.config_utils import load_module


def get_config() -> ml_collections.ConfigDict:
  c = load_module(os.path.join(os.path.dirname(os.path.abspath(__file__)), "siamese.py")).get_config()
  c.data = "nordland:../shared/datasets/nordland64/nordland64_A.npz"
  c.model.input_size = (32, 64)             # Nordland64 frames as they are
  c.model.stages = ((16,), (32,), (64,))    # -> 4 x 8 x 64 before the LCA
  c.model.lca_dim = 8                       # code 64 x 8 = 512 values
  c.model.head = "embedding"
  c.model.embed_dim = 128
  c.model.distance = "euclidean"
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
