"""Seed 002's deconvolution-net autoencoder with switch unpooling and an LCA bottleneck.

Default (seed 002 layer table, C x H x W):
  input 1x96x336 -> Conv-1 2 -> Conv-2 3 -> Pool-1 3x48x168 -> Conv-3 5 -> Conv-4 8
  -> Pool-2 8x24x84 -> Conv-5 5 -> Pool-3 5x12x42 -> LCA-enc 5x40 -> LCA-dec 5x12x42
  -> Unpool-1 5x24x84 -> Deconv-1 8 -> Unpool-2 8x48x168 -> Deconv-2 5 -> Deconv-3 3
  -> Unpool-3 3x96x336 -> Deconv-4 2 -> Deconv-5 1x96x336.

`stages` lists the conv widths of each encoder stage (each stage ends in a
pool); the decoder mirrors it exactly (unpool, then transposed convs back to
each conv's input width). LCA = a fully connected map per channel from its
h x w plane to `lca_dim` values (and back in the decoder).
Arrays are NHWC; the table's C x H x W is (H, W, C) here.

`backend` picks how the 3x3 convs and the switch pooling run (`lcd_jax.ops`): "xla" (lax's
convolution, NHWC: GPUs, TPUs, wide convs), "cpu" (the CPU kernels: channel-major, batch-minor
tiles, ~8x faster encoding and ~3x faster training on CPU at 96x336) or "auto" (the CPU kernels
for narrow convs on images of at least 96x96 pixels, `ops.cpu_kernels_pay`). The network below
is written once over a backend: the same parameter tree and the same function up to float
summation order with either (tests/test_cpu_kernels.py).
"""

from __future__ import annotations

import functools
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from lcd_jax import ops


def activation_fn(name: str):
  """The activation `name` as the XLA backend applies it (for layers outside the conv stages)."""
  ops.check_activation(name)
  return ops.xla.ACTIVATIONS[name]


class ConvParams(nn.Module):
  """The parameters of `nn.Conv(features, (3, 3))` / `nn.ConvTranspose` (same names, shapes,
  initialisers and RNG use), which the ops backend applies."""
  features: int
  in_features: int

  @nn.compact
  def __call__(self):
    kernel = self.param("kernel", nn.initializers.lecun_normal(), (3, 3, self.in_features, self.features),
                        jnp.float32)
    bias = self.param("bias", nn.initializers.zeros_init(), (self.features,), jnp.float32)
    return kernel, bias


def l2_normalize(x: jax.Array, axis: int = -1, eps: float = 1e-8) -> jax.Array:
  return x / jnp.sqrt(jnp.sum(x * x, axis=axis, keepdims=True) + eps)


class ChannelwiseDense(nn.Module):
  """Per-channel fully connected map: (B, P, C) -> (B, C, K), one P x K matrix per channel."""
  features: int

  @nn.compact
  def __call__(self, x_BxPxC: jax.Array) -> jax.Array:
    _, p, c = x_BxPxC.shape
    kernel = self.param("kernel", nn.initializers.lecun_normal(in_axis=1, out_axis=2, batch_axis=(0,)),
                        (c, p, self.features))
    bias = self.param("bias", nn.initializers.zeros, (c, self.features))
    return jnp.einsum("bpc,cpk->bck", x_BxPxC, kernel) + bias


def encoder_stages(backend, convs, stages, activation: str, x_BxHxWxC: jax.Array, _=None):
  """Conv stages, each ending in a switch pool, on one batch tile of the backend: (NHWC maps
  conv{n}, pool{s} and "switches" (NHWC int8), the switches in the backend's layout). Maps that
  nobody reads are dropped by XLA; the CPU kernels' fused conv + pool then skips the full-size map."""
  maps, switches = {}, []
  x = backend.enter(x_BxHxWxC)
  n = 0
  for s, widths in enumerate(stages):
    for j in range(len(widths)):
      kernel, bias = convs[n]
      n += 1
      y = backend.conv(x, kernel, bias, activation)
      maps[f"conv{n}"] = backend.leave(y)
      if j + 1 < len(widths):
        x = y
      else:
        x, sw = backend.conv_pool(x, kernel, bias, activation)
        switches.append(sw)
        maps[f"pool{s + 1}"] = backend.leave(x)
  maps["switches"] = tuple(backend.leave_switches(sw) for sw in switches)
  return maps, tuple(switches)


def decoder_stages(backend, deconvs, stages, activation: str, x_BxhxwxC: jax.Array, switches):
  """Unpool + 3x3 convs mirroring `encoder_stages` on one batch tile; the last conv has no
  activation. switches: the encoder's, in the backend's layout. Returns (NHWC maps, None)."""
  maps = {}
  x = backend.enter(x_BxhxwxC)
  j = 0
  for s in reversed(range(len(stages))):
    x = backend.unpool(x, switches[s])
    maps[f"unpool{len(stages) - s}"] = backend.leave(x)
    for _ in stages[s]:
      kernel, bias = deconvs[j]
      j += 1
      x = backend.conv(x, kernel, bias, activation if j < len(deconvs) else None)
      maps[f"deconv{j}"] = backend.leave(x)
  return maps, None


class Encoder(nn.Module):
  """Conv stages with switch pooling, then the LCA encoder. Returns (code_BxCxK, intermediates):
  the NHWC maps, "pre_lca", "code", "switches" (NHWC) and "routing" (the switches in the
  backend's layout, for `Decoder`)."""
  stages: Sequence[Sequence[int]] = ((2, 3), (5, 8), (5,))
  lca_dim: int = 40
  activation: str = "elu"
  backend: str = "auto"   # auto | cpu | xla (see the module docstring)
  tile: int = 16          # CPU kernels: images per batch tile

  @nn.compact
  def __call__(self, x_BxHxWxC: jax.Array, tile: int | None = None):
    """tile: the CPU kernels' batch tile for this call (default `self.tile`; the same function)."""
    ops.check_activation(self.activation)
    backend = ops.backend(self.backend, self.stages, x_BxHxWxC.shape[1:3])
    convs = [ConvParams(co, ci, name=f"conv{n + 1}")()
             for n, (ci, co) in enumerate(ops.conv_widths(self.stages, x_BxHxWxC.shape[-1]))]
    inter, routing = backend.tiled(
        functools.partial(encoder_stages, backend, convs, self.stages, self.activation), tile or self.tile, x_BxHxWxC)
    x = inter[f"pool{len(self.stages)}"]
    inter["pre_lca"] = x  # the high-dimensional feature of the two-tier database
    b, h, w, c = x.shape
    code = ChannelwiseDense(self.lca_dim, name="lca_enc")(x.reshape(b, h * w, c))
    inter["code"] = code
    inter["routing"] = routing
    return code, inter


class Decoder(nn.Module):
  """LCA decoder, then unpool + transposed convs mirroring the encoder (at stride 1 a transposed
  3x3 conv with SAME padding is a 3x3 cross-correlation). `routing`: the encoder's "routing"."""
  stages: Sequence[Sequence[int]] = ((2, 3), (5, 8), (5,))
  plane_hw: tuple[int, int] = (12, 42)
  out_channels: int = 1
  activation: str = "elu"
  backend: str = "auto"
  tile: int = 16

  @nn.compact
  def __call__(self, code_BxCxK: jax.Array, routing):
    b, c, _ = code_BxCxK.shape
    h, w = self.plane_hw
    x = activation_fn(self.activation)(ChannelwiseDense(h * w, name="lca_dec")(code_BxCxK.transpose(0, 2, 1)))
    x = x.transpose(0, 2, 1).reshape(b, h, w, c)   # (B, C, h*w) -> (B, h, w, C)
    factor = 2 ** len(self.stages)
    backend = ops.backend(self.backend, self.stages, (h * factor, w * factor))
    # Mirror of encoder conv k (0-based) maps back to its input width.
    in_widths = [ci for ci, _ in ops.conv_widths(self.stages, self.out_channels)]
    deconvs, cur = [], c
    for k in reversed(range(len(in_widths))):
      deconvs.append(ConvParams(in_widths[k], cur, name=f"deconv{len(deconvs) + 1}")())
      cur = in_widths[k]
    maps, _ = backend.tiled(functools.partial(decoder_stages, backend, deconvs, self.stages, self.activation),
                            self.tile, x, routing)
    return maps[f"deconv{len(deconvs)}"], {"lca_dec": x, **maps}


class DeconvNetAE(nn.Module):
  """The autoencoder. `__call__` returns (reconstruction_BxHxWx1 in [0, 1], intermediates)."""
  input_size: tuple[int, int] = (96, 336)
  stages: Sequence[Sequence[int]] = ((2, 3), (5, 8), (5,))
  lca_dim: int = 40
  activation: str = "elu"  # the seed names none; ReLU units die in these 2-5 channel layers (measured)
  backend: str = "auto"    # auto | cpu | xla: how the convs run (same parameters, same function)
  tile: int = 16           # CPU kernels: images per batch tile (training)
  encode_tile: int = 8     # ... when only encoding (features / describe): 6% faster at 96x336, 2% slower to train

  def setup(self):
    factor = 2 ** len(self.stages)
    h, w = self.input_size
    if h % factor or w % factor:
      raise ValueError(f"input size {h}x{w} must be divisible by {factor} ({len(self.stages)} pooling layers)")
    self.encoder = Encoder(self.stages, self.lca_dim, self.activation, self.backend, self.tile)
    self.decoder = Decoder(self.stages, (h // factor, w // factor), 1, self.activation, self.backend, self.tile)

  def __call__(self, x_BxHxWx1: jax.Array):
    code, enc = self.encoder(x_BxHxWx1)
    logits, dec = self.decoder(code, enc.pop("routing"))
    return nn.sigmoid(logits), {**enc, **dec, "reconstruction": nn.sigmoid(logits)}

  def features(self, x_BxHxWx1: jax.Array) -> dict:
    """{"low": L2-normalised LCA code (B, C*K), "high": L2-normalised pre-LCA maps (B, h*w*C)}."""
    code, enc = self.encoder(x_BxHxWx1, tile=self.encode_tile)
    b = code.shape[0]
    return {"low": l2_normalize(code.reshape(b, -1)), "high": l2_normalize(enc["pre_lca"].reshape(b, -1))}

  def describe(self, x_BxHxWx1: jax.Array) -> jax.Array:
    return self.features(x_BxHxWx1)["low"]

  def compare(self, za_NxD: jax.Array, zb_MxD: jax.Array) -> jax.Array:
    """Cosine similarity of L2-normalised descriptors."""
    return za_NxD @ zb_MxD.T
