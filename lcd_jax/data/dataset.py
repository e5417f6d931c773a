"""The one in-memory form every loader returns.

Two protocols (see ../shared/PROTOCOL.md):
- "in-sequence": `frames` is the sequence, `gt[i, j]` (N x N, strictly lower
  triangle used) says frame i revisits earlier frame j; `queries` is None.
- "cross-traversal": `frames` is the database (e.g. Nordland summer),
  `queries` the query traversal (winter), `gt[q, d]` (M x N) true matches.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from lcd_jax.errors import require

IN_SEQUENCE = "in-sequence"
CROSS_TRAVERSAL = "cross-traversal"


@dataclasses.dataclass
class Dataset:
  name: str                       # the spec string it was loaded from
  protocol: str                   # IN_SEQUENCE or CROSS_TRAVERSAL
  frames: np.ndarray              # (N, H, W) uint8
  gt: np.ndarray | None = None    # (N, N) or (M, N) bool; None when unknown
  queries: np.ndarray | None = None  # (M, H, W) uint8, cross-traversal only
  exclude: int = 0                # exclusion window w (frames)
  tolerance: int = 2              # match tolerance (frames)
  ordered: bool = True            # frames (and queries) in capture order, so that neighbours in the list are
                                  # neighbours in time; False for sets of place pairs (VPR-Bench), where
                                  # sequence matching would read the list's order as motion
  extras: dict[str, Any] = dataclasses.field(default_factory=dict)  # poses, labels, ...

  def __post_init__(self):
    require(self.frames.ndim == 3,
            f"{self.name}: frames must be (N, H, W) grey images, got shape {self.frames.shape}")
    require(len(self.frames) > 0, f"{self.name}: the sequence is empty (0 frames); check the path or the split")
    if self.queries is not None:
      require(self.queries.ndim == 3 and self.queries.shape[1:] == self.frames.shape[1:],
              f"{self.name}: queries {self.queries.shape} do not match frames {self.frames.shape}")
    if self.gt is not None:
      rows = len(self.queries) if self.queries is not None else len(self.frames)
      require(self.gt.ndim == 2,
              f"{self.name}: ground truth must be a 2-D matrix, got shape {self.gt.shape}")
      require(self.gt.shape == (rows, len(self.frames)),
              f"{self.name}: ground truth is {self.gt.shape[0]}x{self.gt.shape[1]} but there are "
              f"{rows} query frames and {len(self.frames)} database frames; pass the GT file of this sequence")

  @property
  def image_size(self) -> tuple[int, int]:
    return tuple(self.frames.shape[1:])

  @property
  def n_frames(self) -> int:
    return len(self.frames)

  def all_images(self) -> np.ndarray:
    """Every image (database and queries), e.g. for autoencoder training."""
    if self.queries is None:
      return self.frames
    return np.concatenate([self.frames, self.queries])

  def split(self, which: str, val_fraction: float = 0.2) -> "Dataset":
    """"train" = first (1 - val_fraction), "val" = the last val_fraction, "all" = self.

    Splits are contiguous in time so that no place of the validation part is
    seen in training (for cross-traversal data both traversals are cut alike).
    """
    require(which in ("train", "val", "all"), f"split must be train, val or all, got {which!r}")
    if which == "all":
      return self
    require(self.queries is None or len(self.queries) == self.n_frames,
            f"{self.name}: split= needs frame-aligned traversals ({len(self.queries) if self.queries is not None else 0} "
            f"queries vs {self.n_frames} database frames); split the folders yourself instead")
    n = self.n_frames
    cut = int(round(n * (1.0 - val_fraction)))
    sl = slice(0, cut) if which == "train" else slice(cut, n)
    frames = self.frames[sl]
    queries = self.queries[sl] if self.queries is not None else None
    gt = self.gt[sl, sl] if self.gt is not None else None
    extras = {k: (v[sl] if isinstance(v, np.ndarray) and len(v) == n else v)
              for k, v in self.extras.items()}
    return dataclasses.replace(self, name=f"{self.name}[{which}]", frames=frames,
                               queries=queries, gt=gt, extras=extras)
