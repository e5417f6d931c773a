"""`lcd bench`: speed of encoding, training, search, rendering and storage, in one run.

Each section is a plain function `section(ctx) -> dict` whose keys are merged
into the result; `SECTIONS` lists them in run order. To add one (e.g. the
detector), write a function and append it to `SECTIONS`.

Timing: wall clock (`time.perf_counter`), compilation excluded (one warm-up
call first), the median over repeats; a figure and its reference (PyTorch, or
the plain XLA implementation) are measured in alternating rounds in the same
process, so that slow drift in the machine's load hits both. Heavy contention
does not hit them alike (PyTorch's thread pool stalls when another process takes
a core; XLA:CPU runs these loops on one thread), so ratios are only meaningful
on an idle machine: the load average before and after is recorded with the
machine, versions and batch sizes.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import sys
import time
from typing import Callable

import numpy as np

from lcd_jax.io_utils import atomic_write_json

IMAGE_SIZE = (96, 336)
ENCODE_BATCH = 256
TRAIN_BATCH = 32      # configs/deconvnet_ae.py batch_size
STEPS_PER_TIMING = 3  # train steps per timed call, dispatched back to back (JAX) / in turn (PyTorch)
SEARCH_DIM = 200      # the default descriptor: 5 channels x lca_dim 40
SEARCH_K = 10
SEARCH_SIZES = (10_000, 100_000, 1_000_000)


@dataclasses.dataclass
class Context:
  """What the sections share: options, a log, the model (built once) and earlier results."""
  quick: bool = False
  log: Callable[[str], None] = print
  results: dict = dataclasses.field(default_factory=dict)
  _model: tuple | None = None

  def repeats(self, full: int, quick: int) -> int:
    return quick if self.quick else full

  def model(self):
    """(module, variables) of the default autoencoder (seed 002 layers), random weights, seed 0."""
    if self._model is None:
      from lcd_jax.models.deconvnet import DeconvNetAE
      module = DeconvNetAE(input_size=IMAGE_SIZE)
      self._model = (module, random_variables(module, IMAGE_SIZE))
    return self._model


def random_variables(module, image_size, seed: int = 0) -> dict:
  """Variables of `module`: LeCun-normal kernels, small biases, drawn with numpy (a jitted
  `module.init` spends ~20 s compiling its threefry draws on a 2-core CPU)."""
  import jax
  import jax.numpy as jnp
  shapes = jax.eval_shape(module.init, jax.random.key(0), jnp.zeros((1,) + tuple(image_size) + (1,), jnp.float32))
  rng = np.random.default_rng(seed)

  def draw(path, a):
    name = str(path[-1])
    if "bias" in name:
      return (0.01 * rng.standard_normal(a.shape)).astype(np.float32)
    fan_in = int(np.prod(a.shape[:-1])) if "lca" not in str(path) else int(a.shape[1])
    return (rng.standard_normal(a.shape) / np.sqrt(max(fan_in, 1))).astype(np.float32)

  return jax.tree_util.tree_map_with_path(draw, shapes)


def _images(n: int, seed: int = 0) -> np.ndarray:
  return np.random.default_rng(seed).integers(0, 256, (n,) + IMAGE_SIZE, dtype=np.uint8)


def _median_time(fn: Callable[[], object], repeats: int) -> float:
  times = []
  for _ in range(repeats):
    t0 = time.perf_counter()
    fn()
    times.append(time.perf_counter() - t0)
  return float(np.median(times))


def _alternate(fns: dict, rounds: int, per_round: int = 1) -> dict:
  """Median seconds per call of each fn, measured in alternating rounds (A B A B ...)."""
  times = {k: [] for k in fns}
  for _ in range(rounds):
    for k, fn in fns.items():
      times[k].append(_median_time(fn, per_round))
  return {k: float(np.median(v)) for k, v in times.items()}


def _torch_or_none(ctx: Context, what: str):
  from lcd_jax.bench import torch_reference
  if not torch_reference.available():
    ctx.log(f"  {what}: PyTorch reference skipped (torch not installed: pip install 'lcd_jax[bench]')")
    return None
  import torch
  return torch


# ----------------------------------------------------------------------------- sections

def encode(ctx: Context) -> dict:
  """Descriptors of 96x336 frames: batch-256 throughput and batch-1 latency, lcd_jax vs PyTorch."""
  import jax
  import lcd_jax
  module, variables = ctx.model()
  images = _images(ENCODE_BATCH)
  fast = jax.jit(lambda v, x: lcd_jax.encode(module, v, x))
  plain_module = module.clone(backend="xla")
  plain = jax.jit(lambda v, x: lcd_jax.encode(plain_module, v, x))
  one = images[:1]
  z = np.asarray(fast(variables, images))                   # compile + warm up
  np.asarray(plain(variables, images))
  fast(variables, one).block_until_ready()
  fns = {"lcd_jax": lambda: fast(variables, images).block_until_ready(),
         "plain_xla": lambda: plain(variables, images).block_until_ready()}
  n_dev = jax.local_device_count()
  if n_dev > 1 and ENCODE_BATCH % n_dev == 0:
    # The batch split over the devices (on a CPU: one per core, see lcd_jax.api.data_parallel).
    parallel = lcd_jax.api.data_parallel(lcd_jax.encode)
    np.testing.assert_allclose(np.asarray(parallel(module, variables, images)), z, atol=1e-5)
    fns["lcd_jax"], fns["one_device"] = lambda: parallel(module, variables, images).block_until_ready(), fns["lcd_jax"]
  lat = {"lcd_jax": lambda: fast(variables, one).block_until_ready()}
  torch = _torch_or_none(ctx, "encode")
  out = {"batch_size": ENCODE_BATCH, "image_size": list(IMAGE_SIZE)}
  if torch is not None:
    from lcd_jax.bench import torch_reference
    ref = torch_reference.build(variables["params"], module.stages, module.input_size, module.activation)
    ref.eval()

    def run_ref(x_u8):
      with torch.no_grad():
        return ref.describe(torch.from_numpy(x_u8[:, None]).float() / 255.0)

    zt = run_ref(images).numpy()
    out["max_abs_diff_vs_reference"] = float(np.abs(zt - z).max())
    fns["reference"] = lambda: run_ref(images)
    lat["reference"] = lambda: run_ref(one)
    out["torch_threads"] = torch.get_num_threads()
  t = _alternate(fns, ctx.repeats(7, 3))
  n_lat = ctx.repeats(60, 15)
  tl = _alternate(lat, n_lat)
  out["images_per_s"] = ENCODE_BATCH / t["lcd_jax"]
  out["devices"] = n_dev if "one_device" in t else 1
  if "one_device" in t:
    out["one_device_images_per_s"] = ENCODE_BATCH / t["one_device"]
  out["plain_xla_images_per_s"] = ENCODE_BATCH / t["plain_xla"]
  out["latency_ms"] = 1e3 * tl["lcd_jax"]
  if "reference" in t:
    out["reference_images_per_s"] = ENCODE_BATCH / t["reference"]
    out["ratio"] = out["images_per_s"] / out["reference_images_per_s"]
    out["reference_latency_ms"] = 1e3 * tl["reference"]
  return {"encode": out}


def train_step(ctx: Context) -> dict:
  """One autoencoder step (MSE reconstruction, Adam) on a batch of 32, lcd_jax vs PyTorch: the
  step `lcd train` runs (with several devices, each takes its share of the batch: shard_map),
  and the same step on one device. Timed over STEPS_PER_TIMING steps in a row, as `lcd train`
  dispatches them (JAX queues the next step while one runs; PyTorch runs them in turn)."""
  import jax
  import ml_collections
  import optax
  from jax.sharding import NamedSharding, PartitionSpec as P
  from lcd_jax.train import autoencoder
  from lcd_jax.train.loop import data_mesh, make_step
  from lcd_jax.train.state import TrainState
  from lcd_jax.train.step import jit_train_step
  module, variables = ctx.model()
  images = _images(TRAIN_BATCH, seed=1)
  cfg = ml_collections.ConfigDict({"loss": "mse", "augment": {"enabled": False}})
  mesh = data_mesh()
  rng = jax.random.key(0)

  def runner(step, state_sharding, batch_sharding):
    holder = {"state": jax.device_put(
        TrainState.create(apply_fn=module.apply, params=variables["params"], tx=optax.adam(1e-3)), state_sharding)}
    batch = {"image": jax.device_put(images, batch_sharding)}

    def run():   # back to back, as `lcd train` runs them (it fetches metrics only to log)
      for _ in range(STEPS_PER_TIMING):
        holder["state"], metrics = step(holder["state"], batch, rng)
      metrics["loss"].block_until_ready()
    run()
    return run

  fns = {"lcd_jax": runner(make_step(autoencoder, module, cfg, mesh), NamedSharding(mesh, P()),
                           NamedSharding(mesh, P("data")))}
  if mesh.devices.size > 1:
    one = jax.devices()[0]
    fns["one_device"] = runner(jit_train_step(autoencoder.loss_fn(module, cfg)), one, one)
  out = {"batch_size": TRAIN_BATCH, "image_size": list(IMAGE_SIZE), "optimizer": "adam(1e-3)", "loss": "mse",
         "devices": int(mesh.devices.size)}
  torch = _torch_or_none(ctx, "train_step")
  if torch is not None:
    from lcd_jax.bench import torch_reference
    ref = torch_reference.build(variables["params"], module.stages, module.input_size, module.activation)
    opt = torch.optim.Adam(ref.parameters(), lr=1e-3)

    def run_ref():
      for _ in range(STEPS_PER_TIMING):
        x = torch.from_numpy(images[:, None]).float() / 255.0
        opt.zero_grad()
        loss = torch.mean((ref(x) - x) ** 2)
        loss.backward()
        opt.step()

    run_ref()
    fns["reference"] = run_ref
  t = _alternate(fns, ctx.repeats(5, 2))
  out["steps_per_timing"] = STEPS_PER_TIMING
  per_s = lambda k: STEPS_PER_TIMING * TRAIN_BATCH / t[k]
  out["images_per_s"] = per_s("lcd_jax")
  if "one_device" in t:
    out["one_device_images_per_s"] = per_s("one_device")
  if "reference" in t:
    out["reference_images_per_s"] = per_s("reference")
    out["ratio"] = out["images_per_s"] / out["reference_images_per_s"]
  return {"train_step": out}


def _unit_rows(n: int, d: int, seed: int) -> np.ndarray:
  rng = np.random.default_rng(seed)
  out = np.empty((n, d), np.float32)
  for i in range(0, n, 100_000):   # in blocks: bounded temporaries
    z = rng.standard_normal((min(100_000, n - i), d), dtype=np.float32)
    out[i:i + len(z)] = z / np.linalg.norm(z, axis=1, keepdims=True)
  return out


REVISIT_COSINE = 0.8   # a revisit query's cosine to the stored row it comes from (on average)


def _revisit_queries(db: np.ndarray, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
  """Loop-closure-like queries: stored rows plus isotropic noise, renormalised, so that the cosine
  to the source row is about REVISIT_COSINE. Returns (queries, source ids)."""
  rng = np.random.default_rng(seed)
  src = rng.integers(0, len(db), n)
  sigma = np.sqrt(1.0 / REVISIT_COSINE ** 2 - 1.0)
  q = db[src] + (sigma / np.sqrt(db.shape[1])) * rng.standard_normal((n, db.shape[1])).astype(np.float32)
  return (q / np.linalg.norm(q, axis=1, keepdims=True)).astype(np.float32), src


def search(ctx: Context) -> dict:
  """Top-10 inner-product search over random unit 200-D descriptors: batched queries/s and ms for
  one query, per database size, backend and query set. Query sets: "random" (unit vectors unrelated
  to the rows: the hardest case for the approximate backend, whose nearest row is barely nearer
  than the rest) and "revisit" (stored rows plus noise, cosine ~0.8 to their source, as loop-closure
  queries are). top1_agreement / recall_at_k: against the float32 exact backend on the same queries."""
  from lcd_jax import index as index_mod
  sizes = SEARCH_SIZES[:2] if ctx.quick else SEARCH_SIZES
  backends = [("exact", lambda: index_mod.ExactIndex(SEARCH_DIM))]
  if not ctx.quick:
    backends += [("exact-float16", lambda: index_mod.ExactIndex(SEARCH_DIM, dtype="float16")),
                 ("exact-int8", lambda: index_mod.ExactIndex(SEARCH_DIM, dtype="int8"))]
  backends.append(("hamming", lambda: index_mod.HammingIndex(SEARCH_DIM)))
  try:
    index_mod.import_faiss()
    backends.append(("faiss", lambda: index_mod.FaissIndex(SEARCH_DIM)))
  except Exception as e:  # LcdError when faiss-cpu is missing
    ctx.log(f"  search: FAISS skipped ({e})")
  n_batch = 64 if ctx.quick else 256
  rows = []
  for n in sizes:
    db = _unit_rows(n, SEARCH_DIM, seed=2)
    query_sets = {"random": _unit_rows(n_batch, SEARCH_DIM, seed=3), "revisit": _revisit_queries(db, n_batch, 4)[0]}
    reference_ids = {}
    for name, make in backends:
      idx = make()
      idx.add(db)
      for qname, queries in query_sets.items():
        _, ids = idx.search(queries, SEARCH_K)                  # warm-up (compiles, uploads)
        idx.search(queries[:1], SEARCH_K)
        ref = reference_ids.setdefault(qname, ids)
        t_batch = _median_time(lambda: idx.search(queries, SEARCH_K), ctx.repeats(5, 2))
        singles = []
        for i in range(ctx.repeats(30, 8)):
          q = queries[i % n_batch][None]
          t0 = time.perf_counter()
          idx.search(q, SEARCH_K)
          singles.append(time.perf_counter() - t0)
        recall = np.mean([len(np.intersect1d(a, b)) / SEARCH_K for a, b in zip(ids, ref)])
        row = {"db_size": n, "backend": name, "queries": qname, "queries_per_s": n_batch / t_batch,
               "ms_per_query": 1e3 * float(np.median(singles)), "batch": n_batch, "k": SEARCH_K,
               "dim": SEARCH_DIM, "top1_agreement": float(np.mean(ids[:, 0] == ref[:, 0])),
               "recall_at_k": float(recall)}
        rows.append(row)
        ctx.log(f"  search {name:14s} {qname:8s} n={n:>9,}: {row['queries_per_s']:10.1f} queries/s batched, "
                f"{row['ms_per_query']:8.2f} ms per single query, top-1 agreement {row['top1_agreement']:.3f}")
      del idx
    del db
  return {"search": rows}


def render(ctx: Context) -> dict:
  """Frames per second of the procedural world's jitted renderer."""
  try:
    from lcd_jax.data.world import measure_render_speed
  except ImportError as e:
    ctx.log(f"  render: skipped (lcd_jax.data.world.measure_render_speed is missing: {e})")
    return {}
  batch = 64 if ctx.quick else 256
  fps = float(measure_render_speed(IMAGE_SIZE, batch=batch, seconds=1.0 if ctx.quick else 3.0))
  return {"render": {"frames_per_s": fps, "batch_size": batch, "image_size": list(IMAGE_SIZE)}}


def storage(ctx: Context) -> dict:
  """Bytes per stored frame as the default detector keeps them: the descriptor (Data(L), every
  frame, float32) and the high-dimensional feature (Data(H), key frames, `data_h_dtype`)."""
  import lcd_jax
  from lcd_jax.detector.config import default_config
  module, variables = ctx.model()
  f = lcd_jax.features(module, variables, _images(1))
  d_low, d_high = int(f["low"].shape[1]), int(f["high"].shape[1])
  dtype = str(default_config().data_h_dtype)
  high_bytes = {"float32": 4 * d_high, "float16": 2 * d_high, "int8": d_high + 4}   # int8: + its scale
  low, high = 4 * d_low, high_bytes[dtype]
  return {"bytes_per_frame": low + high,
          "bytes_per_frame_detail": {"descriptor": low, "high_feature": high, "descriptor_dim": d_low,
                                     "high_dim": d_high, "high_dtype": dtype, "high_feature_float32": 4 * d_high}}


def detector(ctx: Context) -> dict:
  """Online detector, per frame at batch 1 with 10k frames already in the map: p50 / p95 ms of
  the default pipeline (encode + Data(L) row + ORB words and their row, at full weight +
  sequence score + ORB checks of candidates that can reach the threshold + insert), of seed
  001's two-tier and of single-stage search."""
  from lcd_jax import geometry, words
  from lcd_jax.detector.detector import LoopDetector
  from lcd_jax.detector.latency import smooth_images, measure_latency
  module, variables = ctx.model()
  n_map, n_queries = (2_000, 40) if ctx.quick else (10_000, 200)
  vocab_frames = smooth_images(np.random.default_rng(1), 64, IMAGE_SIZE)
  vocabulary = words.fit([geometry.orb_features(f).descriptors for f in vocab_frames], size=500)
  full_weight = {"words_agree_low": -1.0, "words_agree_high": 0.0}   # the word row always fused: its whole cost
  out = {}
  for mode in ("sequence", "two_tier", "single"):
    det = LoopDetector({"mode": mode, "center": "none", **(full_weight if mode == "sequence" else {})},
                       (module, variables, IMAGE_SIZE), vocabulary=vocabulary)
    r = measure_latency(det, n_map=n_map, n_queries=n_queries)
    out[mode] = r
    ctx.log(f"  detector {mode:8s} n_map={n_map:,}: p50 {r['p50_ms']:.2f} ms, p95 {r['p95_ms']:.2f} ms")
  return {"detector": {"p50_ms": out["sequence"]["p50_ms"], "p95_ms": out["sequence"]["p95_ms"],
                       "two_tier_p50_ms": out["two_tier"]["p50_ms"], "two_tier_p95_ms": out["two_tier"]["p95_ms"],
                       "single_p50_ms": out["single"]["p50_ms"], "single_p95_ms": out["single"]["p95_ms"],
                       "n_map": n_map, "n_keyframes": out["two_tier"]["n_keyframes"], "image_size": list(IMAGE_SIZE)}}


SECTIONS = (encode, train_step, search, render, storage, detector)


# ----------------------------------------------------------------------------- run, record, print

def machine_info() -> dict:
  import jax
  info = {"platform": platform.platform(), "python": platform.python_version(), "cpu_count": os.cpu_count(),
          "jax_devices": [str(d) for d in jax.devices()], "jax_backend": jax.default_backend()}
  try:
    with open("/proc/cpuinfo") as f:
      names = [ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")]
    info["cpu"] = names[0] if names else platform.processor()
  except OSError:
    info["cpu"] = platform.processor()
  if hasattr(os, "getloadavg"):
    info["load_average_start"] = [round(v, 2) for v in os.getloadavg()]
  return info


def versions() -> dict:
  out = {}
  for name in ("jax", "jaxlib", "flax", "optax", "numpy", "torch", "faiss"):
    try:
      mod = __import__(name)
      out[name] = getattr(mod, "__version__", "?")
    except ImportError:
      out[name] = None
  return out


def run(quick: bool = False, sections=SECTIONS, log: Callable[[str], None] = print) -> dict:
  """Runs the sections in order and returns the result dict (see `lcd bench --help`)."""
  ctx = Context(quick=quick, log=log)
  ctx.results.update({"machine": machine_info(), "quick": bool(quick)})
  for section in sections:
    log(f"[bench] {section.__name__} ...")
    t0 = time.perf_counter()
    ctx.results.update(section(ctx))
    log(f"[bench] {section.__name__} done in {time.perf_counter() - t0:.1f} s")
  if hasattr(os, "getloadavg"):
    ctx.results["machine"]["load_average_end"] = [round(v, 2) for v in os.getloadavg()]
  ctx.results["versions"] = versions()
  return ctx.results


def _fmt(v) -> str:
  if isinstance(v, float):
    return f"{v:,.3g}" if abs(v) < 100 else f"{v:,.0f}"
  return str(v)


def format_table(results: dict) -> str:
  """A readable summary: one line per figure, the search rows as a table."""
  lines = []
  m = results.get("machine", {})
  lines.append(f"machine: {m.get('cpu')} x{m.get('cpu_count')} | devices {', '.join(m.get('jax_devices', []))} "
               f"| load avg {m.get('load_average_start')} -> {m.get('load_average_end')}")
  v = results.get("versions", {})
  lines.append("versions: " + ", ".join(f"{k} {val}" for k, val in v.items() if val))
  for key, val in results.items():
    if key in ("machine", "versions", "quick"):
      continue
    if isinstance(val, list) and val and isinstance(val[0], dict):
      cols = list(val[0])
      widths = [max(len(c), *(len(_fmt(r.get(c, ""))) for r in val)) for c in cols]
      lines.append(f"{key}:")
      lines.append("  " + "  ".join(c.rjust(w) for c, w in zip(cols, widths)))
      for r in val:
        lines.append("  " + "  ".join(_fmt(r.get(c, "")).rjust(w) for c, w in zip(cols, widths)))
    elif isinstance(val, dict):
      lines.append(f"{key}: " + ", ".join(f"{k}={_fmt(x)}" for k, x in val.items()))
    else:
      lines.append(f"{key}: {_fmt(val)}")
  return "\n".join(lines)


def write_json(path: str, results: dict) -> None:
  atomic_write_json(path, results)


if __name__ == "__main__":  # python -m lcd_jax.bench.bench [--quick]
  res = run(quick="--quick" in sys.argv)
  print(format_table(res))
  print(json.dumps(res)[:200])
