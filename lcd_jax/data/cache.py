"""Decoded image sequences cached as one .npz, so a 4000-image folder decodes once.

The cache lives in `$LCD_CACHE` (default `~/.cache/lcd_jax`); `LCD_CACHE=off`
disables it. A file's key hashes the image paths, their mtimes and byte sizes
and the target size, so editing, adding or removing an image rebuilds it.
A corrupt or unreadable cache file is ignored and rebuilt; a cache folder that
cannot be written only costs the speed-up.
"""

from __future__ import annotations

import hashlib
import os
import sys
import warnings
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from tqdm import tqdm

from lcd_jax import io_utils
from lcd_jax.data import images as image_io
from lcd_jax.errors import LcdError, require

CACHE_VERSION = 1  # bump when the decoding or the file layout changes
_DISABLED = ("off", "0", "none", "false", "no")


def cache_dir() -> str | None:
  """The cache folder, or None when caching is off."""
  value = os.environ.get("LCD_CACHE")
  if value is not None and value.strip().lower() in _DISABLED:
    return None
  return os.path.expanduser(value) if value else os.path.join(os.path.expanduser("~"), ".cache", "lcd_jax")


def cache_key(paths: list[str], size: tuple[int, int] | None) -> str:
  """Hash of (absolute paths, mtimes, byte sizes, target size, version)."""
  h = hashlib.sha256(f"v{CACHE_VERSION};size={size}".encode())
  for p in paths:
    try:
      st = os.stat(p)
    except FileNotFoundError:
      raise LcdError(f"{p}: image not found; the folder changed while it was being read, list it again") from None
    h.update(f"\n{os.path.abspath(p)}\t{st.st_mtime_ns}\t{st.st_size}".encode())
  return h.hexdigest()[:32]


def read_images_cached(paths: list[str], size: tuple[int, int] | None = None,
                       desc: str = "decoding images") -> np.ndarray:
  """Decodes grey images -> (N, H, W) uint8, resized to size=(H, W) when given.

  With size None all images must share one size (else pass size=HxW).
  """
  paths = [os.fspath(p) for p in paths]
  require(len(paths) > 0, "no images to read; check the folder or the file pattern")
  size = None if size is None else (int(size[0]), int(size[1]))
  directory = cache_dir()
  cache_path = None
  if directory is not None:
    cache_path = os.path.join(directory, f"frames-{cache_key(paths, size)}.npz")
    frames = _read_cache(cache_path, len(paths), size)
    if frames is not None:
      return frames
  frames = decode_images(paths, size, desc=desc)
  if cache_path is not None:
    try:
      io_utils.atomic_save_npz(cache_path, frames=frames)
    except OSError as e:  # read-only home, full disk: loading still works, only slower next time
      warnings.warn(f"could not write the frame cache {cache_path} ({e}); set LCD_CACHE to a writable folder")
  return frames


def decode_images(paths: list[str], size: tuple[int, int] | None, desc: str = "decoding images") -> np.ndarray:
  """Decodes (and resizes) without the cache; threads overlap file I/O and decoding."""
  def one(p):
    im = image_io.read_grey(p)
    return im if size is None else image_io.resize(im, size)

  first = one(paths[0])
  # Filled in place: a list of frames plus np.stack would need twice the memory
  # (KITTI 00 at full size is 2 GB).
  out = np.empty((len(paths),) + first.shape, np.uint8)
  out[0] = first
  workers = max(1, min(8, os.cpu_count() or 1))
  pool = ThreadPoolExecutor(workers)
  try:
    bar = tqdm(pool.map(one, paths[1:]), total=len(paths), initial=1, desc=desc, unit="img",
               file=sys.stderr, disable=None, leave=False)
    for i, (p, im) in enumerate(zip(paths[1:], bar), start=1):
      if im.shape != first.shape:
        raise LcdError(f"{p}: image is {im.shape[0]}x{im.shape[1]} but {paths[0]} is "
                       f"{first.shape[0]}x{first.shape[1]}; pass size=HxW to resize all frames to one size")
      out[i] = im
  finally:
    # On an error (or Ctrl-C) do not decode the rest of a 4000-image folder first.
    pool.shutdown(wait=True, cancel_futures=True)
  return out


def clear_cache() -> int:
  """Deletes every cached frame file; returns how many were removed."""
  directory = cache_dir()
  if directory is None or not os.path.isdir(directory):
    return 0
  names = [n for n in os.listdir(directory) if n.startswith("frames-") and n.endswith(".npz")]
  for n in names:
    os.unlink(os.path.join(directory, n))
  return len(names)


def _read_cache(path: str, n: int, size: tuple[int, int] | None) -> np.ndarray | None:
  """The cached frames, or None when absent, corrupt or not what was asked for."""
  if not os.path.exists(path):
    return None
  try:
    with np.load(path, allow_pickle=False) as z:
      frames = z["frames"]
  except Exception:  # truncated / garbage file: rebuild (the write below replaces it atomically)
    return None
  ok = (frames.dtype == np.uint8 and frames.ndim == 3 and len(frames) == n
        and (size is None or frames.shape[1:] == size))
  return frames if ok else None
