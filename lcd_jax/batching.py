"""Fixed-size batches: run a jitted function over any number of items with one compile."""

from __future__ import annotations

import jax
import numpy as np

from lcd_jax.errors import require


def batched(fn, items: np.ndarray, batch_size: int, what: str = "images"):
  """fn over `items` in batches of `batch_size` (the last one zero-padded, the padding dropped from
  every output leaf), concatenated on the host. Fewer items than a batch run unpadded."""
  n = len(items)
  require(n > 0, f"no {what} to encode (empty sequence)")
  outs = []
  for start in range(0, n, batch_size):
    chunk = items[start:start + batch_size]
    pad = batch_size - len(chunk) if n > batch_size else 0
    if pad:
      chunk = np.concatenate([chunk, np.zeros((pad,) + chunk.shape[1:], chunk.dtype)])
    out = jax.device_get(fn(chunk))
    outs.append(jax.tree.map(lambda a: a[:len(a) - pad] if pad else a, out))
  return jax.tree.map(lambda *a: np.concatenate(a), *outs)
