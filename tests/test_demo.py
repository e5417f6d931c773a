"""`make demo`'s job end to end on a tiny world: every promised file, a table with the model,
the detector and a baseline with the detector's stages."""

import json
import os

from lcd_jax.demo import run_demo


def test_demo_writes_every_output(tmp_path):
  workdir = str(tmp_path / "demo")
  summary = run_demo(workdir, steps=3, train_spec="synthetic:frames=300,seed=1,blocks=2,loops=3,speed=0.5,size=32x64,exclude=20",
                     eval_spec="synthetic:frames=240,seed=0,blocks=2,loops=1,speed=0.5,size=32x64,exclude=20", baselines=("hog",), overrides={"model.input_size": (32, 64), "batch_size": 8})
  methods = [r["method"] for r in summary["rows"]]
  assert methods == ["model", "detector", "hog", "hog+shift2+seq15+geo5"]
  staged = summary["rows"][3]
  assert "32 pixels high" in staged["verify_skipped"]   # frames this small are not verified, and the row says so
  for name in ("eval.json", "eval_pr.png", "eval_similarity.png", "world_frames.png", "world_gt.png",
               "model/config.json", "model/train_summary.json", "slam/slam_trajectory.png",
               "slam/trajectory_optimised.tum", "slam/slam_metrics.json"):
    assert os.path.getsize(os.path.join(workdir, name)) > 0, name
  with open(os.path.join(workdir, "eval.json")) as f:
    written = json.load(f)
  assert [r["method"] for r in written["rows"]] == methods
  assert written["rows"] == summary["rows"]
  with open(os.path.join(workdir, "slam", "slam_metrics.json")) as f:
    slam = json.load(f)
  assert summary["slam"]["ate_rmse_optimised"] == slam["ate_rmse_optimised"]
  assert slam["n_detected_loops"] == sum(1 for _ in open(os.path.join(workdir, "slam", "loops.csv"))) - 1
  det = summary["rows"][1]
  assert det["threshold"] == 2.5   # no held-out loops in the tiny training world: the config's threshold
