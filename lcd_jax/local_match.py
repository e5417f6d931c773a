"""Local appearance check of loop candidates: how many of two frames' HOG blocks match each other
at one common displacement.

Both frames are resized to `SIZE` and cut into HOG blocks (8-pixel cells, 2 x 2 cells a block,
L2-Hys: each block is contrast-normalised, so a change of light barely moves it). Each block of
the query is paired with its most similar block of the candidate; a pair counts when it is mutual
(each is the other's best) and its displacement lies within `RADIUS` blocks of the displacement
most pairs share. The score is the share of the query's blocks that count, in [0, 1].

Two views of one place move together, so their blocks agree on one displacement; a look-alike
place matches blocks here and there. Weighted by `LOCAL_WEIGHT` it is added to a candidate's score
beside the ORB inlier score (geometry.py), within one sequence only: there it lifted every tuning
stream, while across traversals it cost Nordland's long sequence matches and SPED's day / night
pairs (experiments/2026-12-25_local_block_check.md).
"""

from __future__ import annotations

import cv2
import numpy as np

from lcd_jax.errors import require

SIZE = (64, 128)      # (H, W) the frames are resized to: 7 x 15 blocks
RADIUS = 1            # blocks a pair's displacement may differ from the common one
LOCAL_WEIGHT = 3.0    # z-units a full score adds, as the inlier score (2 and 4 offline: experiments/)


def hog_blocks(images_NxHxW: np.ndarray, orientations: int = 9, cell: int = 8, block: int = 2,
               eps: float = 1e-5) -> np.ndarray:
  """(N, rows, cols, block * block * orientations) HOG blocks, like skimage.feature.hog(block_norm='L2-Hys').

  Central-difference gradients ([-1, 0, 1], zero on the border), unsigned orientation in
  [0, 180) hard-binned into `orientations` bins, magnitudes averaged per cell x cell cell,
  blocks of block x block cells (stride one cell) normalised with L2-Hys (L2, clip at 0.2, L2 again).
  """
  x = np.asarray(images_NxHxW, np.float32)
  n, h, w = x.shape
  ch, cw = h // cell, w // cell
  require(ch >= block and cw >= block, f"images of {h}x{w} are too small for {block}x{block} blocks of {cell}px cells")
  g_row = np.zeros_like(x)
  g_col = np.zeros_like(x)
  g_row[:, 1:-1, :] = x[:, 2:, :] - x[:, :-2, :]
  g_col[:, :, 1:-1] = x[:, :, 2:] - x[:, :, :-2]
  mag = np.hypot(g_col, g_row)
  ang = np.rad2deg(np.arctan2(g_row, g_col)) % 180.0
  bins = np.minimum((ang * (orientations / 180.0)).astype(np.int64), orientations - 1)
  mag = mag[:, :ch * cell, :cw * cell]
  bins = bins[:, :ch * cell, :cw * cell]
  cell_r = (np.arange(ch * cell) // cell)[:, None]
  cell_c = (np.arange(cw * cell) // cell)[None, :]
  flat = ((np.arange(n)[:, None, None] * ch + cell_r) * cw + cell_c) * orientations + bins
  hist = np.bincount(flat.ravel(), weights=mag.ravel(), minlength=n * ch * cw * orientations)
  hist = (hist / (cell * cell)).reshape(n, ch, cw, orientations).astype(np.float32)
  br, bc = ch - block + 1, cw - block + 1
  blocks = np.stack([hist[:, r:r + br, c:c + bc] for r in range(block) for c in range(block)], axis=3)
  blocks = blocks.reshape(n, br, bc, -1)  # per block: (cell_r, cell_c, orientation) order as skimage
  out = blocks / np.sqrt(np.sum(blocks ** 2, axis=-1, keepdims=True) + eps ** 2)
  out = np.minimum(out, 0.2)
  return out / np.sqrt(np.sum(out ** 2, axis=-1, keepdims=True) + eps ** 2)


def blocks_of(image_HxW: np.ndarray) -> np.ndarray:
  """(rows, cols, D) HOG blocks of one grey frame resized to SIZE, each of unit norm (0 where flat)."""
  image_HxW = np.asarray(image_HxW)
  require(image_HxW.ndim == 2, f"the local check needs grey (H, W) frames, got shape {image_HxW.shape}")
  h, w = SIZE
  x = cv2.resize(np.ascontiguousarray(image_HxW, np.uint8), (w, h), interpolation=cv2.INTER_AREA)
  return hog_blocks(x[None])[0]


def score(a_RxCxD: np.ndarray, b_RxCxD: np.ndarray, radius: int = RADIUS) -> float:
  """Share of a's blocks whose mutual best match in b lies within `radius` blocks of the displacement
  most such pairs share, in [0, 1]. Flat blocks (all zero) match nothing."""
  rows, cols, d = a_RxCxD.shape
  require(b_RxCxD.shape == a_RxCxD.shape, f"local check: block grids differ, {a_RxCxD.shape} vs {b_RxCxD.shape}")
  sims = a_RxCxD.reshape(-1, d) @ b_RxCxD.reshape(-1, d).T
  best_b = sims.argmax(axis=1)
  mutual = (sims.argmax(axis=0)[best_b] == np.arange(len(best_b))) & (sims.max(axis=1) > 0)
  if not mutual.any():
    return 0.0
  ya, xa = np.divmod(np.arange(len(best_b)), cols)
  yb, xb = np.divmod(best_b, cols)
  dy, dx = yb - ya, xb - xa
  key = (dy[mutual] + rows) * (2 * cols + 1) + (dx[mutual] + cols)   # the displacement as one non-negative int
  my, mx = np.divmod(int(np.bincount(key).argmax()), 2 * cols + 1)
  agree = mutual & (np.abs(dy - (my - rows)) <= radius) & (np.abs(dx - (mx - cols)) <= radius)
  return float(agree.sum()) / len(best_b)

