"""Camera input through dataset specs: calib= (undistortion), warp= (four-point transform), video:,
checked against OpenCV on synthetic lens distortion, and their one-line errors."""

from __future__ import annotations

import argparse
import json

import cv2
import numpy as np
import pytest

from lcd_jax.cli import detect, main
from lcd_jax.data import preprocess as pp
from lcd_jax.data.specs import load_dataset
from lcd_jax.errors import LcdError
from tests.conftest import tiny_nordland

H, W = 240, 320
K = np.array([[200.0, 0.0, 158.5], [0.0, 205.0, 121.0], [0.0, 0.0, 1.0]])
D_PINHOLE = np.array([-0.3, 0.1, 0.001, -0.001, 0.0])
D_FISHEYE = np.array([0.05, -0.02, 0.003, -0.001])
SIGMA = 1.2  # blob radius (px): small, so the local stretch of the lens barely moves a centroid


@pytest.fixture(autouse=True)
def no_frame_cache(monkeypatch):
  monkeypatch.setenv("LCD_CACHE", "off")


def grid_points() -> np.ndarray:
  """(N, 2) x, y of a dot grid in the undistorted image, well inside the frame."""
  xs, ys = np.meshgrid(np.arange(60, 261, 40.0), np.arange(50, 191, 35.0))
  return np.stack([xs.ravel(), ys.ravel()], 1)


def normalised(points_Nx2: np.ndarray) -> np.ndarray:
  return (points_Nx2 - K[:2, 2]) / np.diag(K)[:2]


def distort_pinhole(points_Nx2: np.ndarray) -> np.ndarray:
  xy = normalised(points_Nx2)
  obj = np.concatenate([xy, np.ones((len(xy), 1))], 1)
  img, _ = cv2.projectPoints(obj, np.zeros(3), np.zeros(3), K, D_PINHOLE)
  return img.reshape(-1, 2)


def distort_fisheye(points_Nx2: np.ndarray) -> np.ndarray:
  return cv2.fisheye.distortPoints(normalised(points_Nx2)[None], K, D_FISHEYE).reshape(-1, 2)


def blobs(centres_Nx2: np.ndarray, h: int = H, w: int = W) -> np.ndarray:
  """uint8 image of Gaussian dots at sub-pixel centres on a dark background."""
  yy, xx = np.mgrid[:h, :w].astype(np.float64)
  img = np.zeros((h, w))
  for x, y in centres_Nx2:
    img += np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * SIGMA ** 2))
  return np.clip(10 + 240 * img, 0, 255).astype(np.uint8)


def centroids(image: np.ndarray, guesses_Nx2: np.ndarray, radius: int = 4) -> np.ndarray:
  """Intensity-weighted centre of each dot near its expected position."""
  out = []
  for gx, gy in guesses_Nx2:
    x0, y0 = int(round(gx)), int(round(gy))
    win = image[y0 - radius:y0 + radius + 1, x0 - radius:x0 + radius + 1].astype(np.float64)
    win = np.clip(win - 10, 0, None)
    yy, xx = np.mgrid[y0 - radius:y0 + radius + 1, x0 - radius:x0 + radius + 1]
    out.append([(win * xx).sum() / win.sum(), (win * yy).sum() / win.sum()])
  return np.array(out)


def write_yaml(path, dist, model="pinhole", size=(H, W), matrix=K):
  fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
  fs.write("camera_matrix", np.asarray(matrix, np.float64))
  fs.write("distortion_coefficients", np.asarray(dist, np.float64).reshape(-1, 1))
  fs.write("model", model)
  if size is not None:
    fs.write("image_height", size[0])
    fs.write("image_width", size[1])
  fs.release()
  return str(path)


def write_frames(folder, images) -> str:
  folder.mkdir()
  for i, im in enumerate(images):
    cv2.imwrite(str(folder / f"frame{i:03d}.png"), im)
  return str(folder)


# ----------------------------------------------------------------------------- calib=

def test_folder_calib_yaml_puts_grid_points_back(tmp_path):
  pts = grid_points()
  raw = blobs(distort_pinhole(pts))
  folder = write_frames(tmp_path / "raw", [raw, raw])
  calib = write_yaml(tmp_path / "cam.yaml", D_PINHOLE)
  ds = load_dataset(f"folder:{folder},calib={calib}")
  assert ds.frames.shape == (2, H, W)
  assert np.abs(distort_pinhole(pts) - pts).max() > 5  # the lens really moves the dots
  np.testing.assert_allclose(centroids(ds.frames[0], pts), pts, atol=0.5)
  ref = cv2.undistort(raw, K, D_PINHOLE)
  assert np.abs(ds.frames[0].astype(int) - ref)[5:-5, 5:-5].max() <= 2


def test_undistortion_comes_before_resizing(tmp_path):
  pts = grid_points()
  folder = write_frames(tmp_path / "raw", [blobs(distort_pinhole(pts))])
  calib = write_yaml(tmp_path / "cam.yaml", D_PINHOLE)
  ds = load_dataset(f"folder:{folder},calib={calib},size=120x160")
  assert ds.frames.shape == (1, 120, 160)
  half = (pts + 0.5) / 2 - 0.5  # pixel centres under a factor-2 area resize
  np.testing.assert_allclose(centroids(ds.frames[0], half, radius=3), half, atol=0.5)


def test_fisheye_ros_style_yaml(tmp_path):
  """A ROS camera_info file (no %YAML header, {rows, cols, data} matrices, distortion_model: equidistant)."""
  pts = grid_points()[::2]
  raw = blobs(distort_fisheye(pts))
  path = tmp_path / "camera_info.yaml"
  path.write_text(f"image_width: {W}\nimage_height: {H}\ncamera_name: cam0\n"
                  f"camera_matrix:\n  rows: 3\n  cols: 3\n  data: {K.ravel().tolist()}\n"
                  "distortion_model: equidistant\n"
                  f"distortion_coefficients:\n  rows: 1\n  cols: 4\n  data: {D_FISHEYE.tolist()}\n")
  c = pp.load_calibration(str(path))
  assert c.model == "fisheye" and c.image_size == (H, W) and np.allclose(c.D, D_FISHEYE)
  ds = load_dataset(f"npz:{_npz(tmp_path, raw[None])},calib={path}")
  np.testing.assert_allclose(centroids(ds.frames[0], pts), pts, atol=0.5)
  ref = cv2.fisheye.undistortImage(raw, K, D_FISHEYE, Knew=K)
  assert np.abs(ds.frames[0].astype(int) - ref)[5:-5, 5:-5].max() <= 2


def test_json_calibration_forms(tmp_path):
  p = tmp_path / "cam.json"
  p.write_text(json.dumps({"K": K.tolist(), "D": D_PINHOLE.tolist(), "distortion_model": "plumb_bob"}))
  c = pp.load_calibration(str(p))
  assert (c.fx, c.fy, c.cx, c.cy, c.model, c.image_size) == (200.0, 205.0, 158.5, 121.0, "pinhole", None)
  np.testing.assert_array_equal(c.D, D_PINHOLE)
  p.write_text(json.dumps({"fx": 200, "fy": 205, "cx": 158.5, "cy": 121, "dist": [0.1, 0, 0, 0],
                           "model": "fisheye"}))
  assert pp.load_calibration(str(p)).model == "fisheye"


# ----------------------------------------------------------------------------- warp=

def test_warp_after_undistortion_then_resize(tmp_path):
  raw = blobs(distort_pinhole(grid_points()))
  folder = write_frames(tmp_path / "raw", [raw])
  calib = write_yaml(tmp_path / "cam.yaml", D_PINHOLE)
  corners = np.array([[50, 40], [270, 45], [265, 200], [55, 195]], np.float32)
  warp = ":".join(str(int(v)) for v in corners.ravel())
  ds = load_dataset(f"folder:{folder},calib={calib},warp={warp}")
  ref = pp.four_point_transform(cv2.undistort(raw, K, D_PINHOLE), corners)
  assert ds.frames.shape[1:] == ref.shape
  assert np.abs(ds.frames[0].astype(int) - ref).max() <= 2
  small = load_dataset(f"folder:{folder},calib={calib},warp={warp},size=40x60")
  assert small.frames.shape == (1, 40, 60)


def test_warp_on_npz_and_cross_traversal(tmp_path):
  rng = np.random.default_rng(0)
  imgs = cv2.resize(rng.uniform(0, 255, (6, 8)), (80, 60)).astype(np.uint8)[None].repeat(3, 0)
  ds = load_dataset(f"npz:{_npz(tmp_path, imgs)},warp=10:5:70:5:70:55:10:55")
  np.testing.assert_array_equal(ds.frames[1], pp.four_point_transform(imgs[1], [[10, 5], [70, 5], [70, 55], [10, 55]]))
  nord = load_dataset(f"nordland:{tiny_nordland(tmp_path / 'n.npz', n=8)},warp=2:2:29:2:29:13:2:13")
  assert nord.frames.shape == nord.queries.shape == (8, 11, 27)  # the edge lengths of the quadrilateral


def write_layout(root, scheme: str, image: np.ndarray) -> str:
  """The smallest fabmap / kitti / vprbench folder holding copies of `image`."""
  if scheme == "fabmap":
    write_frames(root, [image] * 4)  # frame000..frame003: left = odd numbers
    return f"fabmap:{root},gt=none"
  if scheme == "kitti":
    root.mkdir()
    write_frames(root / "image_0", [image] * 3)
    return f"kitti:{root}"
  root.mkdir()
  write_frames(root / "ref", [image] * 3)
  write_frames(root / "query", [image] * 2)
  rows = np.empty((2, 2), dtype=object)
  rows[0, 0], rows[0, 1], rows[1, 0], rows[1, 1] = 0, [0], 1, [1]
  np.save(root / "ground_truth_new.npy", rows, allow_pickle=True)
  return f"vprbench:{root}"


@pytest.mark.parametrize("scheme", ["fabmap", "kitti", "vprbench"])
def test_every_image_loader_undistorts_and_warps_before_resizing(tmp_path, scheme):
  raw = blobs(distort_pinhole(grid_points()))
  calib = write_yaml(tmp_path / "cam.yaml", D_PINHOLE)
  spec = write_layout(tmp_path / scheme, scheme, raw)
  ds = load_dataset(f"{spec},calib={calib},warp=40:30:280:30:280:210:40:210,size=60x80")
  corners = [[40, 30], [280, 30], [280, 210], [40, 210]]
  ref = cv2.resize(pp.four_point_transform(cv2.undistort(raw, K, D_PINHOLE), corners), (80, 60),
                   interpolation=cv2.INTER_AREA)
  for frames in (ds.frames, ds.queries) if ds.queries is not None else (ds.frames,):
    assert frames.shape[1:] == (60, 80)
    assert np.abs(frames.astype(int) - ref).max() <= 2


# ----------------------------------------------------------------------------- video:

def write_video(path, n=12, h=64, w=80):
  """MJPG .avi (works without a GUI): frame i is grey level 15 * i with a bright square at x = 5 * i."""
  writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (w, h), False)
  assert writer.isOpened()
  frames = []
  for i in range(n):
    f = np.full((h, w), 15 * i, np.uint8)
    f[20:36, 5 * i:5 * i + 16] = 250
    writer.write(f)
    frames.append(f)
  writer.release()
  return str(path), np.stack(frames)


def test_video_every_other_frame(tmp_path):
  path, src = write_video(tmp_path / "drive.avi")
  ds = load_dataset(f"video:{path},step=2")
  assert ds.protocol == "in-sequence" and ds.gt is None and ds.frames.shape == (6, 64, 80)
  np.testing.assert_array_equal(ds.extras["frame_index"], [0, 2, 4, 6, 8, 10])
  np.testing.assert_allclose(ds.extras["time_s"], np.arange(0, 12, 2) / 10.0)
  err = np.abs(ds.frames.astype(int)[:, None] - src[None].astype(int)).mean(axis=(2, 3))  # (kept, source)
  assert err.argmin(1).tolist() == [0, 2, 4, 6, 8, 10] and err.min(1).max() < 6  # MJPG is lossy
  small = load_dataset(f"video:{path},step=3,size=32x40,limit=2")
  assert small.frames.shape == (2, 32, 40)
  np.testing.assert_array_equal(small.extras["frame_index"], [0, 3])


def test_video_ground_truth_and_calib(tmp_path):
  path, _ = write_video(tmp_path / "drive.avi", h=H, w=W)
  gt = np.zeros((4, 4), bool)
  gt[3, 0] = True
  np.save(tmp_path / "gt.npy", gt)
  calib = write_yaml(tmp_path / "cam.yaml", D_PINHOLE)
  ds = load_dataset(f"video:{path},step=3,gt={tmp_path / 'gt.npy'},calib={calib}")
  np.testing.assert_array_equal(ds.gt, gt)
  assert ds.frames.shape == (4, H, W)


# ----------------------------------------------------------------------------- lcd detect --calib / --warp

def test_detect_flags_reach_the_folder_loader(tmp_path, capsys):
  parser = argparse.ArgumentParser()
  detect.add_arguments(parser)
  args = parser.parse_args(["--workdir", "w", "--images", "f", "--calib", "cam.yaml", "--warp", "1,2,3,4,5,6,7,8"])
  assert detect._camera_options(args) == {"calib": "cam.yaml", "warp": "1,2,3,4,5,6,7,8"}
  assert detect._camera_options(parser.parse_args(["--workdir", "w", "--images", "f"])) == {}
  pts = grid_points()
  folder = write_frames(tmp_path / "raw", [blobs(distort_pinhole(pts))])
  calib = write_yaml(tmp_path / "cam.yaml", D_PINHOLE)
  ds = load_dataset(f"folder:{folder}", calib=calib)  # what `lcd detect --images DIR --calib FILE` loads
  np.testing.assert_allclose(centroids(ds.frames[0], pts), pts, atol=0.5)
  # A bad flag fails before the model loads: no workdir is needed to see the one-line error.
  rc = main(["detect", "--workdir", str(tmp_path / "nope"), "--images", folder, "--out", str(tmp_path / "o.csv"),
             "--calib", str(tmp_path / "missing.yaml")])
  err = capsys.readouterr().err.strip()
  assert rc == 2 and "missing.yaml" in err and "not found" in err and len(err.splitlines()) == 1


# ----------------------------------------------------------------------------- one-line errors

def one_line_error(spec: str) -> str:
  with pytest.raises(LcdError) as e:
    load_dataset(spec)
  msg = str(e.value)
  assert "\n" not in msg
  return msg


def test_calibration_errors_name_the_file(tmp_path):
  folder = write_frames(tmp_path / "raw", [np.zeros((H, W), np.uint8)])
  msg = one_line_error(f"folder:{folder},calib={tmp_path / 'nope.yaml'}")
  assert "nope.yaml" in msg and "not found" in msg
  no_k = tmp_path / "no_k.yaml"
  fs = cv2.FileStorage(str(no_k), cv2.FILE_STORAGE_WRITE)
  fs.write("distortion_coefficients", D_PINHOLE)
  fs.release()
  msg = one_line_error(f"folder:{folder},calib={no_k}")
  assert "no_k.yaml" in msg and "camera_matrix" in msg
  msg = one_line_error(f"folder:{folder},calib={write_yaml(tmp_path / 'k23.yaml', D_PINHOLE, matrix=K[:2])}")
  assert "k23.yaml" in msg and "3x3" in msg
  msg = one_line_error(f"folder:{folder},calib={write_yaml(tmp_path / 'ortho.yaml', D_PINHOLE, model='ortho')}")
  assert "ortho.yaml" in msg and "unknown camera model" in msg
  msg = one_line_error(f"folder:{folder},calib={write_yaml(tmp_path / 'fish5.yaml', D_PINHOLE, model='fisheye')}")
  assert "fish5.yaml" in msg and "4 distortion coefficients" in msg
  junk = tmp_path / "junk.yaml"
  junk.write_text("::: [[[ not yaml")
  msg = one_line_error(f"folder:{folder},calib={junk}")
  assert "junk.yaml" in msg and "cannot parse" in msg
  bad_json = tmp_path / "bad.json"
  bad_json.write_text("{not json")
  assert "bad.json" in one_line_error(f"folder:{folder},calib={bad_json}")
  msg = one_line_error(f"folder:{folder},calib={write_yaml(tmp_path / 'vga.yaml', D_PINHOLE, size=(480, 640))}")
  assert "vga.yaml" in msg and "480x640" in msg and f"{H}x{W}" in msg


def test_warp_errors_show_the_form(tmp_path):
  spec = f"npz:{_npz(tmp_path, np.zeros((2, 60, 80), np.uint8))}"
  msg = one_line_error(f"{spec},warp=1:2:3:4:5:6")
  assert "expected 8 numbers, got 6" in msg and "x1:y1:x2:y2:x3:y3:x4:y4" in msg
  assert "x1:y1" in one_line_error(f"{spec},warp=a:b:c:d:e:f:g:h")
  assert "no area" in one_line_error(f"{spec},warp=0:0:10:10:20:20:30:30")
  assert "outside the 60x80" in one_line_error(f"{spec},warp=0:0:200:0:200:50:0:50")
  msg = one_line_error(f"synthetic:frames=20,calib={tmp_path / 'cam.yaml'}")
  assert "synthetic" in msg and "calib=" in msg


def test_video_errors_name_the_file(tmp_path):
  msg = one_line_error(f"video:{tmp_path / 'none.avi'}")
  assert "none.avi" in msg and "not found" in msg
  junk = tmp_path / "junk.avi"
  junk.write_bytes(b"not a video" * 100)
  msg = one_line_error(f"video:{junk}")
  assert "junk.avi" in msg and ("cannot open" in msg or "no frame" in msg) and "ffmpeg" in msg
  path, _ = write_video(tmp_path / "v.avi", n=3)
  for step in ("0", "-2", "two"):
    msg = one_line_error(f"video:{path},step={step}")
    assert "v.avi" in msg and "positive integer" in msg


def _npz(tmp_path, images) -> str:
  path = tmp_path / f"frames{len(list(tmp_path.glob('frames*.npz')))}.npz"
  np.savez(path, images=images)
  return str(path)
