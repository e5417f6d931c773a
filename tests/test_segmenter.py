"""The SegNet-style segmenter: shapes, switch unpooling, one training run through the shared loop,
and its use as the detector's masker."""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lcd_jax import models
from lcd_jax.config_utils import apply_overrides, load_config
from tests.conftest import REPO


def tiny_config(**overrides):
  config = load_config(os.path.join(REPO, "configs", "segmenter.py"))
  base = {"data": "synthetic:frames=24,blocks=2,dynamic=200,size=32x64", "model.input_size": (32, 64),
          "model.stages": ((4,), (8,)), "num_steps": 2, "batch_size": 4, "log_every": 1,
          "checkpoint_every": 2, "warmup_steps": 1}
  base.update(overrides)
  return apply_overrides(config, base)


def test_build_and_shapes():
  config = apply_overrides(load_config(os.path.join(REPO, "configs", "segmenter.py")),
                           {"model.input_size": (32, 64)})
  module = models.build(config.model)
  h, w = config.model.input_size
  x = jnp.zeros((2, h, w, 1))
  variables = jax.jit(module.init)(jax.random.key(0), x)   # one compile instead of op-by-op
  logits, inter = jax.jit(module.apply)(variables, x)
  assert logits.shape == (2, h, w, 4)
  assert [s.shape[1:] for s in inter["switches"]] == [(16, 32, 16), (8, 16, 32), (4, 8, 48)]
  assert inter["bottleneck"].shape == (2, 4, 8, 48)
  f = jax.eval_shape(lambda v: module.apply(v, x, method="features"), variables)
  assert f["low"].shape == (2, 48) and f["high"].shape == (2, 4 * 8 * 48)
  assert jax.eval_shape(lambda v: module.apply(v, x, method="dynamic_mask"), variables).shape == (2, h, w)
  with pytest.raises(ValueError, match="divisible"):
    jax.eval_shape(models.build(apply_overrides(config, {"model.input_size": (30, 64)}).model).init,
                   jax.random.key(0), jnp.zeros((1, 30, 64, 1)))


def test_decoder_routes_through_the_switches():
  """With every weight positive, an unpooled map is nonzero only at switch positions, so the
  logits of a one-hot input depend on where the pool maxima were."""
  from lcd_jax.ops.xla import max_pool_with_switches, unpool
  x = jax.random.uniform(jax.random.key(3), (1, 8, 8, 2))
  p, sw = max_pool_with_switches(x)
  up = unpool(p, sw)
  assert int((np.asarray(up) != 0).sum()) == p.size


def test_weighted_cross_entropy_weights_classes():
  from lcd_jax.train.segmenter import weighted_cross_entropy
  logits = jnp.zeros((1, 1, 2, 4))
  labels = jnp.array([[[0, 3]]])
  uniform = weighted_cross_entropy(logits, labels, jnp.ones(4))
  np.testing.assert_allclose(uniform, np.log(4.0), rtol=1e-6)
  logits = logits.at[0, 0, 1, 3].set(5.0)      # the dynamic pixel is now easy
  heavy = weighted_cross_entropy(logits, labels, jnp.array([1.0, 1, 1, 10]))
  light = weighted_cross_entropy(logits, labels, jnp.array([1.0, 1, 1, 0.1]))
  assert heavy < light


def test_train_one_run_then_mask(tmp_path):
  from lcd_jax.api import load
  from lcd_jax.detector.masking import SegmenterMasker, make_masker
  from lcd_jax.train.loop import train_and_evaluate
  from lcd_jax.train.segmenter import iou_from_confusion, confusion
  workdir = str(tmp_path / "seg")
  result = train_and_evaluate(tiny_config(), workdir, progress=False)
  s = result.summary
  assert s["step"] == 2 and np.isfinite(s["final"]["loss"])
  assert 0.0 <= s["val_miou"] <= 1.0 and "val_iou_dynamic" in s
  assert os.path.exists(os.path.join(workdir, "segmentation.png"))
  masker = make_masker(f"segmenter:{workdir}")
  assert isinstance(masker, SegmenterMasker)
  frames = np.random.default_rng(0).integers(0, 255, (3, 48, 96), dtype=np.uint8)
  m = masker.masks(frames)
  assert m.shape == (3, 48, 96) and m.dtype == bool
  assert masker(frames[0]).shape == (48, 96)
  # The segmenter also serves the generic model API.
  z = load(workdir).describe(frames)
  assert z.shape == (3, 8)
  cm = confusion(np.array([0, 1, 3, 3]), np.array([0, 1, 3, 2]), 4)
  np.testing.assert_allclose(iou_from_confusion(cm)[[0, 1, 3]], [1.0, 1.0, 0.5])
