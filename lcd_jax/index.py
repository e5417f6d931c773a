"""Exact top-k inner-product search over a growing set of descriptors.

    index = make_index("exact", dim)        # or "faiss" (optional extra `faiss`)
    index.add(z_NxD)                         # any number of times; ids are 0, 1, 2, ... in add order
    scores_Mxk, ids_Mxk = index.search(q_MxD, k, max_id=None)

Descriptors are L2-normalised, so the inner product is the cosine similarity.
`max_id` (an int, or one per query) keeps only ids <= max_id: the online
detector's exclusion window. Missing results (fewer than k eligible ids) come
back as id -1 with score -inf.

`ExactIndex` keeps a host copy (numpy, capacity doubling) and a list of
fixed-shape device chunks. One jitted function scores a query block against a
chunk and merges its top-k into the running top-k, so memory is bounded by
(query block x chunk) for any database size, and it compiles once per
(k, query bucket, chunk shape), never per database size. Only the last chunk
changes on `add`; it is refreshed on the device by a small jitted
dynamic_update_slice of the rows that changed, so the detector's add-one /
search-one loop does not re-upload the database. When several devices exist,
every chunk is split by rows over a `Mesh` and each device returns its local
top-k, which are gathered and merged (`jax.shard_map`).

Storage (`dtype=`), with the score error for unit-norm queries and rows:
  float32  exact (up to float32 summation order, ~1e-7).
  float16  |error| <= 2**-11 * sum_i |q_i z_i| <= 4.9e-4 (half the memory).
  int8     per-row symmetric scale s = max|z| / 127, z ~ s * round(z / s);
           |error| <= s / 2 * ||q||_1 <= sqrt(D) / 254 (0.056 for D = 200); in
           practice the errors of the D terms mostly cancel: about
           s * ||q||_2 / sqrt(12) ~ 1e-3 (a quarter of the memory).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec as P

from lcd_jax.errors import LcdError, require

DTYPES = ("float32", "float16", "int8")
BACKENDS = ("exact", "faiss")
_MIN_CHUNK = 256          # smallest device chunk (the tail chunk grows by doubling up to `chunk`)
_CHUNK_BYTES = 16 << 20   # default chunk: about 16 MB of stored rows
_QUERY_BLOCK = 256        # queries scored together; scores need query_block x chunk x 4 bytes


def _next_pow2(n: int) -> int:
  return 1 << max(0, int(n) - 1).bit_length()


def default_chunk(dim: int, dtype: str = "float32") -> int:
  """Rows per device chunk: a power of two near 16 MB of stored rows (at least 256)."""
  itemsize = np.dtype(dtype).itemsize
  rows = _CHUNK_BYTES // max(1, dim * itemsize)
  return max(_MIN_CHUNK, 1 << (int(rows).bit_length() - 1))


def _check_dim(dim) -> int:
  require(isinstance(dim, (int, np.integer)) and int(dim) > 0, f"index dim={dim!r}: pass a positive integer")
  return int(dim)


def _as_rows(x, dim: int, what: str) -> np.ndarray:
  x = np.asarray(x)
  if x.ndim == 1 and x.shape[0] == dim:
    x = x[None]
  require(x.ndim == 2 and x.shape[1] == dim, f"{what}: expected shape (N, {dim}), got {x.shape}")
  require(np.issubdtype(x.dtype, np.number) and not np.iscomplexobj(x),
          f"{what}: expected real numbers, got dtype {x.dtype}")
  x = np.ascontiguousarray(x, np.float32)
  require(bool(np.isfinite(x).all()), f"{what}: contains NaN or inf; check the encoder output")
  return x


def _max_ids(max_id, m: int, n: int) -> np.ndarray:
  """max_id (None, int or (M,) ints) -> (M,) int64 bounded to n - 1."""
  if max_id is None:
    return np.full(m, n - 1, np.int64)
  a = np.asarray(max_id)
  require(a.ndim == 0 or a.shape == (m,), f"search max_id: pass one int or one per query ({m}), got shape {a.shape}")
  require(np.issubdtype(a.dtype, np.integer), f"search max_id: expected integers, got dtype {a.dtype}")
  return np.minimum(np.broadcast_to(a.astype(np.int64), (m,)), n - 1).copy()


def _check_k(k) -> int:
  require(isinstance(k, (int, np.integer)) and int(k) >= 1, f"search k={k!r}: pass a positive integer")
  return int(k)


def _empty_result(m: int, k: int):
  return np.full((m, k), -np.inf, np.float32), np.full((m, k), -1, np.int64)


# ----------------------------------------------------------------------------- quantisation

def quantize(z_NxD: np.ndarray, dtype: str):
  """float32 rows -> (stored rows, per-row scales or None) for the storage dtype."""
  if dtype == "float32":
    return z_NxD.astype(np.float32), None
  if dtype == "float16":
    return z_NxD.astype(np.float16), None
  amax = np.abs(z_NxD).max(axis=1) if len(z_NxD) else np.zeros(0, np.float32)
  scale = np.where(amax > 0, amax / 127.0, 1.0).astype(np.float32)
  q = np.clip(np.rint(z_NxD / scale[:, None]), -127, 127).astype(np.int8)
  return q, scale


def dequantize(stored: np.ndarray, scale: np.ndarray | None) -> np.ndarray:
  x = stored.astype(np.float32)
  return x if scale is None else x * scale[:, None]


# ----------------------------------------------------------------------------- jitted kernels

def _local_topk(q_MxD, rows_CxD, scale_C, row0, n_valid, max_id_M, k: int):
  """Top-k of one (local) chunk: scores and global ids, -inf where masked."""
  s_MxC = jnp.dot(q_MxD, rows_CxD.astype(jnp.float32).T, precision=jax.lax.Precision.HIGHEST)
  if scale_C is not None:
    s_MxC = s_MxC * scale_C[None, :]
  ids_C = row0 + jnp.arange(rows_CxD.shape[0], dtype=jnp.int32)
  ok = (ids_C[None, :] < n_valid) & (ids_C[None, :] <= max_id_M[:, None])
  s_MxC = jnp.where(ok, s_MxC, -jnp.inf)
  kk = min(k, rows_CxD.shape[0])
  top_s, top_j = jax.lax.top_k(s_MxC, kk)
  return top_s, ids_C[top_j]


def _merge(best_s, best_i, cand_s, cand_i, k: int):
  s = jnp.concatenate([best_s, cand_s], axis=1)
  i = jnp.concatenate([best_i, cand_i], axis=1)
  top_s, j = jax.lax.top_k(s, k)
  return top_s, jnp.take_along_axis(i, j, axis=1)


def _search_chunk(q_MxD, rows_CxD, scale_C, row0, n_valid, max_id_M, best_s, best_i, *, k: int):
  cand_s, cand_i = _local_topk(q_MxD, rows_CxD, scale_C, row0, n_valid, max_id_M, k)
  return _merge(best_s, best_i, cand_s, cand_i, k)


@functools.lru_cache(maxsize=None)
def _chunk_fn(k: int, mesh, quantized: bool):
  """The jitted chunk search; with a mesh, rows are split over its first axis."""
  if mesh is None:
    if quantized:
      return jax.jit(functools.partial(_search_chunk, k=k))
    return jax.jit(lambda q, rows, row0, n, mx, bs, bi: _search_chunk(q, rows, None, row0, n, mx, bs, bi, k=k))
  axis = mesh.axis_names[0]

  def local(q, rows, scale, row0, n, mx, bs, bi):
    # Global id of this shard's first row: chunk start + shard number * shard rows.
    r0 = row0 + jax.lax.axis_index(axis) * rows.shape[0]
    cs, ci = _local_topk(q, rows, scale, r0, n, mx, k)
    cs = jax.lax.all_gather(cs, axis, axis=1, tiled=True)   # (M, devices * k), same on every device
    ci = jax.lax.all_gather(ci, axis, axis=1, tiled=True)
    return _merge(bs, bi, cs, ci, k)

  rep, split = P(), P(axis)
  if quantized:
    fn = jax.shard_map(local, mesh=mesh, in_specs=(rep, split, split, rep, rep, rep, rep, rep),
                       out_specs=(rep, rep), check_vma=False)
    return jax.jit(fn)
  fn = jax.shard_map(lambda q, rows, row0, n, mx, bs, bi: local(q, rows, None, row0, n, mx, bs, bi), mesh=mesh,
                     in_specs=(rep, split, rep, rep, rep, rep, rep), out_specs=(rep, rep), check_vma=False)
  return jax.jit(fn)


@functools.partial(jax.jit, donate_argnums=0)
def _update_rows(chunk, block, start):
  return jax.lax.dynamic_update_slice(chunk, block, (start,) + (0,) * (chunk.ndim - 1))


def default_mesh():
  """A 1-D mesh over all devices when there are several, else None (plain single-device search)."""
  if jax.device_count() < 2:
    return None
  return jax.make_mesh((jax.device_count(),), ("data",), axis_types=(jax.sharding.AxisType.Auto,))


# ----------------------------------------------------------------------------- exact index

class ExactIndex:
  """Exact inner-product top-k in JAX (see the module docstring).

  dtype: float32 (default), float16 or int8 storage. chunk: rows per device
  chunk (default ~16 MB). mesh: "auto" (all devices when several), None
  (single device) or a `jax.sharding.Mesh` whose first axis splits the rows."""

  backend = "exact"

  def __init__(self, dim: int, *, dtype: str = "float32", chunk: int | None = None, mesh="auto"):
    self.dim = _check_dim(dim)
    require(dtype in DTYPES, f"index dtype={dtype!r}: use one of {', '.join(DTYPES)}")
    self.dtype = dtype
    self.mesh = default_mesh() if isinstance(mesh, str) and mesh == "auto" else mesh
    self._ndev = 1 if self.mesh is None else int(self.mesh.devices.size)
    chunk = default_chunk(self.dim, dtype) if chunk is None else int(chunk)
    require(chunk >= 1, f"index chunk={chunk}: pass a positive number of rows")
    self.chunk = self._round_rows(_next_pow2(chunk))
    self._min_chunk = self._round_rows(min(_MIN_CHUNK, self.chunk))
    self._n = 0
    self._rows = np.zeros((0, self.dim), dtype)   # host copy, capacity doubling
    self._scale = np.zeros(0, np.float32) if dtype == "int8" else None
    self._dev = []      # device chunks: [(rows, scale or None, capacity)]
    self._synced = 0    # rows of the host copy that the device chunks hold

  def _round_rows(self, rows: int) -> int:
    """Rows divisible by the device count, so every device gets the same share."""
    return -(-rows // self._ndev) * self._ndev

  def __len__(self) -> int:
    return self._n

  def __repr__(self) -> str:
    return f"ExactIndex(dim={self.dim}, n={self._n}, dtype={self.dtype}, chunk={self.chunk}, devices={self._ndev})"

  @property
  def nbytes(self) -> int:
    """Bytes of stored vectors (and int8 scales) on the host."""
    return self._n * self.dim * np.dtype(self.dtype).itemsize + (4 * self._n if self._scale is not None else 0)

  def add(self, z_NxD) -> None:
    """Appends rows (ids len(self), len(self) + 1, ...)."""
    z = _as_rows(z_NxD, self.dim, "index.add")
    if not len(z):
      return
    stored, scale = quantize(z, self.dtype)
    n1 = self._n + len(z)
    if n1 > len(self._rows):
      cap = max(n1, 2 * len(self._rows), self._min_chunk)
      rows = np.zeros((cap, self.dim), self.dtype)
      rows[:self._n] = self._rows[:self._n]
      self._rows = rows
      if self._scale is not None:
        sc = np.ones(cap, np.float32)
        sc[:self._n] = self._scale[:self._n]
        self._scale = sc
    self._rows[self._n:n1] = stored
    if self._scale is not None:
      self._scale[self._n:n1] = scale
    self._n = n1

  # -- device side

  def _put(self, host: np.ndarray):
    if self.mesh is None:
      return jax.device_put(host)
    return jax.device_put(host, NamedSharding(self.mesh, P(self.mesh.axis_names[0])))

  def _chunk_capacity(self, rows_in_chunk: int) -> int:
    return min(self.chunk, self._round_rows(max(self._min_chunk, _next_pow2(rows_in_chunk))))

  def _host_block(self, start: int, rows: int):
    """Host rows [start, start + rows), zero-padded past the end of the copy."""
    out = np.zeros((rows, self.dim), self.dtype)
    got = self._rows[start:start + rows]
    out[:len(got)] = got
    sc = None
    if self._scale is not None:
      sc = np.ones(rows, np.float32)
      s = self._scale[start:start + rows]
      sc[:len(s)] = s
    return out, sc

  def _sync(self) -> None:
    """Brings the device chunks up to the host copy (only rows added since the last search move)."""
    if self._synced == self._n:
      return
    c = self.chunk
    first = self._synced // c
    for j in range(first, -(-self._n // c)):
      base = j * c
      in_chunk = min(self._n, base + c) - base
      cap = self._chunk_capacity(in_chunk)
      if j < len(self._dev) and self._dev[j][2] == cap:
        # Same shape: overwrite the changed rows with a power-of-two block (few compiles), taken
        # from the host copy so that a block reaching back over unchanged rows rewrites them unchanged.
        lo = max(self._synced - base, 0)
        size = min(cap, max(8, _next_pow2(in_chunk - lo)))
        start = min(lo, cap - size)
        blk, sc = self._host_block(base + start, size)
        rows_d, scale_d, _ = self._dev[j]
        rows_d = _update_rows(rows_d, blk, start)
        if sc is not None:
          scale_d = _update_rows(scale_d, sc, start)
        self._dev[j] = (rows_d, scale_d, cap)
      else:
        blk, sc = self._host_block(base, cap)
        entry = (self._put(blk), None if sc is None else self._put(sc), cap)
        if j < len(self._dev):
          self._dev[j] = entry
        else:
          self._dev.append(entry)
    self._synced = self._n

  def search(self, q_MxD, k: int, max_id=None):
    """(scores (M, k) float32 descending, ids (M, k) int64); id -1 / score -inf where fewer than k qualify."""
    k = _check_k(k)
    q = _as_rows(q_MxD, self.dim, "index.search")
    m = len(q)
    if m == 0 or self._n == 0:
      return _empty_result(m, k)
    max_ids = _max_ids(max_id, m, self._n)
    self._sync()
    fn = _chunk_fn(k, self.mesh, self._scale is not None)
    out_s, out_i = [], []
    for q0 in range(0, m, _QUERY_BLOCK):
      qb, mb = q[q0:q0 + _QUERY_BLOCK], max_ids[q0:q0 + _QUERY_BLOCK]
      mq = len(qb)
      bucket = min(_QUERY_BLOCK, _next_pow2(mq))   # padded so that few query shapes compile
      if bucket != mq:
        qb = np.concatenate([qb, np.zeros((bucket - mq, self.dim), np.float32)])
        mb = np.concatenate([mb, np.full(bucket - mq, -1, np.int64)])
      qd, md = jnp.asarray(qb), jnp.asarray(mb.astype(np.int32))
      best_s = jnp.full((bucket, k), -jnp.inf, jnp.float32)
      best_i = jnp.full((bucket, k), -1, jnp.int32)
      n = jnp.int32(self._n)
      for j, (rows_d, scale_d, _) in enumerate(self._dev):
        if j * self.chunk > int(mb.max()):
          break  # every id in the rest is past every query's max_id
        row0 = jnp.int32(j * self.chunk)
        if scale_d is None:
          best_s, best_i = fn(qd, rows_d, row0, n, md, best_s, best_i)
        else:
          best_s, best_i = fn(qd, rows_d, scale_d, row0, n, md, best_s, best_i)
      s, i = jax.device_get((best_s, best_i))
      out_s.append(s[:mq])
      out_i.append(i[:mq])
    s, i = np.concatenate(out_s), np.concatenate(out_i).astype(np.int64)
    i[~np.isfinite(s)] = -1
    return s, i

  # -- persistence

  def state(self) -> dict:
    """The index as numpy arrays (stored rows in their dtype), for saving with np.savez."""
    d = {"kind": np.array("exact"), "dim": np.array(self.dim), "dtype": np.array(self.dtype),
         "chunk": np.array(self.chunk), "vectors": self._rows[:self._n].copy()}
    if self._scale is not None:
      d["scales"] = self._scale[:self._n].copy()
    return d

  @classmethod
  def from_state(cls, d: dict, *, mesh="auto") -> "ExactIndex":
    """Inverse of `state()` (stored rows are restored bit for bit)."""
    try:
      dim, dtype, chunk = int(d["dim"]), str(d["dtype"]), int(d["chunk"])
      vectors = np.asarray(d["vectors"])
    except (KeyError, TypeError, ValueError) as e:
      raise LcdError(f"index state: missing or bad field ({e}); pass a dict from ExactIndex.state()") from None
    require(dtype in DTYPES, f"index state: dtype {dtype!r} is not one of {', '.join(DTYPES)}")
    require(vectors.ndim == 2 and vectors.shape[1] == dim and vectors.dtype == np.dtype(dtype),
            f"index state: vectors {vectors.shape} {vectors.dtype} do not match dim={dim}, dtype={dtype}")
    idx = cls(dim, dtype=dtype, chunk=chunk, mesh=mesh)
    n = len(vectors)
    cap = max(n, idx._min_chunk)
    idx._rows = np.zeros((cap, dim), dtype)
    idx._rows[:n] = vectors
    if dtype == "int8":
      require("scales" in d and np.asarray(d["scales"]).shape == (n,),
              "index state: int8 vectors need their per-row scales (field 'scales')")
      idx._scale = np.ones(cap, np.float32)
      idx._scale[:n] = np.asarray(d["scales"], np.float32)
    idx._n = n
    return idx


# ----------------------------------------------------------------------------- FAISS backend

def _import_faiss():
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
    self._faiss = _import_faiss()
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


def make_index(backend: str, dim: int, **kwargs):
  """`ExactIndex` ("exact") or `FaissIndex` ("faiss") of dimension `dim`."""
  if backend == "exact":
    return ExactIndex(dim, **kwargs)
  if backend == "faiss":
    return FaissIndex(dim, **kwargs)
  raise LcdError(f"index backend {backend!r}: use one of {', '.join(BACKENDS)}")


def index_from_state(d: dict):
  """Rebuilds an index of either backend from its `state()`."""
  kind = str(d.get("kind", "exact"))
  if kind == "faiss":
    return FaissIndex.from_state(d)
  require(kind == "exact", f"index state: kind {kind!r} is not one of {', '.join(BACKENDS)}")
  return ExactIndex.from_state(d)
