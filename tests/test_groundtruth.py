"""Ground-truth files: the real BoTW-LCD matrices, FAB-MAP-style and v7.3 fixtures, every format, every error."""

import os
import pathlib

import h5py
import numpy as np
import pytest
import scipy.io
from PIL import Image

from lcd_jax.data import groundtruth
from lcd_jax.errors import LcdError

REPO = pathlib.Path(__file__).resolve().parents[1]
SHARED = pathlib.Path(os.environ.get("LCD_SHARED", REPO.parent / "shared"))
GT_DIR = SHARED / "datasets" / "groundtruth"

# From ../shared/datasets/groundtruth/README.md: (file, frames, query rows with a loop).
README_TABLE = [
    ("groundTruthCityCentre.mat", 1237, 547),
    ("groundTruthNC.mat", 2624, 1334),
    ("groundTruthKITTI00.mat", 4541, 851),
    ("groundTruthKITTI02.mat", 4661, 324),
    ("groundTruthKITTI05.mat", 2761, 479),
    ("groundTruthKITTI06.mat", 1101, 272),
    ("groundTruthLip6O.mat", 1063, 603),
    ("groundTruthMalaga6L.mat", 3474, 707),
    ("groundTruthEuRoc.mat", 2273, 752),
]


def real_gt(name):
  path = GT_DIR / name
  if not path.exists():
    pytest.skip(f"shared ground truth {path} not available (set LCD_SHARED)")
  return path


def one_line_error(excinfo, *needles):
  msg = str(excinfo.value)
  assert "\n" not in msg, msg
  for n in needles:
    assert str(n) in msg, f"{n!r} not in {msg!r}"
  return msg


def write_mat73(path, arrays, header=True):
  """A MATLAB v7.3 file as MATLAB writes it: HDF5 with a 512-byte MAT header, arrays stored transposed."""
  with h5py.File(path, "w", userblock_size=512 if header else 0) as f:
    for name, a in arrays.items():
      d = f.create_dataset(name, data=np.ascontiguousarray(np.asarray(a).T))
      d.attrs["MATLAB_class"] = np.bytes_("logical" if a.dtype == bool else "double")
  if header:
    text = b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: Mon Jan  1 00:00:00 2024 HDF5 schema 1.00 ."
    head = text.ljust(116, b" ") + b"\x00" * 8 + b"\x00\x02" + b"IM"
    with open(path, "r+b") as f:
      f.write(head.ljust(512, b"\x00"))


def lower_tri_fixture(n=12, seed=0):
  rng = np.random.default_rng(seed)
  return np.tril(rng.random((n, n)) < 0.3, -1)


# ----------------------------------------------------------------------------- real files

@pytest.mark.parametrize("name,frames,rows", README_TABLE)
def test_real_files_match_readme(name, frames, rows):
  gt = groundtruth.load_matrix(real_gt(name), n_frames=frames)
  assert gt.dtype == bool and gt.shape == (frames, frames)
  assert len(groundtruth.query_rows(gt)) == rows
  # These files are lower-triangular with an empty diagonal: nothing is lost by the metrics.
  assert not np.triu(gt).any()


def test_city_centre_size_mismatch_names_both_numbers_and_fabmap():
  path = real_gt("groundTruthCityCentre.mat")
  with pytest.raises(LcdError) as e:
    groundtruth.load_matrix(path, n_frames=2474)
  one_line_error(e, path, "1237", "2474", "fabmap:")
  with pytest.raises(LcdError) as e:
    groundtruth.load_matrix(path, n_frames=1000)
  one_line_error(e, "1237", "1000")


def test_fabmap_style_interleaved_file(tmp_path):
  """An original-FAB-MAP-like file: variable `truth`, 2474 rows, left camera = odd-numbered images (rows 0, 2, ...)."""
  cc = groundtruth.load_matrix(real_gt("groundTruthCityCentre.mat"))
  truth = np.zeros((2474, 2474), np.float64)
  truth[0::2, 0::2] = cc
  path = tmp_path / "CityCentreGroundTruth.mat"
  scipy.io.savemat(path, {"truth": truth, "n_images": np.array([[2474.0]])})
  gt = groundtruth.load_matrix(path, n_frames=2474)
  assert gt.shape == (2474, 2474)
  np.testing.assert_array_equal(gt[0::2, 0::2], cc)
  assert not gt[1::2].any()
  with pytest.raises(LcdError) as e:
    groundtruth.load_matrix(path, n_frames=1237)
  one_line_error(e, "2474", "1237", "interleaved", "fabmap:")


# ----------------------------------------------------------------------------- formats

def test_mat_v5_sparse_and_logical(tmp_path):
  import scipy.sparse
  g = lower_tri_fixture()
  scipy.io.savemat(tmp_path / "s.mat", {"G": scipy.sparse.csc_matrix(g.astype(float))})
  np.testing.assert_array_equal(groundtruth.load_matrix(tmp_path / "s.mat"), g)


@pytest.mark.parametrize("header", [True, False])
def test_mat_v73_hdf5_keeps_orientation(tmp_path, header):
  g = lower_tri_fixture(15)
  path = tmp_path / "v73.mat"
  write_mat73(path, {"groundTruthMatrixX": g.astype(np.float64), "name_len": np.array([[3.0]])}, header=header)
  if header:
    with pytest.raises(NotImplementedError):  # the branch the loader takes for real v7.3 files
      scipy.io.loadmat(path)
  out = groundtruth.load_matrix(path, n_frames=15)
  np.testing.assert_array_equal(out, g)  # not the transpose: the triangle stays below the diagonal


def test_mat_v73_sparse(tmp_path):
  import scipy.sparse
  g = lower_tri_fixture(9, seed=3)
  sp = scipy.sparse.csc_matrix(g.astype(np.float64))
  path = tmp_path / "sparse73.mat"
  with h5py.File(path, "w") as f:
    grp = f.create_group("truth")
    grp.attrs["MATLAB_class"] = np.bytes_("double")
    grp.attrs["MATLAB_sparse"] = np.uint64(9)
    grp["data"], grp["ir"], grp["jc"] = sp.data, sp.indices.astype(np.uint64), sp.indptr.astype(np.uint64)
  np.testing.assert_array_equal(groundtruth.load_matrix(path), g)


def test_npy_npz_txt_csv(tmp_path):
  g = lower_tri_fixture()
  np.save(tmp_path / "g.npy", g.astype(np.uint8) * 3)  # any nonzero is a loop
  np.savez(tmp_path / "g.npz", gt=g, frame_ids=np.arange(12))
  np.savetxt(tmp_path / "g.txt", g.astype(int), fmt="%d")
  np.savetxt(tmp_path / "g.csv", g.astype(float), fmt="%.1f", delimiter=",")
  for name in ("g.npy", "g.npz", "g.txt", "g.csv"):
    out = groundtruth.load_matrix(tmp_path / name, n_frames=12)
    assert out.dtype == bool
    np.testing.assert_array_equal(out, g, err_msg=name)


def test_image_255_is_loop_other_grey_is_ignore(tmp_path):
  raw = np.zeros((10, 10), np.uint8)
  raw[5, 1] = raw[7, 2] = 255
  raw[6, 1] = 128
  raw[8, 3] = 1
  for ext in (".png", ".bmp"):
    path = tmp_path / f"gt{ext}"
    Image.fromarray(raw).save(path)
    loop = groundtruth.load_matrix(path, n_frames=10)
    assert sorted(zip(*np.nonzero(loop))) == [(5, 1), (7, 2)]
    loop2, ignore = groundtruth.load_matrix_with_ignore(path)
    np.testing.assert_array_equal(loop2, loop)
    assert sorted(zip(*np.nonzero(ignore))) == [(6, 1), (8, 3)]
  _, ignore = groundtruth.load_matrix_with_ignore(tmp_path / "gt.png")
  assert ignore.any()
  np.save(tmp_path / "m.npy", raw)
  loop, ignore = groundtruth.load_matrix_with_ignore(tmp_path / "m.npy")
  assert loop.sum() == 4 and not ignore.any()  # matrices: any nonzero is a loop, nothing ignored


def test_lower_triangle_and_query_rows():
  g = np.ones((4, 4), bool)  # a symmetric file with a full diagonal
  lt = groundtruth.lower_triangle(g)
  assert lt.sum() == 6 and not np.triu(lt).any()
  np.testing.assert_array_equal(groundtruth.query_rows(g), [1, 2, 3])


# ----------------------------------------------------------------------------- errors

def test_error_missing_file(tmp_path):
  with pytest.raises(LcdError) as e:
    groundtruth.load_matrix(tmp_path / "nope.mat")
  one_line_error(e, "nope.mat", "not found")


def test_error_unknown_extension(tmp_path):
  p = tmp_path / "gt.xyz"
  p.write_text("0 1\n1 0\n")
  with pytest.raises(LcdError) as e:
    groundtruth.load_matrix(p)
  one_line_error(e, "gt.xyz", ".npy")


def test_error_3d_array(tmp_path):
  np.save(tmp_path / "cube.npy", np.zeros((3, 5, 5)))
  with pytest.raises(LcdError) as e:
    groundtruth.load_matrix(tmp_path / "cube.npy")
  one_line_error(e, "cube.npy", "3-D", "(3, 5, 5)")
  scipy.io.savemat(tmp_path / "cube.mat", {"G": np.zeros((3, 5, 5))})
  with pytest.raises(LcdError) as e:
    groundtruth.load_matrix(tmp_path / "cube.mat")
  one_line_error(e, "cube.mat", "3-D")


def test_error_several_candidates_and_key(tmp_path):
  g = lower_tri_fixture()
  path = tmp_path / "two.mat"
  scipy.io.savemat(path, {"A": g.astype(float), "B": np.eye(12)})
  with pytest.raises(LcdError) as e:
    groundtruth.load_matrix(path)
  one_line_error(e, "two.mat", "A (12, 12)", "B (12, 12)", "gt_key")
  np.testing.assert_array_equal(groundtruth.load_matrix(path, key="A"), g)
  with pytest.raises(LcdError) as e:
    groundtruth.load_matrix(path, key="C")
  one_line_error(e, "two.mat", "'C'")


def test_error_not_square_object_and_garbage(tmp_path):
  np.save(tmp_path / "rect.npy", np.zeros((4, 6)))
  with pytest.raises(LcdError) as e:
    groundtruth.load_matrix(tmp_path / "rect.npy")
  one_line_error(e, "rect.npy", "square")
  np.save(tmp_path / "obj.npy", np.array([[0, [1, 2]], [1, [0]]], dtype=object), allow_pickle=True)
  with pytest.raises(LcdError) as e:
    groundtruth.load_matrix(tmp_path / "obj.npy")
  one_line_error(e, "obj.npy")
  for name in ("junk.mat", "junk.npz", "junk.png"):
    (tmp_path / name).write_bytes(b"definitely not a matrix file" * 4)
    with pytest.raises(LcdError) as e:
      groundtruth.load_matrix(tmp_path / name)
    one_line_error(e, name)
  (tmp_path / "words.txt").write_text("a b\nc d\n")
  with pytest.raises(LcdError) as e:
    groundtruth.load_matrix(tmp_path / "words.txt")
  one_line_error(e, "words.txt")
