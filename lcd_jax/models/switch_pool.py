"""2x2 stride-2 max pooling that records its switches, and the matching unpooling.

The switch of a pooling window is the index (0..3, row-major inside the 2x2
window) of the element that won the max; ties go to the first index, so the
result is deterministic. `unpool(pooled, switches)` puts each value back at its
switch position and zeros elsewhere (Zeiler & Fergus' DeconvNet unpooling).
Both are plain jnp functions: differentiable, jittable and vmap-safe.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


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
