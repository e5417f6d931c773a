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

`impl` picks how the 3x3 convs and the switch pooling run: "plain" (`nn.Conv`,
`nn.ConvTranspose`, `switch_pool`), "fast" (`fast_conv`: channel-major,
batch-minor shifted-slice convs in batch tiles, ~8x faster encoding and ~4x
faster training on CPU at 96x336) or "auto" (fast for narrow convs on images of
at least 96x96 pixels, see `fast_conv.fast_is_better`: the fast path takes ~5 s
longer to compile, which small test-size images do not win back). Both create
the same parameter tree and compute the same function up to float summation
order (tests/test_fast_encoder.py).
"""

from __future__ import annotations

import functools
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from lcd_jax.models import fast_conv
from lcd_jax.models.switch_pool import max_pool_with_switches, unpool

IMPLS = ("auto", "fast", "plain")


ACTIVATIONS = {"elu": nn.elu, "relu": nn.relu, "leaky_relu": lambda x: nn.leaky_relu(x, 0.1)}


def activation_fn(name: str):
  if name not in ACTIVATIONS:
    raise ValueError(f"activation {name!r}: use one of {', '.join(ACTIVATIONS)}")
  return ACTIVATIONS[name]


def use_fast(impl: str, stages, image_hw) -> bool:
  """Whether `impl` runs the fast path for these stages and input size (H, W)."""
  if impl not in IMPLS:
    raise ValueError(f"impl {impl!r}: use one of {', '.join(IMPLS)}")
  return impl == "fast" or (impl == "auto" and fast_conv.fast_is_better(stages, image_hw))


class ConvParams(nn.Module):
  """The parameters of `nn.Conv(features, (3, 3))` / `nn.ConvTranspose` (same names, shapes,
  initialisers and RNG use), for the fast path, which applies them itself."""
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


class Encoder(nn.Module):
  """Conv stages with switch pooling, then the LCA encoder. Returns (code_BxCxK, intermediates)."""
  stages: Sequence[Sequence[int]] = ((2, 3), (5, 8), (5,))
  lca_dim: int = 40
  activation: str = "elu"
  impl: str = "auto"   # auto | fast | plain (see the module docstring)
  tile: int = 16       # fast path: images per batch tile

  @nn.compact
  def __call__(self, x_BxHxWx1: jax.Array, tile: int | None = None, maps: bool = True):
    """tile: the fast path's batch tile for this call (default `self.tile`; the same function).
    maps=False: only "pre_lca" and "code" in the intermediates (the fast path then encodes a batch
    of several tiles through `fast_conv.encode_last_pool`: 7.4 vs 6.2x PyTorch's encode, 2026-12-16)."""
    act = activation_fn(self.activation)
    tile = tile or self.tile
    fast = use_fast(self.impl, self.stages, x_BxHxWx1.shape[1:3])
    if fast:
      convs = [ConvParams(co, ci, name=f"conv{n + 1}")()
               for n, (ci, co) in enumerate(fast_conv.conv_widths(self.stages, x_BxHxWx1.shape[-1]))]
    if fast and not maps and x_BxHxWx1.shape[0] > tile:
      inter, switches = {}, []
      x = fast_conv.encode_last_pool(convs, self.stages, self.activation, x_BxHxWx1, tile)
    elif fast:
      inter, tiles = fast_conv.tiled(
          lambda x_b, _: fast_conv.encoder_tile(convs, self.stages, self.activation, x_b), tile, x_BxHxWx1)
      switches = list(inter.pop("switches"))
      # The same switches, still in the fast path's per-tile layout: the fast decoder takes these
      # directly (transposing int8 switches to NHWC and back cost ~15% of a train step).
      inter["switch_tiles"] = tiles["switches"]
      x = inter[f"pool{len(self.stages)}"]
    else:
      inter = {}
      switches = []
      x = x_BxHxWx1
      n = 0
      for s, widths in enumerate(self.stages):
        for width in widths:
          n += 1
          x = act(nn.Conv(width, (3, 3), padding=1, name=f"conv{n}")(x))
          inter[f"conv{n}"] = x
        x, sw = max_pool_with_switches(x)
        switches.append(sw)
        inter[f"pool{s + 1}"] = x
    inter["pre_lca"] = x  # the high-dimensional feature of the two-tier database
    b, h, w, c = x.shape
    code = ChannelwiseDense(self.lca_dim, name="lca_enc")(x.reshape(b, h * w, c))
    inter["code"] = code
    inter["switches"] = tuple(switches)
    return code, inter


class Decoder(nn.Module):
  """LCA decoder, then unpool + transposed convs mirroring the encoder.

  switches: the encoder's NHWC "switches"; switch_tiles: the fast encoder's "switch_tiles" (the
  same switches in its per-tile layout, same tile), which the fast decoder reads directly."""
  stages: Sequence[Sequence[int]] = ((2, 3), (5, 8), (5,))
  plane_hw: tuple[int, int] = (12, 42)
  out_channels: int = 1
  activation: str = "elu"
  impl: str = "auto"
  tile: int = 16

  @nn.compact
  def __call__(self, code_BxCxK: jax.Array, switches: Sequence[jax.Array], switch_tiles=None):
    act = activation_fn(self.activation)
    inter = {}
    b, c, _ = code_BxCxK.shape
    h, w = self.plane_hw
    x = act(ChannelwiseDense(h * w, name="lca_dec")(code_BxCxK.transpose(0, 2, 1)))  # (B, C, h*w)
    x = x.transpose(0, 2, 1).reshape(b, h, w, c)
    inter["lca_dec"] = x
    in_widths = [self.out_channels] + [wd for stage in self.stages for wd in stage][:-1]
    # in_widths[k] is the input width of encoder conv k (0-based): the target of its mirror.
    conv_index = sum(len(s) for s in self.stages)
    factor = 2 ** len(self.stages)
    if switch_tiles is not None or use_fast(self.impl, self.stages, (h * factor, w * factor)):
      deconvs, cur = [], c
      for k in reversed(range(conv_index)):
        deconvs.append(ConvParams(in_widths[k], cur, name=f"deconv{len(deconvs) + 1}")())
        cur = in_widths[k]
      fn = functools.partial(fast_conv.decoder_tile, deconvs, self.stages, self.activation)
      if switch_tiles is not None:   # (n_tiles, C, h, w, tile) each
        maps, _ = fast_conv.tiled(lambda x_b, t: fn((x_b, None), t), self.tile, x,
                                  {"switches": tuple(switch_tiles)})
      else:                       # NHWC switches, as the plain encoder returns them
        maps, _ = fast_conv.tiled(lambda a_b, _: fn(a_b, {}), self.tile, (x, tuple(switches)))
      inter.update(maps)
      return maps[f"deconv{conv_index}"], inter
    n_deconv = 0
    for s in reversed(range(len(self.stages))):
      x = unpool(x, switches[s])
      inter[f"unpool{len(self.stages) - s}"] = x
      for _ in self.stages[s]:
        conv_index -= 1
        n_deconv += 1
        x = nn.ConvTranspose(in_widths[conv_index], (3, 3), padding="SAME", name=f"deconv{n_deconv}")(x)
        if conv_index > 0:
          x = act(x)
        inter[f"deconv{n_deconv}"] = x
    return x, inter


class DeconvNetAE(nn.Module):
  """The autoencoder. `__call__` returns (reconstruction_BxHxWx1 in [0, 1], intermediates)."""
  input_size: tuple[int, int] = (96, 336)
  stages: Sequence[Sequence[int]] = ((2, 3), (5, 8), (5,))
  lca_dim: int = 40
  activation: str = "elu"  # the seed names none; ReLU units die in these 2-5 channel layers (measured)
  impl: str = "auto"       # auto | fast | plain: how the convs run (same parameters, same function)
  tile: int = 16           # fast path: images per batch tile (training)
  encode_tile: int = 8     # ... when only encoding (features / describe): 6% faster at 96x336, 2% slower to train

  def setup(self):
    factor = 2 ** len(self.stages)
    h, w = self.input_size
    if h % factor or w % factor:
      raise ValueError(f"input size {h}x{w} must be divisible by {factor} ({len(self.stages)} pooling layers)")
    self.encoder = Encoder(self.stages, self.lca_dim, self.activation, self.impl, self.tile)
    self.decoder = Decoder(self.stages, (h // factor, w // factor), 1, self.activation, self.impl, self.tile)

  def __call__(self, x_BxHxWx1: jax.Array):
    code, enc = self.encoder(x_BxHxWx1)
    logits, dec = self.decoder(code, enc["switches"], switch_tiles=enc.get("switch_tiles"))
    return nn.sigmoid(logits), {**enc, **dec, "reconstruction": nn.sigmoid(logits)}

  def features(self, x_BxHxWx1: jax.Array) -> dict:
    """{"low": L2-normalised LCA code (B, C*K), "high": L2-normalised pre-LCA maps (B, h*w*C)}."""
    code, enc = self.encoder(x_BxHxWx1, tile=self.encode_tile, maps=False)
    b = code.shape[0]
    return {"low": l2_normalize(code.reshape(b, -1)), "high": l2_normalize(enc["pre_lca"].reshape(b, -1))}

  def describe(self, x_BxHxWx1: jax.Array) -> jax.Array:
    return self.features(x_BxHxWx1)["low"]

  def compare(self, za_NxD: jax.Array, zb_MxD: jax.Array) -> jax.Array:
    """Cosine similarity of L2-normalised descriptors."""
    return za_NxD @ zb_MxD.T
