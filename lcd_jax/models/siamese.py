"""Seed 000's Siamese network: twin branches with shared weights (the DeconvNet
autoencoder's `Encoder`, so that its trained weights can initialise them), and one of two heads.

Branch feature f = L2-normalised flattened LCA code of the encoder (C * K values;
`branch_feature="high"`: the pre-LCA maps instead). `input_norm="standardize"`
first gives each image zero mean and unit spread (kept around 0.5).
Heads (`model.head`):
- "concat" (seed 000): [f_a, f_b] -> 3 hidden dense layers -> 1 logit
  ("same place"; sigmoid + BCE). `compare(za, zb)` runs the head on every
  pair, in row blocks; the first dense layer is split into its f_a and f_b
  halves so each descriptor is multiplied once, not once per pair.
- "embedding": f -> dense projection -> L2-normalised embedding e, compared by
  `model.distance`: cosine, euclidean or the learned mahalanobis (a matrix L in
  the parameters). Similarity = -distance (cosine: the cosine itself). For BCE
  training a learned scale and bias turn the similarity into a logit.

Params: {"encoder": <same tree as DeconvNetAE's encoder>, "head": {...}}.
`describe` returns f (concat head) or e (embedding head); `features` returns
{"low": describe, "high": L2-normalised pre-LCA maps}.
"""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from lcd_jax import losses
from lcd_jax.errors import LcdError, require
from lcd_jax.models.deconvnet import Encoder, l2_normalize

HEADS = ("concat", "embedding")
DISTANCES = ("cosine", "euclidean", "mahalanobis")
INPUT_NORMS = ("none", "standardize")
BRANCH_FEATURES = ("code", "high")


def standardize(x_BxHxWx1: jax.Array, spread: float = 0.25) -> jax.Array:
  """Per image: zero mean, unit std, then scaled by `spread` around 0.5, so the
  values stay in the autoencoder's [0, 1]-ish input range (its encoder can still initialise ours).
  Removes a season's global brightness and contrast (snow, dusk)."""
  mean = jnp.mean(x_BxHxWx1, axis=(1, 2, 3), keepdims=True)
  std = jnp.std(x_BxHxWx1, axis=(1, 2, 3), keepdims=True)
  return (x_BxHxWx1 - mean) / (std + 1e-2) * spread + 0.5


def _dropout(module: nn.Module, x: jax.Array, rate: float, train: bool) -> jax.Array:
  if not train or rate <= 0.0:
    return x
  keep = jax.random.bernoulli(module.make_rng("dropout"), 1.0 - rate, x.shape)
  return jnp.where(keep, x / (1.0 - rate), 0.0)


class ConcatHead(nn.Module):
  """[f_a, f_b] -> hidden dense layers (ReLU, dropout) -> one logit. Params are
  declared explicitly so that `all_pairs` can reuse them on N x M pairs."""
  feature_dim: int
  hidden: Sequence[int] = (256, 64, 16)
  dropout: float = 0.0
  block: int = 64           # rows of the N x M pair grid evaluated at once in all_pairs

  def setup(self):
    init = nn.initializers.lecun_normal()
    widths = list(self.hidden) + [1]
    self.w_first_a = self.param("dense0_a", init, (self.feature_dim, widths[0]))
    self.w_first_b = self.param("dense0_b", init, (self.feature_dim, widths[0]))
    self.b_first = self.param("dense0_bias", nn.initializers.zeros, (widths[0],))
    self.rest = [(self.param(f"dense{k}", init, (widths[k - 1], widths[k])),
                  self.param(f"dense{k}_bias", nn.initializers.zeros, (widths[k],)))
                 for k in range(1, len(widths))]

  def _tail(self, h: jax.Array, train: bool) -> jax.Array:
    for w, b in self.rest:
      h = _dropout(self, nn.relu(h), self.dropout, train)
      h = h @ w + b
    return h[..., 0]

  def __call__(self, fa_BxD: jax.Array, fb_BxD: jax.Array, train: bool = False) -> jax.Array:
    """Logits (B,) of aligned pairs."""
    h = fa_BxD @ self.w_first_a + fb_BxD @ self.w_first_b + self.b_first
    return self._tail(h, train)

  def all_pairs(self, fa_NxD: jax.Array, fb_MxD: jax.Array) -> jax.Array:
    """Logits (N, M) of every pair, in blocks of `block` rows (memory N*M*hidden[0] otherwise)."""
    n, m = fa_NxD.shape[0], fb_MxD.shape[0]
    ua_NxH = fa_NxD @ self.w_first_a + self.b_first
    ub_MxH = fb_MxD @ self.w_first_b
    rest = self.rest

    def rows(ua_RxH):
      h = ua_RxH[:, None, :] + ub_MxH[None, :, :]
      for w, b in rest:
        h = nn.relu(h) @ w + b
      return h[..., 0]

    blk = max(1, min(self.block, n))
    pad = (-n) % blk
    ua = jnp.pad(ua_NxH, ((0, pad), (0, 0))).reshape(-1, blk, ua_NxH.shape[1])
    return jax.lax.map(rows, ua).reshape(-1, m)[:n]


class EmbeddingHead(nn.Module):
  """f -> dense -> L2-normalised embedding; distance, similarity and a BCE logit."""
  embed_dim: int = 128
  distance: str = "euclidean"
  dropout: float = 0.0

  def setup(self):
    self.proj = nn.Dense(self.embed_dim, name="proj")
    if self.distance == "mahalanobis":
      self.metric = self.param("metric_L", lambda k, s: jnp.eye(*s), (self.embed_dim, self.embed_dim))
    # logit = scale * similarity + bias, used only by the BCE loss
    self.logit_scale = self.param("logit_scale", nn.initializers.constant(10.0), ())
    self.logit_bias = self.param("logit_bias", nn.initializers.zeros, ())

  def embed(self, f_BxD: jax.Array, train: bool = False) -> jax.Array:
    return l2_normalize(self.proj(_dropout(self, f_BxD, self.dropout, train)))

  def distance_pairs(self, ea_BxE: jax.Array, eb_BxE: jax.Array) -> jax.Array:
    if self.distance == "cosine":
      return losses.cosine_distance(ea_BxE, eb_BxE)
    if self.distance == "euclidean":
      return losses.euclidean_distance(ea_BxE, eb_BxE)
    return losses.mahalanobis_distance(ea_BxE, eb_BxE, self.metric)

  def distance_matrix(self, ea_NxE: jax.Array, eb_MxE: jax.Array) -> jax.Array:
    if self.distance == "cosine":
      return losses.pairwise_cosine(ea_NxE, eb_MxE)
    if self.distance == "euclidean":
      return losses.pairwise_euclidean(ea_NxE, eb_MxE)
    return losses.pairwise_mahalanobis(ea_NxE, eb_MxE, self.metric)

  def logits(self, d_B: jax.Array) -> jax.Array:
    return self.logit_scale * (1.0 - d_B) + self.logit_bias

  def __call__(self, f_BxD: jax.Array, train: bool = False) -> jax.Array:
    return self.embed(f_BxD, train)


class SiameseNet(nn.Module):
  """Twin `Encoder` branches (one set of weights) and a concat or embedding head."""
  input_size: tuple[int, int] = (96, 336)
  stages: Sequence[Sequence[int]] = ((2, 3), (5, 8), (5,))
  lca_dim: int = 40
  head: str = "concat"
  hidden: Sequence[int] = (256, 64, 16)
  embed_dim: int = 128
  distance: str = "euclidean"
  dropout: float = 0.0
  input_norm: str = "none"
  activation: str = "elu"     # of the encoder's convs; must match an autoencoder it starts from
  branch_feature: str = "code"  # code: the LCA code (seed 000); high: the pre-LCA maps

  @property
  def feature_dim(self) -> int:
    if self.branch_feature == "high":
      h, w = (int(v) // 2 ** len(self.stages) for v in self.input_size)
      return int(self.stages[-1][-1]) * h * w
    return int(self.stages[-1][-1]) * int(self.lca_dim)

  def setup(self):
    factor = 2 ** len(self.stages)
    h, w = self.input_size
    if h % factor or w % factor:
      raise LcdError(f"model.input_size={h}x{w} must be divisible by {factor} ({len(self.stages)} pooling stages)")
    self.encoder = Encoder(self.stages, self.lca_dim, activation=self.activation)
    if self.head == "concat":
      self.head_module = ConcatHead(self.feature_dim, tuple(self.hidden), self.dropout, name="head")
    else:
      self.head_module = EmbeddingHead(self.embed_dim, self.distance, self.dropout, name="head")

  def branch(self, x_BxHxWx1: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(f_BxD L2-normalised code, pre-LCA maps flattened)."""
    if self.input_norm == "standardize":
      x_BxHxWx1 = standardize(x_BxHxWx1)
    code, inter = self.encoder(x_BxHxWx1)
    b = code.shape[0]
    high = inter["pre_lca"].reshape(b, -1)
    return l2_normalize(high if self.branch_feature == "high" else code.reshape(b, -1)), high

  def __call__(self, x_BxHxWx1: jax.Array, train: bool = False) -> jax.Array:
    """Training descriptor: f (concat) or e (embedding), with dropout when `train`."""
    f, _ = self.branch(x_BxHxWx1)
    return f if self.head == "concat" else self.head_module.embed(f, train)

  def describe(self, x_BxHxWx1: jax.Array) -> jax.Array:
    return self(x_BxHxWx1, train=False)

  def initialize(self, x_BxHxWx1: jax.Array) -> jax.Array:
    """Touches every parameter (branches and head), for `init`."""
    z = self(x_BxHxWx1)
    return self.pair_logits(z, z)

  def features(self, x_BxHxWx1: jax.Array) -> dict:
    f, high = self.branch(x_BxHxWx1)
    low = f if self.head == "concat" else self.head_module.embed(f)
    return {"low": low, "high": l2_normalize(high)}

  def pair_logits(self, za_BxD: jax.Array, zb_BxD: jax.Array, train: bool = False) -> jax.Array:
    """Logit of "same place" for aligned descriptor pairs (both heads)."""
    if self.head == "concat":
      return self.head_module(za_BxD, zb_BxD, train)
    return self.head_module.logits(self.head_module.distance_pairs(za_BxD, zb_BxD))

  def pair_distance(self, za_BxD: jax.Array, zb_BxD: jax.Array) -> jax.Array:
    require(self.head == "embedding", "a distance needs model.head=embedding (the concat head gives logits)")
    return self.head_module.distance_pairs(za_BxD, zb_BxD)

  def distance_matrix(self, za_NxD: jax.Array, zb_MxD: jax.Array) -> jax.Array:
    require(self.head == "embedding", "a distance needs model.head=embedding (the concat head gives logits)")
    return self.head_module.distance_matrix(za_NxD, zb_MxD)

  def compare(self, za_NxD: jax.Array, zb_MxD: jax.Array) -> jax.Array:
    """(N, M) similarity, higher = more similar: the head's logit (concat),
    the cosine (cosine distance) or minus the distance."""
    if self.head == "concat":
      return self.head_module.all_pairs(za_NxD, zb_MxD)
    d = self.head_module.distance_matrix(za_NxD, zb_MxD)
    return 1.0 - d if self.distance == "cosine" else -d


def _ints(v) -> tuple[int, ...]:
  return tuple(int(a) for a in v)


def build_siamese(model_config) -> SiameseNet:
  """A `SiameseNet` from a config's `model` block (see configs/siamese.py)."""
  head = str(model_config.head)
  require(head in HEADS, f"config.model.head={head!r}: use one of {', '.join(HEADS)}")
  distance = str(model_config.distance)
  require(distance in DISTANCES, f"config.model.distance={distance!r}: use one of {', '.join(DISTANCES)}")
  dropout = float(model_config.dropout)
  require(0.0 <= dropout < 1.0, f"config.model.dropout={dropout}: must be in [0, 1)")
  input_norm = str(model_config.get("input_norm", "none"))  # absent in workdirs of older versions
  require(input_norm in INPUT_NORMS, f"config.model.input_norm={input_norm!r}: use one of {', '.join(INPUT_NORMS)}")
  branch_feature = str(model_config.get("branch_feature", "code"))
  require(branch_feature in BRANCH_FEATURES,
          f"config.model.branch_feature={branch_feature!r}: use one of {', '.join(BRANCH_FEATURES)}")
  hidden = _ints(model_config.hidden)
  require(len(hidden) >= 1 and min(hidden) > 0,
          f"config.model.hidden={model_config.hidden}: give the positive widths of the hidden dense layers")
  return SiameseNet(input_size=_ints(model_config.input_size),
                    stages=tuple(_ints(s) for s in model_config.stages),
                    lca_dim=int(model_config.lca_dim), head=head, hidden=hidden,
                    embed_dim=int(model_config.embed_dim), distance=distance, dropout=dropout,
                    input_norm=input_norm, activation=str(model_config.get("activation", "elu")),
                    branch_feature=branch_feature)
