"""lcd eval --dataset SPEC [--workdir DIR] [--baselines raw,patchnorm,hog,seqslam,bow]
[--exclude W] [--tolerance T] [--seq L] [--verify K] [--local-weight W] [--shift K] [--json OUT] [--timing-queries N]

Evaluates a trained model (--workdir) and/or classic baselines per PROTOCOL.md,
prints a table and, with --json OUT, writes OUT plus OUT's stem + _pr.png
(precision-recall curves) and _similarity.png (similarity matrices beside the GT).
Without --workdir and --baselines it runs the default baselines
(raw, patchnorm, hog, seqslam).
"""

from __future__ import annotations

from lcd_jax import local_match
from lcd_jax.eval.baselines import DEFAULT_BASELINES


def add_arguments(p):
  p.add_argument("--dataset", required=True,
                 help="dataset spec, e.g. nordland:/path/nordland64_A.npz,split=val or folder:DIR,gt=FILE")
  p.add_argument("--workdir", default=None, help="a `lcd train` workdir: evaluate its latest checkpoint")
  p.add_argument("--baselines", default=None,
                 help=f"comma-separated from raw,patchnorm,hog,seqslam,bow ('all', or 'none'); default "
                      f"{','.join(DEFAULT_BASELINES)} without --workdir, none with it")
  p.add_argument("--exclude", type=int, default=None, metavar="W",
                 help="in-sequence exclusion window: query i matches only j <= i - W (default: the dataset's)")
  p.add_argument("--tolerance", type=int, default=None, metavar="T",
                 help="in-sequence match tolerance in frames (default: the dataset's, usually 2)")
  p.add_argument("--json", default=None, metavar="OUT",
                 help="write results to OUT (PROTOCOL.md schema) and the PR / similarity PNGs beside it")
  p.add_argument("--timing-queries", type=int, default=200, metavar="N",
                 help="queries (evenly spaced) timed for ms_per_query; 0 = all")
  p.add_argument("--seq", type=int, default=1, metavar="L",
                 help="also score every method after sequence matching over L queries (SeqSLAM-style; "
                      "causal and both directions in-sequence, centred across traversals; 1 = off)")
  p.add_argument("--verify", type=int, default=0, metavar="K",
                 help="also re-rank each query's top K candidates by ORB + RANSAC inliers and, in-sequence, the "
                      "local block check (0 = off; skipped, with the reason in the JSON, for frames under 48 pixels high)")
  p.add_argument("--local-weight", type=float, default=None, metavar="W",
                 help="what a full local block score adds in --verify's re-rank (default %.1f; 0 = ORB alone)"
                      % local_match.LOCAL_WEIGHT)
  p.add_argument("--shift", type=int, default=0, metavar="K",
                 help="also score every method with shift search: each query matched again slid sideways by up "
                      "to K steps of 1/16 of the width each way, the best kept less a penalty (the detector's "
                      "shift_steps; 0 = off)")
  p.add_argument("--no-size-correction", dest="size_correction", action="store_false",
                 help="staged rows: keep each query's scores as matched, without subtracting the expected "
                      "best of the frames it searched (the online detector's size_correction)")
  p.add_argument("--vocab", default=None, metavar="SPEC",
                 help="bow: dataset whose images train the vocabulary (default: split=train of --dataset "
                      "when it says split=val, else its database frames)")


def _vocab_images(dataset_spec: str, vocab_spec: str | None):
  from lcd_jax.data.specs import load_dataset, parse_spec
  if vocab_spec:
    return load_dataset(vocab_spec).all_images()
  spec = parse_spec(dataset_spec)
  if spec.get("split") == "val":
    return load_dataset(dataset_spec, split="train").all_images()
  return None


def run(args) -> int:
  from lcd_jax.data.specs import load_dataset
  from lcd_jax.eval import baselines as baselines_lib
  from lcd_jax.eval import runner

  names = baselines_lib.parse_baselines(args.baselines)
  if args.baselines is None and args.workdir is None:
    names = list(DEFAULT_BASELINES)
  dataset = load_dataset(args.dataset)
  methods = {}
  if args.workdir is not None:
    from lcd_jax import api
    methods["model"] = runner.model_method(api.load(args.workdir))
  for name in names:
    kwargs = {}
    if name == "bow":
      kwargs["vocab_images"] = _vocab_images(args.dataset, args.vocab)
    methods[name] = runner.baseline_method(name, **kwargs)
  from lcd_jax.errors import require
  require(args.seq >= 1, f"--seq {args.seq}: the sequence length must be >= 1 (1 = off)")
  require(args.verify >= 0, f"--verify {args.verify}: the number of candidates must be >= 0 (0 = off)")
  require(args.shift >= 0, f"--shift {args.shift}: the number of steps must be >= 0 (0 = off)")
  local_weight = local_match.LOCAL_WEIGHT if args.local_weight is None else args.local_weight
  require(local_weight >= 0, f"--local-weight {local_weight}: use a weight >= 0 (0 = off)")
  report = runner.evaluate(dataset, methods, exclude=args.exclude, tolerance=args.tolerance,
                           timing_queries=args.timing_queries or None,
                           stages=runner.Stages(seq=args.seq, verify=args.verify, shift=args.shift,
                                                size_correction=args.size_correction, local_weight=local_weight))
  print(runner.format_table(report.summary))
  if args.json:
    for path in runner.write_outputs(report, dataset, args.json):
      print(f"wrote {path}")
  return 0
