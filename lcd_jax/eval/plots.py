"""Figures of an `EvalReport`: PR curves, and similarity matrices beside the ground truth."""

from __future__ import annotations

import math

import matplotlib

matplotlib.use("Agg")  # files only; never needs a display
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from lcd_jax.data.dataset import IN_SEQUENCE  # noqa: E402
from lcd_jax.eval.sequence import standardize_rows  # noqa: E402


def pr_curves(report):
  """Precision against recall, one line per method (points: one per distinct score)."""
  fig, ax = plt.subplots(figsize=(6.0, 4.6))
  for name, m in report.metrics.items():
    r, p = m["recall"], m["precision"]
    if len(r):
      line, = ax.step(np.r_[0.0, r], np.r_[p[0], p], where="post",
                      label=f"{name}  AP {m['ap']:.3f}  R@1 {m['r_at_1']:.3f}  R@100P {m['r_at_100p']:.3f}")
      if "operating_point" in m:   # (recall, precision) where a detector's threshold reports loops
        ax.plot(*m["operating_point"], "o", color=line.get_color(), markersize=6,
                label=f"{name} at its threshold: precision {m['operating_point'][1]:.3f}")
  s = report.summary
  ax.set(xlabel="recall", ylabel="precision", xlim=(0, 1), ylim=(0, 1.02),
         title=f"{s['dataset']}\n{s['protocol']}, {s['n_frames']} frames")
  ax.title.set_fontsize(8)
  ax.grid(alpha=0.3)
  ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=1, frameon=False)
  return fig


def _pool_gt(gt: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
  f = max(1, int(math.ceil(max(gt.shape) / max(shape))))
  if f == 1:
    return gt.astype(np.float32)
  m, n = (gt.shape[0] // f) * f, (gt.shape[1] // f) * f
  return gt[:m, :n].reshape(m // f, f, n // f, f).any(axis=(1, 3)).astype(np.float32)


def similarity_matrices(report, dataset):
  """Ground truth, then each method's similarity matrix (rows: queries, columns: database).

  Rows are standardised for display (colour = z-score within the query's row).
  """
  gt = dataset.gt if dataset.protocol != IN_SEQUENCE else np.tril(dataset.gt, -1)
  panels = [("ground truth", None)] + list(report.similarity_preview.items())
  cols = min(3, len(panels))
  rows = int(math.ceil(len(panels) / cols))
  fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 4.0 * rows), squeeze=False)
  first_shape = next(iter(report.similarity_preview.values())).shape
  extent = (0, gt.shape[1], gt.shape[0], 0)  # axes in frame indices, whatever the downsampling
  for ax, (name, S) in zip(axes.ravel(), panels):
    if S is None:
      ax.imshow(_pool_gt(gt, first_shape), cmap="gray_r", interpolation="nearest", aspect="auto", extent=extent)
    else:
      ax.imshow(standardize_rows(S, None), cmap="viridis", vmin=-1.0, vmax=3.0,
                interpolation="nearest", aspect="auto", extent=extent)
      m = report.metrics[name]
      name = f"{name}  R@1 {m['r_at_1']:.3f}  (row z-score)"
    ax.set_title(name, fontsize=9)
    ax.set_xlabel("database frame", fontsize=7)
    ax.set_ylabel("query frame", fontsize=7)
    ax.tick_params(labelsize=6)
  for ax in axes.ravel()[len(panels):]:
    ax.axis("off")
  fig.suptitle(f"{dataset.name} ({dataset.protocol})", fontsize=9)
  fig.tight_layout()
  return fig

