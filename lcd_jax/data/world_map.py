"""The static part of the procedural world: street grid, facades, textures, moving objects.

Everything here is numpy and deterministic for a seed; the renderer
(`world_render.py`) only reads the arrays of a `World`.

Units: one grid cell is 1 unit (about 3 m). The map is a lattice of rectangular
blocks (buildings) separated by streets 2 cells wide, closed by a boundary wall.
Each wall cell belongs to a building with its own facade texture and height;
a fraction `alias` of the blocks copies the facades of another block so that
different places look alike (perceptual aliasing).
"""

from __future__ import annotations

import dataclasses

import numpy as np

STREET = 2            # street width in cells
TEX_ROWS_PER_UNIT = 16
TEX_H = 64            # texture rows: heights 0 .. 4 units
TEX_W = 16            # texture columns per cell
N_SEASONS = 4         # summer, autumn, winter, spring
CAM_HEIGHT = 0.5      # camera height (units)
PERSON, VEHICLE = 0, 1


@dataclasses.dataclass(frozen=True)
class World:
  """Arrays of one world. Shapes: map Hm x Wm, textures S x K x TEX_W x TEX_H, objects M."""
  seed: int
  cell_tex_HmxWm: np.ndarray      # int32 texture id of a wall cell (-1 = open street)
  cell_height_HmxWm: np.ndarray   # float32 building height (0 = open)
  tex_SxKxUxV: np.ndarray         # float32 0..255, per season, texture, column u, row v (v=0 at the ground)
  sky_Sx3: np.ndarray             # float32 (zenith, horizon, fog) grey level per season
  floor_Sx2: np.ndarray           # float32 (near, far) grey level per season
  street_x: np.ndarray            # float32 centre line x of each vertical street (nb + 1)
  street_y: np.ndarray            # float32 centre line y of each horizontal street (nb + 1)
  obj: dict                       # moving objects, arrays of length M (see _make_objects)

  @property
  def map_shape(self) -> tuple[int, int]:
    return self.cell_tex_HmxWm.shape

  @property
  def n_objects(self) -> int:
    return len(self.obj["kind"])

  def is_open(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """True where world position (x, y) lies in a street cell."""
    hm, wm = self.map_shape
    ix = np.clip(np.floor(x).astype(int), 0, wm - 1)
    iy = np.clip(np.floor(y).astype(int), 0, hm - 1)
    return self.cell_height_HmxWm[iy, ix] == 0


def make_world(seed: int = 0, blocks: int = 6, n_textures: int = 40, alias: float = 0.3,
               n_objects: int = 48, season: float = 0.6) -> World:
  """Builds the world of `seed`: blocks x blocks city blocks, `n_objects` moving sprites.

  `alias` is the fraction of blocks whose facades copy another block's; `season`
  (0..1) how strongly the autumn / winter / spring textures differ from summer.
  """
  rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x5157]))
  sizes_x = rng.integers(3, 6, size=blocks)
  sizes_y = rng.integers(3, 6, size=blocks)
  # Cell layout along one axis: wall(1) street(2) block street(2) block ... street(2) wall(1).
  def axis(sizes):
    starts, pos = [], 1 + STREET
    for s in sizes:
      starts.append(pos)
      pos += s + STREET
    centres = [1 + STREET / 2.0] + [st + s + STREET / 2.0 for st, s in zip(starts, sizes)]
    return np.array(starts), np.array(centres, np.float32), pos + 1
  bx, street_x, wm = axis(sizes_x)
  by, street_y, hm = axis(sizes_y)

  tex_id = np.full((hm, wm), -1, np.int32)
  height = np.zeros((hm, wm), np.float32)
  # Boundary wall: one plain texture, tall, so that rays always end.
  tex_id[[0, -1], :] = 0
  tex_id[:, [0, -1]] = 0
  height[[0, -1], :] = 3.5
  height[:, [0, -1]] = 3.5

  # Facades: every block perimeter is cut into buildings of 1-3 cells.
  facades = {}
  for j, (y0, sy) in enumerate(zip(by, sizes_y)):
    for i, (x0, sx) in enumerate(zip(bx, sizes_x)):
      facades[(i, j)] = _block_facade(rng, sx, sy, n_textures)
  keys = list(facades)
  n_alias = int(round(alias * len(keys)))
  for k in rng.permutation(len(keys))[:n_alias]:
    src = keys[int(rng.integers(len(keys)))]
    t_src, h_src = facades[src]
    tgt = keys[k]
    sy, sx = facades[tgt][0].shape
    # Tile the source facade over the target block (identical where sizes agree).
    iy = np.arange(sy) % t_src.shape[0]
    ix = np.arange(sx) % t_src.shape[1]
    facades[tgt] = (t_src[np.ix_(iy, ix)], h_src[np.ix_(iy, ix)])
  for (i, j), (t, h) in facades.items():
    y0, x0 = by[j], bx[i]
    tex_id[y0:y0 + t.shape[0], x0:x0 + t.shape[1]] = t
    height[y0:y0 + t.shape[0], x0:x0 + t.shape[1]] = h

  tex = _make_textures(rng, n_textures)
  sky = np.array([[150, 205, 215], [120, 165, 170], [175, 200, 205], [160, 215, 220]], np.float32)
  floor = np.array([[70, 105], [55, 85], [200, 185], [80, 110]], np.float32)
  # Seasons drawn as a shift away from summer, of strength `season`.
  tex = tex[:1] + np.float32(season) * (tex - tex[:1])
  sky = sky[:1] + np.float32(season) * (sky - sky[:1])
  floor = floor[:1] + np.float32(season) * (floor - floor[:1])
  obj = _make_objects(rng, n_objects, street_x, street_y)
  return World(int(seed), tex_id, height, tex, sky, floor, street_x, street_y, obj)


def _block_facade(rng, sx, sy, n_textures):
  """Texture id and height per cell of one sx x sy block (only the perimeter is ever seen)."""
  t = np.zeros((sy, sx), np.int32)
  h = np.zeros((sy, sx), np.float32)
  # Perimeter in order, so that buildings are runs of neighbouring cells.
  ring = ([(0, x) for x in range(sx)] + [(y, sx - 1) for y in range(1, sy)]
          + [(sy - 1, x) for x in range(sx - 2, -1, -1)] + [(y, 0) for y in range(sy - 2, 0, -1)])
  k = 0
  while k < len(ring):
    run = int(rng.integers(1, 4))
    tid = int(rng.integers(1, n_textures))
    hb = float(rng.choice([1.3, 1.8, 2.4, 3.0, 3.8]))
    for (y, x) in ring[k:k + run]:
      t[y, x], h[y, x] = tid, hb
    k += run
  inner = np.ones((sy, sx), bool)
  inner[[0, -1], :] = False
  inner[:, [0, -1]] = False
  t[inner] = t[0, 0]
  h[inner] = h.max()
  return t, h


def _make_textures(rng, n_textures):
  """S x K x TEX_W x TEX_H facade textures (0..255); k = 0 is the plain boundary wall."""
  z = (np.arange(TEX_H) + 0.5) / TEX_ROWS_PER_UNIT           # height above ground (units)
  u = (np.arange(TEX_W) + 0.5) / TEX_W                        # position across the cell
  zz, uu = np.meshgrid(z, u, indexing="ij")                   # TEX_H x TEX_W
  base_K = np.zeros((n_textures, TEX_H, TEX_W), np.float32)
  window_K = np.zeros_like(base_K, dtype=bool)
  for k in range(n_textures):
    base_K[k], window_K[k] = _facade(rng, zz, uu, plain=(k == 0))
  # Seasons: 0 summer (as drawn), 1 autumn (wet: darker, less contrast),
  # 2 winter (snow on the ground floor and window sills, pale), 3 spring (lit windows).
  mean = base_K.mean(axis=(1, 2), keepdims=True)
  autumn = 0.75 * (mean + 0.7 * (base_K - mean))
  sill = window_K & ~np.roll(window_K, 1, axis=1)            # lowest row of each window
  winter = 0.6 * base_K + 70.0
  winter = np.where(sill | np.roll(sill, -1, axis=1), 235.0, winter)
  winter = np.where(zz[None] < 0.18, 225.0, winter)
  spring = np.where(window_K, np.clip(255.0 - 0.6 * base_K, 0, 255), base_K * 1.05)
  tex = np.stack([base_K, autumn, winter, spring]).astype(np.float32)
  tex = np.clip(tex, 0, 255)
  # Stored column-major (u before v): the renderer fetches a whole texture column per ray.
  return np.ascontiguousarray(tex.transpose(0, 1, 3, 2))


def _facade(rng, zz, uu, plain=False):
  """One facade: (TEX_H x TEX_W intensities, window mask)."""
  base = rng.uniform(70, 200)
  img = np.full(zz.shape, base, np.float32)
  win = np.zeros(zz.shape, bool)
  if plain:   # the boundary wall: concrete panels with joints, 3 per cell and every 1.2 units
    joint = (np.mod(uu * 3, 1.0) < 0.08) | (np.mod(zz, 1.2) < 0.07)
    img = np.where(joint, base - 45.0, img + 10.0 * np.sin(uu * 19.0))
    return np.clip(img + rng.normal(0.0, 4.0, img.shape), 0, 255), win
  kind = rng.integers(5)
  ground = rng.uniform(0.55, 0.95)
  if kind == 0 or kind == 4:   # window grid; 4 = also brick courses
    fh = rng.uniform(0.6, 1.0)
    n_col = int(rng.integers(1, 3))
    ww, wh, wz = rng.uniform(0.3, 0.7), rng.uniform(0.35, 0.65), rng.uniform(0.1, 0.3)
    lz = np.mod(zz - ground, fh) / fh
    lu = np.mod(uu * n_col, 1.0)
    win = (zz > ground) & (lz > wz) & (lz < wz + wh) & (np.abs(lu - 0.5) < ww / 2)
    if kind == 4:
      img += np.where(np.mod(np.floor(zz * 8), 2) == 0, 18.0, -18.0)
  elif kind == 1:              # vertical panels with narrow slit windows
    n_col = int(rng.integers(2, 5))
    lu = np.mod(uu * n_col, 1.0)
    img += np.where(lu < 0.15, rng.uniform(-60, 60), 0.0)
    win = (zz > ground) & (np.abs(lu - 0.6) < 0.12) & (np.mod(zz, 0.5) > 0.15)
  elif kind == 2:              # horizontal bands (ribbon windows)
    fh = rng.uniform(0.5, 0.9)
    lz = np.mod(zz - ground, fh) / fh
    win = (zz > ground) & (lz > 0.35) & (lz < 0.75)
  else:                        # curtain wall: glass with mullions
    fh, n_col = rng.uniform(0.35, 0.6), int(rng.integers(2, 5))
    win = (zz > 0.1) & (np.mod(zz, fh) / fh > 0.1) & (np.mod(uu * n_col, 1.0) > 0.12)
  window_level = base + rng.choice([-1.0, 1.0], p=[0.8, 0.2]) * rng.uniform(55, 100)
  img = np.where(win, window_level, img)
  # Ground floor: a shop front, a door or a plinth, placed off-centre so facades have a direction.
  g = rng.integers(3)
  if g == 0:
    shop = (zz < ground * 0.85) & (zz > 0.08) & (np.abs(uu - rng.uniform(0.3, 0.7)) < 0.35)
    img = np.where(shop, rng.uniform(20, 60), img)
  elif g == 1:
    door = (zz < ground * 0.8) & (np.abs(uu - rng.uniform(0.25, 0.75)) < 0.13)
    img = np.where(door, rng.uniform(20, 90), img)
  else:
    img = np.where(zz < 0.25, base * 0.6, img)
  img += rng.normal(0.0, rng.uniform(3, 10), img.shape)   # grain, fixed per texture
  return np.clip(img, 0, 255), win


def _make_objects(rng, n, street_x, street_y):
  """M moving billboards on the streets: people near the walls, vehicles on the lanes.

  Each object moves back and forth along a straight street segment:
  pos(t) = start + dir * length * tri(speed * t / length + phase).
  """
  kind = (rng.random(n) < 0.4).astype(np.int32)       # 40 % vehicles
  vertical = rng.random(n) < 0.5
  nb = len(street_x) - 1
  start = np.zeros((n, 2), np.float32)
  direction = np.zeros((n, 2), np.float32)
  length = np.zeros(n, np.float32)
  for m in range(n):
    a = int(rng.integers(0, nb))            # segment between node a and node b
    b = int(rng.integers(a + 1, min(nb, a + 3) + 1))
    c = int(rng.integers(0, nb + 1))        # which street
    side = rng.choice([-1.0, 1.0])
    lane = side * (rng.uniform(0.6, 0.8) if kind[m] == PERSON else rng.uniform(0.25, 0.45))
    if vertical[m]:
      start[m] = (street_x[c] + lane, street_y[a])
      direction[m] = (0.0, 1.0)
      length[m] = street_y[b] - street_y[a]
    else:
      start[m] = (street_x[a], street_y[c] + lane)
      direction[m] = (1.0, 0.0)
      length[m] = street_x[b] - street_x[a]
  person = kind == PERSON
  speed = np.where(person, rng.uniform(0.01, 0.03, n), rng.uniform(0.06, 0.15, n)).astype(np.float32)
  # Three horizontal bands per sprite: person = head / torso / legs; vehicle = cabin / body / wheels.
  band_v = np.where(person[:, None], [[0.14, 0.55]], [[0.4, 0.82]]).astype(np.float32)
  # Half-widths (of the unit-wide sprite) of each band, and an inner gap for the third band
  # (between the legs, between the wheels).
  half = np.where(person[:, None], [[0.13, 0.42, 0.36]], [[0.32, 0.5, 0.44]]).astype(np.float32)
  gap = np.where(person, 0.05, 0.25).astype(np.float32)
  shade = np.stack([np.where(person, rng.uniform(110, 190, n), rng.uniform(20, 60, n)),   # head / windows
                    rng.uniform(10, 245, n),                                              # torso / body
                    np.where(person, rng.uniform(15, 90, n), rng.uniform(5, 30, n))], 1)  # legs / wheels
  return {
      "kind": kind,
      "start": start,
      "dir": direction,
      "length": length,
      "speed": speed,
      "phase": rng.random(n).astype(np.float32),
      "width": np.where(person, rng.uniform(0.28, 0.38, n), rng.uniform(0.9, 1.4, n)).astype(np.float32),
      "height": np.where(person, rng.uniform(0.52, 0.64, n), rng.uniform(0.45, 0.6, n)).astype(np.float32),
      "band_v": band_v,
      "half": half,
      "gap": gap,
      "shade": shade.astype(np.float32),
  }
