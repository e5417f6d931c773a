"""`empty_buffer.empty` (uninitialised arrays on CPU) and the fast convolutions that use it.

The fast path's channel loops write every element of the arrays they start from `empty`; with
LCD_EMPTY_BUFFERS=nan those arrays start as NaN, so an element read before it is written shows
up in the outputs or gradients. The mode is read when a function is traced: each test jits anew.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lcd_jax.errors import LcdError
from lcd_jax.models import empty_buffer, fast_conv
from lcd_jax.models.deconvnet import DeconvNetAE

from tests.test_fast_encoder import _images, _params

SIZE = (16, 24)


def _native_or_skip():
  if not empty_buffer.native():
    pytest.skip(f"the empty-buffer handler is not available here: {empty_buffer.describe()}")


def _loss_and_grads(module, variables, x):
  """The autoencoder's MSE loss, its parameter gradients, and the descriptors (fast path)."""
  def loss(p):
    recon, _ = module.apply({"params": p}, x)
    return jnp.mean((recon - x) ** 2)
  value, grads = jax.jit(jax.value_and_grad(loss))(variables["params"])
  code = jax.jit(lambda v: module.apply(v, x, method="describe"))(variables)
  return jax.tree.map(np.asarray, (value, grads, code))


def _outputs_in_mode(monkeypatch, mode):
  monkeypatch.setenv("LCD_EMPTY_BUFFERS", mode)
  module = DeconvNetAE(input_size=SIZE, impl="fast")
  return _loss_and_grads(module, _params(module, size=SIZE), _images(3, size=SIZE))


def test_every_element_is_written_before_it_is_read(monkeypatch):
  zeros = _outputs_in_mode(monkeypatch, "0")
  nans = _outputs_in_mode(monkeypatch, "nan")
  for a, b in zip(jax.tree.leaves(zeros), jax.tree.leaves(nans)):
    assert np.all(np.isfinite(b)), "an element of an empty buffer was read before it was written"
    np.testing.assert_array_equal(a, b)


def test_a_border_left_unwritten_shows_as_nan(monkeypatch):
  # The check above can fail: with the bottom border row not written, NaN reaches the outputs.
  monkeypatch.setenv("LCD_EMPTY_BUFFERS", "nan")

  def without_bottom_row(like, shape):
    out = jax.lax.dynamic_update_slice(empty_buffer.empty(like, shape), jnp.zeros((shape[0], 1) + tuple(shape[2:])),
                                       (0, 0, 0, 0))
    col = jnp.zeros(tuple(shape[:2]) + (1,) + tuple(shape[3:]))
    return jax.lax.dynamic_update_slice(jax.lax.dynamic_update_slice(out, col, (0, 0, 0, 0)), col,
                                        (0, 0, shape[2] - 1, 0))

  monkeypatch.setattr(fast_conv, "_bordered_buffer", without_bottom_row)
  module = DeconvNetAE(input_size=SIZE, impl="fast")
  value, _, _ = _loss_and_grads(module, _params(module, size=SIZE), _images(2, size=SIZE))
  assert np.isnan(value)


def test_uninitialised_buffers_give_the_zero_filled_results(monkeypatch):
  monkeypatch.setenv("LCD_EMPTY_BUFFERS", "1")
  _native_or_skip()
  native = _outputs_in_mode(monkeypatch, "1")
  zeros = _outputs_in_mode(monkeypatch, "0")
  for a, b in zip(jax.tree.leaves(native), jax.tree.leaves(zeros)):
    np.testing.assert_array_equal(a, b)


def test_the_cpu_program_calls_the_handler_and_other_platforms_do_not(monkeypatch):
  monkeypatch.setenv("LCD_EMPTY_BUFFERS", "1")
  _native_or_skip()
  fill = jax.jit(lambda x: jax.lax.dynamic_update_slice(empty_buffer.empty(x, (2, 5)), x[None], (1, 0)))
  hlo = fill.lower(jnp.arange(5.0)).compile().as_text()
  assert 'custom_call_target="lcd_empty"' in hlo
  np.testing.assert_array_equal(np.asarray(fill(jnp.arange(5.0)))[1], np.arange(5.0))
  # Another platform's lowering takes zeros (the handler is registered for the CPU only).
  other = jax.jit(lambda x: empty_buffer.empty(x, (2, 5))).trace(jnp.ones(3)).lower(lowering_platforms=("cuda",))
  assert "lcd_empty" not in other.as_text()


def test_empty_under_vmap_and_shard_map(monkeypatch):
  monkeypatch.setenv("LCD_EMPTY_BUFFERS", "1")
  x = jnp.arange(12.0).reshape(3, 4)
  put = lambda r: jax.lax.dynamic_update_slice(empty_buffer.empty(r, (2, 4)), r[None], (0, 0))[:1]
  np.testing.assert_array_equal(np.asarray(jax.jit(jax.vmap(put))(x))[:, 0], np.asarray(x))
  mesh = jax.make_mesh((1,), ("data",), axis_types=(jax.sharding.AxisType.Auto,))
  rows = jax.sharding.PartitionSpec("data")
  shard = jax.jit(jax.shard_map(lambda r: jax.vmap(put)(r), mesh=mesh, in_specs=rows, out_specs=rows))
  np.testing.assert_array_equal(np.asarray(shard(x))[:, 0], np.asarray(x))


def test_a_bad_mode_is_refused_and_a_failed_build_falls_back_to_zeros(monkeypatch, tmp_path):
  monkeypatch.setenv("LCD_EMPTY_BUFFERS", "maybe")
  with pytest.raises(LcdError, match="LCD_EMPTY_BUFFERS='maybe'"):
    empty_buffer.empty(jnp.ones(2), (3,))
  monkeypatch.setenv("LCD_EMPTY_BUFFERS", "1")
  monkeypatch.setenv("LCD_CACHE", str(tmp_path))
  monkeypatch.setenv("CC", str(tmp_path / "no-such-compiler"))
  monkeypatch.setattr(empty_buffer, "_state", {})
  assert not empty_buffer.native()
  assert empty_buffer.describe().startswith("zeros (OSError: ")
  np.testing.assert_array_equal(np.asarray(jax.jit(lambda x: empty_buffer.empty(x, (3,)))(jnp.ones(2))), 0.0)
  assert not list(tmp_path.glob("native/*.so"))


def test_a_corrupt_cached_library_is_rebuilt(monkeypatch, tmp_path):
  monkeypatch.setenv("LCD_CACHE", str(tmp_path))
  path = tmp_path / "native" / empty_buffer._library_name()
  path.parent.mkdir()
  path.write_bytes(b"not a shared library")
  try:
    empty_buffer._load_handler()
  except OSError as e:   # only where this machine cannot compile at all
    pytest.skip(f"no C compiler here: {e}")
  assert path.read_bytes()[:4] == b"\x7fELF" or path.read_bytes()[:4] in (b"\xcf\xfa\xed\xfe", b"\xca\xfe\xba\xbe")


def test_an_unwritable_cache_builds_for_the_process(monkeypatch, tmp_path):
  blocker = tmp_path / "a-file"
  blocker.write_text("not a folder")
  monkeypatch.setenv("LCD_CACHE", str(blocker / "cache"))
  try:
    handler = empty_buffer._load_handler()
  except OSError as e:
    pytest.skip(f"no C compiler here: {e}")
  assert handler is not None and blocker.read_text() == "not a folder"
