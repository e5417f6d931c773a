"""Loading `configs/*.py` (each with `get_config()`, maybe `get_sweep()`) and
applying `--config.a.b=value` overrides, in one place for train, sweep and demo."""

from __future__ import annotations

import ast
import importlib.util
import json
import os

import ml_collections

from lcd_jax.errors import LcdError, require


def load_module(path: str):
  require(os.path.isfile(path), f"{path}: config file not found; pass e.g. --config configs/deconvnet_ae.py")
  name = "lcd_config_" + os.path.splitext(os.path.basename(path))[0]
  spec = importlib.util.spec_from_file_location(name, path)
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  require(hasattr(module, "get_config"), f"{path}: a config file must define get_config()")
  return module


def load_config(path: str, overrides: list[str] | dict | None = None) -> ml_collections.ConfigDict:
  config = load_module(path).get_config()
  return apply_overrides(config, overrides or [])


def _parse_value(text: str):
  try:
    return ast.literal_eval(text)
  except (ValueError, SyntaxError):
    return text


def apply_overrides(config: ml_collections.ConfigDict, overrides) -> ml_collections.ConfigDict:
  """`overrides`: ["--config.lr=0.1", ...] or {"lr": 0.1, "model.lca_dim": 20}."""
  if isinstance(overrides, dict):
    items = list(overrides.items())
  else:
    items = []
    for arg in overrides:
      require(arg.startswith("--config.") and "=" in arg,
              f"argument {arg!r}: overrides look like --config.field=value (e.g. --config.num_steps=100)")
      key, value = arg[len("--config."):].split("=", 1)
      items.append((key, _parse_value(value)))
  config = config.copy_and_resolve_references()
  for key, value in items:
    _set(config, key, value)
  return config


def _set(config, dotted: str, value) -> None:
  *parents, leaf = dotted.split(".")
  node = config
  for p in parents:
    require(p in node, f"--config.{dotted}: no field {p!r} in the config")
    node = node[p]
  require(leaf in node, f"--config.{dotted}: no field {leaf!r} in the config "
                        f"(fields here: {', '.join(sorted(node.keys()))})")
  current = node[leaf]
  if isinstance(current, (tuple, list)) and isinstance(value, (int, float, str)) and not isinstance(value, bool):
    value = _parse_value(value) if isinstance(value, str) else (value,)
  if isinstance(current, tuple) and isinstance(value, list):
    value = tuple(value)
  try:
    node[leaf] = value
  except (TypeError, ValueError) as e:
    raise LcdError(f"--config.{dotted}={value!r}: {e}") from None


def placeholder_free(config) -> dict:
  """A plain dict of the config for config.json (placeholders become None)."""
  return json.loads(config.to_json_best_effort())


def from_json(text: str) -> ml_collections.ConfigDict:
  return ml_collections.ConfigDict(json.loads(text), type_safe=True)


CONFIGS_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "configs")
TASK_CONFIGS = {"autoencoder": "deconvnet_ae.py", "siamese": "siamese.py", "segmenter": "segmenter.py"}


def deep_update(dst: dict, src: dict) -> dict:
  """`dst` with every value of `src` written over it, nested dicts merged (in place; returned)."""
  for k, v in src.items():
    if isinstance(v, dict) and isinstance(dst.get(k), dict):
      deep_update(dst[k], v)
    else:
      dst[k] = v
  return dst


def task_defaults_under(saved: dict) -> dict:
  """A saved config (plain dict) completed with the fields its task's config file has gained
  since (`configs/<task>.py` stays the one home of every default)."""
  task = saved.get("task")
  require(task in TASK_CONFIGS, f"config task={task!r}: use one of {', '.join(TASK_CONFIGS)}")
  base = placeholder_free(load_module(os.path.join(CONFIGS_DIR, TASK_CONFIGS[task])).get_config())
  return deep_update(base, saved)


def with_task_defaults(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
  """`task_defaults_under` for a loaded ConfigDict."""
  return ml_collections.ConfigDict(task_defaults_under(config.to_dict()), type_safe=True)


__all__ = ["load_config", "load_module", "apply_overrides", "placeholder_free", "from_json", "deep_update",
           "task_defaults_under", "with_task_defaults", "CONFIGS_DIR"]
