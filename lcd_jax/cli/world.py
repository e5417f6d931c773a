"""lcd world --spec SPEC --out DIR [--stream]: pictures (and optionally a full render) of the world.

Writes DIR/world_frames.png (sample frames: revisit pairs, a frame with and without
its moving objects and its label map), DIR/world_gt.png (ground-truth matrix and
trajectory over the map) and DIR/world_summary.json. With --stream every frame is
rendered in chunks (bounded memory) and the sparse ground truth is written to
DIR/world_gt_pairs.npz; the summary then holds frames/s and peak memory.
"""

from __future__ import annotations

import json

from lcd_jax.data.world_figures import draw_world


def add_arguments(p):
  p.add_argument("--spec", default="synthetic:", help="a synthetic: spec, e.g. synthetic:frames=2000,seed=0")
  p.add_argument("--out", required=True, help="folder for world_frames.png, world_gt.png, world_summary.json")
  p.add_argument("--stream", action="store_true",
                 help="render every frame in chunks (bounded memory) and write world_gt_pairs.npz")
  p.add_argument("--chunk", type=int, default=1024, help="frames per chunk with --stream")
  p.add_argument("--speed", type=float, default=0.0, metavar="SECONDS",
                 help="also measure the renderer's frames/s for this many seconds")


def run(args) -> int:
  summary = draw_world(args.spec, args.out, stream=args.stream, chunk=args.chunk, speed_seconds=args.speed)
  print(json.dumps({k: v for k, v in summary.items() if k != "config"}, indent=2))
  return 0


