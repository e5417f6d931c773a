"""lcd_jax.host_memory: the CLI's malloc settings."""

import ctypes.util

import pytest

from lcd_jax.errors import LcdError
from lcd_jax.host_memory import keep_freed_memory


def test_keep_freed_memory_settings():
  """The CLI's malloc settings apply on glibc, can be switched off, and reject a bad value."""
  assert keep_freed_memory({"LCD_KEEP_FREED_MEMORY": "0"}) is False
  with pytest.raises(LcdError, match="LCD_KEEP_FREED_MEMORY"):
    keep_freed_memory({"LCD_KEEP_FREED_MEMORY": "yes"})
  if "libc.so" not in str(ctypes.util.find_library("c")):
    pytest.skip("not glibc: keep_freed_memory leaves malloc alone")
  assert keep_freed_memory({}) is True
