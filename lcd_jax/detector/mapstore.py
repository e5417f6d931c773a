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

FORMAT = "lcd_jax.detector_map"   # what the file holds is `LoopDetector.state()`
VERSION = 2
READABLE_VERSIONS = (1, 2)


def write_map(path: str, header: dict, arrays: dict) -> None:
  """Writes a detector's state (`LoopDetector.state()`: JSON-able header, numpy arrays) atomically."""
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
