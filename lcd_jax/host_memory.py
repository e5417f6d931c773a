"""Keeps freed host memory in the process (glibc malloc), so XLA's buffers are not faulted in anew.

XLA:CPU allocates each run's temporary buffers with malloc and frees them after it. glibc's
defaults give allocations of more than a few MB their own mmap (and return them on free), and
threads other than the main one their own arenas, which shrink when freed; so every train step
touched ~85 MB of fresh pages: ~21,000 page faults and 32 ms of kernel time in a 141 ms step
(one device, batch 16, 96x336). Three `mallopt` settings keep that memory for reuse: one arena,
no mmap below 1 GiB, no trimming of the heap. Measured: 141 -> 115 ms per step, 0 faults.

The cost is that the process keeps its peak heap (it is reused, not returned to the system).
The CLI calls `keep_freed_memory()` before JAX starts (LCD_KEEP_FREED_MEMORY=0 leaves malloc
alone); library users can call it themselves, as early as possible: threads started before it
keep their own arenas.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os

from lcd_jax.errors import require

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD, _M_ARENA_MAX = -1, -3, -8
_SETTINGS = ((_M_ARENA_MAX, 1), (_M_MMAP_THRESHOLD, 1 << 30), (_M_TRIM_THRESHOLD, (1 << 31) - 1))


def keep_freed_memory(environ=None) -> bool:
  """Applies the settings above if the C library is glibc; returns whether it did."""
  env = os.environ if environ is None else environ
  flag = env.get("LCD_KEEP_FREED_MEMORY", "1").strip()
  require(flag in ("0", "1"), f"LCD_KEEP_FREED_MEMORY={flag!r}: set 1 (default) or 0 (leave malloc alone)")
  if flag == "0":
    return False
  try:
    libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    mallopt = libc.mallopt
  except (OSError, AttributeError):   # not glibc (macOS, musl without mallopt): nothing to do
    return False
  mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
  return all(mallopt(param, value) == 1 for param, value in _SETTINGS)
