"""Metric-learning losses and distances for the Siamese model (seed 000), as pure jnp functions.

Distances (higher = farther; the model's similarity is their negative, or the cosine):
  `euclidean_distance`, `cosine_distance`, `mahalanobis_distance` (the learned
  one: a matrix L_RxD held in the model's parameters), each for aligned pairs
  (B, D) x (B, D) -> (B,) and, as `pairwise_*`, for all pairs (N, D) x (M, D) -> (N, M).
Losses (mean over the batch, scalar):
  `bce_with_logits(logits_B, labels_B)`,
  `contrastive_loss(d_B, same_B, margin)` (Hadsell et al. 2006),
  `triplet_loss(d_ap_B, d_an_B, margin)` for explicit triplets, and on a batch
  distance matrix D_BxB with positive / negative masks:
  `batch_all_triplet_loss`, `batch_hard_triplet_loss`, `semi_hard_triplet_loss`.
The masks say which pairs are known positives / known negatives (pairs that are
neither, e.g. too close in time to be a clean negative, are ignored).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

_EPS = 1e-12


# --------------------------------------------------------------------------- distances

def _safe_norm(x: jax.Array, axis: int = -1) -> jax.Array:
  # The gradient of sqrt at 0 is infinite; identical pairs (d = 0) are common (a
  # frame paired with its own augmentation), so keep it finite.
  sq = jnp.sum(x * x, axis=axis)
  return jnp.sqrt(jnp.maximum(sq, _EPS))


def euclidean_distance(a_BxD: jax.Array, b_BxD: jax.Array) -> jax.Array:
  return _safe_norm(a_BxD - b_BxD)


def cosine_distance(a_BxD: jax.Array, b_BxD: jax.Array) -> jax.Array:
  """1 - cos(a, b), in [0, 2]."""
  cos = jnp.sum(a_BxD * b_BxD, -1) / (_safe_norm(a_BxD) * _safe_norm(b_BxD))
  return 1.0 - cos


def mahalanobis_distance(a_BxD: jax.Array, b_BxD: jax.Array, L_RxD: jax.Array) -> jax.Array:
  """||L (a - b)||: a learned (pseudo-)metric, M = L^T L positive semi-definite by construction."""
  return _safe_norm((a_BxD - b_BxD) @ L_RxD.T)


def pairwise_euclidean(a_NxD: jax.Array, b_MxD: jax.Array) -> jax.Array:
  sq = (jnp.sum(a_NxD * a_NxD, -1)[:, None] + jnp.sum(b_MxD * b_MxD, -1)[None, :] - 2.0 * a_NxD @ b_MxD.T)
  return jnp.sqrt(jnp.maximum(sq, _EPS))


def pairwise_cosine(a_NxD: jax.Array, b_MxD: jax.Array) -> jax.Array:
  an = a_NxD / _safe_norm(a_NxD)[:, None]
  bn = b_MxD / _safe_norm(b_MxD)[:, None]
  return 1.0 - an @ bn.T


def pairwise_mahalanobis(a_NxD: jax.Array, b_MxD: jax.Array, L_RxD: jax.Array) -> jax.Array:
  return pairwise_euclidean(a_NxD @ L_RxD.T, b_MxD @ L_RxD.T)


# --------------------------------------------------------------------------- pair losses

def bce_with_logits(logits_B: jax.Array, labels_B: jax.Array) -> jax.Array:
  """Binary cross-entropy of sigmoid(logits) against 0/1 labels, computed stably from logits."""
  y = labels_B.astype(logits_B.dtype)
  x = logits_B
  return jnp.mean(jnp.maximum(x, 0.0) - x * y + jnp.log1p(jnp.exp(-jnp.abs(x))))


def contrastive_loss(d_B: jax.Array, same_B: jax.Array, margin: float) -> jax.Array:
  """mean( y/2 d^2 + (1-y)/2 max(0, margin - d)^2 ): pulls positives together,
  pushes negatives out to `margin` (Hadsell, Chopra, LeCun 2006)."""
  y = same_B.astype(d_B.dtype)
  return jnp.mean(0.5 * y * d_B ** 2 + 0.5 * (1.0 - y) * jnp.maximum(margin - d_B, 0.0) ** 2)


# --------------------------------------------------------------------------- triplet losses

def triplet_loss(d_ap_B: jax.Array, d_an_B: jax.Array, margin: float) -> jax.Array:
  """mean( max(0, d(a, p) - d(a, n) + margin) ) over explicit triplets."""
  return jnp.mean(jnp.maximum(d_ap_B - d_an_B + margin, 0.0))


def _masked_mean(x: jax.Array, mask: jax.Array) -> jax.Array:
  m = mask.astype(x.dtype)
  return jnp.sum(x * m) / jnp.maximum(jnp.sum(m), 1.0)


def batch_all_triplet_loss(D_BxB: jax.Array, pos_BxB: jax.Array, neg_BxB: jax.Array,
                           margin: float) -> tuple[jax.Array, jax.Array]:
  """Every valid (a, p, n) of the batch; the mean over the triplets that still
  violate the margin (Hermans et al. 2017's "batch all"), so that easy triplets
  do not dilute the gradient. Returns (loss, fraction of valid triplets active)."""
  valid_BxBxB = pos_BxB[:, :, None] & neg_BxB[:, None, :]
  l_BxBxB = jnp.maximum(D_BxB[:, :, None] - D_BxB[:, None, :] + margin, 0.0)
  active = valid_BxBxB & (l_BxBxB > 1e-9)
  n_valid = jnp.sum(valid_BxBxB)
  return _masked_mean(l_BxBxB, active), jnp.sum(active) / jnp.maximum(n_valid, 1)


def batch_hard_triplet_loss(D_BxB: jax.Array, pos_BxB: jax.Array, neg_BxB: jax.Array,
                            margin: float) -> tuple[jax.Array, jax.Array]:
  """Per anchor: its farthest positive and nearest negative ("batch hard").
  Anchors without a positive or a negative are skipped. Returns (loss, fraction active)."""
  hardest_pos_B = jnp.max(jnp.where(pos_BxB, D_BxB, -jnp.inf), axis=1)
  hardest_neg_B = jnp.min(jnp.where(neg_BxB, D_BxB, jnp.inf), axis=1)
  valid_B = pos_BxB.any(1) & neg_BxB.any(1)
  l_B = jnp.maximum(jnp.where(valid_B, hardest_pos_B - hardest_neg_B, 0.0) + margin, 0.0)
  return _masked_mean(l_B, valid_B), _masked_mean((l_B > 1e-9).astype(D_BxB.dtype), valid_B)


def semi_hard_triplet_loss(D_BxB: jax.Array, pos_BxB: jax.Array, neg_BxB: jax.Array,
                           margin: float) -> tuple[jax.Array, jax.Array]:
  """Per (a, p): the nearest negative farther than p (FaceNet's semi-hard); when
  there is none, the farthest negative (as TensorFlow Addons does). Mean over
  valid (a, p). Returns (loss, fraction active)."""
  d_ap_BxB = D_BxB                                            # [a, p]
  d_an_Bx1xB = D_BxB[:, None, :]                              # [a, ., n]
  outside_BxBxB = neg_BxB[:, None, :] & (d_an_Bx1xB > d_ap_BxB[:, :, None])
  semi_BxB = jnp.min(jnp.where(outside_BxBxB, d_an_Bx1xB, jnp.inf), axis=2)
  far_B = jnp.max(jnp.where(neg_BxB, D_BxB, -jnp.inf), axis=1)
  d_an_BxB = jnp.where(outside_BxBxB.any(2), semi_BxB, far_B[:, None])
  valid_BxB = pos_BxB & neg_BxB.any(1)[:, None]
  l_BxB = jnp.maximum(jnp.where(valid_BxB, d_ap_BxB - d_an_BxB, 0.0) + margin, 0.0)
  return _masked_mean(l_BxB, valid_BxB), _masked_mean((l_BxB > 1e-9).astype(D_BxB.dtype), valid_BxB)


MINING = {"batch_all": batch_all_triplet_loss, "batch_hard": batch_hard_triplet_loss,
          "semi_hard": semi_hard_triplet_loss}
LOSSES = ("bce", "contrastive", "triplet")


def masks_from_labels(labels_B: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Positive (same label, not the same slot) and negative (different label) masks."""
  same = labels_B[:, None] == labels_B[None, :]
  eye = jnp.eye(labels_B.shape[0], dtype=bool)
  return same & ~eye, ~same
