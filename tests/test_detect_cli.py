"""`lcd detect` end to end on a tiny world with a tiny trained workdir: CSV, protocol JSON,
map save / resume, image folders, the alpha x gamma sweep table, one-line errors."""

from __future__ import annotations

import csv
import json
import math
import os

import numpy as np
import pytest

from lcd_jax.cli import main
from lcd_jax.detector.config import default_config
from lcd_jax.detector import auto_length
from lcd_jax.errors import LcdError
from tests.conftest import tiny_ae_config

WORLD = "synthetic:frames=240,blocks=2,loops=1,speed=0.5,size=32x64,exclude=20"


def first_sequence_query(length: int) -> int:
  """The first query whose trajectory has half its steps (min_fraction 0.5) past the 20-frame window."""
  return 20 + math.ceil(length / 2) - 1


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
  from lcd_jax.train.loop import train_and_evaluate
  wd = str(tmp_path_factory.mktemp("det") / "ae")
  train_and_evaluate(tiny_ae_config(WORLD), wd, progress=False)
  return wd


def read_csv(path):
  with open(path) as f:
    return list(csv.reader(f))


def test_detect_writes_csv_json_and_map_then_resumes(workdir, tmp_path, capsys):
  out, js, mp = str(tmp_path / "loops.csv"), str(tmp_path / "m.json"), str(tmp_path / "map.npz")
  rc = main(["detect", "--workdir", workdir, "--dataset", WORLD, "--out", out, "--json", js, "--save-map", mp,
             "--mode", "two_tier", "--alpha", "-1", "--gamma", "0", "--consistency", "1", "--no-progress"])
  assert rc == 0
  rows = read_csv(out)
  assert rows[0] == ["query", "match", "score", "verified"]
  body = [(int(q), int(m), float(s), v) for q, m, s, v in rows[1:]]
  assert len(body) > 50
  assert all(m <= q - 20 and s >= 0.0 and v == "" for q, m, s, v in body)   # exclusion window, gamma, no geometry
  metrics = json.load(open(js))
  assert metrics["dataset"] == WORLD and metrics["protocol"] == "in-sequence" and metrics["n_frames"] == 240
  row = metrics["rows"][0]
  assert row["method"] == "detector"
  for key in ("r_at_1", "r_at_100p", "ap", "accuracy", "precision", "recall"):
    assert 0.0 <= row[key] <= 1.0
  assert row["n_queries"] > 0 and row["ms_per_query"] > 0 and row["n_declared"] == len(body)
  # R@100P stops at the first false alarm: the true loops scored above it are its recall.
  first = row["first_false_alarms"]
  assert first and first[0]["true_above"] == round(row["r_at_100p"] * row["n_queries"])
  assert [f["score"] for f in first] == sorted((f["score"] for f in first), reverse=True)
  assert all(f["match"] <= f["query"] - 20 for f in first)
  summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
  assert summary["map_frames"] == 240 and summary["loops"] == len(body)

  # Resume: the next frames continue the saved stream (ids from 240 on) and may match the old map.
  out2 = str(tmp_path / "more.csv")
  rc = main(["detect", "--workdir", workdir, "--dataset", WORLD + ",limit=30", "--out", out2, "--load-map", mp,
             "--save-map", mp, "--no-progress"])
  assert rc == 0
  more = read_csv(out2)[1:]
  assert all(240 <= int(q) < 270 and int(m) <= int(q) - 20 for q, m, _, _ in more)
  from lcd_jax.detector.mapstore import read_header
  assert read_header(mp)["n_frames"] == 270


def test_detect_on_an_image_folder_and_errors(workdir, tmp_path, capsys):
  from PIL import Image
  folder = tmp_path / "frames"
  folder.mkdir()
  rng = np.random.default_rng(0)
  base = rng.integers(0, 255, (6, 32, 64), dtype=np.uint8)
  for i in range(30):                      # a tiny sequence that comes back to its start
    Image.fromarray(base[i % 6]).save(folder / f"f{i}.png")
  out = str(tmp_path / "loops.csv")
  rc = main(["detect", "--workdir", workdir, "--images", str(folder), "--out", out, "--exclude", "6",
             "--mode", "two_tier", "--alpha", "0.9", "--gamma", "0.99", "--consistency", "1", "--no-progress"])
  assert rc == 0
  body = read_csv(out)[1:]
  # Every frame is a key frame here (random images, each unlike the one before): a query finds its own image.
  assert len(body) >= 10 and all((int(q) - int(m)) % 6 == 0 for q, m, _, _ in body)
  capsys.readouterr()
  rc = main(["detect", "--workdir", workdir, "--images", str(folder), "--json", str(tmp_path / "x.json"),
             "--no-progress"])
  assert rc == 2 and "no ground truth" in capsys.readouterr().err
  # With ground truth and no window of its own, the folder is scored on lcd eval's queries (window 1).
  gt = np.zeros((30, 30), bool)
  for i in range(30):
    gt[i, [j for j in range(i) if (i - j) % 6 == 0]] = True
  np.save(tmp_path / "gt.npy", gt)
  js, ev = str(tmp_path / "d.json"), str(tmp_path / "e.json")
  spec = f"folder:{folder},gt={tmp_path / 'gt.npy'}"
  assert main(["detect", "--workdir", workdir, "--dataset", spec, "--json", js, "--threshold", "0",
               "--no-progress"]) == 0
  assert "sets no exclusion window" in capsys.readouterr().err
  assert main(["eval", "--workdir", workdir, "--dataset", spec, "--json", ev, "--timing-queries", "1"]) == 0
  detected, evaluated = json.load(open(js))["rows"][0], json.load(open(ev))["rows"][0]
  assert detected["exclude"] == 1 and detected["n_queries"] == evaluated["n_queries"] == 24
  capsys.readouterr()
  rc = main(["detect", "--workdir", str(tmp_path / "nope"), "--images", str(folder), "--out", out])
  err = capsys.readouterr().err
  assert rc == 2 and "config.json" in err and len(err.strip().splitlines()) == 1
  rc = main(["detect", "--workdir", workdir, "--images", str(folder), "--out", out, "--exclude", "6", "--mask", "wat"])
  assert rc == 2 and "--mask" in capsys.readouterr().err
  rc = main(["detect", "--workdir", workdir, "--images", str(folder), "--out", out, "--exclude", "30"])
  err = capsys.readouterr().err
  assert rc == 2 and "not more than the exclusion window (30)" in err and len(err.strip().splitlines()) == 1


def test_detect_default_pipeline_threshold_and_its_source(workdir, tmp_path, capsys):
  """Default mode (sequence + verification): --threshold is used as given; without it the model's
  calibration is tried and, with no held-out loops in its training data, the config's threshold is
  used with the reason in the JSON; small frames are reported unverified, with the reason."""
  js = str(tmp_path / "m.json")
  rc = main(["detect", "--workdir", workdir, "--dataset", WORLD, "--json", js, "--threshold", "-100", "--no-progress"])
  assert rc == 0
  row = json.load(open(js))["rows"][0]
  assert row["mode"] == "sequence" and row["threshold"] == -100.0 and row["threshold_source"] == "given"
  assert "32 pixels high" in row["verify_skipped"]
  # Every query reports its best match once half a trajectory can see the map.
  assert row["n_declared"] == 240 - first_sequence_query(row["sequence"])
  rc = main(["detect", "--workdir", workdir, "--dataset", WORLD, "--json", js, "--no-progress"])
  row = json.load(open(js))["rows"][0]
  assert rc == 0 and row["threshold"] == 2.5 and "no validation split with loops" in row["threshold_source"]
  assert row["n_declared"] < 240 - first_sequence_query(row["sequence"])


def test_detect_says_so_when_no_loop_reaches_the_threshold(workdir, tmp_path, capsys):
  out = str(tmp_path / "loops.csv")
  capsys.readouterr()
  assert main(["detect", "--workdir", workdir, "--dataset", WORLD, "--out", out, "--threshold", "50",
               "--no-progress"]) == 0
  err = capsys.readouterr().err
  assert "no loop reached the threshold 50 of " in err and "-query sequences (given); the best candidate scored" in err
  assert open(out).read().strip() == "query,match,score,verified"
  assert main(["detect", "--workdir", workdir, "--dataset", WORLD, "--out", out, "--mode", "two_tier",
               "--consistency", "1000", "--no-progress"]) == 0    # no streak of 1000 in 240 frames
  assert "with consistency 1000); the best candidate scored" in capsys.readouterr().err
  assert main(["detect", "--workdir", workdir, "--dataset", WORLD, "--out", out, "--threshold", "-100",
               "--no-progress"]) == 0
  assert "no loop reached" not in capsys.readouterr().err


def test_detect_matches_single_frames_on_unordered_data(workdir, tmp_path, capsys):
  """ordered=0: no sequence matching (every query from frame 20, the window, reports its best match),
  and the JSON says why; the same frames in order use the default trajectories (from first_sequence_query on)."""
  from lcd_jax.eval.sequence import UNORDERED
  js = str(tmp_path / "m.json")
  rc = main(["detect", "--workdir", workdir, "--dataset", WORLD + ",ordered=0", "--json", js, "--threshold", "-100",
             "--no-progress"])
  row = json.load(open(js))["rows"][0]
  assert rc == 0 and row["sequence"] == 1 and row["sequence_skipped"] == UNORDERED
  assert row["n_declared"] == 240 - 20
  assert UNORDERED in capsys.readouterr().err
  main(["detect", "--workdir", workdir, "--dataset", WORLD, "--json", js, "--threshold", "-100", "--no-progress"])
  row = json.load(open(js))["rows"][0]
  assert row["sequence"] in auto_length.AUTO_LENGTHS and row["sequence_skipped"] is None
  assert row["n_declared"] == 240 - first_sequence_query(row["sequence"])


def test_detect_sweep_prints_table_one(workdir, tmp_path, capsys):
  sweep = tmp_path / "sweep.py"
  sweep.write_text("from lcd_jax.detector.config import default_config\n"
                   "def get_config():\n  return default_config()\n"
                   "def get_sweep():\n  return [{'alpha': a, 'gamma': g} for a in (0.0, 0.5) for g in (0.2, 0.6)]\n")
  md = str(tmp_path / "table.md")
  rc = main(["detect", "--workdir", workdir, "--dataset", WORLD, "--sweep", str(sweep), "--out", md,
             "--no-progress"])
  assert rc == 0
  text = open(md).read()
  assert "| alpha \\ gamma | 0.2 | 0.6 |" in text and "| 0.5 |" in text
  assert "raw_low" in text and "centred_high" in text
  assert text in capsys.readouterr().out


def test_detect_masking_ablation_table(workdir, tmp_path, capsys):
  md, js = str(tmp_path / "ablation.md"), str(tmp_path / "ablation.json")
  world = WORLD.replace("frames=240", "frames=120") + ",dynamic=200"
  rc = main(["detect", "--workdir", workdir, "--dataset", world, "--ablate-masks", "none,labels", "--out", md,
             "--json", js, "--calibrate", "none", "--no-progress"])
  assert rc == 0
  text = open(md).read()
  assert "| none |" in text and "| labels |" in text
  rows = json.load(open(js))["rows"]
  assert [r["mask"] for r in rows] == ["none", "labels"]
  assert rows[0]["single_low"]["n_queries"] == rows[1]["single_low"]["n_queries"] > 0


def test_a_calibration_saved_with_another_quantile_is_refitted(tmp_path, monkeypatch):
  """The saved file holds for its settings and its quantile; a file of the same settings fitted
  at another quantile is fitted again (and rewritten), one of this quantile is reused."""
  import types
  from lcd_jax.detector import calibration
  config = default_config()
  fits = []

  def fake_fit(model, cfg, **kwargs):
    fits.append(1)
    return {"thresholds": {"verified": 3.25}, "quantile": calibration.QUANTILE,
            "settings": calibration._settings(cfg)}

  monkeypatch.setattr(calibration, "fit_threshold", fake_fit)
  model = types.SimpleNamespace(config=types.SimpleNamespace(data="synthetic:frames=50"))
  path = tmp_path / calibration.FILE
  path.write_text(json.dumps({"thresholds": {"verified": 9.0}, "quantile": 0.5,
                              "settings": calibration._settings(config)}))
  t, source = calibration.threshold_for(str(tmp_path), model, config, (96, 336), progress=False)
  assert (t, len(fits)) == (3.25, 1)
  assert [f["quantile"] for f in json.load(open(path))["fits"]] == [calibration.QUANTILE]   # the old fit replaced
  t, _ = calibration.threshold_for(str(tmp_path), model, config, (96, 336), progress=False)
  assert (t, len(fits)) == (3.25, 1)   # reused
  # The automatic length's rule is part of the settings a threshold holds for.
  fixed = config.copy_and_resolve_references()
  fixed.sequence = 15
  assert "auto_length" in calibration._settings(config) and "auto_length" not in calibration._settings(fixed)
  # Other settings get a fit of their own beside the first; going back reuses the first.
  calibration.threshold_for(str(tmp_path), model, fixed, (96, 336), progress=False)
  calibration.threshold_for(str(tmp_path), model, config, (96, 336), progress=False)
  assert len(fits) == 2 and len(json.load(open(path))["fits"]) == 2


def test_frames_too_small_to_verify_get_the_calibration_frames_scored_unverified(tmp_path, monkeypatch):
  """Where the calibration data holds only frames that can be verified, frames too small for ORB
  get the threshold of the same data scored without verification (a fit of its own), not the
  verified one, which their scores could never reach."""
  import types
  from lcd_jax.detector import calibration
  config = default_config()

  def fake_fit(model, cfg, **kwargs):
    kind = "verified" if cfg.geometric.enabled else "unverified"
    return {"thresholds": {kind: 3.5 if cfg.geometric.enabled else 1.75}, "quantile": calibration.QUANTILE,
            "settings": calibration._settings(cfg)}

  monkeypatch.setattr(calibration, "fit_threshold", fake_fit)
  model = types.SimpleNamespace(config=types.SimpleNamespace(data="synthetic:frames=50"))
  assert calibration.threshold_for(str(tmp_path), model, config, (96, 336), progress=False)[0] == 3.5
  t, source = calibration.threshold_for(str(tmp_path), model, config, (32, 64), progress=False)
  assert t == 1.75 and "scored without verification" in source
  # Across traversals the local block check is off, so their threshold is a fit without it.
  weights = []
  monkeypatch.setattr(calibration, "fit_threshold", lambda model, cfg, **kw: weights.append(cfg.local_weight)
                      or fake_fit(model, cfg))
  assert calibration.threshold_for(str(tmp_path), model, config, (96, 336), in_sequence=False, progress=False)[0] == 3.5
  assert weights == [0.0] and config.local_weight > 0
  # A damaged file is fitted again over, with a one-line note, not a traceback.
  (tmp_path / calibration.FILE).write_text("{")
  assert calibration.threshold_for(str(tmp_path), model, config, (96, 336), progress=False)[0] == 3.5
  assert json.load(open(tmp_path / calibration.FILE))["fits"][0]["thresholds"] == {"verified": 3.5}


def test_a_model_without_its_training_data_centres_on_the_stream(workdir, monkeypatch, capsys):
  """Training frames that cannot be read leave the detector on its warm-up mean, and say why."""
  from lcd_jax import api
  from lcd_jax.detector import calibration
  from lcd_jax.errors import LcdError

  def gone(model, spec):
    raise LcdError("/nonexistent/part.npz: file not found")

  monkeypatch.setattr(calibration, "calibration_frames", gone)
  det, source = calibration.make_detector(api.load(workdir), default_config(), threshold=3.0, progress=False)
  assert det.center is None and source == "given"
  assert "centring on the stream's first 50 frames" in capsys.readouterr().err


def test_the_word_vocabulary_is_learnt_once_on_the_training_frames_and_kept(workdir, monkeypatch):
  """`<workdir>/word_vocabulary.npz` is learnt from the model's training frames, reused while its
  ORB settings hold, learnt again when they change, and not made for a config without the word row."""
  from lcd_jax import api, words
  from lcd_jax.detector import calibration
  from lcd_jax.data.specs import load_dataset
  model = api.load(workdir)
  config = default_config()
  frames = load_dataset("synthetic:frames=60,size=48x96").frames
  monkeypatch.setattr(calibration, "calibration_frames", lambda model, spec: frames)
  monkeypatch.setattr(calibration, "VOCABULARY_SIZE", 32)   # the logic, not the words: 4x faster
  fits = []
  real_fit = words.fit
  monkeypatch.setattr(words, "fit", lambda *a, **k: fits.append(1) or real_fit(*a, **k))
  path = os.path.join(workdir, calibration.VOCABULARY_FILE)
  if os.path.exists(path):
    os.remove(path)
  vocab = calibration.vocabulary_for(workdir, model, config, progress=False)
  assert os.path.exists(path) and len(fits) == 1 and 0 < len(vocab) <= calibration.VOCABULARY_SIZE
  again = calibration.vocabulary_for(workdir, model, config, progress=False)
  assert len(fits) == 1 and np.array_equal(again.centres, vocab.centres)
  other = config.copy_and_resolve_references()
  other.geometric.n_features = 300
  calibration.vocabulary_for(workdir, model, other, progress=False)
  assert len(fits) == 2 and words.load(path).settings["orb"]["n_features"] == 300
  off = config.copy_and_resolve_references()
  off.words_weight = 0.0
  assert calibration.vocabulary_for(workdir, model, off, progress=False) is None
  assert calibration.vocabulary_for(workdir, model, config, image_size=(32, 64), progress=False) is None   # no ORB
  # A damaged file is learnt again; training frames that cannot be loaded leave the detector without a word row.
  with open(path, "wb") as f:
    f.write(b"not an npz")
  assert len(calibration.vocabulary_for(workdir, model, config, progress=False)) > 0 and len(fits) == 3

  def missing(model, spec):
    raise LcdError("/data/world.npz: file not found; pass the path of an existing .npz file")
  monkeypatch.setattr(calibration, "calibration_frames", missing)
  os.remove(path)
  assert calibration.vocabulary_for(workdir, model, config, progress=False) is None
