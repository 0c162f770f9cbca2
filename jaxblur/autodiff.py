"""Helpers for `jax.custom_jvp` rules defined with ``symbolic_zeros=True``.

With symbolic zeros a rule learns which inputs carry no tangent and can skip their work
(the renderer's and the fit's rules skip the rays' and the target's derivatives, zero in
almost every use); these helpers test for such tangents and turn them back into arrays
where a rule hands them on to `jax.jvp`.
"""

import jax
import jax.numpy as jnp
import numpy as np

from . import _config  # noqa: F401  (float64 before any array is made)

__all__ = ["is_zero", "instantiate", "all_zero"]


def is_zero(t) -> bool:
    """Whether the tangent `t` is a symbolic zero: the input it belongs to carries none."""
    return isinstance(t, jax.custom_derivatives.SymbolicZero)


def instantiate(tangents, primals):
    """A custom_jvp rule's symbolic-zero tangents (`symbolic_zeros=True`) as arrays, to
    pass on to `jax.jvp` (float0 for integer and boolean leaves, e.g. the rays' `ok` mask)."""

    def inst(t, p):
        if not is_zero(t):
            return t
        if jnp.issubdtype(jnp.result_type(p), jnp.inexact):
            return jnp.zeros_like(p)
        return np.zeros(jnp.shape(p), jax.dtypes.float0)

    return jax.tree.map(inst, tangents, primals, is_leaf=is_zero)


def all_zero(tangents) -> bool:
    """Whether every leaf of a pytree of tangents is a symbolic zero, so that a rule can
    skip the inputs' forward-mode derivative altogether."""
    return all(is_zero(t) for t in jax.tree.leaves(tangents, is_leaf=is_zero))
