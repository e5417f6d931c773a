"""The public functional API.

Pure and un-jitted, so callers can `jit`, `vmap` or `grad` through them:

    z = lcd_jax.encode(module, variables, images_BxHxW)   # (B, D) descriptors
    S = lcd_jax.compare(module, variables, za, zb)        # (Na, Nb) similarity, higher = closer

Jitted conveniences: `encode_jit`, `compare_jit`, and `load(workdir)`, which
returns a `Model` with batched numpy helpers (`describe`, `features`, `similarity`).
"""

from __future__ import annotations

import dataclasses
import json
import os

import jax
import numpy as np

from lcd_jax import checkpoint
from lcd_jax.batching import batched
from lcd_jax.config_utils import from_json, with_task_defaults
from lcd_jax.data import images as image_io
from lcd_jax.errors import LcdError, require
from lcd_jax.models import build, init_params, to_model_input


def encode(module, variables, images_BxHxW: jax.Array) -> jax.Array:
  """Images (uint8, or float in [0, 1]; (B, H, W) or (B, H, W, 1)) -> descriptors (B, D).

  For the autoencoder: the LCA code, flattened and L2-normalised."""
  return module.apply(variables, to_model_input(images_BxHxW), method="describe")


def features(module, variables, images_BxHxW: jax.Array) -> dict:
  """{"low": (B, D) descriptor, "high": (B, F) pre-bottleneck feature}, both L2-normalised."""
  return module.apply(variables, to_model_input(images_BxHxW), method="features")


def compare(module, variables, za_NxD: jax.Array, zb_MxD: jax.Array) -> jax.Array:
  """Similarity of every descriptor in `za` to every one in `zb`: (N, M)."""
  return module.apply(variables, za_NxD, zb_MxD, method="compare")


encode_jit = jax.jit(encode, static_argnums=0)
features_jit = jax.jit(features, static_argnums=0)
compare_jit = jax.jit(compare, static_argnums=0)


def data_parallel(fn, mesh: jax.sharding.Mesh | None = None):
  """`fn(module, variables, images)` jitted with the batch split over the devices of `mesh`
  (default: a 1-D mesh of all local devices), the variables replicated: every device encodes its
  share (`jax.shard_map`). On a CPU, XLA runs these loops on one thread, so to use every core
  expose one device per core before JAX starts
  (XLA_FLAGS=--xla_force_host_platform_device_count=N; `lcd bench` does). The batch must divide
  by the device count."""
  from jax.sharding import PartitionSpec as P
  if mesh is None:
    mesh = jax.make_mesh((jax.local_device_count(),), ("data",), axis_types=(jax.sharding.AxisType.Auto,),
                         devices=jax.local_devices())
  axis = mesh.axis_names[0]

  def run(module, variables, images):
    return jax.shard_map(lambda v, x: fn(module, v, x), mesh=mesh, in_specs=(P(), P(axis)),
                         out_specs=P(axis))(variables, images)
  return jax.jit(run, static_argnums=0)


@dataclasses.dataclass(frozen=True)
class Model:
  """A trained model: config, Linen module and variables, with numpy helpers."""
  config: object
  module: object
  variables: dict

  @property
  def input_size(self) -> tuple[int, int]:
    return tuple(int(v) for v in self.config.model.input_size)

  def _prepare(self, images) -> np.ndarray:
    images = np.asarray(images)
    if images.ndim == 2:
      images = images[None]
    require(images.ndim == 3, f"images must be (N, H, W) grey, got shape {images.shape}")
    return image_io.resize(images, self.input_size)

  def describe(self, images, batch_size: int = 256) -> np.ndarray:
    return batched(lambda x: encode_jit(self.module, self.variables, x), self._prepare(images), batch_size)

  def features(self, images, batch_size: int = 256) -> dict:
    return batched(lambda x: features_jit(self.module, self.variables, x), self._prepare(images), batch_size)

  def similarity(self, za, zb, block: int = 2048) -> np.ndarray:
    """(Na, Nb) similarity, computed in blocks of `block` rows."""
    za, zb = np.asarray(za, np.float32), np.asarray(zb, np.float32)
    return np.concatenate([np.asarray(compare_jit(self.module, self.variables, za[i:i + block], zb))
                           for i in range(0, len(za), block)]) if len(za) else np.zeros((0, len(zb)), np.float32)


def load(workdir: str, step: int | None = None) -> Model:
  """Config and parameters of the latest (or given) checkpoint in `workdir` (parameters only: the
  optimiser state stays on disk)."""
  path = os.path.join(workdir, "config.json")
  require(os.path.isfile(path), f"{workdir}: no config.json here; pass the --workdir of a `lcd train` run")
  try:
    with open(path) as f:
      config = with_task_defaults(from_json(f.read()))
  except (json.JSONDecodeError, ValueError) as e:
    raise LcdError(f"{path}: unreadable config ({e}); retrain or restore the file") from None
  require(checkpoint.latest_step(workdir) is not None,
          f"{workdir}: no finished checkpoint yet; train (or resume) with `lcd train --workdir {workdir}`")
  module = build(config.model)
  abstract = jax.eval_shape(lambda r: init_params(module, config.model, r), jax.random.key(0))
  params = checkpoint.restore_params_only(workdir, abstract, step)
  return Model(config=config, module=module, variables={"params": jax.device_get(params)})
