"""The online loop detector, for a live stream of frames.

Default (`mode = "sequence"`), per frame: mask dynamic objects, encode, compare the
descriptor with every frame older than the exclusion window (Data(L)), standardise that
row (fused with the frame's ORB-word row, weighted by how often the words agree with the model
on this stream: one condition, e.g. indoors; word_row.py), score every candidate by the best straight
trajectory through the last `sequence` queries' rows (`eval/sequence.py`, the same numbers as
`lcd eval --seq`; by default the length follows how fast the stream's last 100 frames change), verify the top `verify_top_k` candidates
with ORB + RANSAC and add `verify_weight` x their inlier score (`geometry.py`) and, within one
sequence, `local_weight` x their local block score (`local_match.py`); the best is a
loop when its score reaches `threshold`. Scores are in standard deviations of the query's own
row, so one threshold suits every model and length; `lcd detect` takes the one calibrated on the
model's held-out training data.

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
   beta becomes a key frame and the frame after it the new reference, unless that
   one is itself below beta against the key frame (a key frame too: frames far apart).

State. Everything the detector remembers is one `DetectorState` (state.py), changed only by
that module's pure steps; this class masks and encodes frames, keeps the search indexes that
mirror the state's Data(H) / Data(L) rows, and saves the state as a map file (mapstore.py).

Timing of `add` (one frame, batch 1): the encoding is dispatched, then, while the
encoder's program runs (on one core), the previous frame is stored and step 1's
search is queued on the device behind the encoding, so it starts the moment the
features exist; the features then come to the host for steps 2-5. Results equal
`add_features(*encoder.one(frame), shifted_low=detector.shifted_descriptors(frame))` (tested); the
frame an `add` returns for is stored by the next call that touches the map.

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
times; the map keeps its frames). Temporal consistency still applies, since the
queries form a sequence of their own. Each query is centred on the queries' running
mean rather than the map's, so a condition that shifts every query alike is removed.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from lcd_jax import geometry, words
from lcd_jax.config_utils import apply_overrides, deep_update
from lcd_jax.detector import mapstore, masking, word_row
from lcd_jax.detector import state as det_state
from lcd_jax.detector.config import default_config
from lcd_jax.detector.encoder import FeatureEncoder
from lcd_jax.detector.state import MODES, Detection, DetectorParams, DetectorState, Lookup  # noqa: F401 (re-exported)
from lcd_jax.errors import require
from lcd_jax.index import DTYPES, ExactIndex, dequantize, make_index, to_host


def _resolve_config(config):
  if config is None:
    return default_config()
  if isinstance(config, dict):
    return apply_overrides(default_config(), config)
  # A config from an older file may lack newer fields: fill them from the defaults.
  merged = default_config().to_dict()
  return ml_collections.ConfigDict(deep_update(merged, config.to_dict() if hasattr(config, "to_dict") else dict(config)))


def _check_config(c) -> None:
  require(c.mode in MODES, f"detector mode {c.mode!r}: use one of {', '.join(MODES)}")
  require(int(c.sequence) >= 0, f"detector sequence={c.sequence}: a trajectory has at least 1 query (0 = auto)")
  require(int(c.verify_top_k) >= 1, f"detector verify_top_k={c.verify_top_k}: verify at least 1 candidate")
  require(float(c.local_weight) >= 0, f"detector local_weight={c.local_weight}: use a weight >= 0 (0 = off)")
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
  require(float(c.words_weight) >= 0, f"detector words_weight={c.words_weight}: use a weight >= 0 (0 = no word row)")
  require(float(c.words_agree_high) > float(c.words_agree_low),
          f"detector words_agree_high={c.words_agree_high} must exceed words_agree_low={c.words_agree_low}")


@jax.jit
def _centred_device(x_1xD, mu_D):
  """`state.centred` of one feature on the device (float32, the same formula)."""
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
  vocabulary: ORB words (`lcd_jax.words.Vocabulary`, e.g. `calibration.vocabulary_for(workdir, ...)`)
    for the word row of mode sequence (word_row.py); None, `words_weight = 0` or geometric
    verification off: no word row.
  `detector.state` is the `DetectorState` after every frame it has stored.
  """

  def __init__(self, config, model, *, masker=None, vocabulary=None):
    config = _resolve_config(config)
    _check_config(config)
    self.config = ml_collections.FrozenConfigDict(config)
    self.params = DetectorParams.of(self.config)
    self.encoder = model if isinstance(model, FeatureEncoder) else FeatureEncoder(model)
    self.masker = masker if masker is not None else masking.make_masker(
        self.config.mask, **{k: self.config.motion[k] for k in ("model", "threshold", "scale", "dilate", "min_area")})
    self.geometry_skipped: str | None = None   # why frames were not verified (too small), once known
    p = self.params
    require(vocabulary is None or isinstance(vocabulary, words.Vocabulary),
            f"LoopDetector: vocabulary must be a lcd_jax.words.Vocabulary (words.load(path)), not {type(vocabulary).__name__}")
    self.vocabulary = vocabulary if (p.mode == "sequence" and p.words_weight > 0 and p.geometric) else None
    self.reset()

  # ------------------------------------------------------------------ state

  def reset(self) -> None:
    """Empties the map (a new run)."""
    self._set_state(det_state.empty(self.params, *self.encoder.dims, n_words=self.n_words))
    self.masker.reset()

  def _set_state(self, state: DetectorState) -> None:
    """A new state, with fresh indexes and ORB cache (they mirror it)."""
    self._state = state
    d_low = self.encoder.dims[0]
    storage = {"dtype": self.params.high_dtype} if self.config.index == "exact" else {}
    self._high_index = make_index(self.config.index, state.high.buffer.shape[1], **storage)   # id = key-frame number
    self._low_index = make_index(self.config.index, d_low) if self.params.mode == "single" else None
    self._frame_features = det_state.FrameFeatures(self.params.geometry)
    self._mu_dev = None
    self._deferred = None   # the last add()'s frame, stored by _flush()
    self._sync()

  def _sync(self) -> None:
    """Brings the indexes up to the state's rows (appends only) and the device copy of the mean."""
    s = self._state
    if len(self._high_index) < s.high.n:
      a = len(self._high_index)
      stored, scales = s.high.view[a:], None if s.high_scales is None else s.high_scales.view[a:]
      if isinstance(self._high_index, ExactIndex):
        self._high_index.add_stored(stored, scales)
      else:
        self._high_index.add(dequantize(stored, scales))
    if self._low_index is not None and len(self._low_index) < s.low.n:
      self._low_index.add(s.low.view[len(self._low_index):])
    if self._mu_dev is None and s.mu is not None:
      self._mu_dev = jax.device_put(s.mu)

  @property
  def state(self) -> DetectorState:
    self._flush()
    return self._state

  def _update(self, state: DetectorState) -> None:
    self._state = state
    self._sync()

  def _flush(self) -> None:
    """Stores the frame the last `add` left to store: `add` stores each frame while the next one
    is being encoded (the encoder leaves a core idle; ~30 us a frame off the critical path), and
    everything that reads the map calls this first, so the deferral is never seen."""
    d = self._deferred
    if d is not None:
      self._deferred = None
      frame, words = d
      self._update(det_state.insert(self.params, self._state, *frame, words=words))

  def __len__(self) -> int:
    return self._state.n_frames + (self._deferred is not None)

  def sequence_length(self, in_sequence: bool = True) -> int:
    """Queries per trajectory of the next query (mode sequence): the config's, or (sequence = 0) the
    one the stream's last 100 frames pick, 15 for queries of another traversal."""
    return det_state.sequence_length(self.params, self.state, in_sequence)

  @property
  def center(self) -> tuple[np.ndarray, np.ndarray] | None:
    """(mu_low, mu_high) the features are centred on, or None (not known yet / center = none)."""
    return self.state.mu

  def calibrate(self, frames) -> None:
    """Sets the centring mean from frames (masked and encoded like the stream), before the first frame.
    For a map of one traversal that another will query, pass the map's own frames (`process_sequence`
    does); the queries are then centred on their own running mean (`state.query_mean`)."""
    require(len(self) == 0, "LoopDetector.calibrate: call it before the first frame (or after reset())")
    frames = np.asarray(frames)
    require(frames.ndim == 3 and len(frames) > 0, f"calibrate: expected (N, H, W) frames, got shape {frames.shape}")
    filled, _ = masking.apply_masking(frames, self.masker, self.config.fill)
    self.masker.reset()
    low, high = self.encoder.many(filled)
    self.set_center(low.mean(0), high.mean(0))

  def new_query_traversal(self) -> None:
    """Queries that follow belong to another traversal of the map (e.g. the night after the
    winter): their running mean, sequence rows and word agreement start afresh."""
    self._flush()
    self._update(det_state.new_query_traversal(self._state))

  def set_center(self, mu_low, mu_high) -> None:
    """Sets the centring mean directly (raw, uncentred feature space)."""
    d_low, d_high = self.encoder.dims
    mu_low, mu_high = np.asarray(mu_low, np.float32).reshape(-1), np.asarray(mu_high, np.float32).reshape(-1)
    require(mu_low.shape == (d_low,) and mu_high.shape == (d_high,),
            f"set_center: expected means of sizes {d_low} and {d_high}, got {mu_low.shape} and {mu_high.shape}")
    require(not self.state.pending, "set_center: warm-up frames are waiting for the mean already; set it "
                                    "before the first frame (or after reset())")
    self._mu_dev = None
    self._update(det_state.with_center(self.state, mu_low, mu_high))

  @property
  def n_keyframes(self) -> int:
    return self.state.n_keyframes

  @property
  def keyframes(self) -> np.ndarray:
    """Frame ids of the key frames."""
    s = self.state
    return s.t.view[s.keyframes.view]

  @property
  def frame_ids(self) -> np.ndarray:
    """Frame ids of every frame in the map (warm-up frames included)."""
    s = self.state
    return np.r_[s.t.view, np.array([p.t for p in s.pending], np.int64)]

  # ------------------------------------------------------------------ public streaming API

  def add(self, image, t: int | None = None) -> Detection | None:
    """Streams one frame: query the map (frames older than the exclusion window), then insert it."""
    image = np.asarray(image)
    require(image.ndim == 2, f"LoopDetector.add: expected one grey (H, W) frame, got shape {image.shape}")
    image = self.prepare_frame(image)
    low_d, high_d = self.encoder.start(image)
    self._flush()   # the previous frame, while this one encodes
    # The first-stage search is queued behind the encoding, before the features come to the host.
    started = self._start_search(low_d, high_d, len(self) - self.params.exclude)
    words = self.word_vector(image)   # ORB on the host while the encoder runs
    low, high = to_host(low_d, high_d)
    shifted = self.shifted_descriptors(image)
    return self._add(low[0], high[0], t, image, started, defer=True, shifted_low=shifted, words=words).detection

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
    return self.query_features(low, high, image=image, shifted_low=self.shifted_descriptors(image)).detection

  # ------------------------------------------------------------------ feature-level API (batch helpers, sweeps)

  def add_features(self, low, high, t: int | None = None, image=None, shifted_low=None) -> Lookup:
    """`add` for precomputed (already masked) raw encoder features; shifted_low: the frame's
    `encoder.shifted` descriptors for shift search (None: the frame is matched unshifted only)."""
    self._flush()
    return self._add(low, high, t, image, None, shifted_low=shifted_low, words=self.word_vector(image))

  def query_features(self, low, high, image=None, query_t: int | None = None, shifted_low=None) -> Lookup:
    """`query` for precomputed raw encoder features (shifted_low as in `add_features`)."""
    self._flush()
    return self._query(low, high, max_frame=len(self) - 1,
                       query_t=self._state.n_queries if query_t is None else int(query_t), image=image,
                       in_sequence=False, shifted_low=shifted_low, words=self.word_vector(image))

  def insert_features(self, low, high, t: int | None = None, image=None, keyframe: bool | None = None,
                      words=None) -> None:
    """Appends a frame (raw encoder features) to Data(L), and to Data(H) when it is a key frame.

    keyframe: None = seed 001's beta rule; True / False force the decision. words: the frame's
    `word_vector`, when already known (None: from image)."""
    self._flush()
    frame = self._checked_frame(low, high, t, image)
    if words is None:
      words = self.word_vector(frame[3])
    elif self.vocabulary is not None:
      words = np.asarray(words, np.float32).reshape(-1)
      require(words.shape == (self.n_words,), f"insert_features: words has {words.size} values, the detector's "
                                              f"vocabulary {self.n_words}; pass det.word_vector(image) or None")
    else:
      words = None   # no word row: nothing to keep
    self._update(det_state.insert(self.params, self._state, *frame, keyframe, words=words))

  def prepare_frame(self, image_HxW: np.ndarray) -> np.ndarray:
    """A grey frame as the map stores it: uint8, dynamic objects masked and filled (advances the masker)."""
    require(image_HxW.ndim == 2, f"LoopDetector: expected one grey (H, W) frame, got shape {image_HxW.shape}")
    if image_HxW.dtype != np.uint8:
      a = np.asarray(image_HxW, np.float32)
      image_HxW = np.clip(np.rint(a * 255.0 if a.max() <= 1.0 else a), 0, 255).astype(np.uint8)
    mask = self.masker(image_HxW)
    return masking.fill(image_HxW, mask, self.config.fill)

  # ------------------------------------------------------------------ internals

  def shifted_descriptors(self, image) -> np.ndarray | None:
    """(K, D) raw descriptors of a prepared frame slid sideways, for shift search (None when it is off)."""
    return self.encoder.shifted(image, self.params.shift)

  @property
  def n_words(self) -> int:
    """Size of the word vocabulary in use (0: no word row)."""
    return 0 if self.vocabulary is None else len(self.vocabulary)

  def word_weight(self, in_sequence: bool = True) -> float:
    """The word row's weight for the next query (word_row.py; 0 without a word row)."""
    if self.vocabulary is None:
      return 0.0
    p, s = self.params, self.state
    return word_row.weight(s.agreement if in_sequence else s.query_agreement, p.words_weight,
                           p.words_agree_low, p.words_agree_high, in_sequence=in_sequence)

  def word_vector(self, image) -> np.ndarray | None:
    """The word vector of a prepared frame (None: no word row, no frame, or too small for ORB); the
    frame's own verification, if its query checks a candidate, reuses its ORB features."""
    if self.vocabulary is None or image is None or not geometry.usable(np.shape(image), self.params.geometry)[0]:
      return None
    return words.vectors(self.vocabulary, [self._frame_features.of_image(image).descriptors])[0]

  def _add(self, low, high, t, image, started, defer: bool = False, shifted_low=None, words=None) -> Lookup:
    n = len(self)
    frame = self._checked_frame(low, high, t, image)
    # The stored copy: its ORB features, kept by the verification, are then found again by identity.
    found = self._query(frame[0], frame[1], max_frame=n - self.params.exclude, query_t=frame[2],
                        image=image if frame[3] is None else frame[3], started=started, shifted_low=shifted_low,
                        words=words)
    if defer:
      self._deferred = (frame, words)
    else:
      self._update(det_state.insert(self.params, self._state, *frame, words=words))
    return found

  def _checked_frame(self, low, high, t, image) -> tuple:
    """(low, high, t, image) of a frame about to be stored (flattened; t defaults to the frame index;
    image kept only for geometric verification), or a one-line error."""
    low = np.asarray(low, np.float32).reshape(-1)
    high = np.asarray(high, np.float32).reshape(-1)
    s = self._state
    t = len(self) if t is None else int(t)
    last = s.pending[-1].t if s.pending else (int(s.t.view[-1]) if s.t.n else None)
    require(last is None or t > last, f"LoopDetector: frame id t={t} must increase (last was {last})")
    # A copy: a caller that refills one buffer frame after frame must not rewrite the stored frames.
    return low, high, t, (None if not self.params.geometric or image is None else np.array(image, np.uint8))

  def _query(self, low, high, *, max_frame: int, query_t: int, image, started=None, in_sequence: bool = True,
             shifted_low=None, words=None) -> Lookup:
    p, s = self.params, self._state
    first_stage = None
    if p.mode != "sequence" and max_frame >= 0 and s.n_frames:
      if s.pending:   # the warm-up ends with the first query that needs the map
        self._update(det_state.finish_warmup(p, s))
      first_stage = started() if started is not None else self._search_first_stage(low, high, max_frame,
                                                                                    in_sequence)
    state, found = det_state.query(p, self._state, low, high, max_frame=max_frame, query_t=query_t, image=image,
                                   in_sequence=in_sequence, first_stage=first_stage,
                                   frame_features=self._frame_features, shifted_low=shifted_low, words=words)
    if found.verify_skipped is not None:
      self.geometry_skipped = found.verify_skipped
    self._update(state)
    return found

  def _search_first_stage(self, low, high, max_frame: int, in_sequence: bool = True):
    """The index's first-stage hits for a frame on the host (None: nothing to search), centred as
    `det_state.query` centres it."""
    p, s = self.params, self._state
    mu = None if in_sequence else det_state.query_mean(p, det_state.with_query(p, s, low, high))
    low_c, high_c = det_state.centred(p, s, low, high, mu)
    if p.mode == "two_tier":
      n_ok = det_state.keyframes_by(s, max_frame)
      return self._high_index.search(high_c[None], min(p.top_k, n_ok), max_id=n_ok - 1) if n_ok else None
    return self._low_index.search(low_c[None], 1, max_id=max_frame)

  def _start_search(self, low_d, high_d, max_frame: int):
    """Dispatches the lookup's first-stage search (Data(H) in two_tier mode, Data(L) in single)
    for a frame whose features are still being computed on the device, centred there: returns
    the waiting function, or None when the lookup must search itself (nothing to search, warm-up
    frames held back, or a backend without `search_started`)."""
    p, s = self.params, self._state
    if max_frame < 0 or s.pending or s.low.n == 0 or p.mode == "sequence":
      return None
    if p.mode == "two_tier":
      index, n_ok = self._high_index, det_state.keyframes_by(s, max_frame)
      q, k, max_id = (low_d if p.data_h == "low" else high_d), min(p.top_k, n_ok), n_ok - 1
      if n_ok == 0:
        return None
    else:
      index, q, k, max_id = self._low_index, low_d, 1, max_frame
    if not hasattr(index, "search_started"):
      return None
    if p.center == "mean":
      q = _centred_device(q, self._mu_dev[0 if q is low_d else 1])
    return index.search_started(q, k, max_id)

  # ------------------------------------------------------------------ persistence (mapstore.py: the file)

  def save(self, path: str) -> None:
    """Writes the whole map atomically (a crash keeps the previous file)."""
    header, arrays = mapstore.to_arrays(self.state)
    header.update({"config": self.config.to_dict(), "fingerprint": self.encoder.fingerprint(),
                   "input_size": list(self.encoder.input_size), "dims": list(self.encoder.dims)})
    prev = self.masker.state() if hasattr(self.masker, "state") else None   # stateless maskers have none
    if prev is not None:
      arrays["motion_prev"] = prev
    if self.vocabulary is not None:
      arrays["word_centres"], arrays["word_idf"] = self.vocabulary.centres, self.vocabulary.idf
      header["word_settings"] = self.vocabulary.settings
    mapstore.write_map(path, header, arrays)

  @classmethod
  def load(cls, path: str, model, *, masker=None, config_overrides: dict | None = None) -> "LoopDetector":
    """A detector that resumes the map saved at `path`; `model` must be the one that built it.

    config_overrides: e.g. {"alpha": 0.85} to change thresholds on resume."""
    header, arrays = mapstore.read_map(path)
    config = ml_collections.ConfigDict(header["config"])
    if "shift_steps" not in config:   # a map saved before shift search: its threshold was fitted without it
      config.shift_steps = 0
    if "local_weight" not in config:   # a map saved before the local block check: the same
      config.local_weight = 0.0
    if config_overrides:
      config = apply_overrides(config, config_overrides)
    encoder = model if isinstance(model, FeatureEncoder) else FeatureEncoder(model)
    require(list(encoder.input_size) == header["input_size"] and list(encoder.dims) == header["dims"],
            f"{path}: the map was built by a model with input {header['input_size']} and features "
            f"{header['dims']}, not {list(encoder.input_size)} / {list(encoder.dims)}; pass the workdir that built it")
    require(encoder.fingerprint() == header["fingerprint"],
            f"{path}: the map was built by a different model (parameters differ); pass the workdir that built it")
    vocabulary = None
    if "word_centres" in arrays:   # the words its frames were described with (version 4)
      vocabulary = words.checked(arrays["word_centres"], arrays["word_idf"], header.get("word_settings", {}), path)
    det = cls(config, encoder, masker=masker, vocabulary=vocabulary)
    det._set_state(mapstore.from_arrays(det.params, header, arrays, path, *encoder.dims, n_words=det.n_words))
    if "motion_prev" in arrays and hasattr(det.masker, "restore"):
      det.masker.restore(arrays["motion_prev"])
    return det


def save_map(detector: LoopDetector, path: str) -> None:
  detector.save(path)


def load_map(path: str, model, *, masker=None, config_overrides: dict | None = None) -> LoopDetector:
  return LoopDetector.load(path, model, masker=masker, config_overrides=config_overrides)
