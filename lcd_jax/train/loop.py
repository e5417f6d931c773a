"""`train_and_evaluate(config, workdir)`: the one training loop behind `lcd train`,
the sweep runner, the demo, notebooks and tests.

A task (``lcd_jax.train.tasks``) supplies the model, data, loss and the
end-of-run pictures; the loop supplies optimiser, jitted step, data-parallel
sharding (a `Mesh` over all devices; the same code on one device), metrics,
checkpoints and exact resume.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import os
import time

import jax
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec as P
from tqdm import tqdm

from lcd_jax import checkpoint
from lcd_jax.config_utils import TASK_CONFIGS, placeholder_free, task_defaults_under
from lcd_jax.errors import LcdError, require
from lcd_jax.io_utils import atomic_write_json, atomic_write_text
from lcd_jax.train import selection, tasks
from lcd_jax.train.state import TrainState, learning_rate_schedule, make_optimizer
from lcd_jax.train.step import jit_data_parallel_train_step, jit_train_step


@dataclasses.dataclass
class TrainResult:
  workdir: str
  params: dict
  summary: dict


def data_mesh() -> jax.sharding.Mesh:
  # Auto axes: XLA propagates the batch sharding; the model code stays sharding-agnostic.
  return jax.make_mesh((jax.device_count(),), ("data",), axis_types=(jax.sharding.AxisType.Auto,))


def make_step(task, module, config, mesh):
  """The jitted step: `shard_map` data parallelism (each device its share of the batch) for a task
  whose loss is a mean over examples (`EXAMPLE_MEAN_LOSS`) when there are several devices, else
  one jitted step that XLA partitions along the batch sharding."""
  loss = task.loss_fn(module, config)
  if mesh.devices.size > 1 and getattr(task, "EXAMPLE_MEAN_LOSS", False):
    return jit_data_parallel_train_step(loss, mesh)
  return jit_train_step(loss)


def create_state(task, module, config, rng) -> TrainState:
  params = task.init_params(module, rng, config)  # under jax.eval_shape (restoring): shapes only
  return TrainState.create(apply_fn=module.apply, params=params, tx=make_optimizer(config))


def abstract_state(config) -> TrainState:
  """Shapes of the train state of `config`, for restoring checkpoints."""
  task = tasks.get(config.task)
  module = task.build_model(config)
  return jax.eval_shape(lambda r: create_state(task, module, config, r), jax.random.key(0))


def _check_config(workdir: str, config) -> None:
  """Refuses to resume a workdir that holds another config."""
  path = os.path.join(workdir, "config.json")
  current = placeholder_free(config)
  if os.path.exists(path):
    with open(path) as f:
      try:
        previous = json.load(f)
      except json.JSONDecodeError:
        previous = None
    if previous is not None and previous.get("task") in TASK_CONFIGS:
      previous = task_defaults_under(previous)   # fields added since it was written take their defaults
    if previous is not None and previous != current:
      changed = sorted(k for k in set(previous) | set(current) if previous.get(k) != current.get(k))
      raise LcdError(f"{path}: this workdir holds a run with a different config (fields {', '.join(changed)}); "
                     "use a new --workdir, or repeat the original overrides to resume")


def _rewind_metrics(path: str, step: int) -> None:
  """Drops metric lines past `step` (written after the checkpoint we resume from)."""
  if not os.path.exists(path):
    return
  with open(path) as f:
    lines = [ln for ln in f if ln.strip() and json.loads(ln)["step"] <= step]
  atomic_write_text(path, "".join(lines))


def train_and_evaluate(config, workdir: str, *, stop_at_step: int | None = None,
                       progress: bool = True) -> TrainResult:
  """Trains `config` in `workdir`, resuming from its latest checkpoint.

  stop_at_step: stop (checkpointed, as if interrupted) after this step; the
  same call without it later finishes the run with identical parameters.
  """
  _check_config(workdir, config)
  task = tasks.get(config.task)
  data = task.prepare(config)  # before anything is written: bad data leaves no half-made workdir
  os.makedirs(workdir, exist_ok=True)
  atomic_write_json(os.path.join(workdir, "config.json"), placeholder_free(config))
  module = task.build_model(config)
  require(config.batch_size % jax.device_count() == 0,
          f"--config.batch_size={config.batch_size} must be divisible by the {jax.device_count()} devices")
  mesh = data_mesh()
  replicated, batch_sharding = NamedSharding(mesh, P()), NamedSharding(mesh, P("data"))

  rng = jax.random.key(int(config.seed))
  init_rng, step_rng = jax.random.split(rng)
  mngr = checkpoint.manager(workdir, max_to_keep=int(config.max_to_keep))
  start = mngr.latest_step()
  if start is None:
    # A task that starts from another run's weights names that run; it is trained (or resumed) here.
    pretraining = task.pretraining(config, workdir) if hasattr(task, "pretraining") else None
    if pretraining is not None:
      train_and_evaluate(*pretraining, progress=progress)
    state = create_state(task, module, config, init_rng)
    state = state.replace(params=task.warm_start(state.params, config, workdir=workdir))
    start = 0
  else:
    state = checkpoint.restore(mngr, jax.eval_shape(lambda r: create_state(task, module, config, r), init_rng), start)
  state = jax.device_put(state, replicated)
  metrics_path = os.path.join(workdir, "metrics.jsonl")
  _rewind_metrics(metrics_path, start)

  # Checkpoint selection on a held-out slice (train/selection.py), for tasks that can score one.
  select_every = int(config.select.every) if "select" in config and hasattr(task, "select_score") else 0
  selecting = select_every > 0
  chosen = selection.load(workdir, str(config.select.metric)) if selecting else None
  step_fn = make_step(task, module, config, mesh)
  schedule = learning_rate_schedule(config)
  end = int(config.num_steps) if stop_at_step is None else min(int(config.num_steps), int(stop_at_step))
  bar = tqdm(total=int(config.num_steps), initial=start, desc=f"train {config.task}", unit="step",
             disable=not progress, dynamic_ncols=True)
  step = start
  t0, images_since, train_seconds = time.perf_counter(), 0, 0.0
  last = {}
  in_flight = collections.deque()  # metrics of the dispatched steps not yet waited for
  pending = collections.deque()    # log lines waiting for their step to finish (never stalls the loop)

  def write_logs(log, wait: bool) -> None:
    nonlocal last
    while pending and (wait or all(x.is_ready() for x in jax.tree.leaves(pending[0][1]))):
      with checkpoint.ctrl_c_deferred():  # a line taken from the queue is a line written
        at, metrics, seconds, images = pending.popleft()
        last = {"step": at, **{k: float(v) for k, v in jax.device_get(metrics).items()},
                "learning_rate": float(schedule(at - 1)), "images_per_s": images / max(seconds, 1e-9)}
        if not np.isfinite(last["loss"]):
          raise LcdError(f"loss became {last['loss']} at step {at}; lower --config.learning_rate "
                         f"(now {config.learning_rate}) or check the data")
        log.write(json.dumps(last) + "\n")
        log.flush()
        bar.set_postfix(loss=f"{last['loss']:.4g}")

  with open(metrics_path, "a") as log:
    try:
      while step < end:
        batch = jax.device_put(task.get_batch(data, config, step), batch_sharding)
        if len(in_flight) == 2:
          # Two steps in flight at most: batches are still prepared during compute, and the bar
          # follows the finished steps.
          jax.block_until_ready(in_flight.popleft())
        with checkpoint.ctrl_c_deferred():  # a step taken is a step counted, and queued for the log
          state, metrics = step_fn(state, batch, step_rng)
          in_flight.append(metrics)
          step += 1
          images_since += int(config.batch_size)
          bar.update(1)
          if step % int(config.log_every) == 0 or step == end:
            dt = time.perf_counter() - t0
            train_seconds += dt
            pending.append((step, metrics, dt, images_since))
            t0, images_since = time.perf_counter(), 0
        if selecting and (step % select_every == 0 or step == int(config.num_steps)):
          params = jax.device_get(state.params)
          chosen = selection.record(workdir, chosen, step, task.select_score(module, params, config, data), params)
        if step == int(config.num_steps):
          if selecting and chosen.best_step != step:
            # The model is the best-scoring step's parameters, not the last step's (`params`: this
            # step's, fetched to score it just above).
            best = selection.best_params(workdir, chosen, params)
            state = state.replace(params=jax.device_put(best, replicated))
          if hasattr(task, "after_training"):
            # Parameters fitted once training is done (e.g. whitening maps), in the final checkpoint.
            fitted = task.after_training(module, jax.device_get(state.params), config, data)
            state = state.replace(params=jax.device_put(fitted, replicated))
        checkpointing = step % int(config.checkpoint_every) == 0 or step == end
        # Every line up to a checkpoint is written before it, so a resume never lacks one.
        write_logs(log, wait=checkpointing)
        if checkpointing:
          checkpoint.save(mngr, step, state)
    except KeyboardInterrupt:
      # Not when the interrupt came during this step's own save (it completes first, then raises),
      # nor before this step's selection score or final fitting were done: the previous checkpoint
      # resumes exactly instead.
      unfinished = step == int(config.num_steps) or (
          selecting and step % select_every == 0 and step not in chosen.scores)
      if step > start and mngr.latest_step() != step and not unfinished:
        write_logs(log, wait=True)
        checkpoint.save(mngr, step, state)
      raise
    finally:
      bar.close()
      mngr.close()

  summary = {"step": step, "final": last}
  if step >= int(config.num_steps):
    params = jax.device_get(state.params)
    summary.update(task.finish(module, params, config, data, workdir) or {})
    summary["train_seconds_last_run"] = train_seconds
    if selecting:
      summary.update(selected_step=chosen.best_step, selection_metric=chosen.metric)
    atomic_write_json(os.path.join(workdir, "train_summary.json"), summary)
  return TrainResult(workdir=workdir, params=jax.device_get(state.params), summary=summary)
