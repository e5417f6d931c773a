"""`evaluate(dataset, methods)`: similarity -> PROTOCOL.md metrics -> one row per method.

The CLI (`lcd eval`), the demo and the sweep runner all call this.
A method is a `Method` (similarity function + optional per-query timer) or a
plain callable `similarity_fn(dataset) -> S`, whose row then has
`ms_per_query = None` (not measured).
"""

from __future__ import annotations

import dataclasses
import sys
import time
from typing import Callable

import numpy as np

from lcd_jax import geometry, io_utils, local_match
from lcd_jax.data.dataset import IN_SEQUENCE, Dataset
from lcd_jax.errors import require
from lcd_jax.eval import baselines as baselines_lib
from lcd_jax.eval import protocol, sequence, shifts

DEFAULT_TIMING_QUERIES = 200
PLOT_MAX_SIDE = 800  # similarity matrices are kept for plots at most this many pixels a side


@dataclasses.dataclass
class Method:
  name: str
  similarity: Callable[[Dataset], np.ndarray]
  # query_timer(dataset) prepares the database and returns step(i): one query's
  # descriptor + search; None when the method cannot be timed per query.
  query_timer: Callable[[Dataset], Callable[[int], object]] | None = None
  sequential: bool = False   # already matches sequences (SeqSLAM): `Stages.seq` is not applied again
  # against(dataset) describes the database once and returns images -> S of those query images
  # (shift search's shifted copies); None: `similarity` of a dataset with those queries.
  against: Callable[[Dataset], Callable[[np.ndarray], np.ndarray]] | None = None


def baseline_method(name: str, **kwargs) -> Method:
  b = baselines_lib.make_baseline(name, **kwargs)
  return Method(name, b.similarity, b.query_timer, sequential=b.sequential, against=b.against)


def model_method(model, name: str = "model", batch_size: int = 256) -> Method:
  """A trained model (`lcd_jax.api.Model`): S = model.similarity(describe(queries), describe(db)).

  Across traversals each traversal's descriptors are centred on their own mean and re-normalised
  first (`baselines.traversal_means`), unless the model compares them with a learned pair head
  (concat) or a learned metric (mahalanobis). Real-data model, held-out fifths, R@1: Nordland 0.565 -> 0.597, SPED 0.744 -> 0.777."""
  module = getattr(model, "module", None)
  centre = getattr(module, "head", None) != "concat" and getattr(module, "distance", "cosine") != "mahalanobis"

  def describe(images) -> np.ndarray:
    return np.asarray(model.describe(images, batch_size=batch_size), np.float32)

  def traversals(ds: Dataset, z_q: np.ndarray | None = None):
    return baselines_lib.centred_traversals(describe, ds, centre, z_q)

  def compare(z_q, z_db, mu_q) -> np.ndarray:
    return np.asarray(model.similarity(baselines_lib.centred_queries(z_q, mu_q), z_db), np.float32)

  def similarity(ds: Dataset) -> np.ndarray:
    if ds.queries is None:
      z = describe(ds.frames)
      return compare(z, z, None)
    z_q = describe(ds.queries)
    return compare(z_q, *traversals(ds, z_q))

  def against(ds: Dataset):
    z_db, mu_q = traversals(ds)   # shifted copies of a query are centred on the unshifted queries' mean
    return lambda images: compare(describe(images), z_db, mu_q)

  def query_timer(ds: Dataset):
    z_db, mu_q = traversals(ds)
    images = baselines_lib.query_images(ds)

    def step(i: int):  # batch 1: encode one image, compare with the whole database
      return compare(model.describe(images[i:i + 1], batch_size=1), z_db, mu_q)[0].argmax()
    return step

  return Method(name, similarity, query_timer, against=against)


def as_method(name: str, m) -> Method:
  if isinstance(m, Method):
    return m if m.name == name else dataclasses.replace(m, name=name)
  require(callable(m), f"method {name!r} must be a Method or a callable similarity_fn(dataset) -> S")
  return Method(name, m, None)


def time_per_query(step: Callable[[int], object], n_queries: int, sample: int | None = DEFAULT_TIMING_QUERIES,
                   warmup: int = 2) -> float:
  """Median wall time (ms) of step(i), after `warmup` untimed calls (compilation).

  sample: how many queries, evenly spaced over the sequence (None or 0: all).
  """
  idx = np.arange(n_queries)
  if sample and sample < n_queries:
    idx = np.unique(np.linspace(0, n_queries - 1, sample).round().astype(int))
  for i in idx[:warmup]:
    step(int(i))
  times = []
  for i in idx:
    t0 = time.perf_counter()
    step(int(i))
    times.append(time.perf_counter() - t0)
  return float(np.median(times) * 1000.0)


def _downsample_for_plot(S: np.ndarray, exclude: int | None = None, max_side: int = PLOT_MAX_SIDE) -> np.ndarray:
  """Block-max downsampling (thin diagonals stay visible); with `exclude`, entries a query may not
  use (j > i - exclude, in-sequence) are blanked (NaN)."""
  m, n = S.shape
  f = max(1, int(np.ceil(max(m, n) / max_side)))
  mb, nb = m // f, n // f
  out = np.empty((mb, nb), np.float32)
  cols = np.arange(nb * f)[None, :]
  for r in range(mb):
    block = np.array(S[r * f:(r + 1) * f, :nb * f], np.float32)
    if exclude is not None:
      rows = np.arange(r * f, (r + 1) * f)[:, None]
      block[cols > rows - exclude] = -np.inf
    out[r] = block.reshape(f, nb, f).max(axis=(0, 2))
  return np.where(np.isfinite(out), out, np.nan)


@dataclasses.dataclass
class EvalReport:
  summary: dict                     # exactly PROTOCOL.md's JSON
  metrics: dict[str, dict]          # per method: evaluate_similarity's output (PR curve, candidates, ...)
  similarity_preview: dict[str, np.ndarray]  # per method: S downsampled for plots


@dataclasses.dataclass(frozen=True)
class Stages:
  """What runs after a method's similarity: shift search (`shift` steps each way, eval/shifts.py; 0 =
  off), sequence matching (length > 1), each query's scores corrected for the number of frames it
  searched (`sequence.size_corrected_rows`, as the online detector does), and geometric re-ranking
  of each query's top `verify` candidates (0 = off): ORB inliers x `verify_weight` and, on in-sequence
  data, the local block check (local_match.py) x `local_weight`."""
  seq: int = 1
  verify: int = 0
  verify_weight: float = geometry.VERIFY_WEIGHT
  local_weight: float = local_match.LOCAL_WEIGHT
  size_correction: bool = True
  shift: int = 0

  @property
  def active(self) -> bool:
    return self.seq > 1 or self.verify > 0 or self.shift > 0

  def suffix(self) -> str:
    return ((f"+shift{self.shift}" if self.shift > 0 else "") + (f"+seq{self.seq}" if self.seq > 1 else "")
            + (f"+geo{self.verify}" if self.verify > 0 else ""))


def shift_searched(method: Method, dataset: Dataset, S_MxN: np.ndarray, steps: int,
                   exclude: int | None = None) -> np.ndarray:
  """S after shift search (eval/shifts.py): the method's similarity of each shifted copy of the
  queries with the unchanged database, combined with S."""
  params = shifts.ShiftParams(steps=steps)
  images = baselines_lib.query_images(dataset)
  allowed = None
  if dataset.protocol == IN_SEQUENCE:
    allowed = sequence.allowed_mask(*np.shape(S_MxN), protocol.effective_exclude(dataset, exclude))
  def with_queries(q):
    return method.similarity(dataclasses.replace(dataset, queries=q))

  of_queries = method.against(dataset) if method.against is not None else with_queries
  # A generator: one shifted matrix exists at a time.
  shifted = ((k, of_queries(x)) for k, x in shifts.shifted_copies(images, params))
  return shifts.combine(S_MxN, shifted, params.penalty, allowed)


def staged_result(S_MxN: np.ndarray, dataset: Dataset, stages: Stages, *, exclude: int | None = None,
                  tolerance: int | None = None, verbose: bool = True,
                  verifier: geometry.Verifier | None = None) -> tuple[dict, np.ndarray, str | None]:
  """PROTOCOL.md metrics of S after `stages` (sequence matching, then geometric re-ranking).

  verifier: ORB features and checked pairs of `dataset` shared with its other staged rows.
  Returns (metrics, the staged similarity, why verification was skipped or None)."""
  in_seq = dataset.protocol == IN_SEQUENCE
  w = protocol.effective_exclude(dataset, exclude) if in_seq else None
  Z = sequence.sequence_similarity(S_MxN, in_sequence=in_seq, exclude=w,
                                   params=sequence.SequenceParams(length=stages.seq))
  if stages.size_correction:
    Z = sequence.size_corrected_rows(Z)
  skipped = None
  if stages.verify > 0:
    ok, skipped = geometry.usable(dataset.image_size)
    if ok:
      # The local block check counts within one sequence only, as in the detector (local_match.py).
      cand, score, _ = geometry.rerank(Z, baselines_lib.query_images(dataset), dataset.frames, k=stages.verify,
                                       weight=stages.verify_weight, progress=verbose, verifier=verifier,
                                       local_weight=stages.local_weight if in_seq else 0.0)
      tol = (dataset.tolerance if tolerance is None else int(tolerance)) if in_seq else 0
      res = protocol.evaluate_candidates(cand, score, dataset.gt, in_sequence=in_seq, tolerance=tol)
      res.update(exclude=w or 0, tolerance=tol, candidates=cand, scores=score)
      return res, Z, None
    if verbose:
      print(f"eval: {dataset.name}: {skipped}", file=sys.stderr)
  return protocol.evaluate_similarity(Z, dataset, exclude=exclude, tolerance=tolerance), Z, skipped


def _row(name: str, res: dict, ms) -> dict:
  return {"method": name, "r_at_1": round(res["r_at_1"], 6), "r_at_100p": round(res["r_at_100p"], 6),
          "ap": round(res["ap"], 6), "n_queries": int(res["n_queries"]),
          "ms_per_query": None if ms is None else round(ms, 4)}


def evaluate(dataset: Dataset, methods: dict, *, exclude: int | None = None, tolerance: int | None = None,
             timing_queries: int | None = DEFAULT_TIMING_QUERIES, timing: bool = True,
             verbose: bool = True, stages: Stages = Stages(), staged_methods=None) -> EvalReport:
  """Evaluates every method on `dataset` per PROTOCOL.md.

  methods: {name: Method | similarity_fn}. exclude / tolerance override the
  dataset's (in-sequence only). timing_queries: queries timed for
  ms_per_query (evenly spaced; None or 0: all); timing=False skips timing.
  stages: with sequence matching and / or verification on, every method (or only those
  named in `staged_methods`) gets a second row, "<name>+seqL+geoK", scored after them.
  """
  require(len(methods) > 0, "nothing to evaluate: name --baselines and/or a --workdir")
  require(dataset.gt is not None,
          f"{dataset.name}: no ground truth, so nothing can be scored; pass gt=FILE in the dataset spec")
  if dataset.protocol == IN_SEQUENCE:
    protocol.require_longer_than_window(dataset.name, int(dataset.n_frames), protocol.effective_exclude(dataset, exclude))
  rows, metrics, previews = [], {}, {}
  n_q = len(baselines_lib.query_images(dataset))
  sequence_skipped = stages.seq > 1 and not dataset.ordered
  if sequence_skipped:
    print(f"eval: {dataset.name}: {sequence.UNORDERED}", file=sys.stderr)
  # One verifier, made by the first staged row: the rows re-rank the same frames, so each ORB feature
  # and each checked pair is computed once for all of them.
  verifier = None
  for name, m in methods.items():
    method = as_method(name, m)
    t0 = time.perf_counter()
    S = method.similarity(dataset)
    res = protocol.evaluate_similarity(S, dataset, exclude=exclude, tolerance=tolerance)
    ms = None
    if timing and method.query_timer is not None:
      ms = time_per_query(method.query_timer(dataset), n_q, timing_queries)
    if verbose:
      print(f"eval: {name}: R@1 {res['r_at_1']:.4f}  ({time.perf_counter() - t0:.1f} s)", file=sys.stderr)
    rows.append(_row(name, res, ms))
    metrics[name] = res
    in_seq_exclude = res["exclude"] if dataset.protocol == IN_SEQUENCE else None
    previews[name] = _downsample_for_plot(S, in_seq_exclude)
    own = dataclasses.replace(stages, seq=1) if method.sequential or not dataset.ordered else stages
    if own.active and (staged_methods is None or name in staged_methods):
      staged = name + own.suffix()
      t0 = time.perf_counter()
      if verifier is None and own.verify > 0:
        verifier = geometry.Verifier(baselines_lib.query_images(dataset), dataset.frames)
      if own.shift > 0:
        S = shift_searched(method, dataset, S, own.shift, exclude)
      res, Z, skipped = staged_result(S, dataset, own, exclude=exclude, tolerance=tolerance, verbose=verbose,
                                      verifier=verifier)
      if verbose:
        print(f"eval: {staged}: R@1 {res['r_at_1']:.4f}  ({time.perf_counter() - t0:.1f} s)", file=sys.stderr)
      rows.append({**_row(staged, res, None), **({"verify_skipped": skipped} if skipped else {})})
      metrics[staged] = res
      previews[staged] = _downsample_for_plot(np.where(np.isfinite(Z), Z, np.nan), in_seq_exclude)
      del Z
    del S
  summary = {"dataset": dataset.name, "protocol": dataset.protocol, "n_frames": int(dataset.n_frames),
             "rows": rows}
  if sequence_skipped:
    summary["sequence_skipped"] = sequence.UNORDERED
  if any(r["n_queries"] == 0 for r in rows):
    print(f"eval: warning: {dataset.name} has no query with a ground-truth match: recall-based "
          "metrics are 0 by convention", file=sys.stderr)
  return EvalReport(summary, metrics, previews)


def format_table(summary: dict) -> str:
  """The result rows as a fixed-width text table."""
  head = f"{'method':<14} {'R@1':>7} {'R@100P':>7} {'AP':>7} {'n_queries':>9} {'ms/query':>9}"
  lines = [f"{summary['dataset']}  ({summary['protocol']}, {summary['n_frames']} frames)", head, "-" * len(head)]
  for r in summary["rows"]:
    ms = "-" if r["ms_per_query"] is None else f"{r['ms_per_query']:.3f}"
    lines.append(f"{r['method']:<14} {r['r_at_1']:>7.4f} {r['r_at_100p']:>7.4f} {r['ap']:>7.4f} "
                 f"{r['n_queries']:>9d} {ms:>9}")
  return "\n".join(lines)


def write_outputs(report: EvalReport, dataset: Dataset, json_path: str) -> list[str]:
  """Writes JSON (atomically) and, beside it, <stem>_pr.png and <stem>_similarity.png."""
  import os

  from lcd_jax.eval import plots
  stem = os.path.splitext(json_path)[0]
  io_utils.atomic_write_json(json_path, report.summary)
  pr, sim = stem + "_pr.png", stem + "_similarity.png"
  io_utils.save_figure(plots.pr_curves(report), pr)
  io_utils.save_figure(plots.similarity_matrices(report, dataset), sim)
  return [json_path, pr, sim]
