"""The CPU-kernel backend (see `lcd_jax.ops`): channel-major, batch-minor tiles.

A stage is kept as one (C, H, W, B) array per batch tile (B = up to 16 images, innermost, so
every pixel is one or two SIMD vectors), with a zero border, so each conv writes the next conv's
padded input directly (`conv.py`). Tiles of the batch go through `lax.map`, so one tile's
activations stay in cache. Pooling switches and their gradient routing equal the XLA backend's
exactly (`pool.py`). Everything is plain jnp: jit, grad and vmap work.
"""

from __future__ import annotations

import jax

from lcd_jax.ops.cpu import conv as _conv
from lcd_jax.ops.cpu import pool as _pool
from lcd_jax.ops.cpu.activations import elu
from lcd_jax.ops.cpu.conv import conv3x3, conv3x3_padded, conv3x3_pool, conv3x3_pool_padded
from lcd_jax.ops.cpu.layout import from_cmajor, interior, pad_hw, tiled, to_cmajor


def enter(x_BxHxWxC: jax.Array) -> jax.Array:
  """NHWC -> a zero-bordered (C, H + 2, W + 2, B) tile."""
  return pad_hw(to_cmajor(x_BxHxWxC))


def leave(xp_CxHxWxB: jax.Array) -> jax.Array:
  return from_cmajor(interior(xp_CxHxWxB))


def leave_switches(sw_CxhxwxB: jax.Array) -> jax.Array:
  return from_cmajor(sw_CxhxwxB)


def conv(xp, kernel_3x3xIxO, bias_O, activation=None):
  return _conv.conv3x3_padded(xp, kernel_3x3xIxO, bias_O, activation)


def conv_pool(xp, kernel_3x3xIxO, bias_O, activation=None):
  """The fused conv + pool (no full-size output unless differentiated); the pooled tile bordered."""
  pooled, switches = _conv.conv3x3_pool_padded(xp, kernel_3x3xIxO, bias_O, activation)
  return pad_hw(pooled), switches


def unpool(xp, switches):
  return pad_hw(_pool.unpool(interior(xp), switches))


__all__ = ["enter", "leave", "leave_switches", "conv", "conv_pool", "unpool", "tiled", "elu", "conv3x3",
           "conv3x3_padded", "conv3x3_pool", "conv3x3_pool_padded", "to_cmajor",
           "from_cmajor", "pad_hw", "interior"]
