"""Jitted column ray caster for the procedural world (Wolfenstein-style DDA over the grid).

`render_batch` is pure and un-jitted; `jitted_renderer(...)` returns the cached
`jax.jit` of it for one static configuration (image size, field of view, with or
without moving objects), so a process compiles each shape once.

Per frame the renderer takes a pose (x, y, heading) and a "look": the appearance
of that moment (season, exposure gain, gamma, sensor-noise sigma, per-face sun
shading, horizon jitter, a noise key). Work is organised per image column (one
ray per column: DDA, wall distance, texture column, nearest sprite) and then per
pixel only selects, fetches one texel and adds noise. Column values are
broadcast down the image and row values (sky, floor) across it.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from lcd_jax.data import world_map as wm

NEAR = 0.3        # sprites closer than this (units) are not drawn
FOG_DIST = 12.0   # e-folding distance of the haze (units)
N_NEAR = 8        # sprites considered per frame (the nearest visible ones)


def _bucket(n: int, step: int) -> int:
  return max(step, -(-n // step) * step)


def device_arrays(world: wm.World) -> dict:
  """The world as a dict of jnp arrays (the renderer's first argument).

  Map and texture arrays are padded to multiples of 64, objects to 256, so that worlds of other
  seeds (other map sizes, object counts) reuse the same compiled renderer.
  """
  o = world.obj
  hm, wmap = world.map_shape
  ph, pw = _bucket(hm, 64), _bucket(wmap, 64)
  cell_tex = np.zeros((ph, pw), np.int32)
  cell_h = np.full((ph, pw), 3.5, np.float32)       # solid beyond the boundary wall (never reached)
  cell_tex[:hm, :wmap] = np.maximum(world.cell_tex_HmxWm, 0)
  cell_h[:hm, :wmap] = world.cell_height_HmxWm
  s, k, u, v = world.tex_SxKxUxV.shape
  tex = np.zeros((s, _bucket(k, 64), u, v), np.float32)
  tex[:, :k] = world.tex_SxKxUxV
  m = world.n_objects
  pm = _bucket(m, 256)

  def pad(a, fill=0.0):
    out = np.full((pm,) + a.shape[1:], fill, a.dtype)
    out[:m] = a
    return jnp.asarray(out)

  return {
      "cell_tex": jnp.asarray(cell_tex),
      "cell_h": jnp.asarray(cell_h),
      "tex": jnp.asarray(tex.reshape(-1)),
      "sky": jnp.asarray(world.sky_Sx3),
      "floor": jnp.asarray(world.floor_Sx2),
      "obj_valid": pad(np.ones(m, bool), False),
      "obj_start": pad(o["start"]), "obj_dir": pad(o["dir"]),
      "obj_len": pad(o["length"], 1.0), "obj_speed": pad(o["speed"]),
      "obj_phase": pad(o["phase"]), "obj_width": pad(o["width"], 0.1),
      "obj_height": pad(o["height"], 0.1), "obj_band_v": pad(o["band_v"], 0.5),
      "obj_half": pad(o["half"]), "obj_gap": pad(o["gap"]),
      "obj_shade": pad(o["shade"]),
  }


def render_batch(arr: dict, pose_Bx3, t_B, look: dict, *, height: int, width: int,
                 fov_deg: float, vfov_deg: float, dynamic: bool, max_steps: int):
  """Renders B frames -> (grey_BxHxW uint8, label_BxHxW uint8: 0 sky, 1 floor, 2 wall, 3 dynamic)."""
  cols = render_columns(arr, pose_Bx3, t_B, look, height=height, width=width, fov_deg=fov_deg,
                        vfov_deg=vfov_deg, dynamic=dynamic, max_steps=max_steps)
  return render_pixels(arr, cols, look, height=height, width=width, dynamic=dynamic)


def render_columns(arr: dict, pose_Bx3, t_B, look: dict, *, height: int, width: int,
                   fov_deg: float, vfov_deg: float, dynamic: bool, max_steps: int) -> dict:
  """Per column and per row work: ray casting, wall span and texture column, sprites, sky, floor."""
  H, W = height, width
  n_tex, tex_u, tex_v = arr["tex"].shape[0], wm.TEX_W, wm.TEX_H
  hm, wmap = arr["cell_tex"].shape
  n_k = n_tex // (wm.N_SEASONS * tex_u * tex_v)
  tan_h = math.tan(math.radians(fov_deg) / 2)
  f_h, f_v = focal_lengths(H, W, fov_deg, vfov_deg)
  cam_h = wm.CAM_HEIGHT

  px, py, th = pose_Bx3[:, 0:1], pose_Bx3[:, 1:2], pose_Bx3[:, 2:3]
  hor = H / 2 + look["pitch"][:, None]                # horizon row (B, 1)
  dx, dy = jnp.cos(th), jnp.sin(th)
  plx, ply = -dy * tan_h, dx * tan_h                 # camera plane: screen right
  cam_x = (2 * (jnp.arange(W, dtype=jnp.float32) + 0.5) / W - 1)[None, :]
  rdx, rdy = dx + plx * cam_x, dy + ply * cam_x      # (B, W), un-normalised: DDA gives perpendicular depth

  # --- per column: DDA to the first wall cell -------------------------------------------------
  big = jnp.float32(1e30)
  ddx = jnp.where(rdx == 0, big, jnp.abs(1 / jnp.where(rdx == 0, 1.0, rdx)))
  ddy = jnp.where(rdy == 0, big, jnp.abs(1 / jnp.where(rdy == 0, 1.0, rdy)))
  mx0 = jnp.floor(px).astype(jnp.int32) + jnp.zeros_like(rdx, jnp.int32)
  my0 = jnp.floor(py).astype(jnp.int32) + jnp.zeros_like(rdy, jnp.int32)
  stx = jnp.where(rdx < 0, -1, 1).astype(jnp.int32)
  sty = jnp.where(rdy < 0, -1, 1).astype(jnp.int32)
  sdx0 = jnp.where(rdx < 0, px - mx0, mx0 + 1.0 - px) * ddx
  sdy0 = jnp.where(rdy < 0, py - my0, my0 + 1.0 - py) * ddy
  cell_h_flat = arr["cell_h"].reshape(-1)

  def step(_, st):
    mx, my, sdx, sdy, side, hit = st
    go_x = sdx < sdy
    adv_x, adv_y = go_x & ~hit, ~go_x & ~hit
    mx = mx + jnp.where(adv_x, stx, 0)
    my = my + jnp.where(adv_y, sty, 0)
    sdx = sdx + jnp.where(adv_x, ddx, 0.0)
    sdy = sdy + jnp.where(adv_y, ddy, 0.0)
    side = jnp.where(adv_x, 0, jnp.where(adv_y, 1, side))
    idx = jnp.clip(my, 0, hm - 1) * wmap + jnp.clip(mx, 0, wmap - 1)
    hit = hit | (cell_h_flat[idx] > 0)
    return mx, my, sdx, sdy, side, hit

  st = (mx0, my0, sdx0, sdy0, jnp.zeros_like(mx0), jnp.zeros(rdx.shape, bool))
  mx, my, sdx, sdy, side, hit = jax.lax.fori_loop(0, max_steps, step, st)
  dist = jnp.where(side == 0, sdx - ddx, sdy - ddy)
  dist = jnp.maximum(dist, 1e-3)
  idx = jnp.clip(my, 0, hm - 1) * wmap + jnp.clip(mx, 0, wmap - 1)
  wall_h = jnp.where(hit, cell_h_flat[idx], cam_h)   # unfinished rays: haze at the horizon
  tex_id = jnp.maximum(arr["cell_tex"].reshape(-1)[idx], 0)
  wall_x = jnp.where(side == 0, py + dist * rdy, px + dist * rdx)
  wall_x = wall_x - jnp.floor(wall_x)
  # Texture u runs left to right as seen from the street, whichever face is hit.
  flip = jnp.where(side == 0, rdx < 0, rdy > 0)
  u = jnp.clip((jnp.where(flip, 1.0 - wall_x, wall_x) * tex_u).astype(jnp.int32), 0, tex_u - 1)
  face = jnp.where(side == 0, jnp.where(rdx > 0, 0, 1), jnp.where(rdy > 0, 2, 3))
  face_gain = jnp.take_along_axis(look["face"], face, axis=1)
  season = look["season"][:, None]
  fog = jnp.exp(-dist / FOG_DIST)
  fog = jnp.where(hit, fog, 0.0)
  sky = arr["sky"][look["season"]]                   # (B, 3): zenith, horizon, haze
  haze = sky[:, 2:3]
  wall_mul = fog * face_gain                         # wall = texel * mul + add
  wall_add = (1 - fog) * haze
  col_base = ((season * n_k + tex_id) * tex_u + u) * tex_v
  top = hor - f_v * (wall_h - cam_h) / dist          # (B, W) first wall row
  bot = hor + f_v * cam_h / dist                     # first floor row
  # Texture row of pixel row y: height z above the ground, rows_per_unit texels per unit.
  zr_a = (cam_h + (hor - 0.5) * dist / f_v) * wm.TEX_ROWS_PER_UNIT
  zr_b = -dist / f_v * wm.TEX_ROWS_PER_UNIT

  # --- per row: sky and floor shading ---------------------------------------------------------
  yy = jnp.arange(H, dtype=jnp.float32)[None, :]     # (1, H)
  elev = jnp.clip((hor - yy - 0.5) / H, 0.0, 1.0)
  sky_row = sky[:, 1:2] + (sky[:, 0:1] - sky[:, 1:2]) * jnp.sqrt(elev * 2.0).clip(0, 1)
  fl = arr["floor"][look["season"]]
  fdist = f_v * cam_h / jnp.maximum(yy + 0.5 - hor, 0.5)
  ffog = jnp.exp(-fdist / FOG_DIST)
  floor_row = (fl[:, 0:1] + (fl[:, 1:2] - fl[:, 0:1]) * (1 - jnp.exp(-fdist / 3.0))) * ffog + haze * (1 - ffog)

  # --- per column: nearest moving object in front of the wall ---------------------------------
  if dynamic:
    spr = _sprites_per_column(arr, px, py, dx, dy, t_B, dist, f_h, f_v, tan_h, hor, W, cam_h, haze)

  # Per-frame tone curve x (1 + k (1 - x)), k chosen so that it matches x ** gamma at mid grey.
  tone_k = (2.0 * (jnp.exp2(1.0 - look["gamma"]) - 1.0)).clip(-1.0, 1.0)
  cols = dict(zr_a=zr_a, zr_b=zr_b, col_base=col_base, top=top, bot=bot, wall_mul=wall_mul,
              wall_add=wall_add, sky_row=sky_row, floor_row=floor_row, gain=look["gain"] / 255.0,
              tone_k=tone_k, dist=jnp.where(hit, dist, 0.0), hor=hor)
  if dynamic:
    cols["spr"] = spr
  return cols


def render_pixels(arr: dict, cols: dict, look: dict, *, height: int, width: int, dynamic: bool):
  """Per pixel (B, H, W): column values broadcast down the image, row values across it."""
  H, W, tex_v = height, width, wm.TEX_H
  zr_a, zr_b, col_base, top, bot = cols["zr_a"], cols["zr_b"], cols["col_base"], cols["top"], cols["bot"]
  wall_mul, wall_add, sky_row, floor_row = cols["wall_mul"], cols["wall_add"], cols["sky_row"], cols["floor_row"]
  spr = cols.get("spr")
  y3 = jnp.arange(H, dtype=jnp.float32)[None, :, None]
  c_ = lambda a: a[:, None, :]
  r = jnp.clip((c_(zr_a) + c_(zr_b) * y3).astype(jnp.int32), 0, tex_v - 1)
  texel = arr["tex"][c_(col_base) + r]
  is_sky = y3 < c_(top)
  is_floor = y3 >= c_(bot)
  val = jnp.where(is_sky, sky_row[:, :, None],
                  jnp.where(is_floor, floor_row[:, :, None], texel * c_(wall_mul) + c_(wall_add)))
  label = jnp.where(is_sky, 0, jnp.where(is_floor, 1, 2)).astype(jnp.uint8)
  if dynamic:
    alpha, sval = _sprite_pixels(spr, y3)
    val = jnp.where(alpha, sval, val)
    label = jnp.where(alpha, jnp.uint8(3), label)
  # Exposure, then a tone curve x (1 + k (1 - x)) that matches x ** gamma at mid grey
  # (a true power costs half the render time on CPU), then sensor noise.
  x = jnp.clip(val * cols["gain"][:, None, None], 0.0, 1.0)
  k = cols["tone_k"][:, None, None]
  val = 255.0 * x * (1.0 + k * (1.0 - x))
  val = val + look["sigma"][:, None, None] * _hash_noise(look["key"], H, W)
  img = jnp.clip(val + 0.5, 0, 255).astype(jnp.uint8)
  return img, label


def render_depth(arr: dict, cols: dict, *, height: int, width: int, f_v: float, dynamic: bool):
  """Per pixel (B, H, W) float32 depth along the optical axis (units); 0 where nothing is hit (sky, haze)."""
  H = height
  y3 = jnp.arange(H, dtype=jnp.float32)[None, :, None]
  c_ = lambda a: a[:, None, :]
  hor = cols["hor"][:, :, None]                                         # (B, 1, 1)
  floor = f_v * wm.CAM_HEIGHT / jnp.maximum(y3 + 0.5 - hor, 0.5)        # the ground plane seen at row y
  wall = jnp.broadcast_to(c_(cols["dist"]), (cols["dist"].shape[0], H, width))
  depth = jnp.where(y3 < c_(cols["top"]), 0.0, jnp.where(y3 >= c_(cols["bot"]), floor, wall))
  if dynamic:
    alpha, _ = _sprite_pixels(cols["spr"], y3)
    depth = jnp.where(alpha, c_(cols["spr"]["d"]), depth)
  return depth


def _sprites_per_column(arr, px, py, dx, dy, t_B, wall_dist, f_h, f_v, tan_h, hor, W, cam_h, haze):
  """Per column (B, W): the nearest sprite not hidden by the wall, as a dict of column arrays."""
  length = arr["obj_len"]
  q = arr["obj_speed"][None, :] * t_B[:, None] / (2 * length[None, :]) + arr["obj_phase"][None, :]
  tri = 1 - jnp.abs(2 * (q - jnp.floor(q)) - 1)                         # (B, M) in [0, 1]
  ox = arr["obj_start"][None, :, 0] + arr["obj_dir"][None, :, 0] * length * tri
  oy = arr["obj_start"][None, :, 1] + arr["obj_dir"][None, :, 1] * length * tri
  rx, ry = ox - px, oy - py
  depth = rx * dx + ry * dy
  lat = -rx * dy + ry * dx                                              # along screen right
  width = arr["obj_width"][None, :]
  visible = arr["obj_valid"][None, :] & (depth > NEAR) & (jnp.abs(lat) < depth * tan_h + width)
  k = min(N_NEAR, length.shape[0])
  _, near_BxK = jax.lax.top_k(jnp.where(visible, -depth, -jnp.inf), k)

  def pick(a):                                                          # (B, M) or (M,) -> (B, K)
    a = jnp.broadcast_to(a, depth.shape) if a.ndim == 1 else a
    return jnp.take_along_axis(a, near_BxK, axis=1)

  d_k, vis_k = pick(depth), pick(visible)
  d_safe = jnp.where(vis_k, d_k, 1.0)
  sx = W / 2 * (1 + pick(lat) / (d_safe * tan_h))
  hw = f_h * pick(width[0]) / (2 * d_safe)
  top = hor - f_v * (pick(arr["obj_height"]) - cam_h) / d_safe
  bot = hor + f_v * cam_h / d_safe
  c = jnp.arange(W, dtype=jnp.float32)[None, :, None] + 0.5
  u = (c - sx[:, None, :]) / (2 * hw[:, None, :]) + 0.5                # (B, W, K)
  cover = vis_k[:, None, :] & (u >= 0) & (u < 1) & (d_k[:, None, :] < wall_dist[..., None])
  d_cover = jnp.where(cover, d_k[:, None, :], jnp.inf)
  best = jnp.argmin(d_cover, axis=2)                                    # (B, W)
  any_cover = jnp.any(cover, axis=2)

  def col(a_BxK):
    return jnp.take_along_axis(a_BxK, best, axis=1)

  u_c = jnp.take_along_axis(u, best[..., None], axis=2)[..., 0]
  obj = jnp.take_along_axis(near_BxK, best, axis=1)                     # object id per column
  au = jnp.abs(u_c - 0.5)
  half, gap = arr["obj_half"][obj], arr["obj_gap"][obj]
  d_c = col(d_safe)
  fog = jnp.exp(-d_c / FOG_DIST)[..., None]
  shade = arr["obj_shade"][obj] * fog + haze[..., None] * (1 - fog)   # (B, W, 3)
  band_v = arr["obj_band_v"][obj]
  return {
      "on": any_cover, "top": col(top), "inv_h": 1.0 / jnp.maximum(col(bot) - col(top), 1e-3),
      "v1": band_v[..., 0], "v2": band_v[..., 1],
      "m0": au < half[..., 0], "m1": au < half[..., 1], "m2": (au < half[..., 2]) & (au >= gap),
      "s0": shade[..., 0], "s1": shade[..., 1], "s2": shade[..., 2], "d": d_c,
  }


def _sprite_pixels(spr, y3):
  """Per pixel: (drawn mask, intensity) of the column's sprite."""
  e = lambda k: spr[k][:, None, :]
  v = (y3 + 0.5 - e("top")) * e("inv_h")
  inside = e("on") & (v >= 0) & (v < 1)
  b0, b1 = v < e("v1"), v < e("v2")
  alpha = inside & jnp.where(b0, e("m0"), jnp.where(b1, e("m1"), e("m2")))
  sval = jnp.where(b0, e("s0"), jnp.where(b1, e("s1"), e("s2")))
  return alpha, sval


def _hash_noise(key_B, H, W):
  """Zero-mean unit-variance noise (B, H, W) from an integer hash of (key, pixel)."""
  p = (jnp.arange(H, dtype=jnp.uint32)[:, None] * jnp.uint32(W) + jnp.arange(W, dtype=jnp.uint32)[None, :])
  x = p[None] * jnp.uint32(0x9E3779B1) ^ key_B.astype(jnp.uint32)[:, None, None]
  x = x ^ (x >> 16)
  x = x * jnp.uint32(0x7FEB352D)
  x = x ^ (x >> 15)
  x = x * jnp.uint32(0x846CA68B)
  x = x ^ (x >> 16)
  u1 = (x & jnp.uint32(0xFFFF)).astype(jnp.float32)
  u2 = (x >> 16).astype(jnp.float32)
  # Sum of two uniforms: triangular, variance 1/6 on [-1, 1] -> scale to unit variance.
  return ((u1 + u2) * (1.0 / 65535.0) - 1.0) * np.float32(math.sqrt(6.0))


def focal_lengths(height: int, width: int, fov_deg: float, vfov_deg: float) -> tuple[float, float]:
  """(f_h, f_v) in pixels of the ray caster's camera."""
  return (width / 2) / math.tan(math.radians(fov_deg) / 2), (height / 2) / math.tan(math.radians(vfov_deg) / 2)


def intrinsics(height: int, width: int, fov_deg: float, vfov_deg: float, pitch_N) -> np.ndarray:
  """Per-frame pinhole K (N, 3, 3), OpenCV convention (pixel centres at integers).

  Pitch moves the horizon row, which for this camera is a shift of the principal point.
  """
  f_h, f_v = focal_lengths(height, width, fov_deg, vfov_deg)
  pitch = np.asarray(pitch_N, np.float64).reshape(-1)
  K = np.zeros((len(pitch), 3, 3), np.float64)
  K[:, 0, 0], K[:, 1, 1], K[:, 2, 2] = f_h, f_v, 1.0
  K[:, 0, 2] = width / 2 - 0.5
  K[:, 1, 2] = height / 2 + pitch - 0.5
  return K


@functools.lru_cache(maxsize=None)
def jitted_renderer(height: int, width: int, fov_deg: float, vfov_deg: float, dynamic: bool,
                    max_steps: int, with_depth: bool = False):
  """`render_batch` for one static configuration, jitted and cached (one compile per shape).

  The two stages are jitted apart on purpose: inside one program XLA (CPU) fuses the
  column computations (sin, cos, divisions, gathers) into the per-pixel loop and redoes
  them for every row, which made rendering 2-3x slower. With `with_depth` the render
  returns (grey, label, depth).
  """
  columns = jax.jit(functools.partial(render_columns, height=height, width=width, fov_deg=fov_deg,
                                      vfov_deg=vfov_deg, dynamic=dynamic, max_steps=max_steps))
  pixels = jax.jit(functools.partial(render_pixels, height=height, width=width, dynamic=dynamic))
  depth = jax.jit(functools.partial(render_depth, height=height, width=width, dynamic=dynamic,
                                    f_v=focal_lengths(height, width, fov_deg, vfov_deg)[1]))

  def render(arr, pose_Bx3, t_B, look):
    cols = columns(arr, pose_Bx3, t_B, look)
    if with_depth:
      return (*pixels(arr, cols, look), depth(arr, cols))
    return pixels(arr, cols, look)
  render.stages = (columns, pixels)
  return render
