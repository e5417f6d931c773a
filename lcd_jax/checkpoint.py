"""The one module that talks to orbax (its API churns; keep it here).

A workdir holds `checkpoints/<step>/`; orbax writes each step to a temporary
directory and renames it when complete, so a crash mid-save leaves the previous
checkpoint intact.
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading

import jax
import orbax.checkpoint as ocp

from lcd_jax.errors import LcdError


def _directory(workdir: str) -> str:
  return os.path.join(os.path.abspath(workdir), "checkpoints")


def manager(workdir: str, max_to_keep: int = 2) -> ocp.CheckpointManager:
  options = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True,
                                         enable_async_checkpointing=False)
  return ocp.CheckpointManager(_directory(workdir), options=options)


@contextlib.contextmanager
def ctrl_c_deferred():
  """Ctrl-C during the block is raised when it ends: an interrupted orbax save leaves a temporary
  directory that a second save of the same step cannot remove, and a training step must not be
  taken without being counted (its checkpoint would be labelled one step short)."""
  if (threading.current_thread() is not threading.main_thread()
      or signal.getsignal(signal.SIGINT) is not signal.default_int_handler):
    yield   # an ignored or custom SIGINT handler stays in charge
    return
  received = []
  previous = signal.signal(signal.SIGINT, lambda signum, frame: received.append(signum))
  try:
    yield
  finally:
    signal.signal(signal.SIGINT, previous)
  if received:
    raise KeyboardInterrupt


def save(mngr: ocp.CheckpointManager, step: int, state) -> None:
  """Saves `step` and waits for it; a Ctrl-C meanwhile is raised once the save is complete."""
  with ctrl_c_deferred():
    mngr.save(int(step), args=ocp.args.StandardSave(state), force=True)
    mngr.wait_until_finished()


def latest_step(workdir: str) -> int | None:
  """Latest finished step in `workdir`, or None. Orbax names finished steps by
  their number; unfinished ones carry a temporary suffix and are ignored."""
  directory = _directory(workdir)
  if not os.path.isdir(directory):
    return None
  steps = [int(n) for n in os.listdir(directory) if n.isdigit()]
  return max(steps) if steps else None


def _on_this_topology(abstract_state):
  """Leaves without a sharding get the first local device's: a checkpoint written on several
  devices (e.g. a data-parallel run, whose state is replicated) then restores in a process with
  fewer, instead of orbax refusing the other topology."""
  one = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])

  def leaf(a):
    if isinstance(a, jax.ShapeDtypeStruct) and a.sharding is None:
      return jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=one)
    return a
  return jax.tree.map(leaf, abstract_state)


def restore(mngr: ocp.CheckpointManager, abstract_state, step: int | None = None):
  """Restores `step` (default: latest) into the structure of `abstract_state`
  (from `jax.eval_shape`). Raises LcdError naming the directory when the
  checkpoint is missing or does not fit the config."""
  step = mngr.latest_step() if step is None else step
  where = os.path.join(str(mngr.directory), str(step))
  if step is None:
    raise LcdError(f"{mngr.directory}: no checkpoint; train first with `lcd train --workdir ...`")
  try:
    return mngr.restore(step, args=ocp.args.StandardRestore(_on_this_topology(abstract_state)))
  except Exception as e:  # orbax raises many types for corrupt / mismatched data
    msg = str(e).splitlines()[0][:200] if str(e) else type(e).__name__
    raise LcdError(f"{where}: checkpoint is corrupt or does not match config.json ({msg}); "
                   "delete this step directory to fall back to an earlier one, or retrain") from None


def restore_params(workdir: str, abstract_state, step: int | None = None):
  with manager(workdir) as mngr:
    return restore(mngr, abstract_state, step)



def restore_params_only(workdir: str, abstract_params, step: int | None = None):
  """The parameters alone (`state.params`) of a checkpoint, for inference: the optimiser state
  is neither rebuilt nor read. Raises LcdError as `restore` does."""
  step = latest_step(workdir) if step is None else int(step)
  if step is None:
    raise LcdError(f"{_directory(workdir)}: no checkpoint; train first with `lcd train --workdir ...`")
  where = os.path.join(_directory(workdir), str(step))
  item = {"params": _on_this_topology(abstract_params)}
  restore_args = jax.tree.map(lambda a: ocp.ArrayRestoreArgs(sharding=a.sharding), item)
  try:
    with ocp.PyTreeCheckpointer() as ckptr:
      out = ckptr.restore(os.path.join(where, "default"),
                          args=ocp.args.PyTreeRestore(item=item, restore_args=restore_args, partial_restore=True))
  except Exception as e:  # orbax raises many types for corrupt / mismatched data
    msg = str(e).splitlines()[0][:200] if str(e) else type(e).__name__
    raise LcdError(f"{where}: checkpoint is corrupt or does not match config.json ({msg}); "
                   "delete this step directory to fall back to an earlier one, or retrain") from None
  return out["params"]
