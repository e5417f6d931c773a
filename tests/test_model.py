"""The default model must be exactly seed 002's layer table."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lcd_jax import models
from lcd_jax.config_utils import load_config
from tests.conftest import REPO

# Seed 002, "Layer / Output dim." (C x H x W), in order.
SEED_002_TABLE = [
    ("conv1", (2, 96, 336)), ("conv2", (3, 96, 336)), ("pool1", (3, 48, 168)),
    ("conv3", (5, 48, 168)), ("conv4", (8, 48, 168)), ("pool2", (8, 24, 84)),
    ("conv5", (5, 24, 84)), ("pool3", (5, 12, 42)), ("code", (5, 40)),
    ("lca_dec", (5, 12, 42)), ("unpool1", (5, 24, 84)), ("deconv1", (8, 24, 84)),
    ("unpool2", (8, 48, 168)), ("deconv2", (5, 48, 168)), ("deconv3", (3, 48, 168)),
    ("unpool3", (3, 96, 336)), ("deconv4", (2, 96, 336)), ("deconv5", (1, 96, 336)),
]


@pytest.fixture(scope="module")
def default_model():
  config = load_config(f"{REPO}/configs/deconvnet_ae.py")
  module = models.build(config.model)
  variables = {"params": models.init_params(module, config.model, jax.random.key(0))}
  # One compiled forward per method: op-by-op (eager) forwards cost seconds each on the CPU.
  return jax.jit(module.apply, static_argnames="method"), variables


def test_every_intermediate_matches_seed_table(default_model):
  apply, variables = default_model
  x = jax.random.uniform(jax.random.key(1), (1, 96, 336, 1))
  recon, inter = apply(variables, x)
  for name, chw in SEED_002_TABLE:
    shape = inter[name].shape[1:]
    as_chw = (shape[2], shape[0], shape[1]) if len(shape) == 3 else shape  # NHWC -> CHW; code is (C, K)
    assert as_chw == chw, f"{name}: got {as_chw}, seed 002 says {chw}"
  assert recon.shape == (1, 96, 336, 1)
  assert float(recon.min()) >= 0.0 and float(recon.max()) <= 1.0
  assert [s.shape[1:] for s in inter["switches"]] == [(48, 168, 3), (24, 84, 8), (12, 42, 5)]
  assert inter["pre_lca"].shape == (1, 12, 42, 5)


def test_lca_is_a_per_channel_dense_map(default_model):
  _, variables = default_model
  enc = variables["params"]["encoder"]["lca_enc"]
  dec = variables["params"]["decoder"]["lca_dec"]
  assert enc["kernel"].shape == (5, 12 * 42, 40)
  assert dec["kernel"].shape == (5, 40, 12 * 42)


def test_decoder_unpools_to_encoder_switch_positions(default_model):
  apply, variables = default_model
  x = jax.random.uniform(jax.random.key(2), (1, 96, 336, 1))
  _, inter = apply(variables, x)
  # unpool1 may be nonzero only where pool-3's switches point.
  from lcd_jax.ops.xla import unpool
  allowed = np.asarray(unpool(jnp.ones_like(inter["lca_dec"]), inter["switches"][2])) > 0
  assert np.all(np.asarray(inter["unpool1"])[~allowed] == 0)


def test_descriptors_are_unit_norm_and_compare_is_cosine(default_model):
  apply, variables = default_model
  x = jax.random.uniform(jax.random.key(3), (3, 96, 336, 1))
  z = apply(variables, x, method="describe")
  assert z.shape == (3, 200)
  np.testing.assert_allclose(np.linalg.norm(z, axis=1), 1.0, rtol=1e-5)
  feats = apply(variables, x, method="features")
  assert feats["high"].shape == (3, 12 * 42 * 5)
  s = apply(variables, z, z, method="compare")
  np.testing.assert_allclose(np.diag(s), 1.0, rtol=1e-5)


def test_config_sizes_serve_nordland_frames():
  config = load_config(f"{REPO}/configs/deconvnet_ae.py", {"model.input_size": (32, 64), "model.lca_dim": 16})
  module = models.build(config.model)
  variables = {"params": models.init_params(module, config.model, jax.random.key(0))}
  recon, inter = jax.jit(module.apply)(variables, jnp.zeros((2, 32, 64, 1)))
  assert recon.shape == (2, 32, 64, 1) and inter["code"].shape == (2, 5, 16)


def test_indivisible_input_size_is_a_clear_error():
  config = load_config(f"{REPO}/configs/deconvnet_ae.py", {"model.input_size": (30, 64)})
  module = models.build(config.model)
  with pytest.raises(ValueError, match="divisible by 8"):
    module.init(jax.random.key(0), jnp.zeros((1, 30, 64, 1)))
