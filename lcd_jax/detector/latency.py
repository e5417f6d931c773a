"""Per-frame latency of the online detector with a large map (for `lcd bench`'s detector section)."""

from __future__ import annotations

import time

import numpy as np


def smooth_images(rng, n: int, size: tuple[int, int]) -> np.ndarray:
  """n smooth random grey frames (bicubic upsampling of coarse noise)."""
  import cv2
  h, w = size
  base = rng.random((n, max(2, h // 8), max(2, w // 8))).astype(np.float32)
  return np.stack([(np.clip(cv2.resize(b, (w, h), interpolation=cv2.INTER_CUBIC), 0, 1) * 255).astype(np.uint8)
                   for b in base])


def measure_latency(detector, n_map: int = 10000, *, n_queries: int = 200, warmup: int = 20,
                    keyframe_every: int = 5, images: np.ndarray | None = None, seed: int = 0) -> dict:
  """p50 / p95 wall time (ms) of `add(image)` = mask + encode + query + insert, batch 1,
  with `n_map` frames already in the map.

  A fresh detector with `detector`'s config, model and masker is filled with
  `n_map` descriptors (jittered features of real encodings, one key frame every
  `keyframe_every` frames, so Data(H) holds n_map / keyframe_every entries),
  then `warmup` + `n_queries` frames (`images`, default smooth random frames at
  the model's input size) are added one by one; compilation is excluded.
  The exclusion window is set so every query searches the whole map.
  """
  from lcd_jax.detector.detector import LoopDetector
  rng = np.random.default_rng(seed)
  config = detector.config.as_configdict()   # a mutable copy
  config.exclude = 1
  det = LoopDetector(config, detector.encoder, masker=detector.masker, vocabulary=detector.vocabulary)
  if detector.center is not None:
    det.set_center(*detector.center)
  size = detector.encoder.input_size
  base = smooth_images(rng, 64, size)
  low0, high0 = detector.encoder.many(base)
  words0 = [det.word_vector(b) for b in base]   # ORB once per distinct frame, not per stored copy

  def jitter(a, scale):
    x = a + scale * rng.standard_normal(a.shape).astype(np.float32) * np.abs(a).mean()
    return x / np.linalg.norm(x, axis=1, keepdims=True)

  block = 1000
  for a in range(0, n_map, block):
    m = min(block, n_map - a)
    idx = rng.integers(0, len(base), m)
    lows, highs = jitter(low0[idx], 0.3), jitter(high0[idx], 0.3)
    for i in range(m):
      det.insert_features(lows[i], highs[i], keyframe=((a + i) % keyframe_every == 0),
                          image=base[idx[i]] if config.geometric.enabled else None, words=words0[idx[i]])
  frames = smooth_images(rng, warmup + n_queries, size) if images is None else np.asarray(images)
  times = []
  for i in range(warmup + n_queries):
    img = frames[i % len(frames)]
    t0 = time.perf_counter()
    det.add(img)
    dt = time.perf_counter() - t0
    if i >= warmup:
      times.append(dt)
  times_ms = np.asarray(times) * 1e3
  return {"p50_ms": float(np.percentile(times_ms, 50)), "p95_ms": float(np.percentile(times_ms, 95)),
          "n_map": int(n_map), "n_keyframes": int(det.n_keyframes), "n_queries": int(n_queries),
          "input_size": list(size), "mode": str(config.mode), "mask": str(config.mask)}
