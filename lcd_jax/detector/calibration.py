"""The detector's threshold, calibrated on the model's own held-out data, and a ready detector.

Scores of `mode = sequence` are in standard deviations of each query's row plus the inlier
bonus (and, within one sequence, the local block bonus), so one threshold nearly suits every model; the calibrated one is the `QUANTILE` of
the scores of false candidates (a wrong match, or any match of a query with no loop) on
the validation splits of the datasets the model was trained on, which it has not seen.
Frames too small to verify (Nordland's 64 x 32) never get the bonus, so they have a
threshold of their own ("unverified" beside "verified"). Both are stored in
`<workdir>/detector_calibration.json` with the settings they hold for; the file keeps the last
`MAX_FITS` fits, one per settings (e.g. with and without sequence matching), so alternating
between ordered and unordered data does not refit each time. Across traversals the local block
check is off, so their threshold is a fit without it (`threshold_for(..., in_sequence=False)`).

The word row's vocabulary (word_row.py) is learnt on the same training frames that centre the
features, from the verification's ORB descriptors, and stored beside it in
`<workdir>/word_vocabulary.npz`. The threshold is fitted without the word row: where the words
count, a fused row's false peaks are lower than the model's alone (the model's row is heavier-tailed),
so the threshold is conservative there and exact where the words are silent (across seasons, day and night).
"""

from __future__ import annotations

import json
import os
import sys

import numpy as np

from lcd_jax import geometry, words
from lcd_jax.data import mixture
from lcd_jax.data.dataset import IN_SEQUENCE
from lcd_jax.detector.detector import LoopDetector
from lcd_jax.detector.encoder import FeatureEncoder
from lcd_jax.detector.evaluate import calibration_frames, process_sequence
from lcd_jax.errors import LcdError, require
from lcd_jax.detector import auto_length
from lcd_jax.eval.protocol import true_positive_mask
from lcd_jax.io_utils import atomic_write_json

FILE = "detector_calibration.json"
VOCABULARY_FILE = "word_vocabulary.npz"
VOCABULARY_SIZE = 500
QUANTILE = 0.995      # the demo's model on world 4: precision 0.987 at recall 0.255 (at weight 2, 0.99: 0.935 at 0.318)
MAX_FITS = 8         # settings kept in one calibration file
MAX_QUERIES = 1500    # per dataset part: enough for a 0.5% quantile, a few seconds each
MAX_PARTS = 3         # of each kind (verified or not, in-sequence or across traversals): the first ones
SCORING = 3          # raised when the thresholds change under the same settings (2: traversal centring, 3: MAX_PARTS)
KEYS = ("mode", "sequence", "verify_top_k", "verify_weight", "local_weight", "size_correction", "shift_steps",
        "shift_fraction", "shift_penalty", "center", "mask", "fill")


def _settings(config) -> dict:
  out = {**{k: config[k] for k in KEYS}, "geometric": bool(config.geometric.enabled), "scoring": SCORING}
  if int(config.sequence) == 0:   # the automatic rule's constants: a changed rule refits the threshold
    out["auto_length"] = [list(auto_length.AUTO_LENGTHS), list(auto_length.AUTO_BOUNDS), auto_length.CHANGE_FRAMES]
  return out


def _kind(config, image_size) -> str:
  """"verified" when the detector will check frames of this size geometrically, else "unverified"."""
  usable, _ = geometry.usable(image_size, geometry.GeometricParams.of(config.geometric))
  return "verified" if config.geometric.enabled and usable else "unverified"


def _vocabulary_settings(model, orb: geometry.GeometricParams) -> dict:
  return {"size": VOCABULARY_SIZE, "data": str(model.config.data), "split": str(model.config.split),
          "input_size": [int(v) for v in model.config.model.input_size],
          "orb": {"n_features": orb.n_features, "min_height": orb.min_height}}


def vocabulary_for(workdir: str | None, model, config, *, image_size=None,
                   progress: bool = True) -> words.Vocabulary | None:
  """The word vocabulary of the detector's word row: `<workdir>/word_vocabulary.npz` when it holds
  for these ORB settings, else learnt now on the model's training frames and written there
  (atomically). None when the config uses no word row, or frames of `image_size` (H, W) are too
  small for ORB (they get no words)."""
  if config.mode != "sequence" or float(config.words_weight) <= 0 or not config.geometric.enabled:
    return None
  params = geometry.GeometricParams.of(config.geometric)
  if image_size is not None and not geometry.usable(image_size, params)[0]:
    return None
  settings = _vocabulary_settings(model, params)
  path = None if workdir is None else os.path.join(workdir, VOCABULARY_FILE)
  if path is not None and os.path.exists(path):
    try:
      vocab = words.load(path)
      if vocab.settings == settings:
        return vocab
    except LcdError as e:   # learnt again below, over it
      print(f"detector: {e}", file=sys.stderr)
  try:
    frames = calibration_frames(model, "train")
    if progress:
      print(f"detector: learning {VOCABULARY_SIZE} ORB words on {len(frames)} training frames"
            + (f" -> {path}" if path else ""), file=sys.stderr)
    vocab = words.fit([geometry.orb_features(f, params).descriptors for f in frames], size=VOCABULARY_SIZE,
                      settings=settings)
  except LcdError as e:   # e.g. the training data is not on this machine
    print(f"detector: no word row (its vocabulary needs the model's training frames): {e}", file=sys.stderr)
    return None
  if path is not None:
    words.save(path, vocab)
  return vocab


def fit_threshold(model, config, *, quantile: float = QUANTILE, progress: bool = True,
                  encoder: FeatureEncoder | None = None) -> dict:
  """{"thresholds": {kind: T}, "quantile", "n_false": {kind: n}, "data", "settings"} from the
  model's validation splits (a kind without data is absent), without the word row. encoder: the
  model's, if one is compiled already."""
  require(0.0 < quantile < 1.0, f"calibration quantile {quantile}: use a value in (0, 1)")
  parts = [ds for ds in mixture.load_parts(model.config.data, split="val") if ds.gt is not None and ds.gt.any()]
  require(len(parts) > 0, f"{model.config.data}: the model's training data has no validation split with loops "
                          "to calibrate the detector on; pass --threshold T (or --config.threshold=T)")
  if int(config.sequence) != 1 and any(ds.ordered for ds in parts):
    parts = [ds for ds in parts if ds.ordered]   # sets of place pairs (VPR-Bench) are not streams to match in order
  counts, kept = {}, []
  for ds in parts:   # a few parts of each kind hold enough false candidates; more would only cost time
    key = (_kind(config, ds.image_size), ds.protocol)
    counts[key] = counts.get(key, 0) + 1
    if counts[key] <= MAX_PARTS:
      kept.append(ds)
  parts = kept
  if float(config.local_weight) > 0 and any(ds.protocol == IN_SEQUENCE for ds in parts):
    # Verified parts across traversals never get the local bonus that this fit is for.
    parts = [ds for ds in parts if ds.protocol == IN_SEQUENCE or _kind(config, ds.image_size) == "unverified"]
  cfg = config.copy_and_resolve_references()
  cfg.threshold = -1e9   # every candidate verified: the scores as they would be just above the threshold
  false_scores, names = {"verified": [], "unverified": []}, []
  centre = calibration_frames(model, "train") if cfg.center == "mean" else None
  encoder = encoder or FeatureEncoder(model)   # one compiled encoder and one centring mean for every part
  mean = None
  for ds in parts:
    if ds.protocol == IN_SEQUENCE:
      cfg.exclude = int(ds.exclude) if ds.exclude > 0 else int(cfg.exclude)
      n = min(len(ds.frames), MAX_QUERIES)
      frames, queries, gt = ds.frames[:n], None, np.tril(ds.gt[:n, :n], -1)
    else:
      n = min(len(ds.queries), MAX_QUERIES)
      frames, queries, gt = ds.frames, ds.queries[:n], ds.gt[:n]
    det = LoopDetector(cfg, encoder)
    if mean is not None:
      det.set_center(*mean)
    elif centre is not None:
      det.calibrate(centre)
      mean = det.center
    r = process_sequence(det, frames, queries, progress=progress)
    tol = ds.tolerance if ds.protocol == IN_SEQUENCE else 0
    declared = r.raw_candidates >= 0
    wrong = declared & ~true_positive_mask(r.raw_candidates, gt, tol)
    false_scores[_kind(cfg, ds.image_size)].append(r.raw_scores[wrong])
    names.append(ds.name)
  pools = {k: np.concatenate(v) for k, v in false_scores.items() if v and sum(len(a) for a in v)}
  require(len(pools) > 0, "calibration: no false candidate on the validation data; pass --threshold T")
  return {"thresholds": {k: float(np.quantile(v, quantile)) for k, v in pools.items()}, "quantile": quantile,
          "n_false": {k: int(len(v)) for k, v in pools.items()}, "data": names, "settings": _settings(config)}


def threshold_for(workdir: str, model, config, image_size, *, in_sequence: bool = True, progress: bool = True,
                  encoder: FeatureEncoder | None = None) -> tuple[float, str]:
  """(threshold for frames of `image_size`, where it came from): `<workdir>/detector_calibration.json`
  when it holds for `config`'s settings, else fitted now and written there (atomically). Frames too
  small to verify, where the calibration data has none: its frames scored without verification.
  Across traversals (in_sequence=False) the local block check is off, so the fit is without it too."""
  path = os.path.join(workdir, FILE)
  if not in_sequence and float(config.local_weight) > 0:
    config = config.copy_and_resolve_references()
    config.local_weight = 0.0
  saved = _fit_for(path, model, config, progress, encoder)
  kind = _kind(config, image_size)
  if kind == "unverified" and kind not in saved["thresholds"]:
    plain = config.copy_and_resolve_references()
    plain.geometric.enabled = False
    saved = _fit_for(path, model, plain, progress, encoder)
    return float(saved["thresholds"][kind]), f"{path} (unverified: its frames scored without verification)"
  if kind in saved["thresholds"]:
    return float(saved["thresholds"][kind]), f"{path} ({kind})"
  other = next(iter(saved["thresholds"]))
  return float(saved["thresholds"][other]), f"{path} ({other}: no {kind} frames in the calibration data)"


def _fit_for(path: str, model, config, progress: bool, encoder) -> dict:
  """The fit in the calibration file at `path` that holds for `config`, else one fitted now and
  written there beside the others."""
  fits = []
  if os.path.exists(path):
    try:
      with open(path) as f:
        data = json.load(f)
    except (OSError, ValueError) as e:   # fitted again below, over it
      print(f"detector: {path} is unreadable ({type(e).__name__}); calibrating again", file=sys.stderr)
      data = {}
    fits = data.get("fits", [data]) if isinstance(data, dict) else []   # one fit (before 2026-12-22): a list of one
    fits = [fit for fit in fits if isinstance(fit, dict) and isinstance(fit.get("settings"), dict)
            and fit["settings"].get("scoring") == SCORING]   # fits of an older scoring never hold again
  settings = _settings(config)
  holds = lambda fit: fit.get("settings") == settings and fit.get("quantile") == QUANTILE and "thresholds" in fit
  saved = next((fit for fit in fits if holds(fit)), None)
  if saved is None:
    print(f"detector: calibrating the threshold on {model.config.data} (validation splits) -> {path}",
          file=sys.stderr)
    saved = fit_threshold(model, config, progress=progress, encoder=encoder)
    others = [fit for fit in fits if fit.get("settings") != settings]
    atomic_write_json(path, {"fits": (others + [saved])[-MAX_FITS:]})
  return saved


def make_detector(model, config, *, workdir: str | None = None, threshold: float | None = None,
                  image_size=None, in_sequence: bool = True, centre_frames: str = "train",
                  progress: bool = True) -> tuple[LoopDetector, str]:
  """A detector for `model`, centred on `centre_frames` (train / none / a spec) and, in mode
  sequence, with `threshold` or the model's calibrated one for frames of `image_size` (H, W) of an
  in-sequence stream or not. Returns (detector, threshold source)."""
  config = config.copy_and_resolve_references()
  if not in_sequence:
    config.local_weight = 0.0   # off across traversals: a saved map then says so, as its threshold does
  source = "config"
  encoder = FeatureEncoder(model)   # compiled once, for the calibration and the detector
  vocabulary = (vocabulary_for(workdir, model, config, image_size=image_size, progress=progress)
                if workdir is not None else None)
  if config.mode == "sequence":
    if threshold is not None:
      config.threshold, source = float(threshold), "given"
    elif workdir is not None:
      require(image_size is not None, "make_detector: pass image_size=(H, W) of the frames to pick the threshold")
      try:
        config.threshold, source = threshold_for(workdir, model, config, image_size, in_sequence=in_sequence,
                                                 progress=progress, encoder=encoder)
      except LcdError as e:   # no held-out data with loops: the config's threshold, and why
        source = f"config ({e})"
        print(f"detector: threshold {float(config.threshold)} from the config: {e}", file=sys.stderr)
  det = LoopDetector(config, encoder, vocabulary=vocabulary)
  if det.config.center == "mean":
    try:
      frames = calibration_frames(model, centre_frames)
    except LcdError as e:   # e.g. the training data is not on this machine: the warm-up mean instead
      frames = None
      print(f"detector: centring on the stream's first {int(det.config.center_frames)} frames (across traversals: "
            f"the map's), for the centring frames are not readable: {e}", file=sys.stderr)
    if frames is not None:
      det.calibrate(frames)
  return det, source
