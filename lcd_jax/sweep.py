"""The sweep runner: every point of a config's `get_sweep()` in its own workdir, then a summary.

    rows = run_sweep("configs/ablation_siamese.py", "runs/ablation", ["--config.num_steps=300"])

`get_sweep()` returns a list of override dicts ({"loss": "bce", "seed": 1, ...});
the runner's own overrides apply to every point first, the point's on top.
Points with `init="autoencoder"` and no `init_from` share one autoencoder,
trained once in `DIR/autoencoder` (one per distinct pretraining config). A
point already finished is read back, not retrained; an interrupted one
resumes; one that crashes is reported (traceback in its `error.txt`) and the
sweep goes on. `DIR/summary.csv`, `DIR/summary.md` and `DIR/summary.png` are
rewritten (atomically) after every point, so they are current at any time
(the plot, which takes seconds, when the sweep ends or is interrupted).
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import re
import time
import traceback
from typing import Callable, Sequence

import numpy as np
from tqdm import tqdm

from lcd_jax.config_utils import apply_overrides, load_module, placeholder_free
from lcd_jax.data.specs import load_dataset
from lcd_jax.errors import LcdError, require
from lcd_jax.eval import baselines, protocol
from lcd_jax.io_utils import atomic_write_json, atomic_write_text, save_figure
from lcd_jax.train import siamese
from lcd_jax.train.loop import train_and_evaluate

METRICS = ("r_at_1", "r_at_100p", "ap", "pair_accuracy", "pair_f1", "pair_roc_auc")
POINT_FILE = "sweep_point.json"


def point_name(point: dict) -> str:
  """'loss-bce_init-scratch_seed-0' from {"loss": "bce", "init": "scratch", "seed": 0}."""
  parts = []
  for key, value in point.items():
    text = ",".join(map(str, value)) if isinstance(value, (tuple, list)) else str(value)
    parts.append(f"{key.split('.')[-1]}-{text}")
  return re.sub(r"[^A-Za-z0-9_.,=-]+", "", "_".join(parts)) or "point"


def select(points: list[dict], where: dict | None) -> list[dict]:
  """The points whose overrides agree with every key of `where` (values compared as text)."""
  if not where:
    return points
  return [p for p in points if all(str(p.get(k)) == str(v) for k, v in where.items())]


def parse_where(text: str | None) -> dict:
  """'seed=0,init=scratch' -> {"seed": "0", "init": "scratch"}."""
  if not text:
    return {}
  out = {}
  for part in text.split(","):
    require("=" in part, f"--where {text!r}: expected KEY=VALUE[,KEY=VALUE] (e.g. --where seed=0)")
    k, v = part.split("=", 1)
    out[k.strip()] = v.strip()
  return out


def _finished(workdir: str, config, also: Sequence[str] = ()) -> bool:
  """The run in `workdir` reached config.num_steps and wrote its summary (and the files `also`)."""
  path = os.path.join(workdir, "train_summary.json")
  if not (os.path.exists(path) and all(os.path.exists(os.path.join(workdir, a)) for a in also)):
    return False
  with open(path) as f:
    return int(json.load(f).get("step", -1)) >= int(config.num_steps)


def _read_json(path: str) -> dict:
  try:
    with open(path) as f:
      return json.load(f)
  except (OSError, json.JSONDecodeError):
    return {}


def train_point(config, workdir: str, progress: bool = True) -> None:
  """Trains (or resumes) one point with the one training loop."""
  train_and_evaluate(config, workdir, progress=progress)


def _shared_pretraining(configs: list, workdir: str, train_fn: Callable, progress: bool) -> tuple[list, dict]:
  """Gives every init=autoencoder point without init_from a shared, trained
  autoencoder workdir. Returns (configs with init_from set, {ae dir: seconds})."""
  ae_dirs: dict[str, str] = {}
  seconds: dict[str, float] = {}
  out = []
  for config in configs:
    if config.get("init") != "autoencoder" or config.get("init_from") is not None:
      out.append(config)
      continue
    ae = siamese.pretrain_config(config, _n_train_frames(config))
    with ae.unlocked():
      ae.seed = 0  # one autoencoder for every seed of the sweep: the Siamese seeds vary, the start is shared
    key = json.dumps(placeholder_free(ae), sort_keys=True)
    if key not in ae_dirs:
      name = "autoencoder" if not ae_dirs else f"autoencoder_{len(ae_dirs) + 1}"
      ae_dirs[key] = os.path.join(workdir, name)
      ae_dir = ae_dirs[key]
      if _finished(ae_dir, ae):
        seconds[ae_dir] = float(_read_json(os.path.join(ae_dir, POINT_FILE)).get("seconds", 0.0))
      else:
        seconds[ae_dir] = _run_timed(lambda: train_fn(ae, ae_dir, progress), ae_dir)
    out.append(apply_overrides(config, {"init_from": ae_dirs[key]}))
  return out, seconds


def _n_train_frames(config) -> int | None:
  if float(config.get("tune_fraction", 0.0)) <= 0:
    return None
  return siamese.split_datasets(config)[0].n_frames


def _run_timed(fn: Callable, workdir: str) -> float:
  """Runs fn, adding its wall time to workdir's sweep_point.json (kept across resumes)."""
  path = os.path.join(workdir, POINT_FILE)
  before = float(_read_json(path).get("seconds", 0.0))
  t0 = time.perf_counter()
  fn()
  total = before + time.perf_counter() - t0
  atomic_write_json(path, {"seconds": total})
  return total


def run_sweep(config_path: str, workdir: str, overrides: Sequence[str] | dict = (), *,
              where: dict | None = None, progress: bool = True, baselines: Sequence[str] = ("hog",),
              train_fn: Callable | None = None) -> list[dict]:
  """Runs every (selected) point of `config_path`'s get_sweep() under `workdir`; returns the summary rows.

  overrides: applied to every point before the point's own (list of
  "--config.k=v" or a dict). where: keep only points matching these keys.
  baselines: methods of `lcd_jax.eval.baselines` scored on the same
  validation split, as reference rows. train_fn(config, workdir, progress):
  the trainer (default: the training loop).
  """
  module = load_module(config_path)
  require(hasattr(module, "get_sweep"), f"{config_path}: a sweep config must define get_sweep() "
                                        "(a list of override dicts)")
  points = select(list(module.get_sweep()), where)
  require(len(points) > 0, f"{config_path}: no sweep point matches --where {where}; "
                           f"the points' keys are {sorted({k for p in module.get_sweep() for k in p})}")
  train_fn = train_fn or train_point
  base = apply_overrides(module.get_config(), overrides)
  names = [point_name(p) for p in points]
  require(len(set(names)) == len(names), f"{config_path}: get_sweep() has duplicate points")
  os.makedirs(workdir, exist_ok=True)
  configs = [apply_overrides(base, p) for p in points]

  rows = [_reference_row(base, b) for b in baselines]
  results: list[dict] = [{"name": n, "overrides": p, "status": "pending"} for n, p in zip(names, points)]
  pretrain_seconds: dict = {}
  bar = tqdm(total=len(points), desc="sweep", unit="point", disable=not progress, dynamic_ncols=True)
  try:
    # Pretraining is part of the first autoencoder point's cost; if it fails, so do those points.
    try:
      configs, pretrain_seconds = _shared_pretraining(configs, workdir, train_fn, progress)
    except Exception as e:  # noqa: BLE001 - a crash is reported, the scratch points still run
      message = _record_failure(os.path.join(workdir, "autoencoder"), e)
      for r, c in zip(results, configs):
        if c.get("init") == "autoencoder" and c.get("init_from") is None:
          r["status"] = f"failed (pretraining): {message}"
    for res, config in zip(results, configs):
      point_dir = os.path.join(workdir, res["name"])
      bar.set_postfix_str(res["name"])
      if res["status"] == "pending":
        try:
          if _finished(point_dir, config, also=("val_metrics.json",)):
            res["status"] = "done (cached)"
          else:
            _run_timed(lambda: train_fn(config, point_dir, progress), point_dir)
            res["status"] = "done"
        except Exception as e:  # noqa: BLE001 - report and go on with the next point
          res["status"] = f"failed: {_record_failure(point_dir, e)}"
      res.update(_point_metrics(point_dir))
      if config.get("init_from") in pretrain_seconds:
        res["pretrain_seconds"] = pretrain_seconds[config.get("init_from")]
      bar.update(1)
      write_summary(workdir, results, rows, config_path, plot=False)  # the plot costs seconds: at the end
  finally:
    bar.close()
    write_summary(workdir, results, rows, config_path)
  return rows + results


def _record_failure(point_dir: str, e: Exception) -> str:
  os.makedirs(point_dir, exist_ok=True)
  atomic_write_text(os.path.join(point_dir, "error.txt"), traceback.format_exc())
  first = (str(e).splitlines() or [type(e).__name__])[0][:200]
  return first if isinstance(e, LcdError) else f"{type(e).__name__}: {first}"


def _point_metrics(point_dir: str) -> dict:
  m = _read_json(os.path.join(point_dir, "val_metrics.json"))
  out = {}
  if m:
    out.update({k: m["protocol"][k] for k in ("r_at_1", "r_at_100p", "ap")})
    out.update({f"pair_{k}": m["pairs"][k] for k in ("accuracy", "f1", "roc_auc")})
  seconds = _read_json(os.path.join(point_dir, POINT_FILE)).get("seconds")
  if seconds is not None:
    out["train_seconds"] = seconds
  return out


def _reference_row(config, name: str) -> dict:
  """A baseline scored on the validation split of the sweep's data, uncentred like the points'
  own scores (training scores a model without centring each traversal on its own mean)."""
  ds = load_dataset(config.data, split="val")
  t0 = time.perf_counter()
  m = protocol.evaluate_similarity(baselines.make_baseline(name).similarity(ds, centre=False), ds)
  return {"name": f"baseline {name}", "overrides": {}, "status": "reference",
          "r_at_1": m["r_at_1"], "r_at_100p": m["r_at_100p"], "ap": m["ap"],
          "train_seconds": time.perf_counter() - t0}


# --------------------------------------------------------------------------- summary files

def _keys(results: list[dict]) -> list[str]:
  keys: list[str] = []
  for r in results:
    keys += [k for k in r["overrides"] if k not in keys]
  return keys


def _fmt(v) -> str:
  if v is None or (isinstance(v, float) and math.isnan(v)):
    return ""
  return f"{v:.4f}" if isinstance(v, float) else str(v)


def write_summary(workdir: str, results: list[dict], reference: list[dict], config_path: str,
                  plot: bool = True) -> None:
  """summary.csv (one row per point and baseline), summary.md (plus mean / std over seeds), summary.png."""
  keys = _keys(results)
  columns = ["name", *keys, "status", *METRICS, "train_seconds", "pretrain_seconds"]
  buf = io.StringIO()
  w = csv.writer(buf, lineterminator="\n")
  w.writerow(columns)
  for r in reference + results:
    w.writerow([_fmt(r["overrides"].get(c)) if c in keys else _fmt(r.get(c)) for c in columns])
  atomic_write_text(os.path.join(workdir, "summary.csv"), buf.getvalue())
  atomic_write_text(os.path.join(workdir, "summary.md"), _markdown(results, reference, keys, config_path))
  if plot and any(r.get("r_at_1") is not None for r in results):
    save_figure(_plot(results, reference, keys), os.path.join(workdir, "summary.png"))


def group_over_seeds(results: list[dict], keys: list[str]) -> list[dict]:
  """Mean and std of every metric over the points that differ only in `seed`."""
  groups: dict[tuple, list[dict]] = {}
  for r in results:
    if r.get("r_at_1") is None:
      continue
    groups.setdefault(tuple((k, str(r["overrides"].get(k))) for k in keys if k != "seed"), []).append(r)
  out = []
  for g, rs in groups.items():
    row = {"group": dict(g), "n": len(rs)}
    for m in (*METRICS, "train_seconds"):
      vals = [float(r[m]) for r in rs if r.get(m) is not None]
      if vals:
        mean = sum(vals) / len(vals)
        row[m] = mean
        row[m + "_std"] = math.sqrt(sum((v - mean) ** 2 for v in vals) / len(vals)) if len(vals) > 1 else 0.0
    out.append(row)
  return out


def _markdown(results, reference, keys, config_path) -> str:
  lines = [f"# Sweep `{config_path}`", "",
           "Validation split (PROTOCOL.md). Pair metrics: balanced pairs, threshold 0.5 (sigmoid head) "
           "or chosen on the same pairs (embedding heads).", ""]
  head = ["name", *keys, "status", *METRICS, "train s"]
  lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
  for r in reference + results:
    vals = [r["name"], *(_fmt(r["overrides"].get(k)) for k in keys), r.get("status", ""),
            *(_fmt(r.get(m)) for m in METRICS), _fmt(r.get("train_seconds"))]
    lines.append("| " + " | ".join(vals) + " |")
  grouped = group_over_seeds(results, keys)
  if any(g["n"] > 1 for g in grouped):
    gkeys = [k for k in keys if k != "seed"]
    lines += ["", "Mean ± std over seeds:", "", "| " + " | ".join([*gkeys, "n", *METRICS]) + " |",
              "|" + "---|" * (len(gkeys) + 1 + len(METRICS))]
    for g in grouped:
      cells = [g["group"][k] for k in gkeys] + [str(g["n"])]
      cells += [f"{g[m]:.4f} ± {g[m + '_std']:.4f}" if m in g else "" for m in METRICS]
      lines.append("| " + " | ".join(cells) + " |")
  pre = sorted({(r.get("overrides", {}).get("init"), r["pretrain_seconds"]) for r in results if "pretrain_seconds" in r})
  if pre:
    lines += ["", "Shared autoencoder pretraining: " + ", ".join(f"{s:.0f} s" for _, s in pre)
              + " (not included in the points' train s)."]
  return "\n".join(lines) + "\n"


def _plot(results, reference, keys):
  # A bare Figure, not pyplot: no backend switch under a notebook's inline plots, nothing left open.
  from matplotlib.figure import Figure
  grouped = group_over_seeds(results, keys)
  gkeys = [k for k in keys if k != "seed"]
  # x axis: the first key (e.g. loss); bars: the keys that vary within an x value (e.g. init),
  # not those that follow from it (the head and margin of a loss)
  xkey = gkeys[0] if gkeys else None
  rest = [k for k in gkeys[1:]
          if any(len({g["group"][k] for g in grouped if g["group"][xkey] == x}) > 1
                 for x in {g["group"][xkey] for g in grouped})]
  xs = list(dict.fromkeys(g["group"].get(xkey, "") for g in grouped))
  series = list(dict.fromkeys(tuple(g["group"][k] for k in rest) for g in grouped))
  shown = ("r_at_1", "ap", "pair_f1", "pair_roc_auc")
  fig = Figure(figsize=(4.2 * len(shown), 3.6))
  axes = fig.subplots(1, len(shown))
  width = 0.8 / max(len(series), 1)
  for ax, m in zip(axes, shown):
    for s_i, s in enumerate(series):
      vals, errs = [], []
      for x in xs:
        g = next((g for g in grouped if g["group"].get(xkey, "") == x
                  and tuple(g["group"][k] for k in rest) == s), None)
        vals.append(g.get(m, np.nan) if g else np.nan)
        errs.append(g.get(m + "_std", 0.0) if g else 0.0)
      label = ", ".join(f"{k.split('.')[-1]}={v}" for k, v in zip(rest, s)) or None
      ax.bar(np.arange(len(xs)) + (s_i - (len(series) - 1) / 2) * width, vals, width, yerr=errs,
             capsize=3, label=label)
    for r_i, r in enumerate(reference):
      if r.get(m) is not None:
        ax.axhline(r[m], color=f"C{len(series) + r_i}", ls="--", lw=1, label=r["name"])
    ax.set_xticks(np.arange(len(xs)))
    ax.set_xticklabels([str(x) for x in xs])
    ax.set_title(m)
    ax.set_ylim(0, 1)
    if xkey:
      ax.set_xlabel(xkey)
  handles, labels = axes[0].get_legend_handles_labels()
  if handles:
    fig.tight_layout(rect=(0, 0.1, 1, 1))
    fig.legend(handles, labels, loc="lower center", ncol=min(len(labels), 4))
  else:
    fig.tight_layout()
  return fig


def read_summary(path: str) -> list[dict]:
  """Rows of a summary.csv (numbers parsed), e.g. for the loss-comparison notebook."""
  require(os.path.isfile(path), f"{path}: no sweep summary here; run `lcd sweep --config ... --workdir DIR` first")
  with open(path, newline="") as f:
    rows = list(csv.DictReader(f))
  for r in rows:
    for k, v in r.items():
      try:
        r[k] = float(v) if v not in ("", None) else None
      except ValueError:
        pass
  return rows
