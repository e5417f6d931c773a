"""A SegNet-style semantic segmenter (seed 001's preprocessing), built from the
same switch pooling / unpooling blocks as the DeconvNet autoencoder.

Encoder: stages of 3x3 conv + ReLU, each ending in `max_pool_with_switches`.
Decoder: mirrors it: `unpool` at the recorded switches, then 3x3 convs; a final
1x1 conv gives per-pixel class logits (world labels: 0 sky, 1 floor, 2 wall,
3 dynamic). Arrays are NHWC.

Like every model it also implements `describe`, `compare` and `features`
(bottleneck maps, L2-normalised), so `lcd_jax.api.load` serves it too; its job
in the detector is `segment` (logits) and `dynamic_mask`.
"""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from lcd_jax.models.deconvnet import l2_normalize
from lcd_jax.ops.xla import max_pool_with_switches, unpool

DYNAMIC = 3  # label of moving objects in the procedural world


class SegEncoder(nn.Module):
  stages: Sequence[Sequence[int]]

  @nn.compact
  def __call__(self, x_BxHxWx1: jax.Array):
    x, switches, n = x_BxHxWx1, [], 0
    for widths in self.stages:
      for width in widths:
        n += 1
        x = nn.relu(nn.Conv(width, (3, 3), padding=1, name=f"conv{n}")(x))
      x, sw = max_pool_with_switches(x)
      switches.append(sw)
    return x, tuple(switches)


class SegDecoder(nn.Module):
  stages: Sequence[Sequence[int]]
  num_classes: int

  @nn.compact
  def __call__(self, x: jax.Array, switches: Sequence[jax.Array]):
    n = 0
    for s in reversed(range(len(self.stages))):
      x = unpool(x, switches[s])
      # Back to the width that entered this encoder stage (the previous stage's last conv).
      out = self.stages[s - 1][-1] if s > 0 else self.stages[0][0]
      for _ in self.stages[s]:
        n += 1
        x = nn.relu(nn.Conv(out, (3, 3), padding=1, name=f"dconv{n}")(x))
    return nn.Conv(self.num_classes, (1, 1), name="classifier")(x)


class Segmenter(nn.Module):
  """`__call__(x_BxHxWx1) -> (logits_BxHxWxC, intermediates)`."""
  input_size: tuple[int, int] = (96, 336)
  stages: Sequence[Sequence[int]] = ((16, 16), (32, 32), (48,))
  num_classes: int = 4

  def setup(self):
    factor = 2 ** len(self.stages)
    h, w = self.input_size
    if h % factor or w % factor:
      raise ValueError(f"input size {h}x{w} must be divisible by {factor} ({len(self.stages)} pooling layers)")
    self.encoder = SegEncoder(self.stages)
    self.decoder = SegDecoder(self.stages, self.num_classes)

  def __call__(self, x_BxHxWx1: jax.Array):
    code, switches = self.encoder(x_BxHxWx1)
    logits = self.decoder(code, switches)
    return logits, {"bottleneck": code, "switches": switches, "logits": logits}

  def segment(self, x_BxHxWx1: jax.Array) -> jax.Array:
    """Per-pixel class logits (B, H, W, C)."""
    return self(x_BxHxWx1)[0]

  def dynamic_mask(self, x_BxHxWx1: jax.Array) -> jax.Array:
    """(B, H, W) bool: pixels whose most likely class is DYNAMIC."""
    return jnp.argmax(self.segment(x_BxHxWx1), axis=-1) == DYNAMIC

  def features(self, x_BxHxWx1: jax.Array) -> dict:
    code, _ = self.encoder(x_BxHxWx1)
    b = code.shape[0]
    return {"low": l2_normalize(code.mean(axis=(1, 2))), "high": l2_normalize(code.reshape(b, -1))}

  def describe(self, x_BxHxWx1: jax.Array) -> jax.Array:
    return self.features(x_BxHxWx1)["low"]

  def compare(self, za_NxD: jax.Array, zb_MxD: jax.Array) -> jax.Array:
    return za_NxD @ zb_MxD.T


def build_segmenter(model_config) -> Segmenter:
  """`config.model` (name=segmenter, input_size, stages, num_classes) -> Segmenter."""
  return Segmenter(input_size=tuple(int(v) for v in model_config.input_size),
                   stages=tuple(tuple(int(w) for w in st) for st in model_config.stages),
                   num_classes=int(model_config.num_classes))
