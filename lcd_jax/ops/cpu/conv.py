"""3x3 convolutions (and a fused conv + 2x2 switch pool) of channel-major, batch-minor tiles.

XLA:CPU runs a generic convolution with 1-8 channels at a few percent of the
machine's peak. Here a 3x3 convolution of a (C, H, W, B) tile (B = up to 16
images, innermost, so every pixel is one or two SIMD vectors) is, for each
output channel, a sum of 9 x C_in shifted slices times scalar weights: one
vectorised loop with fused multiply-adds. The output channels are the iterations
of a loop (`lax.fori_loop` / `lax.scan`), which keeps XLA from fusing a layer
into each of its consumers (recomputing it up to 9 times) and lets each channel
be written in place, into the interior of a zero-bordered tile: the next layer's
padded input, with no pad pass between. Partial sums are kept in `n_acc`
accumulators so the adds do not wait on each other. Gradients are written out
(custom VJPs); the numbers equal lax's convolution up to float summation order
(tests/test_cpu_kernels.py).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from lcd_jax.ops.cpu.activations import ACTIVATIONS
from lcd_jax.ops.cpu.layout import interior, pad_hw
from lcd_jax.ops.cpu.pool import pool_forward, unpool_forward

N_ACC = 4  # independent partial sums per output (measured: 1 -> 1.45x slower; 4 best in training, 3-5 alike encoding)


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


def _channels_into(xp, k_Ox3x3xI, bias_O, out, act, n_acc, border=1):
  """Every output channel of the 3x3 conv of the padded input xp, plus bias, then act, written into
  the interior of `out` ((O, h + 2, w + 2, B), zero border): the next layer's padded input, with no
  pad pass between the two (border=0: into all of an (O, h, w, B) `out`). A `fori_loop` over the
  channels."""
  k_Ox3x3xI, bias_O = jnp.asarray(k_Ox3x3xI), jnp.asarray(bias_O)   # indexed by the loop's counter

  def one_channel(o, out):
    y = _channel(xp, k_Ox3x3xI[o], bias_O[o], act, n_acc)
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
  return _conv_backward(activation, n_acc, xp, kernel, interior(yp), interior(g_p))


def _conv_backward(activation, n_acc, xp, kernel, y, g_OxHxWxB):
  """(cotangent of the padded input xp, zero on its border; kernel gradient; bias gradient) of
  act(conv(xp) + b) = y, given the output's cotangent g."""
  d_act = ACTIVATIONS[activation][1]
  # gz padded once, and only ever read padded (the loops below slice it): then its product and its
  # padding are one pass (gz alone in memory, then padded, cost a third more). The barrier keeps it
  # one materialised array: else XLA recomputes g * d_act(y) inside consumers it fuses into (the
  # Eigen operands' transposes: 1.0 instead of 0.6 ms at 8 x 48 x 168 x 16).
  gz_p = jax.lax.optimization_barrier(pad_hw(g_OxHxWxB if d_act is None else g_OxHxWxB * d_act(y)))
  # Input gradient: the same kind of conv, of gz with the flipped, channel-swapped kernel, written
  # into a zero-bordered tile: the cotangent of xp's interior (xp's border is zero by contract).
  k_flip = jnp.transpose(kernel[::-1, ::-1], (0, 1, 3, 2))
  gx_p = _conv_into_border(gz_p, k_flip, jnp.zeros((xp.shape[0],), gz_p.dtype), ACTIVATIONS[None][0], n_acc)
  return (gx_p,) + _kernel_and_bias_grad(xp, gz_p)


EIGEN_LANES = 8          # XLA's convolution (Eigen) is 2-3x faster when its output features are a multiple of this
MAX_REDUCE_PAIRS = 32    # above this many (in, out) channel pairs the reductions' program grows too long


def _kernel_and_bias_grad(xp_IxHxWxB, gzp_OxHxWxB):
  """(3, 3, C_in, C_out): sum over pixels and images of xp[i, y + dy, x + dx] * gz[o, y, x], from
  x and gz padded (as `pad_hw`); and (C_out,): the sum of gz (in the same pass where it can).

  As a convolution of x (C_in as batch, the images as features) with gz as an H x W kernel when
  C_out is a multiple of 8 lanes, or the same convolution with the roles swapped (gz as batch, x
  as kernel: the taps come out flipped) when C_in is; otherwise, as one 10-output reduction (9
  taps, the bias) per (in, out) channel pair over (W, B), then H. Per layer of the default model (one thread, tile
  16): 2.3-7.0 ms instead of 7.3-19.3 (1-2-3 and 5-3-2-1 channels), 1.3 / 5.2 instead of 3.0 /
  12.1 ms (8 -> 5); the kernel gradient was 42% of a train step."""
  c_in, c_out = xp_IxHxWxB.shape[0], gzp_OxHxWxB.shape[0]
  gz_OxHxWxB = interior(gzp_OxHxWxB)
  conv = lambda a, b, pad: jax.lax.conv_general_dilated(   # b in as HWIO explicitly: as OHWI, inside a tile
      a, jnp.transpose(b, (1, 2, 3, 0)), (1, 1), pad,        # loop, XLA emits a naive loop 2-3.5x slower
      dimension_numbers=("NHWC", "HWIO", "NHWC"))
  if c_out % EIGEN_LANES and c_in % EIGEN_LANES == 0:
    gk = jnp.transpose(conv(gz_OxHxWxB, interior(xp_IxHxWxB), ((1, 1), (1, 1)))[:, ::-1, ::-1, :], (1, 2, 3, 0))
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
  return interior(_conv_padded(pad_hw(x_CxHxWxB), kernel_3x3xIxO, bias_O, activation, n_acc))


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


def _pool_phases(tap, k_3x3xI, c_in, n_acc):
  """The 4 window positions (row-major) of one output channel's 2x2 pooling windows, before bias
  and activation: 4 stride-2 convolutions (taps from `_plane_taps`)."""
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
  pooled, sw = pool_forward(y)
  return (pooled, sw), (xp, kernel, y, sw)


def _conv_pool_bwd(activation, n_acc, res, g):
  xp, kernel, y, sw = res
  return _conv_backward(activation, n_acc, xp, kernel, y, unpool_forward(g[0], sw))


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
  return _conv_pool(pad_hw(x_CxHxWxB), kernel_3x3xIxO, bias_O, activation, n_acc)
