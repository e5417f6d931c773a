"""The main job on the built-in procedural world (`make demo`, `lcd demo`).

Trains the best learned pipeline so far (`configs/world_siamese.py`: seed 002's
encoder as a Siamese triplet embedding, from scratch, see the README's ablation)
on one world (seed 1), evaluates it per PROTOCOL.md on an unseen world (seed 0)
beside the online detector and the classic baselines, and
writes into the workdir: `model/` (the training workdir), `eval.json` with
`eval_pr.png` and `eval_similarity.png`, `world_frames.png` / `world_gt.png`.
"""

from __future__ import annotations

import os

from lcd_jax.config_utils import load_config

CONFIGS = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "configs")
TRAIN_WORLD = "synthetic:frames=2000,seed=1"
EVAL_WORLD = "synthetic:frames=2000,seed=0"
BASELINES = ("raw", "patchnorm", "hog", "seqslam")


def run_demo(workdir: str = "runs/demo", *, steps: int = 400, train_spec: str = TRAIN_WORLD,
             eval_spec: str = EVAL_WORLD, baselines=BASELINES, detector: bool = True,
             overrides: dict | None = None) -> dict:
  """overrides: extra config overrides of configs/world_siamese.py (e.g. a smaller model.input_size)."""
  from lcd_jax import api
  from lcd_jax.cli import world as world_cli
  from lcd_jax.data.specs import load_dataset
  from lcd_jax.eval import runner
  from lcd_jax.train.loop import train_and_evaluate

  os.makedirs(workdir, exist_ok=True)
  print(f"demo: 1/3 drawing the world into {workdir}/world_*.png")
  world_cli.draw(eval_spec, workdir)
  print(f"demo: 2/3 training the Siamese triplet embedding on {train_spec} ({steps} steps; rerun resumes)")
  config = load_config(os.path.join(CONFIGS, "world_siamese.py"), {"data": train_spec, "num_steps": steps, **(overrides or {})})
  model_dir = os.path.join(workdir, "model")
  train_and_evaluate(config, model_dir)
  model = api.load(model_dir)
  print(f"demo: 3/3 evaluating on the unseen world {eval_spec}")
  dataset = load_dataset(eval_spec)
  methods = {"model": runner.model_method(model)}
  methods.update({b: runner.baseline_method(b) for b in baselines})
  report = runner.evaluate(dataset, methods)
  if detector:
    report.summary["rows"].insert(1, detector_row(model, dataset))
  written = runner.write_outputs(report, dataset, os.path.join(workdir, "eval.json"))
  print(runner.format_table(report.summary))
  print("demo: wrote " + ", ".join(written + [os.path.join(workdir, n) for n in ("world_frames.png", "world_gt.png")]))
  return report.summary


def detector_row(model, dataset) -> dict:
  """The online two-tier detector (default thresholds) streamed over `dataset`, as a PROTOCOL.md row."""
  from lcd_jax.detector.config import default_config
  from lcd_jax.detector.detector import LoopDetector
  from lcd_jax.detector.evaluate import calibration_frames, evaluate_result, process_sequence
  config = default_config()
  config.exclude = int(dataset.exclude) if dataset.exclude > 0 else int(config.exclude)
  det = LoopDetector(config, model)
  frames = calibration_frames(model, "train")
  if frames is not None:
    det.calibrate(frames)
  result = process_sequence(det, dataset.frames, dataset.queries, online=True)
  m = evaluate_result(result, dataset, exclude=int(det.config.exclude))
  return {"method": "detector", **{k: round(float(m[k]), 6) for k in ("r_at_1", "r_at_100p", "ap")},
          "n_queries": int(m["n_queries"]), "ms_per_query": round(float(m["ms_per_query"]), 4)}
