"""Atomic file writes: a crash leaves either the old file or the new one, never half of one."""

from __future__ import annotations

import io
import json
import os
import tempfile

import numpy as np

from lcd_jax.errors import LcdError, require


def atomic_write_with(path: str, write) -> None:
  """Runs `write(tmp_path)` on a temporary file beside `path`, then renames it into place; on any
  failure the temporary file is removed and `path` keeps its old contents."""
  directory = os.path.dirname(os.path.abspath(path))
  os.makedirs(directory, exist_ok=True)
  fd, tmp = tempfile.mkstemp(dir=directory, prefix="." + os.path.basename(path) + ".", suffix=".tmp")
  os.close(fd)
  try:
    write(tmp)
    os.replace(tmp, path)
  except BaseException:
    if os.path.exists(tmp):
      os.unlink(tmp)
    raise


def atomic_write_bytes(path: str, data: bytes) -> None:
  def write(tmp: str) -> None:
    with open(tmp, "wb") as f:
      f.write(data)
      f.flush()
      os.fsync(f.fileno())
  atomic_write_with(path, write)


def atomic_write_text(path: str, text: str) -> None:
  atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str, obj) -> None:
  atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=False) + "\n")


def atomic_save_npz(path: str, **arrays: np.ndarray) -> None:
  buf = io.BytesIO()
  np.savez(buf, **arrays)
  atomic_write_bytes(path, buf.getvalue())


def open_npz(path: str, *, missing: str = "file not found; pass the path of an existing .npz file",
             unreadable: str = "not a readable .npz file", fix: str = "re-create or re-download it"):
  """np.load of an .npz (no pickles); a missing or unreadable file raises LcdError naming it and the fix."""
  require(os.path.isfile(path), f"{path}: {missing}")
  try:
    return np.load(path, allow_pickle=False)
  except Exception as e:
    raise LcdError(f"{path}: {unreadable} ({type(e).__name__}); {fix}") from None


def save_figure(fig, path: str, dpi: int = 110) -> None:
  """Saves a matplotlib figure as PNG atomically and closes it."""
  import matplotlib.pyplot as plt
  buf = io.BytesIO()
  fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
  plt.close(fig)
  atomic_write_bytes(path, buf.getvalue())
