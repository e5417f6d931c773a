"""ExactIndex / FaissIndex against brute-force numpy: top-k, max_id windows, growth, storage dtypes,
persistence, compile counts and bad input."""

import numpy as np
import pytest

from lcd_jax.index import exact as index_exact
from lcd_jax.index import hamming as index_hamming
from lcd_jax.errors import LcdError
from lcd_jax.index import ExactIndex, FaissIndex, index_from_state, make_index

D = 16


def _unit(n, d=D, seed=0):
  z = np.random.default_rng(seed).standard_normal((n, d)).astype(np.float32)
  return z / np.linalg.norm(z, axis=1, keepdims=True)


def _brute(db, q, k, max_id=None):
  """Brute-force top-k with the index's conventions (-1 / -inf past the eligible ids)."""
  s = q @ db.T
  n = len(db)
  mx = np.full(len(q), n - 1) if max_id is None else np.broadcast_to(np.asarray(max_id), (len(q),))
  s = np.where(np.arange(n)[None] <= mx[:, None], s, -np.inf)
  ids = np.argsort(-s, axis=1, kind="stable")[:, :k]
  sc = np.take_along_axis(s, ids, axis=1)
  if ids.shape[1] < k:
    pad = k - ids.shape[1]
    ids = np.pad(ids, ((0, 0), (0, pad)), constant_values=-1)
    sc = np.pad(sc, ((0, 0), (0, pad)), constant_values=-np.inf)
  ids = np.where(np.isfinite(sc), ids, -1)
  return sc, ids


def _check(idx, db, q, k, max_id=None, atol=1e-5):
  s, i = idx.search(q, k, max_id=max_id)
  bs, bi = _brute(db, q, k, max_id)
  np.testing.assert_array_equal(i, bi)
  np.testing.assert_allclose(np.where(np.isfinite(bs), s, 0), np.where(np.isfinite(bs), bs, 0), atol=atol)
  assert (np.isfinite(s) == np.isfinite(bs)).all()
  assert s.dtype == np.float32 and i.dtype == np.int64 and s.shape == i.shape == (len(q), k)


def test_exact_matches_brute_force_across_chunks_and_growth():
  db, q = _unit(700), _unit(9, seed=1)
  idx = ExactIndex(D, chunk=64, mesh=None)        # 11 chunks; the tail chunk grows 64 -> ... -> 64
  for part in np.split(db, [1, 5, 64, 65, 300]):   # uneven adds, across chunk boundaries
    idx.add(part)
  assert len(idx) == 700
  for k in (1, 5, 64):
    _check(idx, db, q, k)


def test_max_id_per_query_int_and_empty():
  db, q = _unit(300), _unit(6, seed=2)
  idx = ExactIndex(D, chunk=64, mesh=None)
  idx.add(db)
  _check(idx, db, q, 4, max_id=np.array([0, 3, 63, 64, 200, 10_000]))
  _check(idx, db, q, 4, max_id=130)
  s, i = idx.search(q, 3, max_id=-1)                # nothing eligible
  assert (i == -1).all() and np.isneginf(s).all()
  s, i = idx.search(q, 5, max_id=1)                 # fewer than k eligible: padded
  assert (i[:, 2:] == -1).all() and (i[:, :2] >= 0).all()


def test_add_one_search_one_like_the_detector():
  db = _unit(150, seed=3)
  idx = ExactIndex(D, chunk=64, mesh=None)
  for n in range(1, 151):
    idx.add(db[n - 1])                               # a single (D,) row
    if n % 7 == 0 or n in (1, 64, 65, 128, 129):
      _check(idx, db[:n], db[n - 1:n] * 0.9 + _unit(1, seed=n) * 0.1, 3, max_id=max(n - 5, -1))


@pytest.mark.parametrize("dtype", ["float32", "int8"])
def test_search_started_on_a_device_query_equals_search(dtype):
  import jax
  db = _unit(300, seed=4)
  idx = ExactIndex(D, dtype=dtype, chunk=64, mesh=None)
  s, i = idx.search_started(jax.numpy.asarray(db[:1]), 3, max_id=10)()   # empty index
  assert (i == -1).all() and np.isneginf(s).all()
  idx.add(db[:1])
  idx.search(db[:1], 1)
  idx.add(db[1:])                                   # rows not yet on the device: synced by the call
  for q, k, max_id in ((db[7:8] * 0.8 + _unit(1, seed=5) * 0.2, 4, 299), (db[200:201], 3, 130), (db[5:6], 5, 1)):
    s, i = idx.search_started(jax.device_put(q), k, max_id)()
    want_s, want_i = idx.search(q, k, max_id=max_id)
    np.testing.assert_array_equal(i, want_i)
    np.testing.assert_allclose(s, want_s, rtol=0, atol=1e-6)
  with pytest.raises(LcdError, match=r"one \(1, 16\) query"):
    idx.search_started(jax.numpy.zeros((2, D)), 3, 10)


def test_k_larger_than_the_database_and_empty_index():
  idx = ExactIndex(D, mesh=None)
  s, i = idx.search(_unit(2), 3)
  assert (i == -1).all() and s.shape == (2, 3)
  db = _unit(4)
  idx.add(db)
  _check(idx, db, _unit(2, seed=5), 10)


@pytest.mark.parametrize("dtype,bound", [("float16", 2.0 ** -11), ("int8", np.sqrt(D) / 254)])
def test_compressed_storage_stays_within_the_documented_error(dtype, bound):
  db, q = _unit(500, seed=6), _unit(20, seed=7)
  idx = ExactIndex(D, dtype=dtype, chunk=128, mesh=None)
  idx.add(db)
  s, i = idx.search(q, 5)
  exact = np.take_along_axis(q @ db.T, i, axis=1)
  assert np.abs(s - exact).max() <= bound
  top_true = np.argmax(q @ db.T, axis=1)
  gap = np.sort(q @ db.T, axis=1)[:, -1] - np.sort(q @ db.T, axis=1)[:, -2]
  clear = gap > 2 * bound                             # top-1 unchanged wherever the error cannot flip it
  assert (i[clear, 0] == top_true[clear]).all()
  assert idx.nbytes == 500 * D * np.dtype(dtype).itemsize + (4 * 500 if dtype == "int8" else 0)


@pytest.mark.parametrize("dtype", ["float32", "float16", "int8"])
def test_state_round_trip(dtype, tmp_path):
  db, q = _unit(200, seed=8), _unit(5, seed=9)
  idx = ExactIndex(D, dtype=dtype, chunk=64, mesh=None)
  idx.add(db)
  path = tmp_path / "index.npz"
  np.savez(path, **idx.state())
  with np.load(path) as z:
    back = index_from_state(dict(z))
  assert isinstance(back, ExactIndex) and len(back) == 200 and back.dtype == dtype
  np.testing.assert_array_equal(back.state()["vectors"], idx.state()["vectors"])
  a, b = idx.search(q, 4, max_id=150), back.search(q, 4, max_id=150)
  np.testing.assert_array_equal(a[1], b[1])
  np.testing.assert_array_equal(a[0], b[0])
  back.add(_unit(3, seed=10))                         # still growable
  assert len(back) == 203


def test_add_stored_appends_saved_rows_bit_for_bit():
  idx = ExactIndex(D, dtype="int8", chunk=64, mesh=None)
  idx.add(_unit(100, seed=12))
  st = idx.state()
  back = ExactIndex(D, dtype="int8", chunk=64, mesh=None)
  back.add_stored(st["vectors"][:60], st["scales"][:60])
  back.add_stored(st["vectors"][60:], st["scales"][60:])
  np.testing.assert_array_equal(back.state()["vectors"], st["vectors"])
  np.testing.assert_array_equal(back.state()["scales"], st["scales"])
  q = _unit(4, seed=13)
  for a, b in zip(idx.search(q, 3), back.search(q, 3)):
    np.testing.assert_array_equal(a, b)
  with pytest.raises(LcdError, match="one scale per row"):
    back.add_stored(st["vectors"][:2])
  with pytest.raises(LcdError, match="int8 rows"):
    back.add_stored(st["vectors"][:2].astype(np.float32), st["scales"][:2])
  with pytest.raises(LcdError, match="no scales"):
    ExactIndex(D, mesh=None).add_stored(np.zeros((2, D), np.float32), np.ones(2, np.float32))


def test_query_dtype_and_max_id_checks():
  idx = ExactIndex(D, mesh=None)
  idx.add(_unit(5))
  with pytest.raises(LcdError, match="real numbers, got dtype complex64"):
    idx.search(_unit(1).astype(np.complex64), 1)
  with pytest.raises(LcdError, match="real numbers"):
    idx.search(np.ones((1, D), bool), 1)
  with pytest.raises(LcdError, match="max_id: expected integers"):
    idx.search(_unit(1), 1, max_id=True)
  s, i = idx.search(_unit(1).astype(np.float64), 5, max_id=np.int64(2))   # float64 queries, numpy int bound
  assert (i[0, :3] >= 0).all() and (i[0, :3] <= 2).all() and (i[0, 3:] == -1).all()


def test_compiles_once_per_k_and_query_bucket_not_per_size():
  idx = ExactIndex(D, chunk=64, mesh=None)
  idx.add(_unit(128))
  q = _unit(3, seed=11)
  idx.search(q, 2)                                    # two chunks: the first-chunk and the merging call
  fn = index_exact._chunk_fn(2, None, False)
  size = fn._cache_size()
  for n in (64, 200, 64):                             # grow by full chunks: same chunk shape
    idx.add(_unit(n, seed=n))
    idx.search(q, 2)
  assert fn._cache_size() == size


def test_bad_input_is_one_line_lcd_error():
  idx = ExactIndex(D, mesh=None)
  with pytest.raises(LcdError, match=r"expected shape \(N, 16\)"):
    idx.add(np.zeros((3, D + 1), np.float32))
  with pytest.raises(LcdError, match="NaN"):
    idx.add(np.full((1, D), np.nan, np.float32))
  idx.add(_unit(3))
  with pytest.raises(LcdError, match="k=0"):
    idx.search(_unit(1), 0)
  with pytest.raises(LcdError, match="max_id"):
    idx.search(_unit(2), 1, max_id=np.array([1, 2, 3]))
  with pytest.raises(LcdError, match="dtype"):
    ExactIndex(D, dtype="bfloat16")
  with pytest.raises(LcdError, match="backend"):
    make_index("annoy", D)
  with pytest.raises(LcdError, match="index state"):
    ExactIndex.from_state({"dim": D})


def test_missing_faiss_is_a_clear_error(monkeypatch):
  import builtins
  real_import = builtins.__import__

  def no_faiss(name, *a, **kw):
    if name == "faiss":
      raise ImportError("No module named 'faiss'")
    return real_import(name, *a, **kw)

  monkeypatch.setattr(builtins, "__import__", no_faiss)
  with pytest.raises(LcdError, match=r"pip install 'lcd_jax\[faiss\]'"):
    make_index("faiss", D)


def test_faiss_matches_exact():
  pytest.importorskip("faiss", reason="optional extra lcd_jax[faiss] not installed")
  db, q = _unit(300, seed=12), _unit(7, seed=13)
  f = make_index("faiss", D)
  assert isinstance(f, FaissIndex)
  f.add(db[:100])
  f.add(db[100:])
  _check(f, db, q, 5)
  _check(f, db, q, 5, max_id=np.array([0, 2, 50, 99, 100, 299, -1]))
  _check(f, db, q, 3, max_id=40)
  back = index_from_state(f.state())
  assert isinstance(back, FaissIndex) and len(back) == 300
  np.testing.assert_array_equal(back.search(q, 4)[1], f.search(q, 4)[1])


def test_two_step_group_selection_equals_one_top_k_ties_included():
  import jax
  import jax.numpy as jnp
  rng = np.random.default_rng(14)
  gmin = rng.integers(0, 6, (5, 512)).astype(np.int32)          # many exact ties
  gmin[0, :] = 999                                              # all masked (the far value)
  gmin[1, 100:] = 999                                           # fewer eligible than blocks
  for probe in (1, 7, 16):
    got = np.asarray(jax.jit(lambda d: index_hamming._nearest_groups(d, probe))(jnp.asarray(gmin)))
    want = np.asarray(jax.lax.top_k(-jnp.asarray(gmin, jnp.float32), probe)[1])
    np.testing.assert_array_equal(np.sort(got, axis=1), np.sort(want, axis=1))


def _revisits(db, n, cos, seed):
  rng = np.random.default_rng(seed)
  src = rng.integers(0, len(db), n)
  q = db[src] + np.sqrt(1 / cos ** 2 - 1) / np.sqrt(db.shape[1]) * rng.standard_normal((n, db.shape[1]))
  return (q / np.linalg.norm(q, axis=1, keepdims=True)).astype(np.float32), src


def test_hamming_codes_are_simhash():
  from lcd_jax.index import sign_codes, sign_projection
  proj = sign_projection(D, 64, seed=3)
  assert proj.shape == (D, 64) and proj.dtype == np.float32
  np.testing.assert_allclose(proj[:, :D].T @ proj[:, :D], np.eye(D), atol=1e-5)   # orthonormal blocks
  z = _unit(50, seed=15)
  c = sign_codes(z, proj)
  assert c.shape == (50, 2) and c.dtype == np.uint32
  bits = np.unpackbits(c.view(np.uint8), axis=1, bitorder="little").astype(bool)
  np.testing.assert_array_equal(bits, z @ proj > 0)


def test_hamming_shortlist_is_the_nearest_in_hamming_distance():
  """The shortlist holds exactly the rows nearest in Hamming distance (two-step selection, chunks)."""
  from lcd_jax.index import HammingIndex, sign_codes
  db, q = _unit(3000, seed=16), _unit(5, seed=17)
  idx = HammingIndex(D, bits=64, coarse_bits=64, shortlist=20, probe=21, chunk=1024)   # 3 chunks, 32 groups each
  idx.add(db)
  idx._sync()
  mx = np.array([2999, 2999, 1500, 40, 10])
  cand = idx._shortlist(sign_codes(q, idx._proj), mx, 20)
  cq, cd = sign_codes(q, idx._proj), sign_codes(db, idx._proj)
  dist = np.unpackbits((cq[:, None, :] ^ cd[None]).view(np.uint8), axis=2).sum(2)
  for r in range(len(q)):
    d = np.where(np.arange(len(db)) <= mx[r], dist[r], 10 ** 6)
    got = cand[r][cand[r] >= 0]
    assert len(got) == min(20, mx[r] + 1) and len(set(got)) == len(got) and (got <= mx[r]).all()
    cutoff = np.sort(d)[len(got) - 1]
    assert (d[got] <= cutoff).all()                            # the nearest ones, up to ties at the cutoff


def test_hamming_index_recall_exact_scores_and_max_id():
  from lcd_jax.index import HammingIndex
  d = 64
  db = _unit(4000, d=d, seed=18)
  idx = make_index("hamming", d, bits=128, shortlist=32, chunk=2048)
  assert isinstance(idx, HammingIndex)
  for part in np.split(db, [1, 700, 2048, 2049]):
    idx.add(part)
  q, src = _revisits(db, 64, 0.8, seed=19)
  s, i = idx.search(q, 5)
  bs, bi = _brute(db, q, 5)
  assert np.mean(i[:, 0] == bi[:, 0]) >= 0.98                  # revisits: the source row is found
  assert np.mean(i[:, 0] == src) >= 0.98
  found = i >= 0
  np.testing.assert_allclose(s[found], np.einsum("qd,qkd->qk", q, db[np.where(found, i, 0)])[found], atol=1e-5)
  assert (np.diff(s, axis=1) <= 0).all()
  s2, i2 = idx.search(q[:3], 4, max_id=np.array([0, 5, 3999]))  # bounds hold; small windows are exact
  assert i2[0, 0] == 0 and (i2[0, 1:] == -1).all() and np.isneginf(s2[0, 1:]).all()
  np.testing.assert_array_equal(i2[1], _brute(db, q[1:2], 4, max_id=5)[1][0])
  s3, i3 = idx.search(q[:2], 3, max_id=-1)                     # nothing eligible
  assert (i3 == -1).all() and np.isneginf(s3).all()
  rq = _unit(64, d=d, seed=20)                                 # unrelated queries: approximate
  ri = idx.search(rq, 1)[1][:, 0]
  assert np.mean(ri == _brute(db, rq, 1)[1][:, 0]) >= 0.3


def test_hamming_add_one_search_one_and_state(tmp_path):
  from lcd_jax.index import HammingIndex
  db = _unit(300, seed=21)
  idx = HammingIndex(D, bits=64, shortlist=300)                # shortlist >= n: exact
  for n in range(1, 301):
    idx.add(db[n - 1])
    if n % 37 == 0 or n in (1, 2, 256, 257):
      _check(idx, db[:n], db[n - 1:n] * 0.9 + _unit(1, seed=n) * 0.1, 3, max_id=max(n - 5, -1))
  path = tmp_path / "h.npz"
  np.savez(path, **idx.state())
  with np.load(path) as z:
    back = index_from_state(dict(z))
  assert isinstance(back, HammingIndex) and len(back) == 300 and back.bits == 64
  q = _unit(4, seed=22)
  np.testing.assert_array_equal(back.search(q, 5)[1], idx.search(q, 5)[1])
  assert idx.nbytes == 300 * (4 * D + 8)
  with pytest.raises(LcdError, match="bits"):
    HammingIndex(D, bits=48)


def test_bit_parallel_popcount_sum():
  import jax.numpy as jnp
  rng = np.random.default_rng(23)
  for n_words in (1, 2, 3, 8, 33):
    w = rng.integers(0, 2 ** 32, (n_words, 5, 7), dtype=np.uint32)
    w[:, 0] = 0xFFFFFFFF                                        # every bit set: the largest sums
    got = index_hamming._popcount_sum([jnp.asarray(a) for a in w])
    want = np.unpackbits(w.view(np.uint8).reshape(n_words, 5, 7, 4), axis=3).sum(axis=(0, 3))
    np.testing.assert_array_equal(np.asarray(got), want)
    assert got.dtype == jnp.int32



def test_query_sign_codes_in_xla_equal_numpy():
  from lcd_jax.index.hamming import _sign_codes_device, sign_codes, sign_projection
  proj = sign_projection(D, 96, seed=3)
  z = _unit(300, seed=31)
  np.testing.assert_array_equal(np.asarray(_sign_codes_device(z, proj)), sign_codes(z, proj))
