"""Loops that fix the map: planar poses, the world's depth and odometry, PnP relative poses,
the gtsam pose graph (robust vs plain least squares), evo errors, odometry files, `lcd slam`."""

from __future__ import annotations

import csv
import json
import os

import cv2
import gtsam
import numpy as np
import pytest
from evo.tools import file_interface

from lcd_jax import geometry, se2
from lcd_jax.cli import main
from lcd_jax.data import world
from lcd_jax.data.odometry import read_odometry, write_planar
from lcd_jax.data.specs import load_dataset
from lcd_jax.errors import LcdError
from lcd_jax.slam import pipeline, posegraph, relpose, trajectory
from tests.conftest import tiny_ae_config


def random_poses(rng, n):
  return np.stack([rng.uniform(-5, 5, n), rng.uniform(-5, 5, n), rng.uniform(-np.pi, np.pi, n)], -1)


def test_planar_poses_agree_with_gtsam():
  rng = np.random.default_rng(0)
  a, b = random_poses(rng, 20), random_poses(rng, 20)
  for k in range(20):
    ga, gb = gtsam.Pose2(*a[k]), gtsam.Pose2(*b[k])
    as_array = lambda p: np.array([p.x(), p.y(), p.theta()])
    np.testing.assert_allclose(se2.between(a[k], b[k]), as_array(ga.between(gb)), atol=1e-9)
    np.testing.assert_allclose(se2.compose(a[k], b[k]), as_array(ga.compose(gb)), atol=1e-9)
  steps = se2.between(a[:-1], a[1:])
  np.testing.assert_allclose(se2.integrate(a[0], steps)[:, :2], a[:, :2], atol=1e-9)


def test_world_odometry_drifts_by_its_knobs_and_is_seeded():
  cfg = world.parse_config("synthetic:frames=600,seed=3")
  seq = world.make_sequence(cfg)
  exact = world.parse_config("synthetic:frames=600,seed=3,odom_noise=0,odom_heading=0,odom_bias=0")
  np.testing.assert_allclose(world.make_sequence(exact).odometry, seq.poses, atol=1e-3)
  err = np.hypot(*(seq.odometry[:, :2] - seq.poses[:, :2]).T)
  assert err[0] == 0 and err[-1] > 1.0 and err[-1] > err[100]          # drift grows with the distance
  np.testing.assert_array_equal(world.make_sequence(cfg).odometry, seq.odometry)


@pytest.fixture(scope="module")
def revisit():
  """Two views of one place (a true loop of world 0) and an unrelated frame, with depth."""
  cfg = world.parse_config("synthetic:frames=2000,seed=0,depth=1")
  seq = world.make_sequence(cfg)
  idx = [1753, 117, 1000]
  frames, _, depth = world.render_frames(seq, idx, with_depth=True, batch=4)
  return seq, idx, frames, depth


def test_depth_reprojects_one_frame_into_the_next(revisit):
  """Lifting frame a's wall pixels with their depth and K, moving them by the true relative pose
  and projecting them into frame b lands them on the same intensities (within sensor noise)."""
  seq = revisit[0]
  a, b = 300, 302
  frames, labels, depth = world.render_frames(seq, [a, b], with_depth=True, batch=4)
  K = seq.intrinsics
  v, u = np.nonzero((labels[0] == 2) & (depth[0] > 0))
  z = depth[0][v, u].astype(np.float64)
  P = np.stack([(u - K[a, 0, 2]) * z / K[a, 0, 0], (v - K[a, 1, 2]) * z / K[a, 1, 1], z], -1)
  uv = relpose._project_planar(se2.between(seq.poses[a], seq.poses[b]), P, K[b])
  h, w = frames.shape[1:]
  ok = (uv[:, 0] >= 0) & (uv[:, 0] < w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] < h - 1)
  moved = frames[1][np.rint(uv[ok, 1]).astype(int), np.rint(uv[ok, 0]).astype(int)].astype(float)
  warped = np.abs(frames[0][v, u][ok] - moved).mean()
  assert ok.mean() > 0.4 and warped < 0.45 * np.abs(frames[0].astype(float) - frames[1]).mean()


def test_pnp_recovers_the_relative_pose_of_a_loop_and_rejects_a_non_loop(revisit):
  seq, (i, j, other), frames, depth = revisit
  K = seq.intrinsics
  feats = [geometry.orb_features(f) for f in frames]
  r = relpose.relative_pose(feats[0], feats[1], depth[1], K[i], K[j])
  true = se2.between(seq.poses[j], seq.poses[i])
  assert r.ok and r.inliers >= 20 and r.residual_px < 2.0
  err = np.abs(r.pose - true)
  assert err[0] < 0.05 and err[1] < 0.05 and err[2] < 0.02
  assert np.all(err <= 4 * r.sigma)                                   # the covariance covers the error
  bad = relpose.relative_pose(feats[0], feats[2], depth[2], K[i], K[other])
  assert not bad.ok and "fewer than 20" in bad.reason


def _loop_problem(n_false: int, seed: int = 0):
  """World 0's route and drifting odometry, 60 true loop edges (noisy) and n_false confident wrong ones."""
  cfg = world.parse_config("synthetic:frames=2000,seed=0")
  seq = world.make_sequence(cfg)
  gt = world.gt_pairs(seq.poses, cfg.radius, cfg.max_angle, cfg.gt_gap)
  rng = np.random.default_rng(seed)
  sigma = np.array([0.03, 0.03, 0.01])
  edges = [posegraph.LoopEdge(int(i), int(j), se2.between(seq.poses[j], seq.poses[i]) + rng.normal(size=3) * sigma,
                              sigma) for i, j in gt[rng.choice(len(gt), 60, replace=False)]]
  edges += pipeline.inject_false_loops(n_false, len(seq.poses), cfg.exclude, seed)
  return seq, edges


def test_robust_graph_corrects_the_map_and_survives_false_loops():
  """Targets of issue 20 on the trajectory alone: ATE >= 5x lower than odometry; with 10% false
  loops still >= 3x lower, while plain least squares over the same edges fails."""
  seq, edges = _loop_problem(n_false=0)
  odo_ate = trajectory.ape_rmse(seq.odometry, seq.poses)
  online = pipeline.run_online(seq.odometry, edges)
  assert trajectory.ape_rmse(online, seq.poses) < odo_ate / 5
  seq, edges = _loop_problem(n_false=6)
  online = pipeline.run_online(seq.odometry, edges)
  plain, _ = posegraph.optimise(seq.odometry, edges, posegraph.GraphParams(robust="none"))
  robust_ate, plain_ate = trajectory.ape_rmse(online, seq.poses), trajectory.ape_rmse(plain, seq.poses)
  assert robust_ate < odo_ate / 3 and plain_ate > 3 * robust_ate
  gnc, inliers = posegraph.optimise(seq.odometry, edges, method="gnc")
  assert trajectory.ape_rmse(gnc, seq.poses) < odo_ate / 3 and not inliers[-6:].any() and inliers[:60].mean() > 0.9


def test_evo_errors_ignore_a_rigid_motion_and_see_an_offset():
  rng = np.random.default_rng(1)
  ref = se2.integrate(np.zeros(3), np.c_[np.full(300, 0.2), np.zeros(300), rng.normal(0, 0.05, 300)])
  moved = se2.compose(np.array([3.0, -2.0, 0.7]), ref)                # the same path, elsewhere
  assert trajectory.ape_rmse(moved, ref) < 1e-6
  bent = ref.copy()
  bent[150:, 1] += 1.0                                                # a jump of 1 at frame 150
  e = trajectory.errors(bent, ref)
  assert 0.2 < e["ate_rmse"] < 1.0 and e["rpe_rmse"]["1"] == pytest.approx(1 / np.sqrt(300), rel=0.05)


def test_odometry_files_in_every_format_and_their_errors(tmp_path):
  rng = np.random.default_rng(2)
  poses = se2.integrate(np.zeros(3), np.c_[np.full(9, 0.5), np.zeros(9), rng.normal(0, 0.2, 9)])
  p3 = str(tmp_path / "o.txt")
  write_planar(p3, poses)
  np.testing.assert_allclose(read_odometry(p3, 10)[0], poses, atol=1e-5)
  tum, kitti = str(tmp_path / "o.tum"), str(tmp_path / "o.kitti")
  trajectory.write_tum(tum, poses, np.arange(10) * 0.1)
  trajectory.write_kitti(kitti, poses)
  got, stamps = read_odometry(tum, 10)
  np.testing.assert_allclose(got, poses, atol=1e-5)
  np.testing.assert_allclose(stamps, np.arange(10) * 0.1)
  assert file_interface.read_kitti_poses_file(kitti).num_poses == 10
  # A KITTI camera path straight ahead along z: forward 1 per frame, no turn.
  cam = np.tile(np.eye(3, 4), (5, 1, 1))
  cam[:, 2, 3] = np.arange(5)
  kp = str(tmp_path / "cam.txt")
  np.savetxt(kp, cam.reshape(5, 12))
  np.testing.assert_allclose(read_odometry(kp)[0], np.c_[np.arange(5), np.zeros(5), np.zeros(5)], atol=1e-9)
  with pytest.raises(LcdError, match="9 poses for 10 frames"):
    np.savetxt(p3, poses[:9])
    read_odometry(p3, 10)
  back = np.c_[[0.0, 0.2, 0.1], np.zeros((3, 3))]
  np.savetxt(p3, back)
  with pytest.raises(LcdError, match="timestamps out of order at line 3"):
    read_odometry(p3)
  np.savetxt(p3, np.zeros((3, 5)))
  with pytest.raises(LcdError, match="5 numbers per line"):
    read_odometry(p3)
  with pytest.raises(LcdError, match="odometry file not found"):
    read_odometry(str(tmp_path / "none.txt"))


SLAM_WORLD = "synthetic:frames=240,blocks=2,loops=1,speed=0.5,exclude=20"


def test_lcd_slam_end_to_end_writes_files_whose_numbers_evo_reproduces(tmp_path, capsys):
  from lcd_jax.train.loop import train_and_evaluate
  wd = str(tmp_path / "ae")
  train_and_evaluate(tiny_ae_config(SLAM_WORLD + ",size=32x64"), wd, progress=False)
  out = str(tmp_path / "slam")
  rc = main(["slam", "--workdir", wd, "--dataset", SLAM_WORLD, "--out", out, "--threshold", "-100",
             "--false-loops", "0.1", "--no-progress"])
  assert rc == 0
  m = json.load(open(os.path.join(out, "slam_metrics.json")))
  for key in ("ate_rmse_odometry", "ate_rmse_optimised", "rpe_rmse_odometry", "rpe_rmse_optimised", "n_loops",
              "n_false_loops"):
    assert key in m
  gt = world.make_sequence(world.parse_config(SLAM_WORLD)).poses
  est = read_odometry(os.path.join(out, "trajectory_optimised.tum"))[0]
  assert m["ate_rmse_optimised"] == pytest.approx(trajectory.ape_rmse(est, gt), rel=1e-4)
  odo = read_odometry(os.path.join(out, "trajectory_odometry.tum"))[0]
  assert m["ate_rmse_odometry"] == pytest.approx(trajectory.ape_rmse(odo, gt), rel=1e-4)
  rows = list(csv.DictReader(open(os.path.join(out, "loops.csv"))))
  assert len(rows) == m["n_detected_loops"] + m["n_injected_loops"] and m["n_injected_loops"] >= 1
  assert {r["kind"] for r in rows} <= {"pnp", "position"}    # unposed loops become position-only edges
  assert m["ate_rmse_optimised"] < 1.5 * m["ate_rmse_odometry"]     # the injected false loops do not wreck it
  assert os.path.getsize(os.path.join(out, "slam_trajectory.png")) > 10_000
  # An image folder with an odometry file: no depth, so position-only loop edges, and it says so.
  folder = tmp_path / "frames"
  folder.mkdir()
  frames = load_dataset(SLAM_WORLD + ",size=48x128").frames
  for k, f in enumerate(frames):
    cv2.imwrite(str(folder / f"{k:04d}.png"), f)
  odo_file = str(tmp_path / "odo.txt")
  write_planar(odo_file, world.make_sequence(world.parse_config(SLAM_WORLD)).odometry)
  out2 = str(tmp_path / "slam_folder")
  rc = main(["slam", "--workdir", wd, "--dataset", f"folder:{folder}", "--odometry", odo_file, "--out", out2,
             "--threshold", "-100", "--no-progress"])
  assert rc == 0 and "no depth" in capsys.readouterr().out
  m2 = json.load(open(os.path.join(out2, "slam_metrics.json")))
  assert m2["n_position_only_loops"] == m2["n_loops"] > 0 and "ate_rmse_optimised" not in m2
  assert {r["kind"] for r in csv.DictReader(open(os.path.join(out2, "loops.csv")))} == {"position"}
  # Bad input: odometry of the wrong length names the file and the fix.
  bad = str(tmp_path / "short.txt")
  write_planar(bad, gt[:100])
  rc = main(["slam", "--workdir", wd, "--dataset", SLAM_WORLD, "--odometry", bad, "--out", out, "--no-progress"])
  assert rc == 2 and "100 poses for 240 frames" in capsys.readouterr().err
