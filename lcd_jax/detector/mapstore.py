"""Save / load of a detector's whole map, so that a robot resumes where it stopped.

One `.npz` file (no pickles) holding a `DetectorState` (state.py) as it is: a JSON header
(format, version, config, model fingerprint, the state's scalars) and the arrays: Data(L)
descriptors and frame ids of every frame, key-frame indices and their Data(H) features, the
reference descriptor, warm-up frames, the last queries' sequence rows, the last frames' changes
(which pick the sequence length), the frames kept for
geometric verification and the motion masker's previous frame. `to_arrays` / `from_arrays`
are the state <-> file mapping. Data(H) is saved in the index's storage dtype (int8 rows with their
scales by default: version 2; version 1 maps held float32 and still load). While a reference is
pending, the reference slot holds the last key frame's descriptor (version 3); earlier maps held
the previous reference there, and load with the key frame's Data(L) row instead (exact for
`keyframe_feature = low`). Version 4 adds every frame's word vector, the word vocabulary and the
agreement counts of the word row (word_row.py); earlier maps load without a word row. Version 5
adds the running sums of the cross-traversal queries (`state.query_mean`). Written
with `lcd_jax.io_utils.atomic_save_npz` (temp file + os.replace), so a crash during
a save leaves the previous map intact.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np

from lcd_jax import io_utils
from lcd_jax.detector import state as det_state
from lcd_jax.errors import LcdError, require
from lcd_jax.index import dequantize, quantize

FORMAT = "lcd_jax.detector_map"
VERSION = 5
READABLE_VERSIONS = (1, 2, 3, 4, 5)


def write_map(path: str, header: dict, arrays: dict) -> None:
  """Writes a map (JSON-able header fields, numpy arrays: `to_arrays` and the detector's own) atomically."""
  io_utils.atomic_save_npz(path, header=np.array(json.dumps({"format": FORMAT, "version": VERSION, **header})),
                           **arrays)


def read_map(path: str) -> tuple[dict, dict]:
  """(header, arrays) of a map file, checked for format and version; one-line errors otherwise."""
  with _open(path) as z:
    header = _header(z, path)
    try:
      arrays = {k: np.asarray(z[k]) for k in z.files if k != "header"}
    except Exception as e:
      raise LcdError(f"{path}: the map file is truncated or corrupt ({type(e).__name__}); "
                     "restore it from a backup or rebuild the map") from None
  return header, arrays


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


def to_arrays(state: det_state.DetectorState) -> tuple[dict, dict]:
  """The state as (JSON-able header fields, numpy arrays): what the map file holds besides the
  config, the model's fingerprint and the masker's state."""
  header = {"n_frames": state.low.n, "n_keyframes": state.keyframes.n, "n_pending": len(state.pending),
            "ref_pending": bool(state.ref_pending), "streak": int(state.streak), "n_queries": int(state.n_queries),
            "last_query": None if state.last_query is None else [int(v) for v in state.last_query],
            "change_1": list(state.change_1), "change_lag": list(state.change_lag),
            "agreement": list(state.agreement), "query_agreement": list(state.query_agreement),
            "query_count": 0 if state.query_sums is None else int(state.query_sums[2])}
  arrays = {"low": state.low.view, "t": state.t.view, "keyframes": state.keyframes.view,
            "ref": np.zeros(0, np.float32) if state.ref is None else state.ref, "high": state.high.view}
  if state.high_scales is not None:
    arrays["high_scales"] = state.high_scales.view
  if state.words is not None:
    arrays["words"] = state.words.view
  if state.mu is not None:
    arrays["mu_low"], arrays["mu_high"] = state.mu
  if state.query_sums is not None:
    arrays["query_sum_low"], arrays["query_sum_high"] = state.query_sums[:2]
  if state.pending:
    arrays["pending_low"] = np.stack([p.low for p in state.pending])
    arrays["pending_high"] = np.stack([p.high for p in state.pending])
    arrays["pending_t"] = np.array([p.t for p in state.pending], np.int64)
    arrays["pending_keyframe"] = np.array([-1 if p.keyframe is None else int(p.keyframe) for p in state.pending], np.int8)
    if state.pending[0].image is not None:
      arrays["pending_images"] = np.stack([p.image for p in state.pending])
    if state.words is not None:
      zero = np.zeros(state.words.buffer.shape[1], np.float32)
      arrays["pending_words"] = np.stack([zero if p.words is None else p.words for p in state.pending])
  images = state.images.view
  if len(images) and all(im is not None for im in images):
    arrays["images"] = np.stack(list(images))
  for key, history in (("rows_sequence", state.history), ("rows_queries", state.query_history)):
    if history:   # mode = sequence: the last queries' rows, so a resumed stream scores as an unbroken one
      arrays[key] = np.concatenate(history).astype(np.float32)
      arrays[key + "_lengths"] = np.array([len(r) for r in history], np.int64)
  return header, arrays


def from_arrays(params: det_state.DetectorParams, header: dict, arrays: dict, path: str, d_low: int,
                d_high: int, n_words: int = 0) -> det_state.DetectorState:
  """Inverse of `to_arrays` (Data(H) re-stored when the params' dtype differs from the file's);
  n_words: the detector's vocabulary size (0: the map's word vectors, if any, are not used)."""
  n, k = int(header["n_frames"]), int(header["n_keyframes"])
  low, t, kf, high = arrays["low"], arrays["t"], arrays["keyframes"], arrays["high"]
  require(low.shape[0] == n and t.shape == (n,) and kf.shape == (k,) and high.shape[0] == k,
          f"{path}: the map's arrays disagree with its header (corrupt file); rebuild the map")
  d_h = d_low if params.data_h == "low" else d_high
  require(low.ndim == 2 and low.shape[1] == d_low and high.ndim == 2 and high.shape[1] == d_h,
          f"{path}: the map holds Data(L) / Data(H) rows of widths {low.shape[1:]} / {high.shape[1:]}, not "
          f"{d_low} / {d_h} (data_h={params.data_h}); load it with the data_h it was built with")
  scales = arrays.get("high_scales")
  require(high.dtype != np.int8 or (scales is not None and scales.shape == (len(high),)),
          f"{path}: the map's int8 Data(H) has no per-row scales (corrupt file); rebuild the map")
  if high.dtype != np.dtype(params.high_dtype):
    high, scales = quantize(dequantize(high, scales if high.dtype == np.int8 else None), params.high_dtype)
  words = arrays.get("words") if n_words else None
  require(not n_words or words is not None, f"{path}: the map has a word vocabulary but no word vectors "
                                            "(corrupt file); rebuild the map")
  require(words is None or words.shape == (n, n_words),
          f"{path}: the map's word vectors {words.shape if words is not None else None} disagree with its "
          f"{n} frames and {n_words} words (corrupt file); rebuild the map")
  state = det_state.empty(params, d_low, d_high, n_words=n_words if words is not None else 0)
  images = list(arrays["images"]) if (params.geometric and "images" in arrays) else [None] * n
  histories = {}
  for key, name in (("rows_sequence", "history"), ("rows_queries", "query_history")):
    if key in arrays:
      ends = np.cumsum(arrays[key + "_lengths"])
      histories[name] = tuple(np.asarray(r, np.float32) for r in np.split(arrays[key], ends[:-1]))
  pending = tuple(
      det_state.Pending(arrays["pending_low"][i], arrays["pending_high"][i], int(arrays["pending_t"][i]),
              arrays["pending_images"][i] if "pending_images" in arrays else None,
              None if int(arrays["pending_keyframe"][i]) < 0 else bool(arrays["pending_keyframe"][i]),
              arrays["pending_words"][i] if (words is not None and "pending_words" in arrays) else None)
      for i in range(int(header.get("n_pending", 0))))
  state = dataclasses.replace(
      state, low=state.low.extend(low), t=state.t.extend(t), keyframes=state.keyframes.extend(kf),
      images=state.images.extend(images), high=state.high.extend(high),
      high_scales=None if state.high_scales is None else state.high_scales.extend(scales),
      ref=arrays["ref"] if arrays["ref"].size else None, ref_pending=bool(header["ref_pending"]),
      streak=int(header["streak"]), n_queries=int(header["n_queries"]),
      last_query=None if header["last_query"] is None else tuple(header["last_query"]), pending=pending,
      change_1=tuple(float(v) for v in header.get("change_1", ())),   # absent from maps of fixed-length configs
      change_lag=tuple(float(v) for v in header.get("change_lag", ())),
      agreement=tuple(int(v) for v in header.get("agreement", (0, 0))),
      query_agreement=tuple(int(v) for v in header.get("query_agreement", (0, 0))), **histories)
  if words is not None:
    state = dataclasses.replace(state, words=state.words.extend(words))
  if "mu_low" in arrays:
    state = det_state.with_center(state, arrays["mu_low"], arrays["mu_high"])
  if "query_sum_low" in arrays:
    require(arrays["query_sum_low"].shape == (d_low,) and arrays["query_sum_high"].shape == (d_high,),
            f"{path}: the map's query sums disagree with the model's feature sizes (corrupt file); rebuild the map")
    state = dataclasses.replace(state, query_sums=(np.asarray(arrays["query_sum_low"], np.float64),
                                                   np.asarray(arrays["query_sum_high"], np.float64),
                                                   int(header.get("query_count", 0))))
  if header.get("version", VERSION) < 3 and state.ref_pending and k and params.keyframe_feature == "low":
    state = dataclasses.replace(state, ref=np.array(state.low.view[int(kf[-1])]))   # what version 3 keeps there
  return state
