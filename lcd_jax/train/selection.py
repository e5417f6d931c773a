"""Picking the training step whose parameters score best on a held-out slice.

With `config.select.every = N > 0`, a task that provides `select_score(module, params, config,
data) -> float` (higher = better) is scored every N steps and at the last one. The best step's
parameters are kept in `<workdir>/selected/` and its scores in `<workdir>/selection.json`
(both written so that a crash keeps the previous best); after the last step the loop swaps the
best parameters in, before any fitted parameters (`after_training`) and the final checkpoint,
so the workdir's model is the selected one. A resumed run continues the same selection.
"""

from __future__ import annotations

import dataclasses
import json
import os

import jax

from lcd_jax import checkpoint
from lcd_jax.errors import LcdError
from lcd_jax.io_utils import atomic_write_json


@dataclasses.dataclass
class Selection:
  """Scores of the scored steps (step -> score) and the best of them (None before the first)."""
  metric: str
  scores: dict[int, float] = dataclasses.field(default_factory=dict)
  best_step: int | None = None

  @property
  def best_score(self) -> float:
    return self.scores[self.best_step] if self.best_step is not None else float("-inf")

  def to_json(self) -> dict:
    return {"metric": self.metric, "best_step": self.best_step,
            "scores": {str(k): v for k, v in sorted(self.scores.items())}}


def _path(workdir: str) -> str:
  return os.path.join(workdir, "selection.json")


def _params_dir(workdir: str) -> str:
  return os.path.join(workdir, "selected")


def load(workdir: str, metric: str) -> Selection:
  """The selection so far (empty for a new run)."""
  path = _path(workdir)
  if not os.path.isfile(path):
    return Selection(metric)
  try:
    with open(path) as f:
      raw = json.load(f)
    return Selection(str(raw["metric"]), {int(k): float(v) for k, v in raw["scores"].items()}, raw["best_step"])
  except (OSError, ValueError, KeyError, TypeError) as e:
    raise LcdError(f"{path}: unreadable selection ({e}); delete it and {_params_dir(workdir)} to restart "
                   "the selection, or retrain") from None


def record(workdir: str, selection: Selection, step: int, score: float, params) -> Selection:
  """Adds `step`'s score; when it is the best so far (or ties it) its parameters are saved before the
  JSON that names it (two kept on disk, so a crash in between leaves the previous best loadable)."""
  scores = {**selection.scores, int(step): float(score)}
  best = selection.best_step
  if best is None or float(score) >= selection.best_score:   # ties go to the later, longer-trained step
    mngr = checkpoint.manager(_params_dir(workdir), max_to_keep=2)
    try:
      checkpoint.save(mngr, int(step), params)
    finally:
      mngr.close()
    best = int(step)
  out = Selection(selection.metric, scores, best)
  atomic_write_json(_path(workdir), out.to_json())
  return out


def best_params(workdir: str, selection: Selection, like):
  """The saved parameters of the best step, in the structure (and placement) of `like`."""
  mngr = checkpoint.manager(_params_dir(workdir), max_to_keep=2)
  try:
    return checkpoint.restore(mngr, jax.eval_shape(lambda: like), selection.best_step)
  finally:
    mngr.close()
