"""Real-dataset loaders on tiny fixture folders (FAB-MAP, KITTI, VPR-Bench, folder), the frame cache, the errors."""

import os
import pathlib

import cv2
import numpy as np
import pytest
import scipy.io

from lcd_jax.data import cache, groundtruth, real
from lcd_jax.data.dataset import CROSS_TRAVERSAL, IN_SEQUENCE
from lcd_jax.data.specs import load_dataset
from lcd_jax.errors import LcdError

REPO = pathlib.Path(__file__).resolve().parents[1]
SHARED = pathlib.Path(os.environ.get("LCD_SHARED", REPO.parent / "shared"))
CITY_CENTRE_GT = SHARED / "datasets" / "groundtruth" / "groundTruthCityCentre.mat"


@pytest.fixture(autouse=True)
def private_cache(tmp_path, monkeypatch):
  """Every test gets its own frame cache, never the user's ~/.cache."""
  monkeypatch.setenv("LCD_CACHE", str(tmp_path / "cache"))
  return tmp_path / "cache"


def city_centre_gt():
  if not CITY_CENTRE_GT.exists():
    pytest.skip(f"shared ground truth {CITY_CENTRE_GT} not available (set LCD_SHARED)")
  return CITY_CENTRE_GT


def coded_image(n, hw=(8, 8)):
  """A tiny image whose first two pixels spell the number n, so tests can tell which file a frame came from."""
  im = np.full(hw, 77, np.uint8)
  im[0, 0], im[0, 1] = n % 256, n // 256
  return im


def decode_number(frames):
  return frames[:, 0, 0].astype(int) + 256 * frames[:, 0, 1].astype(int)


def write_images(directory, numbers, fmt="{:04d}.png", hw=(8, 8)):
  directory.mkdir(parents=True, exist_ok=True)
  for n in numbers:
    assert cv2.imwrite(str(directory / fmt.format(n)), coded_image(n, hw))
  return directory


@pytest.fixture(scope="module")
def fabmap_dir(tmp_path_factory):
  """City Centre as Oxford ships it, in 8x8 pixels: 2474 images, left/right interleaved."""
  return write_images(tmp_path_factory.mktemp("citycentre") / "Images", range(1, 2475))


def assert_one_line(excinfo, *needles):
  msg = str(excinfo.value)
  assert "\n" not in msg, msg
  for n in needles:
    assert str(n) in msg, f"{n!r} not in {msg!r}"


# ----------------------------------------------------------------------------- FAB-MAP

def test_fabmap_left_camera_with_real_city_centre_gt(fabmap_dir):
  gt_file = city_centre_gt()
  ds = load_dataset(f"fabmap:{fabmap_dir},gt={gt_file}")
  assert ds.protocol == IN_SEQUENCE and ds.frames.shape == (1237, 8, 8) and ds.frames.dtype == np.uint8
  np.testing.assert_array_equal(decode_number(ds.frames), np.arange(1, 2475, 2))  # left = odd-numbered
  np.testing.assert_array_equal(ds.gt, groundtruth.load_matrix(gt_file))
  assert len(groundtruth.query_rows(ds.gt)) == 547
  assert ds.exclude == real.FABMAP_EXCLUDE and ds.tolerance == 2
  assert ds.extras["paths"][0].endswith("0001.png") and ds.extras["paths"][-1].endswith("2473.png")
  # DIR may also be the folder above Images/, and the common options still apply.
  ds2 = load_dataset(f"fabmap:{fabmap_dir.parent},gt={gt_file},size=4x6,exclude=25")
  assert ds2.frames.shape == (1237, 4, 6) and ds2.exclude == 25


def test_fabmap_original_interleaved_gt_per_camera(fabmap_dir, tmp_path):
  cc = groundtruth.load_matrix(city_centre_gt())
  truth = np.zeros((2474, 2474), np.uint8)  # uint8 keeps the file small (6 MB)
  truth[0::2, 0::2] = cc
  truth[1::2, 1::2] = np.tril(np.ones((1237, 1237), np.uint8), -300)  # something else for the right camera
  gt_file = tmp_path / "CityCentreGroundTruth.mat"
  scipy.io.savemat(gt_file, {"truth": truth})
  left = load_dataset(f"fabmap:{fabmap_dir},gt={gt_file}")
  np.testing.assert_array_equal(left.gt, cc)
  right = load_dataset(f"fabmap:{fabmap_dir},gt={gt_file},camera=right")
  np.testing.assert_array_equal(decode_number(right.frames), np.arange(2, 2475, 2))
  np.testing.assert_array_equal(right.gt, truth[1::2, 1::2] != 0)
  both = load_dataset(f"fabmap:{fabmap_dir},gt={gt_file},camera=both")
  assert both.frames.shape[0] == 2474 and both.gt.shape == (2474, 2474)
  assert both.exclude == 2 * real.FABMAP_EXCLUDE
  # The left-camera matrix cannot serve the right camera.
  with pytest.raises(LcdError) as e:
    load_dataset(f"fabmap:{fabmap_dir},gt={city_centre_gt()},camera=right")
  assert_one_line(e, "groundTruthCityCentre.mat", "camera=left")


def test_fabmap_finds_gt_next_to_images(tmp_path):
  root = tmp_path / "NewCollege"
  write_images(root / "Images", range(1, 21))
  ds = load_dataset(f"fabmap:{root}")
  assert ds.gt is None and ds.frames.shape[0] == 10
  g = np.tril(np.ones((20, 20)), -4)
  scipy.io.savemat(root / "NewCollegeGroundTruth.mat", {"truth": g})
  ds = load_dataset(f"fabmap:{root}")
  np.testing.assert_array_equal(ds.gt, g[0::2, 0::2] != 0)
  assert load_dataset(f"fabmap:{root},gt=none").gt is None
  scipy.io.savemat(root / "OtherGroundTruth.mat", {"truth": g})
  with pytest.raises(LcdError) as e:
    load_dataset(f"fabmap:{root}")
  assert_one_line(e, "several ground-truth files", "gt=FILE")


def test_fabmap_gt_of_another_sequence(tmp_path):
  root = write_images(tmp_path / "seq", range(1, 41))
  np.save(tmp_path / "g.npy", np.zeros((30, 30), bool))
  with pytest.raises(LcdError) as e:
    load_dataset(f"fabmap:{root},gt={tmp_path / 'g.npy'}")
  assert_one_line(e, "g.npy", "30x30", "40 images", "20 left")
  with pytest.raises(LcdError) as e:
    load_dataset(f"fabmap:{root},camera=front")
  assert_one_line(e, "camera=left, right or both")


# ----------------------------------------------------------------------------- KITTI

def kitti_positions(n=60):
  """Out along x for 30 frames, then back along the same street 2 m to the side."""
  x = np.concatenate([np.arange(30.0), np.arange(29.0, 29.0 - (n - 30), -1)])
  z = np.where(np.arange(n) < 30, 0.0, 2.0)
  return np.stack([x, np.zeros(n), z], 1)


def write_kitti(root, n=60, seq="05"):
  write_images(root / "sequences" / seq / "image_0", range(n), fmt="{:06d}.png")
  pos = kitti_positions(n)
  poses = np.zeros((n, 3, 4))
  poses[:, :, :3] = np.eye(3)
  poses[:, :, 3] = pos
  (root / "poses").mkdir(parents=True, exist_ok=True)
  np.savetxt(root / "poses" / f"{seq}.txt", poses.reshape(n, 12), fmt="%.6e")
  return pos


def test_kitti_gt_from_poses(tmp_path):
  pos = write_kitti(tmp_path / "kitti")
  ds = load_dataset(f"kitti:{tmp_path / 'kitti'},seq=05,radius=3,exclude=10")
  assert ds.frames.shape == (60, 8, 8) and ds.exclude == 10
  np.testing.assert_array_equal(decode_number(ds.frames), np.arange(60))
  d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
  i, j = np.mgrid[:60, :60]
  np.testing.assert_array_equal(ds.gt, (d <= 3) & (j <= i - 10))
  assert ds.gt[45, 14] and not ds.gt[45, 20] and not ds.gt[20, 15]  # revisit yes; far, or too recent, no
  np.testing.assert_allclose(ds.extras["position"], pos, atol=1e-5)
  # Planar poses for lcd slam: the ground is KITTI's x-z plane, forward = z, right = x.
  np.testing.assert_allclose(ds.extras["poses"], np.c_[pos[:, 2], pos[:, 0], np.zeros(60)], atol=1e-5)
  # DIR pointing at the sequence folder itself finds ../../poses/05.txt; seq=5 means 05.
  ds2 = load_dataset(f"kitti:{tmp_path / 'kitti' / 'sequences' / '05'},radius=3,exclude=10")
  np.testing.assert_array_equal(ds2.gt, ds.gt)
  ds3 = load_dataset(f"kitti:{tmp_path / 'kitti'},seq=5")
  assert ds3.exclude == real.KITTI_EXCLUDE and ds3.extras["radius"] == real.KITTI_RADIUS_M


def test_kitti_gt_matrix_file_and_errors(tmp_path):
  write_kitti(tmp_path / "kitti")
  g = np.tril(np.ones((60, 60), bool), -20)
  np.save(tmp_path / "g.npy", g)
  ds = load_dataset(f"kitti:{tmp_path / 'kitti'},seq=05,gt={tmp_path / 'g.npy'}")
  np.testing.assert_array_equal(ds.gt, g)
  np.save(tmp_path / "g_wrong.npy", g[:50, :50])
  with pytest.raises(LcdError) as e:
    load_dataset(f"kitti:{tmp_path / 'kitti'},seq=05,gt={tmp_path / 'g_wrong.npy'}")
  assert_one_line(e, "g_wrong.npy", "50x50", "60 frames")
  with pytest.raises(LcdError) as e:
    load_dataset(f"kitti:{tmp_path / 'kitti'},seq=07")
  assert_one_line(e, "sequences/07")
  with pytest.raises(LcdError) as e:
    load_dataset(f"kitti:{tmp_path / 'kitti'}")
  assert_one_line(e, "seq=")
  short = tmp_path / "short.txt"
  np.savetxt(short, np.zeros((59, 12)))
  with pytest.raises(LcdError) as e:
    load_dataset(f"kitti:{tmp_path / 'kitti'},seq=05,poses={short}")
  assert_one_line(e, "short.txt", "59 poses", "60 images")


def test_distance_groundtruth_chunks_agree_with_brute_force():
  rng = np.random.default_rng(0)
  p = rng.uniform(0, 20, (1100, 3))  # more rows than one chunk
  d = np.linalg.norm(p[:, None] - p[None], axis=-1)
  i, j = np.mgrid[:1100, :1100]
  np.testing.assert_array_equal(real.distance_groundtruth(p, 2.0, 7), (d <= 2.0) & (j <= i - 7))


# ----------------------------------------------------------------------------- VPR-Bench

def test_vprbench(tmp_path):
  root = tmp_path / "vpr"
  write_images(root / "ref", range(7), fmt="r{}.png")
  write_images(root / "query", range(100, 105), fmt="q{}.png", hw=(10, 12))  # another camera size
  rows = np.empty((5, 2), dtype=object)
  for q, refs in enumerate([[0, 1], [3], [], [6, 5], np.array([2])]):
    rows[q, 0], rows[q, 1] = q, refs
  np.save(root / "ground_truth_new.npy", rows, allow_pickle=True)
  ds = load_dataset(f"vprbench:{root}")
  assert ds.protocol == CROSS_TRAVERSAL and ds.tolerance == 0 and ds.exclude == 0
  assert not ds.ordered and load_dataset(f"vprbench:{root},ordered=1").ordered   # place pairs, not a drive
  assert ds.frames.shape == (7, 8, 8) and ds.queries.shape == (5, 8, 8)  # queries resized to the refs
  np.testing.assert_array_equal(decode_number(ds.frames), np.arange(7))
  expect = np.zeros((5, 7), bool)
  expect[0, [0, 1]] = expect[1, 3] = expect[3, [5, 6]] = expect[4, 2] = True
  np.testing.assert_array_equal(ds.gt, expect)
  assert load_dataset(f"vprbench:{root},size=6x6").queries.shape == (5, 6, 6)
  rows[1, 1] = [9]
  np.save(root / "bad.npy", rows, allow_pickle=True)
  with pytest.raises(LcdError) as e:
    load_dataset(f"vprbench:{root},gt={root / 'bad.npy'}")
  assert_one_line(e, "bad.npy", "reference 9", "7 reference images")
  with pytest.raises(LcdError) as e:
    load_dataset(f"vprbench:{root},ordered=yes")
  assert_one_line(e, "ordered=yes", "use 0 or 1")
  os.remove(root / "ground_truth_new.npy")
  with pytest.raises(LcdError) as e:
    load_dataset(f"vprbench:{root}")
  assert_one_line(e, "ground_truth_new.npy", "not found")


# ----------------------------------------------------------------------------- folder spec and errors

def test_folder_with_npy_and_png_gt(tmp_path):
  d = write_images(tmp_path / "imgs", [1, 2, 10, 11, 20])  # natural order: 1, 2, 10, 11, 20
  np.testing.assert_array_equal(decode_number(load_dataset(f"folder:{d}").frames), [1, 2, 10, 11, 20])
  g = np.zeros((5, 5), np.uint8)
  g[3, 0] = g[4, 1] = 255
  g[4, 2] = 100  # "ignore" in an image GT: not a loop
  np.save(tmp_path / "gt.npy", g == 255)
  cv2.imwrite(str(tmp_path / "gt.png"), g)
  a = load_dataset(f"folder:{d},gt={tmp_path / 'gt.npy'}")
  b = load_dataset(f"folder:{d},gt={tmp_path / 'gt.png'}")
  np.testing.assert_array_equal(a.gt, g == 255)
  np.testing.assert_array_equal(b.gt, a.gt)
  scipy.io.savemat(tmp_path / "two.mat", {"loops": (g == 255).astype(float), "odometry": np.ones((5, 3))})
  c = load_dataset(f"folder:{d},gt={tmp_path / 'two.mat'},gt_key=loops")
  np.testing.assert_array_equal(c.gt, a.gt)


def test_error_cases_name_the_file(tmp_path):
  d = write_images(tmp_path / "imgs", range(1, 7))
  with pytest.raises(LcdError) as e:  # missing GT
    load_dataset(f"folder:{d},gt={tmp_path / 'missing.mat'}")
  assert_one_line(e, "missing.mat", "not found")
  np.save(tmp_path / "g9.npy", np.zeros((9, 9)))
  with pytest.raises(LcdError) as e:  # GT size differing from the frame count
    load_dataset(f"folder:{d},gt={tmp_path / 'g9.npy'}")
  assert_one_line(e, "g9.npy", "9x9", "6 frames")
  np.save(tmp_path / "cube.npy", np.zeros((6, 6, 2)))
  with pytest.raises(LcdError) as e:  # a 3-D array where a matrix belongs
    load_dataset(f"folder:{d},gt={tmp_path / 'cube.npy'}")
  assert_one_line(e, "cube.npy", "3-D")
  (d / "0004.png").write_bytes(b"\x89PNG\r\n\x1a\n this is not really a png")
  with pytest.raises(LcdError) as e:  # unreadable image
    load_dataset(f"folder:{d}")
  assert_one_line(e, "0004.png", "unreadable")
  with pytest.raises(LcdError) as e:
    load_dataset(f"fabmap:{tmp_path / 'nowhere'}")
  assert_one_line(e, "nowhere")


# ----------------------------------------------------------------------------- frame cache

def test_cache_hit_invalidation_and_corruption(tmp_path, private_cache, monkeypatch):
  d = write_images(tmp_path / "imgs", range(1, 6))
  paths = sorted(str(p) for p in d.iterdir())
  first = cache.read_images_cached(paths, size=None)
  files = list(private_cache.glob("frames-*.npz"))
  assert len(files) == 1
  calls = []
  real_decode = cache.decode_images
  monkeypatch.setattr(cache, "decode_images", lambda *a, **k: calls.append(1) or real_decode(*a, **k))
  np.testing.assert_array_equal(cache.read_images_cached(paths, size=None), first)
  assert calls == []  # served from the cache
  resized = cache.read_images_cached(paths, size=(4, 4))
  assert resized.shape == (5, 4, 4) and len(calls) == 1  # the target size is part of the key
  files[0].write_bytes(b"garbage, e.g. a disk that filled up")
  np.testing.assert_array_equal(cache.read_images_cached(paths, size=None), first)  # ignored and rebuilt
  assert len(calls) == 2
  np.load(files[0])["frames"]  # the rebuilt file is valid again
  cv2.imwrite(paths[2], coded_image(999))
  st = os.stat(paths[2])
  os.utime(paths[2], ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
  assert decode_number(cache.read_images_cached(paths, size=None))[2] == 999  # an edited image invalidates
  monkeypatch.setenv("LCD_CACHE", "off")
  n_files = len(list(private_cache.glob("*")))
  cache.read_images_cached(paths, size=(3, 3))
  assert len(list(private_cache.glob("*"))) == n_files
  monkeypatch.setenv("LCD_CACHE", str(private_cache))
  assert cache.clear_cache() == n_files and not list(private_cache.glob("frames-*"))


def test_mixed_image_sizes_need_size(tmp_path):
  d = write_images(tmp_path / "imgs", range(1, 4))
  cv2.imwrite(str(d / "0004.png"), np.zeros((5, 9), np.uint8))
  with pytest.raises(LcdError) as e:
    load_dataset(f"folder:{d}")
  assert_one_line(e, "0004.png", "5x9", "size=HxW")
  assert load_dataset(f"folder:{d},size=8x8").frames.shape == (4, 8, 8)
