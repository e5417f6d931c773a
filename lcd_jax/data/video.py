"""video:PATH[,step=N][,gt=FILE][,gt_key=NAME]: the frames of a video file, read with OpenCV.

Grey uint8 frames (OpenCV's BGR -> grey, the same luma weights as the image
folders' decoder), every Nth frame with step=N (default 1), in-sequence
protocol. Ground truth only from gt=FILE, a matrix over the kept frames (see
groundtruth.py), as for folder:DIR. The common options (size=, calib=, warp=,
limit=, ...) apply as for every scheme; extras hold each kept frame's index in
the video (`frame_index`), its time in seconds (`time_s`, when the file states
its frame rate) and the file (`video`).
"""

from __future__ import annotations

import os
import sys

import cv2
import numpy as np
from tqdm import tqdm

from lcd_jax.data import groundtruth
from lcd_jax.data.spec_text import decode_size
from lcd_jax.data import images as image_io
from lcd_jax.data.dataset import IN_SEQUENCE, Dataset
from lcd_jax.errors import LcdError, require


def load_video(spec) -> Dataset:
  """The Dataset of a `video:` spec."""
  step = _step(spec)
  frames, index, fps = read_video(spec.path, step=step, size=decode_size(spec))
  gt = None
  if spec.get("gt"):
    gt = groundtruth.load_matrix(os.path.expanduser(spec.get("gt")), n_frames=len(frames), key=spec.get("gt_key"))
  extras = {"frame_index": index, "video": spec.path, "fps": fps, "step": step}
  if fps > 0:
    extras["time_s"] = index / fps
  return Dataset(name=spec.text, protocol=IN_SEQUENCE, frames=frames, gt=gt,
                 exclude=int(spec.get("exclude", 0)), extras=extras)


def _step(spec) -> int:
  text = spec.get("step", "1")
  try:
    step = int(text)
  except ValueError:
    step = 0
  require(step > 0, f"{spec.text}: step={text!r} must be a positive integer (keep every Nth frame), e.g. step=5")
  return step


def read_video(path: str, step: int = 1, size: tuple[int, int] | None = None) -> tuple[np.ndarray, np.ndarray, float]:
  """(frames (N, H, W) uint8, their indices in the video, frames per second or 0 when unknown).

  Keeps frames 0, step, 2 * step, ...; resizes each to size=(H, W) when given.
  """
  require(step > 0, f"{path}: step={step} must be a positive integer")
  require(os.path.isfile(path), f"{path}: video file not found; pass an existing video file (e.g. .mp4, .avi)")
  cap = cv2.VideoCapture(path)
  try:
    require(cap.isOpened(), f"{path}: OpenCV cannot open this video; convert it (e.g. ffmpeg -i IN -c:v mjpeg "
                            "OUT.avi) or extract its frames and use folder:DIR")
    fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
    total = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
    frames, index = _read_frames(cap, path, step, size, total)
  finally:
    cap.release()
  require(len(frames) > 0, f"{path}: no frame could be decoded; check the file plays, or re-encode it "
                           "(e.g. ffmpeg -i IN -c:v mjpeg OUT.avi)")
  return np.stack(frames), np.asarray(index, np.int64), fps if np.isfinite(fps) else 0.0


def _read_frames(cap, path: str, step: int, size, total: int) -> tuple[list, list]:
  frames, index = [], []
  bar = tqdm(total=total or None, desc=f"video {os.path.basename(path)}", unit="frame", file=sys.stderr,
             disable=None, leave=False)
  i = 0
  # grab() without retrieve() skips the colour conversion of frames that step= drops.
  while cap.grab():
    if i % step == 0:
      ok, image = cap.retrieve()
      if not ok:
        break
      grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
      grey = grey if size is None else image_io.resize(grey, size)
      if frames and grey.shape != frames[0].shape:
        raise LcdError(f"{path}: frame {i} is {grey.shape[0]}x{grey.shape[1]} but frame 0 is "
                       f"{frames[0].shape[0]}x{frames[0].shape[1]}; pass size=HxW")
      frames.append(grey)
      index.append(i)
    i += 1
    bar.update(1)
  bar.close()
  return frames, index
