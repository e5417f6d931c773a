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


def test_fit_with_dim_keeps_the_principal_whitened_directions():
  """dim k: proj = P V_k, V_k the k leading eigenvectors of the whitened training descriptors'
  covariance; with k = D that is a rotation of the full map, so every distance is unchanged."""
  assert not np.allclose(whitening.fit(np.random.default_rng(3).standard_normal((40, 4)), [[0, 1], [2, 3]], dim=4)
                         ["proj"], whitening.fit(np.random.default_rng(3).standard_normal((40, 4)), [[0, 1], [2, 3]])
                         ["proj"])   # k = D is rotated, not returned as is
  rng = np.random.default_rng(2)
  places = rng.standard_normal((300, 8)) * np.array([4.0, 3.0, 2.0, 1.0, 0.5, 0.5, 0.2, 0.1])
  x = np.concatenate([places, places + 0.2 * rng.standard_normal((300, 8))])
  pairs = np.stack([np.arange(300), np.arange(300) + 300], 1)
  full, rotated, kept, above = (whitening.fit(x, pairs, dim=d) for d in (0, 8, 3, 20))
  np.testing.assert_array_equal(above["proj"], rotated["proj"])   # at most D
  assert kept["proj"].shape == (8, 3) and kept["proj"].dtype == np.float32
  z_full, z_rot, z_kept = ((x - w["mean"]) @ w["proj"] for w in (full, rotated, kept))
  np.testing.assert_allclose(z_rot @ z_rot.T, z_full @ z_full.T, rtol=1e-3, atol=1e-3)
  spread = np.linalg.eigvalsh(z_full.T @ z_full / len(z_full))[::-1]
  np.testing.assert_allclose(z_kept.T @ z_kept / len(z_kept), np.diag(spread[:3]), rtol=1e-3, atol=1e-3)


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


def test_a_reduced_map_keeps_the_identity_s_first_columns_until_fitted():
  import jax.numpy as jnp
  x = jnp.asarray(np.random.default_rng(1).standard_normal((3, 5)), jnp.float32)
  mod = whitening.Whitening(dim=2)
  v = mod.init(jax.random.key(0), x)
  assert v["params"]["proj"].shape == (5, 2)
  z = np.asarray(x[:, :2])
  np.testing.assert_allclose(np.asarray(mod.apply(v, x)), z / np.linalg.norm(z, axis=1, keepdims=True), atol=1e-6)


def test_train_fits_whitening_into_the_final_checkpoint(tmp_path):
  """Training leaves the maps alone (the identity, or its first columns, at a mid-run checkpoint); the final checkpoint
  holds the fitted maps, and `describe` of the loaded model uses them."""
  from lcd_jax import checkpoint
  from lcd_jax.train import loop, siamese
  data = tiny_nordland(tmp_path / "nord.npz")
  config = apply_overrides(load_config(SIAMESE), {
      **TINY, "data": f"nordland:{data}", "loss": "triplet", "model.head": "embedding", "mining": "semi_hard",
      "model.pixel_weight": 0.3, "model.hog_weight": 0.2, "model.hog_coarse_weight": 0.1,
      "model.input_size": (32, 64), "model.whiten": "pairs", "model.whiten_dims.hog": 64, "pairs.neg_gap": 3,
      "eval.neg_gap": 3, "pairs.positive_radius": 0, "batch_size": 8, "num_steps": 4, "warmup_steps": 1,
      "log_every": 2, "checkpoint_every": 2, "optimizer": "adamw", "weight_decay": 0.5})
  work = str(tmp_path / "w")
  loop.train_and_evaluate(config, work, progress=False)
  mid = checkpoint.restore_params(work, loop.abstract_state(config), 2).params
  final = lcd_jax.load(work).variables["params"]
  parts = ("whiten_net", "whiten_pixel", "whiten_hog", "whiten_hog_coarse")
  assert set(parts) <= set(final)
  for part in parts:
    d, out = mid[part]["proj"].shape
    assert out == (64 if part == "whiten_hog" else d)
    np.testing.assert_array_equal(np.asarray(mid[part]["proj"]), np.eye(d, out))   # no step, no weight decay
    assert not np.allclose(np.asarray(final[part]["proj"]), np.eye(d, out))
  # the final maps are what `fit` gives on the training pool's pairs
  module = siamese.build_model(config)
  prepared = siamese.prepare(config)
  fitted = siamese.after_training(module, dict(final), config, prepared)
  np.testing.assert_allclose(np.asarray(fitted["whiten_hog"]["proj"]), np.asarray(final["whiten_hog"]["proj"]),
                             rtol=1e-4, atol=1e-5)
  # describe = [sqrt(0.4) W_net(e), sqrt(0.3) W_pix(p), sqrt(0.2) W_hog(h), sqrt(0.1) W_hog_coarse(h16)], unit norm
  model = lcd_jax.load(work)
  images = np.load(data)["winter"][:5]
  z = model.describe(images)
  np.testing.assert_allclose(np.linalg.norm(z, axis=1), 1.0, atol=1e-5)
  unwhitened = apply_overrides(config, {"model.whiten": "none"})
  z0 = lcd_jax.api.Model(config=unwhitened, module=siamese.build_model(unwhitened),
                         variables={"params": {k: v for k, v in final.items() if not k.startswith("whiten_")}}
                         ).describe(images)
  hog_dims, coarse_dims = 36 * 3 * 7, 36 * 1 * 3
  assert z0.shape == (5, z.shape[1] - 64 + hog_dims)   # the whitened HOG keeps 64 of its dimensions
  head = z.shape[1] - 64 - coarse_dims                 # the net and pixel parts
  assert not np.allclose(z[:, :head], z0[:, :head], atol=1e-3)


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


def test_the_general_recipe_whitens_the_net_and_both_hogs():
  """configs/general_siamese.py at 64 x 128: HOG of 8-pixel cells (7 x 15 blocks of 36) reduced to
  1,024 dimensions and of 16-pixel cells (3 x 7 blocks) to 256; shapes only."""
  from lcd_jax.train import siamese
  config = load_config(os.path.join(os.path.dirname(SIAMESE), "general_siamese.py"))
  module = siamese.build_model(config)
  params = jax.eval_shape(lambda r: siamese.init_params(module, r, config), jax.random.key(0))
  assert tuple(config.model.input_size) == (64, 128)
  shapes = {"whiten_net": (256, 256), "whiten_hog": (36 * 7 * 15, 1024), "whiten_hog_coarse": (36 * 3 * 7, 256)}
  assert {k for k in params if k.startswith("whiten_")} == set(shapes)
  for name, shape in shapes.items():
    assert params[name]["proj"].shape == shape
  assert jax.eval_shape(lambda p, x: module.apply({"params": p}, x, method="describe"), params,
                        jax.ShapeDtypeStruct((1, 64, 128, 1), np.float32)).shape == (1, 256 + 1024 + 256)


@pytest.mark.parametrize("change, message", [
    ({"model.whiten_dims.hog": -1}, "give dimensions >= 0"),
    ({"model.whiten_dims.net": 4, "model.pixel_in_loss": True}, "pixel_in_loss"),
])
def test_whiten_dims_refuse_a_bad_size(change, message):
  from lcd_jax.models.siamese import build_siamese
  config = apply_overrides(load_config(SIAMESE), {**TINY, "model.head": "embedding", "model.whiten": "pairs", **change})
  with pytest.raises(LcdError, match=message):
    build_siamese(config.model)
  build_siamese(apply_overrides(config, {"model.whiten_dims.net": 9, "model.whiten_dims.hog": 0,
                                         "model.pixel_in_loss": False}).model)   # 9 of 8: all 8


def test_whiten_dims_refuse_an_unknown_part():
  from lcd_jax.models.siamese import build_siamese
  config = apply_overrides(load_config(SIAMESE), {**TINY, "model.head": "embedding", "model.whiten": "pairs"})
  config.model.whiten_dims.colour = 1
  with pytest.raises(LcdError, match="whiten_dims"):
    build_siamese(config.model)


def test_coarse_hog_refuses_an_input_under_two_cells():
  from lcd_jax.models.siamese import build_siamese
  config = apply_overrides(load_config(SIAMESE), {**TINY, "model.head": "embedding", "model.hog_coarse_weight": 0.2})
  with pytest.raises(LcdError, match="at least 32 x 32, got 16 x 32"):
    build_siamese(config.model)


def test_whiten_refuses_parts_too_wide_for_a_map():
  from lcd_jax.models.siamese import build_siamese
  config = apply_overrides(load_config(SIAMESE), {"model.head": "embedding", "model.whiten": "pairs",
                                                  "model.hog_weight": 0.3})   # 96 x 336: HOG has 16,236 dims
  with pytest.raises(LcdError, match="HOG part has 16,236 dimensions"):
    build_siamese(config.model)
  build_siamese(apply_overrides(config, {"model.hog_weight": 0.0}).model)   # the embedding alone is fine


def test_checkpoint_selection_scores_the_unwhitened_descriptor():
  """Maps are fitted after training, so select_score drops them: a step scores as the same model
  without whitening would, not through an unfitted map that crops HOG to its first columns."""
  from lcd_jax.data.specs import load_dataset
  from lcd_jax.train import siamese
  world = load_dataset("synthetic:frames=240,blocks=2,loops=1,speed=0.5,size=32x64,exclude=20")
  changes = {**TINY, "model.head": "embedding", "model.hog_weight": 0.5, "model.whiten": "pairs",
             "model.whiten_dims.hog": 20}
  config = apply_overrides(load_config(SIAMESE), changes)
  module = siamese.build_model(config)
  params = siamese.init_params(module, jax.random.key(0), config)
  assert params["whiten_hog"]["proj"].shape == (108, 20)
  plain_config = apply_overrides(config, {"model.whiten": "none"})
  plain = siamese.build_model(plain_config)
  plain_params = {k: v for k, v in params.items() if not k.startswith("whiten_")}
  score = siamese.select_score(module, params, config, {"select": [world]})
  assert score == siamese.select_score(plain, plain_params, plain_config, {"select": [world]})
  cropped = lcd_jax.api.Model(config=config, module=module, variables={"params": params})
  assert cropped.describe(world.frames[:2]).shape[1] == 8 + 20   # what it would have scored
