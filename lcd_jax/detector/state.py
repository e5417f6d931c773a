"""The loop detector's state, and the pure steps over it.

`DetectorState` is everything a detector remembers, as arrays and scalars. The steps are
functions of (params, state, one frame's features) that return a new state and what the frame
found, leaving the state they were given as it was:

    state = insert(params, state, low, high, t, image)                 # a frame into the map
    state, lookup = query(params, state, low, high, max_frame=..., query_t=..., image=...)
    state, lookup = add(params, state, low, high, t, image)            # query, then insert

Each step also takes the frame's ORB-word vector (`words=`, from `LoopDetector.word_vector`) for
the word row of mode sequence (word_row.py); a state made with `n_words = 0` keeps none.

`LoopDetector` (detector.py) is a thin wrapper: it masks and encodes frames, keeps search
indexes that mirror `state.high` / `state.low`, overlaps their search with the encoding, and
hands those hits to `query` as `first_stage`; without them `query` searches the state itself.
The map file (mapstore.py) holds a state as it is.

Arrays grow by appending. `Rows` lets a state and the next one share a buffer: an append
writes past the end of the older state's rows (which it never reads), so it costs O(1) and
every older state still holds what it held; appending to an older state a second time copies
the buffer first.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from lcd_jax import geometry, local_match
from lcd_jax.errors import require
from lcd_jax.detector import auto_length, word_row
from lcd_jax.eval import sequence, shifts
from lcd_jax.eval.baselines import MEAN_PRIOR_FRAMES
from lcd_jax.index import dequantize, quantize

MODES = ("sequence", "two_tier", "single")


# ----------------------------------------------------------------------------- growable rows

@dataclasses.dataclass(frozen=True, eq=False)   # compared by identity: arrays have no truth value
class Rows:
  """The first `n` rows of a shared buffer (see the module docstring)."""
  buffer: np.ndarray
  n: int
  end: list   # [rows written to the buffer so far], shared by every Rows of this buffer

  @classmethod
  def empty(cls, shape=(), dtype=np.float32, capacity: int = 1024) -> "Rows":
    return cls(_blank((capacity,) + tuple(shape), dtype), 0, [0])

  @property
  def view(self) -> np.ndarray:
    return self.buffer[:self.n]

  def __len__(self) -> int:
    return self.n

  def extend(self, rows) -> "Rows":
    need = self.n + len(rows)
    buf, end = self.buffer, self.end
    if end[0] != self.n or need > len(buf):   # a second append to this state, or a full buffer
      cap = len(buf) if need <= len(buf) else max(need, 2 * len(buf), 1)
      buf = _blank((cap,) + buf.shape[1:], buf.dtype)
      buf[:self.n] = self.buffer[:self.n]
      end = [self.n]
    if buf.dtype == object:   # frames, or None where none was kept
      for i, row in enumerate(rows):
        buf[self.n + i] = row
    else:
      buf[self.n:need] = np.asarray(rows, buf.dtype)
    end[0] = need
    return Rows(buf, need, end)

  def append(self, row) -> "Rows":
    return self.extend([row] if self.buffer.dtype == object else np.asarray(row, self.buffer.dtype)[None])


def _blank(shape, dtype) -> np.ndarray:
  return np.full(shape, None, object) if np.dtype(dtype) == object else np.zeros(shape, dtype)


# ----------------------------------------------------------------------------- params and state

@dataclasses.dataclass(frozen=True)
class DetectorParams:
  """The config's per-frame values as plain Python scalars (a ConfigDict attribute costs ~2 us:
  ~40 us a frame over the ~20 reads of one step), and the derived geometry / sequence settings."""
  mode: str
  alpha: float
  beta: float
  gamma: float
  exclude: int
  top_k: int
  range_margin: int
  consistency: int
  consistency_tol: int
  data_h: str
  keyframe_feature: str
  center: str
  center_frames: int
  sequence: int                        # queries per trajectory; 0 = chosen from the stream (auto_length.auto_length)
  verify_top_k: int
  verify_weight: float
  local_weight: float                  # mode = sequence: what a full local block check adds (local_match.py; 0 = off)
  words_weight: float                  # mode = sequence: the word row's largest weight (word_row.py; 0 = off)
  words_agree_low: float               # ... its agreement at which the words start to count
  words_agree_high: float              # ... and at which they count fully
  threshold: float
  size_correction: bool
  geometric: bool
  geometric_required: bool
  high_dtype: str                      # how Data(H) rows are stored (the exact index's dtype; else float32)
  geometry: geometry.GeometricParams
  shift: shifts.ShiftParams            # mode = sequence: shift search of each query (steps 0 = off)

  @classmethod
  def of(cls, c) -> "DetectorParams":
    derived = ("geometric", "geometric_required", "high_dtype", "geometry", "shift")
    names = [f.name for f in dataclasses.fields(cls) if f.name not in derived]
    cast = {f.name: f.type for f in dataclasses.fields(cls)}
    kinds = {"str": str, "float": float, "int": int, "bool": bool}
    values = {k: kinds[cast[k]](c[k]) for k in names}
    return cls(**values, geometric=bool(c.geometric.enabled), geometric_required=bool(c.geometric.required),
               high_dtype=str(c.data_h_dtype) if c.index == "exact" else "float32",
               geometry=geometry.GeometricParams.of(c.geometric),
               shift=shifts.ShiftParams(steps=int(c.shift_steps) if c.mode == "sequence" else 0,
                                        step_fraction=float(c.shift_fraction), penalty=float(c.shift_penalty)))

  @property
  def history_length(self) -> int:
    """Standardised rows kept: as many as the longest trajectory may use."""
    return self.sequence if self.sequence > 0 else max(auto_length.AUTO_LENGTHS)


@dataclasses.dataclass(frozen=True, eq=False)
class Pending:
  """A warm-up frame, held (raw features) until the centring mean is known."""
  low: np.ndarray
  high: np.ndarray
  t: int
  image: np.ndarray | None
  keyframe: bool | None
  words: np.ndarray | None = None


@dataclasses.dataclass(frozen=True, eq=False)
class DetectorState:
  """Everything the detector remembers. Frame index = position in `low` / `t` / `images`."""
  low: Rows                  # (N, D) Data(L): every frame's descriptor, centred as compared
  t: Rows                    # (N,) frame ids
  images: Rows               # (N,) object: frames kept for geometric verification (None if not kept)
  keyframes: Rows            # (K,) frame indices of the key frames
  high: Rows                 # (K, D_h) Data(H), in `params.high_dtype`
  high_scales: Rows | None   # (K,) per-row scales of int8 Data(H), else None
  words: Rows | None = None  # (N, V) every frame's word vector (word_row.py; zero: none), None without a vocabulary
  ref: np.ndarray | None = None        # descriptor of the reference frame (of the last key frame while ref_pending)
  ref_pending: bool = False            # the next frame becomes the reference
  history: tuple = ()                  # mode sequence: the last in-sequence queries' standardised rows
  query_history: tuple = ()            # ... of the cross-traversal queries
  streak: int = 0                      # consecutive agreeing candidates (two_tier / single)
  last_query: tuple | None = None      # (query number, match index) of the last candidate
  n_queries: int = 0
  agreement: tuple = (0, 0)            # mode sequence, in-sequence queries: (word / model agreements, sure queries)
  query_agreement: tuple = (0, 0)      # ... of the cross-traversal queries
  mu: tuple | None = None              # (mu_low, mu_high) features are centred on (center = mean)
  query_sums: tuple | None = None      # cross-traversal queries: (sum of raw low, of raw high, count); see query_mean
  pending: tuple = ()                  # warm-up frames, until the mean is known
  change_1: tuple = ()                 # sequence = 0: the last frames' cosine distances to the previous frame
  change_lag: tuple = ()               # ... and to the frame auto_length.CHANGE_LAG back

  @property
  def n_frames(self) -> int:
    return self.low.n + len(self.pending)

  @property
  def n_keyframes(self) -> int:
    return self.keyframes.n

  def high_rows(self, stop: int | None = None) -> np.ndarray:
    """Data(H) rows [0, stop) as float32."""
    stored = self.high.view[:stop]
    return dequantize(stored, None if self.high_scales is None else self.high_scales.view[:stop])


def empty(params: DetectorParams, d_low: int, d_high: int, n_words: int = 0) -> DetectorState:
  """A state without frames; n_words: the vocabulary's size (0 = no word vectors kept)."""
  d_h = d_low if params.data_h == "low" else d_high
  return DetectorState(low=Rows.empty((d_low,)), t=Rows.empty((), np.int64), images=Rows.empty((), object),
                       keyframes=Rows.empty((), np.int64), high=Rows.empty((d_h,), params.high_dtype),
                       high_scales=Rows.empty(()) if params.high_dtype == "int8" else None,
                       words=Rows.empty((n_words,)) if n_words else None)


@dataclasses.dataclass(frozen=True)
class Detection:
  """A reported loop: frame `query` revisits frame `match` (frame ids `t`).

  score: the pair's score; verified: the geometric check's verdict, or None when it was not run."""
  query: int
  match: int
  score: float
  verified: bool | None = None


@dataclasses.dataclass(frozen=True)
class Lookup:
  """Everything one query found (for evaluation): the best match (`match` = frame index, -1 if
  none), its score, how many key frames passed alpha (two_tier), the reported detection, and why
  the frame could not be verified (None when it could, or was not asked to be)."""
  match: int
  score: float
  n_ranges: int
  detection: Detection | None
  verify_skipped: str | None = None
  sequence: int = 0                    # mode = sequence: the trajectory's length in queries


# ----------------------------------------------------------------------------- centring and insertion

def with_center(state: DetectorState, mu_low, mu_high) -> DetectorState:
  return dataclasses.replace(state, mu=(np.asarray(mu_low, np.float32).reshape(-1),
                                        np.asarray(mu_high, np.float32).reshape(-1)))


def centred(params: DetectorParams, state: DetectorState, low, high, mu=None) -> tuple[np.ndarray, np.ndarray]:
  """Raw encoder features -> the stored / compared form (centred on `mu`, default the map's mean
  `state.mu`, and re-normalised when center = mean); (low, Data(H) feature): data_h = low (the
  default) stores the low descriptor in Data(H) too."""
  low = np.asarray(low, np.float32).reshape(-1)
  high = np.asarray(high, np.float32).reshape(-1)
  if params.center == "mean":
    mu_low, mu_high = state.mu if mu is None else mu
    low, high = low - mu_low, high - mu_high
    low, high = low / max(float(np.linalg.norm(low)), 1e-8), high / max(float(np.linalg.norm(high)), 1e-8)
  return (low, low) if params.data_h == "low" else (low, high)


def query_mean(params: DetectorParams, state: DetectorState) -> tuple | None:
  """The mean a cross-traversal query is centred on once `with_query` has counted it, or None (not
  centred): the queries' running mean, shrunk towards the map's mean with the weight of
  `MEAN_PRIOR_FRAMES` frames. So what the query traversal's condition (night, winter) adds to
  every frame is removed online, as `lcd eval` removes it (eval.baselines.traversal_means). The
  real-data model's single image on SPED val, R@1: 0.736 with every frame on the training frames'
  mean, 0.769 with the queries on theirs, 0.777 with the map also on its own
  (experiments/2026-12-22_traversal_centring.md)."""
  if params.center != "mean" or state.mu is None:
    return None
  (mu_low, mu_high), w = state.mu, MEAN_PRIOR_FRAMES
  s_low, s_high, n = state.query_sums if state.query_sums is not None else (0.0, 0.0, 0)
  return ((s_low + w * mu_low) / (n + w)).astype(np.float32), ((s_high + w * mu_high) / (n + w)).astype(np.float32)


def new_query_traversal(state: DetectorState) -> DetectorState:
  """The state for queries of another traversal of the same map: their running mean, sequence
  rows, word agreement and consistency streak start afresh (the map is kept)."""
  return dataclasses.replace(state, query_sums=None, query_history=(), query_agreement=(0, 0), streak=0,
                             last_query=None)


def with_query(params: DetectorParams, state: DetectorState, low, high) -> DetectorState:
  """The state with a cross-traversal query's raw features added to the queries' running sums
  (float64: a long traversal's sums must not lose its late frames); as it was when not centred."""
  if params.center != "mean" or state.mu is None:
    return state
  low, high = np.asarray(low, np.float64).reshape(-1), np.asarray(high, np.float64).reshape(-1)
  s_low, s_high, n = state.query_sums if state.query_sums is not None else (0.0, 0.0, 0)
  return dataclasses.replace(state, query_sums=(s_low + low, s_high + high, n + 1))


def insert(params: DetectorParams, state: DetectorState, low, high, t: int, image=None,
           keyframe: bool | None = None, words=None) -> DetectorState:
  """Appends a frame (raw features) to Data(L), and to Data(H) when it is a key frame
  (keyframe: None = seed 001's beta rule; True / False force it); words: its word vector (None:
  none). Warm-up frames wait for the mean."""
  if params.center == "mean" and state.mu is None:
    state = dataclasses.replace(state, pending=state.pending + (Pending(low, high, int(t), image, keyframe, words),))
    return finish_warmup(params, state) if len(state.pending) >= params.center_frames else state
  return _insert_centred(params, state, *centred(params, state, low, high), int(t), image, keyframe, words)


def finish_warmup(params: DetectorParams, state: DetectorState) -> DetectorState:
  """Fixes the mean from the held-back frames (unless known) and inserts them."""
  if state.mu is None and state.pending:
    state = with_center(state, np.mean([p.low for p in state.pending], axis=0),
                        np.mean([p.high for p in state.pending], axis=0))
  pending, state = state.pending, dataclasses.replace(state, pending=())
  for p in pending:
    state = _insert_centred(params, state, *centred(params, state, p.low, p.high), p.t, p.image, p.keyframe, p.words)
  return state


def _keyframe_desc(params: DetectorParams, low, high) -> np.ndarray:
  return low if params.keyframe_feature == "low" else high


def _is_keyframe(params: DetectorParams, state: DetectorState, low, high) -> tuple[bool, DetectorState]:
  """Seed 001, Fig. 2: first frame = key frame; the frame after a key frame = reference; a frame
  less similar than beta to the reference = key frame. And a would-be reference less similar than
  beta to its key frame is a key frame itself: where neighbouring frames show different places
  (frames far apart), no place is then reachable only through an unrelated key frame's range."""
  desc = _keyframe_desc(params, low, high)
  new_key = dataclasses.replace(state, ref=desc.copy(), ref_pending=True)   # ref: the key frame, until a reference
  if state.low.n == 0:
    return True, new_key
  if state.ref is None:   # the first frames were forced non-key frames
    return False, dataclasses.replace(state, ref=desc.copy(), ref_pending=False)
  if float(desc @ state.ref) < params.beta:
    return True, new_key
  if state.ref_pending:
    return False, dataclasses.replace(state, ref=desc.copy(), ref_pending=False)
  return False, state


def _insert_centred(params, state, low, high, t: int, image, keyframe, words=None) -> DetectorState:
  n = state.low.n
  if keyframe is None:
    keyframe, state = _is_keyframe(params, state, low, high)
  elif keyframe:
    state = dataclasses.replace(state, ref=_keyframe_desc(params, low, high).copy(), ref_pending=True)
  changes = {"low": state.low.append(low), "t": state.t.append(t),
             "images": state.images.append(image if params.geometric else None)}
  if state.words is not None:
    changes["words"] = state.words.append(np.zeros(state.words.buffer.shape[1], np.float32) if words is None else words)
  if params.mode == "sequence" and params.sequence == 0 and n >= auto_length.CHANGE_LAG:
    keep = auto_length.CHANGE_FRAMES - 1   # the last frames' changes: a camera that idles, then drives, is re-read
    changes.update(change_1=state.change_1[-keep:] + (1.0 - float(low @ state.low.view[n - 1]),),
                   change_lag=state.change_lag[-keep:] + (1.0 - float(low @ state.low.view[n - auto_length.CHANGE_LAG]),))
  if keyframe:
    stored, scale = quantize(high[None], params.high_dtype)
    changes.update(keyframes=state.keyframes.append(n), high=state.high.extend(stored))
    if state.high_scales is not None:
      changes["high_scales"] = state.high_scales.extend(scale)
  return dataclasses.replace(state, **changes)


# ----------------------------------------------------------------------------- lookup

class FrameFeatures:
  """ORB features and HOG blocks (local_match.py) of frames, computed on first use: memos keyed by
  frame index and checked against the frame itself, so one cache may serve several lines of states
  without changing a result."""

  def __init__(self, params: geometry.GeometricParams):
    self.params = params
    self._kinds = {"orb": lambda image: geometry.orb_features(image, self.params), "blocks": local_match.blocks_of}
    self._frames: dict[str, dict[int, tuple]] = {kind: {} for kind in self._kinds}
    self._last: dict[str, tuple] = {}   # per kind (a copy of the image, its features): a frame's words, then its check

  def of_frame(self, state: DetectorState, j: int, kind: str = "orb"):
    image = state.images.view[j]
    kept = self._frames[kind].get(j)
    if kept is None or kept[0] is not image:
      kept = self._frames[kind][j] = (image, self._kinds[kind](image))
    return kept[1]

  def of_image(self, image, keep_as: int | None = None, kind: str = "orb"):
    image = np.asarray(image)
    last = self._last.get(kind)
    if last is not None and last[0].shape == image.shape and np.array_equal(last[0], image):   # by content: a
      f = last[1]                                                                              # reused buffer is new
    else:
      f = self._kinds[kind](image)
      self._last[kind] = (np.array(image, copy=True), f)
    if keep_as is not None:   # this frame's index once stored: found again if the same array is stored there
      self._frames[kind][keep_as] = (image, f)
    return f


def sequence_length(params: DetectorParams, state: DetectorState, in_sequence: bool = True) -> int:
  """Queries per trajectory now: the config's, or (sequence = 0) the one the stream's last frames pick."""
  if params.sequence > 0:
    return params.sequence
  return auto_length.auto_length(auto_length.change_ratio(state.change_1, state.change_lag), in_sequence=in_sequence)


@functools.lru_cache(maxsize=None)
def _sequence_params(length: int) -> sequence.SequenceParams:
  return sequence.SequenceParams(length=length)


def keyframes_by(state: DetectorState, max_frame: int) -> int:
  """How many key frames start by frame index max_frame (those Data(H) may return)."""
  return int(np.searchsorted(state.keyframes.view, max_frame, side="right"))


def query(params: DetectorParams, state: DetectorState, low, high, *, max_frame: int, query_t: int, image=None,
          in_sequence: bool = True, first_stage=None, frame_features: FrameFeatures | None = None,
          shifted_low=None, words=None) -> tuple[DetectorState, Lookup]:
  """Looks a frame (raw features) up among the frames with index <= max_frame, without storing it.

  first_stage: the first search's (scores (1, k), ids (1, k)), already run by the caller's index
  (Data(H) in two_tier mode, Data(L) in single); None = searched here. frame_features: ORB features
  and HOG blocks of stored frames (made here when None). shifted_low: (K, D) raw descriptors of the
  frame slid sideways, in the order of `params.shift.offsets` (mode = sequence; None = no shift
  search). words: the frame's word vector (mode = sequence; None = no word row)."""
  q = state.n_queries
  state = dataclasses.replace(state, n_queries=q + 1)
  if state.pending and max_frame >= 0:   # a query needs the map: the warm-up ends here
    state = finish_warmup(params, state)
  if not in_sequence:
    state = with_query(params, state, low, high)
  mu = None if in_sequence else query_mean(params, state)
  if params.mode == "sequence":
    return _sequence_query(params, state, low, high, max_frame=max_frame, query_t=query_t, image=image,
                           in_sequence=in_sequence, frame_features=frame_features or FrameFeatures(params.geometry),
                           shifted_low=shifted_low, words=words, mu=mu)
  match, score, n_ranges = -1, -np.inf, 0
  if max_frame >= 0 and state.low.n:
    low, high = centred(params, state, low, high, mu)
    if params.mode == "two_tier":
      found = _ranges(params, state, high, max_frame, first_stage)
      if found is not None:
        idx, n_ranges = found
        # numpy's own loop, not BLAS: OpenBLAS threads keep spinning after a call and slow
        # the next frame's XLA encoding (see index.hamming._sign_codes_device).
        s = np.einsum("nd,d->n", state.low.view[idx], low)
        b = int(np.argmax(s))
        match, score = int(idx[b]), float(s[b])
    else:
      scores, ids = first_stage if first_stage is not None else _top_k(state.low.view[:max_frame + 1], low, 1)
      j, s = int(np.asarray(ids)[0, 0]), float(np.asarray(scores)[0, 0])
      if 0 <= j <= max_frame:
        match, score, n_ranges = j, s, 1
  # Temporal consistency over consecutive queries.
  candidate = match >= 0 and score >= params.gamma
  if candidate:
    agree = (state.last_query is not None and state.last_query[0] == q - 1
             and abs(match - state.last_query[1]) <= params.consistency_tol)
    state = dataclasses.replace(state, streak=state.streak + 1 if agree else 1, last_query=(q, match))
  else:
    state = dataclasses.replace(state, streak=0)
  detection, skipped = None, None
  if candidate and state.streak >= params.consistency:
    verified = None
    if params.geometric:
      skipped = _unverifiable(params, state, image, match)
      if skipped is None:
        frame_features = frame_features or FrameFeatures(params.geometry)
        verified = geometry.verify_features(frame_features.of_image(image), frame_features.of_frame(state, match),
                                            params.geometry).verified
    if not (params.geometric_required and verified is False):
      detection = Detection(query=int(query_t), match=int(state.t.view[match]), score=score, verified=verified)
  return state, Lookup(match=match, score=score, n_ranges=n_ranges, detection=detection, verify_skipped=skipped)


def _top_k(rows_NxD: np.ndarray, q_D: np.ndarray, k: int):
  """(scores (1, k), ids (1, k)) of the k best rows by inner product (padded with -inf / -1)."""
  s = np.einsum("nd,d->n", rows_NxD, q_D)
  k_ = min(k, len(s))
  top = np.argpartition(-s, k_ - 1)[:k_] if k_ else np.zeros(0, np.int64)
  top = top[np.argsort(-s[top], kind="stable")]
  scores, ids = np.full((1, k), -np.inf, np.float32), np.full((1, k), -1, np.int64)
  scores[0, :k_], ids[0, :k_] = s[top], top
  return scores, ids


def _ranges(params, state, high, max_frame: int, first_stage):
  """(frame indices of the ranges of the key frames with Data(H) similarity >= alpha, how many)."""
  kf = state.keyframes.view
  n_ok = keyframes_by(state, max_frame)
  if n_ok == 0:
    return None
  k = min(params.top_k, n_ok)
  scores, ids = first_stage if first_stage is not None else _top_k(state.high_rows(n_ok), high, k)
  sel = [j for j, s in zip(np.asarray(ids)[0].tolist(), np.asarray(scores)[0].tolist())
         if 0 <= j < n_ok and s >= params.alpha]
  if not sel:
    return None
  # A handful of short ranges: Python sets beat numpy's per-call overhead here (~0.1 ms a frame).
  m, frames = params.range_margin, set()
  for i in sel:
    end = int(kf[i + 1]) - 1 if i + 1 < len(kf) else state.low.n - 1
    frames.update(range(max(0, int(kf[i]) - m), min(max_frame, end + m) + 1))
  return np.array(sorted(frames), np.int64), len(sel)


def _unverifiable(params, state, image, match: int | None = None) -> str | None:
  """Why this query cannot be verified (None: it can)."""
  if image is None or (state.images.n and state.images.view[-1] is None) or (
      match is not None and state.images.view[match] is None):
    return "no frames were given (features without image=), so loops are not verified"
  ok, why = geometry.usable(np.shape(image), params.geometry)
  return None if ok else why


def _sequence_query(params, state, low, high, *, max_frame: int, query_t: int, image, in_sequence: bool,
                    frame_features: FrameFeatures, shifted_low=None, words=None,
                    mu=None) -> tuple[DetectorState, Lookup]:
  """mode = sequence: the Data(L) row over every allowed frame, standardised (and fused with the
  word row, word_row.py, when the frame and the map have word vectors), sequence-matched over
  the last `sequence_length` queries, size-corrected; its top candidates verified (ORB, and within one
  sequence the local block check). Candidates that could not reach the threshold even with every
  feature an inlier and a full local score are not verified (their score stays the sequence score).
  mu: the mean the query is centred on (None: the map's)."""
  n_ok = max_frame + 1 if (max_frame >= 0 and not state.pending) else 0
  if n_ok:
    low, _ = centred(params, state, low, high, mu)
    row = np.einsum("nd,d->n", state.low.view[:n_ok], low)   # numpy's loop, not BLAS (see query)
    if shifted_low is not None and len(shifted_low):
      row = _shift_searched(params, state, row, shifted_low, high, n_ok, mu)
  else:
    row = np.zeros(0, np.float32)
  z = sequence.standardize_row(row)
  if n_ok and words is not None and state.words is not None and params.words_weight > 0:
    key = "agreement" if in_sequence else "query_agreement"
    z, agreement = word_row.fuse(z, words, state.words.view[:n_ok], getattr(state, key),
                                 max_weight=params.words_weight, low=params.words_agree_low,
                                 high=params.words_agree_high, in_sequence=in_sequence)
    state = dataclasses.replace(state, **{key: agreement})
  key = "history" if in_sequence else "query_history"
  history = (getattr(state, key) + (z,))[-params.history_length:]
  state = dataclasses.replace(state, **{key: history})
  length = sequence_length(params, state, in_sequence)
  seq = sequence.online_sequence_row(list(history[-length:]), in_sequence=in_sequence,
                                     params=_sequence_params(length))
  match, score, verified, skipped = -1, -np.inf, None, None
  finite = np.flatnonzero(np.isfinite(seq))
  if len(finite):
    if params.size_correction:
      seq = seq - sequence.expected_best(seq[finite])
    k = min(params.verify_top_k, len(finite))
    top = finite[np.argpartition(-seq[finite], k - 1)[:k]]
    top = top[np.argsort(-seq[top], kind="stable")]
    check_orb = False
    if params.geometric:
      skipped = _unverifiable(params, state, image)
      check_orb = skipped is None
    check_local = check_orb and in_sequence and params.local_weight > 0   # as lcd eval's stages (local_match.py)
    bonus = params.verify_weight * check_orb + params.local_weight * check_local   # the most a check adds
    own = state.n_frames if in_sequence else None   # the index this frame will get
    mine = {}   # this frame's ORB features and blocks, kept for when it is a later query's candidate
    for j in top.tolist():
      s, ok = float(seq[j]), None
      if s + bonus <= score:
        break   # sorted by s: neither this candidate nor a later one can beat the best, checked or not
      if check_orb and s + bonus >= params.threshold and state.images.view[j] is not None:
        if not mine:
          mine = {kind: frame_features.of_image(image, keep_as=own, kind=kind)
                  for kind in (("orb", "blocks") if check_local else ("orb",))}
        inliers = geometry.verify_features(mine["orb"], frame_features.of_frame(state, j), params.geometry)
        s += params.verify_weight * geometry.inlier_score(inliers.inliers, params.geometry)
        ok = inliers.verified
        if check_local:
          s += params.local_weight * local_match.score(mine["blocks"], frame_features.of_frame(state, j, kind="blocks"))
      if s > score:
        match, score, verified = j, s, ok
  detection = None
  if match >= 0 and score >= params.threshold and not (params.geometric_required and verified is False):
    detection = Detection(query=int(query_t), match=int(state.t.view[match]), score=score, verified=verified)
  return state, Lookup(match=match, score=score, n_ranges=int(match >= 0), detection=detection,
                       verify_skipped=skipped, sequence=length)


def _shift_searched(params, state, row_N, shifted_low_KxD, high, n_ok: int, mu=None) -> np.ndarray:
  """The Data(L) row after shift search (eval/shifts.py), from the frame's shifted raw descriptors."""
  steps = params.shift.step_counts
  require(len(shifted_low_KxD) == len(steps), f"shift search: {len(shifted_low_KxD)} shifted descriptors given, "
                                               f"the detector's shift_steps={params.shift.steps} needs {len(steps)}")
  lows = np.stack([centred(params, state, z, high, mu)[0] for z in np.asarray(shifted_low_KxD, np.float32)])
  rows = np.einsum("nd,kd->kn", state.low.view[:n_ok], lows)
  return shifts.combine(row_N[None], [(k, r[None]) for k, r in zip(steps, rows)], params.shift.penalty)[0]


def add(params: DetectorParams, state: DetectorState, low, high, t: int | None = None, image=None, *,
        first_stage=None, frame_features: FrameFeatures | None = None, shifted_low=None,
        words=None) -> tuple[DetectorState, Lookup]:
  """One frame of an in-sequence stream: query the frames older than the exclusion window, then insert it."""
  n = state.n_frames
  t = n if t is None else int(t)
  state, found = query(params, state, low, high, max_frame=n - params.exclude, query_t=t, image=image,
                       first_stage=first_stage, frame_features=frame_features, shifted_low=shifted_low, words=words)
  return insert(params, state, low, high, t, image, words=words), found
