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
  new_state = state.apply_gradients(grads=grads)
  metrics = {"loss": loss, "grad_norm": optax.tree.norm(grads),
             "param_norm": optax.tree.norm(new_state.params), **aux}
  return new_state, metrics


def jit_train_step(loss_fn: LossFn):
  """`train_step` bound to a loss, jitted with the state donated."""
  return jax.jit(functools.partial(train_step, loss_fn=loss_fn), donate_argnums=0)
