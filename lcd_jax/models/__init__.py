"""Models. `build(model_config)` turns a config's `model` block into a Linen module."""

from __future__ import annotations

from lcd_jax.errors import LcdError
from lcd_jax.models.deconvnet import DeconvNetAE
from lcd_jax.models.switch_pool import max_pool_with_switches, unpool


def _tuple2(v):
  return tuple(int(a) for a in v)


def _stages(v):
  return tuple(tuple(int(w) for w in stage) for stage in v)


def build(model_config):
  """Every model implements Linen methods `describe`, `compare` and `features`."""
  name = model_config.name
  if name == "deconvnet_ae":
    return DeconvNetAE(input_size=_tuple2(model_config.input_size), stages=_stages(model_config.stages),
                       lca_dim=int(model_config.lca_dim), activation=str(model_config.get("activation", "elu")))
  if name == "siamese":
    from lcd_jax.models.siamese import build_siamese
    return build_siamese(model_config)
  if name == "segmenter":
    from lcd_jax.models.segmenter import build_segmenter
    return build_segmenter(model_config)
  raise LcdError(f"config.model.name={name!r} is not a model; use deconvnet_ae, siamese or segmenter")


__all__ = ["build", "DeconvNetAE", "max_pool_with_switches", "unpool"]
