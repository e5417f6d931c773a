"""The XLA backend (see `lcd_jax.ops`): NHWC arrays, lax's convolution, switch pooling in jnp.

The switch of a pooling window is the index (0..3, row-major inside the 2x2 window) of the
element that won the max; ties go to the first index, so the result is deterministic.
`unpool(pooled, switches)` puts each value back at its switch position and zeros elsewhere
(Zeiler & Fergus' DeconvNet unpooling). Everything is plain jnp: jit, grad and vmap work.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

ACTIVATIONS = {None: lambda y: y, "elu": jax.nn.elu, "relu": jax.nn.relu,
               "leaky_relu": lambda y: jax.nn.leaky_relu(y, 0.1)}


def _windows(x_BxHxWxC: jax.Array) -> jax.Array:
  b, h, w, c = x_BxHxWxC.shape
  if h % 2 or w % 2:
    raise ValueError(f"max_pool_with_switches needs even height and width, got {h}x{w}; "
                     "choose an input size divisible by 2 per pooling layer (e.g. by 8 for three pools)")
  x = x_BxHxWxC.reshape(b, h // 2, 2, w // 2, 2, c)
  return x.transpose(0, 1, 3, 5, 2, 4).reshape(b, h // 2, w // 2, c, 4)


def max_pool_with_switches(x_BxHxWxC: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Returns (pooled_Bx(H/2)x(W/2)xC, switches_Bx(H/2)x(W/2)xC int8 in 0..3)."""
  win = _windows(x_BxHxWxC)
  switches = jnp.argmax(win, axis=-1)  # first max on ties
  pooled = jnp.take_along_axis(win, switches[..., None], axis=-1)[..., 0]
  return pooled, switches.astype(jnp.int8)


def unpool(y_BxhxwxC: jax.Array, switches_BxhxwxC: jax.Array) -> jax.Array:
  """Inverse of the pooling's routing: (B, h, w, C) -> (B, 2h, 2w, C), zeros off-switch."""
  if y_BxhxwxC.shape != switches_BxhxwxC.shape:
    raise ValueError(f"unpool: values {y_BxhxwxC.shape} and switches {switches_BxhxwxC.shape} differ in shape")
  b, h, w, c = y_BxhxwxC.shape
  onehot = jax.nn.one_hot(switches_BxhxwxC, 4, dtype=y_BxhxwxC.dtype)
  win = onehot * y_BxhxwxC[..., None]                      # (B, h, w, C, 4)
  win = win.reshape(b, h, w, c, 2, 2).transpose(0, 1, 4, 2, 5, 3)
  return win.reshape(b, 2 * h, 2 * w, c)


def enter(x_BxHxWxC: jax.Array) -> jax.Array:
  return x_BxHxWxC


def leave(x_BxHxWxC: jax.Array) -> jax.Array:
  return x_BxHxWxC


def leave_switches(switches_BxhxwxC: jax.Array) -> jax.Array:
  return switches_BxhxwxC


def conv(x_BxHxWxC: jax.Array, kernel_3x3xIxO: jax.Array, bias_O: jax.Array, activation: str | None = None):
  """`nn.Conv(O, (3, 3), padding=1)` (and `nn.ConvTranspose(O, (3, 3), padding="SAME")`, the
  same cross-correlation at stride 1) with these parameters, then the activation."""
  y = jax.lax.conv_general_dilated(x_BxHxWxC, kernel_3x3xIxO, (1, 1), ((1, 1), (1, 1)),
                                   dimension_numbers=("NHWC", "HWIO", "NHWC"))
  return ACTIVATIONS[activation](y + bias_O)


def conv_pool(x_BxHxWxC: jax.Array, kernel_3x3xIxO: jax.Array, bias_O: jax.Array, activation: str | None = None):
  """`max_pool_with_switches(conv(...))`."""
  return max_pool_with_switches(conv(x_BxHxWxC, kernel_3x3xIxO, bias_O, activation))


def tiled(fn: Callable, tile: int, args_B, args_T=None):
  """`fn(args_B, args_T)` on the whole batch: XLA's convolution needs no tiles."""
  del tile
  return fn(args_B, args_T)
