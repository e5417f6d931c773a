"""Learned whitening from matched pairs ("Lw", Radenovic et al., TPAMI 2018): a linear map fitted
after training that shrinks the directions in which two views of the same place differ.

Given descriptors x of the training images and their positive pairs (u, v), with
C_w = mean over pairs of (x_u - x_v)(x_u - x_v)^T (the within-place covariance, with
eigenvalues lambda and eigenvectors U),

    P = U diag(lambda + s * mean(lambda)) ^ -1/2,      x -> l2_normalize((x - mu) P),

mu the mean descriptor and s the shrinkage (`shrink`; it keeps P well conditioned when
there are fewer pairs than dimensions). A season change that moves every frame along the
same directions (brightness, snow on the ground) is scaled down; directions that tell places
apart are not. With `dim`, P is followed by the `dim` principal directions of the whitened
training descriptors (Lw's reduction step): the directions in which places spread most once
the within-place ones are scaled down. The map is a `Whitening` module's parameters: the
identity (or its first `dim` columns) until `fit` sets them, and the optimiser leaves them
alone (`train.state.make_optimizer`: parameters under a top-level key starting with
`whiten_` are fitted, not trained).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse

from lcd_jax.errors import require

PREFIX = "whiten_"   # top-level parameter keys of fitted (untrained) whitening maps


class Whitening(nn.Module):
  """x (B, D) -> l2_normalize((x - mean) @ proj), proj (D, min(dim, D) or D); mean 0 and proj =
  the identity's first columns until fitted."""
  dim: int = 0   # most output dimensions; 0: all D

  @nn.compact
  def __call__(self, x_BxD: jax.Array) -> jax.Array:
    d = x_BxD.shape[-1]
    out = min(int(self.dim), d) or d
    mean = self.param("mean", nn.initializers.zeros_init(), (d,), jnp.float32)
    proj = self.param("proj", lambda _, shape, dtype: jnp.eye(*shape, dtype=dtype), (d, out), jnp.float32)
    z = (x_BxD - mean) @ proj
    return z / jnp.sqrt(jnp.sum(z * z, axis=-1, keepdims=True) + 1e-12)


def fit(x_NxD: np.ndarray, pairs_Px2: np.ndarray, shrink: float = 1.0, dim: int = 0) -> dict:
  """{"mean": (D,), "proj": (D, min(dim, D) or D)} float32 from descriptors and their positive pairs
  (see above)."""
  x = np.asarray(x_NxD, np.float64)
  pairs = np.asarray(pairs_Px2, np.int64).reshape(-1, 2)
  require(x.ndim == 2 and len(x) >= 2, f"whitening: expected (N >= 2, D) descriptors, got shape {x.shape}")
  require(len(pairs) > 0, "whitening: no positive pairs to fit on; train on data with loop closures")
  require(shrink > 0, f"whitening shrink={shrink}: must be > 0 (it keeps the map well conditioned)")
  c_w = within_pair_covariance(x, pairs)
  lam, u = np.linalg.eigh(c_w)
  lam = np.maximum(lam, 0.0)
  lam = lam + float(shrink) * max(float(lam.mean()), 1e-12)
  mean, proj = x.mean(0), u / np.sqrt(lam)
  keep = min(int(dim), x.shape[1])
  if keep > 0:
    z = (x - mean) @ proj
    _, directions = np.linalg.eigh(z.T @ z / len(z))   # ascending
    proj = proj @ directions[:, ::-1][:, :keep]
  return {"mean": mean.astype(np.float32), "proj": proj.astype(np.float32)}


def within_pair_covariance(x_NxD: np.ndarray, pairs_Px2: np.ndarray) -> np.ndarray:
  """mean over pairs of (x_u - x_v)(x_u - x_v)^T, as X^T L X / P with L the pair graph's Laplacian:
  N x D x D work instead of P x D x D (the demo's 31,400 pairs of 4,800 HOG descriptors: 6.5x less)."""
  n = len(x_NxD)
  u, v = pairs_Px2[:, 0], pairs_Px2[:, 1]
  adjacency = scipy.sparse.coo_matrix((np.ones(len(u)), (u, v)), shape=(n, n)).tocsr()
  degree = np.bincount(u, minlength=n) + np.bincount(v, minlength=n)
  laplacian = scipy.sparse.diags(degree.astype(np.float64)) - adjacency - adjacency.T
  return x_NxD.T @ (laplacian @ x_NxD) / len(pairs_Px2)


def is_fitted_param(path) -> bool:
  """Whether a parameter (its tree path) belongs to a whitening map."""
  return bool(path) and str(getattr(path[0], "key", path[0])).startswith(PREFIX)
