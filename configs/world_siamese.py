"""The demo's model: a Siamese triplet embedding trained on the procedural world's ground truth.

lcd train --config configs/world_siamese.py --workdir runs/world_siamese
lcd eval --workdir runs/world_siamese --dataset synthetic:frames=2000,seed=0 --baselines hog

Seed 002's encoder widths at the world's 96x336, trained from scratch with
semi-hard triplets (the best loss and start of the Nordland ablation in the
README) on world seed 1, so that the demo can evaluate on an unseen world
(seed 0). Measured (idle 2-core CPU, 400 steps, 85 s): R@1 0.444 on the last
fifth of world 1, 0.349 on world 0 (HOG 0.570, raw 0.333, the autoencoder's
code ~0.10). A wider encoder ((16,), (32,), (64,)) at 48x168, 800 steps,
reached 0.750 on world 1's last fifth but only 0.441 on world 0: it learns
world 1's textures, not places; more worlds, not more steps, is what would help.
2026-12-13e: the embedding whitened by a map fitted on world 1's loop pairs after training
(model.whiten = pairs, chosen on Nordland's tuning slice, tried here once): on world 0
R@1 0.335 -> 0.417, AP 0.118 -> 0.198; the demo's detector 0.181 -> 0.249 (AP 0.063 -> 0.133).
"""

import os

import ml_collections

from lcd_jax.config_utils import load_module


def get_config() -> ml_collections.ConfigDict:
  c = load_module(os.path.join(os.path.dirname(os.path.abspath(__file__)), "siamese.py")).get_config()
  c.data = "synthetic:frames=2000,seed=1"
  c.model.head = "embedding"
  c.model.distance = "euclidean"
  c.loss = "triplet"
  c.mining = "semi_hard"
  c.margin = 0.3
  c.init = "scratch"
  c.batch_size = 32
  c.num_steps = 400
  c.model.whiten = "pairs"                  # learned whitening of the embedding (models/whitening.py)
  c.checkpoint_every = 100
  return c
