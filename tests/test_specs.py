"""Dataset specs: one parser, one-line errors."""

import os
import subprocess
import sys

import numpy as np
import pytest

from lcd_jax.data.dataset import CROSS_TRAVERSAL, IN_SEQUENCE
from lcd_jax.data.specs import load_dataset, parse_spec
from lcd_jax.errors import LcdError
from tests.conftest import NORDLAND_A, REPO, need_shared


def test_parse_spec_path_and_options():
  s = parse_spec("npz:/data/x.npz,key=frames,size=32x64")
  assert (s.scheme, s.path, s.options) == ("npz", "/data/x.npz", {"key": "frames", "size": "32x64"})
  s = parse_spec("synthetic:frames=10,seed=3")
  assert s.path is None and s.options == {"frames": "10", "seed": "3"}


@pytest.mark.parametrize("spec, message", [
    ("nordland", "expected SCHEME:PATH"),
    ("tfds:foo", "unknown scheme"),
    ("npz:", "needs a path"),
    ("npz:/x.npz,oops", "must be key=value"),
    ("npz:/no/such/file.npz", "file not found"),
    ("folder:/no/such/dir", "no such image folder"),
])
def test_bad_specs_are_one_line_errors(spec, message):
  with pytest.raises(LcdError, match=message) as e:
    load_dataset(spec)
  assert "\n" not in str(e.value)


def test_npz_loader_keys_gt_resize_split_limit(tmp_path):
  imgs = np.random.default_rng(0).integers(0, 255, (20, 16, 32), dtype=np.uint8)
  gt = np.tril(np.ones((20, 20), bool), -5)
  path = tmp_path / "seq.npz"
  np.savez(path, frames=imgs, loops=gt)
  with pytest.raises(LcdError, match="key=NAME"):
    load_dataset(f"npz:{path}")
  ds = load_dataset(f"npz:{path},key=frames,gt=loops,size=8x16,split=val,exclude=3")
  assert ds.protocol == IN_SEQUENCE and ds.frames.shape == (4, 8, 16) and ds.gt.shape == (4, 4)
  assert ds.exclude == 3
  assert load_dataset(f"npz:{path},key=frames,limit=7").n_frames == 7
  np.savez(tmp_path / "bad.npz", images=np.zeros((3, 4, 4, 4, 4)))
  with pytest.raises(LcdError, match=r"expected images of shape \(N, H, W\)"):
    load_dataset(f"npz:{tmp_path / 'bad.npz'}")


def test_empty_and_corrupt_inputs(tmp_path):
  np.savez(tmp_path / "empty.npz", images=np.zeros((0, 8, 8), np.uint8))
  with pytest.raises(LcdError, match="empty"):
    load_dataset(f"npz:{tmp_path / 'empty.npz'}")
  (tmp_path / "junk.npz").write_bytes(b"not a zip")
  with pytest.raises(LcdError, match="not a readable .npz"):
    load_dataset(f"npz:{tmp_path / 'junk.npz'}")


def test_nordland_cross_traversal():
  ds = load_dataset(f"nordland:{need_shared(NORDLAND_A)}")
  assert ds.protocol == CROSS_TRAVERSAL and ds.frames.shape == (2682, 32, 64) and ds.queries.shape == ds.frames.shape
  assert ds.gt[10, 9] and ds.gt[10, 11] and not ds.gt[10, 12] and ds.tolerance == 0
  val = load_dataset(f"nordland:{NORDLAND_A},split=val")
  assert val.n_frames == 2682 - round(2682 * 0.8) and val.gt.shape == (val.n_frames, val.n_frames)
  np.testing.assert_array_equal(val.frames[0], ds.frames[round(2682 * 0.8)])


def test_cli_prints_one_line_error_without_traceback(tmp_path):
  workdir = str(tmp_path / "never")
  out = subprocess.run([sys.executable, "-m", "lcd_jax.cli", "train", "--config", "configs/deconvnet_ae.py",
                        "--workdir", workdir, "--config.data=npz:/no/such.npz"],
                       cwd=REPO, capture_output=True, text=True)
  assert out.returncode == 2
  assert out.stderr.strip().startswith("lcd train: error: /no/such.npz: file not found")
  assert "Traceback" not in out.stderr
  assert not os.path.exists(workdir)  # bad data leaves no half-made workdir
  out = subprocess.run([sys.executable, "-m", "lcd_jax.cli", "train", "--config", "configs/deconvnet_ae.py",
                        "--workdir", workdir, "--config.no_such_field=1"], cwd=REPO, capture_output=True, text=True)
  assert out.returncode == 2 and "no field 'no_such_field'" in out.stderr
