"""`HammingIndex`: approximate search, sign-bit codes scanned with popcounts, then an exact re-rank."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from lcd_jax.errors import LcdError, require
from lcd_jax.index.common import _MIN_CHUNK, _QUERY_BLOCK, _as_rows, _check_dim, _empty_result, _next_pow2, _sync_chunks, to_host
from lcd_jax.index.exact import _chunk_meta, _merge, _search_inputs, _unpack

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
