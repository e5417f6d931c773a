"""Top-k inner-product search over a growing set of descriptors: exact, or approximate ("hamming").

    index = make_index("exact", dim)        # or "faiss" (optional extra `faiss`), or "hamming"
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

`HammingIndex` ("hamming") is approximate: sign-bit codes (SimHash) scanned
with bit-parallel popcounts give a shortlist that is re-ranked with exact
float32 scores; it reads 16 bytes per row instead of 4 x dim (see its
docstring for when its top k differs from the exact one).
"""

from __future__ import annotations

import functools
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec as P

from lcd_jax.errors import LcdError, require

DTYPES = ("float32", "float16", "int8")
BACKENDS = ("exact", "faiss", "hamming")
_MIN_DEFAULT_CHUNK = 4096   # fewest rows per chunk by default
_MIN_CHUNK = 256          # smallest device chunk (the tail chunk grows by doubling up to `chunk`)
_CHUNK_BYTES = 16 << 20   # default chunk: about 16 MB of stored rows
_QUERY_BLOCK = 256        # queries scored together; scores need query_block x chunk x 4 bytes


def _next_pow2(n: int) -> int:
  return 1 << max(0, int(n) - 1).bit_length()


def default_chunk(dim: int, dtype: str = "float32") -> int:
  """Rows per device chunk: a power of two near 16 MB of stored rows, and at least 4096 rows (wide
  rows, e.g. the detector's 2,520-D Data(H): one jitted call per 4,096 key frames, not per 1,024;
  each call costs ~0.2 ms of dispatch)."""
  itemsize = np.dtype(dtype).itemsize
  rows = _CHUNK_BYTES // max(1, dim * itemsize)
  return max(_MIN_DEFAULT_CHUNK, 1 << (int(rows).bit_length() - 1))


def _check_dim(dim) -> int:
  require(isinstance(dim, (int, np.integer)) and int(dim) > 0, f"index dim={dim!r}: pass a positive integer")
  return int(dim)


def _as_rows(x, dim: int, what: str) -> np.ndarray:
  x = np.asarray(x)
  if x.ndim == 1 and x.shape[0] == dim:
    x = x[None]
  require(x.ndim == 2 and x.shape[1] == dim, f"{what}: expected shape (N, {dim}), got {x.shape}")
  # dtype.kind, not np.issubdtype, and the message formatted only on failure: this runs on every
  # single-query search (formatting a dtype alone costs ~15 us).
  if x.dtype.kind not in "iuf":
    raise LcdError(f"{what}: expected real numbers, got dtype {x.dtype}")
  x = np.ascontiguousarray(x, np.float32)
  require(bool(np.isfinite(x).all()), f"{what}: contains NaN or inf; check the encoder output")
  return x


def _max_ids(max_id, m: int, n: int) -> np.ndarray:
  """max_id (None, int or (M,) ints) -> (M,) int64 bounded to n - 1."""
  if max_id is None:
    return np.full(m, n - 1, np.int64)
  if isinstance(max_id, (int, np.integer)) and not isinstance(max_id, bool):   # the detector's case, fast
    return np.full(m, min(int(max_id), n - 1), np.int64)
  a = np.asarray(max_id)
  require(a.ndim == 0 or a.shape == (m,), f"search max_id: pass one int or one per query ({m}), got shape {a.shape}")
  require(np.issubdtype(a.dtype, np.integer), f"search max_id: expected integers, got dtype {a.dtype}")
  return np.minimum(np.broadcast_to(a.astype(np.int64), (m,)), n - 1).copy()


def _check_k(k) -> int:
  require(isinstance(k, (int, np.integer)) and int(k) >= 1, f"search k={k!r}: pass a positive integer")
  return int(k)


def to_host(*arrays) -> tuple:
  """Device arrays -> numpy, one `np.asarray` each: `jax.device_get` costs 60-90 us more per call
  (a pytree walk and async copies), a tenth of a single query's search."""
  return tuple(np.asarray(a) for a in arrays)


def _empty_result(m: int, k: int):
  return np.full((m, k), -np.inf, np.float32), np.full((m, k), -1, np.int64)


def _finish_search(pending, m: int, k: int):
  """The dispatched running top-k (or None: nothing eligible) as numpy (scores, int64 ids, -1 where -inf)."""
  if pending is None:
    return _empty_result(m, k)
  s, i = to_host(*pending)
  i = i.astype(np.int64)
  i[~np.isfinite(s)] = -1
  return s, i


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


def _sync_chunks(dev: list, synced: int, n: int, chunk: int, capacity, upload, update) -> None:
  """Brings the device chunks `dev` (entries ending with their capacity) up to the first `n` rows
  of a host copy whose first `synced` rows they hold. A chunk of unchanged shape gets the changed
  rows as one power-of-two block (few compiles) via `update(entry, host_row, size, start_in_chunk)`,
  taken from the host copy so that a block reaching back over unchanged rows rewrites them
  unchanged; a new or grown chunk is uploaded whole via `upload(host_row, capacity)`."""
  if synced == n:
    return
  for j in range(synced // chunk, -(-n // chunk)):
    base = j * chunk
    in_chunk = min(n, base + chunk) - base
    cap = capacity(in_chunk)
    if j < len(dev) and dev[j][-1] == cap:
      lo = max(synced - base, 0)
      size = min(cap, max(8, _next_pow2(in_chunk - lo)))
      start = min(lo, cap - size)
      dev[j] = update(dev[j], base + start, size, start)
    elif j < len(dev):
      dev[j] = upload(base, cap)
    else:
      dev.append(upload(base, cap))


def device_mesh():
  """A 1-D mesh over all devices (pass it as `mesh=` to shard an index's rows over them)."""
  return jax.make_mesh((jax.device_count(),), ("data",), axis_types=(jax.sharding.AxisType.Auto,))


def default_mesh():
  """What mesh="auto" means: all accelerators when there are several, else None (one device).
  CPU devices are not sharded over by default: they are usually one machine's cores exposed as
  devices (XLA_FLAGS=--xla_force_host_platform_device_count), sharing one memory, so a
  memory-bound search gains nothing, and their collectives' rendezvous can stall when other work
  holds the cores (seen in lcd bench: an all-gather timeout). Pass mesh=device_mesh() to force it."""
  if jax.device_count() < 2 or jax.default_backend() == "cpu":
    return None
  return device_mesh()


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


# ----------------------------------------------------------------------------- approximate: sign codes + re-ranking

_HAMMING_GROUP = 32          # rows per group in the shortlist's two-level selection
_HAMMING_CHUNK = 1 << 20     # rows per device chunk of codes (32 MB at 256 bits; 1M rows in one call)


def sign_projection(dim: int, bits: int, seed: int = 0) -> np.ndarray:
  """(dim, bits) float32: blocks of random orthonormal columns (SimHash hyperplanes)."""
  rng = np.random.default_rng(seed)
  blocks, left = [], bits
  while left > 0:
    g = rng.standard_normal((dim, dim))
    qm, r = np.linalg.qr(g)
    qm = qm * np.sign(np.diag(r))[None, :]   # Haar-distributed
    blocks.append(qm[:, :min(dim, left)])
    left -= dim
  return np.ascontiguousarray(np.concatenate(blocks, axis=1), np.float32)


def sign_codes(z_NxD: np.ndarray, proj_DxB: np.ndarray) -> np.ndarray:
  """(N, bits / 32) uint32: bit j set where z . proj[:, j] > 0."""
  packed = np.packbits(z_NxD @ proj_DxB > 0, axis=1, bitorder="little")
  return np.ascontiguousarray(packed).view("<u4")


@jax.jit
def _sign_codes_device(z_NxD, proj_DxB):
  """`sign_codes` in XLA (for queries): numpy's matrix product would wake OpenBLAS's threads,
  whose spinning after the call slowed the Hamming scan that follows by ~20%. Bit j of word w is
  projection 32 w + j, as np.packbits(bitorder="little") viewed as little-endian uint32 gives."""
  bits = (jnp.dot(z_NxD, proj_DxB, precision=jax.lax.Precision.HIGHEST) > 0).astype(jnp.uint32)
  bits = bits.reshape(bits.shape[0], -1, 32) << jnp.arange(32, dtype=jnp.uint32)
  return jnp.sum(bits, axis=2, dtype=jnp.uint32)     # distinct powers of two: the sum is the OR


def _popcount_sum(words):
  """Sum of the set bits of a list of same-shape uint32 arrays, as int32.

  Bit-parallel ("SWAR"): 2-bit and 4-bit counts per word, words added in pairs as 4-bit counts
  (<= 8), then as byte counts, and per group of <= 6 words one multiply that sums the four byte
  counts (each <= 48, so the sum <= 192 fits the top byte); measured 1.15x (whole search) to 1.7x
  (coarse scan alone) faster than summing `lax.population_count` per word (AVX2 has no vector
  popcount: LLVM sums the bytes of every word separately)."""
  u = lambda c: jnp.uint32(c)

  def two_bit(v):
    v = v - ((v >> 1) & u(0x55555555))
    return (v & u(0x33333333)) + ((v >> 2) & u(0x33333333))

  total = None
  for a in range(0, len(words), 6):
    acc = None
    for i in range(a, min(a + 6, len(words)), 2):
      n = two_bit(words[i]) if i + 1 == len(words) else two_bit(words[i]) + two_bit(words[i + 1])
      n = (n & u(0x0F0F0F0F)) + ((n >> 4) & u(0x0F0F0F0F))
      acc = n if acc is None else acc + n
    part = ((acc * u(0x01010101)) >> 24).astype(jnp.int32)
    total = part if total is None else total + part
  return total


def _hamming(qc_QxW, codes_WxR):
  """(Q, R) int32 Hamming distances; codes word-major, so every word is a vector over rows."""
  return _popcount_sum([codes_WxR[w][None, :] ^ qc_QxW[:, w][:, None] for w in range(codes_WxR.shape[0])])


def _hamming_groups(qc_QxW, codes_WxC, groups_QxS, group: int):
  """(Q, S, group) distances of query q to the rows of its own groups groups[q] of the chunk
  (each group gathered as one contiguous block of `group` rows)."""
  w_n, c = codes_WxC.shape
  sub = codes_WxC.reshape(w_n, c // group, group)[:, groups_QxS]       # (W, Q, S, group)
  return _popcount_sum([sub[w] ^ qc_QxW[:, w][:, None, None] for w in range(w_n)])


_BLOCK = 32   # group minima per block in `_nearest_groups`' first step


def _nearest_groups(gmin_QxG, probe: int):
  """(Q, probe) indices of the smallest group minima (int distances), ties lowest index first, as
  one stable top_k of -gmin would give, in two cheaper steps: the `probe` blocks of `_BLOCK` groups
  with the smallest minima hold the `probe` smallest values (every value below a block's minimum
  lies in a block whose minimum is smaller still), so only their probe x block groups go to the
  second top_k; the blocks are taken in index order, so ties stay lowest first. Selecting on the
  integers, only the (Q, G / 32) block minima and the (Q, probe x 32) candidates become float32
  for `top_k`, not all (Q, G): ~11 of ~240 ms per 256 queries at 1M rows."""
  q, n = gmin_QxG.shape
  g = _BLOCK
  if n % g or n // g < max(probe, 4):
    return jax.lax.top_k(-gmin_QxG.astype(jnp.float32), min(probe, n))[1]
  blocks = gmin_QxG.reshape(q, n // g, g)
  top_b = jnp.sort(jax.lax.top_k(-blocks.min(axis=2).astype(jnp.float32), probe)[1], axis=1)
  cand = jnp.take_along_axis(blocks, top_b[:, :, None], axis=1).reshape(q, probe * g)
  j = jax.lax.top_k(-cand.astype(jnp.float32), probe)[1]
  return jnp.take_along_axis(top_b, j // g, axis=1) * g + j % g


def _hamming_chunk(qc, codes_WxC, meta, best_s, best_i, *, short: int, group: int, coarse_words: int,
                   probe: int):
  """Merges this chunk's `short` rows nearest in Hamming distance (as -distance; rows past n_valid
  or max_id get -(bits + 1)) into the running shortlist, in two steps: the `probe` groups of `group`
  consecutive rows with the nearest minimum distance over the first `coarse_words` words, then the
  full distance of those groups' rows. With coarse_words = all words and probe > short this is
  exactly the `short` nearest rows (up to ties): a row among them lies in a group whose minimum is
  at least as near, and one more group may be the one holding the eligibility boundary. No (Q, C) array is kept in memory."""
  nq, c = qc.shape[0], codes_WxC.shape[1]
  far = jnp.int32(32 * codes_WxC.shape[0] + 1)
  row0, n_valid, max_id = _unpack(meta)

  def masked(d, local):
    g = row0 + local
    return jnp.where((g < n_valid) & (g <= max_id[:, None]), d, far)

  local = jnp.arange(c, dtype=jnp.int32)
  if c % group == 0 and c // group >= probe:
    # The mask goes on the group minima, not on every distance (that cost a third of the search):
    # a group whose first row is eligible keeps its minimum, at most one per query also holds
    # ineligible rows (its minimum may come from one), and those are masked in the second step.
    coarse = _hamming(qc[:, :coarse_words], codes_WxC[:coarse_words])
    gmin = masked(coarse.reshape(nq, c // group, group).min(axis=2), local[None, ::group])
    g = _nearest_groups(gmin, probe)
    rows = (g[:, :, None] * group + jnp.arange(group, dtype=jnp.int32)).reshape(nq, probe * group)
    d = masked(_hamming_groups(qc, codes_WxC, g, group).reshape(nq, probe * group), rows)
    cand_s, j = jax.lax.top_k(-d.astype(jnp.float32), min(short, probe * group))
    cand_i = row0 + jnp.take_along_axis(rows, j, axis=1)
  else:
    d = masked(_hamming(qc, codes_WxC), local[None, :])
    cand_s, j = jax.lax.top_k(-d.astype(jnp.float32), min(short, c))
    cand_i = row0 + local[j]
  return _merge(best_s, best_i, cand_s, cand_i, short)


@functools.lru_cache(maxsize=None)
def _hamming_fn(short: int, group: int, coarse_words: int, probe: int):
  return jax.jit(functools.partial(_hamming_chunk, short=short, group=group, coarse_words=coarse_words,
                                   probe=probe))


@functools.partial(jax.jit, donate_argnums=0)
def _update_cols(chunk, block, start):
  return jax.lax.dynamic_update_slice(chunk, block, (0, start))


class HammingIndex:
  """Approximate top-k: a Hamming shortlist over sign codes, re-ranked exactly.

  Every row is stored as float32 (host) and as `bits` sign bits of random
  orthonormal projections (SimHash: the expected fraction of differing bits is
  angle / pi). A search scans the first `coarse_bits` bits of every row, takes
  (default min(128, bits)) the `probe` groups of 32 rows holding the nearest ones, keeps the `shortlist`
  rows of those nearest over all `bits`, and scores them with the float32
  inner product: the scores are exact, and the ids are the exact top k
  whenever the true neighbours reach the shortlist. That is almost always so
  for a revisit of a stored row (cosine ~0.8: the coarse distance of the
  source row is ~6 standard deviations below that of unrelated rows), and
  often not for a query unrelated to every row (its nearest row is barely
  nearer than the rest): `lcd bench` reports the recall for both. The scan
  reads coarse_bits / 8 bytes per row (16 at the default) instead of 4 x dim.
  Same interface as `ExactIndex` (add, search with max_id, state)."""

  backend = "hamming"

  def __init__(self, dim: int, *, bits: int = 256, coarse_bits: int | None = None, shortlist: int = 64,
               probe: int = 64, seed: int = 0, chunk: int | None = None):
    self.dim = _check_dim(dim)
    require(isinstance(bits, (int, np.integer)) and bits >= 32 and bits % 32 == 0,
            f"hamming index bits={bits!r}: pass a positive multiple of 32")
    coarse_bits = min(128, int(bits)) if coarse_bits is None else coarse_bits
    require(isinstance(coarse_bits, (int, np.integer)) and 32 <= coarse_bits <= bits and coarse_bits % 32 == 0,
            f"hamming index coarse_bits={coarse_bits!r}: pass a multiple of 32 up to bits={bits}")
    for name, v in (("shortlist", shortlist), ("probe", probe)):
      require(isinstance(v, (int, np.integer)) and v >= 1, f"hamming index {name}={v!r}: pass a positive integer")
    self.bits, self.coarse_bits, self.shortlist, self.probe, self.seed = (
        int(bits), int(coarse_bits), int(shortlist), int(probe), int(seed))
    self._proj = sign_projection(self.dim, self.bits, self.seed)
    chunk = _HAMMING_CHUNK if chunk is None else int(chunk)
    require(chunk >= 1, f"index chunk={chunk}: pass a positive number of rows")
    self.chunk = max(_MIN_CHUNK, _next_pow2(chunk))
    self._n = 0
    self._rows = np.zeros((0, self.dim), np.float32)     # host copies, capacity doubling
    self._codes = np.zeros((0, self.bits // 32), np.uint32)
    self._dev = []       # device chunks of codes, word-major: [(codes (W, capacity), capacity)]
    self._synced = 0

  def __len__(self) -> int:
    return self._n

  def __repr__(self) -> str:
    return (f"HammingIndex(dim={self.dim}, n={self._n}, bits={self.bits}, coarse_bits={self.coarse_bits}, "
            f"shortlist={self.shortlist}, probe={self.probe})")

  @property
  def nbytes(self) -> int:
    """Bytes of stored vectors (float32) and codes on the host."""
    return self._n * (4 * self.dim + self.bits // 8)

  def add(self, z_NxD) -> None:
    """Appends rows (ids len(self), len(self) + 1, ...)."""
    z = _as_rows(z_NxD, self.dim, "index.add")
    if not len(z):
      return
    n1 = self._n + len(z)
    if n1 > len(self._rows):
      cap = max(n1, 2 * len(self._rows), _MIN_CHUNK)
      for name in ("_rows", "_codes"):
        old = getattr(self, name)
        new = np.zeros((cap, old.shape[1]), old.dtype)
        new[:self._n] = old[:self._n]
        setattr(self, name, new)
    self._rows[self._n:n1] = z
    self._codes[self._n:n1] = sign_codes(z, self._proj)
    self._n = n1

  def _capacity(self, rows_in_chunk: int) -> int:
    return min(self.chunk, max(_MIN_CHUNK, _next_pow2(rows_in_chunk)))

  def _host_block(self, start: int, cols: int) -> np.ndarray:
    out = np.zeros((self.bits // 32, cols), np.uint32)
    got = self._codes[start:min(start + cols, self._n)]
    out[:, :len(got)] = got.T
    return out

  def _sync(self) -> None:
    """Brings the device code chunks up to the host copy (only the columns that changed move)."""
    _sync_chunks(self._dev, self._synced, self._n, self.chunk, self._capacity,
                 upload=lambda base, cap: (jax.device_put(self._host_block(base, cap)), cap),
                 update=lambda entry, row, size, start: (
                     _update_cols(entry[0], self._host_block(row, size), start), entry[1]))
    self._synced = self._n

  def _shortlist(self, qc: np.ndarray, max_ids: np.ndarray, short: int) -> np.ndarray:
    """(M, short) ids nearest in Hamming distance (eligible ones; -1 where fewer qualify)."""
    group = _HAMMING_GROUP
    fn = _hamming_fn(short, group, self.coarse_bits // 32, self.probe)
    out = []
    for q0 in range(0, len(qc), _QUERY_BLOCK):
      qb, mb = qc[q0:q0 + _QUERY_BLOCK], max_ids[q0:q0 + _QUERY_BLOCK]
      mq = len(qb)
      bucket = min(_QUERY_BLOCK, _next_pow2(mq))
      if bucket != mq:
        qb = np.concatenate([qb, np.zeros((bucket - mq, qb.shape[1]), np.uint32)])
        mb = np.concatenate([mb, np.full(bucket - mq, -1, np.int64)])
      # Host arrays straight into the jitted calls; the first chunk starts the running shortlist.
      best_s, best_i = None, None
      for j, (codes_d, _) in enumerate(self._dev):
        if j * self.chunk > int(mb.max()):
          break
        best_s, best_i = fn(qb, codes_d, _chunk_meta(j * self.chunk, self._n, mb), best_s, best_i)
      s, i = _empty_result(bucket, short) if best_s is None else to_host(best_s, best_i)
      i = i[:mq].astype(np.int64)
      i[s[:mq] < -self.bits] = -1      # masked rows (and never-filled slots)
      out.append(i)
    return np.concatenate(out)

  def search(self, q_MxD, k: int, max_id=None):
    """(scores (M, k) float32 descending, ids (M, k) int64), re-ranked from a Hamming shortlist of
    max(shortlist, k) rows; id -1 / score -inf where fewer than k qualify (or reach the shortlist)."""
    k, q, max_ids = _search_inputs(self, q_MxD, k, max_id)
    if max_ids is None:
      return _empty_result(len(q), k)
    m = len(q)
    cand = self._shortlist(np.asarray(_sign_codes_device(q, self._proj)), max_ids, max(self.shortlist, k))
    ok = cand >= 0
    rows = self._rows[np.where(ok, cand, 0)]                        # (M, S, D)
    s = np.einsum("msd,md->ms", rows, q)       # numpy's own loop: no BLAS threads (see _sign_codes_device)
    s[~ok] = -np.inf
    order = np.argsort(-s, axis=1, kind="stable")[:, :k]
    scores = np.take_along_axis(s, order, axis=1).astype(np.float32)
    ids = np.take_along_axis(cand, order, axis=1)
    ids[~np.isfinite(scores)] = -1
    return scores, ids

  def state(self) -> dict:
    """The index as numpy arrays (codes are recomputed from the vectors on load)."""
    return {"kind": np.array("hamming"), "dim": np.array(self.dim), "dtype": np.array("float32"),
            "bits": np.array(self.bits), "coarse_bits": np.array(self.coarse_bits),
            "shortlist": np.array(self.shortlist), "probe": np.array(self.probe), "seed": np.array(self.seed),
            "chunk": np.array(self.chunk), "vectors": self._rows[:self._n].copy()}

  @classmethod
  def from_state(cls, d: dict) -> "HammingIndex":
    try:
      dim, bits, short, seed = int(d["dim"]), int(d["bits"]), int(d["shortlist"]), int(d["seed"])
      coarse, probe = int(d["coarse_bits"]), int(d["probe"])
      chunk, vectors = int(d["chunk"]), np.asarray(d["vectors"], np.float32)
    except (KeyError, TypeError, ValueError) as e:
      raise LcdError(f"index state: missing or bad field ({e}); pass a dict from HammingIndex.state()") from None
    require(vectors.ndim == 2 and vectors.shape[1] == dim,
            f"index state: vectors {vectors.shape} do not match dim={dim}")
    idx = cls(dim, bits=bits, coarse_bits=coarse, shortlist=short, probe=probe, seed=seed, chunk=chunk)
    idx.add(vectors)
    return idx


def make_index(backend: str, dim: int, **kwargs):
  """`ExactIndex` ("exact"), `FaissIndex` ("faiss") or `HammingIndex` ("hamming", approximate)."""
  if backend == "exact":
    return ExactIndex(dim, **kwargs)
  if backend == "faiss":
    return FaissIndex(dim, **kwargs)
  if backend == "hamming":
    return HammingIndex(dim, **kwargs)
  raise LcdError(f"index backend {backend!r}: use one of {', '.join(BACKENDS)}")


def index_from_state(d: dict):
  """Rebuilds an index of any backend from its `state()`."""
  kind = str(d.get("kind", "exact"))
  if kind == "faiss":
    return FaissIndex.from_state(d)
  if kind == "hamming":
    return HammingIndex.from_state(d)
  require(kind == "exact", f"index state: kind {kind!r} is not one of {', '.join(BACKENDS)}")
  return ExactIndex.from_state(d)
