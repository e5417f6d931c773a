"""A real interrupt: `lcd train` (a Siamese run, augmented, on the CPU kernels) gets SIGINT
mid-run, checkpoints, and the same command resumes to parameters bit-equal to an
uninterrupted run. And a real crash: a process killed (SIGKILL) in the middle of saving its
checkpoint or its map leaves the previous one loadable."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import textwrap
import threading
import time

import jax
import numpy as np
import pytest

import lcd_jax
from lcd_jax import checkpoint

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
WORLD = "synthetic:frames=240,blocks=2,loops=1,speed=0.5,size=96x96,exclude=20"
# 96 x 96 inputs and narrow stages: backend="auto" takes the CPU kernels.
OVERRIDES = {
    "data": WORLD, "model.input_size": "(96, 96)", "model.stages": "((2,), (4,))", "model.lca_dim": "4",
    "model.head": "embedding", "model.embed_dim": "8", "loss": "triplet", "margin": "0.3", "batch_size": "8",
    "num_steps": "60", "log_every": "2", "checkpoint_every": "10", "warmup_steps": "2",
    "augment.brightness": "0.3", "augment.contrast": "0.3", "augment.shift": "2", "augment.gamma": "0.3",
    "augment.blur": "0.5", "eval.max_pairs": "64",
}


def _train_command(workdir: str) -> list[str]:
  return ([sys.executable, "-m", "lcd_jax.cli", "train", "--config", os.path.join(REPO, "configs", "siamese.py"),
           "--workdir", workdir] + [f"--config.{k}={v}" for k, v in OVERRIDES.items()])


def _logged_steps(workdir: str) -> list[int]:
  path = os.path.join(workdir, "metrics.jsonl")
  if not os.path.exists(path):
    return []
  with open(path) as f:
    return [json.loads(line)["step"] for line in f if line.strip()]


class _Progress:
  """The child's stderr, read live by a thread: the steps its progress bar has shown, and the text."""

  def __init__(self, proc):
    self.text = ""
    self.reader = threading.Thread(target=self._read, args=(proc.stderr,), daemon=True)
    self.reader.start()

  def _read(self, stream) -> None:
    for chunk in iter(lambda: stream.read(64), ""):
      self.text += chunk

  @property
  def steps(self) -> list[int]:
    # Parsed from the whole text: a bar's "12/60 " may straddle two chunks.
    return [int(m) for m in re.findall(r"(\d+)/%s " % OVERRIDES["num_steps"], self.text)]


def test_sigint_then_resume_is_bit_equal_to_an_uninterrupted_run(tmp_path):
  from lcd_jax import ops
  assert ops.backend("auto", ((2,), (4,)), (96, 96)) is ops.cpu
  full, split = str(tmp_path / "full"), str(tmp_path / "split")
  # The three runs share the session's XLA cache (conftest): the second and third load the first's programs.
  subprocess.run(_train_command(full), cwd=REPO, check=True, capture_output=True, timeout=300)
  proc = subprocess.Popen(_train_command(split), cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                          text=True)
  # The bar, not metrics.jsonl (written lazily), says where the run is: Ctrl-C at step 5 or soon after.
  progress = _Progress(proc)
  deadline = time.time() + 240
  while time.time() < deadline and not any(s >= 5 for s in progress.steps) and proc.poll() is None:
    time.sleep(0.01)
  assert proc.poll() is None, "the run finished before it could be interrupted"
  proc.send_signal(signal.SIGINT)
  try:
    proc.wait(timeout=120)
  finally:
    proc.kill()   # a no-op once it has exited
  progress.reader.join(timeout=10)  # stderr closes when the child exits
  assert proc.returncode == 130 and "interrupted" in progress.text, progress.text[-2000:]
  stopped = checkpoint.latest_step(split)
  assert 5 <= stopped < 60     # Ctrl-C checkpoints the step it reached
  subprocess.run(_train_command(split), cwd=REPO, check=True, capture_output=True, timeout=300)
  assert checkpoint.latest_step(split) == 60
  a, b = lcd_jax.load(full).variables, lcd_jax.load(split).variables
  for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
    np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
  assert _logged_steps(split) == list(range(2, 61, 2))     # no line lost or repeated across the interrupt


def test_ctrl_c_during_a_checkpoint_save_is_raised_after_it(tmp_path, monkeypatch):
  import jax.numpy as jnp
  if threading.current_thread() is not threading.main_thread():
    pytest.skip("signal handlers need the main thread")
  mngr = checkpoint.manager(str(tmp_path))
  real_save = mngr.save

  def interrupted_save(*args, **kwargs):
    os.kill(os.getpid(), signal.SIGINT)        # Ctrl-C arrives in the middle of the save
    time.sleep(0.05)
    return real_save(*args, **kwargs)
  monkeypatch.setattr(mngr, "save", interrupted_save)
  raised = False
  try:
    checkpoint.save(mngr, 1, {"w": jnp.ones(3)})
  except KeyboardInterrupt:
    raised = True
  mngr.close()
  assert raised and checkpoint.latest_step(str(tmp_path)) == 1
  restored = checkpoint.restore_params(str(tmp_path), {"w": jax.ShapeDtypeStruct((3,), np.float32)})
  np.testing.assert_array_equal(np.asarray(restored["w"]), np.ones(3))


def test_an_ignored_ctrl_c_stays_ignored_in_a_deferred_block():
  if threading.current_thread() is not threading.main_thread():
    pytest.skip("signal handlers need the main thread")
  previous = signal.signal(signal.SIGINT, signal.SIG_IGN)   # as for a job started with `nohup` or `&`
  try:
    with checkpoint.ctrl_c_deferred():
      os.kill(os.getpid(), signal.SIGINT)
      time.sleep(0.05)
  except KeyboardInterrupt:   # caught here: an escaped one would stop the whole test session
    pytest.fail("an ignored SIGINT became a KeyboardInterrupt")
  finally:
    signal.signal(signal.SIGINT, previous)


KILL_MID_SAVE = r"""
import os, signal, sys
import numpy as np
target, path = sys.argv[1], sys.argv[2]
real_replace = os.replace

def killed(src, dst, *a, **k):
  # The new file or directory is fully written but not yet renamed into place: die now.
  os.kill(os.getpid(), signal.SIGKILL)

if target == "checkpoint":
  import jax.numpy as jnp
  from lcd_jax import checkpoint
  mngr = checkpoint.manager(path)
  checkpoint.save(mngr, 1, {"w": jnp.ones(3)})
  os.replace = os.rename = killed
  import pathlib
  pathlib.Path.rename = pathlib.Path.replace = lambda self, dst: killed(self, dst)
  checkpoint.save(mngr, 2, {"w": jnp.full(3, 2.0)})
else:
  from lcd_jax.detector.mapstore import write_map
  write_map(path, {"frames": 3}, {"low": np.ones((3, 4), np.float32)})
  os.replace = killed
  write_map(path, {"frames": 5}, {"low": np.full((5, 4), 2.0, np.float32)})
print("not killed")
"""


def _killed_mid_save(target: str, path: str) -> None:
  proc = subprocess.run([sys.executable, "-c", textwrap.dedent(KILL_MID_SAVE), target, path], cwd=REPO,
                        capture_output=True, text=True, timeout=120)
  assert proc.returncode == -signal.SIGKILL, (proc.returncode, proc.stdout, proc.stderr[-2000:])


def test_kill_during_a_checkpoint_save_keeps_the_previous_checkpoint(tmp_path):
  workdir = str(tmp_path / "run")
  _killed_mid_save("checkpoint", workdir)
  assert checkpoint.latest_step(workdir) == 1
  restored = checkpoint.restore_params(workdir, {"w": jax.ShapeDtypeStruct((3,), np.float32)})
  np.testing.assert_array_equal(np.asarray(restored["w"]), np.ones(3))


def test_kill_during_a_map_save_keeps_the_previous_map(tmp_path):
  from lcd_jax.detector.mapstore import read_map
  path = str(tmp_path / "map.npz")
  _killed_mid_save("map", path)
  header, arrays = read_map(path)
  assert header["frames"] == 3
  np.testing.assert_array_equal(arrays["low"], np.ones((3, 4), np.float32))
