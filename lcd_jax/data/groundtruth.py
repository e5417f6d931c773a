"""Loop-closure ground-truth matrices from files: .mat (v5 and v7.3), .npy, .npz, .txt/.csv, images.

`G[i, j]` true means frame i shows the place of frame j. Matrices are returned
as stored (some files are symmetric, some lower-triangular); the metrics use
only the strictly lower triangle, see `lower_triangle` and PROTOCOL.md.

The variable holding the matrix is found automatically: the single 2-D
numeric array in the file (e.g. `groundTruthMatrixCityCentre` of the BoTW-LCD
files, `truth` of the FAB-MAP files). Pass `key=` when a file holds several.
"""

from __future__ import annotations

import os

import numpy as np

from lcd_jax.errors import LcdError, require

MATRIX_EXTENSIONS = (".mat", ".npy", ".npz", ".txt", ".csv")
IMAGE_EXTENSIONS = (".png", ".bmp", ".pgm", ".tif", ".tiff")
EXTENSIONS = MATRIX_EXTENSIONS + IMAGE_EXTENSIONS

# Grey value of a loop in ground-truth images; other nonzero greys mean "ignore".
IMAGE_LOOP_VALUE = 255


def load_matrix(path: str, n_frames: int | None = None, key: str | None = None) -> np.ndarray:
  """Reads a ground-truth file -> (N, N) bool. Nonzero = loop (for images: only 255)."""
  gt, _ = load_matrix_with_ignore(path, n_frames=n_frames, key=key)
  return gt


def load_matrix_with_ignore(path: str, n_frames: int | None = None,
                            key: str | None = None) -> tuple[np.ndarray, np.ndarray]:
  """Reads a ground-truth file -> (loop (N, N) bool, ignore (N, N) bool).

  `ignore` is only ever set by image files (nonzero grey other than 255); it is
  all False for the matrix formats.
  """
  path = os.fspath(path)
  require(os.path.isfile(path),
          f"{path}: ground-truth file not found; pass gt=FILE with an existing .mat/.npy/.npz/.txt/.csv/.png file")
  ext = os.path.splitext(path)[1].lower()
  require(ext in EXTENSIONS,
          f"{path}: unknown ground-truth extension {ext or '(none)'!r}; use one of {', '.join(EXTENSIONS)}")
  if ext in IMAGE_EXTENSIONS:
    raw = _read_image(path)
    loop, ignore = raw == IMAGE_LOOP_VALUE, (raw != 0) & (raw != IMAGE_LOOP_VALUE)
  else:
    raw = _READERS[ext](path, key)
    loop = raw != 0
    ignore = np.zeros_like(loop)
  _check_shape(path, loop.shape, n_frames)
  return loop, ignore


def lower_triangle(gt: np.ndarray) -> np.ndarray:
  """The strictly lower triangle (i > j), the only part the metrics use."""
  return np.tril(np.asarray(gt, bool), -1)


def query_rows(gt: np.ndarray) -> np.ndarray:
  """Indices of the query frames with a loop (a true entry below the diagonal)."""
  return np.flatnonzero(lower_triangle(gt).any(axis=1))


def interleave_hint(n_file: int, n_frames: int) -> str:
  """A fix for the common size mismatches of stereo (left/right interleaved) sequences."""
  if n_file == 2 * n_frames:
    return ("it looks like an original FAB-MAP file with left and right images interleaved: "
            "use fabmap:DIR, which takes the odd-numbered (left) frames and their rows")
  if 2 * n_file == n_frames:
    return ("it covers one camera of a left/right interleaved sequence: "
            "use fabmap:DIR (camera=left keeps the odd-numbered images)")
  return "pass the ground-truth file of this sequence"


def _check_shape(path: str, shape: tuple[int, ...], n_frames: int | None) -> None:
  require(len(shape) == 2 and shape[0] == shape[1],
          f"{path}: ground truth must be a square N x N matrix, got shape {shape}")
  if n_frames is not None and shape[0] != n_frames:
    raise LcdError(f"{path}: ground truth is {shape[0]}x{shape[1]} but the sequence has {n_frames} frames; "
                   + interleave_hint(shape[0], n_frames))


def _is_numeric(a) -> bool:
  return isinstance(a, np.ndarray) and (a.dtype.kind in "biuf")


_UNNAMED = ("array", "text")  # placeholder names of the single array in .npy / .txt files


def _pick(path: str, arrays: dict[str, np.ndarray], key: str | None) -> np.ndarray:
  """The single matrix among named arrays, or a one-line error."""
  if key is not None:
    require(key in arrays,
            f"{path}: no variable {key!r} (variables here: {', '.join(sorted(arrays)) or 'none'}); fix gt_key=")
    cands = {key: arrays[key]}
  else:
    # Scalars and vectors (e.g. a frame count or timestamps) are never the matrix.
    cands = {k: a for k, a in arrays.items() if _is_numeric(a) and a.ndim >= 2 and sum(s > 1 for s in a.shape) >= 2}
  if not cands:
    listing = ", ".join(f"{k} {np.shape(a)}" for k, a in arrays.items()) or "none"
    raise LcdError(f"{path}: no 2-D numeric matrix in this file (variables: {listing}); "
                   "save the N x N ground-truth matrix in it")
  if len(cands) > 1:
    listing = ", ".join(f"{k} {a.shape}" for k, a in sorted(cands.items()))
    raise LcdError(f"{path}: several candidate ground-truth variables ({listing}); "
                   "keep one matrix per file or choose it with gt_key=NAME")
  (name, a), = cands.items()
  what = "the array" if name in _UNNAMED else f"variable {name!r}"
  require(_is_numeric(a), f"{path}: {what} is not numeric (dtype {a.dtype}); save a numeric N x N matrix")
  require(a.ndim == 2, f"{path}: {what} is {a.ndim}-D with shape {a.shape}; "
                       "ground truth must be one N x N matrix (save one slice per file)")
  return a


def _read_mat(path: str, key: str | None) -> np.ndarray:
  import scipy.io
  import scipy.sparse
  try:
    m = scipy.io.loadmat(path)
  except NotImplementedError:  # MATLAB v7.3 = HDF5; scipy says so with this error
    return _read_mat73(path, key)
  except ValueError as e:
    if _is_hdf5(path):
      return _read_mat73(path, key)
    raise LcdError(f"{path}: not a readable MATLAB file ({e}); re-save it with save(..., '-v7') or as .npy") from None
  except Exception as e:
    raise LcdError(f"{path}: not a readable MATLAB file ({type(e).__name__}: {e}); "
                   "re-save it with save(..., '-v7') or as .npy") from None
  arrays = {k: (v.toarray() if scipy.sparse.issparse(v) else v) for k, v in m.items() if not k.startswith("__")}
  return np.asarray(_pick(path, arrays, key))


def _is_hdf5(path: str) -> bool:
  with open(path, "rb") as f:
    head = f.read(1024)
  return b"\x89HDF\r\n\x1a\n" in head  # v7.3 files put the HDF5 signature at offset 512


def _read_mat73(path: str, key: str | None) -> np.ndarray:
  import h5py
  import scipy.sparse
  arrays: dict[str, np.ndarray] = {}
  try:
    with h5py.File(path, "r") as f:
      for name, obj in f.items():
        if name.startswith("#"):  # '#refs#', '#subsystem#': MATLAB internals
          continue
        cls = obj.attrs.get("MATLAB_class", b"")
        cls = cls.decode() if isinstance(cls, bytes) else str(cls)
        if isinstance(obj, h5py.Group) and "MATLAB_sparse" in obj.attrs:
          n_rows = int(obj.attrs["MATLAB_sparse"])
          jc = obj["jc"][()]
          data = obj["data"][()] if "data" in obj else np.ones(len(obj["ir"]), np.uint8)
          arrays[name] = scipy.sparse.csc_matrix((data, obj["ir"][()], jc), shape=(n_rows, len(jc) - 1)).toarray()
        elif isinstance(obj, h5py.Dataset) and cls not in ("char", "cell", "struct"):
          # HDF5 keeps MATLAB's column-major layout: the dataset is the transpose.
          arrays[name] = np.asarray(obj[()]).T
  except OSError as e:
    raise LcdError(f"{path}: not a readable MATLAB v7.3 (HDF5) file ({e}); re-save it or export it as .npy") from None
  return np.asarray(_pick(path, arrays, key))


def _read_npy(path: str, key: str | None) -> np.ndarray:
  try:
    a = np.load(path, allow_pickle=False)
  except ValueError as e:  # object arrays need pickle: never load those silently
    raise LcdError(f"{path}: not a plain numeric .npy array ({e}); save the matrix with np.save(path, G.astype(bool))") from None
  except Exception as e:
    raise LcdError(f"{path}: unreadable .npy file ({type(e).__name__}); re-create it with np.save") from None
  return _pick(path, {"array": a}, None if key in (None, "array") else key)


def _read_npz(path: str, key: str | None) -> np.ndarray:
  try:
    with np.load(path, allow_pickle=False) as z:
      arrays = {k: z[k] for k in z.files}
  except Exception as e:
    raise LcdError(f"{path}: unreadable .npz file ({type(e).__name__}: {e}); re-create it with np.savez") from None
  return _pick(path, arrays, key)


def _read_text(path: str, key: str | None) -> np.ndarray:
  with open(path, "r", encoding="utf-8", errors="replace") as f:
    first = next((line for line in f if line.strip() and not line.lstrip().startswith("#")), "")
  delimiter = "," if "," in first else None
  try:
    a = np.loadtxt(path, delimiter=delimiter, ndmin=2)
  except ValueError as e:
    raise LcdError(f"{path}: not a numeric matrix ({e}); write one row per line, "
                   "values separated by spaces or commas") from None
  return _pick(path, {"text": a}, None)


def _read_image(path: str) -> np.ndarray:
  from PIL import Image
  try:
    with Image.open(path) as im:
      return np.asarray(im.convert("L"), dtype=np.uint8)
  except Exception as e:
    raise LcdError(f"{path}: unreadable ground-truth image ({type(e).__name__}); "
                   "re-save it as an 8-bit grey PNG (255 = loop)") from None


_READERS = {".mat": _read_mat, ".npy": _read_npy, ".npz": _read_npz, ".txt": _read_text, ".csv": _read_text}
