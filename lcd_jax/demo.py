"""The main job on the built-in procedural world (`make demo`, `lcd demo`).

Trains the general place descriptor (`configs/general_siamese.py`: a Siamese triplet
embedding fused with HOG, whitened) on three procedural worlds (seeds 1-3), then scores
it per PROTOCOL.md on a world it has never seen (seed 0) beside the classic baselines,
each also after sequence matching and geometric re-ranking (`lcd eval --seq 10 --verify 5`),
and streams that world through the online detector with its calibrated threshold.
Writes into the workdir: `model/` (the training workdir), `eval.json` with `eval_pr.png`
and `eval_similarity.png`, `world_frames.png` / `world_gt.png`.
"""

from __future__ import annotations

import os

from lcd_jax.config_utils import load_config
from lcd_jax.data.specs import load_dataset
from lcd_jax.detector.calibration import make_detector
from lcd_jax.detector.config import default_config
from lcd_jax.detector.evaluate import evaluate_result, process_sequence
from lcd_jax.eval import runner
from lcd_jax.data.world_figures import draw_world
from lcd_jax.train.loop import train_and_evaluate

CONFIGS = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "configs")
EVAL_WORLD = "synthetic:frames=2000,seed=0"
BASELINES = ("raw", "patchnorm", "hog")
STAGES = runner.Stages(seq=10, verify=5)


def run_demo(workdir: str = "runs/demo", *, steps: int | None = None, train_spec: str | None = None,
             eval_spec: str = EVAL_WORLD, baselines=BASELINES, detector: bool = True,
             overrides: dict | None = None, stages: runner.Stages = STAGES) -> dict:
  """steps / train_spec / overrides: changes to configs/general_siamese.py (None: its own)."""
  from lcd_jax import api
  os.makedirs(workdir, exist_ok=True)
  print(f"demo: 1/4 drawing the world into {workdir}/world_*.png")
  draw_world(eval_spec, workdir)
  changes = dict(overrides or {})
  if steps is not None:
    changes["num_steps"] = steps
  if train_spec is not None:
    changes["data"] = train_spec
  config = load_config(os.path.join(CONFIGS, "general_siamese.py"), changes)
  print(f"demo: 2/4 training the general descriptor on {config.data} ({config.num_steps} steps; rerun resumes)")
  model_dir = os.path.join(workdir, "model")
  train_and_evaluate(config, model_dir)
  model = api.load(model_dir)
  print(f"demo: 3/4 evaluating on the unseen world {eval_spec}")
  dataset = load_dataset(eval_spec)
  methods = {"model": runner.model_method(model)}
  methods.update({b: runner.baseline_method(b) for b in baselines})
  # Sequence matching and verification for the model and the strongest baseline (the ORB checks
  # take ~30 s a method here).
  report = runner.evaluate(dataset, methods, stages=stages, staged_methods=("model", "hog"))
  if detector:
    print("demo: 4/4 streaming it through the online detector")
    report.summary["rows"].insert(2, detector_row(model, model_dir, dataset))
  written = runner.write_outputs(report, dataset, os.path.join(workdir, "eval.json"))
  print(runner.format_table(report.summary))
  print("demo: wrote " + ", ".join(written + [os.path.join(workdir, n) for n in ("world_frames.png", "world_gt.png")]))
  return report.summary


def detector_row(model, model_dir: str, dataset) -> dict:
  """The online detector (default config, the model's calibrated threshold) over `dataset`."""
  config = default_config()
  config.exclude = int(dataset.exclude) if dataset.exclude > 0 else int(config.exclude)
  det, _ = make_detector(model, config, workdir=model_dir, image_size=dataset.image_size)
  result = process_sequence(det, dataset.frames, dataset.queries, online=True)
  m = evaluate_result(result, dataset, exclude=int(det.config.exclude))
  return {"method": "detector", **{k: round(float(m[k]), 6) for k in ("r_at_1", "r_at_100p", "ap")},
          "n_queries": int(m["n_queries"]), "ms_per_query": round(float(m["ms_per_query"]), 4),
          "threshold": round(float(det.config.threshold), 4), "precision": round(float(m["precision"]), 6),
          "recall": round(float(m["recall"]), 6)}
