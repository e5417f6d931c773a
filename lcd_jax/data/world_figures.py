"""Pictures of the procedural world: sample frames and the ground truth over the map.

`draw_world(spec, out)` writes world_frames.png (revisit pairs, a frame with and without
its moving objects, its label map and its depth), world_gt.png (ground-truth matrix, true
trajectory and the drifting odometry), world_poses.txt / world_odometry.txt (one
`x y heading` line per frame, what `lcd slam --odometry` reads) and world_summary.json
(with the camera's intrinsics); with stream=True every frame is rendered in chunks (bounded
memory) and the sparse ground truth is written to world_gt_pairs.npz.
"""

from __future__ import annotations

import os
import resource
import time

import numpy as np

from lcd_jax.data import world, world_render
from lcd_jax.data.odometry import write_planar
from lcd_jax.data.spec_text import parse_spec
from lcd_jax.errors import require
from lcd_jax.io_utils import atomic_save_npz, atomic_write_json, save_figure

SEASONS = ("summer", "autumn", "winter", "spring")
LABEL_NAMES = ("sky", "floor", "wall", "dynamic")


def draw_world(spec_text: str, out: str, *, stream: bool = False, chunk: int = 1024, speed_seconds: float = 0.0) -> dict:
  """Writes the world pictures (and optionally a streamed full render) into `out`; returns the summary."""

  spec = parse_spec(spec_text)
  require(spec.scheme == "synthetic", f"--spec {spec_text!r}: lcd world draws synthetic: specs only, "
                                      "e.g. --spec synthetic:frames=2000,seed=0")
  require(chunk >= 1, f"--chunk {chunk}: must be positive")
  cfg = world.parse_config(spec)
  os.makedirs(out, exist_ok=True)
  seq = world.make_sequence(cfg)
  pairs = world.gt_pairs(seq.poses, cfg.radius, cfg.max_angle, cfg.gt_gap)
  summary = {
      "spec": spec_text, "n_frames": cfg.frames, "image_size": list(cfg.size),
      "n_queries": int(len(np.unique(pairs[:, 0]))), "n_gt_pairs": int(len(pairs)),
      "n_traversals": int(seq.traversal.max()) + 1, "map_cells": list(seq.world.map_shape),
      "n_objects": seq.world.n_objects, "exclude": cfg.exclude, "gt_gap": cfg.gt_gap,
      "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(cfg).items()},
      "intrinsics_at_zero_pitch": world_render.intrinsics(*cfg.size, cfg.fov, cfg.vfov, [0.0])[0].tolist(),
      "odometry_drift_at_end": float(np.hypot(*(seq.odometry[-1, :2] - seq.poses[-1, :2]))),
  }
  write_planar(os.path.join(out, "world_poses.txt"), seq.poses)
  write_planar(os.path.join(out, "world_odometry.txt"), seq.odometry)
  _frames_figure(world, seq, pairs, os.path.join(out, "world_frames.png"))
  _gt_figure(seq, pairs, os.path.join(out, "world_gt.png"))
  if stream:
    t0, n, label_counts = time.perf_counter(), 0, np.zeros(4, np.int64)
    for ch in world.iter_frames(cfg, chunk=chunk, progress=True):
      n += len(ch.frames)
      label_counts += np.bincount(ch.labels.reshape(-1), minlength=4)[:4]
    dt = time.perf_counter() - t0
    summary.update(stream_frames=n, stream_seconds=round(dt, 2), stream_frames_per_s=round(n / dt, 1),
                   label_fractions={k: float(v) for k, v in zip(LABEL_NAMES, label_counts / label_counts.sum())})
    atomic_save_npz(os.path.join(out, "world_gt_pairs.npz"), pairs=pairs, poses=seq.poses,
                    traversal=seq.traversal)
  if speed_seconds > 0:
    summary["render_frames_per_s"] = round(world.measure_render_speed(cfg.size, seconds=speed_seconds), 1)
  summary["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
  atomic_write_json(os.path.join(out, "world_summary.json"), summary)
  return summary


def _pick_pairs(seq, pairs, k, rng):
  """k revisit pairs (i, j), preferring ones whose two traversals differ in season."""
  if len(pairs) == 0:
    return []
  season = seq.looks["season"]
  differ = season[pairs[:, 0]] != season[pairs[:, 1]]
  pool = pairs[differ] if differ.sum() >= k else pairs
  chosen = []
  for row in pool[rng.permutation(len(pool))]:
    if all(abs(int(row[0]) - int(c[0])) > 200 for c in chosen):
      chosen.append((int(row[0]), int(row[1])))
    if len(chosen) == k:
      break
  return chosen


def _frames_figure(world, seq, pairs, path):
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  rng = np.random.default_rng(0)
  n = len(seq.poses)
  revisit = _pick_pairs(seq, pairs, 2, rng)
  # The frame with the most moving-object pixels among a few candidates.
  cand = np.unique(np.linspace(0, n - 1, min(n, 64)).astype(int))
  frames_c, labels_c = world.render_frames(seq, cand)
  best = int(np.argmax((labels_c == 3).mean(axis=(1, 2))))
  dyn_i = int(cand[best])
  static_f, static_l = world.render_frames(seq, [dyn_i], dynamic=False)
  depth = world.render_frames(seq, [dyn_i], with_depth=True)[2][0].astype(np.float32)
  spread = [int(i) for i in np.linspace(0, n - 1, 4).astype(int)]
  pair_frames = world.render_frames(seq, [i for p in revisit for i in p])[0] if revisit else []
  spread_frames = world.render_frames(seq, spread)[0]

  def title(i):
    return f"frame {i} (lap {seq.traversal[i]}, {SEASONS[seq.looks['season'][i]]})"

  panels = []   # (image, title, cmap, vmax)
  for (i, j), k in zip(revisit, range(len(revisit))):
    panels.append((pair_frames[2 * k], f"query {title(i)}", "gray", 255))
    panels.append((pair_frames[2 * k + 1], f"its revisit: {title(j)}", "gray", 255))
  panels.append((frames_c[best], f"with moving objects: {title(dyn_i)}", "gray", 255))
  panels.append((static_f[0], "same pose, no moving objects", "gray", 255))
  panels.append((labels_c[best], "labels: sky 0 / floor 1 / wall 2 / dynamic 3", "viridis", 3))
  panels.append((np.abs(frames_c[best].astype(int) - static_f[0].astype(int)), "|difference|", "magma", None))
  panels.append((depth, f"depth (0 to {depth.max():.0f} units; 0 = no return)", "magma_r", None))
  for i, f in zip(spread, spread_frames):
    panels.append((f, title(i), "gray", 255))
  cols = 2
  rows = (len(panels) + cols - 1) // cols
  h, w = seq.config.size
  fig, axes = plt.subplots(rows, cols, figsize=(cols * 5.2, rows * (5.2 * h / w + 0.35)), squeeze=False,
                           layout="constrained")
  for ax, (img, t, cmap, vmax) in zip(axes.ravel(), panels):
    ax.imshow(img, cmap=cmap, vmin=0, vmax=vmax, interpolation="nearest")
    ax.set_title(t, fontsize=8)
  for ax in axes.ravel():
    ax.axis("off")
  fig.suptitle(f"{seq.config.frames} frames, {seq.config.size[0]}x{seq.config.size[1]}, seed {seq.config.seed}",
               fontsize=9)
  save_figure(fig, path)


def _gt_figure(seq, pairs, path):
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  n = len(seq.poses)
  fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(13, 6.2))
  show = pairs if len(pairs) <= 200_000 else pairs[np.random.default_rng(0).choice(len(pairs), 200_000, False)]
  ax0.scatter(show[:, 1], show[:, 0], s=0.5, c="k", marker=".", linewidths=0)
  ax0.plot([0, n], [0, n], lw=0.5, c="0.7")
  ax0.set_xlim(0, n)
  ax0.set_ylim(n, 0)
  ax0.set_aspect("equal")
  ax0.set_xlabel("earlier frame j")
  ax0.set_ylabel("query frame i")
  n_q = len(np.unique(pairs[:, 0])) if len(pairs) else 0
  ax0.set_title(f"ground truth: {len(pairs)} pairs, {n_q} of {n} queries revisit\n"
                f"(radius {seq.config.radius}, max angle {seq.config.max_angle} deg, i - j >= {seq.config.gt_gap})",
                fontsize=9)
  hm, wm = seq.world.map_shape
  ax1.imshow(seq.world.cell_height_HmxWm, cmap="Greys", extent=(0, wm, hm, 0), vmin=0, vmax=5)
  p = seq.poses
  sc = ax1.scatter(p[:, 0], p[:, 1], c=np.arange(n), s=1.5, cmap="viridis", linewidths=0)
  step = max(1, n // 60)
  ax1.quiver(p[::step, 0], p[::step, 1], np.cos(p[::step, 2]), np.sin(p[::step, 2]), np.arange(n)[::step],
             cmap="viridis", angles="xy", scale=40, width=0.004)
  ax1.plot(seq.odometry[:, 0], seq.odometry[:, 1], c="tab:red", lw=0.6, alpha=0.7, label="odometry (drifts)")
  ax1.legend(fontsize=7, loc="lower right")
  ax1.set_xlim(0, wm)
  ax1.set_ylim(hm, 0)
  ax1.set_aspect("equal")
  ax1.set_title(f"trajectory over the map ({int(seq.traversal.max()) + 1} laps; colour = frame)", fontsize=9)
  fig.colorbar(sc, ax=ax1, fraction=0.04, label="frame")
  save_figure(fig, path)
