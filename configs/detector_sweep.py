"""Seed 001's Table I for our models: loop-closure accuracy over an alpha x gamma grid.

Run with the detector CLI (frames are masked and encoded once; every grid point
streams the cached features through a fresh detector; beta stays fixed, as in
the paper, so every point has the same key frames):

  lcd detect --workdir runs/ae_world --dataset synthetic:frames=2000,seed=1 \
      --sweep configs/detector_sweep.py --out table_world.md [--json table_world.json]
  lcd detect --workdir runs/ae_nordland \
      --dataset nordland:/work/shared/datasets/nordland64/nordland64_A.npz,split=val \
      --sweep configs/detector_sweep.py --out table_nordland.md

Cross-traversal data (Nordland): the summer traversal is streamed into the map
(key frames, Data(H), Data(L)), then every winter frame is a query (no
exclusion window; temporal consistency runs over the winter sequence).

The printed markdown has the accuracy grid in Table I's layout (rows alpha,
columns gamma), the AP grid, a long table of every metric, and the
single-stage search of the same model (argmax over every allowed frame) for
comparison. "Accuracy" (the paper does not define it) is our
`lcd_jax.detector.evaluate.gated_accuracy`: the fraction of queries that either
report a true loop or report nothing when there is none.

The grid reaches into the paper's values (alpha 0.7 - 0.8, gamma 0.8 - 0.9) and
lower ones: features are centred (detector config `center = "mean"`), so
unrelated frames score ~0 and the paper's scale applies, but our 300-step
encoders reach lower similarities for true revisits than the paper's CNN, and whitened
models (`model.whiten=pairs`) lower still (a true revisit ~0.2-0.4, unrelated frames ~0).
"""

import ml_collections

from lcd_jax.detector.config import default_config

ALPHAS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8)
GAMMAS = (0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)


def get_config() -> ml_collections.ConfigDict:
  c = default_config()
  c.mode = "two_tier"              # seed 001's pipeline: the one alpha and gamma gate
  c.beta = 0.6                     # fixed, as in the paper
  return c


def get_sweep() -> list[dict]:
  return [{"alpha": a, "gamma": g} for a in ALPHAS for g in GAMMAS]
