"""Seed 000's Siamese network: twin branches with shared weights (the DeconvNet
autoencoder's `Encoder`, so that its trained weights can initialise them), and one of two heads.

Branch feature f = L2-normalised flattened LCA code of the encoder (C * K values;
`branch_feature="high"`: the pre-LCA maps instead). `input_norm="standardize"`
first gives each image zero mean and unit spread (kept around 0.5);
`input_norm="patch"` normalises every pixel by the mean and spread of its
`patch_window` x `patch_window` neighbourhood (SeqSLAM-style local contrast
normalisation, robust to a season's lighting); "patch_raw" feeds both the
patch-normalised and the plain image (2 input channels). Being part of the
module, the normalisation runs identically in training and in `describe` / `features`.
Heads (`model.head`):
- "concat" (seed 000): [f_a, f_b] -> 3 hidden dense layers -> 1 logit
  ("same place"; sigmoid + BCE). `compare(za, zb)` runs the head on every
  pair, in row blocks; the first dense layer is split into its f_a and f_b
  halves so each descriptor is multiplied once, not once per pair.
- "embedding": f -> dense projection -> L2-normalised embedding e, compared by
  `model.distance`: cosine, euclidean or the learned mahalanobis (a matrix L in
  the parameters). Similarity = -distance (cosine: the cosine itself). For BCE
  training a learned scale and bias turn the similarity into a logit.

- fusion (embedding head, `pixel_weight` w > 0): the descriptor is
  [sqrt(1 - w) e, sqrt(w) p], p = `pixel_descriptor` (high-passed pixels, no
  parameters), so its squared distance is the w-weighted mix of the two. The
  loss trains e alone unless `pixel_in_loss`. `hog_weight` v > 0 fuses HOG in
  too: [sqrt(1 - w - v) e, sqrt(w) p, sqrt(v) HOG]; `hog_coarse_weight` c > 0 adds HOG of
  16-pixel cells, sqrt(c) HOG16 (the net's weight is then 1 - w - v - c). `tta_shifts`: outside training, e
  is averaged over those horizontal shifts of the image (edges replicated).
- ensemble (embedding head, `members` M > 1): M (encoder, head) pairs, params
  "encoder", "head", "encoder1", "head1", ...; e = [e_1, ..., e_M] / sqrt(M); the
  triplet loss trains every member on its own distances (train/siamese.py).
- whitening (embedding head, `whiten="pairs"`): every part of the descriptor (e, and p and
  HOG when fused) goes through a linear map fitted after training on the training split's
  positive pairs (`whitening.py`), params "whiten_net", "whiten_pixel", "whiten_hog",
  "whiten_hog_coarse".

Params: {"encoder": <same tree as DeconvNetAE's encoder>, "head": {...}}.
`describe` returns f (concat head) or e (embedding head; fused / shift-averaged
as above); `features` returns {"low": describe, "high": L2-normalised pre-LCA maps}.
"""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from lcd_jax import losses
from lcd_jax.errors import LcdError, require
from lcd_jax.models.deconvnet import Encoder, l2_normalize
from lcd_jax.models.whitening import Whitening

HEADS = ("concat", "embedding")
DISTANCES = ("cosine", "euclidean", "mahalanobis")
INPUT_NORMS = ("none", "standardize", "patch", "patch_raw")
BRANCH_FEATURES = ("code", "high")
WHITENINGS = ("none", "pairs")
WHITENED_PARTS = ("net", "pixel", "hog", "hog_coarse")   # the descriptor's parts (`descriptor_parts`)
COARSE_HOG_CELL = 16   # hog_coarse_weight's HOG: cells twice HOG's, the layout at a scale a viewpoint shift moves less


def standardize(x_BxHxWx1: jax.Array, spread: float = 0.25) -> jax.Array:
  """Per image: zero mean, unit std, then scaled by `spread` around 0.5, so the
  values stay in the autoencoder's [0, 1]-ish input range (its encoder can still initialise ours).
  Removes a season's global brightness and contrast (snow, dusk)."""
  mean = jnp.mean(x_BxHxWx1, axis=(1, 2, 3), keepdims=True)
  std = jnp.std(x_BxHxWx1, axis=(1, 2, 3), keepdims=True)
  return (x_BxHxWx1 - mean) / (std + 1e-2) * spread + 0.5


def patch_normalize(x_BxHxWx1: jax.Array, window: int = 8, eps: float = 0.02,
                    spread: float = 0.25) -> jax.Array:
  """Local contrast normalisation (SeqSLAM's patch normalisation, with a sliding window):
  each pixel minus the mean of its `window` x `window` neighbourhood, divided by
  that neighbourhood's std + `eps`, then scaled by `spread` around 0.5. The
  neighbourhood is rows y - (window - 1) // 2 .. y + window // 2 (columns alike),
  clipped at the borders (mean and std over the pixels that exist). `eps` (in
  [0, 1] pixel units) keeps flat regions (tunnels, snow, sky) from turning noise into contrast."""
  require(window >= 1, f"patch window {window}: must be at least 1 pixel")
  x = x_BxHxWx1.astype(jnp.float32)
  mean = local_mean(x, window)
  var = jnp.maximum(local_mean(x * x, window) - mean * mean, 0.0)
  return (x - mean) / (jnp.sqrt(var) + eps) * spread + 0.5


def local_mean(x_BxHxWxC: jax.Array, window: int) -> jax.Array:
  """Mean over each pixel's `window` x `window` neighbourhood (rows y - (window - 1) // 2 ..
  y + window // 2, columns alike), of the pixels that exist (clipped at the borders)."""
  lo, hi = (window - 1) // 2, window // 2
  pad = ((0, 0), (lo, hi), (lo, hi), (0, 0))
  box = jax.lax.reduce_window(x_BxHxWxC, 0.0, jax.lax.add, (1, window, window, 1), (1, 1, 1, 1), pad)
  # Pixels per neighbourhood, from the shape alone (a box sum of ones would be constant-folded by
  # XLA, which takes seconds and logs an alarm at every compile).
  h, w = x_BxHxWxC.shape[1:3]
  rows, cols = (np.minimum(np.arange(n) + hi, n - 1) - np.maximum(np.arange(n) - lo, 0) + 1 for n in (h, w))
  count = np.outer(rows, cols).astype(np.float32)[None, :, :, None]
  return box / count


def pixel_descriptor(x_BxHxWx1: jax.Array, window: int = 4) -> jax.Array:
  """A training-free descriptor: the high-passed image (each pixel minus its
  `window` x `window` local mean, as `local_mean`), flattened, zero-mean, L2-normalised.
  Local mean removal discards a season's slowly varying shading and keeps edges."""
  x = x_BxHxWx1.astype(jnp.float32)
  hp = (x - local_mean(x, window)).reshape(x.shape[0], -1)
  return l2_normalize(hp - hp.mean(axis=1, keepdims=True))


def hog_descriptor(x_BxHxWx1: jax.Array, orientations: int = 9, cell: int = 8, block: int = 2,
                   eps: float = 1e-5) -> jax.Array:
  """HOG as `lcd_jax.eval.baselines.hog` (central differences, unsigned orientation
  hard-binned, mean magnitude per cell, block x block cell blocks L2-Hys), in JAX,
  of images in [0, 1] (scaled to 0..255 as that baseline's uint8 input), L2-normalised."""
  x = x_BxHxWx1[..., 0].astype(jnp.float32) * 255.0
  n, h, w = x.shape
  ch, cw = h // cell, w // cell
  g_row = jnp.zeros_like(x).at[:, 1:-1, :].set(x[:, 2:, :] - x[:, :-2, :])
  g_col = jnp.zeros_like(x).at[:, :, 1:-1].set(x[:, :, 2:] - x[:, :, :-2])
  mag = jnp.hypot(g_col, g_row)[:, :ch * cell, :cw * cell]
  ang = jnp.mod(jnp.rad2deg(jnp.arctan2(g_row, g_col)), 180.0)[:, :ch * cell, :cw * cell]
  bins = jnp.minimum((ang * (orientations / 180.0)).astype(jnp.int32), orientations - 1)
  votes = jax.nn.one_hot(bins, orientations, dtype=jnp.float32) * mag[..., None]
  hist = votes.reshape(n, ch, cell, cw, cell, orientations).sum(axis=(2, 4)) / (cell * cell)
  br, bc = ch - block + 1, cw - block + 1
  blocks = jnp.stack([hist[:, r:r + br, c:c + bc] for r in range(block) for c in range(block)], axis=3)
  blocks = blocks.reshape(n, br, bc, -1)
  out = blocks / jnp.sqrt(jnp.sum(blocks ** 2, axis=-1, keepdims=True) + eps ** 2)
  out = jnp.minimum(out, 0.2)
  out = out / jnp.sqrt(jnp.sum(out ** 2, axis=-1, keepdims=True) + eps ** 2)
  return l2_normalize(out.reshape(n, -1))


def hshift(x_BxHxWxC: jax.Array, dx: int) -> jax.Array:
  """The images moved `dx` pixels left (dx < 0: right), edges replicated: out[..., j, :] = x[..., j + dx, :]."""
  if dx == 0:
    return x_BxHxWxC
  p, w = abs(int(dx)), x_BxHxWxC.shape[2]
  padded = jnp.pad(x_BxHxWxC, ((0, 0), (0, 0), (p, p), (0, 0)), mode="edge")
  return padded[:, :, p + dx:p + dx + w]


def join_members(es: list) -> jax.Array:
  """Ensemble members' unit embeddings -> one unit vector [e_1, ..., e_M] / sqrt(M)
  (its squared distances: the mean of the members')."""
  return es[0] if len(es) == 1 else jnp.concatenate(es, axis=-1) / jnp.sqrt(float(len(es)))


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
  patch_window: int = 8       # input_norm=patch / patch_raw: neighbourhood side in pixels
  patch_eps: float = 0.02     # input_norm=patch / patch_raw: added to the local std
  pixel_weight: float = 0.0   # > 0 (embedding head): descriptor = [sqrt(1 - w) e, sqrt(w) pixel_descriptor]
  pixel_window: int = 4       # pixel_weight > 0: the high-pass window of `pixel_descriptor`
  hog_weight: float = 0.0     # > 0 (embedding head): HOG (`hog_descriptor`) fused in too, with this weight
  hog_coarse_weight: float = 0.0  # > 0 (embedding head): HOG of 16-pixel cells fused in too, with this weight
  pixel_in_loss: bool = False  # pixel_weight > 0: train on the fused distance too (else: e alone)
  tta_shifts: Sequence[int] = ()  # embedding head, not training: e averaged over these horizontal shifts
  members: int = 1            # embedding head: > 1 trains an ensemble of (encoder, head) pairs, e joined
  whiten: str = "none"        # embedding head: "pairs" = each descriptor part whitened by a map fitted after
                              # training on the training pairs (`whitening.py`); "none"
  whiten_dims: Sequence[tuple[str, int]] = ()   # whiten = "pairs": (part, most dimensions kept; 0: all) pairs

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
    # members > 1 (embedding head): more (encoder, head) pairs of their own initialisation: an ensemble
    self.extra_encoders = [Encoder(self.stages, self.lca_dim, activation=self.activation, name=f"encoder{m}")
                           for m in range(1, int(self.members))]
    self.extra_heads = [EmbeddingHead(self.embed_dim, self.distance, self.dropout, name=f"head{m}")
                        for m in range(1, int(self.members))]
    if self.whiten == "pairs":   # params "whiten_<part>" for the parts in use
      dims = dict(self.whiten_dims)
      self.whiten_net = Whitening(dims.get("net", 0))
      self.whiten_pixel = Whitening(dims.get("pixel", 0))
      self.whiten_hog = Whitening(dims.get("hog", 0))
      self.whiten_hog_coarse = Whitening(dims.get("hog_coarse", 0))

  def branch(self, x_BxHxWx1: jax.Array, member: int = 0) -> tuple[jax.Array, jax.Array]:
    """(f_BxD L2-normalised code, pre-LCA maps flattened) of ensemble member `member`."""
    if self.input_norm == "standardize":
      x_BxHxWx1 = standardize(x_BxHxWx1)
    elif self.input_norm in ("patch", "patch_raw"):
      pn = patch_normalize(x_BxHxWx1, self.patch_window, self.patch_eps)
      x_BxHxWx1 = pn if self.input_norm == "patch" else jnp.concatenate([pn, x_BxHxWx1], axis=-1)
    code, inter = (self.encoder if member == 0 else self.extra_encoders[member - 1])(x_BxHxWx1)
    b = code.shape[0]
    high = inter["pre_lca"].reshape(b, -1)
    return l2_normalize(high if self.branch_feature == "high" else code.reshape(b, -1)), high

  def descriptor_parts(self, e_BxE: jax.Array, x_BxHxWx1: jax.Array) -> dict:
    """The descriptor's parts before whitening: {"net": e, "pixel": p (pixel_weight > 0),
    "hog": h (hog_weight > 0), "hog_coarse": HOG of 16-pixel cells (hog_coarse_weight > 0)},
    each L2-normalised."""
    parts = {"net": e_BxE}
    if float(self.pixel_weight) > 0:
      parts["pixel"] = pixel_descriptor(x_BxHxWx1, self.pixel_window)
    if float(self.hog_weight) > 0:
      parts["hog"] = hog_descriptor(x_BxHxWx1)
    if float(self.hog_coarse_weight) > 0:
      parts["hog_coarse"] = hog_descriptor(x_BxHxWx1, cell=COARSE_HOG_CELL)
    return parts

  def eval_parts(self, x_BxHxWx1: jax.Array) -> dict:
    """`descriptor_parts` of images as `describe` sees them (test-time shifts included): what the
    whitening maps are fitted on."""
    return self.descriptor_parts(self.embed_eval(x_BxHxWx1), x_BxHxWx1)

  def fuse(self, e_BxE: jax.Array, x_BxHxWx1: jax.Array) -> jax.Array:
    """pixel_weight w > 0 (and / or hog_weight v, hog_coarse_weight c > 0): [sqrt(1 - w - v - c) e,
    sqrt(w) p, sqrt(v) h, sqrt(c) h16] (unit norm), so that the squared euclidean distance (and the
    cosine) is that mix of the parts'. whiten = "pairs": each part whitened first."""
    weights = {"pixel": float(self.pixel_weight), "hog": float(self.hog_weight),
               "hog_coarse": float(self.hog_coarse_weight)}
    weights["net"] = 1.0 - sum(weights.values())
    parts = self.descriptor_parts(e_BxE, x_BxHxWx1)
    if self.whiten == "pairs":
      parts = {k: getattr(self, f"whiten_{k}")(p) for k, p in parts.items()}
    if len(parts) == 1:
      return parts["net"]
    return jnp.concatenate([jnp.sqrt(weights[k]) * p for k, p in parts.items()], axis=-1)

  def member_embeddings(self, x_BxHxWx1: jax.Array, train: bool = False) -> list:
    """[e_m (B, E)] of every ensemble member (one for members=1)."""
    heads = [self.head_module] + list(self.extra_heads)
    return [heads[m].embed(self.branch(x_BxHxWx1, m)[0], train) for m in range(int(self.members))]

  def embed_eval(self, x_BxHxWx1: jax.Array) -> jax.Array:
    """e, or with `tta_shifts` the L2-normalised mean of e over those horizontal shifts (per member)."""
    shifts = tuple(int(v) for v in self.tta_shifts) or (0,)
    if shifts == (0,):
      return join_members(self.member_embeddings(x_BxHxWx1))
    per_shift = [self.member_embeddings(hshift(x_BxHxWx1, dx)) for dx in shifts]
    return join_members([l2_normalize(sum(es[m] for es in per_shift)) for m in range(int(self.members))])

  def __call__(self, x_BxHxWx1: jax.Array, train: bool = False) -> jax.Array:
    """The descriptor: f (concat head) or, embedding head, e fused with the pixel
    descriptor when pixel_weight > 0. `train`: with dropout, no test-time shifts,
    and fused only with pixel_in_loss (else e alone is trained)."""
    if self.head == "concat":
      return self.branch(x_BxHxWx1)[0]
    if train:
      e = join_members(self.member_embeddings(x_BxHxWx1, True))
      return self.fuse(e, x_BxHxWx1) if self.pixel_in_loss else e
    return self.fuse(self.embed_eval(x_BxHxWx1), x_BxHxWx1)

  def describe(self, x_BxHxWx1: jax.Array) -> jax.Array:
    return self(x_BxHxWx1, train=False)

  def initialize(self, x_BxHxWx1: jax.Array) -> jax.Array:
    """Touches every parameter (branches and head), for `init`."""
    z = self(x_BxHxWx1)
    return self.pair_logits(z, z)

  def features(self, x_BxHxWx1: jax.Array) -> dict:
    f, high = self.branch(x_BxHxWx1)
    return {"low": f if self.head == "concat" else self(x_BxHxWx1), "high": l2_normalize(high)}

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


MAX_WHITEN_DIM = 4096   # a whitening map is D x D (4,096: 64 MB, fitted in ~20 s here)


def _check_whiten_dims(model_config, pixel_weight: float, hog_weight: float, hog_coarse_weight: float,
                       members: int) -> None:
  h, w = (int(v) for v in model_config.input_size)
  dims = {"embedding": int(model_config.embed_dim) * members}
  if pixel_weight > 0:
    dims["pixel"] = h * w
  image = jax.ShapeDtypeStruct((1, h, w, 1), jnp.float32)
  if hog_weight > 0:
    dims["HOG"] = jax.eval_shape(hog_descriptor, image).shape[-1]
  if hog_coarse_weight > 0:
    dims["coarse HOG"] = jax.eval_shape(lambda x: hog_descriptor(x, cell=COARSE_HOG_CELL), image).shape[-1]
  for part, d in dims.items():
    require(d <= MAX_WHITEN_DIM,
            f"config.model.whiten=pairs: the {part} part has {d:,} dimensions at {h}x{w}, and its whitening "
            f"map would be {d:,} x {d:,}; keep every part <= {MAX_WHITEN_DIM:,} (a smaller model.input_size, "
            f"the {part} part off, or model.whiten=none)")


def build_siamese(model_config) -> SiameseNet:
  """A `SiameseNet` from a config's `model` block (see configs/siamese.py)."""
  head = str(model_config.head)
  require(head in HEADS, f"config.model.head={head!r}: use one of {', '.join(HEADS)}")
  distance = str(model_config.distance)
  require(distance in DISTANCES, f"config.model.distance={distance!r}: use one of {', '.join(DISTANCES)}")
  dropout = float(model_config.dropout)
  require(0.0 <= dropout < 1.0, f"config.model.dropout={dropout}: must be in [0, 1)")
  input_norm = str(model_config.input_norm)
  require(input_norm in INPUT_NORMS, f"config.model.input_norm={input_norm!r}: use one of {', '.join(INPUT_NORMS)}")
  branch_feature = str(model_config.branch_feature)
  require(branch_feature in BRANCH_FEATURES,
          f"config.model.branch_feature={branch_feature!r}: use one of {', '.join(BRANCH_FEATURES)}")
  patch_window = int(model_config.patch_window)
  patch_eps = float(model_config.patch_eps)
  require(patch_window >= 1 and patch_eps > 0,
          f"config.model.patch_window={patch_window}, patch_eps={patch_eps}: need a window of >= 1 pixel "
          "and a positive eps")
  pixel_weight = float(model_config.pixel_weight)
  pixel_window = int(model_config.pixel_window)
  require(0.0 <= pixel_weight < 1.0 and pixel_window >= 1,
          f"config.model.pixel_weight={pixel_weight}, pixel_window={pixel_window}: need a weight in [0, 1) "
          "and a window of >= 1 pixel")
  hog_weight = float(model_config.hog_weight)
  hog_coarse_weight = float(model_config.hog_coarse_weight)
  hand_made = pixel_weight + hog_weight + hog_coarse_weight
  weights = f"config.model.pixel_weight={pixel_weight}, hog_weight={hog_weight}, hog_coarse_weight={hog_coarse_weight}"
  require(min(hog_weight, hog_coarse_weight) >= 0.0 and hand_made < 1.0,
          f"{weights}: weights >= 0 summing to under 1 (the rest is the embedding's)")
  require(hand_made == 0.0 or (head == "embedding" and distance != "mahalanobis"),
          f"{weights} fuse the embedding with hand-made descriptors: that needs model.head=embedding "
          "with distance euclidean or cosine")
  tta_shifts = _ints(model_config.tta_shifts)
  w = int(model_config.input_size[1])
  require(all(abs(v) < w for v in tta_shifts), f"config.model.tta_shifts={tta_shifts}: shifts must be under the "
                                               f"image width ({w} pixels)")
  members = int(model_config.members)
  require(members >= 1 and (members == 1 or (head == "embedding" and distance != "mahalanobis")),
          f"config.model.members={members}: an ensemble (> 1) needs model.head=embedding with distance "
          "euclidean or cosine")
  whiten = str(model_config.whiten)
  require(whiten in WHITENINGS and (whiten == "none" or (head == "embedding" and distance != "mahalanobis")),
          f"config.model.whiten={whiten!r}: use one of {', '.join(WHITENINGS)}; \"pairs\" needs "
          "model.head=embedding with distance euclidean or cosine")
  if hog_coarse_weight > 0:
    h, w = (int(v) for v in model_config.input_size)
    side = 2 * COARSE_HOG_CELL   # HOG's 2 x 2 cell blocks
    require(min(h, w) >= side, f"config.model.hog_coarse_weight={hog_coarse_weight}: its HOG of {COARSE_HOG_CELL}-pixel "
                               f"cells needs model.input_size of at least {side} x {side}, got {h} x {w}; "
                               "enlarge the input or set hog_coarse_weight=0")
  whiten_dims = tuple((str(k), int(v)) for k, v in dict(model_config.whiten_dims).items())
  require(all(k in WHITENED_PARTS and v >= 0 for k, v in whiten_dims),
          f"config.model.whiten_dims={dict(whiten_dims)}: give dimensions >= 0 (0: all) for the parts "
          f"{', '.join(WHITENED_PARTS)}")
  require(not (bool(model_config.pixel_in_loss) and any(v for _, v in whiten_dims)),
          f"config.model.pixel_in_loss trains on the fused descriptor, which unfitted whitening maps that keep "
          f"whiten_dims={dict(whiten_dims)} would crop; set the whiten_dims to 0 or pixel_in_loss=False")
  if whiten == "pairs":
    _check_whiten_dims(model_config, pixel_weight, hog_weight, hog_coarse_weight, members)
  hidden = _ints(model_config.hidden)
  require(len(hidden) >= 1 and min(hidden) > 0,
          f"config.model.hidden={model_config.hidden}: give the positive widths of the hidden dense layers")
  return SiameseNet(input_size=_ints(model_config.input_size),
                    stages=tuple(_ints(s) for s in model_config.stages),
                    lca_dim=int(model_config.lca_dim), head=head, hidden=hidden,
                    embed_dim=int(model_config.embed_dim), distance=distance, dropout=dropout,
                    input_norm=input_norm, activation=str(model_config.activation),
                    branch_feature=branch_feature, patch_window=patch_window, patch_eps=patch_eps,
                    pixel_weight=pixel_weight, pixel_window=pixel_window, hog_weight=hog_weight,
                    hog_coarse_weight=hog_coarse_weight,
                    pixel_in_loss=bool(model_config.pixel_in_loss), tta_shifts=tta_shifts,
                    members=members, whiten=whiten, whiten_dims=whiten_dims)
