"""The pure, jitted train step shared by every task."""

from __future__ import annotations

import functools
from typing import Callable

import jax
import optax

from lcd_jax.train.state import TrainState

# loss_fn(params, batch, rng) -> (loss, metrics dict)
LossFn = Callable


def train_step(state: TrainState, batch: dict, rng: jax.Array, *, loss_fn: LossFn):
  """One optimiser step. `rng` is the run's key; it is folded with the step so
  that a resumed run draws the same randomness as an uninterrupted one."""
  rng = jax.random.fold_in(rng, state.step)
  (loss, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params, batch, rng)
  return _update(state, loss, aux, grads)


def _update(state: TrainState, loss, aux: dict, grads):
  """The optimiser update and the step's metrics."""
  new_state = state.apply_gradients(grads=grads)
  metrics = {"loss": loss, "grad_norm": optax.tree.norm(grads),
             "param_norm": optax.tree.norm(new_state.params), **aux}
  return new_state, metrics


def jit_train_step(loss_fn: LossFn):
  """`train_step` bound to a loss, jitted with the state donated."""
  return jax.jit(functools.partial(train_step, loss_fn=loss_fn), donate_argnums=0)


def data_parallel_train_step(state: TrainState, batch: dict, rng: jax.Array, *, loss_fn: LossFn, mesh):
  """`train_step` with the batch split over the first axis of `mesh` (`jax.shard_map`): every device
  takes the loss and gradients of its share, the shares' means are averaged (`pmean`), and every
  device applies the same update to its replica of the state.

  Only for losses that are a mean over equally weighted examples (the autoencoder's reconstruction
  loss): then the mean of the shares' means is the batch mean, and the step equals `train_step` up
  to float summation order (tests/test_sharding.py). A loss that couples the examples of a batch
  (triplet mining, class-weighted means) would change meaning. Randomness (augmentation) is folded
  with the device index, so shares draw differently, not as one device would draw for the batch.
  On a CPU this is what uses every core: XLA runs the CPU kernels' loops on one thread per device
  (expose one device per core: XLA_FLAGS=--xla_force_host_platform_device_count=N)."""
  from jax.sharding import PartitionSpec as P
  axis = mesh.axis_names[0]
  rng = jax.random.fold_in(rng, state.step)

  def local(params, batch):
    key = jax.random.fold_in(rng, jax.lax.axis_index(axis))
    (loss, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, batch, key)
    return jax.lax.pmean((loss, aux, grads), axis)

  # check_vma=False: the CPU kernels' custom VJPs return gradients without the varying-axis type.
  loss, aux, grads = jax.shard_map(local, mesh=mesh, in_specs=(P(), P(axis)), out_specs=P(),
                                   check_vma=False)(state.params, batch)
  return _update(state, loss, aux, grads)


def jit_data_parallel_train_step(loss_fn: LossFn, mesh):
  """`data_parallel_train_step` bound to a loss and a mesh, jitted with the state donated."""
  return jax.jit(functools.partial(data_parallel_train_step, loss_fn=loss_fn, mesh=mesh), donate_argnums=0)
