"""Dataset specs: one string form shared by configs and the CLI, parsed here.

    SCHEME:PATH[,key=value,...]      e.g. nordland:data/nordland64_A.npz,split=val
    synthetic:key=value,...          e.g. synthetic:frames=2000,seed=0,size=96x336

Options understood for every scheme:
    size=HxW        resize frames (area averaging)
    split=S         train | val | all (contiguous; val = last fifth by default)
    val_fraction=F  fraction held out for split=val (default 0.2)
    exclude=W       exclusion window override (frames)
    ordered=0|1     whether the frames are in capture order (default 1; vprbench 0): sequence
                    matching is skipped, with the reason printed and recorded, on unordered data
    limit=N         keep only the first N frames (after the split)
Camera options, for every scheme that yields camera images (all but synthetic):
    calib=FILE      undistort every frame with this calibration (OpenCV YAML or JSON:
                    camera_matrix / K, distortion_coefficients / D, model pinhole | fisheye;
                    see preprocess.load_calibration)
    warp=x1:y1:x2:y2:x3:y3:x4:y4
                    four-point transform of that quadrilateral (pixels of the undistorted
                    frame, any order) to a rectangle; colons, since options split on commas
    Order: undistort, warp, then size=. Frames are decoded at full resolution first.
Scheme-specific options are documented on each loader.
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np

from lcd_jax.data.dataset import CROSS_TRAVERSAL, IN_SEQUENCE, Dataset
from lcd_jax.data import images as image_io
from lcd_jax.data import preprocess
from lcd_jax.data.spec_text import CAMERA_OPTIONS, Spec, decode_size, parse_spec
from lcd_jax.errors import require
from lcd_jax.io_utils import open_npz


def load_dataset(text: str, **overrides) -> Dataset:
  """Parses a spec and loads it. `overrides` are extra key=value options."""
  spec = parse_spec(text)
  if overrides:
    spec = dataclasses.replace(spec, options={**spec.options, **{k: str(v) for k, v in overrides.items()}})
  correction = camera_correction(spec)
  ds = _LOADERS[spec.scheme](spec)
  return _apply_common_options(ds, spec, correction)


def camera_correction(spec: Spec) -> preprocess.CameraCorrection | None:
  """The spec's calib= / warp= as one op (None without them); bad values fail here, before any decoding."""
  given = [k for k in CAMERA_OPTIONS if k in spec.options]
  require(not given or spec.scheme != "synthetic",
          f"{spec.text}: {' and '.join(k + '=' for k in given)} only apply to camera images; synthetic frames "
          "are rendered without a lens, so drop them")
  return preprocess.CameraCorrection.from_options(spec.get("calib"), spec.get("warp"))


def _apply_common_options(ds: Dataset, spec: Spec, correction: preprocess.CameraCorrection | None = None) -> Dataset:
  if "split" in spec.options:
    ds = ds.split(spec.options["split"], float(spec.get("val_fraction", 0.2)))
  if "limit" in spec.options:
    n = int(spec.options["limit"])
    require(n > 0, f"{spec.text}: limit must be positive")
    ds = dataclasses.replace(ds, frames=ds.frames[:n],
                             queries=None if ds.queries is None else ds.queries[:n],
                             gt=None if ds.gt is None else ds.gt[:n, :n],
                             extras={k: (v[:n] if isinstance(v, np.ndarray) and len(v) == ds.n_frames else v)
                                     for k, v in ds.extras.items()})
  ds = _apply_pixels(ds, spec, correction)
  if "exclude" in spec.options:
    ds = dataclasses.replace(ds, exclude=int(spec.options["exclude"]))
  if "ordered" in spec.options:
    require(spec.options["ordered"] in ("0", "1"), f"{spec.text}: ordered={spec.options['ordered']}: use 0 or 1")
    ds = dataclasses.replace(ds, ordered=spec.options["ordered"] == "1")
  return dataclasses.replace(ds, name=spec.text)


def _apply_pixels(ds: Dataset, spec: Spec, correction: preprocess.CameraCorrection | None) -> Dataset:
  """Camera correction then size=; after split / limit, since per-frame work on dropped frames is wasted."""
  size = image_io.parse_size(spec.options["size"]) if "size" in spec.options else None
  if correction is not None:
    return dataclasses.replace(ds, frames=correction.apply(ds.frames, size),
                               queries=None if ds.queries is None else correction.apply(ds.queries, size))
  if size is not None and ds.image_size != size:
    ds = dataclasses.replace(ds, frames=image_io.resize(ds.frames, size),
                             queries=None if ds.queries is None else image_io.resize(ds.queries, size))
  return ds


def _as_frames(arr: np.ndarray, where: str) -> np.ndarray:
  if arr.ndim == 4 and arr.shape[-1] in (1, 3):
    arr = arr.mean(-1) if arr.shape[-1] == 3 else arr[..., 0]
  require(arr.ndim == 3, f"{where}: expected images of shape (N, H, W) or (N, H, W, 1|3), got {arr.shape}")
  if arr.dtype != np.uint8:
    a = np.asarray(arr, np.float32)
    if a.max() <= 1.0:
      a = a * 255.0
    arr = np.clip(np.rint(a), 0, 255).astype(np.uint8)
  return arr


def _load_npz(spec: Spec) -> Dataset:
  """npz:PATH[,key=ARRAY][,gt=ARRAY_OR_FILE][,gt_key=NAME]: an image array (default key 'images' or the only array)."""
  with open_npz(spec.path) as z:
    keys = list(z.keys())
    key = spec.get("key") or ("images" if "images" in keys else (keys[0] if len(keys) == 1 else None))
    require(key is not None and key in keys,
            f"{spec.path}: choose the image array with key=NAME (arrays here: {', '.join(keys)})")
    frames = _as_frames(z[key], f"{spec.path}[{key}]")
    gt = None
    gt_opt = spec.get("gt")
    if gt_opt is not None:
      if gt_opt in keys:
        gt = np.asarray(z[gt_opt]) != 0
      else:
        from lcd_jax.data import groundtruth
        gt = groundtruth.load_matrix(os.path.expanduser(gt_opt), n_frames=len(frames), key=spec.get("gt_key"))
  return Dataset(name=spec.text, protocol=IN_SEQUENCE, frames=frames, gt=gt,
                 exclude=int(spec.get("exclude", 0)))


def _load_nordland(spec: Spec) -> Dataset:
  """nordland:PATH.npz: arrays summer/winter (N, H, W) uint8, frame-aligned.

  Cross-traversal: database = summer, queries = winter, gt[t, i] = |t - i| <= 1.
  Options: db=summer|winter, query=winter|summer (which traversal is which).
  """
  with open_npz(spec.path) as z:
    db_key, q_key = spec.get("db", "summer"), spec.get("query", "winter")
    for k in (db_key, q_key):
      require(k in z.files, f"{spec.path}: no array {k!r} (arrays here: {', '.join(z.files)}); "
                            "a Nordland file holds 'summer' and 'winter' arrays of shape (N, H, W)")
    db = _as_frames(z[db_key], f"{spec.path}[{db_key}]")
    q = _as_frames(z[q_key], f"{spec.path}[{q_key}]")
    frame = np.asarray(z["frame"]) if "frame" in z.files else np.arange(len(db))
  require(db.shape == q.shape, f"{spec.path}: {db_key} {db.shape} and {q_key} {q.shape} must be frame-aligned")
  idx = np.arange(len(db))
  gt = np.abs(idx[:, None] - idx[None, :]) <= 1
  return Dataset(name=spec.text, protocol=CROSS_TRAVERSAL, frames=db, queries=q, gt=gt,
                 exclude=0, tolerance=0, extras={"frame": frame})


def _load_folder(spec: Spec) -> Dataset:
  """folder:DIR[,gt=FILE][,gt_key=NAME]: images in natural sort order, optional GT matrix file (see groundtruth.py)."""
  paths = image_io.list_images(spec.path)
  from lcd_jax.data import cache
  frames = cache.read_images_cached(paths, size=decode_size(spec))
  gt = None
  if spec.get("gt"):
    from lcd_jax.data import groundtruth
    gt = groundtruth.load_matrix(os.path.expanduser(spec.get("gt")), n_frames=len(frames), key=spec.get("gt_key"))
  return Dataset(name=spec.text, protocol=IN_SEQUENCE, frames=frames, gt=gt,
                 exclude=int(spec.get("exclude", 0)))


def _load_synthetic(spec: Spec) -> Dataset:
  from lcd_jax.data import world
  return world.load_synthetic(spec)


def _load_fabmap(spec: Spec) -> Dataset:
  from lcd_jax.data import real
  return real.load_fabmap(spec)


def _load_kitti(spec: Spec) -> Dataset:
  from lcd_jax.data import real
  return real.load_kitti(spec)


def _load_vprbench(spec: Spec) -> Dataset:
  from lcd_jax.data import real
  return real.load_vprbench(spec)


def _load_video(spec: Spec) -> Dataset:
  from lcd_jax.data import video
  return video.load_video(spec)


_LOADERS = {
    "npz": _load_npz,
    "nordland": _load_nordland,
    "folder": _load_folder,
    "synthetic": _load_synthetic,
    "fabmap": _load_fabmap,
    "kitti": _load_kitti,
    "vprbench": _load_vprbench,
    "video": _load_video,
}
