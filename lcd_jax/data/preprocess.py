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
from typing import Callable, Sequence

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from lcd_jax.errors import LcdError, require

Op = Callable[[np.ndarray, "np.random.Generator | None"], np.ndarray]


# ----------------------------------------------------------------------------- calibration / undistortion

@dataclasses.dataclass(frozen=True)
class Calibration:
  """Pinhole intrinsics and distortion.

  model="pinhole": dist = OpenCV (k1, k2, p1, p2[, k3[, k4, k5, k6]]).
  model="fisheye": dist = Kannala-Brandt (k1, k2, k3, k4), `cv2.fisheye`; all zero is the
  equidistant lens (r = f * theta), so even then undistortion changes the image.
  """
  fx: float
  fy: float
  cx: float
  cy: float
  dist: tuple[float, ...] = ()
  model: str = "pinhole"

  def __post_init__(self):
    require(self.model in ("pinhole", "fisheye"), f"calibration model {self.model!r}: use pinhole or fisheye")
    require(self.fx > 0 and self.fy > 0, f"calibration: focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
    n = len(self.dist)
    if self.model == "fisheye":
      require(n in (0, 4), f"fisheye calibration needs 4 distortion coefficients (k1..k4), got {n}")
    else:
      require(n in (0, 4, 5, 8, 12, 14), f"pinhole calibration needs 4, 5, 8, 12 or 14 distortion coefficients, got {n}")

  @property
  def K(self) -> np.ndarray:
    return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

  @property
  def D(self) -> np.ndarray:
    n = 4 if self.model == "fisheye" else max(4, len(self.dist))
    d = np.zeros(n)
    d[:len(self.dist)] = self.dist
    return d


def load_calibration(path: str) -> Calibration:
  """Reads a JSON calibration {"fx", "fy", "cx", "cy", "dist": [...], "model": "pinhole"|"fisheye"}."""
  require(os.path.isfile(path), f"{path}: calibration file not found; write a JSON file with fx, fy, cx, cy, dist")
  try:
    with open(path, encoding="utf-8") as f:
      d = json.load(f)
    return Calibration(fx=float(d["fx"]), fy=float(d["fy"]), cx=float(d["cx"]), cy=float(d["cy"]),
                       dist=tuple(float(v) for v in d.get("dist", ())), model=d.get("model", "pinhole"))
  except (ValueError, KeyError, TypeError) as e:
    raise LcdError(f"{path}: not a calibration file ({type(e).__name__}: {e}); "
                   "expected JSON with fx, fy, cx, cy, dist and model") from None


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
