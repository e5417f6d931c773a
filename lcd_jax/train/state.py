"""Train state and optimiser from the config."""

from __future__ import annotations

import jax
import optax
from flax.training import train_state

from lcd_jax.errors import LcdError
from lcd_jax.models.whitening import is_fitted_param

TrainState = train_state.TrainState


def learning_rate_schedule(config) -> optax.Schedule:
  base, steps, warmup = float(config.learning_rate), int(config.num_steps), max(int(config.warmup_steps), 1)
  start = base / warmup  # not 0: the first step must move the parameters
  if config.schedule == "constant":
    return optax.join_schedules([optax.linear_schedule(start, base, warmup), optax.constant_schedule(base)],
                                [warmup])
  if config.schedule == "cosine":
    return optax.warmup_cosine_decay_schedule(start, base, warmup, max(steps, warmup + 1), end_value=base * 0.01)
  raise LcdError(f"config.schedule={config.schedule!r}: use cosine or constant")


def make_optimizer(config) -> optax.GradientTransformation:
  lr = learning_rate_schedule(config)
  if config.optimizer == "adam":
    opt = optax.adam(lr)
  elif config.optimizer == "adamw":
    opt = optax.adamw(lr, weight_decay=float(config.weight_decay))
  elif config.optimizer == "sgd":
    opt = optax.sgd(lr, momentum=0.9)
  else:
    raise LcdError(f"config.optimizer={config.optimizer!r}: use adam, adamw or sgd")
  if float(config.grad_clip) > 0:
    opt = optax.chain(optax.clip_by_global_norm(float(config.grad_clip)), opt)
  if "whiten" in config.model and str(config.model.whiten) != "none":   # only Siamese models whiten
    # Whitening maps are fitted after training (models/whitening.py), never moved by the optimiser
    # (nor by its weight decay). Only then is the optimiser wrapped: older checkpoints keep their state.
    opt = optax.multi_transform({"train": opt, "fitted": optax.set_to_zero()},
                                lambda params: jax.tree_util.tree_map_with_path(
                                    lambda path, _: "fitted" if is_fitted_param(path) else "train", params))
  return opt
