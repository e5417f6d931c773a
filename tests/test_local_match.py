"""The local block check: views of one place agree on one displacement, whatever the light; other
places and flat frames do not."""

import cv2
import numpy as np
import pytest

from lcd_jax import local_match
from lcd_jax.errors import LcdError


def _scene(rng, h=96, w=336):
  """A street-like frame: smooth random texture with a few sharp-edged boxes."""
  img = cv2.resize(rng.random((h // 8, w // 8)).astype(np.float32), (w, h)) * 150 + 50
  for _ in range(12):
    y, x = rng.integers(0, h - 20), rng.integers(0, w - 30)
    img[y:y + rng.integers(8, 20), x:x + rng.integers(10, 30)] = rng.integers(0, 255)
  return np.clip(img, 0, 255).astype(np.uint8)


def _score(a, b):
  return local_match.score(local_match.blocks_of(a), local_match.blocks_of(b))


def test_a_shifted_darker_view_agrees_and_another_place_does_not():
  rng = np.random.default_rng(0)
  wide, other = _scene(rng, w=400), _scene(rng)
  view, shifted = wide[:, :336], wide[:, 40:376]   # the camera moved sideways by 40 pixels
  darker = (255 * (shifted / 255.0) ** 2.0 * 0.6).astype(np.uint8)   # dusk: gamma 2, gain 0.6
  assert _score(view, view) > 0.95
  same_place, night, elsewhere = _score(view, shifted), _score(view, darker), _score(view, other)
  assert same_place > 0.7 and night > 0.7 and elsewhere < 0.1, (same_place, night, elsewhere)


def test_flat_frames_match_nothing_and_grids_must_agree():
  flat = np.full((64, 128), 90, np.uint8)
  assert _score(flat, flat) == 0.0   # no gradients: no block has a match
  a = local_match.blocks_of(_scene(np.random.default_rng(1)))
  assert a.shape == (7, 15, 36)     # any frame is resized to SIZE (64 x 128): 7 x 15 blocks
  with pytest.raises(LcdError, match="grids differ"):
    local_match.score(a, a[:, :10])
  with pytest.raises(LcdError, match="grey"):
    local_match.blocks_of(np.zeros((4, 64, 128), np.uint8))


def test_hog_blocks_are_unit_norm_and_vote_for_the_edge_orientation():
  images = np.stack([_scene(np.random.default_rng(s), 64, 128) for s in range(3)])
  np.testing.assert_allclose(np.linalg.norm(local_match.hog_blocks(images), axis=-1), 1.0, rtol=1e-4)
  stripes = np.tile((np.arange(128) // 4 % 2 * 200).astype(np.uint8), (64, 1))[None]   # vertical edges
  blocks = local_match.hog_blocks(stripes)[0].reshape(7, 15, 4, 9)   # 2 x 2 cells of 9 orientation bins
  assert np.all(blocks.sum(axis=(0, 1, 2)).argmax() == 0)   # horizontal gradients: the 0-20 degree bin
