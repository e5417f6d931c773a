"""Data parallelism on 4 (fake CPU) devices: one autoencoder train step over the train loop's
`data_mesh()` equals the same step on 1 device, for the XLA-backend model as one partitioned jit and
for the CPU-kernel model as the loop's `shard_map` step; ExactIndex
search sharded over the 4 devices equals brute force; the LCD_DISTRIBUTED start-up hook.

The checks run in subprocesses, because the device count is fixed when JAX starts."""

import json
import os
import socket
import subprocess
import sys
import textwrap

import pytest

from lcd_jax.distributed import maybe_initialize_distributed
from lcd_jax.errors import LcdError

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _device_env(devices: int) -> dict:
  """This process's environment with `devices` CPU devices (the test session's XLA flags kept)."""
  flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={devices}".strip()
  return dict(os.environ, XLA_FLAGS=flags)


def _run(code: str, devices: int = 4, extra_env: dict | None = None, timeout: int = 240) -> dict:
  env = _device_env(devices)
  env.update(extra_env or {})
  proc = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], cwd=REPO, env=env, capture_output=True,
                        text=True, timeout=timeout)
  assert proc.returncode == 0, proc.stderr[-4000:]
  return json.loads(proc.stdout.strip().splitlines()[-1])


TRAIN_STEP = r"""
import json
import jax, jax.numpy as jnp, numpy as np
from jax.sharding import NamedSharding, PartitionSpec as P
from lcd_jax.config_utils import load_config
from lcd_jax.train import loop, tasks
from lcd_jax.train.state import TrainState, make_optimizer
from lcd_jax.train.step import jit_train_step

assert jax.device_count() == 4, jax.devices()
# Two narrow stages: the subject is the partitioning, and every extra layer is compile time.
config = load_config("configs/deconvnet_ae.py", {"model.input_size": (16, 40), "model.stages": ((2,), (3, 4)),
                                                 "model.lca_dim": 6, "batch_size": 8})
task = tasks.get(config.task)
rng = np.random.default_rng(0)   # numpy weights: a jitted threefry init takes ~20 s here
images = rng.integers(0, 256, (64, 16, 40), dtype=np.uint8)
batch = task.get_batch({"images": images}, config, 0)
key = jax.random.key(0)
mesh = loop.data_mesh()   # what train_and_evaluate uses
rep, split = NamedSharding(mesh, P()), NamedSharding(mesh, P("data"))
b4 = jax.device_put(batch, split)
one = jax.devices()[0]


def setup(impl):
  module = task.build_model(config).clone(backend=impl, tile=1)   # tile 1: 8 tiles, 2 per device
  return module, jit_train_step(task.loss_fn(module, config))


# The reference: the XLA-backend model's step on 1 device (the CPU kernels' equals it: test_cpu_kernels).
module, step = setup("xla")
shapes = jax.eval_shape(module.init, jax.random.key(0), jnp.zeros((1, 16, 40, 1)))["params"]
params = jax.tree.map(lambda a: rng.standard_normal(a.shape).astype(np.float32) * 0.3, shapes)
state = TrainState.create(apply_fn=module.apply, params=params, tx=make_optimizer(config))
state = jax.tree.map(np.asarray, state)   # host copy: the step donates what it is given
s1, m1 = step(jax.device_put(state, one), jax.device_put(batch, one), key)
p1 = jax.device_get(s1.params)
out = {}
# On 4 devices: the XLA-backend model through one partitioned jit (what GPUs and TPUs run), the CPU-kernel one
# through the loop's shard_map step (what CPUs run).
for impl in ("xla", "cpu"):
  module, step = setup(impl)
  if impl == "xla":
    s4, m4 = step(jax.device_put(state, rep), b4, key)
  else:
    dp_step = loop.make_step(task, module, config, mesh)   # the autoencoder's loss is a mean: shard_map
    assert dp_step is not step and task.EXAMPLE_MEAN_LOSS
    s4, m4 = dp_step(jax.device_put(state, rep), b4, key)
  p4 = jax.device_get(s4.params)
  diff = max(float(np.abs(a - b).max() / (np.abs(b).max() + 1e-12))
             for a, b in zip(jax.tree.leaves(p4), jax.tree.leaves(p1)))
  moved = max(float(np.abs(a - b).max()) for a, b in zip(jax.tree.leaves(p4), jax.tree.leaves(params)))
  out[impl] = {"param_rel_diff": diff, "loss4": float(m4["loss"]), "loss1": float(m1["loss"]), "moved": moved,
               "grad_norm4": float(m4["grad_norm"]), "grad_norm1": float(m1["grad_norm"]),
               "batch_devices": len(b4["image"].sharding.device_set),
               "state_devices": len(jax.tree.leaves(s4.params)[0].sharding.device_set),
               "state_replicated": bool(jax.tree.leaves(s4.params)[0].sharding.is_fully_replicated)}
RESULTS["train_step"] = out
"""


@pytest.fixture(scope="module")
def on_4_devices() -> dict:
  """The train-step, encode and search checks, run in one 4-device process (each JAX start costs seconds)."""
  return _run("RESULTS = {}\n" + TRAIN_STEP + DATA_PARALLEL_ENCODE + SEARCH + "\nprint(json.dumps(RESULTS))\n")


def test_one_train_step_on_4_devices_equals_1_device(on_4_devices):
  out = on_4_devices["train_step"]
  for impl, r in out.items():
    assert r["batch_devices"] == 4 and r["state_devices"] == 4 and r["state_replicated"], (impl, r)
    assert r["moved"] > 0, f"{impl}: the step did not change the parameters"
    # xla: one partitioned jit; cpu: shard_map (each device its 2 images, pmean of the gradients).
    assert abs(r["loss4"] - r["loss1"]) <= 1e-5 * max(1.0, abs(r["loss1"])), (impl, r)
    assert abs(r["grad_norm4"] - r["grad_norm1"]) <= 1e-4 * r["grad_norm1"], (impl, r)
    assert r["param_rel_diff"] < 1e-5, (impl, r)


SEARCH = r"""
import json
import jax, numpy as np
from lcd_jax.index import ExactIndex, device_mesh

assert jax.device_count() == 4
rng = np.random.default_rng(0)
def unit(n):
  z = rng.standard_normal((n, 24)).astype(np.float32)
  return z / np.linalg.norm(z, axis=1, keepdims=True)
db, q = unit(1000), unit(9)
out = {}
for dtype in ("float32", "int8"):
  assert ExactIndex(24).mesh is None             # mesh="auto" does not shard over CPU devices
  idx = ExactIndex(24, dtype=dtype, chunk=96, mesh=device_mesh())   # all 4 devices
  idx.add(db[:1])
  idx.search(q, 3)                                # the tail chunk on device, then updated in place
  idx.add(db[1:700])
  idx.search(q, 3)
  idx.add(db[700:])
  max_id = np.array([0, 5, 95, 96, 400, 999, 999, 10, -1])
  s, i = idx.search(q, 5, max_id=max_id)
  ref = ExactIndex(24, dtype=dtype, chunk=96, mesh=None)
  ref.add(db)
  s1, i1 = ref.search(q, 5, max_id=max_id)
  S = np.where(np.arange(1000)[None] <= max_id[:, None], q @ db.T, -np.inf)
  brute = np.argsort(-S, axis=1, kind="stable")[:, :5]
  brute = np.where(np.isfinite(np.take_along_axis(S, brute, 1)), brute, -1)
  rows = idx._dev[0][0]
  out[dtype] = {"same_as_1_device": bool((i == i1).all()), "score_diff": float(np.nanmax(np.abs(np.where(np.isfinite(s1), s - s1, 0)))),
                "top1_brute": float(np.mean(i[:, 0] == brute[:, 0])), "exact_ids_brute": bool((i == brute).all()),
                "devices": int(idx.mesh.devices.size), "chunk": idx.chunk,
                "shard_rows": [int(sh.data.shape[0]) for sh in rows.addressable_shards]}
RESULTS["search"] = out
"""


def test_sharded_search_on_4_devices(on_4_devices):
  out = on_4_devices["search"]
  for dtype, r in out.items():
    assert r["devices"] == 4 and r["chunk"] % 4 == 0, r
    assert len(r["shard_rows"]) == 4 and len(set(r["shard_rows"])) == 1, r   # rows split evenly
    assert r["same_as_1_device"] and r["score_diff"] < 1e-5, r
  assert out["float32"]["exact_ids_brute"]
  assert out["int8"]["top1_brute"] >= 0.75   # int8 scores are approximate (see lcd_jax/index/__init__.py)


def _free_port() -> int:
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


def test_distributed_hook():
  assert maybe_initialize_distributed({}) is False
  assert maybe_initialize_distributed({"LCD_DISTRIBUTED": "0"}) is False
  with pytest.raises(LcdError, match="LCD_DISTRIBUTED"):
    maybe_initialize_distributed({"LCD_DISTRIBUTED": "yes"})
  with pytest.raises(LcdError, match="LCD_NUM_PROCESSES"):
    maybe_initialize_distributed({"LCD_DISTRIBUTED": "1", "LCD_NUM_PROCESSES": "two"})
  # A one-process "cluster" really starts (coordinator on this machine).
  code = """
import json, jax
from lcd_jax.distributed import maybe_initialize_distributed
ok = maybe_initialize_distributed()
print(json.dumps({"ok": ok, "processes": jax.process_count(), "devices": jax.device_count()}))
jax.distributed.shutdown()
"""
  out = _run(code, devices=2, extra_env={"LCD_DISTRIBUTED": "1", "LCD_COORDINATOR": f"127.0.0.1:{_free_port()}",
                                         "LCD_NUM_PROCESSES": "1", "LCD_PROCESS_ID": "0"}, timeout=120)
  assert out == {"ok": True, "processes": 1, "devices": 2}


DATA_PARALLEL_ENCODE = r"""
import json
import jax, jax.numpy as jnp, numpy as np
import lcd_jax
from lcd_jax.models.deconvnet import DeconvNetAE

assert jax.device_count() == 4, jax.devices()
out = {}
for impl in ("xla", "cpu"):
  module = DeconvNetAE(input_size=(16, 40), stages=((2,), (3, 4)), lca_dim=6, backend=impl, tile=1)
  shapes = jax.eval_shape(module.init, jax.random.key(0), jnp.zeros((1, 16, 40, 1)))
  rng = np.random.default_rng(0)
  variables = jax.tree.map(lambda a: rng.standard_normal(a.shape).astype(np.float32) * 0.3, shapes)
  images = rng.integers(0, 256, (8, 16, 40), dtype=np.uint8)
  z1 = np.asarray(lcd_jax.encode_jit(module, variables, images))
  z4 = lcd_jax.api.data_parallel(lcd_jax.encode)(module, variables, images)
  out[impl] = {"diff": float(np.abs(np.asarray(z4) - z1).max()),
               "shards": sorted(int(s.data.shape[0]) for s in z4.addressable_shards)}
RESULTS["encode"] = out
"""


def test_data_parallel_encode_on_4_devices_equals_1_device(on_4_devices):
  out = on_4_devices["encode"]
  for impl, r in out.items():
    assert r["shards"] == [2, 2, 2, 2], (impl, r)   # each device encoded its quarter
    assert r["diff"] < 1e-5, (impl, r)


FOUR_DEVICE_RUN = r"""
import json, sys
import jax
from lcd_jax.train import loop
from tests.conftest import tiny_ae_config
assert jax.device_count() == 4
config = tiny_ae_config(sys.argv[1], **{"model.stages": ((2,), (3, 4))})
res = loop.train_and_evaluate(config, sys.argv[2], stop_at_step=int(sys.argv[3]), progress=False)
print(json.dumps({"step": res.summary["step"]}))
"""


def test_checkpoint_of_a_4_device_run_resumes_on_1_device(tiny_npz, tmp_path):
  """The autoencoder's data-parallel (shard_map) run on 4 devices, stopped at step 3, resumes in
  this 1-device process (orbax would refuse the other topology) and ends where a 1-device run does."""
  import chex
  import jax
  from lcd_jax.train import loop
  from tests.conftest import tiny_ae_config
  if jax.device_count() != 1:
    pytest.skip("needs a 1-device test process")
  workdir = str(tmp_path / "split")
  env = _device_env(4)
  proc = subprocess.run([sys.executable, "-c", FOUR_DEVICE_RUN, tiny_npz, workdir, "3"], cwd=REPO, env=env,
                        capture_output=True, text=True, timeout=240)
  assert proc.returncode == 0, proc.stderr[-4000:]
  assert json.loads(proc.stdout.strip().splitlines()[-1])["step"] == 3
  config = tiny_ae_config(tiny_npz, **{"model.stages": ((2,), (3, 4))})
  resumed = loop.train_and_evaluate(config, workdir, progress=False)
  full = loop.train_and_evaluate(config, str(tmp_path / "full"), progress=False)
  assert resumed.summary["step"] == 6
  chex.assert_trees_all_close(resumed.params, full.params, rtol=1e-5, atol=1e-6)


def test_use_every_core_splits_the_batch_evenly(monkeypatch):
  from lcd_jax.distributed import use_every_core
  monkeypatch.setattr(os, "cpu_count", lambda: 6)
  env = {}
  assert use_every_core(environ=env) == 6 and env["XLA_FLAGS"] == "--xla_force_host_platform_device_count=6"
  env = {"XLA_FLAGS": "--xla_cpu_foo=1"}
  assert use_every_core(divides=32, environ=env) == 4                # 32 images: 4 devices, not 6
  assert env["XLA_FLAGS"] == "--xla_cpu_foo=1 --xla_force_host_platform_device_count=4"
  assert use_every_core(divides=30, environ={}) == 6
  assert use_every_core(divides=7, environ={}) == 0                  # only 1 divides 7: nothing set
  env = {"XLA_FLAGS": "--xla_force_host_platform_device_count=3"}
  assert use_every_core(environ=env) == 0 and env["XLA_FLAGS"].endswith("=3")   # an explicit count stays
