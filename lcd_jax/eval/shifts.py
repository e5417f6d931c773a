"""Shift search: each query also matched after sliding its image sideways (any descriptor).

A revisit seldom faces exactly the way the first visit did: on a procedural world at 90 degrees
of view, single-image R@1 falls from 0.62 for loops within 5 degrees of heading to 0.31 at 10-20
degrees, because the scene slides across the image and a descriptor's grid no longer lines up.
Shift search describes each query again with its image moved by `step_fraction` of the width,
up to `steps` steps each way (the uncovered edge repeats the border column), and keeps, per
database frame, the best of the shifted similarities less `penalty` x the row's spread x the
shift's steps. The penalty keeps aligned data (Nordland's fixed camera) from gaining chance
matches: there the unshifted similarity nearly always wins. The database is described once.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from lcd_jax.errors import require


@dataclasses.dataclass(frozen=True)
class ShiftParams:
  steps: int = 2                # shifts each way (0 = off)
  step_fraction: float = 1 / 16   # of the image width per step
  penalty: float = 0.5          # per step, in units of the unshifted row's standard deviation

  def __post_init__(self):
    require(int(self.steps) >= 0, f"shift_steps must be >= 0 (0 = off), got {self.steps}")
    require(0.0 < float(self.step_fraction) < 0.5,
            f"shift_fraction must be in (0, 0.5) of the width, got {self.step_fraction}")
    require(float(self.penalty) >= 0.0, f"shift_penalty must be >= 0, got {self.penalty}")

  @property
  def step_counts(self) -> list[int]:
    """The steps of each shift, in the order of `offsets`: 1, 1, 2, 2, ..."""
    return [k for k in range(1, int(self.steps) + 1) for _ in (0, 1)]

  def offsets(self, width: int) -> list[tuple[int, int]]:
    """(steps, pixels) of every nonzero shift of an image `width` pixels wide (at least 1 pixel a step)."""
    px = [max(k, int(round(k * float(self.step_fraction) * width))) for k in range(1, int(self.steps) + 1)]
    require(not px or px[-1] < width, f"shift search: {self.steps} steps of {self.step_fraction:.3g} of the width "
                                      f"do not fit images {width} pixels wide; use fewer steps")
    return [(k, sign * p) for k, p in zip(range(1, int(self.steps) + 1), px) for sign in (-1, 1)]


def shift_images(images_NxHxW: np.ndarray, pixels: int) -> np.ndarray:
  """Images moved `pixels` to the right (left if negative); the uncovered columns repeat the border."""
  x = np.asarray(images_NxHxW)
  p = int(pixels)
  if p == 0:
    return x
  out = np.empty_like(x)
  if p > 0:
    out[..., p:] = x[..., :-p]
    out[..., :p] = x[..., :1]
  else:
    out[..., :p] = x[..., -p:]
    out[..., p:] = x[..., -1:]
  return out


def shifted_copies(images_NxHxW: np.ndarray, params: ShiftParams):
  """(steps, the images moved by that shift) for every offset of `params`, made one at a time
  (empty when shift search is off)."""
  for steps, px in params.offsets(np.shape(images_NxHxW)[-1]):
    yield steps, shift_images(images_NxHxW, px)


def row_spread(S_MxN: np.ndarray, allowed_MxN: np.ndarray | None = None) -> np.ndarray:
  """(M, 1) standard deviation of each row over its allowed, finite entries (0 where none)."""
  S = np.array(S_MxN, np.float64)
  ok = np.isfinite(S) if allowed_MxN is None else (np.isfinite(S) & allowed_MxN)
  count = np.maximum(ok.sum(axis=1, keepdims=True), 1)
  mean = np.where(ok, S, 0.0).sum(axis=1, keepdims=True) / count
  var = np.where(ok, (S - mean) ** 2, 0.0).sum(axis=1, keepdims=True) / count
  return np.sqrt(var).astype(np.float32)


def combine(S_MxN: np.ndarray, shifted, penalty: float, allowed_MxN: np.ndarray | None = None) -> np.ndarray:
  """max(S, S_k - penalty x spread(S's row) x steps_k) over the shifted similarities, an iterable of
  (steps_k, S_k) (a generator keeps one S_k in memory at a time)."""
  out = np.array(S_MxN, np.float32)
  spread = row_spread(S_MxN, allowed_MxN)
  for steps, S_k in shifted:
    np.maximum(out, np.asarray(S_k, np.float32) - float(penalty) * float(steps) * spread, out=out)
  return out
