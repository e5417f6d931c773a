"""Learned whitening from matched pairs: the fitted map, and a model trained with it."""

import os

import jax
import numpy as np
import pytest

import lcd_jax
from lcd_jax.config_utils import apply_overrides, load_config
from lcd_jax.errors import LcdError
from lcd_jax.models import whitening
from tests.conftest import tiny_nordland
from tests.test_siamese import SIAMESE, TINY


def test_fit_whitens_the_within_pair_covariance():
  rng = np.random.default_rng(0)
  places = rng.standard_normal((200, 6))
  season = np.zeros(6)
  season[0] = 5.0                                   # winter moves every place along axis 0
  x = np.concatenate([places, places + season + 0.1 * rng.standard_normal((200, 6))])
  pairs = np.stack([np.arange(200), np.arange(200) + 200], 1)
  w = whitening.fit(x, pairs, shrink=0.01)
  assert w["mean"].shape == (6,) and w["proj"].shape == (6, 6) and w["proj"].dtype == np.float32
  np.testing.assert_allclose(w["mean"], x.mean(0), atol=1e-5)
  diff = x[pairs[:, 0]] - x[pairs[:, 1]]
  c_w = diff.T @ diff / len(diff)
  lam = np.linalg.eigvalsh(c_w)
  # P^T (C_w + s mean(lambda) I) P = I
  reg = c_w + 0.01 * lam.mean() * np.eye(6)
  np.testing.assert_allclose(w["proj"].T @ reg @ w["proj"], np.eye(6), atol=1e-4)
  # the season direction is shrunk: a place's summer and winter views become neighbours
  def nearest(z):
    z = z / np.linalg.norm(z, axis=1, keepdims=True)
    return np.argmax(z[200:] @ z[:200].T, axis=1)
  before = np.mean(nearest(x - x.mean(0)) == np.arange(200))
  after = np.mean(nearest((x - w["mean"]) @ w["proj"]) == np.arange(200))
  assert before < 0.2 and after > 0.9


def test_within_pair_covariance_equals_the_pair_differences():
  """The Laplacian form equals the direct mean of (x_u - x_v)(x_u - x_v)^T, also when images
  belong to many pairs and a pair repeats."""
  rng = np.random.default_rng(1)
  x = rng.standard_normal((30, 5))
  pairs = np.concatenate([rng.integers(0, 30, (80, 2)), [[3, 7], [3, 7], [7, 3]]])
  diff = x[pairs[:, 0]] - x[pairs[:, 1]]
  np.testing.assert_allclose(whitening.within_pair_covariance(x, pairs), diff.T @ diff / len(diff), atol=1e-12)


def test_fit_rejects_bad_input():
  with pytest.raises(LcdError, match="no positive pairs"):
    whitening.fit(np.zeros((4, 3)), np.zeros((0, 2), int))
  with pytest.raises(LcdError, match="shrink"):
    whitening.fit(np.zeros((4, 3)), np.array([[0, 1]]), shrink=0.0)


def test_identity_until_fitted():
  import jax.numpy as jnp
  x = jnp.asarray(np.random.default_rng(1).standard_normal((3, 5)), jnp.float32)
  x = x / jnp.linalg.norm(x, axis=1, keepdims=True)
  mod = whitening.Whitening()
  v = mod.init(jax.random.key(0), x)
  np.testing.assert_allclose(np.asarray(mod.apply(v, x)), np.asarray(x), atol=1e-6)


def test_train_fits_whitening_into_the_final_checkpoint(tmp_path):
  """Training leaves the maps alone (identity at a mid-run checkpoint); the final checkpoint
  holds the fitted maps, and `describe` of the loaded model uses them."""
  from lcd_jax import checkpoint
  from lcd_jax.train import loop, siamese
  data = tiny_nordland(tmp_path / "nord.npz")
  config = apply_overrides(load_config(SIAMESE), {
      **TINY, "data": f"nordland:{data}", "loss": "triplet", "model.head": "embedding", "mining": "semi_hard",
      "model.pixel_weight": 0.3, "model.hog_weight": 0.2, "model.whiten": "pairs", "pairs.neg_gap": 3,
      "eval.neg_gap": 3, "pairs.positive_radius": 0, "batch_size": 8, "num_steps": 4, "warmup_steps": 1,
      "log_every": 2, "checkpoint_every": 2, "optimizer": "adamw", "weight_decay": 0.5})
  work = str(tmp_path / "w")
  loop.train_and_evaluate(config, work, progress=False)
  mid = checkpoint.restore_params(work, loop.abstract_state(config), 2).params
  final = lcd_jax.load(work).variables["params"]
  assert {"whiten_net", "whiten_pixel", "whiten_hog"} <= set(final)
  for part in ("whiten_net", "whiten_pixel", "whiten_hog"):
    d = mid[part]["proj"].shape[0]
    np.testing.assert_array_equal(np.asarray(mid[part]["proj"]), np.eye(d))   # no step, no weight decay
    assert not np.allclose(np.asarray(final[part]["proj"]), np.eye(d))
  # the final maps are what `fit` gives on the training pool's pairs
  module = siamese.build_model(config)
  prepared = siamese.prepare(config)
  fitted = siamese.after_training(module, dict(final), config, prepared)
  np.testing.assert_allclose(np.asarray(fitted["whiten_hog"]["proj"]), np.asarray(final["whiten_hog"]["proj"]),
                             rtol=1e-4, atol=1e-5)
  # describe = [sqrt(0.5) W_net(e), sqrt(0.3) W_pix(p), sqrt(0.2) W_hog(h)], unit norm
  model = lcd_jax.load(work)
  images = np.load(data)["winter"][:5]
  z = model.describe(images)
  np.testing.assert_allclose(np.linalg.norm(z, axis=1), 1.0, atol=1e-5)
  unwhitened = apply_overrides(config, {"model.whiten": "none"})
  z0 = lcd_jax.api.Model(config=unwhitened, module=siamese.build_model(unwhitened),
                         variables={"params": {k: v for k, v in final.items() if not k.startswith("whiten_")}}
                         ).describe(images)
  assert z.shape == z0.shape and not np.allclose(z, z0, atol=1e-3)


def test_whiten_needs_the_embedding_head():
  from lcd_jax.models.siamese import build_siamese
  config = apply_overrides(load_config(SIAMESE), {**TINY, "model.whiten": "pairs"})   # concat head
  with pytest.raises(LcdError, match="whiten"):
    build_siamese(config.model)


def test_nordland_recipe_whitens_all_three_parts():
  """configs/nordland_siamese.py: the maps' shapes (shapes only, nothing compiles)."""
  from lcd_jax.train import siamese
  config = load_config(os.path.join(os.path.dirname(SIAMESE), "nordland_siamese.py"))
  module = siamese.build_model(config)
  params = jax.eval_shape(lambda r: siamese.init_params(module, r, config), jax.random.key(0))
  h, w = config.model.input_size
  dims = {"whiten_net": int(config.model.embed_dim) * int(config.model.members), "whiten_pixel": h * w,
          "whiten_hog": 36 * (h // 8 - 1) * (w // 8 - 1)}
  for name, d in dims.items():
    assert params[name]["mean"].shape == (d,) and params[name]["proj"].shape == (d, d)


def test_whiten_refuses_parts_too_wide_for_a_map():
  from lcd_jax.models.siamese import build_siamese
  config = apply_overrides(load_config(SIAMESE), {"model.head": "embedding", "model.whiten": "pairs",
                                                  "model.hog_weight": 0.3})   # 96 x 336: HOG has 16,236 dims
  with pytest.raises(LcdError, match="HOG part has 16,236 dimensions"):
    build_siamese(config.model)
  build_siamese(apply_overrides(config, {"model.hog_weight": 0.0}).model)   # the embedding alone is fine
