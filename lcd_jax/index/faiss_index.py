"""`FaissIndex`: the same interface over FAISS's flat inner-product index (optional extra `faiss`)."""

from __future__ import annotations


import numpy as np

from lcd_jax.errors import LcdError, require
from lcd_jax.index.common import _as_rows, _check_dim, _check_k, _empty_result, _max_ids

def import_faiss():
  try:
    import faiss
  except ImportError:
    raise LcdError("the faiss index backend needs faiss-cpu: pip install 'lcd_jax[faiss]' "
                   "(or use the exact backend)") from None
  return faiss


class FaissIndex:
  """The same interface over FAISS `IndexFlatIP` (exact, float32, CPU)."""

  backend = "faiss"

  def __init__(self, dim: int, *, dtype: str = "float32"):
    self.dim = _check_dim(dim)
    require(dtype == "float32", f"faiss index dtype={dtype!r}: the flat FAISS backend stores float32 only")
    self.dtype = dtype
    self._faiss = import_faiss()
    self._index = self._faiss.IndexFlatIP(self.dim)

  def __len__(self) -> int:
    return int(self._index.ntotal)

  def __repr__(self) -> str:
    return f"FaissIndex(dim={self.dim}, n={len(self)})"

  @property
  def nbytes(self) -> int:
    return len(self) * self.dim * 4

  def add(self, z_NxD) -> None:
    z = _as_rows(z_NxD, self.dim, "index.add")
    if len(z):
      self._index.add(z)

  def search(self, q_MxD, k: int, max_id=None):
    k = _check_k(k)
    q = _as_rows(q_MxD, self.dim, "index.search")
    m, n = len(q), len(self)
    if m == 0 or n == 0:
      return _empty_result(m, k)
    max_ids = _max_ids(max_id, m, n)
    scores, ids = _empty_result(m, k)
    # One FAISS call per distinct bound (the online detector sends one query, one bound).
    for bound in np.unique(max_ids):
      rows = np.nonzero(max_ids == bound)[0]
      if bound < 0:
        continue
      params = None
      if bound < n - 1:
        params = self._faiss.SearchParameters(sel=self._faiss.IDSelectorRange(0, int(bound) + 1))
      s, i = self._index.search(q[rows], k, params=params)
      scores[rows], ids[rows] = s, i
    ids[(ids < 0) | ~np.isfinite(scores)] = -1
    scores[ids < 0] = -np.inf
    return scores.astype(np.float32), ids.astype(np.int64)

  def state(self) -> dict:
    vectors = self._index.reconstruct_n(0, len(self)) if len(self) else np.zeros((0, self.dim), np.float32)
    return {"kind": np.array("faiss"), "dim": np.array(self.dim), "dtype": np.array("float32"),
            "vectors": np.asarray(vectors, np.float32)}

  @classmethod
  def from_state(cls, d: dict) -> "FaissIndex":
    try:
      dim, vectors = int(d["dim"]), np.asarray(d["vectors"], np.float32)
    except (KeyError, TypeError, ValueError) as e:
      raise LcdError(f"index state: missing or bad field ({e}); pass a dict from FaissIndex.state()") from None
    require(vectors.ndim == 2 and vectors.shape[1] == dim,
            f"index state: vectors {vectors.shape} do not match dim={dim}")
    idx = cls(dim)
    idx.add(vectors)
    return idx


# ----------------------------------------------------------------------------- approximate: sign codes + re-ranking
