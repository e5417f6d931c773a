"""User-facing errors: one line that names the input and the fix.

The CLI catches `LcdError` and prints its message without a traceback; any
other exception is a bug and keeps its traceback.
"""


class LcdError(Exception):
  """A problem with the user's input (file, spec, shape, checkpoint)."""


def require(condition: bool, message: str) -> None:
  """Raises `LcdError(message)` unless `condition` holds."""
  if not condition:
    raise LcdError(message)
