"""Camera trajectory, appearance schedule and pose ground truth of the procedural world.

The route is a sequence of traversals of a few rectangular loops of the street
lattice (later traversals revisit earlier loops, some in the reverse direction),
joined by Manhattan connections. Positions are smoothed (rounded corners), then
lateral offset, heading and pitch noise and speed changes are added. Every
traversal has its own look: season, exposure, gamma, sun direction.

Ground truth (`gt_pairs`, `gt_matrix`): frame i revisits frame j when
j <= i - gap, |p_i - p_j| <= radius and the headings differ by at most max_angle.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.ndimage import gaussian_filter1d

from lcd_jax import se2
from lcd_jax.data import world_map as wm


def smooth_noise(rng, n: int, corr: float) -> np.ndarray:
  """n samples of zero-mean, unit-std noise with a correlation length of `corr` samples."""
  pad = int(4 * corr) + 1
  x = gaussian_filter1d(rng.normal(size=n + 2 * pad), corr, mode="wrap")
  return x[pad:pad + n] / max(x.std(), 1e-6)


def _loops(rng, nb: int, n_loops: int):
  """Rectangular loops as corner node lists (i, j) on the (nb + 1) x (nb + 1) node lattice."""
  loops = []
  for _ in range(n_loops):
    wi = int(rng.integers(1, min(3, nb) + 1))
    wj = int(rng.integers(1, min(3, nb) + 1))
    i0 = int(rng.integers(0, nb - wi + 1))
    j0 = int(rng.integers(0, nb - wj + 1))
    loops.append([(i0, j0), (i0 + wi, j0), (i0 + wi, j0 + wj), (i0, j0 + wj)])
  return loops


def make_route(world: wm.World, n_frames: int, rng, *, n_loops: int, reverse: float, speed: float):
  """Waypoint polyline (K, 2) of node positions and the traversal index of each waypoint."""
  nb = len(world.street_x) - 1
  loops = _loops(rng, nb, n_loops)
  node = lambda ij: (float(world.street_x[ij[0]]), float(world.street_y[ij[1]]))
  need = n_frames * speed * 1.6 + 20.0          # speed varies; keep a margin
  pts, trav = [node(loops[0][0])], [0]
  cur, length, k = loops[0][0], 0.0, 0
  while length < need:
    li = k if k < n_loops else int(rng.integers(n_loops))
    corners = list(loops[li])
    if k >= n_loops and rng.random() < reverse:
      corners = corners[::-1]
    # Enter at the corner nearest to where we are; connect along the lattice (Manhattan).
    entry = int(np.argmin([abs(c[0] - cur[0]) + abs(c[1] - cur[1]) for c in corners]))
    corners = corners[entry:] + corners[:entry] + [corners[entry]]
    path = []
    if corners[0] != cur:
      mid = (corners[0][0], cur[1]) if rng.random() < 0.5 else (cur[0], corners[0][1])
      path.append(mid)
    path += corners
    for ij in path:
      p = node(ij)
      if p != pts[-1]:
        length += abs(p[0] - pts[-1][0]) + abs(p[1] - pts[-1][1])
        pts.append(p)
        trav.append(k)
    cur = corners[-1]
    k += 1
  return np.asarray(pts, np.float64), np.asarray(trav, np.int32)


def make_poses(world: wm.World, n_frames: int, seed: int, *, n_loops: int = 4, reverse: float = 0.3,
               speed: float = 0.25, pose_noise: float = 1.0):
  """(poses_Nx3 float32 (x, y, heading rad), traversal_N int32, pitch_N float32 pixels)."""
  rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x7247]))
  pts, trav = make_route(world, n_frames, rng, n_loops=n_loops, reverse=reverse, speed=speed)
  # Dense resampling of the polyline, then Gaussian smoothing rounds the corners.
  ds = 0.05
  seg = np.diff(pts, axis=0)
  seg_len = np.abs(seg).sum(1)
  keep = seg_len > 0
  seg, seg_len, seg_trav = seg[keep], seg_len[keep], trav[1:][keep]
  cum = np.concatenate([[0.0], np.cumsum(seg_len)])
  s_dense = np.arange(0.0, cum[-1], ds)
  x_dense = np.interp(s_dense, cum, pts[np.r_[0, 1 + np.nonzero(keep)[0]], 0])
  y_dense = np.interp(s_dense, cum, pts[np.r_[0, 1 + np.nonzero(keep)[0]], 1])
  sig = 0.6 / ds
  xs = gaussian_filter1d(x_dense, sig, mode="nearest")
  ys = gaussian_filter1d(y_dense, sig, mode="nearest")
  hx, hy = np.gradient(xs), np.gradient(ys)
  # Where the path turns back on itself the smoothed tangent vanishes: hold the last heading.
  tiny = np.hypot(hx, hy) < 1e-3 * ds
  heading_dense = np.unwrap(np.arctan2(hy, hx))
  if tiny.any():
    idx = np.where(~tiny, np.arange(len(tiny)), 0)
    np.maximum.accumulate(idx, out=idx)
    heading_dense = heading_dense[idx]
  seg_of = np.clip(np.searchsorted(cum, s_dense, side="right") - 1, 0, len(seg_trav) - 1)
  trav_dense = seg_trav[seg_of]

  # Frame positions along the path: speed varies smoothly (0.6x .. 1.4x).
  step = speed * np.clip(1.0 + 0.2 * pose_noise * smooth_noise(rng, n_frames, 30.0), 0.6, 1.4)
  s = np.concatenate([[0.0], np.cumsum(step[:-1])])
  s = np.minimum(s, s_dense[-1])
  x = np.interp(s, s_dense, xs)
  y = np.interp(s, s_dense, ys)
  heading = np.interp(s, s_dense, heading_dense)
  # U-turns flip the tangent at once: turn the camera over a few frames instead.
  heading = gaussian_filter1d(heading, 2.0, mode="nearest")
  traversal = trav_dense[np.clip(np.round(s / ds).astype(int), 0, len(s_dense) - 1)]
  # Pose noise: the camera weaves across the street and looks around a little. The offset is
  # smoothed as a world vector so that it crosses the street, not jumps, at U-turns.
  lateral = np.clip(0.3 * pose_noise * smooth_noise(rng, n_frames, 25.0), -0.55, 0.55)
  off_x = gaussian_filter1d(-np.sin(heading) * lateral, 3.0, mode="nearest")
  off_y = gaussian_filter1d(np.cos(heading) * lateral, 3.0, mode="nearest")
  x, y = x + off_x, y + off_y
  heading = heading + math.radians(6.0) * pose_noise * smooth_noise(rng, n_frames, 15.0)
  heading = heading + math.radians(1.0) * pose_noise * rng.normal(size=n_frames)
  heading = np.mod(heading + np.pi, 2 * np.pi) - np.pi
  pitch = 1.5 * pose_noise * smooth_noise(rng, n_frames, 8.0)
  poses = np.stack([x, y, heading], 1).astype(np.float32)
  return poses, traversal.astype(np.int32), pitch.astype(np.float32)


def make_looks(traversal_N: np.ndarray, seed: int, *, light: float = 0.5, noise: float = 4.0,
               pitch_N: np.ndarray | None = None) -> dict:
  """Per-frame appearance (numpy arrays of length N): season, gain, gamma, face, sigma, pitch, key."""
  rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x100C]))
  n = len(traversal_N)
  n_trav = int(traversal_N.max()) + 1
  season_T = rng.integers(0, wm.N_SEASONS, n_trav)
  season_T[0] = 0                                   # the first traversal is summer
  gain_T = rng.uniform(1 - 0.45 * light, 1 + 0.25 * light, n_trav)
  gamma_T = rng.uniform(1 - 0.3 * light, 1 + 0.4 * light, n_trav)
  sun_T = rng.uniform(0, 2 * np.pi, n_trav)
  gain = gain_T[traversal_N] * (1 + 0.08 * light * smooth_noise(rng, n, 60.0))
  sun = sun_T[traversal_N]
  # Face normals (y points down the map): west, east, north, south faces.
  normals = np.array([[-1, 0], [1, 0], [0, -1], [0, 1]], np.float64)
  lit = np.maximum(0.0, np.cos(sun)[:, None] * normals[None, :, 0] + np.sin(sun)[:, None] * normals[None, :, 1])
  fixed = np.array([1.0, 0.8, 0.9, 0.7])
  face = (1 - light) * fixed[None, :] + light * (0.65 + 0.45 * lit)
  idx = np.arange(n, dtype=np.uint64)
  key = ((idx * np.uint64(0x9E3779B1) + np.uint64(seed) * np.uint64(0x85EBCA77) + np.uint64(0x165667B1))
         & np.uint64(0xFFFFFFFF)).astype(np.uint32)
  return {
      "season": season_T[traversal_N].astype(np.int32),
      "gain": gain.astype(np.float32),
      "gamma": gamma_T[traversal_N].astype(np.float32),
      "face": face.astype(np.float32),
      "sigma": np.full(n, noise, np.float32),
      "pitch": (np.zeros(n) if pitch_N is None else pitch_N).astype(np.float32),
      "key": key,
  }


def neutral_looks(n: int, seed: int = 0, noise: float = 0.0) -> dict:
  """A fixed summer-noon look for n frames (used by `render` when none is given)."""
  return make_looks(np.zeros(n, np.int32), seed, light=0.0, noise=noise)


def _angle_ok(h_i, h_j, max_angle_rad):
  d = np.abs(np.mod(h_i - h_j + np.pi, 2 * np.pi) - np.pi)
  return d <= max_angle_rad


def gt_pairs(poses_Nx3: np.ndarray, radius: float = 1.0, max_angle: float = 35.0, gap: int = 50,
             chunk: int = 4096) -> np.ndarray:
  """Revisit pairs (K, 2) int32 [i, j], sorted by i then j, with j <= i - gap (and j < i),
  |p_i - p_j| <= radius and heading difference <= max_angle (degrees).

  Uses a spatial grid of cell size `radius` (each query looks at its 3 x 3 cells) and
  works through the queries in chunks, so memory is the output plus one chunk's candidates.
  """
  poses = np.asarray(poses_Nx3, np.float64)
  n = len(poses)
  if n == 0:
    return np.zeros((0, 2), np.int32)
  max_rad = math.radians(max_angle)
  cx = np.floor(poses[:, 0] / radius).astype(np.int64)
  cy = np.floor(poses[:, 1] / radius).astype(np.int64)
  cx -= cx.min() - 1
  cy -= cy.min() - 1
  stride = int(cy.max()) + 3
  key = cx * stride + cy
  order = np.argsort(key, kind="stable")
  skey = key[order]
  min_gap = max(int(gap), 1)
  out = []
  for a in range(0, n, chunk):
    qi = np.arange(a, min(n, a + chunk))
    found = []
    for ox in (-1, 0, 1):
      for oy in (-1, 0, 1):
        k = key[qi] + ox * stride + oy
        lo = np.searchsorted(skey, k, "left")
        cnt = np.searchsorted(skey, k, "right") - lo
        total = int(cnt.sum())
        if total == 0:
          continue
        ii = np.repeat(qi, cnt)
        # Sorted positions lo .. hi-1 of every query, flattened.
        jj = order[np.repeat(lo - (np.cumsum(cnt) - cnt), cnt) + np.arange(total)]
        m = jj <= ii - min_gap
        ii, jj = ii[m], jj[m]
        d2 = (poses[ii, 0] - poses[jj, 0]) ** 2 + (poses[ii, 1] - poses[jj, 1]) ** 2
        m = (d2 <= radius * radius) & _angle_ok(poses[ii, 2], poses[jj, 2], max_rad)
        found.append(np.stack([ii[m], jj[m]], 1).astype(np.int32))
    if found:
      f = np.concatenate(found)
      out.append(f[np.lexsort((f[:, 1], f[:, 0]))])   # chunks come in order of i: sort within
  return np.concatenate(out) if out else np.zeros((0, 2), np.int32)


def pairs_to_matrix(pairs: np.ndarray, n: int) -> np.ndarray:
  """Dense N x N boolean matrix from revisit pairs."""
  g = np.zeros((n, n), bool)
  g[pairs[:, 0], pairs[:, 1]] = True
  return g


def gt_matrix(poses_Nx3: np.ndarray, radius: float = 1.0, max_angle: float = 35.0, gap: int = 50) -> np.ndarray:
  """Dense N x N ground truth (strictly lower triangular) from poses; see `gt_pairs`."""
  return pairs_to_matrix(gt_pairs(poses_Nx3, radius, max_angle, gap), len(poses_Nx3))


def make_odometry(poses_Nx3: np.ndarray, seed: int, *, noise: float = 0.05, heading_noise: float = 0.003,
                  bias: float = 0.004) -> np.ndarray:
  """Wheel odometry that drifts: the trajectory (N, 3) integrated from noisy relative poses.

  Each step's true motion (forward, right, turn) gets multiplicative translation noise
  (`noise` x its length, forward and sideways), additive heading noise (`heading_noise`
  rad) and a heading bias (`bias` rad per unit driven), seeded, so drift grows with the
  distance as a real robot's does. Starts at the true first pose.
  """
  poses = np.asarray(poses_Nx3, np.float64)
  if len(poses) < 2:
    return poses.astype(np.float32)
  rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x0D0]))
  steps = se2.between(poses[:-1], poses[1:])
  dist = np.hypot(steps[:, 0], steps[:, 1])
  n = rng.normal(size=(len(steps), 3))
  noisy = np.stack([steps[:, 0] * (1 + noise * n[:, 0]),
                    steps[:, 1] + noise * dist * n[:, 1],
                    steps[:, 2] + heading_noise * n[:, 2] + bias * dist], -1)
  return se2.integrate(poses[0], noisy).astype(np.float32)
