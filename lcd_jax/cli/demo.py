"""lcd demo [--workdir runs/demo] [--steps N]: the main job on the procedural world."""

from __future__ import annotations


def add_arguments(p):
  p.add_argument("--workdir", default="runs/demo", help="where the model, metrics and pictures go")
  p.add_argument("--steps", type=int, default=None,
                 help="Siamese training steps (default: configs/general_siamese.py's num_steps, 600)")
  p.add_argument("--no-detector", action="store_true", help="skip the online detector row")


def run(args) -> int:
  from lcd_jax.demo import run_demo
  run_demo(args.workdir, steps=args.steps, detector=not args.no_detector)
  return 0
