"""Image preprocessing and augmentation (seed 000): undistortion, four-point warp, photometric and geometric jitter.

Two halves:
- numpy / OpenCV ops on single grey uint8 images, for data preparation. Each
  op is a small dataclass called as `op(image_HxW, rng)`; deterministic ops
  ignore `rng`, random ones draw from the given `np.random.Generator` so a
  pipeline is reproducible by seed. `compose(*ops)` chains them and
  `apply(op, images_NxHxW, rng)` maps one over a sequence.
- `augment_batch`, a jittable JAX batch augmentation (brightness, contrast,
  shift) for use inside jitted training steps.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import re
from typing import Callable, Sequence

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from lcd_jax.data import images as image_io
from lcd_jax.errors import LcdError, require

Op = Callable[[np.ndarray, "np.random.Generator | None"], np.ndarray]


# ----------------------------------------------------------------------------- calibration / undistortion

@dataclasses.dataclass(frozen=True)
class Calibration:
  """Pinhole intrinsics and distortion.

  model="pinhole": dist = OpenCV (k1, k2, p1, p2[, k3[, k4, k5, k6]]).
  model="fisheye": dist = Kannala-Brandt (k1, k2, k3, k4), `cv2.fisheye`; all zero is the
  equidistant lens (r = f * theta), so even then undistortion changes the image.
  image_size: (H, W) the intrinsics were calibrated at, when the file says so.
  """
  fx: float
  fy: float
  cx: float
  cy: float
  dist: tuple[float, ...] = ()
  model: str = "pinhole"
  image_size: tuple[int, int] | None = None

  def __post_init__(self):
    require(self.model in ("pinhole", "fisheye"), f"calibration model {self.model!r}: use pinhole or fisheye")
    require(self.fx > 0 and self.fy > 0, f"calibration: focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
    n = len(self.dist)
    if self.model == "fisheye":
      require(n in (0, 4), f"fisheye calibration needs 4 distortion coefficients (k1..k4), got {n}")
    else:
      require(n in (0, 4, 5, 8, 12, 14), f"pinhole calibration needs 4, 5, 8, 12 or 14 distortion coefficients, got {n}")
    require(self.image_size is None or (len(self.image_size) == 2 and min(self.image_size) > 0),
            f"calibration: image size must be two positive numbers (H, W), got {self.image_size}")

  @property
  def K(self) -> np.ndarray:
    return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

  @property
  def D(self) -> np.ndarray:
    n = 4 if self.model == "fisheye" else max(4, len(self.dist))
    d = np.zeros(n)
    d[:len(self.dist)] = self.dist
    return d


# Field names as OpenCV's calibration samples, ROS camera_info and Kalibr-style files spell them.
_K_KEYS = ("camera_matrix", "K", "cameraMatrix", "intrinsic_matrix")
_D_KEYS = ("distortion_coefficients", "D", "dist", "dist_coeffs", "distCoeffs")
_MODEL_KEYS = ("model", "distortion_model", "camera_model")
_MODELS = {"pinhole": "pinhole", "plumb_bob": "pinhole", "radtan": "pinhole", "rational_polynomial": "pinhole",
           "opencv": "pinhole", "fisheye": "fisheye", "equidistant": "fisheye", "kannala_brandt": "fisheye"}
CALIBRATION_FORM = ("OpenCV YAML (cv2.FileStorage) or JSON with camera_matrix (3x3 K), "
                    "distortion_coefficients (D) and model: pinhole | fisheye")


def load_calibration(path: str) -> Calibration:
  """Reads a camera calibration file: OpenCV FileStorage YAML / XML, or JSON.

  Fields (the first spelling found wins):
    camera_matrix | K           3x3 [fx 0 cx; 0 fy cy; 0 0 1] (or fx, fy, cx, cy as numbers)
    distortion_coefficients | D | dist   pinhole: 4, 5, 8, 12 or 14 values; fisheye: k1..k4
    model | distortion_model    pinhole (plumb_bob, radtan, rational_polynomial) or
                                fisheye (equidistant, kannala_brandt); or fisheye_model: 1
    image_width, image_height   optional; frames must then have this size
  Matrices may be OpenCV's `!!opencv-matrix`, ROS's {rows, cols, data} or plain lists.
  """
  require(os.path.isfile(path), f"{path}: calibration file not found; pass an {CALIBRATION_FORM}")
  fields = _read_json(path) if path.lower().endswith(".json") else _read_filestorage(path)
  try:
    return _calibration_from_fields(path, fields)
  except LcdError as e:
    msg = str(e)
    raise LcdError(msg if msg.startswith(path) else f"{path}: {msg}") from None


def _read_json(path: str) -> dict:
  try:
    with open(path, encoding="utf-8") as f:
      d = json.load(f)
  except (ValueError, UnicodeDecodeError) as e:
    raise LcdError(f"{path}: not a JSON calibration ({type(e).__name__}: {e}); write {CALIBRATION_FORM}") from None
  require(isinstance(d, dict), f"{path}: a JSON calibration must be an object with {CALIBRATION_FORM}")
  # ROS-style {"rows", "cols", "data"} matrices become their data.
  return {k: (v["data"] if isinstance(v, dict) and "data" in v else v) for k, v in d.items()}


def _read_filestorage(path: str) -> dict:
  """Top-level scalars, strings and matrices of a cv2.FileStorage file as plain Python values."""
  try:
    fs = cv2.FileStorage(path, cv2.FILE_STORAGE_READ)
  except (cv2.error, SystemError):  # OpenCV raises SystemError wrapping cv2.error on a parse error
    raise LcdError(f"{path}: OpenCV cannot parse this file; write {CALIBRATION_FORM} "
                   "(e.g. with cv2.FileStorage), or a .json file") from None
  try:
    require(fs.isOpened(), f"{path}: OpenCV cannot open this file; write {CALIBRATION_FORM}, or a .json file")
    root = fs.root()
    require(root.isMap(), f"{path}: expected a YAML / XML mapping with {CALIBRATION_FORM}")
    return {k: _node_value(root.getNode(k)) for k in root.keys()}
  finally:
    fs.release()


def _node_value(node):
  """A FileNode as a float, a string, a flat list of floats (matrices) or None."""
  if node.isMap():
    data = node.getNode("data")  # !!opencv-matrix and ROS {rows, cols, data} alike
    return None if data.empty() else _node_value(data)
  if node.isSeq():
    out = []
    for i in range(node.size()):
      v = _node_value(node.at(i))
      out.extend(v if isinstance(v, list) else [v])
    return out
  if node.isString():
    return node.string()
  if node.isInt() or node.isReal():
    return node.real()
  return None


def _first(fields: dict, keys: Sequence[str]):
  return next((fields[k] for k in keys if fields.get(k) is not None), None)


def _numbers(path: str, name: str, value) -> np.ndarray:
  try:
    a = np.asarray(value, np.float64).ravel()
  except (TypeError, ValueError):
    raise LcdError(f"{path}: {name} must be numbers, got {value!r}") from None
  require(np.isfinite(a).all(), f"{path}: {name} has non-finite values {a.tolist()}")
  return a


def _calibration_from_fields(path: str, fields: dict) -> Calibration:
  K = _first(fields, _K_KEYS)
  if K is None and all(fields.get(k) is not None for k in ("fx", "fy", "cx", "cy")):
    K = [fields["fx"], 0.0, fields["cx"], 0.0, fields["fy"], fields["cy"], 0.0, 0.0, 1.0]
  require(K is not None, f"{path}: no camera matrix; add camera_matrix (or K) = [fx 0 cx; 0 fy cy; 0 0 1] "
                         f"(fields here: {', '.join(fields) or 'none'})")
  K = _numbers(path, "camera_matrix", K)
  require(K.size == 9, f"{path}: camera_matrix has {K.size} values; it must be 3x3 [fx 0 cx; 0 fy cy; 0 0 1]")
  require(K[1] == 0 and K[3] == 0 and np.allclose(K[6:], (0, 0, 1)),
          f"{path}: camera_matrix {K.reshape(3, 3).tolist()} must be [fx 0 cx; 0 fy cy; 0 0 1] (no skew)")
  dist = _numbers(path, "distortion_coefficients", _first(fields, _D_KEYS) or [])
  size = None
  if fields.get("image_width") is not None and fields.get("image_height") is not None:
    size = (int(_numbers(path, "image_height", fields["image_height"])[0]),
            int(_numbers(path, "image_width", fields["image_width"])[0]))
  return Calibration(fx=float(K[0]), fy=float(K[4]), cx=float(K[2]), cy=float(K[5]),
                     dist=tuple(float(v) for v in dist), model=_model(path, fields), image_size=size)


def _model(path: str, fields: dict) -> str:
  name = _first(fields, _MODEL_KEYS)
  if name is None:
    return "fisheye" if fields.get("fisheye_model") else "pinhole"
  key = str(name).strip().lower()
  require(key in _MODELS, f"{path}: unknown camera model {name!r}; use model: pinhole "
                          "(OpenCV k1 k2 p1 p2 [k3 ...]) or fisheye (k1 k2 k3 k4)")
  return _MODELS[key]


@dataclasses.dataclass
class Undistort:
  """Removes lens distortion. The remap tables are built once per image size and reused.

  `balance` (fisheye only) trades cropped borders (0) for the full field of view (1).
  The output keeps the input size and, for balance 0, the input camera matrix.
  """
  calib: Calibration
  balance: float = 0.0
  _maps: dict = dataclasses.field(default_factory=dict, init=False, repr=False)

  def maps(self, size_hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    if size_hw not in self._maps:
      h, w = size_hw
      K, D = self.calib.K, self.calib.D
      if self.calib.model == "fisheye":
        new_K = K if self.balance == 0 else cv2.fisheye.estimateNewCameraMatrixForUndistortRectify(
            K, D, (w, h), np.eye(3), balance=self.balance)
        m1, m2 = cv2.fisheye.initUndistortRectifyMap(K, D, np.eye(3), new_K, (w, h), cv2.CV_16SC2)
      else:
        m1, m2 = cv2.initUndistortRectifyMap(K, D, None, K, (w, h), cv2.CV_16SC2)
      self._maps[size_hw] = (m1, m2)
    return self._maps[size_hw]

  def __call__(self, image: np.ndarray, rng=None) -> np.ndarray:
    m1, m2 = self.maps(image.shape[:2])
    return cv2.remap(image, m1, m2, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


# ----------------------------------------------------------------------------- four-point transform

def order_corners(pts_4x2) -> np.ndarray:
  """Orders 4 points as top-left, top-right, bottom-right, bottom-left."""
  pts = np.asarray(pts_4x2, np.float32)
  require(pts.size == 8, f"four-point transform: expected 4 (x, y) corners, got shape {pts.shape}")
  pts = pts.reshape(4, 2)
  require(len({tuple(p) for p in pts.tolist()}) == 4,
          f"four-point transform: corners {pts.tolist()} are not four distinct points")
  # Clockwise by angle around the centroid (y points down), starting at the
  # smallest x + y; unlike the sum/difference trick this also holds for
  # quadrilaterals rotated by about 45 degrees.
  c = pts.mean(0)
  cw = pts[np.argsort(np.arctan2(pts[:, 1] - c[1], pts[:, 0] - c[0]))]
  return np.roll(cw, -int(np.argmin(cw.sum(1))), axis=0)


def perspective_matrix(corners_4x2, out_hw: tuple[int, int] | None = None) -> tuple[np.ndarray, tuple[int, int]]:
  """(3x3 matrix, (H, W)) mapping the ordered corners onto the corners of an H x W image.

  Without out_hw the size follows the quadrilateral's longest opposite edges.
  """
  tl, tr, br, bl = c = order_corners(corners_4x2)
  if out_hw is None:
    w = int(round(max(np.linalg.norm(br - bl), np.linalg.norm(tr - tl))))
    h = int(round(max(np.linalg.norm(tr - br), np.linalg.norm(tl - bl))))
    out_hw = (max(h, 1), max(w, 1))
  h, w = out_hw
  dst = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], np.float32)
  return cv2.getPerspectiveTransform(c, dst), (h, w)


def four_point_transform(image: np.ndarray, corners_4x2, out_hw: tuple[int, int] | None = None) -> np.ndarray:
  """Warps the quadrilateral `corners` (x, y, any order) of `image` to a rectangle."""
  M, (h, w) = perspective_matrix(corners_4x2, out_hw)
  return cv2.warpPerspective(image, M, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


@dataclasses.dataclass
class FourPoint:
  """Op form of `four_point_transform` (e.g. to rectify a fixed region of every frame)."""
  corners: Sequence[Sequence[float]]
  out_hw: tuple[int, int] | None = None

  def __call__(self, image: np.ndarray, rng=None) -> np.ndarray:
    return four_point_transform(image, self.corners, self.out_hw)


# ----------------------------------------------------------------------------- camera input (spec options)

WARP_FORM = "warp=x1:y1:x2:y2:x3:y3:x4:y4 (four corners in pixels of the undistorted frame, any order)"


def parse_warp(text: str) -> np.ndarray:
  """'x1:y1:x2:y2:x3:y3:x4:y4' -> (4, 2) float32 corners.

  Colons because a dataset spec splits its options on commas; commas and
  spaces are accepted too, for values that do not pass through a spec.
  """
  parts = [p for p in re.split(r"[:,\s]+", str(text).strip()) if p]
  require(len(parts) == 8, f"warp={text!r}: expected 8 numbers, got {len(parts)}; use {WARP_FORM}")
  try:
    values = np.array([float(p) for p in parts], np.float64)
  except ValueError:
    raise LcdError(f"warp={text!r}: not all numbers; use {WARP_FORM}") from None
  require(np.isfinite(values).all(), f"warp={text!r}: corners must be finite; use {WARP_FORM}")
  corners = values.reshape(4, 2).astype(np.float32)
  x, y = order_corners(corners).T.astype(np.float64)
  area = 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))  # shoelace formula
  require(area >= 1.0, f"warp={text!r}: the corners enclose no area (collinear?); use {WARP_FORM}")
  return corners


@dataclasses.dataclass
class CameraCorrection:
  """Lens undistortion (a calibration file) then a four-point warp, the order raw camera frames need.

  Built from a dataset spec's calib= / warp= by `from_options`; the warp
  corners are pixels of the undistorted frame. Either part may be absent.
  """
  calib_path: str | None = None
  corners: np.ndarray | None = None
  undistort: Undistort | None = dataclasses.field(default=None, init=False)

  def __post_init__(self):
    if self.calib_path is not None:
      self.undistort = Undistort(load_calibration(self.calib_path))

  @classmethod
  def from_options(cls, calib: str | None = None, warp: str | None = None) -> "CameraCorrection | None":
    """None when neither option is given."""
    if calib is None and warp is None:
      return None
    return cls(None if calib is None else os.path.expanduser(calib), None if warp is None else parse_warp(warp))

  def check(self, size_hw: tuple[int, int]) -> None:
    """One-line errors for frames the calibration or the corners do not fit."""
    h, w = size_hw
    want = None if self.undistort is None else self.undistort.calib.image_size
    if want is not None:
      require(tuple(want) == (h, w),
              f"{self.calib_path}: calibrated for {want[0]}x{want[1]} (HxW) frames but these are {h}x{w}; "
              "undistort frames at the calibrated resolution (resize with size= afterwards)")
    if self.corners is not None:
      x, y = self.corners[:, 0], self.corners[:, 1]
      require((x >= -0.5).all() and (y >= -0.5).all() and (x <= w - 0.5).all() and (y <= h - 0.5).all(),
              f"warp corners {self.corners.tolist()} reach outside the {h}x{w} (HxW) frame; "
              f"give them in pixels of the frame, {WARP_FORM}")

  def __call__(self, image: np.ndarray, rng=None) -> np.ndarray:
    if self.undistort is not None:
      image = self.undistort(image)
    if self.corners is not None:
      image = four_point_transform(image, self.corners)
    return image

  def apply(self, frames_NxHxW: np.ndarray, size_hw: tuple[int, int] | None = None) -> np.ndarray:
    """Corrects every frame, then resizes it to size_hw (area averaging) when given."""
    self.check(frames_NxHxW.shape[1:])

    def one(im):
      out = self(im)
      return out if size_hw is None else image_io.resize(out, size_hw)

    first = one(frames_NxHxW[0])
    # Filled in place: frame by frame, no second full-size copy of the sequence.
    out = np.empty((len(frames_NxHxW),) + first.shape, np.uint8)
    out[0] = first
    for i in range(1, len(frames_NxHxW)):
      out[i] = one(frames_NxHxW[i])
    return out


# ----------------------------------------------------------------------------- photometric

def adjust_brightness_contrast(image: np.ndarray, brightness: float = 0.0, contrast: float = 1.0) -> np.ndarray:
  """uint8 out = clip(contrast * (x - mean) + mean + brightness * 255).

  Contrast scales around the image mean so it does not also shift the brightness.
  """
  x = image.astype(np.float32)
  mean = x.mean()
  return np.clip(np.rint(contrast * (x - mean) + mean + 255.0 * brightness), 0, 255).astype(np.uint8)


@dataclasses.dataclass(frozen=True)
class BrightnessContrast:
  """Deterministic brightness (fraction of 255) and contrast (gain) change."""
  brightness: float = 0.0
  contrast: float = 1.0

  def __call__(self, image: np.ndarray, rng=None) -> np.ndarray:
    return adjust_brightness_contrast(image, self.brightness, self.contrast)


@dataclasses.dataclass(frozen=True)
class RandomBrightnessContrast:
  """brightness ~ U(-b, b) (fraction of 255), contrast ~ U(1 - c, 1 + c)."""
  brightness: float = 0.2
  contrast: float = 0.2

  def __call__(self, image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    b = rng.uniform(-self.brightness, self.brightness)
    c = rng.uniform(1.0 - self.contrast, 1.0 + self.contrast)
    return adjust_brightness_contrast(image, b, c)


# ----------------------------------------------------------------------------- geometric

def shift_image(image: np.ndarray, dy: int, dx: int) -> np.ndarray:
  """Translates by whole pixels (content moves down/right for positive dy/dx); edges replicated."""
  h, w = image.shape[:2]
  ys = np.clip(np.arange(h) - dy, 0, h - 1)
  xs = np.clip(np.arange(w) - dx, 0, w - 1)
  return image[ys[:, None], xs[None, :]]


@dataclasses.dataclass(frozen=True)
class RandomShift:
  """Shift by up to `max_shift` pixels (int) or that fraction of each side (float < 1)."""
  max_shift: float = 4

  def __call__(self, image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    h, w = image.shape[:2]
    my, mx = ((int(self.max_shift), int(self.max_shift)) if self.max_shift >= 1
              else (int(self.max_shift * h), int(self.max_shift * w)))
    return shift_image(image, int(rng.integers(-my, my + 1)), int(rng.integers(-mx, mx + 1)))


@dataclasses.dataclass(frozen=True)
class RandomCrop:
  """Crops a random window covering `scale` of each side, resized back to the input size."""
  scale: tuple[float, float] = (0.8, 1.0)

  def __post_init__(self):
    lo, hi = self.scale
    require(0 < lo <= hi <= 1, f"RandomCrop scale {self.scale}: need 0 < low <= high <= 1")

  def __call__(self, image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    h, w = image.shape[:2]
    s = rng.uniform(*self.scale)
    ch, cw = max(1, int(round(h * s))), max(1, int(round(w * s)))
    y0, x0 = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
    crop = image[y0:y0 + ch, x0:x0 + cw]
    if (ch, cw) == (h, w):
      return crop.copy()
    return cv2.resize(crop, (w, h), interpolation=cv2.INTER_LINEAR)


# ----------------------------------------------------------------------------- composition

def compose(*ops: Op) -> Op:
  """Chains ops left to right; the same Generator feeds every random op in turn."""
  def run(image: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
    for op in ops:
      image = op(image, rng)
    return image
  return run


def apply(op: Op, images_NxHxW: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
  """Applies `op` to each image of a sequence (ops that change the size must agree on it)."""
  return np.stack([op(im, rng) for im in images_NxHxW])


# ----------------------------------------------------------------------------- JAX batch augmentation

@functools.partial(jax.jit, static_argnames=("shift",))
def augment_batch(rng: jax.Array, x_BxHxW: jax.Array, brightness: float = 0.0, contrast: float = 0.0,
                  shift: int = 0) -> jax.Array:
  """Random per-image brightness, contrast and shift of float images in [0, 1].

  brightness ~ U(-brightness, brightness) is added, contrast ~ U(1 - c, 1 + c)
  scales around each image's mean, then whole-pixel shifts up to `shift`
  (static) with edge replication; output clipped to [0, 1]. A trailing channel
  axis (B, H, W, 1) is kept. Already jitted; also traceable inside a caller's jit.
  """
  x = jnp.asarray(x_BxHxW)
  if not jnp.issubdtype(x.dtype, jnp.floating):  # dtypes are static: this check costs nothing under jit
    raise TypeError(f"augment_batch needs float images in [0, 1], got {x.dtype}; divide uint8 frames by 255")
  squeeze = x.ndim == 4
  x_BxHxW = x[..., 0] if squeeze else x
  b_, h, w = x_BxHxW.shape
  k_b, k_c, k_s = jax.random.split(rng, 3)
  bright_B = jax.random.uniform(k_b, (b_,), minval=-1.0, maxval=1.0) * brightness
  gain_B = 1.0 + jax.random.uniform(k_c, (b_,), minval=-1.0, maxval=1.0) * contrast
  mean_B = x_BxHxW.mean(axis=(1, 2))
  # Written as x + change so that zero brightness and contrast return x exactly.
  y = (x_BxHxW + (gain_B - 1.0)[:, None, None] * (x_BxHxW - mean_B[:, None, None])
       + bright_B[:, None, None])
  y = jnp.clip(y, 0.0, 1.0).astype(x_BxHxW.dtype)
  if shift > 0:
    offs_Bx2 = jax.random.randint(k_s, (b_, 2), 0, 2 * shift + 1)
    padded = jnp.pad(y, ((0, 0), (shift, shift), (shift, shift)), mode="edge")
    y = jax.vmap(lambda im, o: jax.lax.dynamic_slice(im, (o[0], o[1]), (h, w)))(padded, offs_Bx2)
  return y[..., None] if squeeze else y
