"""The online loop detector, for a live stream of frames.

Default (`mode = "sequence"`), per frame: mask dynamic objects, encode, compare the
descriptor with every frame older than the exclusion window (Data(L)), standardise that
row, score every candidate by the best straight trajectory through the last `sequence`
queries' rows (`eval/sequence.py`, the same numbers as `lcd eval --seq`), verify the
top `verify_top_k` candidates with ORB + RANSAC and add `verify_weight` x their inlier
score (`geometry.py`); the best is a loop when its score reaches `threshold`. Scores are
in standard deviations of the query's own row, so one threshold suits every model;
`lcd detect` takes the one calibrated on the model's held-out training data.

Seed 001's two-tier pipeline (`mode = "two_tier"`), per frame (`add`): mask dynamic
objects and fill them, encode to a low-dimensional descriptor (Data(L), every frame)
and a key-frame feature (Data(H), key frames only: by default the same metric-trained
descriptor, `data_h = "low"`; seed 001's high-dimensional pre-bottleneck maps with
`data_h = "high"`), then

1. Data(H): search the key frames older than the exclusion window; every key
   frame with similarity >= alpha opens its frame range (the frames it stands
   for: from itself to the next key frame, plus `range_margin` each side);
2. Data(L): compare the query's descriptor with the frames of the open ranges;
   the best one is a loop candidate when its similarity >= gamma;
3. temporal consistency: report a loop only when k consecutive queries had
   candidates whose matches agree (|j_t - j_(t-1)| <= consistency_tol);
4. optional geometric verification (ORB + RANSAC fundamental matrix);
5. key-frame selection: the first frame is a key frame, the next one the
   reference frame; a later frame whose similarity to the reference falls below
   beta becomes a key frame and the frame after it the new reference.

Timing of `add` (one frame, batch 1): the encoding is dispatched, then, while the
encoder's program runs (on one core), the previous frame is stored and step 1's
search is queued on the device behind the encoding, so it starts the moment the
features exist; the features then come to the host for steps 2-5. Results equal
`add_features(*encoder.one(frame))` (tested); the frame an `add` returns for is
stored by the next call that touches the map.

Descriptor scale. Our encoders' raw features share a large common component:
the cosine of two unrelated world frames is ~0.98, so seed 001's thresholds
(beta = 0.6, alpha ~ 0.8, gamma ~ 0.95) would be meaningless on them. With
`config.center = "mean"` (default) every feature is centred on a mean feature
and re-normalised before it is stored or compared; unrelated frames then score
around 0 and consecutive frames ~0.6-0.8, the range the paper's thresholds live
in. The mean comes from `calibrate(frames)` (e.g. the model's training frames,
which `lcd detect` uses by default) or, without calibration, from the first
`center_frames` frames of the stream: those are held back until the mean is
known (never longer than the exclusion window, so no query waits).

Cross-traversal use (e.g. Nordland summer -> winter): `insert` the database
traversal (map only, no queries), then `query` each frame of the other
traversal (lookup only, no exclusion window: the traversals are different
times; the map is not changed). Temporal consistency still applies, since the
queries form a sequence of their own.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from lcd_jax import geometry
from lcd_jax.config_utils import apply_overrides, deep_update
from lcd_jax.detector import mapstore, masking
from lcd_jax.detector.config import default_config
from lcd_jax.detector.encoder import FeatureEncoder
from lcd_jax.errors import require
from lcd_jax.eval import sequence
from lcd_jax.index import DTYPES, ExactIndex, dequantize, make_index, to_host


@dataclasses.dataclass(frozen=True)
class Detection:
  """A reported loop: frame `query` revisits frame `match` (frame ids `t`).

  score: Data(L) similarity of the pair; verified: the geometric check's
  verdict, or None when geometric verification is off.
  """
  query: int
  match: int
  score: float
  verified: bool | None = None


@dataclasses.dataclass(frozen=True)
class Lookup:
  """Everything one query found (for evaluation): the best Data(L) match of the
  open ranges before gamma (`match` = frame index, -1 if no range opened), its
  score, how many key frames passed alpha, and the reported detection."""
  match: int
  score: float
  n_ranges: int
  detection: Detection | None


MODES = ("sequence", "two_tier", "single")


class _Buffer:
  """A growable (N, D) float32 array (amortised doubling: O(1) appends)."""

  def __init__(self, dim: int, dtype=np.float32, capacity: int = 1024):
    self._a = np.zeros((capacity, dim) if dim else (capacity,), dtype)
    self.n = 0

  def append(self, row) -> None:
    if self.n == len(self._a):
      self._a = np.concatenate([self._a, np.zeros_like(self._a)])
    self._a[self.n] = row
    self.n += 1

  def extend(self, rows) -> None:
    rows = np.asarray(rows, self._a.dtype)
    need = self.n + len(rows)
    if need > len(self._a):
      cap = max(need, 2 * len(self._a))
      grown = np.zeros((cap,) + self._a.shape[1:], self._a.dtype)
      grown[:self.n] = self._a[:self.n]
      self._a = grown
    self._a[self.n:need] = rows
    self.n = need

  @property
  def view(self) -> np.ndarray:
    return self._a[:self.n]


def _resolve_config(config):
  if config is None:
    return default_config()
  if isinstance(config, dict):
    return apply_overrides(default_config(), config)
  base = default_config()
  # A config from an older file may lack newer fields: fill them from the defaults.
  merged = base.to_dict()
  return ml_collections.ConfigDict(deep_update(merged, config.to_dict() if hasattr(config, "to_dict") else dict(config)))


def _check_config(c) -> None:
  require(c.mode in MODES, f"detector mode {c.mode!r}: use one of {', '.join(MODES)}")
  require(int(c.sequence) >= 1, f"detector sequence={c.sequence}: a trajectory has at least 1 query")
  require(int(c.verify_top_k) >= 1, f"detector verify_top_k={c.verify_top_k}: verify at least 1 candidate")
  for name in ("alpha", "beta", "gamma"):
    v = float(c[name])
    require(-1.0 <= v <= 1.0, f"detector {name}={v}: similarities are cosines, use a value in [-1, 1]")
  require(int(c.exclude) >= 1, f"detector exclude={c.exclude}: the exclusion window must be >= 1 frame")
  require(int(c.top_k) >= 1, f"detector top_k={c.top_k}: fetch at least one key frame")
  require(int(c.consistency) >= 1, f"detector consistency={c.consistency}: k must be >= 1 (1 = off)")
  require(c.keyframe_feature in ("low", "high"), f"detector keyframe_feature={c.keyframe_feature!r}: use low or high")
  require(c.data_h in ("high", "low"), f"detector data_h={c.data_h!r}: use high (seed 001) or low")
  require(c.center in ("mean", "none"), f"detector center={c.center!r}: use mean or none")
  require(c.data_h_dtype in DTYPES, f"detector data_h_dtype={c.data_h_dtype!r}: use one of {', '.join(DTYPES)}")
  require(int(c.center_frames) >= 1, f"detector center_frames={c.center_frames}: use at least 1 frame")
  require(c.fill in masking.FILLS, f"detector fill={c.fill!r}: use one of {', '.join(masking.FILLS)}")


@dataclasses.dataclass(frozen=True)
class _Settings:
  """The config's per-frame values as plain Python scalars (a ConfigDict attribute costs ~2 us:
  ~40 us a frame over the ~20 reads of one `add`)."""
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
  fill: str
  sequence: int
  verify_top_k: int
  verify_weight: float
  threshold: float
  size_correction: bool
  geometric: bool
  geometric_required: bool

  @classmethod
  def of(cls, c) -> "_Settings":
    kinds = {f.name: f.type for f in dataclasses.fields(cls)}
    cast = {"str": str, "float": float, "int": int, "bool": bool}
    values = {k: c[k] for k in kinds if k not in ("geometric", "geometric_required")}
    values.update(geometric=c.geometric.enabled, geometric_required=c.geometric.required)
    return cls(**{k: cast[kinds[k]](v) for k, v in values.items()})


@jax.jit
def _centred_device(x_1xD, mu_D):
  """`LoopDetector._centred` of one feature on the device (float32, the same formula)."""
  v = x_1xD - mu_D
  return v / jnp.maximum(jnp.linalg.norm(v, axis=1, keepdims=True), 1e-8)


class LoopDetector:
  """Online loop-closure detector (see the module docstring).

  config: None (defaults of `lcd_jax/detector/config.py` = `configs/detector.py`),
    a dict of overrides ({"alpha": 0.85}), or a ConfigDict. It is read once: `detector.config`
    is a read-only copy (a FrozenConfigDict); make a new detector to change a threshold.
  model: `lcd_jax.api.load(workdir)` (any trained workdir: autoencoder or
    siamese), or `(module, variables)` / `(module, variables, (H, W))`. Only
    `module.features` is used (Data(L) = "low", Data(H) = "high"), compared by
    cosine: a Siamese concat head's learned `compare` is not used.
  masker: overrides `config.mask` with a masker object (see masking.py).
  """

  def __init__(self, config, model, *, masker=None):
    config = _resolve_config(config)
    _check_config(config)
    # Read-only (a FrozenConfigDict): the detector reads it once; make a new detector to change it.
    self.config = ml_collections.FrozenConfigDict(config)
    self._p = _Settings.of(self.config)
    self.encoder = model if isinstance(model, FeatureEncoder) else FeatureEncoder(model)
    self.masker = masker if masker is not None else masking.make_masker(
        self.config.mask, **{k: self.config.motion[k] for k in ("model", "threshold", "scale", "dilate", "min_area")})
    self._geometry = geometry.GeometricParams.of(self.config.geometric)
    self._sequence = sequence.SequenceParams(length=self._p.sequence)
    self.geometry_skipped: str | None = None   # why frames were not verified (too small), once known
    self.reset()

  # ------------------------------------------------------------------ state

  def reset(self) -> None:
    """Empties the map (a new run)."""
    d_low, d_high = self.encoder.dims
    self._low = _Buffer(d_low)                       # Data(L): every frame
    self._t = _Buffer(0, np.int64)                   # frame id of every frame
    self._kf = _Buffer(0, np.int64)                  # frame index of every key frame
    d_h = d_low if self.config.data_h == "low" else d_high
    storage = {"dtype": str(self.config.data_h_dtype)} if self.config.index == "exact" else {}
    self._high_index = make_index(self.config.index, d_h, **storage)   # Data(H): key frames, id = key-frame number
    self._low_index = make_index(self.config.index, d_low) if self.config.mode == "single" else None
    self._images = []                                 # frames kept for geometric verification
    self._orb = {}                                    # their ORB features, computed on first use
    self._rows = {True: [], False: []}                # mode=sequence: the last queries' standardised rows
                                                      # (in-sequence adds / cross-traversal queries)
    self._ref = None                                  # descriptor of the reference frame
    self._ref_pending = False                         # the next frame becomes the reference
    self._last_query = None                           # (query number, match index) of the last candidate
    self._streak = 0
    self._n_queries = 0
    self._mu = None                                   # (mu_low, mu_high) once known (center = "mean")
    self._mu_dev = None                               # self._mu on the device, for _start_search
    self._pending = []                                # warm-up frames held until the mean is known
    self._deferred = None                             # the last add()'s frame, stored by _flush()
    self.masker.reset()

  def _flush(self) -> None:
    """Stores the frame the last `add` left to store: `add` stores each frame while the next one
    is being encoded (the encoder leaves a core idle; ~30 us a frame off the critical path), and
    everything that reads the map calls this first, so the deferral is never seen."""
    d = self._deferred
    if d is not None:
      self._deferred = None
      self._store(*d)

  def __len__(self) -> int:
    return self._low.n + len(self._pending) + (self._deferred is not None)

  @property
  def center(self) -> tuple[np.ndarray, np.ndarray] | None:
    """(mu_low, mu_high) the features are centred on, or None (not known yet / center = none)."""
    self._flush()
    return self._mu

  def calibrate(self, frames) -> None:
    """Sets the centring mean from frames (masked and encoded like the stream), before the first frame."""
    require(len(self) == 0, "LoopDetector.calibrate: call it before the first frame (or after reset())")
    frames = np.asarray(frames)
    require(frames.ndim == 3 and len(frames) > 0, f"calibrate: expected (N, H, W) frames, got shape {frames.shape}")
    filled, _ = masking.apply_masking(frames, self.masker, self.config.fill)
    self.masker.reset()
    low, high = self.encoder.many(filled)
    self.set_center(low.mean(0), high.mean(0))

  def set_center(self, mu_low, mu_high) -> None:
    """Sets the centring mean directly (raw, uncentred feature space)."""
    self._flush()
    d_low, d_high = self.encoder.dims
    mu_low, mu_high = np.asarray(mu_low, np.float32).reshape(-1), np.asarray(mu_high, np.float32).reshape(-1)
    require(mu_low.shape == (d_low,) and mu_high.shape == (d_high,),
            f"set_center: expected means of sizes {d_low} and {d_high}, got {mu_low.shape} and {mu_high.shape}")
    self._mu = (mu_low, mu_high)
    self._mu_dev = jax.device_put(self._mu)

  def _centred(self, low, high):
    """Raw encoder features -> the stored / compared form (centred and re-normalised when center = mean)."""
    low = np.asarray(low, np.float32).reshape(-1)
    high = np.asarray(high, np.float32).reshape(-1)
    if self._p.center == "mean":
      mu_low, mu_high = self._mu
      low, high = low - mu_low, high - mu_high
      low, high = low / max(float(np.linalg.norm(low)), 1e-8), high / max(float(np.linalg.norm(high)), 1e-8)
    # data_h = low (the default): Data(H) holds the key frames' low-dimensional descriptors.
    return (low, low) if self._p.data_h == "low" else (low, high)

  def _finish_warmup(self) -> None:
    """Fixes the mean from the held-back frames and inserts them."""
    if self._mu is None and self._pending:
      lows = np.stack([p[0] for p in self._pending])
      highs = np.stack([p[1] for p in self._pending])
      self.set_center(lows.mean(0), highs.mean(0))
    pending, self._pending = self._pending, []
    for low, high, t, image, keyframe in pending:
      self._insert(*self._centred(low, high), t, image, keyframe)

  @property
  def n_keyframes(self) -> int:
    self._flush()
    return self._kf.n

  @property
  def keyframes(self) -> np.ndarray:
    """Frame ids of the key frames."""
    self._flush()
    return self._t.view[self._kf.view]

  @property
  def frame_ids(self) -> np.ndarray:
    """Frame ids of every frame in the map (warm-up frames included)."""
    self._flush()
    return np.r_[self._t.view, np.array([p[2] for p in self._pending], np.int64)]

  # ------------------------------------------------------------------ public streaming API

  def add(self, image, t: int | None = None) -> Detection | None:
    """Streams one frame: query the map (frames older than the exclusion window), then insert it."""
    image = np.asarray(image)
    require(image.ndim == 2, f"LoopDetector.add: expected one grey (H, W) frame, got shape {image.shape}")
    image = self.prepare_frame(image)
    low_d, high_d = self.encoder.start(image)
    self._flush()   # the previous frame, while this one encodes
    # The first-stage search is queued behind the encoding, before the features come to the host.
    started = self._start_search(low_d, high_d, len(self) - self._p.exclude)
    low, high = to_host(low_d, high_d)
    return self._add(low[0], high[0], t, image, started, defer=True).detection

  def insert(self, image, t: int | None = None) -> None:
    """Adds a frame to the map without querying (e.g. the database traversal)."""
    self._flush()
    image = self.prepare_frame(np.asarray(image))
    low, high = self.encoder.one(image)
    self.insert_features(low, high, t, image=image)

  def query(self, image) -> Detection | None:
    """Looks a frame up in the whole map without adding it (cross-traversal queries)."""
    self._flush()
    image = self.prepare_frame(np.asarray(image))
    low, high = self.encoder.one(image)
    return self.query_features(low, high, image=image).detection

  # ------------------------------------------------------------------ feature-level API (batch helpers, sweeps)

  def add_features(self, low, high, t: int | None = None, image=None) -> Lookup:
    """`add` for precomputed (already masked) raw encoder features."""
    self._flush()
    return self._add(low, high, t, image, None)

  def _add(self, low, high, t, image, started, defer: bool = False) -> Lookup:
    n = len(self)
    frame = self._checked_frame(low, high, t, image)
    res = self._lookup(frame[0], frame[1], max_frame=n - self._p.exclude, query_t=frame[2], image=image,
                       started=started)
    if defer:
      self._deferred = frame + (None,)
    else:
      self._store(*frame, None)
    return res

  def query_features(self, low, high, image=None, query_t: int | None = None) -> Lookup:
    """`query` for precomputed raw encoder features."""
    self._flush()
    return self._lookup(low, high, max_frame=len(self) - 1,
                        query_t=self._n_queries if query_t is None else int(query_t), image=image, in_sequence=False)

  def insert_features(self, low, high, t: int | None = None, image=None, keyframe: bool | None = None) -> None:
    """Appends a frame (raw encoder features) to Data(L), and to Data(H) when it is a key frame.

    keyframe: None = seed 001's beta rule; True / False force the decision."""
    self._flush()
    self._store(*self._checked_frame(low, high, t, image), keyframe)

  def _checked_frame(self, low, high, t, image) -> tuple:
    """(low, high, t, image) of a frame about to be stored (flattened; t defaults to the frame index;
    image kept only for geometric verification), or a one-line error."""
    low = np.asarray(low, np.float32).reshape(-1)
    high = np.asarray(high, np.float32).reshape(-1)
    t = len(self) if t is None else int(t)
    last = self._pending[-1][2] if self._pending else (int(self._t.view[-1]) if self._low.n else None)
    require(last is None or t > last, f"LoopDetector: frame id t={t} must increase (last was {last})")
    return low, high, t, (None if not self._p.geometric or image is None else np.asarray(image, np.uint8))

  def _store(self, low, high, t: int, image, keyframe: bool | None) -> None:
    if self._p.center == "mean" and self._mu is None:
      self._pending.append((low, high, t, image, keyframe))
      if len(self._pending) >= self._p.center_frames:
        self._finish_warmup()
      return
    self._insert(*self._centred(low, high), t, image, keyframe)

  def _insert(self, low, high, t: int, image, keyframe: bool | None) -> None:
    n = self._low.n
    if keyframe is None:
      keyframe = self._is_keyframe(low, high)
    elif keyframe:
      self._ref_pending = True
    self._low.append(low)
    self._t.append(t)
    if self._low_index is not None:
      self._low_index.add(low[None])
    if keyframe:
      self._kf.append(n)
      self._high_index.add(high[None])
    if self._p.geometric:
      self._images.append(image)

  def prepare_frame(self, image_HxW: np.ndarray) -> np.ndarray:
    """A grey frame as the map stores it: uint8, dynamic objects masked and filled (advances the masker)."""
    require(image_HxW.ndim == 2, f"LoopDetector: expected one grey (H, W) frame, got shape {image_HxW.shape}")
    if image_HxW.dtype != np.uint8:
      a = np.asarray(image_HxW, np.float32)
      image_HxW = np.clip(np.rint(a * 255.0 if a.max() <= 1.0 else a), 0, 255).astype(np.uint8)
    mask = self.masker(image_HxW)
    return masking.fill(image_HxW, mask, self._p.fill)

  # ------------------------------------------------------------------ internals

  def _is_keyframe(self, low, high) -> bool:
    """Seed 001, Fig. 2: first frame = key frame; the frame after a key frame = reference;
    a frame less similar than beta to the reference = key frame."""
    desc = low if self._p.keyframe_feature == "low" else high
    if self._low.n == 0:
      self._ref_pending = True
      return True
    if self._ref_pending:
      self._ref, self._ref_pending = desc.copy(), False
      return False
    if float(desc @ self._ref) < self._p.beta:
      self._ref_pending = True
      return True
    return False

  def _keyframes_by(self, max_frame: int) -> int:
    """How many key frames start by frame index max_frame (those Data(H) may return)."""
    return int(np.searchsorted(self._kf.view, max_frame, side="right"))

  def _start_search(self, low_d, high_d, max_frame: int):
    """Dispatches the lookup's first-stage search (Data(H) in two_tier mode, Data(L) in single)
    for a frame whose features are still being computed on the device, centred there: returns
    the waiting function for `_lookup`, or None when the lookup must search itself (nothing to
    search, warm-up frames held back, or a backend without `search_started`)."""
    if max_frame < 0 or self._pending or self._low.n == 0 or self._p.mode == "sequence":
      return None
    if self._p.mode == "two_tier":
      index, n_ok = self._high_index, self._keyframes_by(max_frame)
      q, k, max_id = (low_d if self._p.data_h == "low" else high_d), min(self._p.top_k, n_ok), n_ok - 1
      if n_ok == 0:
        return None
    else:
      index, q, k, max_id = self._low_index, low_d, 1, max_frame
    if not hasattr(index, "search_started"):
      return None
    if self._p.center == "mean":
      mu = self._mu_dev[0 if q is low_d else 1]
      q = _centred_device(q, mu)
    return index.search_started(q, k, max_id)

  def _ranges(self, high, max_frame: int, started=None) -> np.ndarray | None:
    """Frame indices of the ranges of the key frames with Data(H) similarity >= alpha."""
    kf = self._kf.view
    n_ok = self._keyframes_by(max_frame)
    if n_ok == 0:
      return None
    k = min(self._p.top_k, n_ok)
    scores, ids = started() if started is not None else self._high_index.search(high[None], k, max_id=n_ok - 1)
    alpha = self._p.alpha
    sel = [j for j, s in zip(ids[0].tolist(), scores[0].tolist()) if 0 <= j < n_ok and s >= alpha]
    if not sel:
      return None
    # A handful of short ranges: Python sets beat numpy's per-call overhead here (~0.1 ms a frame).
    m, frames = self._p.range_margin, set()
    for i in sel:
      end = int(kf[i + 1]) - 1 if i + 1 < len(kf) else self._low.n - 1
      frames.update(range(max(0, int(kf[i]) - m), min(max_frame, end + m) + 1))
    return np.array(sorted(frames), np.int64), len(sel)

  def _lookup(self, low, high, *, max_frame: int, query_t: int, image, started=None,
              in_sequence: bool = True) -> Lookup:
    q = self._n_queries
    self._n_queries += 1
    if self._p.mode == "sequence":
      return self._sequence_lookup(low, high, max_frame=max_frame, query_t=query_t, image=image,
                                   in_sequence=in_sequence)
    match, score, n_ranges = -1, -np.inf, 0
    if max_frame >= 0 and len(self):
      if self._pending:        # a query needs the map: the warm-up ends here
        self._finish_warmup()
      low, high = self._centred(low, high)
      if self._p.mode == "two_tier":
        found = self._ranges(high, max_frame, started)
        if found is not None:
          idx, n_ranges = found
          # numpy's own loop, not BLAS: OpenBLAS threads keep spinning after a call and slow
          # the next frame's XLA encoding (see index.hamming._sign_codes_device).
          s = np.einsum("nd,d->n", self._low.view[idx], low)
          b = int(np.argmax(s))
          match, score = int(idx[b]), float(s[b])
      else:
        scores, ids = started() if started is not None else self._low_index.search(low[None], 1, max_id=max_frame)
        j, s = int(np.asarray(ids)[0, 0]), float(np.asarray(scores)[0, 0])
        if 0 <= j <= max_frame:
          match, score, n_ranges = j, s, 1
    # Temporal consistency over consecutive queries.
    candidate = match >= 0 and score >= self._p.gamma
    if candidate:
      agree = (self._last_query is not None and self._last_query[0] == q - 1
               and abs(match - self._last_query[1]) <= self._p.consistency_tol)
      self._streak = self._streak + 1 if agree else 1
      self._last_query = (q, match)
    else:
      self._streak = 0
    detection = None
    if candidate and self._streak >= self._p.consistency:
      verified = None
      if self._p.geometric:
        verified = self._verify(image, match)
      if not (self._p.geometric_required and verified is False):
        detection = Detection(query=int(query_t), match=int(self._t.view[match]), score=score, verified=verified)
    return Lookup(match=match, score=score, n_ranges=n_ranges, detection=detection)

  def _sequence_lookup(self, low, high, *, max_frame: int, query_t: int, image, in_sequence: bool) -> Lookup:
    """mode = sequence: see the module docstring. Candidates that could not reach the threshold
    even with every feature an inlier are not verified (their score stays the sequence score)."""
    if self._pending and max_frame >= 0:
      self._finish_warmup()
    n_ok = max_frame + 1 if (max_frame >= 0 and not self._pending) else 0
    if n_ok:
      low, _ = self._centred(low, high)
      row = np.einsum("nd,d->n", self._low.view[:n_ok], low)   # numpy's loop, not BLAS (see _lookup)
    else:
      row = np.zeros(0, np.float32)
    history = self._rows[in_sequence]
    history.append(sequence.standardize_row(row))
    del history[:-self._p.sequence]
    seq = sequence.online_sequence_row(history, in_sequence=in_sequence, params=self._sequence)
    match, score, verified = -1, -np.inf, None
    finite = np.flatnonzero(np.isfinite(seq))
    if len(finite):
      if self._p.size_correction:
        seq = seq - sequence.expected_best(seq[finite])
      k = min(self._p.verify_top_k, len(finite))
      top = finite[np.argpartition(-seq[finite], k - 1)[:k]]
      top = top[np.argsort(-seq[top], kind="stable")]
      check = self._p.geometric and self._geometry_usable(image)
      query_features = None
      own = self._low.n + len(self._pending) if in_sequence else None   # the index this frame will get
      for j in top.tolist():
        s, ok = float(seq[j]), None
        if s + self._p.verify_weight <= score:
          break   # sorted by s: neither this candidate nor a later one can beat the best, verified or not
        if check and s + self._p.verify_weight >= self._p.threshold:
          if query_features is None:
            query_features = geometry.orb_features(image, self._geometry)
            if own is not None:   # kept for when this frame is a later query's candidate
              self._orb[own] = query_features
          inliers = geometry.verify_features(query_features, self._frame_features(j), self._geometry)
          s += self._p.verify_weight * geometry.inlier_score(inliers.inliers, self._geometry)
          ok = inliers.verified
        if s > score:
          match, score, verified = j, s, ok
    detection = None
    if match >= 0 and score >= self._p.threshold and not (self._p.geometric_required and verified is False):
      detection = Detection(query=int(query_t), match=int(self._t.view[match]), score=score, verified=verified)
    return Lookup(match=match, score=score, n_ranges=int(match >= 0), detection=detection)

  def _geometry_usable(self, image) -> bool:
    if image is None or (self._images and self._images[-1] is None):
      self.geometry_skipped = "no frames were given (features without image=), so loops are not verified"
      return False
    ok, why = geometry.usable(np.shape(image), self._geometry)
    if not ok:
      self.geometry_skipped = why
    return ok

  def _frame_features(self, j: int) -> geometry.Features:
    if j not in self._orb:
      self._orb[j] = geometry.orb_features(self._images[j], self._geometry)
    return self._orb[j]

  def _verify(self, image, match: int) -> bool | None:
    if not self._geometry_usable(image) or self._images[match] is None:
      return None
    return geometry.verify_features(geometry.orb_features(image, self._geometry), self._frame_features(match),
                                    self._geometry).verified

  # ------------------------------------------------------------------ persistence (mapstore.py: the file)

  def state(self) -> tuple[dict, dict]:
    """Everything a resumed stream needs: (JSON-able header, numpy arrays)."""
    self._flush()   # the last add()'s frame, if not yet stored
    header = {
        "config": self.config.to_dict(), "fingerprint": self.encoder.fingerprint(),
        "input_size": list(self.encoder.input_size), "dims": list(self.encoder.dims),
        "n_frames": self._low.n, "n_keyframes": self.n_keyframes, "n_pending": len(self._pending),
        "ref_pending": bool(self._ref_pending), "streak": int(self._streak), "n_queries": int(self._n_queries),
        "last_query": None if self._last_query is None else [int(v) for v in self._last_query],
    }
    arrays = {"low": self._low.view, "t": self._t.view, "keyframes": self._kf.view,
              "ref": np.zeros(0, np.float32) if self._ref is None else self._ref}
    high = self._high_index.state()
    arrays["high"] = high["vectors"]
    if "scales" in high:
      arrays["high_scales"] = high["scales"]
    if self._mu is not None:
      arrays["mu_low"], arrays["mu_high"] = self._mu
    if self._pending:   # warm-up frames not yet in the map (raw features)
      arrays["pending_low"] = np.stack([p[0] for p in self._pending])
      arrays["pending_high"] = np.stack([p[1] for p in self._pending])
      arrays["pending_t"] = np.array([p[2] for p in self._pending], np.int64)
      arrays["pending_keyframe"] = np.array([-1 if p[4] is None else int(p[4]) for p in self._pending], np.int8)
      if self._pending[0][3] is not None:
        arrays["pending_images"] = np.stack([p[3] for p in self._pending])
    if self._images and all(im is not None for im in self._images):
      arrays["images"] = np.stack(self._images)
    for key, history in (("rows_sequence", self._rows[True]), ("rows_queries", self._rows[False])):
      if history:   # mode = sequence: the last queries' rows, so a resumed stream scores as an unbroken one
        arrays[key] = np.concatenate(history).astype(np.float32)
        arrays[key + "_lengths"] = np.array([len(r) for r in history], np.int64)
    prev = self.masker.state() if hasattr(self.masker, "state") else None   # stateless maskers have none
    if prev is not None:
      arrays["motion_prev"] = prev
    return header, arrays

  def _restore(self, header: dict, arrays: dict, path: str) -> None:
    """Fills this fresh detector with a saved `state()`."""
    n, k = int(header["n_frames"]), int(header["n_keyframes"])
    low, t, kf, high = arrays["low"], arrays["t"], arrays["keyframes"], arrays["high"]
    require(low.shape[0] == n and t.shape == (n,) and kf.shape == (k,) and high.shape[0] == k,
            f"{path}: the map's arrays disagree with its header (corrupt file); rebuild the map")
    self._low.extend(low)
    self._t.extend(t)
    self._kf.extend(kf)
    if k:
      _restore_high(self._high_index, high, arrays.get("high_scales"), path)
    if self._low_index is not None and n:
      self._low_index.add(low)
    for key, in_sequence in (("rows_sequence", True), ("rows_queries", False)):
      if key in arrays:
        ends = np.cumsum(arrays[key + "_lengths"])
        self._rows[in_sequence] = [np.asarray(r, np.float32) for r in np.split(arrays[key], ends[:-1])]
    if self.config.geometric.enabled:   # a map saved without frames resumes with its loops unverified
      self._images = list(arrays["images"]) if "images" in arrays else [None] * n
    if "mu_low" in arrays:
      self.set_center(arrays["mu_low"], arrays["mu_high"])
    for i in range(int(header.get("n_pending", 0))):
      keyframe = int(arrays["pending_keyframe"][i])
      self._pending.append((arrays["pending_low"][i], arrays["pending_high"][i], int(arrays["pending_t"][i]),
                            arrays["pending_images"][i] if "pending_images" in arrays else None,
                            None if keyframe < 0 else bool(keyframe)))
    self._ref = arrays["ref"] if arrays["ref"].size else None
    self._ref_pending = bool(header["ref_pending"])
    self._streak = int(header["streak"])
    self._n_queries = int(header["n_queries"])
    self._last_query = None if header["last_query"] is None else tuple(header["last_query"])
    if "motion_prev" in arrays and hasattr(self.masker, "restore"):
      self.masker.restore(arrays["motion_prev"])

  def save(self, path: str) -> None:
    """Writes the whole map atomically (a crash keeps the previous file)."""
    mapstore.write_map(path, *self.state())

  @classmethod
  def load(cls, path: str, model, *, masker=None, config_overrides: dict | None = None) -> "LoopDetector":
    """A detector that resumes the map saved at `path`; `model` must be the one that built it.

    config_overrides: e.g. {"alpha": 0.85} to change thresholds on resume."""
    header, arrays = mapstore.read_map(path)
    config = ml_collections.ConfigDict(header["config"])
    if config_overrides:
      config = apply_overrides(config, config_overrides)
    encoder = model if isinstance(model, FeatureEncoder) else FeatureEncoder(model)
    require(list(encoder.input_size) == header["input_size"] and list(encoder.dims) == header["dims"],
            f"{path}: the map was built by a model with input {header['input_size']} and features "
            f"{header['dims']}, not {list(encoder.input_size)} / {list(encoder.dims)}; pass the workdir that built it")
    require(encoder.fingerprint() == header["fingerprint"],
            f"{path}: the map was built by a different model (parameters differ); pass the workdir that built it")
    det = cls(config, encoder, masker=masker)
    det._restore(header, arrays, path)
    return det


def save_map(detector: LoopDetector, path: str) -> None:
  detector.save(path)


def load_map(path: str, model, *, masker=None, config_overrides: dict | None = None) -> LoopDetector:
  return LoopDetector.load(path, model, masker=masker, config_overrides=config_overrides)


def _restore_high(index, high: np.ndarray, scales, path: str) -> None:
  """Data(H) back into the detector's index: bit for bit when the index stores the saved dtype,
  else (a backend or dtype override on resume) from the dequantised float32 rows."""
  require(high.dtype != np.int8 or (scales is not None and scales.shape == (len(high),)),
          f"{path}: the map's int8 Data(H) has no per-row scales (corrupt file); rebuild the map")
  if isinstance(index, ExactIndex) and high.dtype == np.dtype(index.dtype):
    index.add_stored(high, scales)
  else:
    index.add(dequantize(high, scales))
