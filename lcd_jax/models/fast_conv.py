"""Fast kernels for the DeconvNet's tiny 3x3 convolutions on CPU (channel-major, batch-minor).

XLA:CPU runs a generic convolution with 1-8 channels at a few percent of the
machine's peak. Here a stage is kept as one (C, H, W, B) array per batch tile
(B = up to 16 images, innermost, so every pixel is one or two SIMD vectors), and
a 3x3 convolution is, for each output channel, a sum of 9 x C_in shifted slices
times scalar weights: one vectorised loop with fused multiply-adds. The output
channels are the iterations of a loop (`lax.fori_loop` / `lax.scan`), which is
what keeps XLA from fusing a layer into each of its consumers (recomputing it up
to 9 times) and lets each channel be written in place, into the interior of a
zero-bordered tile: the next layer's padded input, with no pad pass between.
Partial sums are kept in
`n_acc` accumulators so the adds do not wait on each other. Tiles of the batch
go through `lax.map`, so one tile's activations stay in cache.

The numbers equal `nn.Conv` / `nn.ConvTranspose` (stride 1, SAME) up to float
summation order; pooling switches and their gradient routing equal
`switch_pool.max_pool_with_switches` / `unpool` exactly (tests in
tests/test_fast_encoder.py). Everything is plain jnp: jit, grad and vmap work.
"""

from __future__ import annotations

import functools
from typing import Callable, Sequence

import jax
import jax.numpy as jnp

N_ACC = 4  # independent partial sums per output (measured: 1 -> 1.45x slower; 4 best in training, 3-5 alike encoding)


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


def _pad_hw(x):
  return jnp.pad(x, ((0, 0), (1, 1), (1, 1)) + ((0, 0),) * (x.ndim - 3))


def _partial_sums(terms, n_acc):
  """Sum of `terms` (in order) through n_acc interleaved partial sums, combined pairwise."""
  accs = [None] * n_acc
  for j, term in enumerate(terms):
    a = j % n_acc
    accs[a] = term if accs[a] is None else accs[a] + term
  accs = [a for a in accs if a is not None]
  while len(accs) > 1:  # pairwise, so the combining adds are independent too
    accs = [accs[i] + accs[i + 1] if i + 1 < len(accs) else accs[i] for i in range(0, len(accs), 2)]
  return accs[0]


def _channel(xp_CxHxWxB, k_3x3xI, b, act, n_acc):
  """One output channel of the 3x3 convolution of the padded input: (H, W, B)."""
  c_in, h, w = xp_CxHxWxB.shape[0], xp_CxHxWxB.shape[1] - 2, xp_CxHxWxB.shape[2] - 2
  terms = [k_3x3xI[dy, dx, ci] * xp_CxHxWxB[ci, dy:dy + h, dx:dx + w]
           for dy in range(3) for dx in range(3) for ci in range(c_in)]
  return act(_partial_sums(terms, n_acc) + b)


def _bordered_buffer(like, shape):
  """A zero (C, h + 2, w + 2, ...) array placed like `like` (device, shard_map axes), for a loop
  that then writes its interior in full (`_channels_into`), leaving the zero border."""
  return jax.lax.full_like(like, 0, like.dtype, tuple(int(d) for d in shape))


def _conv_unpadded(xp, kernel_3x3xIxO, bias_O, act, n_acc):
  """The conv of the padded input as one plain (O, H, W, B) array (no border)."""
  out = _bordered_buffer(xp, (kernel_3x3xIxO.shape[-1], xp.shape[1] - 2, xp.shape[2] - 2) + xp.shape[3:])
  return _channels_into(xp, jnp.transpose(kernel_3x3xIxO, (3, 0, 1, 2)), bias_O, out, act, n_acc, border=0)


def _interior(xp):
  return xp[:, 1:-1, 1:-1]


def _channels_into(xp, k_Ox3x3xI, bias_O, out, act, n_acc, pool=False, border=1):
  """Every output channel of the 3x3 conv of the padded input xp (2x2 max-pooled if `pool`), plus
  bias, then act, written into the interior of `out` ((O, h + 2, w + 2, B), zero border): the next
  layer's padded input, with no pad pass between the two (border=0: into all of an (O, h, w, B)
  `out`). A `fori_loop` over the channels."""
  hh, ww = out.shape[1] - 2 * border, out.shape[2] - 2 * border
  tap = _strided_taps(xp, hh, ww)
  k_Ox3x3xI, bias_O = jnp.asarray(k_Ox3x3xI), jnp.asarray(bias_O)   # indexed by the loop's counter

  def one_channel(o, out):
    k_3x3xI, b = k_Ox3x3xI[o], bias_O[o]
    y = act(_max4(_pool_phases(tap, k_3x3xI, xp.shape[0], n_acc)) + b) if pool else _channel(xp, k_3x3xI, b, act, n_acc)
    return jax.lax.dynamic_update_slice(out, y[None], (o, border, border, 0))

  return jax.lax.fori_loop(0, out.shape[0], one_channel, out)


def _conv_into_border(xp, kernel_3x3xIxO, bias_O, act, n_acc):
  # Made like xp: the buffer varies over a shard_map axis as xp does (data-parallel steps).
  out = _bordered_buffer(xp, (kernel_3x3xIxO.shape[-1],) + xp.shape[1:])
  return _channels_into(xp, jnp.transpose(kernel_3x3xIxO, (3, 0, 1, 2)), bias_O, out, act, n_acc)


@functools.partial(jax.custom_vjp, nondiff_argnums=(3, 4))
def _conv_padded(xp, kernel, bias, activation, n_acc):
  return _conv_into_border(xp, kernel, bias, ACTIVATIONS[activation][0], n_acc)


def _conv_padded_fwd(xp, kernel, bias, activation, n_acc):
  yp = _conv_into_border(xp, kernel, bias, ACTIVATIONS[activation][0], n_acc)
  return yp, (xp, kernel, yp)


def _conv_padded_bwd(activation, n_acc, res, g_p):
  xp, kernel, yp = res
  # The output's border is constant (zero): its cotangent is dropped.
  return _conv_backward(activation, n_acc, xp, kernel, _interior(yp), _interior(g_p))


def _conv_backward(activation, n_acc, xp, kernel, y, g_OxHxWxB):
  """(cotangent of the padded input xp, zero on its border; kernel gradient; bias gradient) of
  act(conv(xp) + b) = y, given the output's cotangent g."""
  d_act = ACTIVATIONS[activation][1]
  # gz padded once, and only ever read padded (the loops below slice it): then its product and its
  # padding are one pass (gz alone in memory, then padded, cost a third more). The barrier keeps it
  # one materialised array: else XLA recomputes g * d_act(y) inside consumers it fuses into (the
  # Eigen operands' transposes: 1.0 instead of 0.6 ms at 8 x 48 x 168 x 16).
  gz_p = jax.lax.optimization_barrier(_pad_hw(g_OxHxWxB if d_act is None else g_OxHxWxB * d_act(y)))
  # Input gradient: the same kind of conv, of gz with the flipped, channel-swapped kernel, written
  # into a zero-bordered tile: the cotangent of xp's interior (xp's border is zero by contract).
  k_flip = jnp.transpose(kernel[::-1, ::-1], (0, 1, 3, 2))
  gx_p = _conv_into_border(gz_p, k_flip, jnp.zeros((xp.shape[0],), gz_p.dtype), ACTIVATIONS[None][0], n_acc)
  return (gx_p,) + _kernel_and_bias_grad(xp, gz_p)


EIGEN_LANES = 8          # XLA's convolution (Eigen) is 2-3x faster when its output features are a multiple of this
MAX_REDUCE_PAIRS = 32    # above this many (in, out) channel pairs the reductions' program grows too long


def _kernel_and_bias_grad(xp_IxHxWxB, gzp_OxHxWxB):
  """(3, 3, C_in, C_out): sum over pixels and images of xp[i, y + dy, x + dx] * gz[o, y, x], from
  x and gz padded (as `_pad_hw`); and (C_out,): the sum of gz (in the same pass where it can).

  As a convolution of x (C_in as batch, the images as features) with gz as an H x W kernel when
  C_out is a multiple of 8 lanes, or the same convolution with the roles swapped (gz as batch, x
  as kernel: the taps come out flipped) when C_in is; otherwise, as one 10-output reduction (9
  taps, the bias) per (in, out) channel pair over (W, B), then H. Per layer of the default model (one thread, tile
  16): 2.3-7.0 ms instead of 7.3-19.3 (1-2-3 and 5-3-2-1 channels), 1.3 / 5.2 instead of 3.0 /
  12.1 ms (8 -> 5); the kernel gradient was 42% of a train step."""
  c_in, c_out = xp_IxHxWxB.shape[0], gzp_OxHxWxB.shape[0]
  gz_OxHxWxB = _interior(gzp_OxHxWxB)
  conv = lambda a, b, pad: jax.lax.conv_general_dilated(   # b in as HWIO explicitly: as OHWI, inside a tile
      a, jnp.transpose(b, (1, 2, 3, 0)), (1, 1), pad,        # loop, XLA emits a naive loop 2-3.5x slower
      dimension_numbers=("NHWC", "HWIO", "NHWC"))
  if c_out % EIGEN_LANES and c_in % EIGEN_LANES == 0:
    gk = jnp.transpose(conv(gz_OxHxWxB, _interior(xp_IxHxWxB), ((1, 1), (1, 1)))[:, ::-1, ::-1, :], (1, 2, 3, 0))
  elif c_out % EIGEN_LANES == 0 or c_in * c_out > MAX_REDUCE_PAIRS:
    gk = jnp.transpose(conv(xp_IxHxWxB, gz_OxHxWxB, ((0, 0), (0, 0))), (1, 2, 0, 3))
  else:
    return _reduced_kernel_and_bias_grad(xp_IxHxWxB, gzp_OxHxWxB)
  return gk, jnp.sum(gzp_OxHxWxB, axis=tuple(range(1, gzp_OxHxWxB.ndim)))   # the zero border adds nothing


def _reduced_kernel_and_bias_grad(xp_IxHxWxB, gzp_OxHxWxB):
  """`_kernel_and_bias_grad` as one 10-output reduction per (in, out) channel pair: the 9 taps and
  (for the first input channel) the sum of gz."""
  c_in, c_out = xp_IxHxWxB.shape[0], gzp_OxHxWxB.shape[0]
  h, w = gzp_OxHxWxB.shape[1] - 2, gzp_OxHxWxB.shape[2] - 2
  add = lambda a, b: tuple(ai + bi for ai, bi in zip(a, b))

  def one_input_channel(first, xp_i):   # a scan step: xp stays one materialised array (fused into
    sums = []                            # the reductions, its producer, e.g. an unpool, ran 9 times: 3x slower)
    for o in range(c_out):
      g_o = gzp_OxHxWxB[o, 1:-1, 1:-1]   # sliced here, inside the loop, gz is only read padded
      ops = tuple(xp_i[dy:dy + h, dx:dx + w] * g_o for dy in range(3) for dx in range(3)) + (g_o * first,)
      rows = jax.lax.reduce(ops, (jnp.zeros((), g_o.dtype),) * 10, add, tuple(range(1, g_o.ndim)))   # 10 x (H,)
      sums.append(jnp.stack([jnp.sum(r) for r in rows]))
    return jnp.zeros_like(first), jnp.stack(sums)

  _, sums = jax.lax.scan(one_input_channel, jnp.ones((), gzp_OxHxWxB.dtype), xp_IxHxWxB)   # (C_in, C_out, 10)
  return jnp.transpose(sums[:, :, :9].reshape(c_in, c_out, 3, 3), (2, 3, 0, 1)), sums[0, :, 9]


_conv_padded.defvjp(_conv_padded_fwd, _conv_padded_bwd)


def _check(name, activation, x, even=False):
  if x.ndim != 4 or (even and (x.shape[1] % 2 or x.shape[2] % 2)):
    raise ValueError(f"{name} takes one (C, H, W, B) tile{' with even H and W' if even else ''}, got shape {x.shape}")
  if activation not in ACTIVATIONS:
    raise ValueError(f"activation {activation!r}: use one of {', '.join(str(a) for a in ACTIVATIONS)}")


def conv3x3_padded(xp_CxHxWxB: jax.Array, kernel_3x3xIxO: jax.Array, bias_O: jax.Array,
                   activation: str | None = None, n_acc: int = N_ACC) -> jax.Array:
  """`conv3x3` from and to zero-bordered tiles: xp is (C_in, H + 2, W + 2, B) with the input in
  its interior and zeros around it; returns (C_out, H + 2, W + 2, B), the output in the interior, a
  zero border: the next conv's padded input as it is (no pad pass between two convs). Its gradient
  holds both borders constant: the output border's cotangent is dropped, the input border's is zero."""
  _check("conv3x3_padded", activation, xp_CxHxWxB)
  return _conv_padded(xp_CxHxWxB, kernel_3x3xIxO, bias_O, activation, n_acc)


def conv3x3(x_CxHxWxB: jax.Array, kernel_3x3xIxO: jax.Array, bias_O: jax.Array,
            activation: str | None = None, n_acc: int = N_ACC) -> jax.Array:
  """Cross-correlation with zero padding 1 (= `nn.Conv(O, (3, 3), padding=1)` and
  `nn.ConvTranspose(O, (3, 3), padding="SAME")` with the same kernel), then the named activation.

  x is one batch tile, (C_in, H, W, B). Its gradient is written out (custom VJP): the input
  gradient is another shifted-slice conv, the kernel gradient reductions or one XLA convolution;
  differentiating the channel loop itself was 2x slower than XLA's plain convolution."""
  _check("conv3x3", activation, x_CxHxWxB)
  return _interior(_conv_padded(_pad_hw(x_CxHxWxB), kernel_3x3xIxO, bias_O, activation, n_acc))


def _parity_planes(xp_CxHxWxB):
  """[row parity][column parity] planes of a padded input, split once before a channel loop."""
  return [[xp_CxHxWxB[:, a::2, b::2] for b in range(2)] for a in range(2)]


def _plane_taps(planes, h2, w2):
  """tap(py, px, dy, dx, ci) = xp[ci, py + dy + 2i, px + dx + 2j] over the pooled grid (i, j), as a
  contiguous slice of the parity planes."""
  def tap(py, px, dy, dx, ci):
    oy, ox = (py + dy) // 2, (px + dx) // 2
    return planes[(py + dy) % 2][(px + dx) % 2][ci, oy:oy + h2, ox:ox + w2]
  return tap


def _strided_taps(xp, h2, w2):
  """The same taps as strided slices of the padded input itself: as fast when the batch (innermost)
  fills the SIMD lanes, and no planes to copy first."""
  return lambda py, px, dy, dx, ci: xp[ci, py + dy:py + dy + 2 * h2:2, px + dx:px + dx + 2 * w2:2]


def _pool_phases(tap, k_3x3xI, c_in, n_acc):
  """The 4 window positions (row-major) of one output channel's 2x2 pooling windows, before bias
  and activation: 4 stride-2 convolutions (taps from `_plane_taps` or `_strided_taps`)."""
  return [_partial_sums([k_3x3xI[dy, dx, ci] * tap(py, px, dy, dx, ci)
                         for dy in range(3) for dx in range(3) for ci in range(c_in)], n_acc)
          for py in range(2) for px in range(2)]


def _max4(v):
  return jnp.maximum(jnp.maximum(v[0], v[1]), jnp.maximum(v[2], v[3]))


def _conv_pool_scan(xp_CxHxWxB, kernel_3x3xIxO, bias_O, act, n_acc):
  """conv3x3 + act + 2x2 switch pool of the padded input in one pass per output channel, without
  the full-size output: the 4 window positions are 4 stride-2 convolutions, and as act is monotonic,
  max_i act(a_i + b) = act(max_i a_i + b) (exactly), so one activation per pooled value.

  The stride-2 taps are read from the padded input's four parity planes (rows and columns even /
  odd, split once before the channel loop), so every tap is a contiguous slice: with one image
  (B = 1, the online detector) a stride-2 slice of the innermost axis does not vectorise
  (features of one 96x336 frame 1.70 -> 1.32 ms); batched, the same speed."""
  c_in, h2, w2 = xp_CxHxWxB.shape[0], (xp_CxHxWxB.shape[1] - 2) // 2, (xp_CxHxWxB.shape[2] - 2) // 2
  tap = _plane_taps(_parity_planes(xp_CxHxWxB), h2, w2)
  k_Ox3x3xI = jnp.transpose(kernel_3x3xIxO, (3, 0, 1, 2))

  def one_channel(_, kb):
    k_3x3xI, b = kb
    phases = _pool_phases(tap, k_3x3xI, c_in, n_acc)
    pooled = act(_max4(phases) + b)
    # Switches from the activated values, as the plain pool sees them (ties after the activation).
    v = [act(p + b) for p in phases]
    sw = jnp.where(v[0] == pooled, 0.0, jnp.where(v[1] == pooled, 1.0, jnp.where(v[2] == pooled, 2.0, 3.0)))
    return None, (pooled, sw.astype(jnp.int8))

  _, (pooled, sw) = jax.lax.scan(one_channel, None, (k_Ox3x3xI, bias_O))
  return pooled, sw


@functools.partial(jax.custom_vjp, nondiff_argnums=(3, 4))
def _conv_pool(xp, kernel, bias, activation, n_acc):
  return _conv_pool_scan(xp, kernel, bias, ACTIVATIONS[activation][0], n_acc)


def _conv_pool_fwd(xp, kernel, bias, activation, n_acc):
  # Under differentiation: the full-size output is needed for the backward pass anyway.
  y = _conv_unpadded(xp, kernel, bias, ACTIVATIONS[activation][0], n_acc)
  pooled, sw = _pool(y)
  return (pooled, sw), (xp, kernel, y, sw)


def _conv_pool_bwd(activation, n_acc, res, g):
  xp, kernel, y, sw = res
  return _conv_backward(activation, n_acc, xp, kernel, y, _unpool(g[0], sw))


_conv_pool.defvjp(_conv_pool_fwd, _conv_pool_bwd)


def conv3x3_pool_padded(xp_CxHxWxB: jax.Array, kernel_3x3xIxO: jax.Array, bias_O: jax.Array,
                        activation: str | None = None, n_acc: int = N_ACC) -> tuple[jax.Array, jax.Array]:
  """`conv3x3_pool` of a zero-bordered tile (as `conv3x3_padded` takes): (pooled, switches), unpadded."""
  _check("conv3x3_pool_padded", activation, xp_CxHxWxB, even=True)   # H + 2 is even when H is
  return _conv_pool(xp_CxHxWxB, kernel_3x3xIxO, bias_O, activation, n_acc)


def conv3x3_pool(x_CxHxWxB: jax.Array, kernel_3x3xIxO: jax.Array, bias_O: jax.Array,
                 activation: str | None = None, n_acc: int = N_ACC) -> tuple[jax.Array, jax.Array]:
  """`max_pool_with_switches(conv3x3(x, kernel, bias, activation))`, fused when not differentiated."""
  _check("conv3x3_pool", activation, x_CxHxWxB, even=True)
  return _conv_pool(_pad_hw(x_CxHxWxB), kernel_3x3xIxO, bias_O, activation, n_acc)


def _quarters(x_CxHxWxB):
  """The four elements of every 2x2 window, in switch order (row-major)."""
  return [x_CxHxWxB[:, 0::2, 0::2], x_CxHxWxB[:, 0::2, 1::2], x_CxHxWxB[:, 1::2, 0::2], x_CxHxWxB[:, 1::2, 1::2]]


def _select_by_switch(q, sw_f32):
  return jnp.where(sw_f32 == 0, q[0], jnp.where(sw_f32 == 1, q[1], jnp.where(sw_f32 == 2, q[2], q[3])))


def _pool(x_CxHxWxB):
  q = _quarters(x_CxHxWxB)
  m = jnp.maximum(jnp.maximum(q[0], q[1]), jnp.maximum(q[2], q[3]))
  # Compared as float32 (int8 lanes cost 3x here); the max equals the switch element exactly.
  sw = jnp.where(q[0] == m, 0.0, jnp.where(q[1] == m, 1.0, jnp.where(q[2] == m, 2.0, 3.0)))
  return m, sw.astype(jnp.int8)


@jax.custom_vjp
def _pool_vjp(x):
  return _pool(x)


def _pool_fwd(x):
  pooled, sw = _pool(x)
  return (pooled, sw), sw


def _pool_bwd(sw, g):
  return (_unpool(g[0], sw),)   # the gradient goes to the switch element only, as in the plain pool


_pool_vjp.defvjp(_pool_fwd, _pool_bwd)


def max_pool_with_switches(x_CxHxWxB: jax.Array) -> tuple[jax.Array, jax.Array]:
  """2x2 stride-2 max pool on (C, H, W, ...) with switches 0..3 (row-major in the window, first max wins)."""
  h, w = x_CxHxWxB.shape[1:3]
  if h % 2 or w % 2:
    raise ValueError(f"max_pool_with_switches needs even height and width, got {h}x{w}")
  return _pool_vjp(x_CxHxWxB)


def _unpool(y_Cxhxwx, sw_Cxhxwx):
  c, h, w = y_Cxhxwx.shape[:3]
  rest = y_Cxhxwx.shape[3:]
  pos = (2 * jnp.arange(2, dtype=jnp.float32)[:, None] + jnp.arange(2, dtype=jnp.float32)[None, :])
  pos = pos.reshape((1, 1, 2, 1, 2) + (1,) * len(rest))
  sw = sw_Cxhxwx.astype(jnp.float32)[:, :, None, :, None]
  out = jnp.where(sw == pos, y_Cxhxwx[:, :, None, :, None], jnp.zeros((), y_Cxhxwx.dtype))
  return out.reshape((c, 2 * h, 2 * w) + rest)


@jax.custom_vjp
def _unpool_vjp(y, sw):
  return _unpool(y, sw)


def _unpool_fwd(y, sw):
  return _unpool(y, sw), sw


def _unpool_bwd(sw, g):
  return _select_by_switch(_quarters(g), sw.astype(jnp.float32)), None


_unpool_vjp.defvjp(_unpool_fwd, _unpool_bwd)


def unpool(y_Cxhxwx: jax.Array, sw_Cxhxwx: jax.Array) -> jax.Array:
  """Inverse routing of the pool: (C, h, w, ...) -> (C, 2h, 2w, ...), zeros off-switch."""
  if y_Cxhxwx.shape != sw_Cxhxwx.shape:
    raise ValueError(f"unpool: values {y_Cxhxwx.shape} and switches {sw_Cxhxwx.shape} differ in shape")
  return _unpool_vjp(y_Cxhxwx, sw_Cxhxwx)


# ----------------------------------------------------------------------------- layout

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


# ----------------------------------------------------------------------------- the DeconvNet's two halves

def encoder_tile(convs: Sequence[tuple[jax.Array, jax.Array]], stages: Sequence[Sequence[int]],
                 activation: str, x_BxHxWx1: jax.Array, _=None) -> tuple[dict, dict]:
  """Conv stages with switch pooling on one tile. Returns (NHWC maps conv{n}, pool{s}, switches,
  {"switches": the switches in this module's (C, h, w, B) layout, for `decoder_tile`})."""
  out, switches, switches_c = {}, [], []
  xp = _pad_hw(to_cmajor(x_BxHxWx1))   # every conv reads and writes zero-bordered tiles
  n = 0
  for s, widths in enumerate(stages):
    for j in range(len(widths)):
      kernel, bias = convs[n]
      n += 1
      if j + 1 < len(widths):
        xp = conv3x3_padded(xp, kernel, bias, activation)
        out[f"conv{n}"] = from_cmajor(_interior(xp))
      else:
        # The full-size map is computed again only if someone uses it (else XLA drops it).
        out[f"conv{n}"] = from_cmajor(_interior(conv3x3_padded(xp, kernel, bias, activation)))
        x, sw = conv3x3_pool_padded(xp, kernel, bias, activation)
        xp = _pad_hw(x)
    switches_c.append(sw)
    switches.append(from_cmajor(sw))
    out[f"pool{s + 1}"] = from_cmajor(x)
  out["switches"] = tuple(switches)
  return out, {"switches": tuple(switches_c)}


def encode_last_pool(convs: Sequence[tuple[jax.Array, jax.Array]], stages: Sequence[Sequence[int]],
                     activation: str, x_BxHxWx1: jax.Array, tile: int, n_acc: int = N_ACC) -> jax.Array:
  """The encoder's last pooled maps only (B, h, w, C) NHWC, for encoding: equal to
  `encoder_tile(...)[0]["pool{n}"]` tile by tile (the same channel arithmetic, no switches).

  The tiles go through one `lax.scan` that carries a zero-bordered buffer per layer: each layer
  writes its channels into the interior of its buffer, which is the next layer's padded input, so no
  tile pads, and no tile zero-fills the outputs of its channel loops (per tile, `lax.map` and
  `lax.scan` outputs start as zeros; these buffers are zeroed once per call), and the pooled convs
  read their taps as strided slices of it (no parity planes to copy): batch 128 on one thread
  116 -> 108 ms."""
  b, h, w = x_BxHxWx1.shape[:3]
  act = ACTIVATIONS[activation][0]
  n = -(-b // tile)
  x = x_BxHxWx1 if n * tile == b else jnp.concatenate(
      [x_BxHxWx1, jnp.zeros((n * tile - b,) + x_BxHxWx1.shape[1:], x_BxHxWx1.dtype)])
  shapes, pooled_after = [(x_BxHxWx1.shape[3], h, w)], []
  for widths in stages:
    for j, wd in enumerate(widths):
      pool = j + 1 == len(widths)
      h, w = (h // 2, w // 2) if pool else (h, w)
      shapes.append((int(wd), h, w))
      pooled_after.append(pool)
  # Zeroed once per call and carried across tiles (each tile rewrites the interiors).
  buffers = tuple(_bordered_buffer(x, (c, hh + 2, ww + 2, tile)) for c, hh, ww in shapes)

  # (O, 3, 3, I) kernels and biases once, outside the loop over tiles.
  weights = [(jnp.transpose(k, (3, 0, 1, 2)), bias) for k, bias in convs]

  def one_tile(bufs, x_tile):
    bufs = [jax.lax.dynamic_update_slice(bufs[0], to_cmajor(x_tile), (0, 1, 1, 0))] + list(bufs[1:])
    for i, ((k_Ox3x3xI, bias), pool) in enumerate(zip(weights, pooled_after)):
      bufs[i + 1] = _channels_into(bufs[i], k_Ox3x3xI, bias, bufs[i + 1], act, n_acc, pool)
    return tuple(bufs), from_cmajor(_interior(bufs[-1]))

  _, maps = jax.lax.scan(one_tile, buffers, x.reshape((n, tile) + x.shape[1:]))
  return maps.reshape((n * tile,) + maps.shape[2:])[:b]


def decoder_tile(deconvs: Sequence[tuple[jax.Array, jax.Array]], stages: Sequence[Sequence[int]],
                 activation: str, args_B, args_T) -> tuple[dict, dict]:
  """Unpool + 3x3 convs mirroring the encoder on one tile; the last conv has no activation.

  args_B: (x_Bxhxwxc NHWC, NHWC switches or None); args_T: {"switches": (C, h, w, B) switches} or {}."""
  x_nhwc, switches_nhwc = args_B
  switches = args_T["switches"] if args_T else tuple(to_cmajor(s) for s in switches_nhwc)
  out = {}
  x = to_cmajor(x_nhwc)
  n_total = len(deconvs)
  j = 0
  for s in reversed(range(len(stages))):
    x = unpool(x, switches[s])
    out[f"unpool{len(stages) - s}"] = from_cmajor(x)
    xp = _pad_hw(x)   # the stage's convs read and write zero-bordered tiles
    for _ in stages[s]:
      kernel, bias = deconvs[j]
      j += 1
      xp = conv3x3_padded(xp, kernel, bias, activation if j < n_total else None)
      out[f"deconv{j}"] = from_cmajor(_interior(xp))
    x = _interior(xp)
  return out, {}


def conv_widths(stages: Sequence[Sequence[int]], in_channels: int = 1) -> list[tuple[int, int]]:
  """(in, out) channels of every encoder conv."""
  widths, c = [], in_channels
  for stage in stages:
    for wd in stage:
      widths.append((c, int(wd)))
      c = int(wd)
  return widths


AUTO_MIN_PIXELS = 96 * 96


def fast_is_better(stages: Sequence[Sequence[int]], image_hw=(96, 336), max_macs_per_pixel: int = 9 * 512) -> bool:
  """Whether `impl="auto"` takes this path: every conv has few multiply-adds per pixel (9 x in x out;
  measured still 2x faster to encode at 16 -> 32 channels) and the image has >= 96 x 96 pixels
  (the fast path compiles ~5 s longer, which does not pay on small test-size images)."""
  narrow = all(9 * ci * co <= max_macs_per_pixel for ci, co in conv_widths(stages))
  return narrow and int(image_hw[0]) * int(image_hw[1]) >= AUTO_MIN_PIXELS


__all__ = ["conv3x3", "conv3x3_pool", "conv3x3_padded", "conv3x3_pool_padded", "max_pool_with_switches", "unpool", "tiled", "encoder_tile", "encode_last_pool",
           "decoder_tile",
           "conv_widths", "fast_is_better", "to_cmajor", "from_cmajor", "N_ACC"]
