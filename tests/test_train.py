"""Training: golden one-step values, checkpoint round trip, exact resume, no retracing."""

import json
import os
import time

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import lcd_jax
from lcd_jax.errors import LcdError
from lcd_jax.train import autoencoder, loop
from lcd_jax.train.state import TrainState, make_optimizer
from lcd_jax.train.step import train_step
from tests.conftest import tiny_ae_config

# Golden values of one step on fixed fake data (seed 0), checked against an independent
# implementation: the PyTorch copy of the autoencoder that `lcd bench` times gives the same loss
# and gradient norm from the same parameters (test_golden_values_match_the_pytorch_reference, run
# where the bench extra is installed). If a deliberate change to the model, initialisers, loss or
# optimiser moves them, re-run both tests and paste the printed values here; an unexplained change
# is a regression.
GOLDEN_LOSS = 0.08087500929832458
GOLDEN_GRAD_NORM = 0.03329218178987503


def _one_step(config):
  module = autoencoder.build_model(config)
  params = autoencoder.init_params(module, jax.random.key(0), config)
  state = TrainState.create(apply_fn=module.apply, params=params, tx=make_optimizer(config))
  x = _GOLDEN_X
  step = jax.jit(chex.assert_max_traces(lambda s, b, r: train_step(s, b, r, loss_fn=autoencoder.loss_fn(module, config)),
                                        n=1))
  state, metrics = step(state, {"image": x}, jax.random.key(1))
  state, metrics2 = step(state, {"image": x}, jax.random.key(1))  # same shapes: must not retrace
  return metrics, metrics2


_GOLDEN_X = (np.arange(4 * 32 * 64).reshape(4, 32, 64) * 37 % 251).astype(np.uint8)


def test_golden_values_match_the_pytorch_reference(tiny_npz):
  torch = pytest.importorskip("torch", reason="optional extra lcd_jax[bench] not installed")
  from lcd_jax.bench import torch_reference
  config = tiny_ae_config(tiny_npz)
  module = autoencoder.build_model(config)
  params = jax.device_get(autoencoder.init_params(module, jax.random.key(0), config))
  ref = torch_reference.build(params, module.stages, tuple(module.input_size), module.activation)
  x = torch.from_numpy((_GOLDEN_X.astype(np.float32) / 255.0)[:, None].copy())
  loss = torch.mean((ref(x) - x) ** 2)
  loss.backward()
  grad_norm = torch.sqrt(sum((p.grad ** 2).sum() for p in ref.parameters()))
  print(f"torch loss {loss.item()!r} grad norm {grad_norm.item()!r}")
  np.testing.assert_allclose(loss.item(), GOLDEN_LOSS, rtol=1e-5)
  np.testing.assert_allclose(grad_norm.item(), GOLDEN_GRAD_NORM, rtol=1e-4)


def test_one_step_matches_golden_values(tiny_npz):
  metrics, metrics2 = _one_step(tiny_ae_config(tiny_npz))
  loss, gnorm = float(metrics["loss"]), float(metrics["grad_norm"])
  print(f"GOLDEN_LOSS = {loss!r}\nGOLDEN_GRAD_NORM = {gnorm!r}")
  np.testing.assert_allclose(loss, GOLDEN_LOSS, rtol=1e-4, err_msg="one-step loss moved: see the comment above")
  np.testing.assert_allclose(gnorm, GOLDEN_GRAD_NORM, rtol=1e-3, err_msg="grad norm moved: see the comment above")
  assert float(metrics2["loss"]) != loss  # the step changed the parameters


def test_train_writes_metrics_checkpoints_and_picture(tiny_npz, tmp_path):
  workdir = str(tmp_path / "run")
  result = loop.train_and_evaluate(tiny_ae_config(tiny_npz), workdir, progress=False)
  lines = [json.loads(l) for l in open(os.path.join(workdir, "metrics.jsonl"))]
  assert [l["step"] for l in lines] == [2, 4, 6]
  for key in ("loss", "grad_norm", "learning_rate", "images_per_s", "param_norm"):
    assert all(np.isfinite(l[key]) for l in lines), key
  assert os.path.exists(os.path.join(workdir, "reconstructions.png"))
  assert json.load(open(os.path.join(workdir, "config.json")))["num_steps"] == 6
  model = lcd_jax.load(workdir)
  chex.assert_trees_all_close(model.variables["params"], result.params)


def test_interrupted_run_resumes_to_identical_parameters(tiny_npz, tmp_path):
  config = tiny_ae_config(tiny_npz)
  full = loop.train_and_evaluate(config, str(tmp_path / "full"), progress=False)
  split_dir = str(tmp_path / "split")
  part = loop.train_and_evaluate(config, split_dir, stop_at_step=3, progress=False)
  assert part.summary["step"] == 3
  resumed = loop.train_and_evaluate(config, split_dir, progress=False)
  assert resumed.summary["step"] == 6
  chex.assert_trees_all_close(resumed.params, full.params, rtol=1e-6, atol=1e-7)
  steps = [json.loads(l)["step"] for l in open(os.path.join(split_dir, "metrics.jsonl"))]
  assert steps == [2, 3, 4, 6]  # the stop at 3 logs once; nothing duplicated after resume


@pytest.mark.parametrize("at,saved", [(2, 2), (6, None)])   # a step that logs; the last step (not yet finished)
def test_ctrl_c_inside_a_step_checkpoints_that_step_and_resumes_exactly(tiny_npz, tmp_path, monkeypatch, at, saved):
  import signal
  import threading
  if threading.current_thread() is not threading.main_thread():
    pytest.skip("signal handlers need the main thread")
  config = tiny_ae_config(tiny_npz, checkpoint_every=10)
  full = loop.train_and_evaluate(config, str(tmp_path / "full"), progress=False)
  make_step, calls = loop.make_step, []

  def interrupted_make_step(*args):
    step_fn = make_step(*args)

    def step(state, batch, rng):
      out = step_fn(state, batch, rng)
      calls.append(1)
      if len(calls) == at:
        os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C lands after the step ran, before the loop counts it
        time.sleep(0.05)
      return out
    return step

  monkeypatch.setattr(loop, "make_step", interrupted_make_step)
  split_dir = str(tmp_path / "split")
  with pytest.raises(KeyboardInterrupt):
    loop.train_and_evaluate(config, split_dir, progress=False)
  assert lcd_jax.checkpoint.latest_step(split_dir) == saved
  monkeypatch.setattr(loop, "make_step", make_step)
  resumed = loop.train_and_evaluate(config, split_dir, progress=False)
  chex.assert_trees_all_equal(resumed.params, full.params)
  assert [json.loads(l)["step"] for l in open(os.path.join(split_dir, "metrics.jsonl"))] == [2, 4, 6]


def test_ctrl_c_while_a_log_line_is_written_keeps_the_line(tiny_npz, tmp_path, monkeypatch):
  """SIGINT after a line left the log queue, before it reached the file: the line is written, the
  step checkpointed, and the resumed run logs every line once."""
  import signal
  import threading
  if threading.current_thread() is not threading.main_thread():
    pytest.skip("signal handlers need the main thread")
  config = tiny_ae_config(tiny_npz, checkpoint_every=10)
  make_schedule = loop.learning_rate_schedule

  def interrupting_schedule(cfg):
    schedule = make_schedule(cfg)

    def rate(i):
      if int(i) == 3:   # the learning rate of step 4's line, read while that line is written
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.05)
      return schedule(i)
    return rate

  monkeypatch.setattr(loop, "learning_rate_schedule", interrupting_schedule)
  split_dir = str(tmp_path / "split")
  with pytest.raises(KeyboardInterrupt):
    loop.train_and_evaluate(config, split_dir, progress=False)
  assert lcd_jax.checkpoint.latest_step(split_dir) == 4
  monkeypatch.setattr(loop, "learning_rate_schedule", make_schedule)
  loop.train_and_evaluate(config, split_dir, progress=False)
  assert [json.loads(l)["step"] for l in open(os.path.join(split_dir, "metrics.jsonl"))] == [2, 4, 6]


def test_loop_keeps_at_most_two_steps_in_flight(tiny_npz, tmp_path, monkeypatch):
  # Steps slowed by a sleeping host callback pile up in the dispatch queue unless the loop waits for them.
  slow = jax.jit(lambda x: jax.pure_callback(lambda v: (time.sleep(0.05), v)[1],
                                             jax.ShapeDtypeStruct(x.shape, x.dtype), x))
  dispatched, most = [], []
  make_step = loop.make_step

  def counting_make_step(*args):
    step_fn = make_step(*args)

    def step(state, batch, rng):
      state, metrics = step_fn(state, jax.tree.map(slow, batch), rng)
      dispatched.append(metrics["loss"])
      most.append(sum(not m.is_ready() for m in dispatched))
      return state, metrics
    return step

  monkeypatch.setattr(loop, "make_step", counting_make_step)
  config = tiny_ae_config(tiny_npz, num_steps=8, log_every=8, checkpoint_every=8)
  loop.train_and_evaluate(config, str(tmp_path / "run"), progress=False)
  assert len(dispatched) == 8 and max(most) <= 2, most


def test_resuming_with_another_config_is_refused(tiny_npz, tmp_path):
  workdir = str(tmp_path / "run")
  loop.train_and_evaluate(tiny_ae_config(tiny_npz), workdir, stop_at_step=2, progress=False)
  with pytest.raises(LcdError, match="different config"):
    loop.train_and_evaluate(tiny_ae_config(tiny_npz, learning_rate=0.1), workdir, progress=False)


def test_corrupt_checkpoint_names_the_directory(tiny_npz, tmp_path):
  workdir = str(tmp_path / "run")
  loop.train_and_evaluate(tiny_ae_config(tiny_npz), workdir, stop_at_step=2, progress=False)
  step_dir = os.path.join(workdir, "checkpoints", "2")
  for root, _, files in os.walk(step_dir):
    for name in files:
      with open(os.path.join(root, name), "wb") as f:
        f.write(b"garbage")
  with pytest.raises(LcdError, match="checkpoints/2"):
    lcd_jax.load(workdir)


def test_nonfinite_loss_stops_with_advice(tiny_npz, tmp_path):
  with pytest.raises(LcdError, match="learning_rate"):
    loop.train_and_evaluate(tiny_ae_config(tiny_npz, learning_rate=1e12, grad_clip=0.0, num_steps=4),
                            str(tmp_path / "run"), progress=False)


def test_encode_is_pure_and_traced_once(tiny_npz, tmp_path):
  workdir = str(tmp_path / "run")
  loop.train_and_evaluate(tiny_ae_config(tiny_npz, num_steps=2), workdir, progress=False)
  model = lcd_jax.load(workdir)
  enc = jax.jit(chex.assert_max_traces(lcd_jax.encode, n=1), static_argnums=0)
  x = np.random.default_rng(0).integers(0, 255, (5, 32, 64), dtype=np.uint8)
  z1 = enc(model.module, model.variables, x)
  z2 = enc(model.module, model.variables, x[::-1].copy())
  np.testing.assert_allclose(np.asarray(z2)[::-1], z1, rtol=1e-5, atol=1e-6)
  # Composes with vmap and grad in the caller's code.
  zv = jax.jit(jax.vmap(lambda im: lcd_jax.encode(model.module, model.variables, im[None])[0]))(jnp.asarray(x))
  np.testing.assert_allclose(zv, z1, rtol=1e-4, atol=1e-5)
  g = jax.jit(jax.grad(lambda im: lcd_jax.compare(model.module, model.variables,
                                          lcd_jax.encode(model.module, model.variables, im), z1[:1]).sum()))(
      jnp.asarray(x[:1], jnp.float32) / 255.0)
  assert g.shape == (1, 32, 64) and np.isfinite(np.asarray(g)).all()
  # The numpy convenience gives the same descriptors, batched with padding.
  np.testing.assert_allclose(model.describe(x, batch_size=2), z1, rtol=1e-5, atol=1e-6)
  s = model.similarity(z1, z1)
  np.testing.assert_allclose(np.diag(s), 1.0, rtol=1e-5)
