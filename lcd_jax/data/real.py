"""Loaders for real datasets as distributed: FAB-MAP (City Centre, New College), KITTI odometry, VPR-Bench.

Every loader reads image folders in natural sort order as grey uint8 frames,
resized while decoding when the spec has size=HxW (unless calib= / warp= need
the raw frames first, see `spec_text.decode_size`), through the frame cache
(`lcd_jax.data.cache`). Ground-truth files go through `groundtruth.load_matrix`.
"""

from __future__ import annotations

import glob
import os

import numpy as np

from lcd_jax import se2
from lcd_jax.data import cache, groundtruth
from lcd_jax.data.spec_text import decode_size
from lcd_jax.data import images as image_io
from lcd_jax.data.dataset import CROSS_TRAVERSAL, IN_SEQUENCE, Dataset
from lcd_jax.errors import LcdError, require

# Exclusion windows (frames) per PROTOCOL.md, chosen so that the frames just
# before a query (same street, seconds ago) never count as a loop:
# City Centre / New College: ~1.5 m between left images, 40 frames ~ 60 m.
FABMAP_EXCLUDE = 40
# KITTI: 10 Hz, 100 frames = 10 s (~100 m at city speed); the pose GT uses the same gap.
KITTI_EXCLUDE = 100
KITTI_RADIUS_M = 5.0
CAMERAS = ("left", "right", "both")


def _size(spec):
  return decode_size(spec)


def _int_option(spec, key: str, default: int) -> int:
  value = spec.get(key, default)
  try:
    return int(value)
  except (TypeError, ValueError):
    raise LcdError(f"{spec.text}: {key}={value!r} must be an integer") from None


def _float_option(spec, key: str, default: float) -> float:
  value = spec.get(key, default)
  try:
    return float(value)
  except (TypeError, ValueError):
    raise LcdError(f"{spec.text}: {key}={value!r} must be a number") from None


def _gt_option(spec) -> str | None:
  """The gt= option; gt=none turns off the automatic search."""
  value = spec.get("gt")
  return None if value is None else os.path.expanduser(value)


# ----------------------------------------------------------------------------- FAB-MAP

def image_numbers(paths: list[str]) -> np.ndarray:
  """The number in each file name (0001.jpg -> 1); 1-based positions when names have none."""
  stems = [os.path.splitext(os.path.basename(p))[0] for p in paths]
  digits = ["".join(c if c.isdigit() else " " for c in s).split() for s in stems]
  if all(digits):
    nums = np.array([int(d[-1]) for d in digits])
    if len(np.unique(nums)) == len(nums):
      return nums
  return np.arange(1, len(paths) + 1)


def _fabmap_image_dir(path: str) -> str:
  require(os.path.isdir(path), f"{path}: no such folder; fabmap:DIR needs the folder of 0001.jpg, 0002.jpg, ...")
  # Oxford's archives unpack to NAME/Images/0001.jpg: accept either level.
  has_images = any(n.lower().endswith(image_io.IMAGE_EXTENSIONS) for n in os.listdir(path))
  sub = os.path.join(path, "Images")
  return sub if not has_images and os.path.isdir(sub) else path


def _find_fabmap_gt(spec_path: str, image_dir: str) -> str | None:
  """A single *GroundTruth*.mat next to the images (or one folder up), if any."""
  for d in dict.fromkeys([image_dir, spec_path, os.path.dirname(os.path.abspath(image_dir))]):
    found = sorted(p for p in glob.glob(os.path.join(d, "*.mat")) if "groundtruth" in os.path.basename(p).lower())
    if len(found) > 1:
      raise LcdError(f"{d}: several ground-truth files ({', '.join(os.path.basename(p) for p in found)}); "
                     "choose one with gt=FILE (or gt=none)")
    if found:
      return found[0]
  return None


def load_fabmap(spec) -> Dataset:
  """fabmap:DIR[,gt=FILE|none][,camera=left|right|both][,gt_key=NAME][,exclude=W][,size=HxW]

  City Centre / New College as distributed by Oxford: images 0001.jpg, 0002.jpg,
  ... with left and right interleaved (left = odd-numbered images). DIR may be
  the image folder or the folder holding `Images/`. Ground truth, found as a
  single `*GroundTruth*.mat` next to the images when gt= is not given, may be
  - the original FAB-MAP file (one row per image, e.g. 2474 / 2146): the rows
    and columns of the chosen camera are kept;
  - a left-camera matrix (one row per left image, e.g. groundTruthCityCentre.mat, 1237).
  camera=left (default) or right keeps one image per place; both keeps all
  images in order. Default exclusion window: 40 frames (80 for camera=both).
  """
  camera = spec.get("camera", "left").lower()
  require(camera in CAMERAS, f"{spec.text}: camera={camera!r}; use camera=left, right or both")
  image_dir = _fabmap_image_dir(spec.path)
  paths = image_io.list_images(image_dir)
  nums = image_numbers(paths)
  is_left = nums % 2 == 1
  keep = {"left": is_left, "right": ~is_left, "both": np.ones(len(paths), bool)}[camera]
  idx = np.flatnonzero(keep)
  require(len(idx) > 0, f"{image_dir}: no {camera}-camera images (left = odd-numbered files); check camera=")
  sel = [paths[i] for i in idx]
  frames = cache.read_images_cached(sel, size=_size(spec), desc=f"fabmap {camera} images")

  gt_path = _gt_option(spec)
  if gt_path is None:
    gt_path = _find_fabmap_gt(spec.path, image_dir)
  gt = None
  if gt_path is not None and gt_path.lower() != "none":
    raw = groundtruth.load_matrix(gt_path, key=spec.get("gt_key"))
    n = raw.shape[0]
    if n == len(paths):            # original FAB-MAP layout: one row per image
      gt = raw[np.ix_(idx, idx)]
    elif n == int(is_left.sum()):  # one row per left image
      require(camera == "left",
              f"{gt_path}: this {n}x{n} ground truth covers the left camera only; use camera=left, "
              f"or the original FAB-MAP file ({len(paths)} rows) for camera={camera}")
      gt = raw
    else:
      raise LcdError(f"{gt_path}: ground truth is {n}x{n} but {image_dir} has {len(paths)} images "
                     f"({int(is_left.sum())} left); pass the GT of this sequence: the original FAB-MAP file "
                     f"({len(paths)} rows) or a left-camera matrix ({int(is_left.sum())} rows)")
  default_exclude = FABMAP_EXCLUDE * (2 if camera == "both" else 1)
  return Dataset(name=spec.text, protocol=IN_SEQUENCE, frames=frames, gt=gt,
                 exclude=_int_option(spec, "exclude", default_exclude),
                 tolerance=_int_option(spec, "tolerance", 2),
                 extras={"paths": np.array(sel), "image_number": nums[idx], "camera": camera,
                         "gt_file": gt_path})


# ----------------------------------------------------------------------------- KITTI

_KITTI_CAMERAS = ("image_0", "image_1", "image_2", "image_3")


def _kitti_sequence_dir(spec) -> tuple[str, str]:
  """(sequence folder, sequence name) from DIR (dataset root or a sequence folder)."""
  root = spec.path
  require(os.path.isdir(root), f"{root}: no such folder; kitti:DIR needs the odometry root (with sequences/) "
                               "or a sequence folder (with image_0/)")
  seq = spec.get("seq")
  if seq is not None:
    seq = f"{int(seq):02d}" if seq.isdigit() else seq
    cand = os.path.join(root, "sequences", seq)
    if os.path.isdir(cand):
      return cand, seq
  if any(os.path.isdir(os.path.join(root, c)) for c in _KITTI_CAMERAS):
    return root, seq or os.path.basename(os.path.normpath(root))
  if seq is None:
    raise LcdError(f"{root}: choose the sequence with seq=NN (e.g. kitti:{root},seq=00)")
  raise LcdError(f"{root}: no sequences/{seq}/ and no image_0/ here; pass the KITTI odometry root "
                 "(holding sequences/ and poses/) or a sequence folder")


def read_kitti_poses(path: str) -> np.ndarray:
  """KITTI poses file -> (N, 3, 4) float64 (camera-to-world, one 3x4 row-major matrix per line)."""
  require(os.path.isfile(path), f"{path}: poses file not found; pass poses=FILE or gt=FILE")
  try:
    a = np.loadtxt(path, ndmin=2)
  except ValueError as e:
    raise LcdError(f"{path}: not a KITTI poses file ({e}); expected 12 numbers per line") from None
  require(a.ndim == 2 and a.shape[1] == 12 and len(a) > 0,
          f"{path}: expected one line of 12 numbers (3x4 pose) per frame, got shape {a.shape}")
  return a.reshape(-1, 3, 4)


def distance_groundtruth(positions_Nx3: np.ndarray, radius: float, min_gap: int) -> np.ndarray:
  """G[i, j] = |p_i - p_j| <= radius and j <= i - min_gap (strictly lower triangle)."""
  p = np.asarray(positions_Nx3, np.float64)
  n = len(p)
  gt = np.zeros((n, n), bool)
  step = 512  # rows per chunk: an N x N x 3 difference array for 4500 frames would need 500 MB
  j = np.arange(n)
  for s in range(0, n, step):
    rows = p[s:s + step]
    d2 = ((rows[:, None, :] - p[None, :, :]) ** 2).sum(-1)
    i = np.arange(s, s + len(rows))[:, None]
    gt[s:s + step] = (d2 <= radius * radius) & (j[None, :] <= i - max(min_gap, 1))
  return gt


def load_kitti(spec) -> Dataset:
  """kitti:DIR,seq=00[,camera=image_0][,gt=FILE][,poses=FILE][,radius=5][,exclude=100][,size=HxW]

  DIR is the odometry root (`sequences/00/image_0/*.png`, `poses/00.txt`) or a
  sequence folder (`image_0/`). Ground truth: gt=FILE (a matrix, e.g.
  groundTruthKITTI00.mat), else from the poses file by distance: frame i
  revisits j when their positions are within `radius` metres and j <= i - w,
  w = the exclusion window (default 100 frames = 10 s). Without either the
  dataset has no ground truth (detection only).
  """
  seq_dir, seq = _kitti_sequence_dir(spec)
  camera = spec.get("camera")
  if camera is None:
    camera = next((c for c in _KITTI_CAMERAS if os.path.isdir(os.path.join(seq_dir, c))), "image_0")
  paths = image_io.list_images(os.path.join(seq_dir, camera))
  frames = cache.read_images_cached(paths, size=_size(spec), desc=f"kitti {seq} {camera}")
  exclude = _int_option(spec, "exclude", KITTI_EXCLUDE)
  extras: dict = {"paths": np.array(paths), "sequence": seq, "camera": camera}

  gt = None
  gt_path = _gt_option(spec)
  if gt_path is not None and gt_path.lower() != "none":
    gt = groundtruth.load_matrix(gt_path, n_frames=len(paths), key=spec.get("gt_key"))
    extras["gt_file"] = gt_path
  poses_path = spec.get("poses")
  if poses_path is None:
    root_poses = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(seq_dir))), "poses", f"{seq}.txt")
    candidates = [os.path.join(spec.path, "poses", f"{seq}.txt"), root_poses, os.path.join(seq_dir, "poses.txt")]
    poses_path = next((p for p in candidates if os.path.isfile(p)), None)
  if poses_path is not None:
    poses = read_kitti_poses(os.path.expanduser(poses_path))
    require(len(poses) == len(paths),
            f"{poses_path}: {len(poses)} poses but {len(paths)} images in {os.path.join(seq_dir, camera)}; "
            "pass the poses file of this sequence")
    extras["position"] = poses[:, :, 3].astype(np.float32)
    extras["poses"] = se2.from_camera_poses(poses).astype(np.float32)   # planar (x, y, heading), as the world's
    extras["poses_file"] = poses_path
    if gt is None:
      radius = _float_option(spec, "radius", KITTI_RADIUS_M)
      require(radius > 0, f"{spec.text}: radius must be positive (metres)")
      gt = distance_groundtruth(poses[:, :, 3], radius, exclude)
      extras["radius"] = radius
  return Dataset(name=spec.text, protocol=IN_SEQUENCE, frames=frames, gt=gt, exclude=exclude,
                 tolerance=_int_option(spec, "tolerance", 2), extras=extras)


# ----------------------------------------------------------------------------- VPR-Bench

def read_vprbench_gt(path: str, n_queries: int, n_refs: int) -> np.ndarray:
  """VPR-Bench ground_truth_new.npy (rows [query_index, [ref indices]]) -> (M, N) bool.

  The format is a pickled object array, so it is loaded with allow_pickle:
  only point this at dataset files you trust.
  """
  require(os.path.isfile(path), f"{path}: ground-truth file not found; a VPR-Bench folder holds "
                                "query/, ref/ and ground_truth_new.npy (or pass gt=FILE)")
  try:
    rows = np.load(path, allow_pickle=True)
  except Exception as e:
    raise LcdError(f"{path}: unreadable .npy file ({type(e).__name__}); re-download the VPR-Bench ground truth") from None
  require(rows.ndim == 2 and rows.shape[1] == 2,
          f"{path}: expected rows [query_index, [ref indices]] (shape (M, 2)), got shape {rows.shape}")
  gt = np.zeros((n_queries, n_refs), bool)
  for q, refs in rows:
    refs = np.atleast_1d(np.asarray(refs, dtype=np.int64)) if np.size(refs) else np.zeros(0, np.int64)
    q = int(q)
    require(0 <= q < n_queries, f"{path}: query index {q} but there are {n_queries} query images")
    require(refs.size == 0 or (refs.min() >= 0 and refs.max() < n_refs),
            f"{path}: row of query {q} names reference {int(refs.max()) if refs.size else -1} "
            f"but there are {n_refs} reference images")
    gt[q, refs] = True
  return gt


def load_vprbench(spec) -> Dataset:
  """vprbench:DIR[,gt=FILE][,size=HxW]: VPR-Bench layout DIR/query/, DIR/ref/, DIR/ground_truth_new.npy.

  Cross-traversal: database = ref images, queries = query images, gt[q, r]
  from the file (tolerance 0, no exclusion window). Without size= the query
  images are resized to the reference images' size when they differ.
  """
  require(os.path.isdir(spec.path), f"{spec.path}: no such folder; vprbench:DIR needs DIR/query, DIR/ref")
  q_dir, r_dir = os.path.join(spec.path, "query"), os.path.join(spec.path, "ref")
  ref_paths = image_io.list_images(r_dir)
  query_paths = image_io.list_images(q_dir)
  size = _size(spec)
  frames = cache.read_images_cached(ref_paths, size=size, desc="vprbench ref")
  queries = cache.read_images_cached(query_paths, size=size or frames.shape[1:], desc="vprbench query")
  gt_path = _gt_option(spec)
  if gt_path is None:
    cands = [os.path.join(spec.path, n) for n in ("ground_truth_new.npy", "ground_truth.npy")]
    gt_path = next((p for p in cands if os.path.isfile(p)), cands[0])
  gt = read_vprbench_gt(gt_path, len(query_paths), len(ref_paths))
  # Paths as lists: Dataset.split slices ndarray extras of length n_frames, which
  # would cut queries and references alike although they are not aligned here.
  # A set of place pairs, not a drive: the list's order is no motion (unless ordered=1 says so).
  return Dataset(name=spec.text, protocol=CROSS_TRAVERSAL, frames=frames, queries=queries, gt=gt,
                 exclude=0, tolerance=0, ordered=False,
                 extras={"ref_paths": list(ref_paths), "query_paths": list(query_paths), "gt_file": gt_path})
