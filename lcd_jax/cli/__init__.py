"""`lcd`: the command line. Each subcommand lives in its own module with
`add_arguments(parser)` and `run(args) -> int`; this file only dispatches."""

from __future__ import annotations

import argparse
import importlib
import sys

from lcd_jax.errors import LcdError

SUBCOMMANDS = {
    "train": "train a model from a config (autoencoder, Siamese, segmenter)",
    "eval": "evaluate a workdir and/or baselines on a dataset, per PROTOCOL.md",
    "sweep": "run every point of a config's get_sweep() and summarise",
    "detect": "run the online loop detector over a sequence",
    "slam": "correct a map with the detected loops: relative poses, gtsam pose graph, evo errors",
    "bench": "measure speed (encode, train step, search, render) against references",
    "demo": "the main job on the built-in procedural world",
    "world": "render the procedural world: sample frames and ground truth pictures",
}


def main(argv: list[str] | None = None) -> int:
  parser = argparse.ArgumentParser(prog="lcd", description="lcd_jax: visual loop-closure detection in JAX.")
  sub = parser.add_subparsers(dest="command", metavar="COMMAND")
  sub.required = True
  # Only the chosen subcommand's module is imported, so `lcd eval` never pays for torch etc.
  chosen = next((a for a in (argv if argv is not None else sys.argv[1:]) if not a.startswith("-")), None)
  modules = {}
  for name, help_text in SUBCOMMANDS.items():
    p = sub.add_parser(name, help=help_text, description=help_text)
    if name == chosen:
      modules[name] = importlib.import_module(f"lcd_jax.cli.{name}")
      modules[name].add_arguments(p)
  args, unknown = parser.parse_known_args(argv)
  module = modules[args.command]
  if unknown and not getattr(module, "ACCEPTS_OVERRIDES", False):
    parser.error(f"unrecognized arguments: {' '.join(unknown)}")
  args.overrides = unknown
  try:
    from lcd_jax.distributed import maybe_initialize_distributed
    from lcd_jax.host_memory import keep_freed_memory
    keep_freed_memory()             # XLA's freed buffers reused, not faulted in again (-18% per train step)
    maybe_initialize_distributed()  # multi-host JAX when LCD_DISTRIBUTED=1; before any computation
    return int(module.run(args) or 0)
  except LcdError as e:
    print(f"lcd {args.command}: error: {e}", file=sys.stderr)
    return 2
  except KeyboardInterrupt:
    print(f"lcd {args.command}: interrupted (a rerun of the same command resumes where possible)", file=sys.stderr)
    return 130


if __name__ == "__main__":
  sys.exit(main())
