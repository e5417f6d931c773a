"""Reading and resizing grey images (Pillow + OpenCV), with one-line errors."""

from __future__ import annotations

import os
import re

import cv2
import numpy as np
from PIL import Image

from lcd_jax.errors import LcdError, require

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".ppm", ".pgm", ".tif", ".tiff")


def natural_key(name: str):
  """Sort key so that img2.png < img10.png."""
  return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def list_images(directory: str) -> list[str]:
  require(os.path.isdir(directory), f"{directory}: no such image folder; pass an existing directory")
  names = sorted((n for n in os.listdir(directory) if n.lower().endswith(IMAGE_EXTENSIONS)), key=natural_key)
  require(len(names) > 0, f"{directory}: no images ({', '.join(IMAGE_EXTENSIONS)}) in this folder")
  return [os.path.join(directory, n) for n in names]


def read_grey(path: str) -> np.ndarray:
  """(H, W) uint8."""
  try:
    with Image.open(path) as im:
      return np.asarray(im.convert("L"), dtype=np.uint8)
  except FileNotFoundError:
    raise LcdError(f"{path}: image not found") from None
  except Exception as e:  # PIL raises several types for corrupt data
    raise LcdError(f"{path}: unreadable image ({type(e).__name__}: {e}); replace or remove the file") from None


def resize(images: np.ndarray, size: tuple[int, int]) -> np.ndarray:
  """Resizes (N, H, W) or (H, W) uint8 images to size=(H, W) with area averaging."""
  h, w = size
  if images.shape[-2:] == (h, w):
    return images
  if images.ndim == 2:
    return cv2.resize(images, (w, h), interpolation=cv2.INTER_AREA)
  return np.stack([cv2.resize(im, (w, h), interpolation=cv2.INTER_AREA) for im in images])


def parse_size(text: str) -> tuple[int, int]:
  """'96x336' -> (96, 336) (height x width)."""
  m = re.fullmatch(r"(\d+)x(\d+)", text.strip())
  require(m is not None, f"size={text!r}: expected HEIGHTxWIDTH, e.g. size=96x336")
  return int(m.group(1)), int(m.group(2))
