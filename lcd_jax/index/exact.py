"""`ExactIndex`: exact inner-product top-k in JAX over fixed-shape device chunks (float32 / float16 / int8 rows)."""

from __future__ import annotations

import functools
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec as P

from lcd_jax.errors import LcdError, require
from lcd_jax.index.common import DTYPES, _MIN_CHUNK, _QUERY_BLOCK, _as_rows, _check_dim, _check_k, _empty_result, _finish_search, _max_ids, _next_pow2, _sync_chunks, default_chunk, default_mesh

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
  # One top_k: a two-step (group maxima) top-k measured no faster here (the matrix product dominates).
  kk = min(k, rows_CxD.shape[0])
  top_s, top_j = jax.lax.top_k(s_MxC, kk)
  return top_s, ids_C[top_j]


def _merge(best_s, best_i, cand_s, cand_i, k: int):
  """The running top-k (best_s, best_i) merged with a chunk's candidates; for the first chunk
  (best_s None: no empty top-k to upload) the candidates themselves, padded to k columns."""
  if best_s is None:
    pad = ((0, 0), (0, k - cand_s.shape[1]))
    if not pad[1][1]:
      return cand_s, cand_i
    return jnp.pad(cand_s, pad, constant_values=-jnp.inf), jnp.pad(cand_i, pad, constant_values=-1)
  s = jnp.concatenate([best_s, cand_s], axis=1)
  i = jnp.concatenate([best_i, cand_i], axis=1)
  top_s, j = jax.lax.top_k(s, k)
  return top_s, jnp.take_along_axis(i, j, axis=1)


def _chunk_meta(row0: int, n_valid: int, max_ids_M: np.ndarray) -> np.ndarray:
  """The small inputs of one chunk call as one int32 vector [row0, n_valid, max_id_0, ...]: each
  host argument of a jitted call costs ~10-15 us to pass (a third of that for three)."""
  meta = np.empty(len(max_ids_M) + 2, np.int32)
  meta[0], meta[1], meta[2:] = row0, n_valid, max_ids_M
  return meta


def _unpack(meta):
  return meta[0], meta[1], meta[2:]


def _search_chunk(q_MxD, rows_CxD, scale_C, meta, best_s, best_i, *, k: int):
  cand_s, cand_i = _local_topk(q_MxD, rows_CxD, scale_C, *_unpack(meta), k)
  return _merge(best_s, best_i, cand_s, cand_i, k)


@functools.lru_cache(maxsize=None)
def _chunk_fn(k: int, mesh, quantized: bool):
  """The jitted chunk search; with a mesh, rows are split over its first axis."""
  if mesh is None:
    if quantized:
      return jax.jit(functools.partial(_search_chunk, k=k))
    return jax.jit(lambda q, rows, meta, bs, bi: _search_chunk(q, rows, None, meta, bs, bi, k=k))
  axis = mesh.axis_names[0]

  def local(q, rows, scale, meta, bs, bi):
    # Global id of this shard's first row: chunk start + shard number * shard rows.
    row0, n, mx = _unpack(meta)
    r0 = row0 + jax.lax.axis_index(axis) * rows.shape[0]
    cs, ci = _local_topk(q, rows, scale, r0, n, mx, k)
    cs = jax.lax.all_gather(cs, axis, axis=1, tiled=True)   # (M, devices * k), same on every device
    ci = jax.lax.all_gather(ci, axis, axis=1, tiled=True)
    return _merge(bs, bi, cs, ci, k)

  rep, split = P(), P(axis)
  if quantized:
    fn = jax.shard_map(local, mesh=mesh, in_specs=(rep, split, split, rep, rep, rep),
                       out_specs=(rep, rep), check_vma=False)
    return jax.jit(fn)
  fn = jax.shard_map(lambda q, rows, meta, bs, bi: local(q, rows, None, meta, bs, bi), mesh=mesh,
                     in_specs=(rep, split, rep, rep, rep), out_specs=(rep, rep), check_vma=False)
  return jax.jit(fn)


@functools.partial(jax.jit, donate_argnums=0)
def _update_rows(chunk, block, start):
  return jax.lax.dynamic_update_slice(chunk, block, (start,) + (0,) * (chunk.ndim - 1))


def _search_inputs(index, q_MxD, k, max_id):
  """Checked (k, queries (M, D), per-query max ids) of a search, with the index's device chunks
  synced; max ids None when there is nothing to search (no queries or an empty index)."""
  k = _check_k(k)
  q = _as_rows(q_MxD, index.dim, "index.search")
  if len(q) == 0 or index._n == 0:
    return k, q, None
  max_ids = _max_ids(max_id, len(q), index._n)
  index._sync()
  return k, q, max_ids


# ----------------------------------------------------------------------------- exact index

class ExactIndex:
  """Exact inner-product top-k in JAX (see the module docstring).

  dtype: float32 (default), float16 or int8 storage. chunk: rows per device
  chunk (default ~16 MB). mesh: "auto" (all accelerators when several, see `default_mesh`), None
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
    self._replicated = (jax.devices()[0] if self.mesh is None
                        else NamedSharding(self.mesh, P()))  # where queries and the running top-k live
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
    if len(z):
      self.add_stored(*quantize(z, self.dtype))

  def add_stored(self, stored_NxD: np.ndarray, scale_N: np.ndarray | None = None) -> None:
    """Appends rows already in the storage dtype (and their int8 scales), bit for bit: what
    `state()` holds, e.g. a saved map's Data(H)."""
    stored = np.asarray(stored_NxD)
    require(stored.ndim == 2 and stored.shape[1] == self.dim and stored.dtype == np.dtype(self.dtype),
            f"index.add_stored: expected ({self.dim},)-wide {self.dtype} rows, got {stored.shape} {stored.dtype}")
    require((scale_N is not None) == (self._scale is not None) and (scale_N is None or len(scale_N) == len(stored)),
            f"index.add_stored: {self.dtype} rows need {'one scale per row' if self._scale is not None else 'no scales'}")
    n1 = self._n + len(stored)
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
      self._scale[self._n:n1] = scale_N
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
    def upload(base, cap):
      blk, sc = self._host_block(base, cap)
      return (self._put(blk), None if sc is None else self._put(sc), cap)

    def update(entry, row, size, start):
      blk, sc = self._host_block(row, size)
      rows_d, scale_d, cap = entry
      return (_update_rows(rows_d, blk, start), scale_d if sc is None else _update_rows(scale_d, sc, start), cap)

    _sync_chunks(self._dev, self._synced, self._n, self.chunk, self._chunk_capacity, upload, update)
    self._synced = self._n

  def search(self, q_MxD, k: int, max_id=None):
    """(scores (M, k) float32 descending, ids (M, k) int64); id -1 / score -inf where fewer than k qualify."""
    k, q, max_ids = _search_inputs(self, q_MxD, k, max_id)
    if max_ids is None:
      return _empty_result(len(q), k)
    out_s, out_i = [], []
    for q0 in range(0, len(q), _QUERY_BLOCK):
      qb, mb = q[q0:q0 + _QUERY_BLOCK], max_ids[q0:q0 + _QUERY_BLOCK]
      mq = len(qb)
      bucket = min(_QUERY_BLOCK, _next_pow2(mq))   # padded so that few query shapes compile
      if bucket != mq:
        qb = np.concatenate([qb, np.zeros((bucket - mq, self.dim), np.float32)])
        mb = np.concatenate([mb, np.full(bucket - mq, -1, np.int64)])
      s, i = _finish_search(self._dispatch(qb, mb, k), bucket, k)
      out_s.append(s[:mq])
      out_i.append(i[:mq])
    return np.concatenate(out_s), np.concatenate(out_i)

  def search_started(self, q_1xD: jax.Array, k: int, max_id: int) -> Callable[[], tuple]:
    """`search` of one query that is already on the device (e.g. an encoder's output, not yet
    computed), dispatched without waiting for it: returns a function that waits and gives
    (scores (1, k), ids (1, k)). The caller vouches for q (a finite (1, dim) float32 array: no
    host checks). The online detector uses it to queue its Data(H) search behind the encoder's
    program, so neither waits for Python in between (detector frame ~0.2 ms faster)."""
    k = _check_k(k)
    require(tuple(q_1xD.shape) == (1, self.dim), f"index.search_started: expected one (1, {self.dim}) query, got {q_1xD.shape}")
    if self._n == 0:
      return lambda: _empty_result(1, k)
    self._sync()
    pending = self._dispatch(q_1xD, _max_ids(int(max_id), 1, self._n), k)
    return lambda: _finish_search(pending, 1, k)

  def _dispatch(self, qb, mb, k: int):
    """Queues the chunk calls for one query block (bucket-sized, host or device); the running
    top-k on the device, or None when no chunk holds an eligible id."""
    fn = _chunk_fn(k, self.mesh, self._scale is not None)
    if self.mesh is None:
      # Host arrays straight into the jitted call (a device_put of them cost ~0.4 ms per search).
      qd, best_s, best_i = qb, None, None
    else:
      # One transfer of the query block and the empty top-k (no per-array uploads or fills).
      m = qb.shape[0]
      qd, best_s, best_i = jax.device_put(
          (qb, np.full((m, k), -np.inf, np.float32), np.full((m, k), -1, np.int32)), self._replicated)
    last = int(mb.max())
    for j, (rows_d, scale_d, _) in enumerate(self._dev):
      if j * self.chunk > last:
        break  # every id in the rest is past every query's max_id
      meta = _chunk_meta(j * self.chunk, self._n, mb)
      if scale_d is None:
        best_s, best_i = fn(qd, rows_d, meta, best_s, best_i)
      else:
        best_s, best_i = fn(qd, rows_d, scale_d, meta, best_s, best_i)
    return None if best_s is None else (best_s, best_i)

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
