"""Shared helpers of the index backends: argument checks, chunk sizes, device chunks, meshes."""

from __future__ import annotations


import jax
import numpy as np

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
