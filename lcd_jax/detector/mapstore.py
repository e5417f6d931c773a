"""Save / load of a detector's whole map, so that a robot resumes where it stopped.

One `.npz` file (no pickles): a JSON header (format, version, config, model
fingerprint, streaming state) and the arrays: Data(L) descriptors and frame ids
of every frame, key-frame indices and their Data(H) features, the reference
descriptor, the frames kept for geometric verification and the motion masker's
previous frame. Data(H) is saved in the index's storage dtype (int8 rows with their
scales by default: version 2; version 1 maps held float32 and still load). Written
with `lcd_jax.io_utils.atomic_save_npz` (temp file + os.replace), so a crash during
a save leaves the previous map intact.
"""

from __future__ import annotations

import json
import os

import numpy as np

from lcd_jax import io_utils
from lcd_jax.errors import LcdError, require

FORMAT = "lcd_jax.detector_map"
VERSION = 2
READABLE_VERSIONS = (1, 2)


def save_map(detector, path: str) -> None:
  """Writes `detector`'s map and streaming state to `path` atomically."""
  from lcd_jax.detector.masking import MotionMasker
  d = detector
  d._flush()   # the last add()'s frame, if not yet stored
  header = {
      "format": FORMAT, "version": VERSION,
      "config": d.config.to_dict(),
      "fingerprint": d.encoder.fingerprint(),
      "input_size": list(d.encoder.input_size),
      "dims": list(d.encoder.dims),
      "n_frames": d._low.n, "n_keyframes": d.n_keyframes, "n_pending": len(d._pending),
      "ref_pending": bool(d._ref_pending), "streak": int(d._streak), "n_queries": int(d._n_queries),
      "last_query": None if d._last_query is None else [int(v) for v in d._last_query],
  }
  arrays = {
      "low": d._low.view, "t": d._t.view, "keyframes": d._kf.view,
      "ref": np.zeros(0, np.float32) if d._ref is None else d._ref,
  }
  high = d._high_index.state()
  arrays["high"] = high["vectors"]
  if "scales" in high:
    arrays["high_scales"] = high["scales"]
  if d._mu is not None:
    arrays["mu_low"], arrays["mu_high"] = d._mu
  if d._pending:   # warm-up frames not yet in the map (raw features)
    arrays["pending_low"] = np.stack([p[0] for p in d._pending])
    arrays["pending_high"] = np.stack([p[1] for p in d._pending])
    arrays["pending_t"] = np.array([p[2] for p in d._pending], np.int64)
    arrays["pending_keyframe"] = np.array([-1 if p[4] is None else int(p[4]) for p in d._pending], np.int8)
    if d._pending[0][3] is not None:
      arrays["pending_images"] = np.stack([p[3] for p in d._pending])
  if d._images and all(im is not None for im in d._images):
    arrays["images"] = np.stack(d._images)
  for key, history in (("rows_sequence", d._rows[True]), ("rows_queries", d._rows[False])):
    if history:   # mode = sequence: the last queries' rows, so a resumed stream scores as an unbroken one
      arrays[key] = np.concatenate(history).astype(np.float32)
      arrays[key + "_lengths"] = np.array([len(r) for r in history], np.int64)
  prev = getattr(d.masker, "_prev", None) if isinstance(d.masker, MotionMasker) else None
  if prev is not None:
    arrays["motion_prev"] = prev
  io_utils.atomic_save_npz(path, header=np.array(json.dumps(header)), **arrays)


def read_header(path: str) -> dict:
  with _open(path) as z:
    return _header(z, path)


def _open(path: str):
  return io_utils.open_npz(path, missing="no such map file; pass a file written by --save-map / LoopDetector.save",
                           unreadable="not a readable map file", fix="save the map again")


def _header(z, path: str) -> dict:
  try:
    header = json.loads(str(z["header"]))
  except Exception:
    raise LcdError(f"{path}: not a detector map (no readable header); pass a file written by --save-map") from None
  require(header.get("format") == FORMAT, f"{path}: not a detector map (format {header.get('format')!r})")
  require(header.get("version") in READABLE_VERSIONS,
          f"{path}: map format version {header.get('version')} is not one of {READABLE_VERSIONS}; rebuild the map")
  return header


def load_map(path: str, model, *, masker=None, config_overrides: dict | None = None):
  """A `LoopDetector` holding the map saved at `path`; `model` must be the one that built it.

  config_overrides: e.g. {"alpha": 0.85} to change thresholds on resume."""
  from lcd_jax.config_utils import apply_overrides
  from lcd_jax.detector.detector import LoopDetector
  from lcd_jax.detector.encoder import FeatureEncoder
  from lcd_jax.detector.masking import MotionMasker
  import ml_collections
  with _open(path) as z:
    header = _header(z, path)
    try:
      arrays = {k: np.asarray(z[k]) for k in z.files if k != "header"}
    except Exception as e:
      raise LcdError(f"{path}: the map file is truncated or corrupt ({type(e).__name__}); "
                     "restore it from a backup or rebuild the map") from None
  config = ml_collections.ConfigDict(header["config"])
  if config_overrides:
    config = apply_overrides(config, config_overrides)
  encoder = model if isinstance(model, FeatureEncoder) else FeatureEncoder(model)
  require(list(encoder.input_size) == header["input_size"] and list(encoder.dims) == header["dims"],
          f"{path}: the map was built by a model with input {header['input_size']} and features "
          f"{header['dims']}, not {list(encoder.input_size)} / {list(encoder.dims)}; pass the workdir that built it")
  require(encoder.fingerprint() == header["fingerprint"],
          f"{path}: the map was built by a different model (parameters differ); pass the workdir that built it")
  det = LoopDetector(config, encoder, masker=masker)
  n, k = int(header["n_frames"]), int(header["n_keyframes"])
  low, t, kf, high = arrays["low"], arrays["t"], arrays["keyframes"], arrays["high"]
  require(low.shape[0] == n and t.shape == (n,) and kf.shape == (k,) and high.shape[0] == k,
          f"{path}: the map's arrays disagree with its header (corrupt file); rebuild the map")
  det._low.extend(low)
  det._t.extend(t)
  det._kf.extend(kf)
  if k:
    _restore_high(det._high_index, high, arrays.get("high_scales"), path)
  if det._low_index is not None and n:
    det._low_index.add(low)
  for key, in_sequence in (("rows_sequence", True), ("rows_queries", False)):
    if key in arrays:
      ends = np.cumsum(arrays[key + "_lengths"])
      det._rows[in_sequence] = [np.asarray(r, np.float32) for r in np.split(arrays[key], ends[:-1])]
  if det.config.geometric.enabled:   # a map saved without frames resumes with its loops unverified
    det._images = list(arrays["images"]) if "images" in arrays else [None] * n
  if "mu_low" in arrays:
    det.set_center(arrays["mu_low"], arrays["mu_high"])
  for i in range(int(header.get("n_pending", 0))):
    kf = int(arrays["pending_keyframe"][i])
    det._pending.append((arrays["pending_low"][i], arrays["pending_high"][i], int(arrays["pending_t"][i]),
                         arrays["pending_images"][i] if "pending_images" in arrays else None,
                         None if kf < 0 else bool(kf)))
  det._ref = arrays["ref"] if arrays["ref"].size else None
  det._ref_pending = bool(header["ref_pending"])
  det._streak = int(header["streak"])
  det._n_queries = int(header["n_queries"])
  det._last_query = None if header["last_query"] is None else tuple(header["last_query"])
  if "motion_prev" in arrays and isinstance(det.masker, MotionMasker):
    det.masker._prev = arrays["motion_prev"]
  return det


def _restore_high(index, high: np.ndarray, scales, path: str) -> None:
  """Data(H) back into the detector's index: bit for bit when the index stores the saved dtype,
  else (a backend or dtype override on resume) from the dequantised float32 rows."""
  from lcd_jax.index import ExactIndex, dequantize
  require(high.dtype != np.int8 or (scales is not None and scales.shape == (len(high),)),
          f"{path}: the map's int8 Data(H) has no per-row scales (corrupt file); rebuild the map")
  if isinstance(index, ExactIndex) and high.dtype == np.dtype(index.dtype):
    index.add_stored(high, scales)
  else:
    index.add(dequantize(high, scales))
