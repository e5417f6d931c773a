"""lcd train --config configs/X.py --workdir DIR [--config.field=value ...] [--stop-at-step N]"""

from __future__ import annotations

import json

from lcd_jax.config_utils import load_config

ACCEPTS_OVERRIDES = True


def add_arguments(p):
  p.add_argument("--config", required=True, help="a configs/*.py file with get_config()")
  p.add_argument("--workdir", required=True, help="where config.json, metrics.jsonl and checkpoints go; "
                                                   "rerunning the same command resumes")
  p.add_argument("--stop-at-step", type=int, default=None,
                 help="stop (checkpointed) after this step, e.g. to fit a job time limit; rerun to continue")
  p.epilog = "Any --config.FIELD=VALUE overrides a config field, e.g. --config.num_steps=200."


def run(args) -> int:
  config = load_config(args.config, args.overrides)
  from lcd_jax.train import tasks
  if getattr(tasks.get(config.task), "EXAMPLE_MEAN_LOSS", False):
    from lcd_jax.distributed import use_every_core
    use_every_core(divides=int(config.batch_size))   # the loop then splits batches over the cores
  from lcd_jax.train.loop import train_and_evaluate
  result = train_and_evaluate(config, args.workdir, stop_at_step=args.stop_at_step)
  print(json.dumps(result.summary, indent=2))
  return 0
