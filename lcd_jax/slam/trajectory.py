"""Trajectory errors and files through `evo`, the tool SLAM users already run (PROTOCOL.md).

APE: translation RMSE after a rigid Umeyama alignment without scale (`evo_ape --align`);
RPE: translation RMSE over 1-frame and 100-frame deltas. Planar poses (x, y, heading)
become evo's 3D trajectories on the z = 0 plane.
"""

from __future__ import annotations

import copy

import numpy as np
from evo.core import metrics, trajectory
from evo.core.units import Unit
from evo.tools import file_interface

from lcd_jax.errors import require
from lcd_jax.io_utils import atomic_write_with

RPE_DELTAS = (1, 100)


def to_evo(poses_Nx3, timestamps_N=None) -> trajectory.PoseTrajectory3D:
  p = np.asarray(poses_Nx3, np.float64)
  t = np.arange(len(p), dtype=np.float64) if timestamps_N is None else np.asarray(timestamps_N, np.float64)
  xyz = np.stack([p[:, 0], p[:, 1], np.zeros(len(p))], -1)
  quat = np.stack([np.cos(p[:, 2] / 2), np.zeros(len(p)), np.zeros(len(p)), np.sin(p[:, 2] / 2)], -1)
  return trajectory.PoseTrajectory3D(positions_xyz=xyz, orientations_quat_wxyz=quat, timestamps=t)


def aligned(est: trajectory.PoseTrajectory3D, ref: trajectory.PoseTrajectory3D) -> trajectory.PoseTrajectory3D:
  """A copy of `est` rigidly aligned to `ref` (Umeyama, no scale)."""
  out = copy.deepcopy(est)
  out.align(ref, correct_scale=False)
  return out


def ape_rmse(est_Nx3, ref_Nx3) -> float:
  ref = to_evo(ref_Nx3)
  ape = metrics.APE(metrics.PoseRelation.translation_part)
  ape.process_data((ref, aligned(to_evo(est_Nx3), ref)))
  return float(ape.get_statistic(metrics.StatisticsType.rmse))


def rpe_rmse(est_Nx3, ref_Nx3, delta: int) -> float:
  require(len(ref_Nx3) > delta, f"RPE over {delta} frames needs more than {delta} frames, got {len(ref_Nx3)}")
  rpe = metrics.RPE(metrics.PoseRelation.translation_part, delta=delta, delta_unit=Unit.frames, all_pairs=False)
  rpe.process_data((to_evo(ref_Nx3), to_evo(est_Nx3)))
  return float(rpe.get_statistic(metrics.StatisticsType.rmse))


def errors(est_Nx3, ref_Nx3) -> dict:
  """{"ate_rmse": ..., "rpe_rmse": {"1": ..., "100": ...}} of one trajectory against the reference."""
  require(len(est_Nx3) == len(ref_Nx3), f"trajectory of {len(est_Nx3)} poses against {len(ref_Nx3)} reference poses")
  return {"ate_rmse": ape_rmse(est_Nx3, ref_Nx3),
          "rpe_rmse": {str(d): rpe_rmse(est_Nx3, ref_Nx3, d) for d in RPE_DELTAS if len(ref_Nx3) > d}}


def write_tum(path: str, poses_Nx3, timestamps_N=None) -> None:
  """TUM format: `timestamp x y z qx qy qz qw` per line."""
  traj = to_evo(poses_Nx3, timestamps_N)
  atomic_write_with(path, lambda tmp: file_interface.write_tum_trajectory_file(tmp, traj))


def write_kitti(path: str, poses_Nx3) -> None:
  """KITTI format: the first three rows of each 4 x 4 pose, row-major, per line."""
  traj = to_evo(poses_Nx3)
  atomic_write_with(path, lambda tmp: file_interface.write_kitti_poses_file(tmp, traj))
