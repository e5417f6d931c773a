"""Classic baselines, each mapping a `Dataset` to a similarity matrix.

Every baseline has `describe(images_NxHxW_uint8) -> D_NxF`, `compare(dq_MxF,
ddb_NxF) -> S_MxN` (higher = more similar), `similarity(dataset) -> S` (queries x
database; frames x frames for in-sequence data) and `query_timer(dataset)`,
which prepares the database and returns `step(i)`: the work of one query
(descriptor + comparison against the whole database), for `ms_per_query`.

- raw:       pixels, zero-mean, L2-normalised, cosine.
- patchnorm: SeqSLAM patch normalisation (8x8 patches to zero mean, unit std), cosine (metric="sad":
             as SeqSLAM compares them, S = -mean |a - b|).
- hog:       numpy HOG (9 unsigned orientations, 8x8 cells, 2x2 blocks, L2-Hys, as skimage), cosine.
- seqslam:   OpenSeqSLAM: patchnorm differences, local contrast enhancement along
             the database, sequence search over a velocity range.
- bow:       DBoW2-style ORB bag of words, TF-IDF, L1 score.

Images larger than a baseline's pixel budget are area-downsampled first
(aspect kept); Nordland's 64x32 frames are used as they are. Across traversals the cosine
baselines centre each traversal on its own mean (`traversal_means`; `centre=False`: as published).
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import sys
from functools import partial
from typing import Callable

import cv2
import numpy as np

from lcd_jax.data.dataset import CROSS_TRAVERSAL, IN_SEQUENCE, Dataset
from lcd_jax import local_match, words
from lcd_jax.errors import LcdError, require

DEFAULT_BASELINES = ("raw", "patchnorm", "hog", "seqslam")
ALL_BASELINES = ("raw", "patchnorm", "hog", "seqslam", "bow")


# --------------------------------------------------------------------------- helpers

def query_images(dataset: Dataset) -> np.ndarray:
  """The query images: the traversal for cross-traversal data, the frames themselves otherwise."""
  return dataset.frames if dataset.queries is None else dataset.queries


def fit_pixels(images: np.ndarray, max_pixels: int | None, multiple: int = 1) -> np.ndarray:
  """Area-downsamples (N, H, W) images to about max_pixels (aspect kept); crops to a multiple of `multiple`."""
  images = np.asarray(images)
  h, w = images.shape[1:]
  if max_pixels is not None and h * w > max_pixels:
    f = math.sqrt(max_pixels / (h * w))
    nh, nw = max(multiple, int(round(h * f))), max(multiple, int(round(w * f)))
    images = np.stack([cv2.resize(im, (nw, nh), interpolation=cv2.INTER_AREA) for im in images])
    h, w = nh, nw
  hc, wc = h - h % multiple, w - w % multiple
  require(hc > 0 and wc > 0, f"images of {h}x{w} pixels are smaller than one {multiple}x{multiple} patch")
  return images[:, :hc, :wc]


def l2_normalize(x_NxF: np.ndarray) -> np.ndarray:
  n = np.linalg.norm(x_NxF, axis=1, keepdims=True)
  return x_NxF / np.where(n > 0, n, 1.0)  # an all-zero descriptor stays zero: similarity 0 with everything


MEAN_PRIOR_FRAMES = 10   # see traversal_means


def traversal_means(z_db_NxF: np.ndarray, z_q_MxF: np.ndarray,
                    prior: int = MEAN_PRIOR_FRAMES) -> tuple[np.ndarray, np.ndarray]:
  """(database mean, query mean) that two traversals' descriptors are centred on before they are
  compared: what a condition (night, winter) adds to every frame alike is removed. Label-free.
  Each is its traversal's own mean shrunk towards the two traversals' pooled mean with the weight
  of `prior` frames, for a few frames' own mean is mostly those frames (two queries centred on
  theirs are each other's opposites). The real-data model on SPED val, 2 queries drawn 30 times:
  R@1 0.567 on their own mean, 0.733 shrunk, 0.683 uncentred; all 121: 0.777, 0.777, 0.744
  (experiments/2026-12-22_two_tier_key_frames_demo_and_test_time.md)."""
  z_db, z_q = np.asarray(z_db_NxF, np.float32), np.asarray(z_q_MxF, np.float32)
  n, m = len(z_db), len(z_q)
  require(n > 0 and m > 0, f"traversal_means: {n} database and {m} query descriptors; both need at least one")
  mu_db, mu_q = z_db.mean(axis=0), z_q.mean(axis=0)
  pooled = (n * mu_db + m * mu_q) / (n + m)
  return (n * mu_db + prior * pooled) / (n + prior), (m * mu_q + prior * pooled) / (m + prior)


def centred_traversals(describe: Callable, dataset: Dataset, centre: bool,
                       z_queries: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
  """(database descriptors as compared, the mean to centre query descriptors on, or None): across
  traversals and with `centre`, the database centred on its mean and the queries' mean
  (`traversal_means`). z_queries: the queries' descriptors, when already described."""
  db = describe(dataset.frames)
  # Fewer frames than the prior in all: both means are nearly the pooled one, and centring on it
  # would push the two sides apart (one frame against one: every score -1).
  if not (centre and dataset.protocol == CROSS_TRAVERSAL and len(db) + len(dataset.queries) > MEAN_PRIOR_FRAMES):
    return db, None
  z_q = describe(dataset.queries) if z_queries is None else z_queries
  mu_db, mu_q = traversal_means(db, z_q)
  return l2_normalize(np.asarray(db, np.float32) - mu_db), mu_q


def centred_queries(z_MxF: np.ndarray, mu: np.ndarray | None) -> np.ndarray:
  """Query descriptors centred on their traversal's mean (`centred_traversals`); as they are for None."""
  return z_MxF if mu is None else l2_normalize(np.asarray(z_MxF, np.float32) - mu)


def _l1_kernel():
  import jax
  import jax.numpy as jnp

  # Compute-bound (~10^10 operations on Nordland): compiled optimised even where a session turns
  # XLA's optimiser off for quick compiles, as the tests do (unoptimised it runs ~10x slower).
  @partial(jax.jit, compiler_options={"xla_backend_optimization_level": 3,
                                      "xla_llvm_disable_expensive_passes": False})
  def l1(a_CxP, bT_PxN):
    # Accumulate |a_p - b_p| one pixel at a time over a (C, N) tile: the inner
    # operation is a vectorised row over the database, and nothing C x N x P is
    # ever formed (2-5x faster on CPU than a broadcast-and-reduce).
    def body(p, acc):
      return acc + jnp.abs(a_CxP[:, p][:, None] - bT_PxN[p][None, :])
    acc = jnp.zeros((a_CxP.shape[0], bT_PxN.shape[1]), jnp.float32)
    return jax.lax.fori_loop(0, a_CxP.shape[1], body, acc, unroll=8)
  return l1


_L1 = None
_L1_MEMO: dict = {}  # the last result: patchnorm and seqslam share one difference matrix


def _digest(x: np.ndarray) -> tuple:
  return x.shape, hashlib.blake2b(np.ascontiguousarray(x).data, digest_size=16).hexdigest()


_BT_CACHE: dict = {}


def _transposed(b: np.ndarray) -> np.ndarray:
  """b.T, contiguous; the last one is kept, as per-query timing passes the same database every call."""
  key = (id(b), b.shape, b.__array_interface__["data"][0])
  if key not in _BT_CACHE:
    _BT_CACHE.clear()
    _BT_CACHE[key] = (b, np.ascontiguousarray(b.T))  # holding b keeps its id from being reused
  return _BT_CACHE[key][1]


def l1_distances(a_MxP: np.ndarray, b_NxP: np.ndarray, chunk: int = 256) -> np.ndarray:
  """All-pairs sum of absolute differences, (M, N) float32 (XLA on CPU: ~2-4 s for 2682^2 x 2048).

  The last full matrix is memoised (keyed by content) so that patchnorm and
  seqslam on the same data compute it once; treat the result as read-only.
  """
  global _L1
  if _L1 is None:
    _L1 = _l1_kernel()
  a = np.asarray(a_MxP, np.float32)
  b = np.asarray(b_NxP, np.float32)
  m = len(a)
  if m <= 4:  # single queries (timing): no padding, no memo
    return np.asarray(_L1(a, _transposed(b)))
  key = (_digest(a), _digest(b))
  if key in _L1_MEMO:
    return _L1_MEMO[key]
  bT = _transposed(b)
  out = np.empty((m, len(b)), np.float32)
  for lo in range(0, m, chunk):
    block = a[lo:lo + chunk]
    n_rows = len(block)
    if n_rows < chunk:  # pad so that one compiled shape serves every chunk
      block = np.concatenate([block, np.zeros((chunk - n_rows, a.shape[1]), np.float32)])
    out[lo:lo + n_rows] = np.asarray(_L1(block, bT))[:n_rows]
  out.setflags(write=False)
  _L1_MEMO.clear()
  _L1_MEMO[key] = out
  return out


class Baseline:
  """describe + compare; `similarity` and `query_timer` derive from them. Methods compared by
  cosine centre each traversal on its own mean across traversals (`traversal_means`)."""
  name = "baseline"
  sequential = False   # True for a sequence matcher itself (`lcd eval --seq` is not applied on top)

  def describe(self, images: np.ndarray) -> np.ndarray:
    raise NotImplementedError

  def compare(self, dq_MxF: np.ndarray, ddb_NxF: np.ndarray) -> np.ndarray:
    raise NotImplementedError

  @property
  def cosine(self) -> bool:
    return True

  def similarity(self, dataset: Dataset, *, centre: bool = True) -> np.ndarray:
    """S (queries x database); centre=False: the descriptors as published, also across traversals.
    (In-sequence shift search passes `queries` too: the protocol, not the queries, decides.)"""
    if dataset.queries is None:
      z = self.describe(dataset.frames)
      return self.compare(z, z).astype(np.float32, copy=False)
    z_q = self.describe(dataset.queries)
    db, mu = centred_traversals(self.describe, dataset, centre and self.cosine, z_q)
    return self.compare(centred_queries(z_q, mu), db).astype(np.float32, copy=False)

  def against(self, dataset: Dataset) -> Callable[[np.ndarray], np.ndarray]:
    """Describes the database once -> images -> S of those query images (shift search's copies),
    centred as `similarity` centres the queries (on the unshifted query traversal's mean)."""
    db, mu = centred_traversals(self.describe, dataset, self.cosine)
    return lambda images: self.compare(centred_queries(self.describe(images), mu), db).astype(np.float32,
                                                                                             copy=False)

  def query_timer(self, dataset: Dataset) -> Callable[[int], object]:
    of, images = Baseline.against(self, dataset), query_images(dataset)   # bow has no `against` of its own

    def step(i: int):
      return of(images[i:i + 1])[0].argmax()
    return step


# --------------------------------------------------------------------------- raw pixels

@dataclasses.dataclass
class RawPixels(Baseline):
  """Zero-mean cosine similarity of raw pixels."""
  max_pixels: int | None = 2048
  name: str = "raw"

  def describe(self, images):
    x = fit_pixels(images, self.max_pixels).reshape(len(images), -1).astype(np.float32)
    return l2_normalize(x - x.mean(axis=1, keepdims=True))

  def compare(self, dq, ddb):
    return dq @ ddb.T


# --------------------------------------------------------------------------- patch normalisation

def block_patch_normalize(images: np.ndarray, patch: int = 8) -> np.ndarray:
  """SeqSLAM patch normalisation: each patch x patch block to zero mean, unit std (flat blocks -> 0).

  (N, H, W) -> (N, H', W') float32, H' and W' cropped to multiples of `patch`.
  OpenSeqSLAM additionally rounds to integers (127 + round(z)); we keep the
  float values (that rounding only loses information).
  """
  x = np.asarray(images, np.float32)
  n, h, w = x.shape
  require(h >= patch and w >= patch, f"images of {h}x{w} are smaller than one {patch}x{patch} patch")
  h, w = h - h % patch, w - w % patch
  b = x[:, :h, :w].reshape(n, h // patch, patch, w // patch, patch)
  mean = b.mean(axis=(2, 4), keepdims=True)
  std = b.std(axis=(2, 4), keepdims=True, ddof=1)  # MATLAB's std, as OpenSeqSLAM
  z = np.where(std > 1e-6, (b - mean) / np.where(std > 1e-6, std, 1.0), 0.0)
  return z.reshape(n, h, w).astype(np.float32)


@dataclasses.dataclass
class PatchNorm(Baseline):
  """Patch-normalised pixels.

  metric="cosine" (default, its strongest setting): cosine similarity of the
  patch-normalised images. metric="sad": S = -mean |a - b| (SeqSLAM's difference,
  used inside `seqslam`; weaker alone, as it favours images with many flat
  patches, e.g. tunnels, which sit close to everything).
  """
  patch: int = 8
  max_pixels: int | None = 2048
  metric: str = "cosine"
  name: str = "patchnorm"

  def __post_init__(self):
    require(self.metric in ("sad", "cosine"), f"patchnorm metric must be sad or cosine, got {self.metric!r}")

  @property
  def cosine(self) -> bool:
    return self.metric == "cosine"

  def describe(self, images):
    pn = block_patch_normalize(fit_pixels(images, self.max_pixels, self.patch), self.patch)
    pn = pn.reshape(len(pn), -1)
    return l2_normalize(pn) if self.metric == "cosine" else pn

  def compare(self, dq, ddb):
    if self.metric == "cosine":
      return dq @ ddb.T
    return -l1_distances(dq, ddb) / dq.shape[1]


# --------------------------------------------------------------------------- HOG

def hog(images: np.ndarray, orientations: int = 9, cell: int = 8, block: int = 2,
        eps: float = 1e-5) -> np.ndarray:
  """HOG descriptors (N, F) like skimage.feature.hog(block_norm='L2-Hys'): every block of
  `local_match.hog_blocks`, flattened."""
  x = np.asarray(images, np.float32)
  return local_match.hog_blocks(x, orientations, cell, block, eps).reshape(len(x), -1)


@dataclasses.dataclass
class Hog(Baseline):
  """HOG (9 orientations, 8x8 cells, 2x2 blocks, L2-Hys), cosine similarity."""
  orientations: int = 9
  cell: int = 8
  block: int = 2
  max_pixels: int | None = 8192
  name: str = "hog"

  def describe(self, images):
    return l2_normalize(hog(fit_pixels(images, self.max_pixels), self.orientations, self.cell, self.block))

  def compare(self, dq, ddb):
    return dq @ ddb.T


# --------------------------------------------------------------------------- SeqSLAM

def enhance_contrast(D_MxN: np.ndarray, radius: int = 5) -> np.ndarray:
  """SeqSLAM's local contrast enhancement along the database axis.

  DD[q, d] = (D[q, d] - mean(D[q, w])) / std(D[q, w]), w = [d - radius, d + radius]
  clipped to the database (OpenSeqSLAM's R = 10 is radius 5; std as MATLAB, ddof 1).
  """
  D = np.asarray(D_MxN, np.float64)
  m, n = D.shape
  c1 = np.concatenate([np.zeros((m, 1)), np.cumsum(D, axis=1)], axis=1)
  c2 = np.concatenate([np.zeros((m, 1)), np.cumsum(D * D, axis=1)], axis=1)
  d = np.arange(n)
  lo, hi = np.maximum(d - radius, 0), np.minimum(d + radius + 1, n)
  cnt = (hi - lo).astype(np.float64)
  s1, s2 = c1[:, hi] - c1[:, lo], c2[:, hi] - c2[:, lo]
  mean = s1 / cnt
  var = np.maximum(s2 - cnt * mean * mean, 0.0) / np.maximum(cnt - 1, 1)
  std = np.sqrt(var)
  return ((D - mean) / np.where(std > 1e-9, std, np.inf)).astype(np.float32)


def _offset_patterns(steps: np.ndarray, velocities) -> list[np.ndarray]:
  """Distinct database offsets round(v * k) over the velocity range (duplicates add nothing)."""
  pats = {tuple(np.floor(v * steps + 0.5).astype(np.int64)) for v in velocities}
  return [np.asarray(p) for p in sorted(pats)]


@dataclasses.dataclass
class SeqSlam(Baseline):
  """OpenSeqSLAM-style sequence matching on patch-normalised differences.

  For query q and database frame d, a straight trajectory of `length` query
  frames (q + k) through database frames d + round(v k), v in `velocities`;
  cost = mean of the contrast-enhanced differences along it (a trajectory that
  leaves the database costs inf, as OpenSeqSLAM), minimised over v.
  causal=True uses k = -(length-1) .. 0 (past queries only: an online system;
  always so for in-sequence data); causal=False centres the window on q
  (OpenSeqSLAM; allowed for cross-traversal by PROTOCOL.md). A query without a
  full trajectory (the first length-1 queries when causal) gets no candidate,
  as in OpenSeqSLAM; partial=True instead cuts the trajectory to the queries
  that exist (short trajectories then give overconfident scores).
  score="cost": S = -min cost. score="ratio": each row is divided by its
  second-best cost outside +-window/2 of the best (OpenSeqSLAM's match ratio,
  on costs shifted to be positive), so the row's argmax is unchanged and its
  max is -(best / second best).
  """
  length: int = 10
  velocities: tuple = (0.8, 0.9, 1.0, 1.1, 1.25)
  contrast_radius: int = 5
  patch: int = 8
  max_pixels: int | None = 2048
  causal: bool | None = None      # None: causal for in-sequence data, centred for cross-traversal
  score: str = "cost"             # "cost" | "ratio"
  ratio_window: int = 10
  partial: bool = False
  name: str = "seqslam"
  sequential = True
  def __post_init__(self):
    require(self.score in ("cost", "ratio"), f"seqslam score must be cost or ratio, got {self.score!r}")
    require(self.length >= 1, f"seqslam length must be >= 1, got {self.length}")

  def _steps(self, dataset: Dataset) -> np.ndarray:
    causal = self.causal if dataset.protocol != IN_SEQUENCE else True
    if causal is None:
      causal = False
    if causal:
      return np.arange(-(self.length - 1), 1)
    return np.arange(self.length) - self.length // 2

  def describe(self, images):
    return PatchNorm(self.patch, self.max_pixels, metric="sad").describe(images)

  def differences(self, dataset: Dataset) -> np.ndarray:
    """Contrast-enhanced difference matrix DD (queries x database), shifted to be >= 0."""
    db = self.describe(dataset.frames)
    q = db if dataset.queries is None else self.describe(dataset.queries)
    D = l1_distances(q, db) / db.shape[1]
    return self._shift(enhance_contrast(D, self.contrast_radius))

  def _shift(self, DD):
    # z-scores over n samples are bounded by (n - 1) / sqrt(n): a constant shift
    # that makes every cost positive without looking at the data (OpenSeqSLAM
    # subtracts the global minimum, which needs the whole run).
    n = 2 * self.contrast_radius + 1
    return DD + np.float32((n - 1) / math.sqrt(n))

  def padded(self, DD_MxN: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """DD framed for the sequence search: +inf beside the database (a trajectory
    that leaves it), 0 above and below the queries (steps that do not exist)."""
    m, n = DD_MxN.shape
    o = max(int(np.abs(p).max()) for p in _offset_patterns(steps, self.velocities))
    lp = int(np.abs(steps).max())
    P = np.zeros((m + 2 * lp, n + 2 * o), np.float32)
    P[lp:lp + m] = np.inf
    P[lp:lp + m, o:o + n] = DD_MxN
    return P

  def sequence_costs(self, P: np.ndarray, steps: np.ndarray, m: int, rows: np.ndarray | None = None) -> np.ndarray:
    """min over velocities of the mean DD along each trajectory, for query rows `rows` (default all m).

    P is `padded(DD, steps)`; m the number of queries.
    """
    patterns = _offset_patterns(steps, self.velocities)
    o = max(int(np.abs(p).max()) for p in patterns)
    lp = int(np.abs(steps).max())
    n = P.shape[1] - 2 * o
    rows_idx = np.arange(m) if rows is None else np.asarray(rows)
    qk = rows_idx[:, None] + steps[None, :]
    count = ((qk >= 0) & (qk < m)).sum(axis=1).astype(np.float32)[:, None]
    best = np.full((len(rows_idx), n), np.inf, np.float32)
    for offsets in patterns:
      total = np.zeros((len(rows_idx), n), np.float32)
      for k, off in zip(steps, offsets):
        src = P[lp + k:lp + k + m] if rows is None else P[lp + k + rows_idx]  # slices, no copy, for all rows
        total += src[:, o + off:o + off + n]
      np.minimum(best, total / count, out=best)
    if not self.partial:
      best[count[:, 0] < len(steps)] = np.inf  # no full trajectory: no candidate
    return best

  def _scores(self, cost_RxN: np.ndarray) -> np.ndarray:
    S = -cost_RxN
    if self.score == "ratio":
      j = cost_RxN.argmin(axis=1)
      n = cost_RxN.shape[1]
      cols = np.arange(n)[None, :]
      outside = np.abs(cols - j[:, None]) > self.ratio_window // 2
      second = np.where(outside, cost_RxN, np.inf).min(axis=1)
      second = np.where(np.isfinite(second) & (second > 0), second, 1.0)
      S = S / second[:, None]
    return S.astype(np.float32)

  def _check(self, dataset: Dataset):
    require(not (dataset.protocol == IN_SEQUENCE and self.score == "ratio"),
            "seqslam score=ratio is defined for cross-traversal data only (its second-best match would "
            "look into the exclusion window); use score=cost")

  against = None   # sequence matching needs whole traversals

  @property
  def cosine(self) -> bool:
    return False

  def similarity(self, dataset: Dataset, *, centre: bool = True) -> np.ndarray:   # centre: not a cosine method
    self._check(dataset)
    return self.match(self.differences(dataset), dataset)

  def match(self, DD_MxN: np.ndarray, dataset: Dataset) -> np.ndarray:
    """Sequence-matched scores S (queries x database) from a contrast-enhanced difference matrix."""
    steps = self._steps(dataset)
    return self._scores(self.sequence_costs(self.padded(DD_MxN, steps), steps, len(DD_MxN)))

  def query_timer(self, dataset: Dataset):
    # One query: its descriptor, its difference row against the database,
    # contrast enhancement of that row, and the sequence search that combines it
    # with the (already enhanced) rows of its neighbours.
    self._check(dataset)
    db = self.describe(dataset.frames)
    images = query_images(dataset)
    DD = self.differences(dataset)
    steps = self._steps(dataset)
    P = self.padded(DD, steps)
    lp = int(np.abs(steps).max())
    o = (P.shape[1] - DD.shape[1]) // 2

    def step(i: int):
      row = l1_distances(self.describe(images[i:i + 1]), db) / db.shape[1]
      P[lp + i, o:o + DD.shape[1]] = self._shift(enhance_contrast(row, self.contrast_radius))[0]
      return self._scores(self.sequence_costs(P, steps, len(DD), rows=np.array([i])))[0].argmax()
    return step


# --------------------------------------------------------------------------- bag of words

def _orb_descriptors(images: np.ndarray, orb, scale: int) -> list[np.ndarray]:
  out = []
  for im in images:
    if scale > 1:
      im = cv2.resize(im, (im.shape[1] * scale, im.shape[0] * scale), interpolation=cv2.INTER_LINEAR)
    _, d = orb.detectAndCompute(im, None)
    out.append(np.zeros((0, 32), np.uint8) if d is None else d)
  return out


@dataclasses.dataclass
class BagOfWords(Baseline):
  """DBoW2-style ORB bag of words with a flat Hamming k-medians vocabulary.

  Frames whose short side is below `min_side` are upscaled (bilinear, integer
  factor) before ORB, and the FAST threshold is low (5), because ORB finds no
  keypoints on 32x64 images otherwise (its border is 31 px). The vocabulary is
  learnt on `vocab_images` (default: the database frames of the evaluated
  dataset). TF-IDF weights (idf from the vocabulary images), L1-normalised
  vectors, DBoW2 L1 score s = 1 - 0.5 |v1 - v2|_1 = sum_w min(v1_w, v2_w).
  Frames with no keypoint get no descriptor: their rows / columns are -inf
  (no candidate), and a message says how many there were.
  """
  vocab_size: int = 500
  n_features: int = 300
  fast_threshold: int = 5
  min_side: int = 128
  seed: int = 0
  vocab_images: np.ndarray | None = None
  max_vocab_descriptors: int = 50_000
  name: str = "bow"
  _vocab: words.Vocabulary | None = dataclasses.field(default=None, repr=False)

  def _orb(self):
    return cv2.ORB_create(nfeatures=self.n_features, fastThreshold=self.fast_threshold)

  def _scale(self, images):
    return max(1, math.ceil(self.min_side / min(images.shape[1:])))

  def fit(self, images: np.ndarray) -> "BagOfWords":
    """Learns the vocabulary and the idf weights on `images`."""
    descs = _orb_descriptors(images, self._orb(), self._scale(images))
    require(any(len(d) for d in descs),
            f"bow: ORB found no keypoints on any of the {len(images)} vocabulary images "
            f"({images.shape[1]}x{images.shape[2]}); raise min_side to upscale them more")
    self._vocab = words.fit(descs, size=self.vocab_size, seed=self.seed, max_descriptors=self.max_vocab_descriptors)
    return self

  def describe(self, images):
    if self._vocab is None:
      raise LcdError("bow: no vocabulary; call fit(images) or use similarity(dataset)")
    return words.vectors(self._vocab, _orb_descriptors(images, self._orb(), self._scale(images)))

  def compare(self, dq, ddb):
    return words.scores(dq, ddb)

  def _ensure_vocab(self, dataset):
    if self._vocab is None:
      self.fit(dataset.frames if self.vocab_images is None else self.vocab_images)

  against = None   # its words and weights come from the whole database and queries

  @property
  def cosine(self) -> bool:
    return False

  def similarity(self, dataset, *, centre: bool = True):   # centre: TF-IDF vectors are compared as they are
    self._ensure_vocab(dataset)
    db = self.describe(dataset.frames)
    q = db if dataset.queries is None else self.describe(dataset.queries)
    empty_db, empty_q = int((db.sum(1) == 0).sum()), int((q.sum(1) == 0).sum())
    n_q = len(q)
    require(empty_q < n_q and empty_db < len(db),
            f"{dataset.name}: ORB found no keypoints in any frame ({dataset.image_size[0]}x{dataset.image_size[1]}); "
            "the bow baseline needs larger images (raise min_side)")
    if empty_db or (dataset.queries is not None and empty_q):
      print(f"bow: ORB found no keypoints in {empty_db}/{len(db)} database frames"
            + (f" and {empty_q}/{n_q} query frames" if dataset.queries is not None else "")
            + " (dark or textureless); they get no match", file=sys.stderr)
    return self.compare(q, db)

  def query_timer(self, dataset):
    self._ensure_vocab(dataset)
    return super().query_timer(dataset)


# --------------------------------------------------------------------------- registry

def make_baseline(name: str, **kwargs) -> Baseline:
  """A baseline by name (raw, patchnorm, hog, seqslam, bow)."""
  classes = {"raw": RawPixels, "patchnorm": PatchNorm, "hog": Hog, "seqslam": SeqSlam, "bow": BagOfWords}
  require(name in classes, f"unknown baseline {name!r}; choose from {', '.join(ALL_BASELINES)}")
  return classes[name](**kwargs)


def parse_baselines(text: str | None) -> list[str]:
  """'raw,hog' -> ['raw', 'hog']; '' or 'none' -> []; 'all' -> every baseline."""
  if text is None:
    return []
  text = text.strip()
  if text in ("", "none"):
    return []
  if text == "all":
    return list(ALL_BASELINES)
  names = [t.strip() for t in text.split(",") if t.strip()]
  for n in names:
    require(n in ALL_BASELINES, f"--baselines: unknown baseline {n!r}; choose from {', '.join(ALL_BASELINES)}")
  require(len(set(names)) == len(names), f"--baselines: {text!r} names a baseline twice")
  return names
