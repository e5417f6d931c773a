"""Seed 000's ablation: loss (contrastive, triplet, BCE, triplet on the learned Mahalanobis distance)
x start (scratch, autoencoder encoder) x seeds.

lcd sweep --config configs/ablation_siamese.py --workdir runs/ablation \\
    --config.data=nordland:../shared/datasets/nordland64/nordland64_A.npz [--where seed=0]

BCE trains seed 000's concat head (4 dense layers -> sigmoid); contrastive and
triplet (semi-hard mining) train the embedding head (Euclidean distance on
L2-normalised embeddings), each with its own margin. The autoencoder points
share one autoencoder, trained first in DIR/autoencoder (`config.pretrain`,
same encoder, same training split). Sized for 32x64 Nordland frames and about
a minute per point on a 2-core CPU; everything else is configs/siamese.py.
"""

import os

import ml_collections

from lcd_jax.config_utils import load_module

# (loss, head, margin): margins in Euclidean units on the unit sphere (distances in [0, 2])
LOSSES = (("contrastive", "embedding", 1.0), ("triplet", "embedding", 0.3), ("bce", "concat", 0.0))
INITS = ("scratch", "autoencoder")
SEEDS = (0, 1)


def get_config() -> ml_collections.ConfigDict:
  c = load_module(os.path.join(os.path.dirname(os.path.abspath(__file__)), "siamese.py")).get_config()
  c.model.input_size = (32, 64)
  c.model.stages = ((8,), (16,), (32,))     # one conv per stage: ~2x faster than seed 002's table at 32x64
  c.model.lca_dim = 8
  c.mining = "semi_hard"
  c.pairs.neg_gap = 5
  c.pairs.positive_radius = 0               # Nordland: train on the same frame only (neighbours are 10 s away)
  c.eval.neg_gap = 5
  c.augment.shift = 0                       # the frames are aligned; shifts cost R@1 (0.53 -> 0.48 at shift 1)
  c.batch_size = 64
  c.num_steps = 250
  c.warmup_steps = 25
  c.pretrain.num_steps = 250
  c.pretrain.warmup_steps = 25
  c.log_every = 25
  return c


def get_sweep() -> list[dict]:
  points = [{"loss": loss, "model.head": head, "margin": margin, "init": init, "seed": seed}
            for loss, head, margin in LOSSES for init in INITS for seed in SEEDS]
  # Seed 000's learned custom distance: triplets on a Mahalanobis distance (a learned matrix L).
  points += [{"loss": "triplet", "model.head": "embedding", "model.distance": "mahalanobis", "margin": 0.3,
              "init": init, "seed": seed} for init in INITS for seed in SEEDS]
  return points
