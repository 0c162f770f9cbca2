"""Numerical configuration applied when jaxblur is imported.

jaxblur fits sub-pixel geometry (0.01 px is 4 µm at 1 m): float32 loses that in the
ray–plane intersection, so importing jaxblur turns on ``jax_enable_x64``. Set the
environment variable ``JAXBLUR_NO_X64=1`` before importing to leave JAX's setting alone;
every function then follows the dtype of its inputs.
"""

import os

import jax

if os.environ.get("JAXBLUR_NO_X64", "") not in ("1", "true", "True"):
    jax.config.update("jax_enable_x64", True)
