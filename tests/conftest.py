"""Shared fixtures. JAX flags are never set at import time of the package; tests
that need several devices run in a subprocess with XLA_FLAGS.

The tests compile without LLVM's optimisation passes: they run small programs a few times, so
compiling dominates, and every check holds either way (`LCD_TEST_XLA_OPTIMISE=1` compiles as
users' runs do)."""

from __future__ import annotations

import os
import signal

if os.environ.get("LCD_TEST_XLA_OPTIMISE") != "1":  # before JAX starts; subprocesses inherit it
  os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_llvm_disable_expensive_passes=true --xla_backend_optimization_level=0").strip()

import numpy as np
import pytest

# A suite started with `&` from a script or CI (no job control) inherits an ignored SIGINT, which
# the Ctrl-C tests and the runs they start would keep ignoring; they need Python's own handler.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
  signal.signal(signal.SIGINT, signal.default_int_handler)

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SHARED = os.environ.get("LCD_SHARED", os.path.join(REPO, "..", "shared"))
NORDLAND_A = os.path.join(SHARED, "datasets", "nordland64", "nordland64_A.npz")
GROUNDTRUTH = os.path.join(SHARED, "datasets", "groundtruth")


# The longest files (about 40-75 s each on 2 cores) start first, so that the two xdist workers
# (`--dist loadfile` hands out whole files in collection order) finish at about the same time.
_LONGEST_FIRST = ("test_sharding.py", "test_cpu_kernels.py", "test_siamese.py", "test_interrupt.py",
                  "test_slam.py", "test_train.py")


def pytest_collection_modifyitems(config, items):
  rank = {name: i for i, name in enumerate(_LONGEST_FIRST)}
  items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: the rest keep their order


def need_shared(path: str) -> str:
  if not os.path.exists(path):
    pytest.skip(f"shared data not found at {path} (set LCD_SHARED to the shared/ folder)")
  return path


@pytest.fixture
def tiny_npz(tmp_path):
  """Spec of a 48-frame 32x64 npz of smooth random images (structured enough to reconstruct)."""
  rng = np.random.default_rng(0)
  base = rng.random((48, 8, 16)).astype(np.float32)
  import cv2
  imgs = np.stack([cv2.resize(b, (64, 32), interpolation=cv2.INTER_CUBIC) for b in base])
  imgs = (np.clip(imgs, 0, 1) * 255).astype(np.uint8)
  path = tmp_path / "tiny.npz"
  np.savez(path, images=imgs)
  return f"npz:{path}"


def tiny_ae_config(data: str, **overrides):
  """The default AE config shrunk to 32x64 inputs and a few steps."""
  from lcd_jax.config_utils import apply_overrides, load_config
  config = load_config(os.path.join(REPO, "configs", "deconvnet_ae.py"))
  base = {"data": data, "model.input_size": (32, 64), "model.lca_dim": 8, "num_steps": 6, "batch_size": 4,
          "log_every": 2, "checkpoint_every": 2, "warmup_steps": 2}
  base.update(overrides)
  return apply_overrides(config, base)


def tiny_nordland(path, n=40, seed=0):
  """A Nordland-layout npz: summer / winter runs of n frame-aligned 16x32 places."""
  rng = np.random.default_rng(seed)
  summer = np.repeat(np.repeat(rng.random((n, 4, 8)), 4, axis=1), 4, axis=2)
  winter = np.clip(0.6 * summer + 0.3 + 0.05 * rng.standard_normal(summer.shape), 0, 1)
  np.savez(path, summer=(summer * 255).astype(np.uint8), winter=(winter * 255).astype(np.uint8),
           frame=np.arange(n))
  return str(path)


@pytest.fixture(scope="session", autouse=True)
def shared_compilation_cache(tmp_path_factory):
  """One XLA compilation cache for the whole run (both xdist workers and the processes tests start):
  the many tiny trainings compile the same programs, and a cache hit skips the compile."""
  import jax
  base = tmp_path_factory.getbasetemp()
  root = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
  os.environ["JAX_COMPILATION_CACHE_DIR"] = str(root / "xla_cache")   # inherited by subprocesses
  os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0.2"
  jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
  yield
