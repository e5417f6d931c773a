"""Training data drawn from several datasets at once: `SPEC;SPEC;...` in `config.data`.

A model that has to recognise places it has never seen learns from many kinds of
place: several procedural worlds, Nordland's seasons, SPED's webcams. Every part is
an ordinary dataset spec; its images are resized to the model's input size, its
ground truth kept; two images of different parts are different places.
"""

from __future__ import annotations

import numpy as np

from lcd_jax.data import images as image_io
from lcd_jax.data.dataset import Dataset
from lcd_jax.data.specs import load_dataset
from lcd_jax.errors import require

SEPARATOR = ";"


def parts(text: str) -> list[str]:
  """The dataset specs of `SPEC;SPEC;...` (one spec: a list of one)."""
  out = [p.strip() for p in str(text).split(SEPARATOR) if p.strip()]
  require(len(out) > 0, f"config.data {text!r}: name at least one dataset spec (SPEC or SPEC;SPEC;...)")
  return out


def load_parts(text: str, **overrides) -> list[Dataset]:
  """Every part loaded, with the same extra options (e.g. split=train)."""
  return [load_dataset(p, **overrides) for p in parts(text)]


def all_images(text: str, size: tuple[int, int], **overrides) -> np.ndarray:
  """The images of every part (both traversals of cross-traversal parts), at `size`."""
  return np.concatenate([image_io.resize(ds.all_images(), size) for ds in load_parts(text, **overrides)])
