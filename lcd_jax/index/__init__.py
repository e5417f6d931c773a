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

One module per backend (exact.py, hamming.py, faiss_index.py) over common.py's helpers.
"""


from __future__ import annotations

from lcd_jax.errors import LcdError, require
from lcd_jax.index.common import BACKENDS, DTYPES, default_chunk, default_mesh, device_mesh, to_host  # noqa: F401
from lcd_jax.index.exact import ExactIndex, dequantize, quantize  # noqa: F401
from lcd_jax.index.faiss_index import FaissIndex, import_faiss  # noqa: F401
from lcd_jax.index.hamming import HammingIndex, sign_codes, sign_projection  # noqa: F401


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
