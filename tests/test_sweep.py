"""The sweep runner: one workdir per point, shared autoencoder pretraining, skip on rerun,
crash reporting, atomic summaries, the CLI. The trainer is injected (a fast
stand-in that writes what the training loop writes); real training is covered
by tests/test_siamese.py, the notebook test and one real point below."""

import csv
import json
import os

import jax
import numpy as np
import pytest
from PIL import Image

import lcd_jax
from lcd_jax import sweep
from lcd_jax.errors import LcdError
from tests.conftest import tiny_nordland

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ABLATION = os.path.join(REPO, "configs", "ablation_siamese.py")


class FakeTrainer:
  """Writes config.json, train_summary.json (and val_metrics.json for Siamese
  points) like `train_and_evaluate`; fails for the points named in `fail`."""

  def __init__(self, fail=()):
    self.calls, self.fail = [], set(fail)

  def __call__(self, config, workdir, progress):
    self.calls.append((config.task, os.path.basename(workdir), config.get("init_from")))
    if os.path.basename(workdir) in self.fail:
      raise RuntimeError("simulated crash")
    os.makedirs(workdir, exist_ok=True)
    with open(os.path.join(workdir, "train_summary.json"), "w") as f:
      json.dump({"step": int(config.num_steps)}, f)
    if config.task == "siamese":
      r1 = {"contrastive": 0.5, "triplet": 0.6, "bce": 0.2}[config.loss] + 0.1 * (config.init == "autoencoder")
      r1 += 0.01 * int(config.seed)
      m = {"protocol": {"r_at_1": r1, "r_at_100p": r1 / 2, "ap": r1 / 3},
           "pairs": {"accuracy": 0.8, "f1": 0.7, "roc_auc": 0.9}}
      with open(os.path.join(workdir, "val_metrics.json"), "w") as f:
        json.dump(m, f)


def test_point_names_and_where():
  assert sweep.point_name({"loss": "bce", "model.head": "concat", "seed": 0}) == "loss-bce_head-concat_seed-0"
  assert sweep.point_name({"margin": 0.3, "size": (32, 64)}) == "margin-0.3_size-32,64"
  pts = [{"loss": "bce", "seed": 0}, {"loss": "bce", "seed": 1}, {"loss": "triplet", "seed": 0}]
  assert sweep.select(pts, sweep.parse_where("seed=0")) == [pts[0], pts[2]]
  assert sweep.select(pts, {"loss": "triplet", "seed": 0}) == [pts[2]]
  with pytest.raises(LcdError, match="KEY=VALUE"):
    sweep.parse_where("seed")


def test_ablation_sweep_structure():
  from lcd_jax.config_utils import load_module
  points = load_module(ABLATION).get_sweep()
  combos = {(p["loss"], p["init"]) for p in points}
  assert combos == {(l, i) for l in ("contrastive", "triplet", "bce") for i in ("scratch", "autoencoder")}
  assert all((p["model.head"] == "concat") == (p["loss"] == "bce") for p in points)
  assert len({p["seed"] for p in points}) >= 2
  assert {p["init"] for p in points if p.get("model.distance") == "mahalanobis"} == {"scratch", "autoencoder"}


def test_run_sweep_end_to_end_with_fake_trainer(tmp_path):
  data = tiny_nordland(tmp_path / "nord.npz")
  out = tmp_path / "sweep"
  fake = FakeTrainer(fail={"loss-triplet_head-embedding_margin-0.3_init-scratch_seed-1"})
  rows = sweep.run_sweep(ABLATION, str(out), [f"--config.data=nordland:{data}", "--config.num_steps=3"],
                         progress=False, train_fn=fake)
  # the autoencoder is trained once, first, and shared by every autoencoder point (all seeds)
  ae_calls = [c for c in fake.calls if c[0] == "autoencoder"]
  assert len(ae_calls) == 1 and fake.calls[0][0] == "autoencoder"
  ae_dir = str(out / "autoencoder")
  for task, name, init_from in fake.calls[1:]:
    assert init_from == (ae_dir if "init-autoencoder" in name else None), name
  assert len(fake.calls) == 1 + 16
  # the crashed point is reported, with its traceback, and the others ran
  by_name = {r["name"]: r for r in rows}
  crashed = by_name["loss-triplet_head-embedding_margin-0.3_init-scratch_seed-1"]
  assert crashed["status"].startswith("failed: RuntimeError: simulated crash")
  assert "simulated crash" in (out / crashed["name"] / "error.txt").read_text()
  assert by_name["loss-bce_head-concat_margin-0.0_init-autoencoder_seed-0"]["r_at_1"] == pytest.approx(0.3)
  assert by_name["baseline hog"]["status"] == "reference" and 0 <= by_name["baseline hog"]["r_at_1"] <= 1

  with open(out / "summary.csv", newline="") as f:
    table = list(csv.DictReader(f))
  assert len(table) == 1 + 16
  assert {"loss", "init", "seed", "r_at_1", "pair_f1", "pair_roc_auc", "train_seconds"} <= set(table[0])
  md = (out / "summary.md").read_text()
  assert "Mean ± std over seeds" in md and "failed" in md
  # contrastive / autoencoder: seeds 0 and 1 -> 0.6 and 0.61
  assert "0.6050 ± 0.0050" in md
  with Image.open(out / "summary.png") as im:
    assert im.size[0] > 400 and im.size[1] > 200
  assert not [n for n in os.listdir(out) if n.endswith(".tmp")], "summaries must be written atomically"

  # rerun: finished points (and the autoencoder) are skipped, only the crashed one is retried
  fake2 = FakeTrainer()
  rows2 = sweep.run_sweep(ABLATION, str(out), [f"--config.data=nordland:{data}", "--config.num_steps=3"],
                          progress=False, train_fn=fake2)
  assert [c[1] for c in fake2.calls] == [crashed["name"]]
  statuses = {r["name"]: r["status"] for r in rows2}
  assert statuses[crashed["name"]] == "done"
  assert sum(s == "done (cached)" for s in statuses.values()) == 15
  assert sweep.read_summary(str(out / "summary.csv"))[1]["r_at_1"] is not None


def test_pretraining_failure_is_reported(tmp_path):
  data = tiny_nordland(tmp_path / "nord.npz")
  fake = FakeTrainer(fail={"autoencoder"})
  rows = sweep.run_sweep(ABLATION, str(tmp_path / "s"), {"data": f"nordland:{data}"}, where={"seed": 0},
                         progress=False, baselines=(), train_fn=fake)
  status = {r["name"]: r["status"] for r in rows}
  assert all(s.startswith("failed (pretraining)") for n, s in status.items() if "init-autoencoder" in n)
  assert all(s == "done" for n, s in status.items() if "init-scratch" in n)


def test_cli_bad_where(tmp_path, capsys):
  from lcd_jax.cli import main
  code = main(["sweep", "--config", ABLATION, "--workdir", str(tmp_path / "s"), "--where", "loss=nope",
               "--baselines", "none"])
  assert code == 2
  assert "no sweep point matches" in capsys.readouterr().err


def test_one_autoencoder_point_with_the_real_trainer(tmp_path):
  """An init=autoencoder point trained for real: the shared autoencoder is trained first, the point
  starts from its encoder, and the summary row is the point's own validation metrics."""
  data = tiny_nordland(tmp_path / "nord.npz")
  out = tmp_path / "sweep"
  tiny = ["--config.model.input_size=(16, 32)", "--config.model.stages=((2,), (4,))", "--config.model.lca_dim=4",
          "--config.model.hidden=(8, 4, 4)", "--config.model.embed_dim=8", "--config.batch_size=8",
          "--config.num_steps=4", "--config.warmup_steps=1", "--config.log_every=2", "--config.pairs.neg_gap=3",
          "--config.eval.neg_gap=3", "--config.pretrain.num_steps=4", "--config.pretrain.warmup_steps=1",
          "--config.pretrain.batch_size=8", f"--config.data=nordland:{data}"]
  rows = sweep.run_sweep(ABLATION, str(out), tiny, where={"loss": "contrastive", "init": "autoencoder", "seed": 0},
                         progress=False, baselines=())
  (point,) = [r for r in rows if r["status"] == "done"]
  assert point["overrides"]["init"] == "autoencoder"
  with open(out / point["name"] / "val_metrics.json") as f:
    val = json.load(f)
  assert point["r_at_1"] == pytest.approx(val["protocol"]["r_at_1"]) and point["pair_f1"] == pytest.approx(val["pairs"]["f1"])
  ae = lcd_jax.load(str(out / "autoencoder")).variables["params"]["encoder"]
  siam = lcd_jax.load(str(out / point["name"])).variables["params"]["encoder"]
  moved = [float(np.abs(np.asarray(a) - np.asarray(b)).max()) for a, b in zip(jax.tree.leaves(ae), jax.tree.leaves(siam))]
  assert 0 < max(moved) < 0.1      # four steps from the autoencoder's encoder
