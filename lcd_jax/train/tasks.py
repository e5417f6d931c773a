"""What a task provides to the loop (a module with these functions):

  build_model(config) -> flax module
  prepare(config) -> data                      # loaded once per run
  init_params(module, rng, config) -> params   # random init, shapes only depend on config
  warm_start(params, config, workdir) -> params   # e.g. encoder weights from an autoencoder workdir
  loss_fn(module, config) -> fn(params, batch, rng) -> (loss, metrics)
  get_batch(data, config, step) -> dict of numpy arrays   # deterministic in (seed, step)
  finish(module, params, config, data, workdir) -> dict   # pictures, quick evaluation

and optionally pretraining(config, workdir) -> (config, workdir) | None, a run the loop trains (or
resumes) before a fresh start, whose weights warm_start then reads; after_training(module, params,
config, data) -> params, run once after the last
step, before its checkpoint (parameters fitted rather than trained, e.g. whitening maps), and
EXAMPLE_MEAN_LOSS = True when the loss is a mean over equally weighted examples
(the loop then splits batches over several devices with `shard_map`, see `step.py`).
"""

from __future__ import annotations

import importlib

from lcd_jax.errors import require

TASKS = {"autoencoder": "lcd_jax.train.autoencoder",
         "siamese": "lcd_jax.train.siamese",
         "segmenter": "lcd_jax.train.segmenter"}


def get(name: str):
  require(name in TASKS, f"config.task={name!r}: use one of {', '.join(TASKS)}")
  return importlib.import_module(TASKS[name])
