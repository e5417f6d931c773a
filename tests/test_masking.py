"""Dynamic-object masking: fill, the weight-free motion mask, and that masking raises
revisit similarity when moving objects occlude the scene."""

from __future__ import annotations

import cv2
import jax
import numpy as np
import pytest

from lcd_jax.detector import masking
from lcd_jax.errors import LcdError


def texture(rng, h, w, cells=(12, 24)):
  base = rng.random(cells).astype(np.float32)
  img = cv2.resize(base, (w, h), interpolation=cv2.INTER_CUBIC)
  return (np.clip(img, 0, 1) * 200 + 30).astype(np.uint8)


def occluder_sequence(n=6, h=64, w=128, seed=0):
  """A textured background panning left by 2 px / frame (ego-motion) and a textured
  block moving right by 4 px / frame (a dynamic object). Returns frames, true masks, clean frames."""
  rng = np.random.default_rng(seed)
  world = texture(rng, h, w + 2 * n + 8)
  blob = texture(rng, 20, 24, (4, 5)) // 2 + 100
  frames, masks, clean = [], [], []
  for i in range(n):
    bg = world[:, 2 * i:2 * i + w].copy()
    clean.append(bg.copy())
    x0 = 30 + 4 * i
    bg[22:42, x0:x0 + 24] = blob
    m = np.zeros((h, w), bool)
    m[22:42, x0:x0 + 24] = True
    frames.append(bg)
    masks.append(m)
  return np.stack(frames), np.stack(masks), np.stack(clean)


def iou(a, b):
  return (a & b).sum() / max((a | b).sum(), 1)


def test_fill_touches_only_masked_pixels():
  rng = np.random.default_rng(0)
  img = rng.integers(0, 255, (20, 30), dtype=np.uint8)
  mask = np.zeros_like(img, bool)
  mask[5:10, 5:15] = True
  for method in masking.FILLS:
    out = masking.fill(img, mask, method)
    assert out.shape == img.shape and out.dtype == np.uint8
    np.testing.assert_array_equal(out[~mask], img[~mask])
  out = masking.fill(img, mask, "mean")
  assert np.all(out[mask] == np.uint8(np.rint(img[~mask].mean())))
  assert masking.fill(img, np.zeros_like(mask), "inpaint") is img
  with pytest.raises(LcdError, match="fill"):
    masking.fill(img, mask, "blur")


@pytest.mark.parametrize("model", ["homography", "affine"])
def test_motion_mask_finds_the_moving_block(model):
  frames, masks, _ = occluder_sequence()
  mk = masking.MotionMasker(model=model, threshold=1.0, scale=1.0, dilate=1)
  out = [mk(f) for f in frames]
  assert not out[0].any()                       # no previous frame yet
  for i in range(2, len(frames)):
    assert iou(out[i], masks[i]) > 0.4, f"{model}: frame {i} IoU {iou(out[i], masks[i]):.2f}"
    assert out[i][~masks[i]].mean() < 0.1          # the panning background is compensated
  mk.reset()
  assert not mk(frames[3]).any()


def parallax_sequence(n=6, h=64, w=128, seed=1):
  """A translating camera over two depths: the far half of the image moves 1 px / frame,
  the near half 4 px / frame; a block crosses vertically (3 px / frame) over the far half."""
  rng = np.random.default_rng(seed)
  far, near = texture(rng, h, w + 4 * n + 8), texture(rng, h, w + 4 * n + 8)
  blob = texture(rng, 16, 20, (4, 5)) // 2 + 100
  frames, masks = [], []
  for i in range(n):
    img = np.concatenate([far[:h // 2, i:i + w], near[h // 2:, 4 * i:4 * i + w]])
    y0 = 4 + 3 * i
    img[y0:y0 + 16, 50:70] = blob
    m = np.zeros((h, w), bool)
    m[y0:y0 + 16, 50:70] = True
    frames.append(img)
    masks.append(m)
  return np.stack(frames), np.stack(masks)


def test_fundamental_model_explains_parallax_and_flags_the_crossing_block():
  frames, masks = parallax_sequence()
  fund = masking.MotionMasker(model="fundamental", threshold=1.0, scale=1.0, dilate=1)
  homo = masking.MotionMasker(model="homography", threshold=1.0, scale=1.0, dilate=1)
  for i, f in enumerate(frames):
    mf, mh = fund(f), homo(f)
    if i < 2:
      continue
    assert iou(mf, masks[i]) > 0.3, f"frame {i}: IoU {iou(mf, masks[i]):.2f}"
    assert mf[~masks[i]].mean() < 0.1
    # A single homography cannot explain two depths: it flags a whole depth layer as moving.
    assert mh[~masks[i]].mean() > 3 * mf[~masks[i]].mean()


def test_motion_mask_on_a_static_panning_scene_is_nearly_empty():
  _, _, clean = occluder_sequence()
  mk = masking.MotionMasker(model="homography", threshold=1.0, scale=1.0)
  out = [mk(f) for f in clean]
  assert max(o.mean() for o in out) < 0.05


def test_make_masker_specs():
  assert isinstance(masking.make_masker("none"), masking.NoMasker)
  assert isinstance(masking.make_masker("motion"), masking.MotionMasker)
  with pytest.raises(LcdError, match="none, motion or segmenter"):
    masking.make_masker("optical")
  with pytest.raises(LcdError, match="workdir"):
    masking.make_masker("segmenter:")
  with pytest.raises(LcdError, match="config.json"):
    masking.make_masker("segmenter:/nonexistent/dir")


@pytest.fixture(scope="module")
def tiny_encoder():
  from lcd_jax.detector.encoder import FeatureEncoder
  from lcd_jax.models.deconvnet import DeconvNetAE
  module = DeconvNetAE(input_size=(32, 64), stages=((4,), (8,)), lca_dim=8)
  variables = jax.jit(module.init)(jax.random.key(0), np.zeros((1, 32, 64, 1), np.float32))
  return FeatureEncoder((module, variables))


def _cos(a, b):
  return float(a @ b)


def test_masking_the_occluder_raises_revisit_similarity(tiny_encoder):
  """Revisit = the clean background; the query = the same view with a moving occluder. Filling
  the occluder's pixels brings the query's features closer to the revisit's.
  (The weight-free motion mask finds only ~40-60 % of the block here, and its misses and false
  alarms cancel the gain, see the report; so the test uses the true occluder mask.)"""
  frames, masks, clean = occluder_sequence()
  ref_low, ref_high = tiny_encoder.many(clean)
  raw_low, raw_high = tiny_encoder.many(frames)
  # Inpainting continues the background texture; a flat mean patch (the other fill) keeps hard
  # edges that this untrained encoder still sees, so on a textured background it is tested on
  # the world below, where the occluders differ more from the facades.
  # Only the high features (conv maps): the untrained LCA projection (low) mixes every pixel.
  filled = np.stack([masking.fill(f, m, "inpaint") for f, m in zip(frames, masks)])
  fil_low, fil_high = tiny_encoder.many(filled)
  for i in range(len(frames)):
    assert _cos(fil_high[i], ref_high[i]) > _cos(raw_high[i], ref_high[i]), f"frame {i}"
  assert np.abs(filled.astype(int) - clean).mean() < np.abs(frames.astype(int) - clean).mean()


def test_world_masking_raises_revisit_similarity(tiny_encoder):
  """World render of one pose with and without moving objects: filling the dynamic pixels
  brings the occluded view closer to the clean one (label mask = a perfect segmenter)."""
  from lcd_jax.data import world
  cfg = world.WorldConfig(frames=64, dynamic=400, blocks=2, size=(32, 64))
  seq = world.make_sequence(cfg)
  idx = np.arange(0, 64, 4)
  dyn, lab = world.render(seq.world, seq.poses[idx], seq.t[idx], dynamic=True, size=cfg.size)
  static, _ = world.render(seq.world, seq.poses[idx], seq.t[idx], dynamic=False, size=cfg.size)
  occluded = [k for k in range(len(idx)) if (lab[k] == 3).mean() > 0.03]
  assert len(occluded) >= 3, "the test world should show moving objects in several frames"
  for method in masking.FILLS:
    gains = []
    for k in occluded:
      filled = masking.fill(dyn[k], lab[k] == 3, method)
      hi = tiny_encoder.many(np.stack([dyn[k], filled, static[k]]))[1]
      gains.append(_cos(hi[1], hi[2]) - _cos(hi[0], hi[2]))
    assert np.mean(gains) > 0 and np.mean(np.array(gains) > 0) >= 0.6, f"{method}: gains {np.round(gains, 4)}"
