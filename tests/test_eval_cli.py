"""`evaluate(dataset, methods)` and `lcd eval`: schema, files, errors, the --workdir branch."""

import dataclasses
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


def test_cli_workdir_on_a_real_trained_model_recomputes(loop_spec, tmp_path):
  """`lcd eval --workdir` on a real `lcd train` workdir: the written row equals the metrics
  recomputed here from the loaded model's similarity matrix and the ground truth."""
  import lcd_jax
  from lcd_jax.train.loop import train_and_evaluate
  from tests.conftest import tiny_ae_config
  wd = str(tmp_path / "ae")
  train_and_evaluate(tiny_ae_config(loop_spec), wd, progress=False)
  out = tmp_path / "m.json"
  assert main(["eval", "--dataset", loop_spec, "--workdir", wd, "--json", str(out), "--timing-queries", "2"]) == 0
  row = json.loads(out.read_text())["rows"][0]
  ds = load_dataset(loop_spec)
  model = lcd_jax.load(wd)
  z = model.describe(ds.frames)
  m = P.evaluate_similarity(np.asarray(model.similarity(z, z)), ds)
  for key in ("r_at_1", "r_at_100p", "ap"):
    assert row[key] == pytest.approx(m[key], abs=1e-6), key
  assert row["n_queries"] == m["n_queries"] == 24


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
  assert main(["eval", "--dataset", "synthetic:frames=30,seed=0,size=32x64", "--baselines", "raw"]) == 2
  err = capsys.readouterr().err.strip()
  assert "30 frames are not more than the exclusion window (50)" in err and len(err.splitlines()) == 1


# --------------------------------------------------------------------------- stages: --seq L, --verify K

WORLD = "synthetic:frames=240,seed=0,blocks=2,loops=1,speed=0.5,size=32x64,exclude=20"


@pytest.fixture(scope="module")
def world():
  return load_dataset(WORLD)


def test_sequence_stage_row_equals_the_recomputed_metrics(world):
  """Stages(seq=5) adds "hog+seq5", scored exactly as evaluate_similarity of the size-corrected
  sequence_similarity(S_hog) with the dataset's window, or the overriding --exclude when given."""
  from lcd_jax.eval import baselines, sequence
  S = baselines.make_baseline("hog").similarity(world)
  for exclude in (None, 30):
    report = runner.evaluate(world, {"hog": runner.baseline_method("hog")}, exclude=exclude,
                             stages=runner.Stages(seq=5), timing=False, verbose=False)
    rows = report.summary["rows"]
    assert [r["method"] for r in rows] == ["hog", "hog+seq5"]
    assert all(list(r) == SCHEMA_ROW for r in rows) and rows[1]["ms_per_query"] is None
    Z = sequence.size_corrected_rows(sequence.sequence_similarity(S, in_sequence=True, exclude=exclude or world.exclude,
                                                                  params=sequence.SequenceParams(length=5)))
    want = P.evaluate_similarity(Z, world, exclude=exclude)
    got = report.metrics["hog+seq5"]
    np.testing.assert_array_equal(got["candidates"], want["candidates"])
    for key in ("r_at_1", "r_at_100p", "ap", "n_queries"):
      assert got[key] == want[key], key
      assert rows[1][key] == round(want[key], 6), key
    assert got["exclude"] == (exclude or world.exclude)
    assert report.metrics["hog"]["r_at_1"] == P.evaluate_similarity(S, world, exclude=exclude)["r_at_1"]
  assert "hog+seq5" in report.similarity_preview


def test_verify_stage_on_small_frames_is_skipped_with_the_reason(world):
  """Frames 32 pixels high: "hog+seq5+geo3" records verify_skipped (naming the height) and falls back
  to the sequence-matched scores."""
  stages = runner.Stages(seq=5, verify=3)
  assert stages.suffix() == "+seq5+geo3" and runner.Stages(verify=2).suffix() == "+geo2"
  assert not runner.Stages().active and runner.Stages(verify=1).active
  report = runner.evaluate(world, {"hog": runner.baseline_method("hog")}, stages=stages,
                           timing=False, verbose=False)
  plain, staged = report.summary["rows"]
  assert staged["method"] == "hog+seq5+geo3"
  assert "32 pixels high" in staged["verify_skipped"] and "verify_skipped" not in plain
  seq_only = runner.evaluate(world, {"hog": runner.baseline_method("hog")}, stages=runner.Stages(seq=5),
                             timing=False, verbose=False).summary["rows"][1]
  assert {k: staged[k] for k in SCHEMA_ROW[1:]} == {k: seq_only[k] for k in SCHEMA_ROW[1:]}


def test_sequence_stage_is_skipped_on_unordered_data_with_the_reason(world):
  """ordered=0 (a set of place pairs): Stages(seq=5) adds no "+seq5" row, the summary says why, and
  a verification stage runs on the single-frame scores ("+geo3", no "+seq5")."""
  from lcd_jax.eval import sequence
  unordered = dataclasses.replace(world, ordered=False)
  hog = {"hog": runner.baseline_method("hog")}
  report = runner.evaluate(unordered, hog, stages=runner.Stages(seq=5), timing=False, verbose=False)
  assert [r["method"] for r in report.summary["rows"]] == ["hog"]
  assert report.summary["sequence_skipped"] == sequence.UNORDERED
  rows = runner.evaluate(unordered, hog, stages=runner.Stages(seq=5, verify=3), timing=False,
                         verbose=False).summary["rows"]
  assert [r["method"] for r in rows] == ["hog", "hog+geo3"]
  assert "sequence_skipped" not in runner.evaluate(world, hog, stages=runner.Stages(seq=5), timing=False,
                                                   verbose=False).summary


@pytest.fixture
def big_loop(tmp_path):
  """Two laps of 12 textured 96x192 places, the second lap shifted 6 pixels (ORB can verify these)."""
  rng = np.random.default_rng(5)
  places = np.stack([cv2.GaussianBlur((np.clip(cv2.resize(rng.random((24, 48)).astype(np.float32), (192, 96)),
                                               0, 1) * 255).astype(np.uint8), (3, 3), 0) for _ in range(12)])
  frames = np.concatenate([places, np.roll(places, 6, axis=2)])
  gt = np.zeros((24, 24), bool)
  gt[np.arange(12, 24), np.arange(12)] = True
  path = tmp_path / "big.npz"
  np.savez(path, images=frames, gt=gt)
  return load_dataset(f"npz:{path},gt=gt,exclude=5")


def test_verify_stage_reranks_to_the_revisited_place(big_loop):
  """A similarity that ranks an unrelated place first and the true one second scores R@1 = 0;
  re-ranking its top 2 by ORB inliers recovers every revisit (R@1 = 1)."""
  def decoy(ds):
    S = np.zeros(ds.gt.shape, np.float32)
    p = np.arange(12)
    S[12 + p, p] = 0.95
    S[12 + p, (p + 6) % 12] = 1.0          # allowed (j <= i - 5) and 6 frames from the truth
    return S

  report = runner.evaluate(big_loop, {"decoy": decoy}, stages=runner.Stages(verify=2), timing=False,
                           verbose=False)
  plain, staged = report.summary["rows"]
  assert staged["method"] == "decoy+geo2" and "verify_skipped" not in staged
  assert plain["r_at_1"] == 0.0 and plain["n_queries"] == 12
  assert staged["r_at_1"] == 1.0 and staged["n_queries"] == 12
  np.testing.assert_array_equal(report.metrics["decoy+geo2"]["candidates"][12:], np.arange(12))


def test_cli_seq_and_verify_rows(loop_spec, tmp_path, capsys):
  """`lcd eval --seq 5` writes the plain and the "+seq5" rows; adding --verify on 32-pixel frames
  records why verification was skipped in the JSON."""
  out = tmp_path / "s.json"
  assert main(["eval", "--dataset", loop_spec, "--baselines", "hog", "--seq", "5", "--json", str(out),
               "--timing-queries", "3"]) == 0
  rows = json.loads(out.read_text())["rows"]
  assert [r["method"] for r in rows] == ["hog", "hog+seq5"]
  assert all(list(r) == SCHEMA_ROW for r in rows)
  assert rows[0]["ms_per_query"] > 0 and rows[1]["ms_per_query"] is None
  assert rows[1]["r_at_1"] >= 0.8 and rows[1]["n_queries"] == 24
  assert "hog+seq5" in capsys.readouterr().out
  assert main(["eval", "--dataset", loop_spec, "--baselines", "raw", "--seq", "3", "--verify", "2",
               "--json", str(out), "--timing-queries", "3"]) == 0
  rows = json.loads(out.read_text())["rows"]
  assert [r["method"] for r in rows] == ["raw", "raw+seq3+geo2"]
  assert "32 pixels high" in rows[1]["verify_skipped"]
  assert "32 pixels high" in capsys.readouterr().err


def test_cli_bad_stage_flags_are_one_line_errors(loop_spec, capsys):
  """--seq 0 and --verify -1 exit 2 with one line naming the flag."""
  assert main(["eval", "--dataset", loop_spec, "--baselines", "raw", "--seq", "0"]) == 2
  err = capsys.readouterr().err.strip()
  assert "--seq 0" in err and "must be >= 1" in err and len(err.splitlines()) == 1
  assert main(["eval", "--dataset", loop_spec, "--baselines", "raw", "--verify", "-1"]) == 2
  err = capsys.readouterr().err.strip()
  assert "--verify -1" in err and len(err.splitlines()) == 1


class _PixelModel:
  """describe = the L2-normalised pixels (no centring of its own), similarity = dot; `head` as given."""

  def __init__(self, head="embedding", distance="euclidean"):
    import types
    self.module = types.SimpleNamespace(head=head, distance=distance)

  def describe(self, images, batch_size=256):
    x = np.asarray(images, np.float32).reshape(len(images), -1)
    return x / np.linalg.norm(x, axis=1, keepdims=True)

  def similarity(self, za, zb):
    return za @ zb.T


def test_traversal_means_shrink_a_few_frames_towards_the_pooled_mean():
  """Large traversals are centred on their own means; a traversal of a few frames on a mean pulled
  towards both traversals' pooled one, so that two queries do not become each other's opposites."""
  from lcd_jax.eval import baselines
  rng = np.random.default_rng(0)
  db, q = rng.normal(0, 1, (5000, 6)), rng.normal(3, 1, (4000, 6))
  mu_db, mu_q = baselines.traversal_means(db, q)
  np.testing.assert_allclose(mu_db, db.mean(0), atol=0.01)
  np.testing.assert_allclose(mu_q, q.mean(0), atol=0.01)
  two = q[:2]
  mu_db, mu_q = baselines.traversal_means(db, two, prior=10)
  pooled = (5000 * db.mean(0) + two.sum(0)) / 5002
  np.testing.assert_allclose(mu_q, (two.sum(0) + 10 * pooled) / 12, rtol=1e-5)
  c = baselines.l2_normalize((two - mu_q).astype(np.float32))
  assert float(c[0] @ c[1]) > -0.99   # on their own mean the two would be exact opposites
  own = baselines.l2_normalize((two - two.mean(0)).astype(np.float32))
  np.testing.assert_allclose(float(own[0] @ own[1]), -1.0, atol=1e-5)
  mu_db, mu_q = baselines.traversal_means(db, q[:1])   # one query is centred too, on a mean near the database's
  assert np.linalg.norm(mu_q - db.mean(0)) < np.linalg.norm(q[0] - db.mean(0))


def test_a_few_queries_are_centred_and_one_frame_against_one_is_not():
  """Two queries against a database: centred on the shrunk means (on their own mean the two would
  be each other's opposites), every score finite and the same through `against` and `similarity`.
  One frame against one: fewer frames than the prior, so compared as described (centring both on
  their pooled mean would make every score -1)."""
  from lcd_jax.data.dataset import CROSS_TRAVERSAL, Dataset
  from lcd_jax.errors import LcdError
  from lcd_jax.eval import baselines
  rng = np.random.default_rng(1)
  places = 100 + rng.normal(0, 4, (30, 8, 12))
  condition = rng.uniform(0, 120, (8, 12))
  queries = np.clip(places[[3, 17]] + condition + rng.normal(0, 2, (2, 8, 12)), 0, 255).astype(np.uint8)
  gt = np.zeros((2, 30), bool)
  gt[0, 3] = gt[1, 17] = True
  ds = Dataset("two", CROSS_TRAVERSAL, places.astype(np.uint8), gt=gt, queries=queries)
  raw = baselines.make_baseline("raw")
  S = raw.similarity(ds)
  z_db, z_q = raw.describe(ds.frames), raw.describe(ds.queries)
  mu_db, mu_q = baselines.traversal_means(z_db, z_q)
  expected = baselines.l2_normalize(z_q - mu_q) @ baselines.l2_normalize(z_db - mu_db).T
  assert np.isfinite(S).all()
  np.testing.assert_allclose(S, expected, atol=1e-5)
  np.testing.assert_allclose(raw.against(ds)(ds.queries), S, atol=1e-5)
  own = baselines.l2_normalize(z_q - z_q.mean(0))
  assert float(own[0] @ own[1]) < -0.99 < float(baselines.l2_normalize(z_q - mu_q)[0] @ baselines.l2_normalize(z_q - mu_q)[1])
  one = Dataset("one", CROSS_TRAVERSAL, places[3:4].astype(np.uint8), gt=np.ones((1, 1), bool), queries=queries[:1])
  np.testing.assert_allclose(raw.similarity(one), raw.similarity(one, centre=False), atol=1e-6)
  assert float(raw.similarity(one)[0, 0]) > -0.99
  with pytest.raises(LcdError, match="at least one"):
    baselines.traversal_means(np.zeros((0, 4)), np.ones((2, 4)))


def test_model_rows_centre_each_traversal_on_its_own_mean():
  """Across traversals the model's (and the cosine baselines') descriptors are centred per traversal:
  a brightness pattern that the whole query traversal shares (a season, the night) no longer
  decides the match, and a constant added to every descriptor changes nothing. In-sequence data and
  a learned pair head (concat) are compared as described."""
  from lcd_jax.data.dataset import CROSS_TRAVERSAL, IN_SEQUENCE, Dataset
  from lcd_jax.eval import baselines
  rng = np.random.default_rng(0)
  places = 100 + rng.normal(0, 4, (30, 8, 12))   # places that differ by little
  condition = rng.uniform(0, 120, (8, 12))       # and what every query frame gains, by much more
  ds = Dataset("cross", CROSS_TRAVERSAL, places.astype(np.uint8), gt=np.eye(30, dtype=bool),
               queries=np.clip(places + condition + rng.normal(0, 2, places.shape), 0, 255).astype(np.uint8))
  method = runner.model_method(_PixelModel())
  centred = method.similarity(ds)
  plain = runner.model_method(_PixelModel("concat")).similarity(ds)
  r_at_1 = lambda S: float(np.mean(S.argmax(1) == np.arange(30)))
  assert r_at_1(centred) == 1.0 and r_at_1(plain) < 0.2
  np.testing.assert_allclose(runner.model_method(_PixelModel(distance="mahalanobis")).similarity(ds), plain)
  # Shift search's copies and the per-query timer centre queries as `similarity` does.
  np.testing.assert_allclose(method.against(ds)(ds.queries), centred, atol=1e-5)
  assert method.query_timer(ds)(3) == 3
  z_db, z_q = _PixelModel().describe(ds.frames), _PixelModel().describe(ds.queries)
  moved = baselines.traversal_means(z_db + 0.3, z_q + 0.3)   # a constant on both sides changes nothing
  for m0, m1, z in zip(baselines.traversal_means(z_db, z_q), moved, (z_db, z_q)):
    np.testing.assert_allclose(z + 0.3 - m1, z - m0, atol=1e-5)
  # The cosine baselines do the same; patchnorm's SAD (SeqSLAM's difference) compares as it describes.
  raw = baselines.make_baseline("raw")
  assert r_at_1(raw.similarity(ds)) == 1.0
  np.testing.assert_allclose(raw.against(ds)(ds.queries), raw.similarity(ds), atol=1e-5)
  sad = baselines.make_baseline("patchnorm", metric="sad")
  assert not sad.cosine and np.allclose(sad.similarity(ds), sad.compare(sad.describe(ds.queries), sad.describe(ds.frames)))
  seq = Dataset("seq", IN_SEQUENCE, places.astype(np.uint8), gt=np.zeros((30, 30), bool), exclude=1)
  z = _PixelModel().describe(seq.frames)
  np.testing.assert_allclose(runner.model_method(_PixelModel()).similarity(seq), z @ z.T, atol=1e-6)
  # In-sequence shift search hands the frames over as queries: still one traversal, not centred.
  np.testing.assert_allclose(raw.similarity(dataclasses.replace(seq, queries=seq.frames)), raw.similarity(seq),
                             atol=1e-6)
  np.testing.assert_allclose(raw.against(seq)(seq.frames), raw.similarity(seq), atol=1e-6)
