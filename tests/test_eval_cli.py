"""`evaluate(dataset, methods)` and `lcd eval`: schema, files, errors, the --workdir branch."""

import json
import os

import cv2
import numpy as np
import pytest

from lcd_jax.cli import main
from lcd_jax.data.specs import load_dataset
from lcd_jax.eval import runner
from lcd_jax.eval import protocol as P

SCHEMA_TOP = ["dataset", "protocol", "n_frames", "rows"]
SCHEMA_ROW = ["method", "r_at_1", "r_at_100p", "ap", "n_queries", "ms_per_query"]


@pytest.fixture
def loop_spec(tmp_path):
  """A 2-lap in-sequence npz (24 textured places, then the same places again) with its GT."""
  rng = np.random.default_rng(0)
  base = rng.random((24, 8, 16)).astype(np.float32)
  places = np.stack([(np.clip(cv2.resize(b, (64, 32), interpolation=cv2.INTER_CUBIC), 0, 1) * 255)
                     .astype(np.uint8) for b in base])
  noisy = np.clip(places + rng.normal(0, 5, places.shape), 0, 255).astype(np.uint8)
  frames = np.concatenate([places, noisy])
  n = len(frames)
  gt = np.zeros((n, n), bool)
  gt[np.arange(24, 48), np.arange(24)] = True
  path = tmp_path / "loop.npz"
  np.savez(path, images=frames, gt=gt)
  return f"npz:{path},gt=gt,exclude=5"


def test_evaluate_injected_similarity_fn(loop_spec):
  ds = load_dataset(loop_spec)
  truth = np.where(ds.gt, 1.0, 0.0).astype(np.float32)  # an oracle: perfect similarity

  def oracle(dataset):
    return truth

  def reversed_oracle(dataset):
    return -truth

  report = runner.evaluate(ds, {"oracle": oracle, "anti": reversed_oracle}, verbose=False)
  s = report.summary
  assert list(s) == SCHEMA_TOP and [list(r) for r in s["rows"]] == [SCHEMA_ROW] * 2
  assert s["protocol"] == "in-sequence" and s["n_frames"] == 48 and s["dataset"] == loop_spec
  oracle_row, anti_row = s["rows"]
  assert oracle_row["r_at_1"] == 1.0 and oracle_row["r_at_100p"] == 1.0 and oracle_row["ap"] == 1.0
  assert oracle_row["n_queries"] == 24
  assert oracle_row["ms_per_query"] is None  # a plain callable is not timed
  assert anti_row["r_at_1"] < 0.2
  # the same numbers as the metric function itself
  assert report.metrics["oracle"]["r_at_1"] == P.evaluate_similarity(truth, ds)["r_at_1"]


def test_evaluate_times_methods_with_a_timer(loop_spec):
  ds = load_dataset(loop_spec)
  calls = []

  def timer(dataset):
    def step(i):
      calls.append(i)
    return step

  m = runner.Method("timed", lambda d: np.zeros(d.gt.shape, np.float32), timer)
  report = runner.evaluate(ds, {"timed": m}, timing_queries=10, verbose=False)
  assert isinstance(report.summary["rows"][0]["ms_per_query"], float)
  assert len(calls) == 10 + 2  # ten timed queries after two warm-up calls
  report = runner.evaluate(ds, {"timed": m}, timing=False, verbose=False)
  assert report.summary["rows"][0]["ms_per_query"] is None


def test_baselines_on_a_loop(loop_spec):
  ds = load_dataset(loop_spec)
  methods = {n: runner.baseline_method(n) for n in ("raw", "hog", "patchnorm", "seqslam")}
  report = runner.evaluate(ds, methods, timing_queries=5, verbose=False)
  for row in report.summary["rows"]:
    # identical places with light noise; SeqSLAM's 10-frame trajectories cannot reach the
    # first ~7 frames of the database (leaving it costs inf, as OpenSeqSLAM), so 17 of 24 at most
    assert row["r_at_1"] >= (0.6 if row["method"] == "seqslam" else 0.9), row
    assert row["ms_per_query"] > 0


def test_cli_writes_json_and_pictures(loop_spec, tmp_path, capsys):
  out = tmp_path / "res" / "loop.json"
  rc = main(["eval", "--dataset", loop_spec, "--baselines", "raw,hog", "--json", str(out),
             "--timing-queries", "5", "--tolerance", "0"])
  assert rc == 0
  printed = capsys.readouterr().out
  assert "raw" in printed and "hog" in printed and "R@100P" in printed
  data = json.loads(out.read_text())
  assert list(data) == SCHEMA_TOP
  assert [r["method"] for r in data["rows"]] == ["raw", "hog"]
  assert all(list(r) == SCHEMA_ROW for r in data["rows"])
  for name in ("loop_pr.png", "loop_similarity.png"):
    im = cv2.imread(str(tmp_path / "res" / name))
    assert im is not None and im.shape[0] > 100 and im.shape[1] > 100
  assert not [f for f in os.listdir(tmp_path / "res") if f.endswith(".tmp")]


def test_cli_default_baselines(loop_spec, tmp_path, capsys):
  out = tmp_path / "d.json"
  assert main(["eval", "--dataset", loop_spec, "--json", str(out), "--timing-queries", "3"]) == 0
  assert [r["method"] for r in json.loads(out.read_text())["rows"]] == ["raw", "patchnorm", "hog", "seqslam"]


class FakeModel:
  """Stands in for lcd_jax.api.Model: describe = zero-mean normalised pixels, similarity = dot."""

  def __init__(self):
    self.batch_sizes = []

  def describe(self, images, batch_size=256):
    self.batch_sizes.append((len(images), batch_size))
    x = np.asarray(images, np.float32).reshape(len(images), -1)
    x = x - x.mean(1, keepdims=True)
    return x / np.linalg.norm(x, axis=1, keepdims=True)

  def similarity(self, za, zb):
    return za @ zb.T


def test_cli_workdir_loads_the_model(loop_spec, tmp_path, monkeypatch, capsys):
  from lcd_jax import api
  fake = FakeModel()
  seen = []
  monkeypatch.setattr(api, "load", lambda workdir: seen.append(workdir) or fake)
  out = tmp_path / "m.json"
  rc = main(["eval", "--dataset", loop_spec, "--workdir", str(tmp_path / "wd"), "--json", str(out),
             "--timing-queries", "4"])
  assert rc == 0 and seen == [str(tmp_path / "wd")]
  rows = json.loads(out.read_text())["rows"]
  assert [r["method"] for r in rows] == ["model"]  # --workdir alone: no baselines
  assert rows[0]["r_at_1"] >= 0.9 and rows[0]["ms_per_query"] > 0
  assert (1, 1) in fake.batch_sizes  # per-query timing encodes one image at a time
  rc = main(["eval", "--dataset", loop_spec, "--workdir", str(tmp_path / "wd"), "--baselines", "raw",
             "--timing-queries", "2"])
  assert rc == 0 and "model" in capsys.readouterr().out


def test_cli_errors_are_one_line(tmp_path, loop_spec, capsys):
  assert main(["eval", "--dataset", f"npz:{tmp_path}/missing.npz"]) == 2
  err = capsys.readouterr().err.strip()
  assert "file not found" in err and len(err.splitlines()) == 1
  assert main(["eval", "--dataset", loop_spec, "--baselines", "raw,sift"]) == 2
  assert "unknown baseline" in capsys.readouterr().err
  no_gt = loop_spec.replace(",gt=gt", "").replace("npz:", "npz:") + ",key=images"
  assert main(["eval", "--dataset", no_gt, "--baselines", "raw"]) == 2
  assert "no ground truth" in capsys.readouterr().err
  assert main(["eval", "--dataset", loop_spec, "--baselines", "none"]) == 2
  assert "nothing to evaluate" in capsys.readouterr().err
  assert main(["eval", "--dataset", loop_spec, "--workdir", str(tmp_path / "nope")]) == 2
  assert "config.json" in capsys.readouterr().err
