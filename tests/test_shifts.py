"""Shift search (eval/shifts.py): shifted images, the combination rule, and its use by `lcd eval`."""

import dataclasses

import numpy as np
import pytest

from lcd_jax.data.dataset import CROSS_TRAVERSAL, Dataset
from lcd_jax.errors import LcdError
from lcd_jax.eval import runner, shifts


def test_shift_images_moves_columns_and_repeats_the_border():
  x = np.arange(2 * 3 * 8, dtype=np.uint8).reshape(2, 3, 8)
  right = shifts.shift_images(x, 3)
  np.testing.assert_array_equal(right[..., 3:], x[..., :5])
  np.testing.assert_array_equal(right[..., :3], np.repeat(x[..., :1], 3, axis=-1))
  left = shifts.shift_images(x[0], -2)   # one (H, W) image too
  np.testing.assert_array_equal(left[:, :6], x[0, :, 2:])
  np.testing.assert_array_equal(left[:, 6:], np.repeat(x[0, :, -1:], 2, axis=-1))
  assert shifts.shift_images(x, 0) is x


def test_offsets_are_symmetric_steps_of_the_width():
  p = shifts.ShiftParams(steps=2, step_fraction=1 / 16)
  assert p.offsets(336) == [(1, -21), (1, 21), (2, -42), (2, 42)]
  assert p.step_counts == [1, 1, 2, 2]
  assert p.offsets(8) == [(1, -1), (1, 1), (2, -2), (2, 2)]   # at least one pixel a step
  assert shifts.ShiftParams(steps=0).offsets(336) == []
  with pytest.raises(LcdError, match="fewer steps"):
    shifts.ShiftParams(steps=2, step_fraction=0.45).offsets(4)
  for bad in ({"steps": -1}, {"step_fraction": 0.0}, {"step_fraction": 0.6}, {"penalty": -0.1}):
    with pytest.raises(LcdError, match="shift"):
      shifts.ShiftParams(**bad)


def test_combine_keeps_the_best_shift_less_its_penalty():
  S = np.array([[0.0, 1.0, 2.0, 3.0]], np.float32)       # row spread sqrt(1.25)
  spread = np.sqrt(1.25)
  S1 = np.array([[5.0, 0.0, 0.0, 0.0]], np.float32)
  S2 = np.array([[0.0, 9.0, 0.0, 0.0]], np.float32)
  out = shifts.combine(S, [(1, S1), (2, S2)], penalty=0.5)
  np.testing.assert_allclose(out, [[5.0 - 0.5 * spread, 9.0 - 1.0 * spread, 2.0, 3.0]], rtol=1e-6)
  np.testing.assert_array_equal(shifts.combine(S, [], penalty=0.5), S)
  # The spread counts only the allowed entries of a row.
  allowed = np.array([[True, True, False, False]])
  np.testing.assert_allclose(shifts.row_spread(S, allowed), [[0.5]])


def _pixels(images):
  z = images.reshape(len(images), -1).astype(np.float32)
  z -= z.mean(1, keepdims=True)
  return z / np.linalg.norm(z, axis=1, keepdims=True)


def test_shift_search_finds_a_place_seen_with_another_heading():
  """Queries are the database slid sideways by one step: a pixel descriptor misses most of them,
  and with shift search finds them all; unshifted queries keep their matches."""
  rng = np.random.default_rng(0)
  db = (rng.random((12, 16, 64)) * 255).astype(np.uint8)
  db = np.repeat(np.repeat(db[:, ::4, ::4], 4, 1), 4, 2)    # blocky textures: a shift changes many pixels
  queries = shifts.shift_images(db, 4)[::-1].copy()          # one step of 1/16 of the width
  gt = np.eye(12, dtype=bool)[::-1].copy()

  def similarity(ds):
    return _pixels(ds.queries) @ _pixels(ds.frames).T

  method = runner.Method("pixels", similarity)
  ds = Dataset(name="shifted", protocol=CROSS_TRAVERSAL, frames=db, queries=queries, gt=gt, ordered=False)
  S = similarity(ds)
  S_shift = runner.shift_searched(method, ds, S, 2)
  # A method that describes its database once (`against`) gets the same matrix.
  against = dataclasses.replace(method, against=lambda d: lambda q: _pixels(q) @ _pixels(d.frames).T)
  np.testing.assert_array_equal(runner.shift_searched(against, ds, S, 2), S_shift)
  truth = gt.argmax(1)
  assert np.mean(S.argmax(1) == truth) < 0.5
  assert np.all(S_shift.argmax(1) == truth)
  aligned = dataclasses.replace(ds, queries=db[::-1].copy())
  assert np.all(runner.shift_searched(method, aligned, similarity(aligned), 2).argmax(1) == truth)
  report = runner.evaluate(ds, {"pixels": method}, timing=False, verbose=False, stages=runner.Stages(shift=2))
  rows = {r["method"]: r for r in report.summary["rows"]}
  assert rows["pixels+shift2"]["r_at_1"] == 1.0 > rows["pixels"]["r_at_1"]
