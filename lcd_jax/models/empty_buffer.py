"""Uninitialised arrays on XLA:CPU, for loops that write every element of their output.

JAX has no uninitialised array: on CPU `lax.empty` lowers to zeros, so a `fori_loop` that writes
every element of its carry (the fast convolutions' channel loops) first pays for zero-filling it,
one pass over memory per layer. With two devices sharing the memory bus that was ~7% of a train
step (`lcd bench`: 3.15-3.20x PyTorch with zeros, 3.20-3.49x without; experiments/perf_issue7.md).

`empty(like, shape)` is an XLA FFI call whose handler does nothing: XLA allocates the result's
buffer and leaves it as it is. The handler (the C below, 20 lines) is compiled once with the
system C compiler (`$CC`, else `cc`) against the FFI headers jaxlib ships
(`jax.ffi.include_dir()`), into `$LCD_CACHE/native` (default `~/.cache/lcd_jax/native`; a
temporary folder when the cache is off or read-only), keyed by the source, the jaxlib version and
the machine.

`LCD_EMPTY_BUFFERS` chooses: `1` (default) the handler where it can be built and registered,
else zeros (the same results, without the saving: no compiler, another OS, a GPU platform,
whose lowering always takes zeros); `0` zeros; `nan` NaN-filled arrays, for tests: a caller that
reads an element before writing it then shows NaN.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import threading

import jax

from lcd_jax.errors import LcdError

TARGET = "lcd_empty"
MODES = ("1", "0", "nan")

C_SOURCE = r"""
#include <stddef.h>
#include "xla/ffi/api/c_api.h"

/* The handler of the lcd_empty FFI target: its result keeps whatever its buffer holds. XLA calls
   it once with a metadata extension when it is registered, to learn the FFI version it was built
   against. */
XLA_FFI_Error* lcd_empty(XLA_FFI_CallFrame* frame) {
  for (XLA_FFI_Extension_Base* e = frame->extension_start; e != NULL; e = e->next) {
    if (e->type == XLA_FFI_Extension_Metadata) {
      XLA_FFI_Metadata* m = ((XLA_FFI_Metadata_Extension*)e)->metadata;
      m->api_version.struct_size = XLA_FFI_Api_Version_STRUCT_SIZE;
      m->api_version.extension_start = NULL;
      m->api_version.major_version = XLA_FFI_API_MAJOR;
      m->api_version.minor_version = XLA_FFI_API_MINOR;
      m->traits = 0;
    }
  }
  return NULL;
}
"""

_state: dict = {}   # "native": whether the handler is registered; "why": the reason when it is not
_lock = threading.Lock()


def mode() -> str:
  value = os.environ.get("LCD_EMPTY_BUFFERS", "1").strip().lower()
  if value not in MODES:
    raise LcdError(f"LCD_EMPTY_BUFFERS={value!r}: set 1 (default: uninitialised where possible), 0 (zeros) "
                   "or nan (NaN-filled, to test that every element is written)")
  return value


def _library_name() -> str:
  import jaxlib
  key = hashlib.sha256(f"{C_SOURCE}|{jaxlib.__version__}|{platform.machine()}|{sys.platform}".encode()).hexdigest()
  return f"{TARGET}-{key[:16]}.so"


def _build(path: str) -> None:
  """Compiles C_SOURCE into `path` (atomically: a finished library or none)."""
  cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
  if not cc:
    raise OSError("no C compiler (set CC, or install cc)")
  os.makedirs(os.path.dirname(path), exist_ok=True)
  with tempfile.TemporaryDirectory(dir=os.path.dirname(path)) as tmp:
    src, out = os.path.join(tmp, f"{TARGET}.c"), os.path.join(tmp, f"{TARGET}.so")
    with open(src, "w") as f:
      f.write(C_SOURCE)
    try:
      done = subprocess.run([cc, "-O2", "-shared", "-fPIC", "-I", jax.ffi.include_dir(), src, "-o", out],
                            capture_output=True, text=True, timeout=120)
    except (OSError, subprocess.SubprocessError) as e:
      raise OSError(f"{cc}: {e}") from None
    if done.returncode != 0:
      raise OSError(f"{cc} failed: {done.stderr.strip()[-400:]}")
    os.replace(out, path)


def _build_private():
  """A library for this process only (the loaded copy outlives its file)."""
  with tempfile.TemporaryDirectory(prefix="lcd_native_") as tmp:
    path = os.path.join(tmp, _library_name())
    _build(path)
    return ctypes.CDLL(path).lcd_empty


def _load_handler():
  """The compiled handler (a ctypes function), from the cache (rebuilt if it will not load), or
  built for this process where the cache is off or cannot be written."""
  from lcd_jax.data.cache import cache_dir
  root = cache_dir()
  if root is None:
    return _build_private()
  path = os.path.join(root, "native", _library_name())
  if os.path.exists(path):
    try:
      return ctypes.CDLL(path).lcd_empty
    except (OSError, AttributeError):   # truncated or foreign: build it again
      pass
  try:
    _build(path)
  except (PermissionError, FileExistsError, NotADirectoryError):   # a cache folder we cannot write
    return _build_private()
  return ctypes.CDLL(path).lcd_empty


def _register() -> None:
  try:
    if sys.platform not in ("linux", "darwin"):
      raise OSError(f"not built on {sys.platform}")
    jax.devices()    # the backend first: a registration made before it starts is checked only at its start
    handler = _load_handler()
    jax.ffi.register_ffi_target(TARGET, jax.ffi.pycapsule(handler), platform="cpu")
    _state.update(native=True, why=None, handler=handler)
  except Exception as e:   # any failure only costs the saving
    _state.update(native=False, why=f"{type(e).__name__}: {e}")


def native() -> bool:
  """Whether `empty` gives uninitialised arrays on CPU (builds and registers the handler on first use)."""
  if mode() != "1":
    return False
  with _lock:
    if "native" not in _state:
      _register()
  return _state["native"]


def describe() -> str:
  """One line for logs and benchmarks: what `empty` gives here."""
  if mode() == "0":
    return "zeros (LCD_EMPTY_BUFFERS=0)"
  if mode() == "nan":
    return "NaN-filled (LCD_EMPTY_BUFFERS=nan)"
  return "uninitialised on CPU" if native() else f"zeros ({_state['why']})"


def empty(like: jax.Array, shape, dtype=None) -> jax.Array:
  """An array of `shape` (dtype: like's) whose elements are unspecified: the caller writes every
  element before reading any. `like` places it (device, varying shard_map axes) as full_like does,
  and is the call's operand, so it is computed first: pass an array that is materialised anyway
  (a loop's input), not one XLA would fuse into its consumers (encoding's converted input batch:
  2% slower)."""
  dtype = like.dtype if dtype is None else dtype
  shape = tuple(int(d) for d in shape)
  zeros = lambda x: jax.lax.full_like(x, 0, dtype, shape)
  if mode() == "nan":
    return jax.lax.full_like(like, float("nan"), dtype, shape)
  if not native():
    return zeros(like)
  ffi = jax.ffi.ffi_call(TARGET, jax.ShapeDtypeStruct(shape, dtype), vmap_method="broadcast_all")
  varying = tuple(sorted(jax.typeof(like).manual_axis_type.varying))   # shard_map axes `like` varies over

  def call(x):   # the result varies as `like` does, as full_like's would
    return jax.lax.pcast(ffi(x), varying, to="varying") if varying else ffi(x)

  return jax.lax.platform_dependent(like, cpu=call, default=zeros)
