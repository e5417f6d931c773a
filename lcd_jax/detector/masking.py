"""Dynamic-object masking before encoding (seed 001's preprocessing, steps 2-5).

A *masker* turns a grey frame (H, W) uint8 into a boolean mask of pixels that
belong to moving objects; `fill` replaces those pixels before the encoder sees
the frame, so that a revisit with different passers-by still looks the same.

- `SegmenterMasker`: the SegNet-style segmenter (`configs/segmenter.py`)
  trained on the world's labels; mask = pixels whose argmax class is dynamic.
- `MotionMasker`: weight-free. Dense optical flow (Farneback) from the current
  frame to the previous one, ego-motion fitted to that flow by RANSAC (a
  homography, an affine map, or a fundamental matrix, which also explains the
  parallax of a translating camera); pixels whose flow disagrees with the
  fitted ego-motion by more than `threshold` pixels are dynamic. Stateful (it
  keeps the previous frame); `reset()` starts a new sequence.
- `NoMasker`: masks nothing (the ablation's baseline).

`make_masker("none" | "motion" | "segmenter:DIR")` builds one from a CLI spec.
"""

from __future__ import annotations

import dataclasses

import cv2
import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from lcd_jax.api import load
from lcd_jax.batching import batched
from lcd_jax.data import images as image_io
from lcd_jax.errors import LcdError, require
from lcd_jax.models import to_model_input

FILLS = ("mean", "inpaint")
MOTION_MODELS = ("fundamental", "homography", "affine")


def fill(image_HxW: np.ndarray, mask_HxW: np.ndarray, method: str = "mean") -> np.ndarray:
  """Replaces masked pixels: "mean" = mean of the unmasked pixels, "inpaint" = OpenCV Telea inpainting."""
  mask = np.asarray(mask_HxW, bool)
  if not mask.any():
    return image_HxW
  if method == "mean":
    keep = image_HxW[~mask]
    out = image_HxW.copy()
    out[mask] = np.uint8(np.rint(keep.mean())) if keep.size else np.uint8(128)
    return out
  if method == "inpaint":
    return cv2.inpaint(np.ascontiguousarray(image_HxW), mask.astype(np.uint8), 3, cv2.INPAINT_TELEA)
  raise LcdError(f"mask fill {method!r}: use one of {', '.join(FILLS)}")


class NoMasker:
  """Masks nothing."""
  name = "none"

  def __call__(self, image_HxW: np.ndarray) -> np.ndarray:
    return np.zeros(image_HxW.shape, bool)

  def reset(self) -> None:
    pass


@dataclasses.dataclass
class MotionMasker:
  """Residual-flow mask after ego-motion compensation (see the module docstring).

  threshold: residual flow (pixels at the working resolution) above which a
    pixel is dynamic; scale: the flow is computed at this fraction of the
    image size (speed); dilate: mask growth in working pixels, so that object
    borders (where flow is smeared) are covered; min_area: connected blobs
    smaller than this many working pixels are dropped (flow noise).
  """
  model: str = "fundamental"
  threshold: float = 1.0
  scale: float = 1.0
  dilate: int = 2
  min_area: int = 12
  grid: int = 4                  # sample spacing (pixels) of the flow fed to RANSAC
  name: str = "motion"

  def __post_init__(self):
    require(self.model in MOTION_MODELS, f"motion mask model {self.model!r}: use one of {', '.join(MOTION_MODELS)}")
    self._prev = None

  def reset(self) -> None:
    self._prev = None

  def state(self) -> np.ndarray | None:
    """The previous frame (the masker's whole state), for a saved map."""
    return self._prev

  def restore(self, prev: np.ndarray) -> None:
    self._prev = np.asarray(prev)

  def __call__(self, image_HxW: np.ndarray) -> np.ndarray:
    h, w = image_HxW.shape
    cur = image_HxW if self.scale == 1.0 else cv2.resize(
        image_HxW, (max(8, int(round(w * self.scale))), max(8, int(round(h * self.scale)))),
        interpolation=cv2.INTER_AREA)
    prev, self._prev = self._prev, cur
    if prev is None or prev.shape != cur.shape:
      return np.zeros((h, w), bool)
    mask = residual_flow_mask(cur, prev, model=self.model, threshold=self.threshold, grid=self.grid)
    mask = _clean(mask, self.min_area, self.dilate)
    if mask.shape != (h, w):
      mask = cv2.resize(mask.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST) > 0
    return mask


def dense_flow(cur_HxW: np.ndarray, prev_HxW: np.ndarray) -> np.ndarray:
  """(H, W, 2) flow on the current frame's grid: pixel p of `cur` is at p + flow[p] in `prev`."""
  return cv2.calcOpticalFlowFarneback(cur_HxW, prev_HxW, None, pyr_scale=0.5, levels=3, winsize=13,
                                      iterations=3, poly_n=5, poly_sigma=1.1, flags=0)


def residual_flow(flow_HxWx2: np.ndarray, model: str = "fundamental", grid: int = 4,
                  ransac_threshold: float = 1.0) -> np.ndarray:
  """(H, W) disagreement (pixels) between the flow and the ego-motion fitted to it by RANSAC.

  homography / affine: |flow - (T(p) - p)|. fundamental: the Sampson distance of
  the correspondence (p, p + flow) to the fitted epipolar geometry, so that
  static scene at any depth (parallax) has a small residual.
  """
  h, w = flow_HxWx2.shape[:2]
  ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
  p_Px2 = np.stack([xs.ravel(), ys.ravel()], 1)
  q_Px2 = p_Px2 + flow_HxWx2.reshape(-1, 2)
  sub = np.zeros((h, w), bool)
  sub[grid // 2::grid, grid // 2::grid] = True
  src, dst = p_Px2[sub.ravel()], q_Px2[sub.ravel()]
  if len(src) < 8:
    return np.zeros((h, w), np.float32)
  if model == "fundamental":
    F, _ = cv2.findFundamentalMat(src, dst, cv2.FM_RANSAC, ransac_threshold, 0.99)
    if F is None or F.shape != (3, 3):
      return residual_flow(flow_HxWx2, "homography", grid, ransac_threshold)
    return _sampson(F, p_Px2, q_Px2).reshape(h, w)
  if model == "homography":
    T, _ = cv2.findHomography(src, dst, cv2.RANSAC, ransac_threshold)
    T = np.eye(3) if T is None else T
  else:
    A, _ = cv2.estimateAffine2D(src, dst, method=cv2.RANSAC, ransacReprojThreshold=ransac_threshold)
    T = np.eye(3) if A is None else np.vstack([A, [0.0, 0.0, 1.0]])
  ph = np.concatenate([p_Px2, np.ones((len(p_Px2), 1), np.float32)], 1) @ T.T
  pred = ph[:, :2] / np.where(np.abs(ph[:, 2:]) < 1e-9, 1e-9, ph[:, 2:])
  return np.linalg.norm(q_Px2 - pred, axis=1).reshape(h, w).astype(np.float32)


def _sampson(F, p_Px2, q_Px2) -> np.ndarray:
  p = np.concatenate([p_Px2, np.ones((len(p_Px2), 1), np.float32)], 1).astype(np.float64)
  q = np.concatenate([q_Px2, np.ones((len(q_Px2), 1), np.float32)], 1).astype(np.float64)
  Fp = p @ F.T          # epipolar lines in the previous frame
  Ftq = q @ F           # lines in the current frame
  num = np.sum(q * Fp, axis=1) ** 2
  den = Fp[:, 0] ** 2 + Fp[:, 1] ** 2 + Ftq[:, 0] ** 2 + Ftq[:, 1] ** 2
  return np.sqrt(num / np.maximum(den, 1e-12)).astype(np.float32)


def residual_flow_mask(cur_HxW, prev_HxW, model: str = "fundamental", threshold: float = 1.0,
                       grid: int = 4) -> np.ndarray:
  return residual_flow(dense_flow(cur_HxW, prev_HxW), model, grid) > threshold


def _clean(mask_HxW: np.ndarray, min_area: int, dilate: int) -> np.ndarray:
  m = mask_HxW.astype(np.uint8)
  if min_area > 1 and m.any():
    n, lab, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    keep = np.zeros(n, bool)
    keep[1:] = stats[1:, cv2.CC_STAT_AREA] >= min_area
    m = keep[lab].astype(np.uint8)
  if dilate > 0 and m.any():
    m = cv2.dilate(m, np.ones((2 * dilate + 1, 2 * dilate + 1), np.uint8))
  return m > 0


class SegmenterMasker:
  """Masks the pixels a trained segmenter labels dynamic (class 3 of the world's labels)."""
  name = "segmenter"

  def __init__(self, model, dynamic_class: int = 3, dilate: int = 1):
    self.model = model
    self.dynamic_class, self.dilate = int(dynamic_class), int(dilate)
    self._size = tuple(int(v) for v in model.config.model.input_size)
    module = model.module
    require(hasattr(module, "segment"), f"mask segmenter: the model in this workdir is "
                                        f"{model.config.model.name}, not a segmenter; train configs/segmenter.py")
    self._fn = jax.jit(lambda v, x: jnp.argmax(module.apply(v, to_model_input(x), method="segment"), -1))

  def reset(self) -> None:
    pass

  def masks(self, images_NxHxW: np.ndarray, batch_size: int = 64) -> np.ndarray:
    """(N, H, W) bool masks at the images' own size."""
    images_NxHxW = np.asarray(images_NxHxW)
    n, h, w = images_NxHxW.shape
    x = image_io.resize(images_NxHxW, self._size)
    out = np.zeros((n, h, w), bool)
    labels = batched(lambda chunk: self._fn(self.model.variables, chunk), x, batch_size, what="frames")
    for k, m in enumerate(np.asarray(labels) == self.dynamic_class):
      m = m.astype(np.uint8)
      if self.dilate > 0 and m.any():
        m = cv2.dilate(m, np.ones((2 * self.dilate + 1,) * 2, np.uint8))
      out[k] = cv2.resize(m, (w, h), interpolation=cv2.INTER_NEAREST) > 0 if m.shape != (h, w) else m > 0
    return out

  def __call__(self, image_HxW: np.ndarray) -> np.ndarray:
    return self.masks(np.asarray(image_HxW)[None], batch_size=1)[0]


class LabelMasker:
  """Masks the pixels that ground-truth labels call dynamic: a perfect segmenter, the
  ablation's upper bound. Serves the frames of one sequence in order (`labels_NxHxW`)."""
  name = "labels"

  def __init__(self, labels_NxHxW: np.ndarray, dynamic_class: int = 3):
    self.labels = np.asarray(labels_NxHxW)
    self.dynamic_class = int(dynamic_class)
    self._i = 0

  def reset(self) -> None:
    self._i = 0

  def masks(self, images_NxHxW: np.ndarray) -> np.ndarray:
    require(len(images_NxHxW) == len(self.labels) and images_NxHxW.shape[1:] == self.labels.shape[1:],
            f"label mask: {len(self.labels)} label maps of {self.labels.shape[1:]} do not fit "
            f"{images_NxHxW.shape} frames; pass the labels of this sequence")
    return self.labels == self.dynamic_class

  def __call__(self, image_HxW: np.ndarray) -> np.ndarray:
    require(self._i < len(self.labels), f"label mask: only {len(self.labels)} label maps for this sequence")
    m = self.labels[self._i] == self.dynamic_class
    self._i += 1
    return m


def make_masker(spec: str | None, **motion_options):
  """"none" | "motion" | "segmenter:WORKDIR" -> a masker."""
  spec = (spec or "none").strip()
  if spec == "none":
    return NoMasker()
  if spec == "motion":
    return MotionMasker(**motion_options)
  if spec.startswith("segmenter:"):
    workdir = spec.split(":", 1)[1]
    require(workdir != "", "--mask segmenter:DIR needs the workdir of a trained segmenter (configs/segmenter.py)")
    return SegmenterMasker(load(workdir))
  raise LcdError(f"--mask {spec!r}: use none, motion or segmenter:WORKDIR")


def apply_masking(images_NxHxW: np.ndarray, masker, fill_method: str = "mean", progress: bool = False):
  """Masks and fills a whole sequence in order (a motion masker sees it as a stream).

  Returns (filled_NxHxW uint8, masks_NxHxW bool)."""
  images_NxHxW = np.asarray(images_NxHxW)
  if isinstance(masker, NoMasker):
    return images_NxHxW, np.zeros(images_NxHxW.shape, bool)
  if isinstance(masker, (SegmenterMasker, LabelMasker)):
    masks = masker.masks(images_NxHxW)
  else:
    masker.reset()
    it = images_NxHxW
    if progress:
      it = tqdm(it, desc="mask", unit="frame")
    masks = np.stack([masker(im) for im in it])
  filled = np.stack([fill(im, m, fill_method) for im, m in zip(images_NxHxW, masks)])
  return filled, masks
