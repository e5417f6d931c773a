"""lcd bench [--json OUT] [--quick] [--sections encode,train_step,...]

Measures, in one run: encode throughput (batch 256, 96x336) and batch-1 latency,
the autoencoder train step (batch 32, Adam, MSE), each against a PyTorch CPU
copy of the same network with the same weights (optional extra `bench`);
search over 10k / 100k / 1M stored 200-D descriptors (ExactIndex float32 /
float16 / int8, the approximate HammingIndex, FAISS flat; random and
revisit-like queries); world rendering frames/s; bytes per stored frame; the
online detector's per-frame latency with 10k frames in the map. Prints a table;
--json writes every figure with the machine, load, versions and batch sizes.
"""

from __future__ import annotations

import json

from lcd_jax.errors import LcdError


def add_arguments(p):
  p.add_argument("--json", default=None, metavar="OUT", help="write the results here (atomically)")
  p.add_argument("--quick", action="store_true",
                 help="fewer repeats, search at 10k and 100k only (about a minute or two)")
  p.add_argument("--sections", default=None,
                 help="comma-separated subset of the sections, in run order "
                      "(default: all of encode, train_step, search, render, storage, detector)")


def run(args) -> int:
  from lcd_jax.distributed import use_every_core
  use_every_core()
  from lcd_jax.bench import bench
  sections = bench.SECTIONS
  if args.sections:
    names = [s.strip() for s in args.sections.split(",") if s.strip()]
    known = {f.__name__: f for f in bench.SECTIONS}
    unknown = [n for n in names if n not in known]
    if unknown:
      raise LcdError(f"--sections: unknown {', '.join(unknown)}; choose from {', '.join(known)}")
    sections = tuple(known[n] for n in names)
  results = bench.run(quick=args.quick, sections=sections)
  print(bench.format_table(results))
  if args.json:
    bench.write_json(args.json, results)
    print(f"wrote {args.json}")
  else:
    print(json.dumps({k: results[k] for k in ("encode", "train_step") if k in results}))
  return 0
