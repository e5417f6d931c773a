"""Activations for the CPU kernels: each with its derivative written as a function of its output,
so a conv's backward pass keeps only the activated output, not the pre-activation."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def _exp_nonpos(x: jax.Array) -> jax.Array:
  """exp(x) for float32 x <= 0: Cephes expf (degree-5 polynomial on |r| <= ln2 / 2), within
  1e-7 relative; plain multiply-adds that vectorise inside the conv loop (XLA's expm1 halved its speed).

  n = round(x / ln2) comes from the bits of x / ln2 + 1.5 * 2**23 (the float's rounding puts n in
  its low mantissa bits: no round or float -> int conversion), and r = x - n ln2 is one FMA with
  ln2 in float32 (its error, n * 1.9e-9, is below 1e-9 in exp(x) for every x <= 0): 25% less
  ELU time than Cephes' two-constant reduction, one frame 1.18 -> 1.14 ms."""
  x = jnp.maximum(x, -87.0)
  t = x * 1.44269504088896341 + 12582912.0
  n = jax.lax.bitcast_convert_type(t, jnp.int32) - 0x4B400000
  r = x - n.astype(jnp.float32) * 0.6931471805599453
  p = jnp.float32(1.9875691500e-4)
  for c in (1.3981999507e-3, 8.3334519073e-3, 4.1665795894e-2, 1.6666665459e-1, 5.0000001201e-1):
    p = p * r + c
  y = p * (r * r) + r + 1.0
  return y * jax.lax.bitcast_convert_type((n + 127) << 23, jnp.float32)  # * 2 ** n


@jax.custom_jvp
def elu(x: jax.Array) -> jax.Array:
  """`nn.elu` (alpha 1) within 1.2e-7 absolute, computed as exp(x) - 1 for x <= 0."""
  return jnp.where(x > 0, x, _exp_nonpos(jnp.minimum(x, 0.0)) - 1.0)


@elu.defjvp
def _elu_jvp(primals, tangents):
  (x,), (t,) = primals, tangents
  y = elu(x)
  return y, t * jnp.where(x > 0, 1.0, y + 1.0)   # d elu = exp(x) = y + 1 below 0: no second exp




# name -> (activation, its derivative as a function of the activation's OUTPUT y). For all three,
# y > 0 exactly when the input is > 0, so the backward pass needs only y, not the pre-activation.
ACTIVATIONS = {
    None: (lambda y: y, None),
    "relu": (jax.nn.relu, lambda y: (y > 0).astype(y.dtype)),
    "elu": (elu, lambda y: jnp.where(y > 0, 1.0, y + 1.0)),
    "leaky_relu": (lambda x: jax.nn.leaky_relu(x, 0.1), lambda y: jnp.where(y > 0, 1.0, 0.1)),
}
