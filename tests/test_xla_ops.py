import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lcd_jax.ops.xla import max_pool_with_switches, unpool


def test_pool_matches_reference_max():
  x = jax.random.normal(jax.random.key(0), (2, 6, 8, 3))
  pooled, switches = max_pool_with_switches(x)
  ref = np.asarray(x).reshape(2, 3, 2, 4, 2, 3).max(axis=(2, 4))
  np.testing.assert_allclose(pooled, ref)
  assert switches.shape == (2, 3, 4, 3) and switches.dtype == jnp.int8


def test_unpool_of_pool_keeps_argmax_and_zeros_elsewhere():
  x = jax.random.normal(jax.random.key(1), (1, 4, 6, 2))
  pooled, switches = max_pool_with_switches(x)
  y = np.asarray(unpool(pooled, switches))
  xn = np.asarray(x)
  win = xn.reshape(1, 2, 2, 3, 2, 2)
  for i in range(2):
    for j in range(3):
      for c in range(2):
        block = win[0, i, :, j, :, c]
        out = y[0, 2 * i:2 * i + 2, 2 * j:2 * j + 2, c]
        r, s = np.unravel_index(np.argmax(block), (2, 2))
        assert out[r, s] == block[r, s]
        mask = np.ones((2, 2), bool)
        mask[r, s] = False
        assert np.all(out[mask] == 0)


def test_ties_go_to_first_position_deterministically():
  x = jnp.ones((1, 2, 2, 1))
  _, switches = max_pool_with_switches(x)
  assert int(switches[0, 0, 0, 0]) == 0
  y = unpool(jnp.full((1, 1, 1, 1), 5.0), switches)
  np.testing.assert_array_equal(np.asarray(y)[0, :, :, 0], [[5.0, 0.0], [0.0, 0.0]])


def test_odd_size_is_a_clear_error():
  with pytest.raises(ValueError, match="even height and width"):
    max_pool_with_switches(jnp.zeros((1, 5, 4, 1)))


def test_gradients_match_finite_differences():
  x = jax.random.normal(jax.random.key(2), (1, 4, 4, 2))
  w = jax.random.normal(jax.random.key(3), (1, 4, 4, 2))

  def f(x):
    pooled, switches = max_pool_with_switches(x)
    return jnp.sum(unpool(pooled * 1.5, switches) * w) + jnp.sum(pooled ** 2)

  g = np.asarray(jax.grad(f)(x))
  eps = 1e-2
  xn = np.asarray(x, np.float32)
  for idx in [(0, 0, 0, 0), (0, 1, 2, 1), (0, 3, 3, 0), (0, 2, 1, 1)]:
    d = np.zeros_like(xn)
    d[idx] = eps
    fd = (float(f(jnp.asarray(xn + d))) - float(f(jnp.asarray(xn - d)))) / (2 * eps)
    np.testing.assert_allclose(g[idx], fd, rtol=2e-2, atol=2e-3)
  # Gradient reaches only the switch positions.
  _, sw = max_pool_with_switches(x)
  mask = np.asarray(unpool(jnp.ones(sw.shape), sw)) > 0
  assert np.all(g[~mask] == 0)


def test_jit_and_vmap_agree_with_eager():
  x = jax.random.normal(jax.random.key(4), (3, 2, 4, 4, 1))

  def roundtrip(v):
    p, s = max_pool_with_switches(v)
    return unpool(p, s)

  eager = jnp.stack([roundtrip(v) for v in x])
  chex.assert_trees_all_close(jax.vmap(jax.jit(roundtrip))(x), eager)
