"""lcd sweep --config configs/ablation_siamese.py --workdir DIR [--where KEY=VALUE,...] [--config.field=value ...]"""

from __future__ import annotations

import os
import sys

ACCEPTS_OVERRIDES = True


def add_arguments(p):
  p.add_argument("--config", required=True, help="a configs/*.py file with get_config() and get_sweep()")
  p.add_argument("--workdir", required=True,
                 help="one sub-workdir per point, plus summary.md / summary.csv / summary.png; "
                      "rerunning skips finished points and resumes interrupted ones")
  p.add_argument("--where", default=None,
                 help="run only the points whose overrides match, e.g. --where seed=0 or --where loss=bce,init=scratch")
  p.add_argument("--baselines", default="hog",
                 help="reference baselines scored on the same validation split (comma list, or none)")
  p.epilog = ("Any --config.FIELD=VALUE applies to every point (the point's own overrides win), "
              "e.g. --config.data=nordland:PATH --config.num_steps=300.")


def run(args) -> int:
  from lcd_jax.eval.baselines import parse_baselines
  from lcd_jax.sweep import parse_where, run_sweep
  rows = run_sweep(args.config, args.workdir, args.overrides, where=parse_where(args.where),
                   baselines=parse_baselines(args.baselines))
  with open(os.path.join(args.workdir, "summary.md")) as f:
    print(f.read())
  failed = [r["name"] for r in rows if str(r.get("status", "")).startswith("failed")]
  if failed:
    print(f"lcd sweep: {len(failed)} point(s) failed: {', '.join(failed)} (see their error.txt)", file=sys.stderr)
    return 1
  return 0
