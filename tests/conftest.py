import os

import jax

import jaxblur  # noqa: F401  (enables x64)

jax.config.update("jax_enable_x64", True)
# The in-process `jaxblur` commands of the tests compile without the on-disk cache
# (`jaxblur.enable_compile_cache`): no writes to the user's cache, and the same work
# wherever the suite runs. test_cli.py tests the cache in subprocesses.
os.environ["JAXBLUR_CACHE_DIR"] = ""
