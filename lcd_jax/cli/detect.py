"""lcd detect --workdir DIR (--dataset SPEC | --images FOLDER) --out loops.csv [--json METRICS]
           [--calib CAMERA.yaml] [--warp X1:Y1:X2:Y2:X3:Y3:X4:Y4]
           [--alpha A --beta B --gamma G] [--mask none|segmenter:DIR|motion] [--save-map FILE] [--load-map FILE]
           [--sweep configs/detector_sweep.py]

Streams a sequence through the online two-tier loop detector (seed 001) built
on the model of a `lcd train` workdir (autoencoder or Siamese). Writes the
reported loops as CSV rows `query,match,score,verified` (frame ids; verified is
1 / 0 with --geometric, empty otherwise). With ground truth, --json writes
PROTOCOL.md's metrics (method `detector`: every query's best match ranked by its score),
and the operating point of the reported loops beside them (precision, recall,
reported_r_at_1 / _r_at_100p / _ap). Cross-traversal data (Nordland):
the database traversal is streamed into the map, then each query frame is
looked up; rows then read `query` = query frame, `match` = database frame.
"""

from __future__ import annotations

import csv
import io
import json
import os
import sys

import numpy as np

from lcd_jax.errors import require
from lcd_jax.eval import protocol, sequence

ACCEPTS_OVERRIDES = True   # --config.FIELD=VALUE overrides detector config fields


def add_arguments(p):
  p.add_argument("--workdir", required=True, help="a `lcd train` workdir (autoencoder or siamese)")
  src = p.add_mutually_exclusive_group(required=True)
  src.add_argument("--dataset", help="a dataset spec, e.g. synthetic:frames=2000,seed=1 or nordland:PATH,split=val")
  src.add_argument("--images", help="a folder of frames (natural sort order), no ground truth")
  p.add_argument("--calib", metavar="FILE",
                 help="undistort every frame with this camera calibration (OpenCV YAML or JSON: camera_matrix, "
                      "distortion_coefficients, model pinhole|fisheye); the spec option calib=FILE")
  p.add_argument("--warp", metavar="X1:Y1:X2:Y2:X3:Y3:X4:Y4",
                 help="four-point transform of this quadrilateral (pixels of the undistorted frame) to a "
                      "rectangle; the spec option warp=")
  p.add_argument("--out", help="CSV of reported loops (query,match,score,verified); with --sweep: markdown tables")
  p.add_argument("--json", dest="json_path", help="write PROTOCOL.md metrics here (needs ground truth)")
  p.add_argument("--config", help="detector config file with get_config() (default: configs/detector.py defaults)")
  p.add_argument("--alpha", type=float, help="Data(H) threshold (key-frame ranges)")
  p.add_argument("--beta", type=float, help="key-frame threshold (similarity to the reference frame, or for the frame after a key frame to that key frame)")
  p.add_argument("--gamma", type=float, help="Data(L) threshold (loop acceptance)")
  p.add_argument("--exclude", type=int, help="exclusion window in frames (default: the dataset's, else the config's)")
  p.add_argument("--consistency", type=int, help="k consecutive agreeing detections before a loop is reported")
  p.add_argument("--mode", choices=("sequence", "two_tier", "single"),
                 help="sequence (default: sequence-matched, verified), two_tier (seed 001) or single (Data(L) argmax)")
  p.add_argument("--threshold", type=float,
                 help="mode sequence: report loops scoring >= T (default: the model's calibrated threshold, "
                      "fitted once on its validation data into WORKDIR/detector_calibration.json)")
  p.add_argument("--mask", help="dynamic-object masking: none | motion | segmenter:WORKDIR")
  p.add_argument("--fill", choices=("mean", "inpaint"), help="how masked pixels are filled")
  p.add_argument("--geometric", action="store_true", help="verify loops with ORB + RANSAC fundamental matrix")
  p.add_argument("--calibrate", default="train",
                 help="frames for the feature centring mean: train (the model's training data, default; across "
                      "traversals the map's own frames), none (the stream's first frames), or a dataset spec; "
                      "across traversals each query is centred on the queries' running mean, shrunk to it")
  p.add_argument("--save-map", help="save the map (atomically) here at the end")
  p.add_argument("--load-map", help="resume from a saved map (frames continue its stream)")
  p.add_argument("--sweep", help="a sweep config (get_sweep() -> alpha/gamma points): print seed 001's Table I")
  p.add_argument("--ablate-masks",
                 help="comma-separated maskers (none, motion, segmenter:DIR, labels = the dataset's GT labels): "
                      "print the masking ablation table")
  p.add_argument("--batch", action="store_true",
                 help="encode all frames in batches first (faster; ms_per_query then excludes encoding)")
  p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
  p.epilog = "Any --config.FIELD=VALUE overrides a detector config field, e.g. --config.top_k=8."


def _config(args):
  from lcd_jax.config_utils import apply_overrides, load_config
  from lcd_jax.detector.config import default_config
  config = load_config(args.config, args.overrides) if args.config else apply_overrides(default_config(),
                                                                                         args.overrides)
  for name in ("alpha", "beta", "gamma", "consistency", "mode", "mask", "fill"):
    v = getattr(args, name)
    if v is not None:
      config[name] = type(config[name])(v)
  if args.geometric:
    config.geometric.enabled = True
  return config


def _cli_overrides(args) -> dict:
  """The thresholds given on the command line (applied to a loaded map's config)."""
  out = {k: getattr(args, k) for k in ("alpha", "beta", "gamma", "consistency", "mask", "fill")
         if getattr(args, k) is not None}
  if args.exclude is not None:
    out["exclude"] = args.exclude
  if args.geometric:
    out["geometric.enabled"] = True
  return out


def _camera_options(args) -> dict:
  """--calib / --warp as the spec options calib= / warp= (they override the spec's own)."""
  return {k: v for k, v in (("calib", args.calib), ("warp", args.warp)) if v is not None}


def _exclude(args, dataset, config) -> int:
  """--exclude, else the dataset's window; a scored dataset that sets none gets PROTOCOL.md's
  (1 frame), as `lcd eval` scores it, so the two report on the same queries; a stream without
  ground truth, the config's."""
  if args.exclude is not None:
    require(args.exclude >= 1, f"--exclude {args.exclude}: the exclusion window must be >= 1 frame")
    return int(args.exclude)
  if dataset.exclude > 0:
    return int(dataset.exclude)
  if dataset.gt is not None:
    w = protocol.effective_exclude(dataset)
    print(f"lcd detect: {dataset.name} sets no exclusion window: using PROTOCOL.md's {w} frame, as lcd eval "
          "does (pass --exclude W, or exclude=W in the spec, for another)", file=sys.stderr)
    return w
  return int(config.exclude)


def _write_csv(path: str, rows) -> None:
  from lcd_jax.io_utils import atomic_write_text
  buf = io.StringIO()
  w = csv.writer(buf, lineterminator="\n")
  w.writerow(["query", "match", "score", "verified"])
  for q, m, s, v in rows:
    w.writerow([int(q), int(m), f"{float(s):.6f}", "" if v is None or v < 0 else int(v)])
  atomic_write_text(path, buf.getvalue())


def run(args) -> int:
  from lcd_jax.api import load
  from lcd_jax.data.dataset import CROSS_TRAVERSAL
  from lcd_jax.data.preprocess import CameraCorrection
  from lcd_jax.data.specs import load_dataset
  from lcd_jax.detector.detector import LoopDetector
  from lcd_jax.io_utils import atomic_write_json

  require(args.out or args.sweep or args.json_path or args.save_map,
          "nothing to write: pass --out loops.csv (and/or --json, --save-map, --sweep)")
  camera = _camera_options(args)
  CameraCorrection.from_options(**camera)  # a bad --calib / --warp fails before the model loads
  model = load(args.workdir)
  spec = args.dataset if args.dataset else f"folder:{args.images}"
  dataset = load_dataset(spec, **camera)
  cross = dataset.protocol == CROSS_TRAVERSAL
  config = _config(args)
  progress = not args.no_progress
  sequence_skipped = None
  if not dataset.ordered and int(config.sequence) != 1 and str(config.mode) == "sequence":
    sequence_skipped = sequence.UNORDERED
    config.sequence = 1
    print(f"lcd detect: {spec}: {sequence_skipped}", file=sys.stderr)

  if args.sweep:
    return _run_sweep(args, model, dataset, config, progress)
  if args.ablate_masks:
    return _run_ablation(args, model, dataset, config, progress)

  if not cross:
    config.exclude = _exclude(args, dataset, config)
    require(not args.json_path or dataset.gt is not None or args.load_map,
            f"{spec}: no ground truth, so --json has nothing to score; pass a dataset with ground truth")
    if not args.load_map:
      protocol.require_longer_than_window(spec, len(dataset.frames), int(config.exclude))
  from lcd_jax.detector.evaluate import resume_stream
  if args.load_map:
    det = LoopDetector.load(args.load_map, model, config_overrides=_cli_overrides(args) or None)
  else:
    from lcd_jax.detector.calibration import make_detector
    given = args.threshold if args.threshold is not None else (
        float(config.threshold) if any(o.startswith("--config.threshold") for o in args.overrides or []) else None)
    det, threshold_source = make_detector(model, config, workdir=args.workdir, threshold=given,
                                          image_size=dataset.image_size, in_sequence=dataset.queries is None,
                                          centre_frames=args.calibrate, progress=progress)

  metrics = None
  if args.load_map:
    threshold_source = "map"
  if len(det) == 0:
    from lcd_jax.detector.evaluate import evaluate_result, metrics_row, process_sequence
    # A mean the user chose centres the map across traversals too; by default the map's own mean does.
    r = process_sequence(det, dataset.frames, dataset.queries if cross else None, online=not args.batch,
                         centre_on_map=args.calibrate == "train", progress=progress)
    rows = [(i, r.candidates[i], r.scores[i], r.verified[i]) for i in range(len(r.candidates)) if r.candidates[i] >= 0]
    if dataset.gt is not None:
      metrics = evaluate_result(r, dataset, exclude=int(det.config.exclude), curve=True)
    if not rows:
      _note_no_loop(det, r, threshold_source)
  else:
    rows = resume_stream(det, dataset, progress=progress)
    if args.json_path:
      print("lcd detect: note: metrics are skipped when resuming a map (--load-map): the ground truth of "
            "this dataset does not cover the frames already in the map", file=sys.stderr)

  if args.out:
    _write_csv(args.out, rows)
  if args.save_map:
    det.save(args.save_map)
  summary = {"frames": len(dataset.frames), "map_frames": len(det), "key_frames": det.n_keyframes,
             "loops": len(rows)}
  if det.n_words:   # the ORB-word row's weight on this stream at its end (word_row.py)
    summary["words_weight"] = round(det.word_weight(in_sequence=not cross), 4)
  if args.json_path:
    require(dataset.gt is not None or args.load_map,
            f"{spec}: no ground truth, so --json has nothing to score; pass a dataset with ground truth")
    if metrics is not None:
      row = metrics_row(metrics, det)
      row.update({"alpha": float(det.config.alpha), "beta": float(det.config.beta), "gamma": float(det.config.gamma),
                  "exclude": int(metrics["exclude"]), "mode": str(det.config.mode), "mask": str(det.config.mask),
                  "threshold_source": threshold_source, "verify_skipped": det.geometry_skipped,
                  "sequence_skipped": sequence_skipped,
                  "timing": "batch" if args.batch else "online"})
      atomic_write_json(args.json_path, {"dataset": spec, "protocol": dataset.protocol,
                                         "n_frames": int(metrics["n_frames"]), "rows": [row]})
      summary.update({k: metrics[k] for k in ("r_at_1", "r_at_100p", "ap", "accuracy", "ms_per_query")})
  print(json.dumps(summary))
  return 0


def _note_no_loop(det, result, threshold_source: str) -> None:
  """Says so when no candidate reached the gate, with the best score, so a silent empty CSV
  does not pass for a place without loops."""
  finite = result.raw_scores[np.isfinite(result.raw_scores)]
  if len(finite) == 0:
    return
  best = f"the best candidate scored {float(finite.max()):.3g}"
  if str(det.config.mode) != "sequence":
    print(f"lcd detect: note: no loop passed gamma {float(det.config.gamma):.3g} (with consistency "
          f"{int(det.config.consistency)}); {best}: pass a lower --gamma to see more", file=sys.stderr)
    return
  print(f"lcd detect: note: no loop reached the threshold {float(det.config.threshold):.3g} of {result.sequence}-query "
        f"sequences ({threshold_source}); {best}: pass a lower --threshold to see more", file=sys.stderr)


def _run_sweep(args, model, dataset, config, progress) -> int:
  from lcd_jax.config_utils import load_module
  from lcd_jax.detector.sweep import markdown_tables, run_sweep
  module = load_module(args.sweep)
  require(hasattr(module, "get_sweep"), f"{args.sweep}: a sweep config must define get_sweep()")
  if args.config is None:
    config = _config(argparse_copy(args, config=args.sweep))
  from lcd_jax.detector.evaluate import calibration_frames
  points = module.get_sweep()
  calib = calibration_frames(model, args.calibrate) if config.center == "mean" else None
  result = run_sweep(model, dataset, config, points, exclude=args.exclude, calibration=calib,
                     centre_on_map=args.calibrate == "train", progress=progress)
  text = markdown_tables(result, title=f"{args.dataset or args.images} ({os.path.basename(args.workdir.rstrip('/'))})")
  return _emit(args, text, result)


def _run_ablation(args, model, dataset, config, progress) -> int:
  from lcd_jax.detector import masking
  from lcd_jax.detector.evaluate import calibration_frames
  from lcd_jax.detector.sweep import ablation_table, masking_ablation
  maskers = {}
  for spec in [s.strip() for s in args.ablate_masks.split(",") if s.strip()]:
    if spec == "labels":
      labels = dataset.extras.get("labels")
      require(labels is not None, f"{dataset.name}: --ablate-masks labels needs a dataset with labels (synthetic:)")
      maskers[spec] = masking.LabelMasker(labels)
    else:
      m = config.motion
      maskers[spec] = masking.make_masker(spec, model=m.model, threshold=m.threshold, scale=m.scale,
                                          dilate=m.dilate, min_area=m.min_area)
  calib = calibration_frames(model, args.calibrate)
  result = masking_ablation(model, dataset, config, maskers, exclude=args.exclude, calibration=calib,
                            progress=progress)
  text = ablation_table(result, title=f"{args.dataset} ({os.path.basename(args.workdir.rstrip('/'))})")
  return _emit(args, text, result)


def _emit(args, text: str, result: dict) -> int:
  """Prints a table; writes it to --out and the result to --json (atomically)."""
  from lcd_jax.io_utils import atomic_write_json, atomic_write_text
  print(text)
  if args.out:
    atomic_write_text(args.out, text)
  if args.json_path:
    atomic_write_json(args.json_path, result)
  return 0


def argparse_copy(args, **changes):
  import argparse
  d = dict(vars(args))
  d.update(changes)
  return argparse.Namespace(**d)
