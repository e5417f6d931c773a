"""The before / after map: trajectories aligned as the error metric aligns them, loop edges drawn."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")  # files only; never needs a display
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from lcd_jax.slam import trajectory  # noqa: E402


def _xy(poses_Nx3, ref_Nx3):
  if ref_Nx3 is None:
    return np.asarray(poses_Nx3)[:, :2]
  return trajectory.aligned(trajectory.to_evo(poses_Nx3), trajectory.to_evo(ref_Nx3)).positions_xyz[:, :2]


def trajectory_figure(result, ground_truth_Nx3=None, true_loops=None, metrics: dict | None = None, title: str = ""):
  """Odometry (left) and the corrected map (right) over the ground truth, with the loop edges."""
  fig, axes = plt.subplots(1, 2, figsize=(11.0, 5.2), sharex=True, sharey=True)
  gt = None if ground_truth_Nx3 is None else np.asarray(ground_truth_Nx3)
  m = metrics or {}
  panels = [("odometry", result.odometry, m.get("ate_rmse_odometry")),
            ("optimised (iSAM2, robust loop edges)", result.optimised, m.get("ate_rmse_optimised"))]
  plain = _xy(result.least_squares, gt)
  for ax, (name, poses, ate) in zip(axes, panels):
    if gt is not None:
      ax.plot(gt[:, 0], gt[:, 1], color="0.6", lw=2.5, label="ground truth")
    xy = _xy(poses, gt)
    if ax is axes[1]:
      ax.plot(plain[:, 0], plain[:, 1], color="tab:orange", lw=0.8, ls="--",
              label="least squares, same edges" + (f" (ATE {m['ate_rmse_least_squares']:.2f})"
                                                   if "ate_rmse_least_squares" in m else ""))
      for k, e in enumerate(result.edges):
        ok = true_loops is None or bool(true_loops[k])
        ax.plot(xy[[e.i, e.j], 0], xy[[e.i, e.j], 1], color="tab:green" if ok else "tab:red",
                lw=0.6 if ok else 1.2, alpha=0.7)
    ax.plot(xy[:, 0], xy[:, 1], color="tab:blue" if ax is axes[1] else "tab:red", lw=1.0,
            label=name + (f" (ATE {ate:.2f})" if ate is not None else ""))
    ax.set_aspect("equal")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper right")
  n_false = m.get("n_false_loops")
  axes[1].set_title(f"{len(result.edges)} loop edges" + (f", {n_false} false (red)" if n_false is not None else ""),
                    fontsize=9)
  axes[0].set_title("before: odometry only", fontsize=9)
  fig.suptitle(title, fontsize=9)
  fig.tight_layout()
  return fig
