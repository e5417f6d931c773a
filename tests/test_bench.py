"""`lcd bench`: the PyTorch reference computes the JAX model (same weights -> same descriptors and
reconstructions), and a shrunken run writes every documented key. Speed targets live in
`lcd bench` itself, never here."""

import json

import jax
import numpy as np
import pytest

from lcd_jax.bench import bench
from lcd_jax.models.deconvnet import DeconvNetAE

SIZE = (16, 40)


@pytest.mark.parametrize("activation,stages", [("elu", ((2, 3), (5, 8), (5,))), ("relu", ((3,), (4, 2)))])
def test_torch_reference_matches_jax(activation, stages):
  torch = pytest.importorskip("torch", reason="optional extra lcd_jax[bench] not installed")
  from lcd_jax.bench import torch_reference
  module = DeconvNetAE(input_size=SIZE, stages=stages, activation=activation, lca_dim=7)
  variables = bench.random_variables(module, SIZE, seed=1)
  x = np.random.default_rng(0).random((3,) + SIZE + (1,), np.float32)
  z = np.asarray(jax.jit(lambda v, x: module.apply(v, x, method="describe"))(variables, x))
  recon = np.asarray(jax.jit(lambda v, x: module.apply(v, x)[0])(variables, x))
  ref = torch_reference.build(variables["params"], stages, SIZE, activation)
  xt = torch.from_numpy(x.transpose(0, 3, 1, 2).copy())
  with torch.no_grad():
    zt, rt = ref.describe(xt).numpy(), ref(xt).numpy().transpose(0, 2, 3, 1)
  np.testing.assert_allclose(zt, z, atol=2e-6)
  np.testing.assert_allclose(rt, recon, atol=2e-6)


def test_shrunken_bench_writes_every_key(monkeypatch, tmp_path):
  monkeypatch.setattr(bench, "IMAGE_SIZE", SIZE)
  monkeypatch.setattr(bench, "ENCODE_BATCH", 8)
  monkeypatch.setattr(bench, "TRAIN_BATCH", 4)
  monkeypatch.setattr(bench, "SEARCH_SIZES", (300, 1000))
  monkeypatch.setattr(bench, "SEARCH_DIM", 16)

  def detector(ctx):   # how a later section plugs in: a plain function in the tuple
    return {"detector": {"frames": 3, "uses_model": ctx.model()[0].input_size == SIZE}}

  sections = bench.SECTIONS[:3] + (bench.storage, detector)
  lines = []
  results = bench.run(quick=True, sections=sections, log=lines.append)
  path = tmp_path / "bench.json"
  bench.write_json(str(path), results)
  got = json.loads(path.read_text())
  enc, tr = got["encode"], got["train_step"]
  assert enc["images_per_s"] > 0 and enc["latency_ms"] > 0 and enc["batch_size"] == 8
  # float32 descriptor + int8 pre-LCA maps (the detector's default Data(H)) and their scale
  assert got["bytes_per_frame"] == 4 * 5 * 40 + (16 // 8) * (40 // 8) * 5 + 4
  assert got["detector"] == {"frames": 3, "uses_model": True}
  rows = got["search"]
  assert {(r["db_size"], r["backend"], r["queries"]) for r in rows} >= {
      (n, b, q) for n in (300, 1000) for b in ("exact", "hamming") for q in ("random", "revisit")}
  for r in rows:
    assert r["queries_per_s"] > 0 and r["ms_per_query"] > 0 and 0 <= r["recall_at_k"] <= 1
    if r["backend"] != "hamming":       # exact backends agree with the float32 reference
      assert r["top1_agreement"] == 1.0 and r["recall_at_k"] == 1.0
    elif r["queries"] == "revisit":     # approximate: finds what a loop-closure query is after
      assert r["top1_agreement"] >= 0.9
  assert set(got["machine"]) >= {"cpu", "cpu_count", "jax_devices", "load_average_start", "load_average_end"}
  assert got["versions"]["jax"] == jax.__version__
  try:
    import torch  # noqa: F401
    assert enc["ratio"] == pytest.approx(enc["images_per_s"] / enc["reference_images_per_s"])
    assert tr["ratio"] == pytest.approx(tr["images_per_s"] / tr["reference_images_per_s"])
    assert enc["max_abs_diff_vs_reference"] < 1e-5
  except ImportError:
    assert "reference_images_per_s" not in enc and any("torch not installed" in ln for ln in lines)
  table = bench.format_table(got)
  assert "encode:" in table and "db_size" in table and "detector:" in table


def test_missing_torch_and_renderer_are_skipped_with_a_message(monkeypatch):
  import builtins
  real_import = builtins.__import__

  def fake_import(name, globals=None, locals=None, fromlist=(), level=0):
    if name == "torch" or (name == "lcd_jax.data.world" and "measure_render_speed" in (fromlist or ())):
      raise ImportError(f"No module named {name!r}")
    return real_import(name, globals, locals, fromlist, level)

  monkeypatch.setattr(builtins, "__import__", fake_import)
  lines = []
  ctx = bench.Context(quick=True, log=lines.append)
  assert bench.render(ctx) == {}
  assert bench._torch_or_none(ctx, "encode") is None
  assert any("render: skipped" in ln for ln in lines) and any("torch not installed" in ln for ln in lines)


def test_cli_sections_and_json(tmp_path, capsys):
  from lcd_jax.cli import main
  out = tmp_path / "b.json"
  assert main(["bench", "--sections", "storage", "--json", str(out)]) == 0
  got = json.loads(out.read_text())
  assert got["bytes_per_frame"] == 4 * 200 + 12 * 42 * 5 + 4
  assert main(["bench", "--sections", "nope"]) == 2
  assert "unknown nope" in capsys.readouterr().err
