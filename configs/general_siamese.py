"""The general place descriptor: one Siamese embedding trained on many kinds of place, fused
with HOG at two cell sizes, each part whitened on the training pairs.

lcd train --config configs/general_siamese.py --workdir runs/general          # nine worlds (the demo)
lcd train --config configs/general_siamese.py --workdir runs/general_real --config.num_steps=1600 \
    "--config.data=$W3;nordland:$S/nordland64/nordland64_A.npz;vprbench:$S/sped607,size=74x99"
    # W3 = worlds 1-3 (synthetic:frames=2000,seed=1;...seed=2;...seed=3), S=../shared/datasets: also
    # Nordland A's and SPED's first four fifths. Beside real data, three worlds beat all nine on the
    # real validation sets (R@1 SPED 0.777 vs 0.752, Nordland 0.597 vs 0.569; experiments/2026-12-22_traversal_centring.md)
lcd eval --workdir runs/general --dataset SPEC --seq 15 --verify 5

Places it must recognise are places it has never seen (other buildings, seasons, day and
night), so it learns from nine procedural worlds (TRAINING_SEEDS; the demo tests on seed 0)
and, where ../shared is present, from real cross-condition pairs. Every image is resized to
64 x 128, a middle ground between the world's 96 x 336 and SPED's ~74 x 99 (HOG there:
world 1 R@1 0.488 vs 0.529 at 96 x 336; SPED's first fifths 0.506 vs 0.494 at 64 x 96),
whose HOG (3,780 values) is small enough to whiten; the high-passed pixels (8,192) are not.
The fusion is net 0.3 + HOG 0.4 + HOG of 16-pixel cells 0.3 (squared distances), each part
whitened and then reduced to its leading 1,024 / 256 directions (1,536 values in all). On
the held-out sets the whitened HOGs alone beat the net alone, and together (reduced) they beat
the earlier net 0.6 + HOG 0.4: R@1 SPED 0.669 -> 0.752, Nordland 0.519 -> 0.558, world 4 0.494 ->
0.539 (experiments/2026-12-20_whitened_hog_fusion.md). Recipe as the Nordland one (configs/nordland_siamese.py):
semi-hard triplets from scratch, weight decay, the fused and whitened descriptor;
photometric jitter (brightness, contrast, gamma, blur) and 2-pixel shifts, since the
cameras it will meet differ from these.
"""

import os

import ml_collections

from lcd_jax.config_utils import load_module

# Nine worlds: seed 0 is the demo's test world, 4-6 tuning and 7-9 check worlds. More places taught more:
# 3 -> 9 worlds at 300 steps lifted R@1 on world 4 0.494 -> 0.533, SPED val 0.628 -> 0.669, Nordland val
# 0.515 -> 0.526 (experiments/2026-12-22_traversal_centring.md). 2000 frames each, so val fifths have loops.
TRAINING_SEEDS = (1, 2, 3, 10, 11, 12, 13, 14, 15)
WORLDS = ";".join(f"synthetic:frames=2000,seed={s}" for s in TRAINING_SEEDS)


def get_config() -> ml_collections.ConfigDict:
  """configs/siamese.py with these changes (everything not set here is its default)."""
  c = load_module(os.path.join(os.path.dirname(os.path.abspath(__file__)), "siamese.py")).get_config()
  c.data = WORLDS
  c.model.input_size = (64, 128)
  c.model.stages = ((16,), (32,), (64,))    # -> 8 x 16 x 64 before the LCA
  c.model.lca_dim = 16
  c.model.head = "embedding"
  c.model.embed_dim = 256
  c.model.hog_weight = 0.4                  # squared distance 0.3 net + 0.4 HOG + 0.3 coarse HOG
  c.model.hog_coarse_weight = 0.3
  c.model.whiten = "pairs"
  c.model.whiten_dims.hog = 1024            # 4,792 -> 1,536 dimensions, as accurate on the tuning sets
  c.model.whiten_dims.hog_coarse = 256
  c.loss = "triplet"
  c.mining = "semi_hard"
  c.margin = 0.3
  c.augment.brightness = 0.3
  c.augment.contrast = 0.3
  c.augment.gamma = 0.3
  c.augment.blur = 0.5
  c.augment.shift = 2
  c.weight_decay = 0.05
  c.batch_size = 64
  # The demo's too: 600 steps instead of 300 lifted the detector on dense world 4 from 0.804 / 0.232 /
  # 0.716 to 0.826 / 0.206 / 0.735 and single images on SPED val 0.669 -> 0.702, for ~2.5 min more
  # (experiments/2026-12-24_test_time_and_two_recipes.md).
  c.num_steps = 600
  c.checkpoint_every = 200
  return c
