"""Models. `build(model_config)` turns a config's `model` block into a Linen module."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from lcd_jax.errors import LcdError
from lcd_jax.models.deconvnet import DeconvNetAE
from lcd_jax.models.segmenter import build_segmenter
from lcd_jax.models.siamese import build_siamese
from lcd_jax.ops.xla import max_pool_with_switches, unpool


def _tuple2(v):
  return tuple(int(a) for a in v)


def _stages(v):
  return tuple(tuple(int(w) for w in stage) for stage in v)


def build(model_config):
  """Every model implements Linen methods `describe`, `compare` and `features`."""
  name = model_config.name
  if name == "deconvnet_ae":
    return DeconvNetAE(input_size=_tuple2(model_config.input_size), stages=_stages(model_config.stages),
                       lca_dim=int(model_config.lca_dim), activation=str(model_config.activation))
  if name == "siamese":
    return build_siamese(model_config)
  if name == "segmenter":
    return build_segmenter(model_config)
  raise LcdError(f"config.model.name={name!r} is not a model; use deconvnet_ae, siamese or segmenter")


__all__ = ["build", "DeconvNetAE", "max_pool_with_switches", "unpool"]


def to_model_input(images_BxHxW: jax.Array) -> jax.Array:
  """uint8 (or float in [0, 1]) grey images -> float32 (B, H, W, 1) in [0, 1]."""
  x = jnp.asarray(images_BxHxW)
  if x.dtype == jnp.uint8:
    x = x.astype(jnp.float32) / 255.0
  if x.ndim == 3:
    x = x[..., None]
  return x.astype(jnp.float32)


def _run_once_options() -> dict:
  """jit options for code run once (initialisation): XLA:CPU's optimiser spends ~40 s on the
  initialisers' random-number kernels; unoptimised they compile in ~3 s (eager, ~9 s)."""
  return {"compiler_options": {"xla_backend_optimization_level": 0}} if jax.default_backend() == "cpu" else {}


def init_params(module, model_config, rng: jax.Array) -> dict:
  """Fresh parameters of a module built by `build(model_config)` (under `jax.eval_shape`: their shapes)."""
  h, w = _tuple2(model_config.input_size)
  if model_config.name == "siamese":   # both branches and the head: a pair of images
    init = lambda r: module.init(r, jnp.zeros((2, h, w, 1), jnp.float32), method="initialize")["params"]
  else:
    init = lambda r: module.init(r, jnp.zeros((1, h, w, 1), jnp.float32))["params"]
  if isinstance(rng, jax.core.Tracer):  # traced (jax.eval_shape, or inside the caller's jit)
    return init(rng)
  return jax.jit(init, **_run_once_options())(rng)
