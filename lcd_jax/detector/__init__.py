"""The online loop detector: sequence-matched, geometrically verified search (default), seed
001's two-tier pipeline (key frames, Data(H) / Data(L), temporal consistency), dynamic-object
masking, a calibrated threshold (calibration.make_detector), map save / load.

    import lcd_jax
    det = lcd_jax.LoopDetector(None, lcd_jax.load("runs/ae"))   # defaults: configs/detector.py
    for t, frame in enumerate(stream):
      loop = det.add(frame, t)          # Detection(query, match, score, verified) or None
    det.save("map.npz")                 # atomic; LoopDetector.load("map.npz", model) resumes
    det.state                           # DetectorState: everything it remembers, as arrays

The steps themselves are pure functions of (params, state, features) in `state.py`
(`state.add(det.params, det.state, low, high)` -> (new state, Lookup)).
"""

from lcd_jax.detector.config import default_config
from lcd_jax.detector.detector import LoopDetector, load_map, save_map
from lcd_jax.detector.state import Detection, DetectorParams, DetectorState, Lookup
from lcd_jax.detector.evaluate import evaluate_result, process_sequence, run_sequence, single_stage
from lcd_jax.detector.latency import measure_latency

__all__ = ["LoopDetector", "DetectorState", "DetectorParams", "Detection", "Lookup", "default_config", "run_sequence", "process_sequence",
           "evaluate_result", "single_stage", "measure_latency", "save_map", "load_map"]
