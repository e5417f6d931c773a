"""Seed 001's Table I for our models: detection accuracy (and PROTOCOL.md metrics) over an alpha x gamma grid.

The frames are masked and encoded once; each grid point streams the cached
features through a fresh detector (key frames depend on beta only, so every
point sees the same Data(H)). `markdown_tables(rows)` prints the tables.
"""

from __future__ import annotations

import numpy as np
from tqdm import tqdm

from lcd_jax.data.dataset import CROSS_TRAVERSAL
from lcd_jax.detector import masking
from lcd_jax.detector.detector import LoopDetector
from lcd_jax.detector.evaluate import encode_frames, evaluate_result, process_sequence, single_stage
from lcd_jax.errors import require
from lcd_jax.eval.protocol import effective_exclude


def run_sweep(model, dataset, config, points: list[dict], *, exclude: int | None = None,
              calibration=None, centre_on_map: bool = True, progress: bool = True) -> dict:
  """{"rows": [metrics of each point + its overrides], "single_stage": metrics of the plain argmax search}.
  centre_on_map: as in `process_sequence` (cross-traversal data)."""
  require(len(points) > 0, "the sweep config's get_sweep() returned no points")
  require(dataset.gt is not None, f"{dataset.name}: a sweep needs ground truth")
  cross = dataset.protocol == CROSS_TRAVERSAL
  config = config.copy_and_resolve_references()
  if not cross:
    config.exclude = effective_exclude(dataset, exclude)
  base = LoopDetector(config, model)
  if calibration is not None and config.center == "mean":
    base.calibrate(calibration)
  feats = encode_frames(base, dataset.frames)
  qfeats = None
  if cross:
    base.masker.reset()
    qfeats = encode_frames(base, dataset.queries)
  rows = []
  for point in tqdm(points, desc="sweep", unit="point", disable=not progress):
    point_config = config.copy_and_resolve_references()
    for k, v in point.items():
      _set(point_config, k, v)
    det = LoopDetector(point_config, base.encoder, masker=base.masker)
    require(det.params.shift == base.params.shift,
            f"sweep point {point}: the frames are encoded once, with the base config's shift search "
            f"(mode, shift_steps, shift_fraction); vary them in separate sweeps")
    if base.center is not None:
      det.set_center(*base.center)
    r = process_sequence(det, features=feats, query_features=qfeats, centre_on_map=centre_on_map, progress=False)
    center = det.center
    m = evaluate_result(r, dataset, exclude=int(config.exclude))
    rows.append({**point, **m})
  ex = None if cross else int(config.exclude)
  single = {}
  for name in ("low", "high"):
    db, q = getattr(feats, name), None if qfeats is None else getattr(qfeats, name)
    single[f"raw_{name}"] = single_stage(db, dataset, low_q=q, exclude=ex)
    if center is not None:   # the detector's mean (calibration, warm-up or, across traversals, the map's), for both sides
      mu = center[0] if name == "low" else center[1]
      c = lambda z: None if z is None else (z - mu) / np.linalg.norm(z - mu, axis=1, keepdims=True)
      single[f"centred_{name}"] = single_stage(c(db), dataset, low_q=c(q), exclude=ex)
  return {"rows": rows, "single_stage": single, "n_keyframes": rows[0]["n_keyframes"],
          "n_frames": int(len(feats.low)), "beta": float(config.beta), "exclude": int(config.exclude)}


def _set(config, dotted: str, value) -> None:
  *parents, leaf = dotted.split(".")
  node = config
  for p in parents:
    node = node[p]
  require(leaf in node, f"sweep point sets unknown detector field {dotted!r}")
  node[leaf] = type(node[leaf])(value) if isinstance(node[leaf], (int, float)) and not isinstance(value, bool) else value


def _grid(rows, value: str, fmt: str) -> str:
  alphas = sorted({r["alpha"] for r in rows})
  gammas = sorted({r["gamma"] for r in rows})
  cell = {(r["alpha"], r["gamma"]): r[value] for r in rows}
  lines = ["| alpha \\ gamma | " + " | ".join(f"{g:g}" for g in gammas) + " |",
           "|---|" + "---|" * len(gammas)]
  best = max(cell.values())
  for a in alphas:
    vals = []
    for g in gammas:
      v = cell.get((a, g))
      s = "" if v is None else format(v, fmt)
      vals.append(f"**{s}**" if v is not None and v == best else s)
    lines.append(f"| {a:g} | " + " | ".join(vals) + " |")
  return "\n".join(lines)


def markdown_tables(result: dict, title: str = "") -> str:
  """Table I layout (rows alpha, columns gamma) for accuracy, then a long table of every metric."""
  rows = result["rows"]
  out = []
  if title:
    out.append(f"### {title}\n")
  out.append(f"Detection accuracy (seed 001, Table I layout); beta={result['beta']:g}, "
             f"{result['n_keyframes']} key frames of {result['n_frames']} frames, best in bold.\n")
  out.append(_grid(rows, "accuracy", ".4f"))
  out.append("\nAP of the reported loops (PROTOCOL.md):\n")
  out.append(_grid(rows, "reported_ap", ".4f"))
  out.append("\nR@1 / R@100P / AP rank every query's best match; \"reported\" counts only the loops reported.\n")
  out.append("| alpha | gamma | accuracy | precision | recall | R@1 | R@100P | AP | R@100P (reported) | AP (reported) "
             "| declared | search ms/query |")
  out.append("|---|---|---|---|---|---|---|---|---|---|---|---|")
  for r in sorted(rows, key=lambda r: (r["alpha"], r["gamma"])):
    out.append(f"| {r['alpha']:g} | {r['gamma']:g} | {r['accuracy']:.4f} | {r['precision']:.4f} | "
               f"{r['recall']:.4f} | {r['r_at_1']:.4f} | {r['r_at_100p']:.4f} | {r['ap']:.4f} | "
               f"{r['reported_r_at_100p']:.4f} | {r['reported_ap']:.4f} | {r['n_declared']} | {r['ms_per_query']:.3f} |")
  out.append("\nSingle-stage search of the same model (argmax over every allowed frame, PROTOCOL.md):\n")
  out.append("| features | R@1 | R@100P | AP | queries |")
  out.append("|---|---|---|---|---|")
  for name, s in result["single_stage"].items():
    out.append(f"| {name} | {s['r_at_1']:.4f} | {s['r_at_100p']:.4f} | {s['ap']:.4f} | {s['n_queries']} |")
  return "\n".join(out) + "\n"


def points_from_grid(alphas, gammas) -> list[dict]:
  return [{"alpha": float(a), "gamma": float(g)} for a in alphas for g in gammas]




def masking_ablation(model, dataset, config, maskers: dict, *, exclude: int | None = None,
                     calibration=None, progress: bool = True) -> dict:
  """The detector (config's thresholds) and the single-stage search with each masker.

  maskers: name -> masker object (masking.NoMasker(), MotionMasker(), SegmenterMasker(...),
  LabelMasker(labels)). Every row uses the same centring mean (from the unmasked
  `calibration` frames, or the unmasked stream's warm-up), so rows differ only by masking.
  """
  require(dataset.gt is not None, f"{dataset.name}: the ablation needs ground truth")
  require(dataset.protocol != CROSS_TRAVERSAL, f"{dataset.name}: the masking ablation is for in-sequence data")
  config = config.copy_and_resolve_references()
  config.exclude = effective_exclude(dataset, exclude)
  base = LoopDetector(config, model, masker=masking.NoMasker())
  if calibration is not None:
    base.calibrate(calibration)
  else:
    low, high = base.encoder.many(dataset.frames[:int(config.center_frames)])
    base.set_center(low.mean(0), high.mean(0))
  mu_low, mu_high = base.center
  rows = []
  for name, masker in tqdm(maskers.items(), desc="ablation", unit="mask", disable=not progress):
    det = LoopDetector(config, base.encoder, masker=masker)
    det.set_center(mu_low, mu_high)
    feats = encode_frames(det, dataset.frames)
    r = process_sequence(det, features=feats, progress=False)
    m = evaluate_result(r, dataset, exclude=int(config.exclude))
    c = lambda z, mu: (z - mu) / np.linalg.norm(z - mu, axis=1, keepdims=True)
    m["single_low"] = single_stage(c(feats.low, mu_low), dataset, exclude=int(config.exclude))
    m["single_high"] = single_stage(c(feats.high, mu_high), dataset, exclude=int(config.exclude))
    rows.append({"mask": name, **m})
  return {"rows": rows, "alpha": float(config.alpha), "beta": float(config.beta), "gamma": float(config.gamma),
          "exclude": int(config.exclude), "n_frames": int(dataset.n_frames)}


def ablation_table(result: dict, title: str = "") -> str:
  out = [f"### {title}\n"] if title else []
  out.append(f"Masking ablation; detector alpha={result['alpha']:g}, beta={result['beta']:g}, "
             f"gamma={result['gamma']:g}, exclusion window {result['exclude']}.\n")
  out.append("| mask | accuracy | precision | recall | R@1 | AP | R@1 (reported) | AP (reported) | key frames "
             "| single-stage low R@1 / AP | single-stage high R@1 / AP |")
  out.append("|---|---|---|---|---|---|---|---|---|---|---|")
  for r in result["rows"]:
    sl, sh = r["single_low"], r["single_high"]
    out.append(f"| {r['mask']} | {r['accuracy']:.4f} | {r['precision']:.4f} | {r['recall']:.4f} | "
               f"{r['r_at_1']:.4f} | {r['ap']:.4f} | {r['reported_r_at_1']:.4f} | {r['reported_ap']:.4f} | "
               f"{r['n_keyframes']} | {sl['r_at_1']:.4f} / {sl['ap']:.4f} | {sh['r_at_1']:.4f} / {sh['ap']:.4f} |")
  return "\n".join(out) + "\n"


__all__ = ["run_sweep", "markdown_tables", "points_from_grid", "masking_ablation", "ablation_table"]
