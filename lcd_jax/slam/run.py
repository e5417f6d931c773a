"""`lcd slam` as library calls: dataset -> inputs, detector -> loops, loops -> map, map -> files.

    inputs = slam_inputs(dataset, odometry_path=None)
    loops = detect_loops(model, dataset, workdir=...)
    result = pipeline.correct_map(inputs, loops)
    summary = write_outputs(out_dir, dataset, inputs, result)
"""

from __future__ import annotations

import csv
import io
import os

import numpy as np

from lcd_jax.data.dataset import IN_SEQUENCE, Dataset
from lcd_jax.data.odometry import read_odometry
from lcd_jax.detector.calibration import make_detector
from lcd_jax.detector.config import default_config
from lcd_jax.detector.evaluate import process_sequence
from lcd_jax.errors import require
from lcd_jax.io_utils import atomic_write_json, atomic_write_text, save_figure
from lcd_jax.slam import figures, pipeline, trajectory

DEFAULT_RADIUS = 1.0   # units: a detected loop is true when its frames are this close (the world's GT radius)


def slam_inputs(dataset: Dataset, odometry_path: str | None = None) -> pipeline.SlamInput:
  """Frames, odometry (the file's, else the dataset's own), depth / K / ground truth where it has them."""
  require(dataset.protocol == IN_SEQUENCE, f"{dataset.name}: lcd slam needs one sequence (in-sequence protocol), "
                                           "not two traversals")
  e = dataset.extras
  stamps = None
  if odometry_path is not None:
    odometry, stamps = read_odometry(odometry_path, n_frames=len(dataset.frames))
  else:
    require("odometry" in e, f"{dataset.name}: this dataset carries no odometry; pass --odometry FILE "
                             "(one pose per frame: x y heading, TUM or KITTI lines)")
    odometry = e["odometry"]
  return pipeline.SlamInput(frames=dataset.frames, odometry=np.asarray(odometry, np.float64),
                            depth=e.get("depth"), intrinsics=e.get("intrinsics"),
                            ground_truth=None if "poses" not in e else np.asarray(e["poses"], np.float64),
                            timestamps=stamps)


def detect_loops(model, dataset: Dataset, *, workdir: str | None = None, threshold: float | None = None,
                 config=None, progress: bool = True) -> tuple[list, dict]:
  """The default online detector over the sequence -> ([(i, j, score), ...], detector facts)."""
  config = default_config() if config is None else config
  config.exclude = int(dataset.exclude) if dataset.exclude > 0 else int(config.exclude)
  det, source = make_detector(model, config, workdir=workdir, threshold=threshold, image_size=dataset.image_size,
                              progress=progress)
  r = process_sequence(det, dataset.frames, progress=progress)
  facts = {"threshold": float(det.config.threshold), "sequence": int(r.sequence), "threshold_source": source,
           "exclude": int(det.config.exclude), "verify_skipped": det.geometry_skipped}
  return reported_loops(r), facts


def reported_loops(result) -> list:
  """[(i, j, score), ...] of a detector's `SequenceResult`."""
  return [(int(i), int(result.candidates[i]), float(result.scores[i])) for i in np.nonzero(result.candidates >= 0)[0]]


def _loops_csv(result: pipeline.SlamResult, true_loops) -> str:
  buf = io.StringIO()
  w = csv.writer(buf, lineterminator="\n")
  w.writerow(["query", "match", "score", "kind", "inliers", "accepted", "true", "note"])
  edge_of = {(e.i, e.j): k for k, e in enumerate(result.edges)}
  for r in result.loops:
    k = edge_of.get((r.i, r.j))
    accepted = "" if k is None else int(result.accepted[k])
    true = "" if true_loops is None or k is None else int(true_loops[k])
    w.writerow([r.i, r.j, f"{r.score:.6f}", r.kind, r.inliers, accepted, true, r.reason])
  return buf.getvalue()


def write_outputs(out_dir: str, dataset: Dataset, inputs: pipeline.SlamInput, result: pipeline.SlamResult,
                  radius: float = DEFAULT_RADIUS, extra: dict | None = None) -> dict:
  """Trajectories (TUM, KITTI), loops.csv, slam_metrics.json and slam_trajectory.png in `out_dir`."""
  os.makedirs(out_dir, exist_ok=True)
  for name, poses in (("odometry", result.odometry), ("optimised", result.optimised)):
    trajectory.write_tum(os.path.join(out_dir, f"trajectory_{name}.tum"), poses, inputs.timestamps)
    trajectory.write_kitti(os.path.join(out_dir, f"trajectory_{name}.kitti"), poses)
  summary = {"dataset": dataset.name, "n_frames": len(inputs.frames), **(extra or {})}
  true_loops = None
  if inputs.ground_truth is not None:
    summary.update(pipeline.metrics(result, inputs.ground_truth, radius))
    true_loops = pipeline.loop_truth(result, inputs.ground_truth, radius)
  else:
    summary.update({"n_loops": len(result.edges), "note": "no ground-truth poses: trajectory errors not computed"})
  summary["n_position_only_loops"] = int(sum(r.kind == "position" for r in result.loops))
  if summary["n_position_only_loops"]:
    why = ("frames have no depth, so loops carry no relative pose" if inputs.depth is None else
           "these loops had too few PnP inliers for a relative pose")
    summary["position_only_note"] = f"{why}: each is a position-only edge (the two poses within the proximity sigma)"
  atomic_write_text(os.path.join(out_dir, "loops.csv"), _loops_csv(result, true_loops))
  atomic_write_json(os.path.join(out_dir, "slam_metrics.json"), summary)
  fig = figures.trajectory_figure(result, inputs.ground_truth, true_loops, summary, title=dataset.name)
  save_figure(fig, os.path.join(out_dir, "slam_trajectory.png"))
  return summary
