"""The main job on the built-in procedural world (`make demo`, `lcd demo`).

Trains the general place descriptor (`configs/general_siamese.py`: a Siamese triplet
embedding fused with HOG, whitened) on nine procedural worlds (its TRAINING_SEEDS), then scores
it per PROTOCOL.md on a world it has never seen (seed 0) beside the classic baselines (HOG
also after shift search, sequence matching and geometric re-ranking, the detector's stages:
`lcd eval --seq 15 --verify 5 --shift 2`), streams that world through the online detector
with its calibrated threshold, and
corrects the world's drifting odometry with the loops it reported (`lcd slam`).
Writes into the workdir: `model/` (the training workdir), `eval.json` with `eval_pr.png`
and `eval_similarity.png`, `world_frames.png` / `world_gt.png`, and `slam/` (trajectories,
`slam_metrics.json`, `slam_trajectory.png`).
"""

from __future__ import annotations

import os

from lcd_jax import api
from lcd_jax.config_utils import load_config
from lcd_jax.data.specs import load_dataset
from lcd_jax.data.world_figures import draw_world
from lcd_jax.detector.calibration import make_detector
from lcd_jax.detector.config import default_config
from lcd_jax.detector.evaluate import evaluate_result, metrics_row, process_sequence
from lcd_jax.eval import runner
from lcd_jax.slam import pipeline
from lcd_jax.slam.run import reported_loops, slam_inputs, write_outputs
from lcd_jax.train.loop import train_and_evaluate

CONFIGS = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "configs")
EVAL_WORLD = "synthetic:frames=2000,seed=0"
BASELINES = ("raw", "patchnorm", "hog")
STAGES = runner.Stages(seq=15, verify=5, shift=2)   # as the detector's defaults


def run_demo(workdir: str = "runs/demo", *, steps: int | None = None, train_spec: str | None = None,
             eval_spec: str = EVAL_WORLD, baselines=BASELINES, detector: bool = True,
             overrides: dict | None = None, stages: runner.Stages = STAGES) -> dict:
  """steps / train_spec / overrides: changes to configs/general_siamese.py (None: its own)."""
  os.makedirs(workdir, exist_ok=True)
  print(f"demo: 1/5 drawing the world into {workdir}/world_*.png")
  draw_world(eval_spec, workdir)
  changes = dict(overrides or {})
  if steps is not None:
    changes["num_steps"] = steps
  if train_spec is not None:
    changes["data"] = train_spec
  config = load_config(os.path.join(CONFIGS, "general_siamese.py"), changes)
  print(f"demo: 2/5 training the general descriptor on {config.data} ({config.num_steps} steps; rerun resumes)")
  model_dir = os.path.join(workdir, "model")
  train_and_evaluate(config, model_dir)
  model = api.load(model_dir)
  print(f"demo: 3/5 evaluating on the unseen world {eval_spec}")
  dataset = load_dataset(eval_spec)
  methods = {"model": runner.model_method(model)}
  methods.update({b: runner.baseline_method(b) for b in baselines})
  # The detector's stages offline for the strongest baseline only: the model's row with them
  # nearly repeats the detector's (the same R@1; README) and takes a minute.
  report = runner.evaluate(dataset, methods, stages=stages, staged_methods=("hog",))
  written = [os.path.join(workdir, n) for n in ("world_frames.png", "world_gt.png")]
  if detector:
    print("demo: 4/5 streaming it through the online detector")
    row, ranking, result = detector_row(model, model_dir, dataset)
    report.summary["rows"].insert(1, row)
    # Its PR curve beside the others, with the point its calibrated threshold picks.
    report.metrics["detector"] = {**ranking, "operating_point": (row["recall"], row["precision"])}
    print("demo: 5/5 correcting the drifting odometry with the detected loops (lcd slam)")
    slam = correct_world_map(eval_spec, reported_loops(result), os.path.join(workdir, "slam"))
    report.summary["slam"] = slam
    written.append(os.path.join(workdir, "slam", "slam_trajectory.png"))
  written = runner.write_outputs(report, dataset, os.path.join(workdir, "eval.json")) + written
  print(runner.format_table(report.summary))
  if detector:
    print(f"map: ATE {slam['ate_rmse_odometry']:.3f} (odometry) -> {slam['ate_rmse_optimised']:.3f} (optimised), "
          f"{slam['n_loops']} loop edges, {slam['n_false_loops']} false")
  print("demo: wrote " + ", ".join(written))
  return report.summary


def correct_world_map(eval_spec: str, loops, out_dir: str) -> dict:
  """`lcd slam` on the evaluation world with the detector's loops (the world renders its depth)."""
  world = load_dataset(eval_spec + ",depth=1")
  inputs = slam_inputs(world)
  result = pipeline.correct_map(inputs, loops, exclude=int(world.exclude))
  summary = write_outputs(out_dir, world, inputs, result)
  return {k: v for k, v in summary.items() if k.startswith(("ate_", "rpe_", "n_"))}


def detector_row(model, model_dir: str, dataset):
  """The online detector (default config, the model's calibrated threshold) over `dataset`
  -> (its eval row, the PR curve of its ranking, its `SequenceResult`)."""
  config = default_config()
  config.exclude = int(dataset.exclude) if dataset.exclude > 0 else int(config.exclude)
  det, _ = make_detector(model, config, workdir=model_dir, image_size=dataset.image_size,
                         in_sequence=dataset.queries is None)
  result = process_sequence(det, dataset.frames, dataset.queries, online=True)
  m = evaluate_result(result, dataset, exclude=int(det.config.exclude), curve=True)
  return metrics_row(m, det), m["ranking"], result
