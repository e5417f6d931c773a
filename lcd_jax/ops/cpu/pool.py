"""2x2 switch pooling and unpooling of channel-major (C, H, W, ...) arrays, with the gradient routing
of `lcd_jax.ops.xla.max_pool_with_switches` / `unpool` (tested equal, ties included)."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def _quarters(x_CxHxWxB):
  """The four elements of every 2x2 window, in switch order (row-major)."""
  return [x_CxHxWxB[:, 0::2, 0::2], x_CxHxWxB[:, 0::2, 1::2], x_CxHxWxB[:, 1::2, 0::2], x_CxHxWxB[:, 1::2, 1::2]]


def _select_by_switch(q, sw_f32):
  return jnp.where(sw_f32 == 0, q[0], jnp.where(sw_f32 == 1, q[1], jnp.where(sw_f32 == 2, q[2], q[3])))


def pool_forward(x_CxHxWxB):
  """(pooled, int8 switches) without a custom gradient (for callers that write their own)."""
  q = _quarters(x_CxHxWxB)
  m = jnp.maximum(jnp.maximum(q[0], q[1]), jnp.maximum(q[2], q[3]))
  # Compared as float32 (int8 lanes cost 3x here); the max equals the switch element exactly.
  sw = jnp.where(q[0] == m, 0.0, jnp.where(q[1] == m, 1.0, jnp.where(q[2] == m, 2.0, 3.0)))
  return m, sw.astype(jnp.int8)


@jax.custom_vjp
def _pool_vjp(x):
  return pool_forward(x)


def _pool_fwd(x):
  pooled, sw = pool_forward(x)
  return (pooled, sw), sw


def _pool_bwd(sw, g):
  return (unpool_forward(g[0], sw),)   # the gradient goes to the switch element only, as in the plain pool


_pool_vjp.defvjp(_pool_fwd, _pool_bwd)


def max_pool_with_switches(x_CxHxWxB: jax.Array) -> tuple[jax.Array, jax.Array]:
  """2x2 stride-2 max pool on (C, H, W, ...) with switches 0..3 (row-major in the window, first max wins)."""
  h, w = x_CxHxWxB.shape[1:3]
  if h % 2 or w % 2:
    raise ValueError(f"max_pool_with_switches needs even height and width, got {h}x{w}")
  return _pool_vjp(x_CxHxWxB)


def unpool_forward(y_Cxhxwx, sw_Cxhxwx):
  """`unpool` without a custom gradient."""
  c, h, w = y_Cxhxwx.shape[:3]
  rest = y_Cxhxwx.shape[3:]
  pos = (2 * jnp.arange(2, dtype=jnp.float32)[:, None] + jnp.arange(2, dtype=jnp.float32)[None, :])
  pos = pos.reshape((1, 1, 2, 1, 2) + (1,) * len(rest))
  sw = sw_Cxhxwx.astype(jnp.float32)[:, :, None, :, None]
  out = jnp.where(sw == pos, y_Cxhxwx[:, :, None, :, None], jnp.zeros((), y_Cxhxwx.dtype))
  return out.reshape((c, 2 * h, 2 * w) + rest)


@jax.custom_vjp
def _unpool_vjp(y, sw):
  return unpool_forward(y, sw)


def _unpool_fwd(y, sw):
  return unpool_forward(y, sw), sw


def _unpool_bwd(sw, g):
  return _select_by_switch(_quarters(g), sw.astype(jnp.float32)), None


_unpool_vjp.defvjp(_unpool_fwd, _unpool_bwd)


def unpool(y_Cxhxwx: jax.Array, sw_Cxhxwx: jax.Array) -> jax.Array:
  """Inverse routing of the pool: (C, h, w, ...) -> (C, 2h, 2w, ...), zeros off-switch."""
  if y_Cxhxwx.shape != sw_Cxhxwx.shape:
    raise ValueError(f"unpool: values {y_Cxhxwx.shape} and switches {sw_Cxhxwx.shape} differ in shape")
  return _unpool_vjp(y_Cxhxwx, sw_Cxhxwx)
