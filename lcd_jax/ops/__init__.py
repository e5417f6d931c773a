"""The DeconvNet's convolutions and switch pooling, from one of two backends with one interface.

- `xla` (`lcd_jax.ops.xla`): NHWC arrays and lax's own convolution: what GPUs and TPUs run, and
  the reference the other backend is tested against.
- `cpu` (`lcd_jax.ops.cpu`): kernels for the DeconvNet's narrow 3x3 convolutions on CPU, where
  XLA's generic convolution with 1-8 channels runs at a few percent of the machine's peak:
  channel-major, batch-minor tiles (~8x faster encoding, ~3x faster training at 96 x 336).

A backend is a module with these functions (X: an array in the backend's own layout):

    enter(x_BxHxWxC) -> X                  leave(X) -> x_BxHxWxC
    conv(X, kernel_3x3xIxO, bias_O, activation) -> X        3x3, zero padding 1, then activation
    conv_pool(X, kernel, bias, activation) -> (X, switches) the same conv, then 2x2 switch pooling
    unpool(X, switches) -> X               leave_switches(switches) -> int8 (B, h, w, C)
    tiled(fn, tile, args_B, args_T) -> (out_B, out_T)       fn over batch tiles (xla: one call)

`switches` are in the backend's layout; `tiled` returns per-tile outputs (out_T) that only a
later `tiled` call of the same backend reads. Both backends compute the same function up to float
summation order, with identical switches and gradient routing (tests/test_cpu_kernels.py).
"""

from __future__ import annotations

from typing import Sequence

from lcd_jax.ops import cpu, xla

BACKENDS = ("auto", "cpu", "xla")
ACTIVATIONS = ("elu", "relu", "leaky_relu")   # leaky_relu: slope 0.1
AUTO_MIN_PIXELS = 96 * 96


def conv_widths(stages: Sequence[Sequence[int]], in_channels: int = 1) -> list[tuple[int, int]]:
  """(in, out) channels of every encoder conv."""
  widths, c = [], in_channels
  for stage in stages:
    for wd in stage:
      widths.append((c, int(wd)))
      c = int(wd)
  return widths


def cpu_kernels_pay(stages: Sequence[Sequence[int]], image_hw=(96, 336), max_macs_per_pixel: int = 9 * 512) -> bool:
  """Whether `backend="auto"` takes the CPU kernels: every conv has few multiply-adds per pixel
  (9 x in x out; measured still 2x faster to encode at 16 -> 32 channels) and the image has at
  least 96 x 96 pixels (the kernels compile ~5 s longer, which small images do not win back)."""
  narrow = all(9 * ci * co <= max_macs_per_pixel for ci, co in conv_widths(stages))
  return narrow and int(image_hw[0]) * int(image_hw[1]) >= AUTO_MIN_PIXELS


def backend(name: str, stages: Sequence[Sequence[int]], image_hw):
  """The backend module `name` (auto | cpu | xla) picks for these stages and input size (H, W)."""
  if name not in BACKENDS:
    raise ValueError(f"ops backend {name!r}: use one of {', '.join(BACKENDS)}")
  if name == "auto":
    name = "cpu" if cpu_kernels_pay(stages, image_hw) else "xla"
  return cpu if name == "cpu" else xla


def check_activation(name: str) -> None:
  if name not in ACTIVATIONS:
    raise ValueError(f"activation {name!r}: use one of {', '.join(ACTIVATIONS)}")


__all__ = ["ACTIVATIONS", "BACKENDS", "backend", "check_activation", "conv_widths", "cpu_kernels_pay", "cpu", "xla"]
