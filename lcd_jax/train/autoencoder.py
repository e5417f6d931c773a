"""Task: train the DeconvNet autoencoder on reconstruction (MSE or L1)."""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np

from lcd_jax import models
from lcd_jax.data import mixture
from lcd_jax.data.preprocess import augment_batch
from lcd_jax.errors import LcdError
from lcd_jax.io_utils import save_figure
from lcd_jax.models import to_model_input


# The loss is a mean over equally weighted examples: with several devices the loop splits each batch
# over them (`step.data_parallel_train_step`).
EXAMPLE_MEAN_LOSS = True


def training_images(config, split: str | None = None) -> np.ndarray:
  """All images (both traversals for cross-traversal data) of the config's split, at the model's input size."""
  return mixture.all_images(config.data, tuple(int(v) for v in config.model.input_size), split=split or config.split)


def build_model(config):
  return models.build(config.model)


def prepare(config):
  return {"images": training_images(config)}


def init_params(module, rng, config):
  return models.init_params(module, config.model, rng)


def warm_start(params, config, workdir=None):
  return params


def reconstruction_loss(recon, target, kind: str):
  if kind == "mse":
    return jnp.mean((recon - target) ** 2)
  if kind == "l1":
    return jnp.mean(jnp.abs(recon - target))
  raise LcdError(f"config.loss={kind!r}: the autoencoder takes mse or l1")


def loss_fn(module, config):
  kind, augment = config.loss, config.augment

  def fn(params, batch, rng):
    x = to_model_input(batch["image"])
    if augment.enabled:
      x = augment_batch(rng, x[..., 0], brightness=augment.brightness, contrast=augment.contrast,
                        shift=augment.shift)[..., None]
    recon, _ = module.apply({"params": params}, x)
    return reconstruction_loss(recon, x, kind), {}
  return fn


def get_batch(data, config, step: int) -> dict:
  images = data["images"]
  idx = np.random.default_rng([int(config.seed), int(step)]).integers(0, len(images), int(config.batch_size))
  return {"image": images[idx]}


def finish(module, params, config, data, workdir):
  images = data["images"]
  idx = np.linspace(0, len(images) - 1, 8).astype(int)
  x = to_model_input(images[idx])
  recon, _ = jax.jit(module.apply)({"params": params}, x)
  loss = float(reconstruction_loss(recon, x, config.loss))
  save_reconstruction_grid(np.asarray(x[..., 0]), np.asarray(recon[..., 0]),
                           os.path.join(workdir, "reconstructions.png"))
  return {"reconstruction_loss_samples": loss}


def save_reconstruction_grid(inputs, recons, path: str) -> None:
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  n = len(inputs)
  fig, axes = plt.subplots(n, 2, figsize=(7, 1.1 * n * inputs.shape[1] / inputs.shape[2] * 3.2 + 0.5))
  for i in range(n):
    for j, (img, title) in enumerate(((inputs[i], "input"), (recons[i], "reconstruction"))):
      ax = axes[i, j]
      ax.imshow(img, cmap="gray", vmin=0, vmax=1)
      ax.set_xticks([]), ax.set_yticks([])
      if i == 0:
        ax.set_title(title)
  save_figure(fig, path)
