"""A dataset spec's text, parsed: `SCHEME:PATH[,key=value,...]` -> `Spec` (the grammar and the
options every loader shares are documented in `lcd_jax.data.specs`, which loads them). Kept
apart from the loaders' registry so that loaders can read specs without importing it."""

from __future__ import annotations

import dataclasses
import os

from lcd_jax.data import images as image_io
from lcd_jax.errors import require

SCHEMES = ("npz", "folder", "nordland", "synthetic", "fabmap", "kitti", "vprbench", "video")
CAMERA_OPTIONS = ("calib", "warp")
COMMON_OPTIONS = ("size", "split", "val_fraction", "exclude", "limit", "ordered") + CAMERA_OPTIONS


@dataclasses.dataclass(frozen=True)
class Spec:
  scheme: str
  path: str | None
  options: dict[str, str]
  text: str

  def get(self, key: str, default=None):
    return self.options.get(key, default)


def parse_spec(text: str) -> Spec:
  require(isinstance(text, str) and ":" in text,
          f"dataset spec {text!r}: expected SCHEME:PATH[,key=value] with SCHEME one of {', '.join(SCHEMES)}")
  scheme, rest = text.split(":", 1)
  scheme = scheme.strip().lower()
  require(scheme in SCHEMES, f"dataset spec {text!r}: unknown scheme {scheme!r}; use one of {', '.join(SCHEMES)}")
  parts = [p for p in rest.split(",") if p.strip()] if rest else []
  path = None
  if parts and "=" not in parts[0]:
    path = os.path.expanduser(parts.pop(0).strip())
  options = {}
  for p in parts:
    require("=" in p, f"dataset spec {text!r}: option {p!r} must be key=value")
    k, v = p.split("=", 1)
    options[k.strip()] = v.strip()
  require(scheme == "synthetic" or path is not None,
          f"dataset spec {text!r}: {scheme} needs a path, e.g. {scheme}:/data/sequence")
  return Spec(scheme, path, options, text)


def decode_size(spec: Spec) -> tuple[int, int] | None:
  """The size loaders may resize to while decoding: none with calib= / warp=, which need the raw frames."""
  if "size" not in spec.options or any(k in spec.options for k in CAMERA_OPTIONS):
    return None
  return image_io.parse_size(spec.options["size"])
