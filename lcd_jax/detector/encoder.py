"""The detector's view of a model: (low, high) features of grey frames, batch 1 or batched."""

from __future__ import annotations

import hashlib

import jax
import numpy as np

from lcd_jax import api
from lcd_jax.batching import batched
from lcd_jax.data import images as image_io
from lcd_jax.errors import LcdError, require
from lcd_jax.eval import shifts
from lcd_jax.index import to_host


class FeatureEncoder:
  """Wraps `lcd_jax.api.Model`, or `(module, variables)` / `(module, variables, input_size)`.

  `low` = the descriptor of Data(L) (`features(...)["low"]`), `high` = the
  pre-bottleneck maps of Data(H) (`features(...)["high"]`), both L2-normalised.
  For a bare module the input size comes from the tuple or `module.input_size`.
  """

  def __init__(self, model, input_size=None):
    if isinstance(model, api.Model):
      module, variables, size = model.module, model.variables, model.input_size
    elif isinstance(model, (tuple, list)) and len(model) in (2, 3):
      module, variables = model[0], model[1]
      size = model[2] if len(model) == 3 else (input_size or getattr(module, "input_size", None))
    else:
      raise LcdError("LoopDetector model: pass lcd_jax.api.load(WORKDIR) or a (module, variables) pair")
    require(size is not None, "LoopDetector model: give (module, variables, (H, W)); the module has no input_size")
    require(hasattr(module, "features"), f"LoopDetector model: {type(module).__name__} has no features() method")
    # On the device once: numpy parameters would be copied in on every one-frame call (~70 us).
    self.module, self.variables = module, jax.device_put(variables)
    self.input_size = tuple(int(v) for v in size)
    # The parameters are constants of the compiled program, not arguments: XLA then folds the
    # kernels' per-call re-layouts away and the call has one argument: one frame 1.27 -> 1.16 ms.
    self._fn = jax.jit(lambda x: api.features(module, self.variables, x))
    self._dims = None

  @property
  def dims(self) -> tuple[int, int]:
    """(D_low, D_high)."""
    if self._dims is None:
      low, high = self.one(np.zeros(self.input_size, np.uint8))
      self._dims = (low.shape[0], high.shape[0])
    return self._dims

  def fingerprint(self) -> str:
    """A hash of the parameters and input size: a saved map only loads with the model that built it."""
    h = hashlib.sha1(repr((type(self.module).__name__, self.input_size)).encode())
    for path, leaf in sorted(jax.tree_util.tree_flatten_with_path(self.variables)[0], key=lambda kv: str(kv[0])):
      a = np.asarray(leaf)
      h.update(str(path).encode())
      h.update(str(a.shape).encode())
      h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()

  def start(self, image_HxW: np.ndarray) -> tuple[jax.Array, jax.Array]:
    """Dispatches one grey frame's encoding (any size: resized to the model's input) without
    waiting for it: (low (1, D), high (1, F)) device arrays, ready once computed."""
    x = image_io.resize(np.asarray(image_HxW, np.uint8), self.input_size)[None]
    out = self._fn(x)
    return out["low"], out["high"]

  def one(self, image_HxW: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(low_D, high_F) of one grey frame (any size: resized to the model's input)."""
    low, high = to_host(*self.start(image_HxW))
    return np.array(low[0], np.float32), np.array(high[0], np.float32)

  def many(self, images_NxHxW: np.ndarray, batch_size: int = 128) -> tuple[np.ndarray, np.ndarray]:
    """(low_NxD, high_NxF), in fixed-size batches (the last padded) so it compiles once."""
    images = image_io.resize(np.asarray(images_NxHxW, np.uint8), self.input_size)
    out = batched(self._fn, images, batch_size, what="frames")
    return np.asarray(out["low"], np.float32), np.asarray(out["high"], np.float32)

  def shifted(self, image_HxW: np.ndarray, params: shifts.ShiftParams) -> np.ndarray | None:
    """(K, D_low) descriptors of one frame slid sideways by each of `params.offsets` (None when off)."""
    copies = [x for _, x in shifts.shifted_copies(np.asarray(image_HxW, np.uint8), params)]
    if not copies:
      return None
    x = image_io.resize(np.stack(copies), self.input_size)
    low, = to_host(self._fn(x)["low"])   # one batch of K frames: compiled once
    return np.array(low, np.float32)

  def many_shifted(self, images_NxHxW: np.ndarray, params: shifts.ShiftParams,
                   batch_size: int = 128) -> np.ndarray | None:
    """(N, K, D_low) descriptors of each frame slid sideways by each of `params.offsets` (None when off)."""
    lows = [self.many(x, batch_size)[0] for _, x in shifts.shifted_copies(np.asarray(images_NxHxW, np.uint8), params)]
    return np.stack(lows, axis=1) if lows else None
