"""The CPU kernels (lcd_jax/ops/cpu) compute what the XLA backend computes.

Same parameter tree and initial values, every intermediate within float32
tolerance, switches identical (exact ties: first max wins in both), gradients
within 1e-4 relative, for every activation, batch sizes that need padding to
whole tiles, other stage widths, and under jit / vmap. If one of these fails
after a change to lcd_jax/ops/cpu, the kernels no longer compute the same
function: fix it, do not loosen the tolerance.

Two window values within float rounding of each other (a "near tie", not an
exact one) may pick different switches in the two paths, as their sums differ
in the last bit; `_assert_no_near_ties` guards the fixtures against that (pick
another seed if it fires).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lcd_jax import ops
from lcd_jax.ops import cpu, xla
from lcd_jax.ops.cpu import pool as cpu_pool
from lcd_jax.ops.cpu.conv import _kernel_and_bias_grad
from lcd_jax.models.deconvnet import DeconvNetAE

SIZE = (8, 24)
ATOL = 1e-5


def _params(module, seed=0, size=SIZE):
  """Random variables of `module` (normal, fan-in scaled, non-zero biases) without module.init:
  jitting the threefry draws of a whole init takes ~20 s on this CPU."""
  shapes = jax.eval_shape(module.init, jax.random.key(0), jnp.zeros((1,) + size + (1,)))
  rng = np.random.default_rng(seed)

  def fill(a):
    fan_in = int(np.prod(a.shape[:-1])) if len(a.shape) > 1 else 1
    return (rng.standard_normal(a.shape).astype(np.float32) / np.float32(np.sqrt(max(fan_in, 1) / 2.0))
            + np.float32(0.05 if len(a.shape) == 1 else 0.0))
  return jax.tree.map(fill, shapes)


def _images(n, seed=1, size=SIZE):
  return jnp.asarray(np.random.default_rng(seed).random((n,) + size + (1,), np.float32))


def _pair(**kw):
  plain = DeconvNetAE(input_size=kw.pop("input_size", SIZE), backend="xla", **kw)
  return plain, plain.clone(backend="cpu")


def _assert_no_near_ties(inter, stages=((2, 3), (5, 8), (5,))):
  """No pooling window whose two largest values differ by a hair (but are not equal)."""
  n = 0
  for s, widths in enumerate(stages):
    n += len(widths)
    y = np.asarray(inter[f"conv{n}"])
    b, h, w, c = y.shape
    win = np.sort(y.reshape(b, h // 2, 2, w // 2, 2, c).transpose(0, 1, 3, 5, 2, 4).reshape(-1, 4), axis=1)
    gap = win[:, 3] - win[:, 2]
    near = (gap > 0) & (gap < 1e-5 * np.maximum(np.abs(win[:, 3]), 1e-3))
    assert not near.any(), f"fixture has {near.sum()} near-tie pooling windows after conv{n}: change its seed"


def _assert_same_outputs(plain_out, fast_out):
  (rp, ip), (rf, if_) = plain_out, fast_out
  np.testing.assert_allclose(rf, rp, atol=ATOL)
  for key, val in ip.items():
    if key == "switches":
      for a, b in zip(val, if_[key]):
        np.testing.assert_array_equal(np.asarray(b), np.asarray(a), err_msg="switches differ")
    else:
      assert if_[key].shape == val.shape, key
      np.testing.assert_allclose(if_[key], val, atol=ATOL, err_msg=key)


def _assert_grads_close(gp, gf):
  for path, a in jax.tree_util.tree_flatten_with_path(gp)[0]:
    b = gf
    for k in path:
      b = b[k.key]
    a, b = np.asarray(a), np.asarray(b)   # numpy: an eager jnp op compiles a program per leaf shape
    assert np.abs(a - b).max() <= 1e-4 * (np.abs(a).max() + 1e-12), f"gradient of {jax.tree_util.keystr(path)} differs"


def test_same_parameter_tree_and_initialisers():
  plain, fast = _pair()
  x = jnp.zeros((1,) + SIZE + (1,))
  tp, tf = jax.eval_shape(plain.init, jax.random.key(0), x), jax.eval_shape(fast.init, jax.random.key(0), x)
  assert jax.tree.structure(tp) == jax.tree.structure(tf)
  assert jax.tree.leaves(jax.tree.map(lambda a, b: a.shape == b.shape, tp, tf)) == [True] * len(jax.tree.leaves(tp))
  # ConvParams draws like nn.Conv / nn.ConvTranspose: same names, order, initialisers, hence values.
  import flax.linen as nn
  from lcd_jax.models.deconvnet import ConvParams
  xc = jnp.zeros((1, 4, 4, 3))
  for ref in (nn.Conv(5, (3, 3), padding=1), nn.ConvTranspose(5, (3, 3), padding="SAME")):
    a = ref.init(jax.random.key(7), xc)
    b = ConvParams(5, 3).init(jax.random.key(7))
    jax.tree.map(np.testing.assert_array_equal, a, b)


def _loss_and_maps(module):
  def fn(params, x):
    recon, inter = module.apply({"params": params}, x)
    return jnp.mean((recon - x) ** 2), (recon, inter)
  # Unoptimised: both backends' programs compile faster, and they are compared only with each other.
  return jax.jit(jax.value_and_grad(fn, has_aux=True), compiler_options={"xla_backend_optimization_level": 0})


def test_same_outputs_and_gradients():
  plain, _ = _pair()
  fast = DeconvNetAE(input_size=SIZE, backend="cpu", tile=4)
  x = _images(6)   # two tiles of 4, the second padded
  v = _params(plain)
  (_, out_p), g_p = _loss_and_maps(plain)(v["params"], x)
  (_, out_f), g_f = _loss_and_maps(fast)(v["params"], x)
  _assert_no_near_ties(out_p[1])
  _assert_same_outputs(out_p, out_f)
  _assert_grads_close(g_p, g_f)


@pytest.mark.parametrize("activation,n,tile", [("leaky_relu", 21, 8), ("elu", 1, 8)])   # 1: the detector's one frame
def test_features_for_every_activation_batch_and_tile(activation, n, tile):
  """Descriptors do not depend on which of two tied elements is the switch (features run with
  the encoding tile: 21 images = two full tiles and a padded one)."""
  plain = DeconvNetAE(input_size=SIZE, backend="xla", activation=activation)
  fast = plain.clone(backend="cpu", tile=16, encode_tile=tile)
  x = _images(n, seed=n)
  v = _params(plain, seed=n)
  a = jax.jit(lambda v, x: plain.apply(v, x, method="features"))(v, x)
  b = jax.jit(lambda v, x: fast.apply(v, x, method="features"))(v, x)
  jax.tree.map(lambda p, f: np.testing.assert_allclose(f, p, atol=ATOL), a, b)


@pytest.mark.parametrize("activation", ["relu", "leaky_relu", None])
def test_conv_gradient_for_every_activation(activation):
  rng = np.random.default_rng(5)
  x = jnp.asarray(rng.standard_normal((2, 6, 10, 3)).astype(np.float32))
  k = jnp.asarray(rng.standard_normal((3, 3, 2, 4)).astype(np.float32))
  b = jnp.asarray(rng.standard_normal(4).astype(np.float32))
  act = {"relu": jax.nn.relu, "leaky_relu": lambda y: jax.nn.leaky_relu(y, 0.1), None: lambda y: y}[activation]
  ref = lambda x, k, b: act(jax.lax.conv_general_dilated(x, k, (1, 1), ((1, 1), (1, 1)),
                                                         dimension_numbers=("CHWN", "HWIO", "CHWN")) + b[:, None, None, None])
  fast = lambda x, k, b: cpu.conv3x3(x, k, b, activation)
  np.testing.assert_allclose(fast(x, k, b), ref(x, k, b), atol=ATOL)
  g = jnp.asarray(rng.standard_normal((4, 6, 10, 3)).astype(np.float32))
  for a, c in zip(jax.vjp(ref, x, k, b)[1](g), jax.vjp(fast, x, k, b)[1](g)):
    np.testing.assert_allclose(c, a, atol=1e-4 * float(jnp.abs(a).max()))


def test_ties_route_like_the_plain_pool():
  """ReLU zeros and repeated pixels make ties in every pooling window: first max wins, gradients agree."""
  stages, size = ((3,), (4, 6)), (16, 24)   # other widths, one and two convs per stage
  plain, fast = _pair(input_size=size, stages=stages, lca_dim=4, activation="relu")
  blocks = np.random.default_rng(4).integers(0, 3, (2, size[0] // 8, size[1] // 8)) / 2.0
  x = np.repeat(np.repeat(blocks, 8, axis=1), 8, axis=2)[..., None].astype(np.float32)  # flat 8x8 blocks
  x = jnp.asarray(np.concatenate([np.zeros_like(x[:1]), x]))                           # + an all-black frame
  v = _params(plain, seed=2, size=size)
  (_, out_p), g_p = _loss_and_maps(plain)(v["params"], x)
  (_, out_f), g_f = _loss_and_maps(fast)(v["params"], x)
  _assert_no_near_ties(out_p[1], stages)
  _assert_same_outputs(out_p, out_f)
  _assert_grads_close(g_p, g_f)


def test_vmap_over_the_fast_encoder():
  plain, fast = _pair()
  x = _images(6).reshape(2, 3, *SIZE, 1)
  v = _params(plain)
  a = jax.jit(jax.vmap(lambda xx: plain.apply(v, xx, method="describe")))(x)
  b = jax.jit(jax.vmap(lambda xx: fast.apply(v, xx, method="describe")))(x)
  np.testing.assert_allclose(b, a, atol=ATOL)


def test_conv3x3_and_fused_pool_match_lax():
  rng = np.random.default_rng(0)
  x_nhwc = jnp.asarray(rng.standard_normal((3, 6, 10, 4)).astype(np.float32))
  k = jnp.asarray(rng.standard_normal((3, 3, 4, 5)).astype(np.float32))
  b = jnp.asarray(rng.standard_normal(5).astype(np.float32))

  def ref(x_nhwc, k, b):
    y = jax.lax.conv_general_dilated(x_nhwc, k, (1, 1), ((1, 1), (1, 1)),
                                     dimension_numbers=("NHWC", "HWIO", "NHWC")) + b
    return jax.nn.elu(y)

  def fast(x_nhwc, k, b):
    return cpu.from_cmajor(cpu.conv3x3(cpu.to_cmajor(x_nhwc), k, b, "elu"))

  np.testing.assert_allclose(fast(x_nhwc, k, b), ref(x_nhwc, k, b), atol=ATOL)
  g = jnp.asarray(rng.standard_normal((3, 6, 10, 5)).astype(np.float32))
  gr = jax.vjp(ref, x_nhwc, k, b)[1](g)
  gf = jax.vjp(fast, x_nhwc, k, b)[1](g)
  for a, c in zip(gr, gf):
    np.testing.assert_allclose(c, a, atol=1e-4 * float(jnp.abs(a).max()))

  pooled_ref, sw_ref = xla.max_pool_with_switches(ref(x_nhwc, k, b))
  pooled, sw = jax.jit(lambda x: cpu.conv3x3_pool(cpu.to_cmajor(x), k, b, "elu"))(x_nhwc)
  np.testing.assert_allclose(cpu.from_cmajor(pooled), pooled_ref, atol=ATOL)
  np.testing.assert_array_equal(cpu.from_cmajor(sw), sw_ref)


def test_padded_convs_chain_like_lax():
  """Two `conv3x3_padded` in a row (no pad between) equal two lax convs: the output's border is
  zero, and the gradients (input, both kernels and biases) are the true ones, although each op
  drops its output border's cotangent and returns a zero one for its input border."""
  rng = np.random.default_rng(3)
  x = jnp.asarray(rng.standard_normal((2, 6, 8, 3)).astype(np.float32))   # (C, H, W, B)
  ks = [jnp.asarray(rng.standard_normal((3, 3, ci, co)).astype(np.float32)) for ci, co in [(2, 3), (3, 5)]]
  bs = [jnp.asarray(rng.standard_normal(co).astype(np.float32)) for co in (3, 5)]

  def ref(x, ks, bs):
    for k, b in zip(ks, bs):
      x = jax.nn.elu(jax.lax.conv_general_dilated(x, k, (1, 1), ((1, 1), (1, 1)),
                                                  dimension_numbers=("CHWN", "HWIO", "CHWN")) + b[:, None, None, None])
    return x

  def fast(x, ks, bs):
    xp = cpu.pad_hw(x)
    for k, b in zip(ks, bs):
      xp = cpu.conv3x3_padded(xp, k, b, "elu")
    return xp

  yp = jax.jit(fast)(x, ks, bs)
  assert yp.shape == (5, 8, 10, 3)
  np.testing.assert_array_equal(yp[:, [0, -1]], 0.0)
  np.testing.assert_array_equal(yp[:, :, [0, -1]], 0.0)
  np.testing.assert_allclose(yp[:, 1:-1, 1:-1], ref(x, ks, bs), atol=ATOL)
  g = jnp.asarray(rng.standard_normal((5, 6, 8, 3)).astype(np.float32))
  want = jax.vjp(ref, x, ks, bs)[1](g)
  got = jax.vjp(lambda *a: fast(*a)[:, 1:-1, 1:-1], x, ks, bs)[1](g)
  for w_, g_ in zip(jax.tree.leaves(want), jax.tree.leaves(got)):
    np.testing.assert_allclose(g_, w_, atol=1e-4 * float(jnp.abs(w_).max()))
  with pytest.raises(ValueError, match="conv3x3_padded takes one"):
    cpu.conv3x3_padded(x[0], ks[0], bs[0], "elu")


@pytest.mark.parametrize("c_in,c_out", [(2, 3), (8, 5), (5, 8), (6, 7)])
def test_kernel_and_bias_gradient_in_each_form(c_in, c_out):
  """`_kernel_and_bias_grad` in all its forms (one reduction per channel pair; XLA's convolution
  with gz as the kernel; the same with the roles swapped, taps flipped) equals the VJP of a
  convolution plus bias."""
  rng = np.random.default_rng(c_in * 10 + c_out)
  x = jnp.asarray(rng.standard_normal((c_in, 6, 10, 3)).astype(np.float32))
  k = jnp.asarray(rng.standard_normal((3, 3, c_in, c_out)).astype(np.float32))
  b = jnp.asarray(rng.standard_normal(c_out).astype(np.float32))
  g = jnp.asarray(rng.standard_normal((c_out, 6, 10, 3)).astype(np.float32))
  conv = lambda k, b: jax.lax.conv_general_dilated(x, k, (1, 1), ((1, 1), (1, 1)),
                                                   dimension_numbers=("CHWN", "HWIO", "CHWN")) + b[:, None, None, None]
  want_k, want_b = jax.vjp(conv, k, b)[1](g)
  got_k, got_b = jax.jit(_kernel_and_bias_grad)(cpu.pad_hw(x), cpu.pad_hw(g))
  np.testing.assert_allclose(got_k, want_k, atol=1e-5 * float(jnp.abs(want_k).max()))
  np.testing.assert_allclose(got_b, want_b, atol=1e-5 * float(jnp.abs(want_b).max()))


def test_unpool_and_pool_gradients_match_switch_pool():
  rng = np.random.default_rng(1)
  x = jnp.asarray(rng.integers(0, 3, (2, 6, 8, 3)).astype(np.float32))   # small integers: ties
  p_ref = lambda x: xla.max_pool_with_switches(x)[0]
  p_fast = lambda x: cpu.from_cmajor(cpu_pool.max_pool_with_switches(cpu.to_cmajor(x))[0])
  np.testing.assert_array_equal(p_fast(x), p_ref(x))
  g = jnp.asarray(rng.standard_normal((2, 3, 4, 3)).astype(np.float32))
  np.testing.assert_array_equal(jax.vjp(p_fast, x)[1](g)[0], jax.vjp(p_ref, x)[1](g)[0])
  sw = xla.max_pool_with_switches(x)[1]
  u_ref = lambda y: xla.unpool(y, sw)
  u_fast = lambda y: cpu.from_cmajor(cpu_pool.unpool(cpu.to_cmajor(y), cpu.to_cmajor(sw)))
  np.testing.assert_array_equal(u_fast(g), u_ref(g))
  gu = jnp.asarray(rng.standard_normal((2, 6, 8, 3)).astype(np.float32))
  np.testing.assert_array_equal(jax.vjp(u_fast, g)[1](gu)[0], jax.vjp(u_ref, g)[1](gu)[0])


def test_elu_matches_flax_elu():
  x = jnp.asarray(np.concatenate([np.linspace(-120, 8, 20001), -np.logspace(-8, 1, 301)]).astype(np.float32))
  np.testing.assert_allclose(cpu.elu(x), jax.nn.elu(x), atol=2e-7, rtol=0)
  ga = jax.grad(lambda x: jnp.sum(cpu.elu(x)))(x)
  gb = jax.grad(lambda x: jnp.sum(jax.nn.elu(x)))(x)
  np.testing.assert_allclose(ga, gb, atol=2e-7, rtol=0)


def test_auto_choice():
  pick = lambda name, stages, hw: ops.backend(name, stages, hw).__name__.rsplit(".", 1)[-1]
  assert pick("auto", ((2, 3), (5, 8), (5,)), (96, 336)) == "cpu"
  assert pick("auto", ((2, 3), (5, 8), (5,)), (8, 24)) == "xla"
  assert pick("auto", ((2, 3), (5, 8), (5,)), (32, 64)) == "xla"      # small: compile time dominates
  assert pick("auto", ((32,), (64,)), (96, 336)) == "xla"               # wide convs: XLA's own conv
  assert pick("cpu", ((32,), (64,)), (8, 8)) == "cpu" and pick("xla", ((2,),), (96, 336)) == "xla"
  with pytest.raises(ValueError, match="ops backend"):
    ops.backend("quick", ((2,),), (96, 336))
