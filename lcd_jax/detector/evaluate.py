"""Running the detector over a whole sequence, and scoring it with PROTOCOL.md's metrics.

`run_sequence(detector, frames)` -> (candidates_N, scores_N), the form of
`lcd_jax.eval.protocol.evaluate_candidates` (-1 = no loop reported).

Two ways to stream: `online=True` calls `add` / `insert` / `query` frame by
frame (batch-1 encoding, the robot's view, timed per query); the default
precomputes the masked frames and their features in batches, then streams the
features (same decisions, much faster: used by sweeps and tests).

Cross-traversal data (Nordland): the database traversal is inserted into the
map first, then every query frame is looked up (no exclusion window).
"""

from __future__ import annotations

import dataclasses
import functools
import time

import numpy as np
from tqdm import tqdm

from lcd_jax.data import mixture
from lcd_jax.data.dataset import IN_SEQUENCE
from lcd_jax.detector import masking
from lcd_jax.errors import require
from lcd_jax.eval.baselines import MEAN_PRIOR_FRAMES
from lcd_jax.eval.protocol import evaluate_candidates, evaluate_similarity, true_positive_mask


@dataclasses.dataclass
class SequenceResult:
  candidates: np.ndarray      # (M,) reported match (frame index) per query, -1 = none
  scores: np.ndarray          # (M,) its Data(L) score (-inf where none)
  raw_candidates: np.ndarray  # (M,) best match of the open ranges before gamma / consistency, -1 = no range
  raw_scores: np.ndarray
  verified: np.ndarray        # (M,) int8: 1 / 0 geometric verdict, -1 not checked or no loop
  ms_per_query: float         # median wall time per query (see `online`)
  n_keyframes: int
  n_frames: int
  sequence: int = 0           # mode sequence: the trajectory length of the last query


@dataclasses.dataclass
class Features:
  """Masked frames and their features, computed once (e.g. for a sweep)."""
  images: np.ndarray | None   # (N, H, W) masked frames (kept only for geometric verification)
  low: np.ndarray
  high: np.ndarray
  shifted_low: np.ndarray | None = None   # (N, K, D) the frames slid sideways (shift search), None when off

  def shifted(self, i: int) -> np.ndarray | None:
    return None if self.shifted_low is None else self.shifted_low[i]


def calibration_frames(model, spec: str = "train", n: int = 512) -> np.ndarray | None:
  """Frames for `LoopDetector.calibrate`: "train" = the model's own training data (its config's
  data and split), "none" = None (the detector then centres on its warm-up frames), else a
  dataset spec. At most `n` frames, evenly spaced (both traversals for cross-traversal data)."""
  if spec == "none":
    return None
  size = tuple(int(v) for v in model.config.model.input_size)
  if spec == "train":
    return _evenly_spaced(str(model.config.data), str(model.config.split), size, n)
  return _evenly_spaced(spec, None, size, n)


@functools.lru_cache(maxsize=4)
def _evenly_spaced(data: str, split: str | None, size: tuple, n: int) -> np.ndarray:
  """`calibration_frames`, read-only and loaded once: the same frames learn the word vocabulary,
  calibrate the threshold and centre the features (nine procedural worlds render in ~9 s)."""
  images = mixture.all_images(data, size) if split is None else mixture.all_images(data, size, split=split)
  idx = np.unique(np.linspace(0, len(images) - 1, min(n, len(images))).astype(int))
  frames = images[idx]
  frames.flags.writeable = False
  return frames


def encode_frames(detector, frames: np.ndarray, *, keep_images: bool | None = None,
                  progress: bool = False) -> Features:
  """Masks (with the detector's masker, in stream order) and encodes frames in batches."""
  frames = np.asarray(frames)
  require(frames.ndim == 3 and len(frames) > 0, f"expected a non-empty (N, H, W) sequence, got shape {frames.shape}")
  masked, _ = masking.apply_masking(frames, detector.masker, detector.config.fill, progress=progress)
  low, high = detector.encoder.many(masked)
  keep = detector.config.geometric.enabled if keep_images is None else keep_images
  return Features(masked if keep else None, low, high, detector.encoder.many_shifted(masked, detector.params.shift))


def process_sequence(detector, frames=None, queries=None, *, features: Features | None = None,
                     query_features: Features | None = None, online: bool = False, centre_on_map: bool = True,
                     progress: bool = True) -> SequenceResult:
  """Streams a sequence (and, for cross-traversal data, then its queries) through `detector`.

  The detector must be empty (a fresh one). In-sequence: every frame is `add`ed
  (queried, then inserted) with t = its index. Cross-traversal: `frames` are
  inserted, then each of `queries` is looked up; candidates index `frames`. There, with
  `centre_on_map` and center = mean, the map is centred on its own frames' mean (the queries on
  theirs, `state.query_mean`), as `lcd eval` centres each traversal.
  """
  require(len(detector) == 0, "run_sequence needs an empty detector (a fresh LoopDetector or .reset())")
  cross = queries is not None or query_features is not None
  if online:
    require(frames is not None, "online=True streams images: pass frames")
  elif features is None:
    features = encode_frames(detector, frames, progress=False)
  if cross and not online and query_features is None:
    # Queries are a stream of their own: the motion masker must not carry the last database frame over.
    detector.masker.reset()
    query_features = encode_frames(detector, queries)
  n_db = len(frames) if online else len(features.low)
  n_q = (len(queries) if online else len(query_features.low)) if cross else n_db
  # With fewer frames than the mean's prior in all, a map's own mean is mostly those frames (as in lcd eval).
  if cross and centre_on_map and detector.config.center == "mean" and n_db + n_q > MEAN_PRIOR_FRAMES:
    if online:
      detector.calibrate(frames)
    else:
      detector.set_center(features.low.mean(0), features.high.mean(0))
  cand = np.full(n_q, -1, np.int64)
  score = np.full(n_q, -np.inf)
  raw_c = np.full(n_q, -1, np.int64)
  raw_s = np.full(n_q, -np.inf)
  verified = np.full(n_q, -1, np.int8)
  times, length = [], 0

  def record(i, lk):
    nonlocal length
    raw_c[i], raw_s[i], length = lk.match, lk.score, lk.sequence
    if lk.detection is not None:
      cand[i], score[i] = lk.match, lk.detection.score
      if lk.detection.verified is not None:
        verified[i] = int(lk.detection.verified)

  def image_of(f, i):
    return None if f is None or f.images is None else f.images[i]

  bar = tqdm(total=n_db + (n_q if cross else 0), desc="detect", unit="frame", disable=not progress,
             dynamic_ncols=True)
  try:
    for i in range(n_db):
      if online:
        t0 = time.perf_counter()
        if cross:
          detector.insert(frames[i], t=i)
        else:
          lk = _online_add(detector, frames[i], i)
          times.append(time.perf_counter() - t0)
          record(i, lk)
      elif cross:
        detector.insert_features(features.low[i], features.high[i], t=i, image=image_of(features, i))
      else:
        t0 = time.perf_counter()
        lk = detector.add_features(features.low[i], features.high[i], t=i, image=image_of(features, i),
                                   shifted_low=features.shifted(i))
        times.append(time.perf_counter() - t0)
        record(i, lk)
      bar.update(1)
    if cross:
      detector.masker.reset()
      for i in range(n_q):
        t0 = time.perf_counter()
        if online:
          lk = _online_query(detector, queries[i], i)
        else:
          lk = detector.query_features(query_features.low[i], query_features.high[i],
                                       image=image_of(query_features, i), query_t=i,
                                       shifted_low=query_features.shifted(i))
        times.append(time.perf_counter() - t0)
        record(i, lk)
        bar.update(1)
  finally:
    bar.close()
  return SequenceResult(cand, score, raw_c, raw_s, verified,
                        float(np.median(times) * 1e3) if times else float("nan"), detector.n_keyframes, n_db,
                        length)


def _online_add(detector, image, t):
  image = detector.prepare_frame(np.asarray(image))
  low, high = detector.encoder.one(image)
  return detector.add_features(low, high, t, image=image, shifted_low=detector.shifted_descriptors(image))


def _online_query(detector, image, t):
  image = detector.prepare_frame(np.asarray(image))
  low, high = detector.encoder.one(image)
  return detector.query_features(low, high, image=image, query_t=t, shifted_low=detector.shifted_descriptors(image))


def resume_stream(detector, dataset, *, progress: bool = True) -> list[tuple]:
  """Streams a dataset into a detector that already holds a map (`LoopDetector.load`): in-sequence
  frames continue the map's frame ids; cross-traversal data only queries it (the map is the
  database). Returns the reported loops as (query, match id, score, verified: 1 / 0 / -1 unknown)."""
  rows = []
  as_row = lambda q, d: (q, d.match, d.score, -1 if d.verified is None else int(d.verified))
  if dataset.queries is not None:
    detector.masker.reset()
    detector.new_query_traversal()   # these queries are a traversal of their own, not the saved one's
    for i, frame in enumerate(tqdm(dataset.queries, desc="detect", unit="frame", disable=not progress)):
      d = detector.query(frame)
      if d is not None:
        rows.append(as_row(i, d))
    return rows
  ids = detector.frame_ids
  t0 = int(ids[-1]) + 1 if len(ids) else 0
  for i, frame in enumerate(tqdm(dataset.frames, desc="detect", unit="frame", disable=not progress)):
    d = detector.add(frame, t0 + i)
    if d is not None:
      rows.append(as_row(d.query, d))
  return rows


def run_sequence(detector, frames, queries=None, *, gate: bool = True, **kwargs):
  """(candidates_M, scores_M) for `evaluate_candidates`.

  gate=True: the reported loops (alpha, gamma, consistency). gate=False: the
  best Data(L) match of the ranges opened by alpha, before gamma and
  consistency, so a threshold sweep over its scores plays gamma's role."""
  r = process_sequence(detector, frames, queries, **kwargs)
  return (r.candidates, r.scores) if gate else (r.raw_candidates, r.raw_scores)


def gated_accuracy(candidates, gt, *, in_sequence: bool, exclude: int, tolerance: int) -> dict:
  """Seed 001's "loop closure detection accuracy" at the detector's own gates.

  A query (in-sequence: every frame i >= exclude, which has an allowed frame)
  is correct when it reports a true loop (TP per PROTOCOL.md), or reports
  nothing and has no loop in its ground-truth row. Also precision / recall of
  the reported loops (the operating point the thresholds pick).
  """
  gt = np.asarray(gt, bool)
  if in_sequence:
    gt = np.tril(gt, -1)
  m = gt.shape[0]
  cand = np.asarray(candidates, np.int64)
  tp = true_positive_mask(cand, gt, tolerance)
  declared = cand >= 0
  positive = gt.any(axis=1)
  rows = np.arange(m) >= (exclude if in_sequence else 0)
  correct = (declared & tp) | (~declared & ~positive)
  n_decl, n_tp, n_pos = int(declared.sum()), int(tp.sum()), int(positive.sum())
  return {"accuracy": float(correct[rows].mean()) if rows.any() else 0.0,
          "precision": n_tp / n_decl if n_decl else 0.0,
          "recall": n_tp / n_pos if n_pos else 0.0,
          "n_declared": n_decl, "n_true_positives": n_tp}


def evaluate_result(result: SequenceResult, dataset, *, exclude: int, tolerance: int | None = None,
                    curve: bool = False) -> dict:
  """PROTOCOL.md metrics of the detector, plus its operating point.

  r_at_1 / r_at_100p / ap rank every query's best match by its score (PROTOCOL.md's threshold
  sweep; in two_tier / single mode the match before gamma and consistency, so the sweep plays
  gamma's role). reported_*, precision, recall, accuracy and n_declared describe the loops the
  detector reports at its own thresholds. curve=True adds `ranking`: the sweep's PR curve (arrays)
  and its highest-scoring false alarms (`first_false`, protocol.evaluate_candidates).
  """
  require(dataset.gt is not None, f"{dataset.name}: no ground truth, so nothing can be scored")
  in_seq = dataset.protocol == IN_SEQUENCE
  tol = (dataset.tolerance if tolerance is None else int(tolerance)) if in_seq else 0
  ranking = evaluate_candidates(result.raw_candidates, result.raw_scores, dataset.gt, in_sequence=in_seq,
                                tolerance=tol)
  reported = evaluate_candidates(result.candidates, result.scores, dataset.gt, in_sequence=in_seq, tolerance=tol)
  out = {k: ranking[k] for k in ("r_at_1", "r_at_100p", "ap", "n_queries", "n_frames")}
  out.update(gated_accuracy(result.candidates, dataset.gt, in_sequence=in_seq, exclude=exclude, tolerance=tol))
  out.update({"reported_r_at_1": reported["r_at_1"], "reported_r_at_100p": reported["r_at_100p"],
              "reported_ap": reported["ap"], "ms_per_query": result.ms_per_query,
              "n_keyframes": result.n_keyframes, "exclude": exclude if in_seq else 0, "tolerance": tol,
              "sequence": result.sequence})
  if curve:
    out["ranking"] = ranking
  return out


def metrics_row(metrics: dict, detector) -> dict:
  """The `detector` row of an eval JSON (PROTOCOL.md's keys first, then the operating point and,
  when `metrics` holds the ranking (evaluate_result(curve=True)), its first false alarms)."""
  row = {"method": "detector", **{k: round(float(metrics[k]), 6) for k in ("r_at_1", "r_at_100p", "ap")},
         "n_queries": int(metrics["n_queries"]), "ms_per_query": round(float(metrics["ms_per_query"]), 4),
         "threshold": round(float(detector.config.threshold), 4), "sequence": int(metrics["sequence"])}
  row.update({k: round(float(metrics[k]), 6) for k in ("precision", "recall", "accuracy", "reported_r_at_1",
                                                        "reported_r_at_100p", "reported_ap")})
  row.update(n_declared=int(metrics["n_declared"]), n_keyframes=int(metrics["n_keyframes"]))
  if "ranking" in metrics:   # its first false alarms (query, matched map frame, score): where R@100P stops
    row["first_false_alarms"] = [{**f, "score": round(f["score"], 4)} for f in metrics["ranking"]["first_false"]]
  if detector.n_words:   # the word row's weight at the end of the stream, and the agreement that set it
    s = detector.state
    cross = s.query_agreement[1] > 0
    row.update(words_weight=round(detector.word_weight(in_sequence=not cross), 4),
               words_agreement=list(s.query_agreement if cross else s.agreement))
  return row


def single_stage(low_db: np.ndarray, dataset, *, low_q: np.ndarray | None = None, exclude: int | None = None) -> dict:
  """The same model without the detector: argmax over the full Data(L) similarity (PROTOCOL.md's `model` row)."""
  q = low_db if low_q is None else low_q
  S = q @ low_db.T
  out = evaluate_similarity(S, dataset, exclude=exclude)
  return {k: out[k] for k in ("r_at_1", "r_at_100p", "ap", "n_queries", "n_frames")}
