"""The procedural world: determinism, ground truth, labels, revisits, spec knobs."""

import math

import numpy as np
import pytest

from lcd_jax.data import world, world_render
from lcd_jax.data.specs import load_dataset
from lcd_jax.errors import LcdError

SIZE = "24x64"   # one tiny image size for every test: one compile per renderer variant


@pytest.fixture(scope="module")
def small():
  return world.load_synthetic(f"synthetic:frames=96,seed=3,size={SIZE},dynamic=120")


def _naive_gt(poses, radius, max_angle, gap):
  d = np.hypot(poses[:, None, 0] - poses[None, :, 0], poses[:, None, 1] - poses[None, :, 1])
  a = np.abs(np.angle(np.exp(1j * (poses[:, None, 2].astype(np.float64) - poses[None, :, 2]))))
  i, j = np.indices(d.shape)
  return (d <= radius) & (a <= math.radians(max_angle)) & (j <= i - max(gap, 1))


def test_same_seed_same_frames_other_seed_differs(small):
  again = world.load_synthetic(f"synthetic:frames=96,seed=3,size={SIZE},dynamic=120")
  np.testing.assert_array_equal(small.frames, again.frames)
  np.testing.assert_array_equal(small.extras["labels"], again.extras["labels"])
  other = world.load_synthetic(f"synthetic:frames=96,seed=4,size={SIZE},dynamic=120")
  assert np.mean(small.frames != other.frames) > 0.5
  assert not np.allclose(small.extras["poses"], other.extras["poses"])


def test_chunks_and_batches_do_not_change_pixels(small):
  chunks = list(world.iter_frames(f"synthetic:frames=96,seed=3,size={SIZE},dynamic=120", chunk=40, batch=32))
  assert [c.start for c in chunks] == [0, 40, 80]
  np.testing.assert_array_equal(np.concatenate([c.frames for c in chunks]), small.frames)
  np.testing.assert_array_equal(np.concatenate([c.labels for c in chunks]), small.extras["labels"])
  np.testing.assert_array_equal(np.concatenate([c.poses for c in chunks]), small.extras["poses"])


def test_dataset_shapes_and_defaults(small):
  assert small.protocol == "in-sequence"
  assert small.frames.shape == (96, 24, 64) and small.frames.dtype == np.uint8
  assert small.extras["poses"].shape == (96, 3) and small.extras["poses"].dtype == np.float32
  assert small.extras["labels"].shape == (96, 24, 64) and small.extras["labels"].dtype == np.uint8
  assert set(np.unique(small.extras["labels"])) <= {0, 1, 2, 3}
  assert small.exclude == 50 and small.tolerance == 2
  assert small.gt.shape == (96, 96) and small.gt.dtype == bool
  # Through the shared spec loader too, with its common options.
  ds = load_dataset(f"synthetic:frames=40,size={SIZE},limit=30,exclude=7")
  assert ds.frames.shape == (30, 24, 64) and ds.extras["labels"].shape == (30, 24, 64) and ds.exclude == 7


def test_gt_matches_poses():
  cfg = world.WorldConfig(frames=1500, seed=1, radius=1.2, max_angle=40.0, exclude=30)
  seq = world.make_sequence(cfg)
  gt = world.gt_matrix(seq.poses, cfg.radius, cfg.max_angle, cfg.gt_gap)
  np.testing.assert_array_equal(gt, _naive_gt(seq.poses, 1.2, 40.0, 30))
  assert not np.triu(gt).any()
  assert gt.any(1).sum() > 100, "the route should revisit places"
  # The sparse form is the same set, in small query chunks too.
  pairs = world.gt_pairs(seq.poses, cfg.radius, cfg.max_angle, cfg.gt_gap, chunk=97)
  np.testing.assert_array_equal(pairs, np.argwhere(gt))
  # Reverse traversals exist, and they are not revisits (headings differ by ~180 degrees).
  d = np.hypot(*(seq.poses[:, None, :2] - seq.poses[None, :, :2]).transpose(2, 0, 1))
  a = np.abs(np.angle(np.exp(1j * (seq.poses[:, None, 2] - seq.poses[None, :, 2]))))
  opposite = np.tril((d < 1.0) & (a > math.radians(150)), -30)
  assert opposite.any() and not (gt & opposite).any()


def test_dataset_gt_is_recomputable(small):
  p = small.extras["poses"]
  np.testing.assert_array_equal(small.gt, _naive_gt(p, 1.0, 35.0, 50))


def test_poses_stay_in_the_streets():
  seq = world.make_sequence(world.WorldConfig(frames=4000, seed=2, pose_noise=2.0))
  assert seq.world.is_open(seq.poses[:, 0], seq.poses[:, 1]).all()
  assert np.isfinite(seq.poses).all()
  step = np.hypot(*np.diff(seq.poses[:, :2], axis=0).T)
  assert step.max() < 0.25 * 1.5 + 0.1 and step.mean() > 0.15


def test_labels_cover_exactly_the_moving_objects():
  cfg = world.WorldConfig(frames=200, seed=5, size=(24, 64), dynamic=250, noise=6.0)
  seq = world.make_sequence(cfg)
  idx = np.arange(0, 200, 4)
  dyn_f, dyn_l = world.render_frames(seq, idx, dynamic=True)
  sta_f, sta_l = world.render_frames(seq, idx, dynamic=False)
  moving = dyn_l == 3
  assert moving.mean() > 0.005, "the test world should show moving objects"
  assert not (sta_l == 3).any()
  # Outside the objects nothing changes (noise included); labels of the scene agree.
  np.testing.assert_array_equal(dyn_f[~moving], sta_f[~moving])
  np.testing.assert_array_equal(dyn_l[~moving], sta_l[~moving])
  # Inside, the object was drawn: the pixels differ from the empty scene almost everywhere
  # (an object pixel may by chance have the grey level of the scene behind it).
  assert np.mean(dyn_f[moving] != sta_f[moving]) > 0.9
  # The public render() with explicit poses and times agrees with the sequence's frames.
  f2, l2 = world.render(seq.world, seq.poses[idx], seq.t[idx], dynamic=True,
                        looks={k: v[idx] for k, v in seq.looks.items()}, size=cfg.size)
  np.testing.assert_array_equal(f2, dyn_f)
  np.testing.assert_array_equal(l2, dyn_l)


def _zm_cos(a, b):
  a = a.reshape(len(a), -1).astype(np.float64)
  b = b.reshape(len(b), -1).astype(np.float64)
  a -= a.mean(1, keepdims=True)
  b -= b.mean(1, keepdims=True)
  return (a * b).sum(1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1) + 1e-9)


def test_revisits_look_alike_but_not_identical():
  ds = world.load_synthetic(f"synthetic:frames=700,seed=0,size={SIZE},loops=1,exclude=60")
  pairs = np.argwhere(ds.gt)
  assert len(pairs) > 100
  rng = np.random.default_rng(0)
  j_rand = rng.integers(0, len(ds.frames), size=len(pairs))
  far = np.abs(j_rand - pairs[:, 0]) > 60
  s_rev = _zm_cos(ds.frames[pairs[far, 0]], ds.frames[pairs[far, 1]])
  s_rand = _zm_cos(ds.frames[pairs[far, 0]], ds.frames[j_rand[far]])
  # Raw pixels see the revisit (seasons, light, noise and movers change it), but not always.
  assert s_rev.mean() > s_rand.mean() + 0.08, (s_rev.mean(), s_rand.mean())
  assert 0.6 < np.mean(s_rev > s_rand) < 0.98
  assert s_rev.max() < 0.995, "revisits must not be pixel-identical"


def test_spec_knobs_parse():
  cfg = world.parse_config("synthetic:")
  assert cfg == world.WorldConfig()
  assert cfg.frames == 2000 and cfg.size == (96, 336) and cfg.gt_gap == cfg.exclude == 50
  cfg = world.parse_config("synthetic:frames=10,seed=7,size=32x80,dynamic=0,alias=0.5,season=0,"
                           "light=1,noise=0,reverse=1,radius=2.5,max_angle=20,gap=10,fov=70,split=val")
  assert (cfg.frames, cfg.seed, cfg.size, cfg.dynamic, cfg.alias) == (10, 7, (32, 80), 0, 0.5)
  assert (cfg.season, cfg.light, cfg.noise, cfg.reverse) == (0.0, 1.0, 0.0, 1.0)
  assert (cfg.radius, cfg.max_angle, cfg.gt_gap, cfg.fov) == (2.5, 20.0, 10, 70.0)


@pytest.mark.parametrize("bad", [
    "synthetic:frames=0", "synthetic:frames=abc", "synthetic:frames=2.5", "synthetic:alias=2",
    "synthetic:noise=-1", "synthetic:radius=nan", "synthetic:colour=red", "synthetic:size=big",
    "synthetic:size=2x2", "synthetic:blocks=1", "synthetic:/some/path",
])
def test_bad_knobs_raise_lcd_error(bad):
  with pytest.raises(LcdError) as e:
    world.parse_config(bad)
  assert "\n" not in str(e.value)


def test_long_sequences_must_stream():
  with pytest.raises(LcdError, match="iter_frames"):
    world.load_synthetic("synthetic:frames=100000")


def test_render_rejects_bad_poses_and_compiles_once_per_shape(small):
  w = world.make_world(world.WorldConfig(seed=3, dynamic=120))
  with pytest.raises(LcdError):
    world.render(w, np.zeros((4, 2)), np.zeros(4), size=(24, 64))
  with pytest.raises(LcdError):
    world.render(w, np.zeros((4, 3)), np.zeros(5), size=(24, 64))
  fn = world_render.jitted_renderer(24, 64, 90.0, 50.0, True, 48)
  before = [s._cache_size() for s in fn.stages]
  pose = np.array([[w.street_x[1], w.street_y[1], 0.3]] * 300, np.float32)
  world.render(w, pose[:5], np.arange(5), size=(24, 64))
  world.render(w, pose, np.arange(300), size=(24, 64))
  assert [s._cache_size() for s in fn.stages] == before, "a new shape or world must not recompile"


def test_measure_render_speed_is_positive():
  assert world.measure_render_speed(size=(24, 64), batch=32, seconds=0.2) > 0


def test_cli_writes_pictures(tmp_path):
  from lcd_jax.cli import main
  out = tmp_path / "w"
  assert main(["world", "--spec", f"synthetic:frames=300,size={SIZE},loops=1", "--out", str(out), "--stream",
               "--chunk", "128"]) == 0
  for name in ("world_frames.png", "world_gt.png"):
    assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
  import json
  summary = json.loads((out / "world_summary.json").read_text())
  assert summary["stream_frames"] == 300 and summary["n_gt_pairs"] > 0
  pairs = np.load(out / "world_gt_pairs.npz")["pairs"]
  assert len(pairs) == summary["n_gt_pairs"]
  # What a robot logs: true poses, drifting odometry (files lcd slam reads) and the intrinsics.
  from lcd_jax.data.odometry import read_odometry
  seq = world.make_sequence(world.parse_config(f"synthetic:frames=300,size={SIZE},loops=1"))
  np.testing.assert_allclose(read_odometry(str(out / "world_poses.txt"), 300)[0], seq.poses, atol=1e-5)
  np.testing.assert_allclose(read_odometry(str(out / "world_odometry.txt"), 300)[0], seq.odometry, atol=1e-5)
  assert summary["odometry_drift_at_end"] > 0
  np.testing.assert_allclose(summary["intrinsics_at_zero_pitch"], seq.intrinsics[0],
                             atol=abs(seq.looks["pitch"][0]) + 1e-6)   # K's cy follows the pitch
  assert main(["world", "--spec", "synthetic:frames=-3", "--out", str(out)]) == 2
