"""notebooks/loss_comparison.ipynb runs top to bottom in the venv's Python: its
tiny sweep (one short training per loss) and the side-by-side plots."""

import json
import os
import sys
import time

import nbformat
from nbclient import NotebookClient
from tests.conftest import tiny_nordland

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
NOTEBOOK = os.path.join(REPO, "notebooks", "loss_comparison.ipynb")


def venv_kernel(tmp_path) -> str:
  """A `python3` kernelspec that starts this interpreter (the venv's), found first via JUPYTER_PATH."""
  spec = tmp_path / "jupyter" / "kernels" / "python3"
  spec.mkdir(parents=True)
  (spec / "kernel.json").write_text(json.dumps({
      "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
      "display_name": "Python 3 (lcd_jax venv)", "language": "python"}))
  return str(tmp_path / "jupyter")


def test_loss_comparison_notebook_runs_tiny_sweep(tmp_path, monkeypatch):
  monkeypatch.setenv("JUPYTER_PATH", venv_kernel(tmp_path))
  monkeypatch.delenv("LCD_SWEEP_SUMMARY", raising=False)
  monkeypatch.setenv("LCD_SWEEP_DATA", f"nordland:{tiny_nordland(tmp_path / 'nord.npz')}")
  monkeypatch.setenv("LCD_TINY_SWEEP_DIR", str(tmp_path / "sweep"))
  nb = nbformat.read(NOTEBOOK, as_version=4)
  t0 = time.perf_counter()
  NotebookClient(nb, kernel_name="python3", timeout=110, resources={"metadata": {"path": REPO}}).execute()
  elapsed = time.perf_counter() - t0
  outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
  text = "".join(o.get("text", "") for o in outputs if o.get("output_type") == "stream")
  assert sys.executable in text, "the notebook must run in the venv's interpreter"
  assert "4 finished points" in text and "failed: none" in text, text   # 3 losses + the Mahalanobis distance
  assert any("image/png" in o.get("data", {}) for o in outputs), "the comparison plot is missing"
  for loss in ("contrastive", "triplet", "bce"):
    assert loss in text
  assert (tmp_path / "sweep" / "summary.png").exists()
  assert elapsed < 120, f"the tiny notebook run took {elapsed:.0f} s"
