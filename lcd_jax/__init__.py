"""lcd_jax: visual loop-closure detection in JAX/Flax.

    import lcd_jax
    model = lcd_jax.load("runs/demo/model")           # config + latest checkpoint
    z = lcd_jax.encode(model.module, model.variables, images)   # pure; jit/vmap/grad it
    S = lcd_jax.compare(model.module, model.variables, z, z)
"""

from lcd_jax.api import Model, compare, compare_jit, encode, encode_jit, features, features_jit, load
from lcd_jax.errors import LcdError

__all__ = ["Model", "LcdError", "encode", "encode_jit", "compare", "compare_jit", "features", "features_jit",
           "load", "LoopDetector"]


def __getattr__(name):
  # The detector pulls in OpenCV and the index; import it only when asked for.
  if name == "LoopDetector":
    from lcd_jax.detector import LoopDetector
    return LoopDetector
  raise AttributeError(f"module 'lcd_jax' has no attribute {name!r}")
