"""lcd slam --workdir MODEL --dataset SPEC [--odometry FILE] --out DIR [--false-loops F] [--robust cauchy]

Detects loops with the model's default online detector, measures each loop's relative
pose from its images (PnP with depth; position-only without), and corrects the odometry
with a gtsam pose graph (iSAM2, robust loop edges). Writes DIR/trajectory_{odometry,
optimised}.{tum,kitti}, DIR/loops.csv, DIR/slam_metrics.json (PROTOCOL.md's trajectory
keys, errors by evo) and DIR/slam_trajectory.png. A synthetic: spec renders depth itself.
"""

from __future__ import annotations

import json
import time

from lcd_jax.errors import require


def add_arguments(p):
  p.add_argument("--workdir", required=True, help="a `lcd train` workdir (the model that detects the loops)")
  p.add_argument("--dataset", required=True,
                 help="one sequence: synthetic:frames=2000,seed=0 (depth, odometry and poses built in), "
                      "kitti:DIR,seq=00 or folder:DIR (with --odometry)")
  p.add_argument("--odometry", help="odometry file, one pose per frame: x y heading | t x y heading | TUM | KITTI")
  p.add_argument("--out", required=True, help="folder for trajectories, loops.csv, slam_metrics.json and the plot")
  p.add_argument("--threshold", type=float, help="detector threshold (default: the model's calibrated one)")
  p.add_argument("--robust", choices=("cauchy", "huber", "none"), default="cauchy",
                 help="loss on loop edges (none = plain least squares)")
  p.add_argument("--false-loops", type=float, default=0.0, metavar="F",
                 help="robustness test: add F x (detected loops) wrong loop edges between random far-apart frames")
  p.add_argument("--proximity-sigma", type=float, default=1.0,
                 help="position-only loop edges (no depth, or no PnP pose): how far apart the two poses may "
                      "be (dataset units)")
  p.add_argument("--unposed", choices=("position", "none"), default="position",
                 help="loops PnP cannot pose (too few inliers): a position-only edge, or dropped")
  p.add_argument("--radius", type=float, default=1.0,
                 help="with ground-truth poses: a loop edge is true when its frames are this close")
  p.add_argument("--seed", type=int, default=0, help="seed of the injected false loops")
  p.add_argument("--no-progress", action="store_true", help="hide the progress bars")


def _spec_with_depth(spec: str) -> str:
  """synthetic: specs render depth for the relative poses unless the user chose otherwise."""
  if not spec.strip().lower().startswith("synthetic:") or "depth=" in spec:
    return spec
  return spec + ("" if spec.rstrip().endswith(":") else ",") + "depth=1"


def run(args) -> int:
  from lcd_jax.api import load
  from lcd_jax.data.specs import load_dataset
  from lcd_jax.slam import pipeline, posegraph
  from lcd_jax.slam.run import detect_loops, slam_inputs, write_outputs

  require(args.false_loops >= 0, f"--false-loops {args.false_loops}: give a fraction >= 0")
  require(args.proximity_sigma > 0 and args.radius > 0, "--proximity-sigma and --radius must be positive")
  t0 = time.perf_counter()
  model = load(args.workdir)
  dataset = load_dataset(_spec_with_depth(args.dataset))
  inputs = slam_inputs(dataset, args.odometry)       # a bad odometry file fails before detection
  progress = not args.no_progress
  loops, facts = detect_loops(model, dataset, workdir=args.workdir, threshold=args.threshold, progress=progress)
  params = pipeline.SlamParams(graph=posegraph.GraphParams(robust=args.robust),
                               proximity_sigma=args.proximity_sigma, unposed=args.unposed)
  result = pipeline.correct_map(inputs, loops, params, false_loops=args.false_loops, exclude=facts["exclude"],
                                seed=args.seed, progress=progress)
  if inputs.depth is None:
    print(f"lcd slam: {dataset.name} has no depth, so loops carry no relative pose; each is a position-only "
          f"edge (sigma {args.proximity_sigma})")
  summary = write_outputs(args.out, dataset, inputs, result, radius=args.radius,
                          extra={"robust": args.robust, "false_loop_fraction": args.false_loops, **facts,
                                 "seconds": round(time.perf_counter() - t0, 1)})
  print(json.dumps({k: v for k, v in summary.items() if not isinstance(v, (dict, list))}))
  return 0
