"""Preprocessing (seed 000): undistortion, four-point warp, photometric / geometric jitter, JAX batch augmentation."""

import chex
import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lcd_jax.data import preprocess as pp
from lcd_jax.errors import LcdError


def smooth_image(h=60, w=80, seed=0):
  """Random but smooth (so bilinear resampling is accurate), values well inside 0..255."""
  rng = np.random.default_rng(seed)
  small = rng.uniform(60, 195, (h // 8 + 1, w // 8 + 1)).astype(np.float32)
  return np.clip(cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC), 0, 255).astype(np.uint8)


CALIB = dict(fx=70.0, fy=72.0, cx=39.5, cy=29.0)


# ----------------------------------------------------------------------------- undistortion

def test_undistort_zero_distortion_is_identity():
  img = smooth_image()
  op = pp.Undistort(pp.Calibration(**CALIB, dist=(0.0,) * 5))
  out = op(img)
  assert out.shape == img.shape and out.dtype == np.uint8
  inner = (slice(2, -2), slice(2, -2))
  assert np.abs(out[inner].astype(int) - img[inner]).max() <= 1


def test_fisheye_zero_distortion_is_equidistant():
  """k1..k4 = 0 is the equidistant lens (r = f * theta), not a pinhole: identity only near the centre."""
  img = smooth_image()
  calib = pp.Calibration(**CALIB, dist=(0.0,) * 4, model="fisheye")
  out = pp.Undistort(calib)(img)
  yy, xx = np.mgrid[:img.shape[0], :img.shape[1]]
  centre = np.hypot(xx - CALIB["cx"], yy - CALIB["cy"]) < 8  # f * (tan(theta) - theta) < 0.05 px here
  assert np.abs(out[centre].astype(int) - img[centre]).max() <= 1
  ref = cv2.fisheye.undistortImage(img, calib.K, calib.D, Knew=calib.K)
  assert np.abs(out[5:-5, 5:-5].astype(int) - ref[5:-5, 5:-5]).max() <= 2


def test_undistort_matches_opencv_and_reuses_maps():
  img = smooth_image(seed=1)
  calib = pp.Calibration(**CALIB, dist=(-0.25, 0.08, 0.001, -0.002, 0.0))
  op = pp.Undistort(calib)
  out = op(img)
  ref = cv2.undistort(img, calib.K, calib.D)
  inner = (slice(5, -5), slice(5, -5))
  assert np.abs(out[inner].astype(int) - ref[inner]).max() <= 2
  assert np.abs(out.astype(int) - img).mean() > 2  # the distortion really does something
  maps = op.maps(img.shape)
  op(smooth_image(seed=2))
  assert op.maps(img.shape) is maps and len(op._maps) == 1  # one map per sequence, not per frame


def test_fisheye_matches_opencv():
  img = smooth_image(seed=3)
  calib = pp.Calibration(**CALIB, dist=(0.05, -0.01, 0.002, 0.0), model="fisheye")
  out = pp.Undistort(calib)(img)
  ref = cv2.fisheye.undistortImage(img, calib.K, calib.D, Knew=calib.K)
  inner = (slice(5, -5), slice(5, -5))
  assert np.abs(out[inner].astype(int) - ref[inner]).max() <= 2
  assert np.abs(out.astype(int) - img).mean() > 1


def test_calibration_validation_and_file(tmp_path):
  with pytest.raises(LcdError):
    pp.Calibration(**CALIB, dist=(0.1, 0.2), model="fisheye")
  with pytest.raises(LcdError):
    pp.Calibration(**CALIB, model="orthographic")
  p = tmp_path / "cam.json"
  p.write_text('{"fx": 70, "fy": 72, "cx": 39.5, "cy": 29, "dist": [0.1, 0, 0, 0], "model": "fisheye"}')
  c = pp.load_calibration(str(p))
  assert c.model == "fisheye" and c.D.tolist() == [0.1, 0, 0, 0]
  p.write_text('{"fx": 70}')
  with pytest.raises(LcdError, match="cam.json"):
    pp.load_calibration(str(p))


# ----------------------------------------------------------------------------- four-point transform

def test_four_point_maps_the_given_corners():
  src = np.array([[12, 8], [70, 15], [66, 55], [5, 48]], np.float32)   # tl, tr, br, bl
  shuffled = src[[2, 0, 3, 1]]
  M, (h, w) = pp.perspective_matrix(shuffled, out_hw=(40, 50))
  mapped = cv2.perspectiveTransform(src[None], M)[0]
  np.testing.assert_allclose(mapped, [[0, 0], [49, 0], [49, 39], [0, 39]], atol=1e-3)
  # The pixels too: a quadrilateral painted into a dark image fills the whole output.
  img = np.zeros((64, 80), np.uint8)
  cv2.fillConvexPoly(img, src.astype(np.int32), 200)
  out = pp.FourPoint(shuffled, out_hw=(40, 50))(img)
  assert out.shape == (40, 50)
  assert (out[2:-2, 2:-2] == 200).mean() > 0.97


def test_four_point_default_size_and_rotated_square():
  diamond = np.array([[40, 10], [70, 40], [40, 70], [10, 40]], np.float32)  # a square turned by 45 degrees
  ordered = pp.order_corners(diamond)
  assert len({tuple(p) for p in ordered.tolist()}) == 4
  _, (h, w) = pp.perspective_matrix(diamond)
  assert abs(h - 42) <= 1 and abs(w - 42) <= 1
  with pytest.raises(LcdError):
    pp.order_corners([[0, 0], [0, 0], [1, 1], [2, 0]])


# ----------------------------------------------------------------------------- photometric / geometric

def test_brightness_contrast_values_and_bounds():
  img = smooth_image()
  np.testing.assert_array_equal(pp.BrightnessContrast()(img), img)
  up = pp.adjust_brightness_contrast(img, brightness=0.1)
  assert np.abs(up.astype(int) - img - 26).max() <= 1  # 0.1 * 255 = 25.5
  flat = pp.adjust_brightness_contrast(img, contrast=0.0)
  assert np.ptp(flat) == 0 and abs(int(flat[0, 0]) - img.mean()) <= 0.5
  assert pp.adjust_brightness_contrast(img, brightness=2.0).min() == 255  # clipped, not wrapped
  op = pp.RandomBrightnessContrast(brightness=0.1, contrast=0.2)
  rng = np.random.default_rng(0)
  std0 = img.std()
  for _ in range(50):
    out = op(img, rng).astype(np.float64)
    assert abs(out.mean() - img.mean()) <= 0.1 * 255 + 1
    assert 0.8 * std0 - 1 <= out.std() <= 1.2 * std0 + 1


def test_shift_and_crop():
  img = smooth_image()
  s = pp.shift_image(img, 3, -2)
  np.testing.assert_array_equal(s[3:, :-2], img[:-3, 2:])
  np.testing.assert_array_equal(s[:3, 0], np.full(3, img[0, 2]))  # edge replicated
  rng = np.random.default_rng(1)
  for _ in range(10):
    out = pp.RandomShift(4)(img, rng)
    found = [(dy, dx) for dy in range(-4, 5) for dx in range(-4, 5)
             if np.array_equal(out, pp.shift_image(img, dy, dx))]
    assert found
  crop = pp.RandomCrop((0.6, 0.9))(img, rng)
  assert crop.shape == img.shape and crop.dtype == np.uint8 and not np.array_equal(crop, img)
  np.testing.assert_array_equal(pp.RandomCrop((1.0, 1.0))(img, rng), img)
  with pytest.raises(LcdError):
    pp.RandomCrop((0.0, 1.0))


def test_compose_is_deterministic_by_seed():
  img = smooth_image()
  pipeline = pp.compose(pp.Undistort(pp.Calibration(**CALIB, dist=(-0.1, 0.0, 0.0, 0.0))),
                        pp.RandomBrightnessContrast(0.2, 0.3), pp.RandomShift(0.05), pp.RandomCrop((0.7, 1.0)))
  seq = np.stack([img, smooth_image(seed=5), smooth_image(seed=6)])
  a = pp.apply(pipeline, seq, np.random.default_rng(7))
  b = pp.apply(pipeline, seq, np.random.default_rng(7))
  c = pp.apply(pipeline, seq, np.random.default_rng(8))
  assert a.shape == seq.shape
  np.testing.assert_array_equal(a, b)
  assert not np.array_equal(a, c)


# ----------------------------------------------------------------------------- JAX batch augmentation

def test_augment_batch_jit_shapes_and_bounds():
  x = jnp.asarray(np.stack([smooth_image(32, 48, s) for s in range(6)]) / 255.0, jnp.float32)
  key = jax.random.key(0)

  @jax.jit
  @chex.assert_max_traces(n=1)
  def step(rng, x):  # as the training code calls it: inside its own jitted step
    return pp.augment_batch(rng, x, brightness=0.1, contrast=0.2, shift=3)

  y = step(key, x)
  y2 = step(jax.random.key(1), x)  # new key, same shapes: no retrace
  chex.assert_shape(y, x.shape)
  assert y.dtype == x.dtype
  assert float(y.min()) >= 0.0 and float(y.max()) <= 1.0
  np.testing.assert_array_equal(np.asarray(step(key, x)), np.asarray(y))  # deterministic by key
  assert not np.allclose(y, y2)
  y4 = pp.augment_batch(key, x[..., None], brightness=0.1, contrast=0.2, shift=3)
  chex.assert_shape(y4, x.shape + (1,))
  np.testing.assert_allclose(y4[..., 0], y, atol=1e-6)
  with pytest.raises(TypeError, match="float"):
    pp.augment_batch(key, jnp.zeros((2, 4, 4), jnp.uint8))


def test_augment_batch_components():
  x = jnp.asarray(np.stack([smooth_image(24, 32, s) for s in range(8)]) / 255.0, jnp.float32)
  key = jax.random.key(3)
  np.testing.assert_array_equal(pp.augment_batch(key, x), x)  # all off = identity
  yb = np.asarray(pp.augment_batch(key, x, brightness=0.05))
  delta = (yb - np.asarray(x)).reshape(8, -1)
  assert np.allclose(delta, delta[:, :1], atol=1e-5)  # one offset per image (no clipping at these values)
  assert np.abs(delta).max() <= 0.05 + 1e-6 and np.ptp(delta[:, 0]) > 0
  ys = np.asarray(pp.augment_batch(key, x, shift=2))
  xn = np.asarray(x)
  for i in range(8):  # each output is an edge-replicated integer shift of its input
    assert any(np.array_equal(ys[i], pp.shift_image(xn[i], dy, dx)) for dy in range(-2, 3) for dx in range(-2, 3))
