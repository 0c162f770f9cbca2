import jax

import jaxblur  # noqa: F401  (enables x64)

jax.config.update("jax_enable_x64", True)
