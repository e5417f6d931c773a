"""The CPU kernels' layout: channel-major, batch-minor (C, H, W, B) tiles, zero-bordered between convs."""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp


def pad_hw(x):
  """A one-pixel zero border around H and W of a (C, H, W, ...) array."""
  return jnp.pad(x, ((0, 0), (1, 1), (1, 1)) + ((0, 0),) * (x.ndim - 3))


def interior(xp):
  """The inside of a zero-bordered (C, H + 2, W + 2, ...) array."""
  return xp[:, 1:-1, 1:-1]


def to_cmajor(x_BxHxWxC: jax.Array) -> jax.Array:
  return jnp.transpose(x_BxHxWxC, (3, 1, 2, 0))


def from_cmajor(x_CxHxWxB: jax.Array) -> jax.Array:
  return jnp.transpose(x_CxHxWxB, (3, 1, 2, 0))


def tiled(fn: Callable, tile: int, args_B, args_T=()):
  """Runs `fn(tile_of_args_B, tile_of_args_T) -> (out_B, out_T)` over batch tiles of `tile`.

  args_B: pytree of arrays with the batch leading (padded to a multiple of `tile`);
  args_T: pytree already stacked per tile, (n_tiles, ...) (e.g. an earlier call's out_T).
  Returns (out_B with the batch leading, out_T stacked (n_tiles, ...))."""
  b = jax.tree.leaves(args_B)[0].shape[0]
  if b <= tile:
    out_b, out_t = fn(args_B, jax.tree.map(lambda a: a[0], args_T))
    return out_b, jax.tree.map(lambda a: a[None], out_t)
  n = -(-b // tile)
  pad = n * tile - b

  def split(a):
    if pad:
      a = jnp.concatenate([a, jnp.zeros((pad,) + a.shape[1:], a.dtype)])
    return a.reshape((n, tile) + a.shape[1:])

  out_b, out_t = jax.lax.map(lambda xs: fn(*xs), (jax.tree.map(split, args_B), args_T))
  return jax.tree.map(lambda a: a.reshape((n * tile,) + a.shape[2:])[:b], out_b), out_t
