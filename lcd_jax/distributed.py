"""Multi-host start-up: `jax.distributed.initialize()` when LCD_DISTRIBUTED=1.

Run the same `lcd ...` command on every host with LCD_DISTRIBUTED=1. On a
cluster JAX detects (SLURM, Open MPI, Cloud TPU, ...) nothing else is needed;
elsewhere also set LCD_COORDINATOR=host:port (process 0's address),
LCD_NUM_PROCESSES and LCD_PROCESS_ID. After it, `jax.devices()` lists every
host's devices, so the train loop's `data_mesh()` and `ExactIndex`'s mesh span
all of them. Must run before any JAX computation: the CLI calls it first.
"""

from __future__ import annotations

import os

from lcd_jax.errors import LcdError, require


def maybe_initialize_distributed(environ=None) -> bool:
  """Initialises multi-host JAX if LCD_DISTRIBUTED=1; returns whether it did."""
  env = os.environ if environ is None else environ
  flag = env.get("LCD_DISTRIBUTED", "").strip()
  if flag in ("", "0"):
    return False
  require(flag == "1", f"LCD_DISTRIBUTED={flag!r}: set it to 1 to start multi-host JAX, or unset it")
  kwargs = {}
  if env.get("LCD_COORDINATOR"):
    kwargs["coordinator_address"] = env["LCD_COORDINATOR"]
  for name, key in (("LCD_NUM_PROCESSES", "num_processes"), ("LCD_PROCESS_ID", "process_id")):
    if env.get(name):
      try:
        kwargs[key] = int(env[name])
      except ValueError:
        raise LcdError(f"{name}={env[name]!r}: expected an integer") from None
  import jax
  try:
    jax.distributed.initialize(**kwargs)
  except (RuntimeError, ValueError) as e:
    raise LcdError(f"LCD_DISTRIBUTED=1: jax.distributed.initialize failed ({e}); set LCD_COORDINATOR=host:port, "
                   "LCD_NUM_PROCESSES and LCD_PROCESS_ID, or run under a cluster manager JAX detects") from None
  return True


def use_every_core(divides: int | None = None, environ=None) -> int:
  """One XLA CPU device per core, set before the backend starts, so that data-parallel code
  (`lcd_jax.api.data_parallel`, the autoencoder's `shard_map` train step) uses the whole CPU: XLA
  runs the CPU kernels' loops on one thread per device. With `divides`, the count is the largest
  that divides it (a batch split evenly). An explicit device count in XLA_FLAGS is left alone, and
  the flag only concerns the CPU platform (a GPU machine is unaffected). Returns the count set (0:
  none set)."""
  env = os.environ if environ is None else environ
  flags = env.get("XLA_FLAGS", "")
  cores = os.cpu_count() or 1
  if "xla_force_host_platform_device_count" in flags or cores < 2:
    return 0
  n = cores if divides is None else max(d for d in range(1, cores + 1) if int(divides) % d == 0)
  if n < 2:
    return 0
  env["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={n}".strip()
  return n
