"""The relaxation kernels as lineax linear solvers, to stand in wherever lineax solvers are
accepted (e.g. as the linear solver of optimistix's Levenberg–Marquardt)."""

import dataclasses
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax.numpy as jnp
import jax.tree_util as jtu
import lineax as lx
import numpy as np
from jaxtyping import Array

from .projection import kaczmarz, sirt
from .results import RESULTS, RelaxSolution, Sweep, check_omega, check_steps
from .stationary import gauss_seidel, jacobi, sor, ssor

__all__ = ["AbstractRelaxation", "Jacobi", "GaussSeidel", "SOR", "SSOR", "SIRT", "Kaczmarz"]


def _ravel(tree) -> Array:
    leaves = jtu.tree_leaves(tree)
    return jnp.concatenate([jnp.ravel(leaf) for leaf in leaves])


def _unravel(flat: Array, structure):
    leaves, treedef = jtu.tree_flatten(structure)
    out, start = [], 0
    for leaf in leaves:
        size = int(np.prod(leaf.shape))
        out.append(flat[start : start + size].reshape(leaf.shape).astype(leaf.dtype))
        start += size
    return jtu.tree_unflatten(treedef, out)


def _to_lineax(result: RESULTS) -> lx.RESULTS:
    # lineax has no "diverged"; its closest item is an iterative breakdown.
    out = lx.RESULTS.successful
    out = lx.RESULTS.where(result == RESULTS.max_steps_reached, lx.RESULTS.max_steps_reached, out)
    out = lx.RESULTS.where(result == RESULTS.diverged, lx.RESULTS.breakdown, out)
    return lx.RESULTS.where(result == RESULTS.nonfinite, lx.RESULTS.nonfinite_input, out)


class _Structures(eqx.Module):
    in_structure: Any = eqx.field(static=True)
    out_structure: Any = eqx.field(static=True)


class AbstractRelaxation(lx.AbstractLinearSolver):
    """A relaxation kernel as a lineax linear solver.

    ``init`` materialises the operator (``operator.as_matrix()``): the sequential sweeps of
    Gauss–Seidel, SOR and Kaczmarz need individual matrix entries, so these solvers suit the
    small dense systems of e.g. Levenberg–Marquardt steps; for large matrix-free SIRT use
    :func:`sirt` directly. Pytree operators are flattened in lineax's leaf order. The ``y0``
    option is the initial iterate. Square solvers (Jacobi, Gauss–Seidel, SOR, SSOR) reject
    non-square operators: wrap them in ``lineax.Normal(...)`` for least squares (the normal
    matrix is SPD, so SOR then converges for every ω in (0, 2)).
    """

    _square: eqx.AbstractClassVar[bool]
    # The kernel function: it takes every field of the solver as a keyword of its own name.
    _kernel: eqx.AbstractClassVar[Callable[..., RelaxSolution]]

    def __check_init__(self):
        name = type(self).__name__
        if hasattr(self, "omega"):
            check_omega(name, self.omega)
        check_steps(name, self.max_steps, self.rtol, self.atol, getattr(self, "sweep", None))

    def _solve(self, matrix: Array, vector: Array, x0: Array | None) -> RelaxSolution:
        """Run the kernel on a flat system, with the solver's fields as its keywords."""
        settings = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        return self._kernel(matrix, vector, x0=x0, **settings)

    def init(self, operator: lx.AbstractLinearOperator, options: dict[str, Any]):
        del options
        if self._square and operator.in_size() != operator.out_size():
            raise ValueError(
                f"`{type(self).__name__}()` may only be used with square operators; got "
                f"{operator.out_size()}×{operator.in_size()}. Use `lineax.Normal("
                f"{type(self).__name__}(...))` for least squares."
            )
        structures = _Structures(operator.in_structure(), operator.out_structure())
        return operator.as_matrix(), structures

    def compute(self, state, vector, options: dict[str, Any]):
        matrix, structures = state
        y0 = options.get("y0")
        x0 = None if y0 is None else _ravel(y0)
        sol = self._solve(matrix, _ravel(vector), x0)
        value = _unravel(sol.value, structures.in_structure)
        return value, _to_lineax(sol.result), sol.stats

    def transpose(self, state, options: dict[str, Any]):
        del options
        matrix, structures = state
        swapped = _Structures(structures.out_structure, structures.in_structure)
        return (matrix.T, swapped), {}

    def conj(self, state, options: dict[str, Any]):
        # Real matrices only: conjugation is the identity.
        return state, options

    def assume_full_rank(self) -> bool:
        # SIRT/Kaczmarz handle rank-deficient R; square relaxations need a nonzero diagonal
        # and, to converge, a nonsingular matrix.
        return self._square


class Jacobi(AbstractRelaxation):
    """:func:`jacobi` as a lineax solver."""

    max_steps: int = eqx.field(static=True)
    omega: float | Array = 1.0
    rtol: float = 0.0
    atol: float = 0.0
    _square = True
    _kernel = staticmethod(jacobi)


class SOR(AbstractRelaxation):
    """:func:`sor` as a lineax solver."""

    omega: float | Array
    max_steps: int = eqx.field(static=True)
    rtol: float = 0.0
    atol: float = 0.0
    sweep: Sweep = eqx.field(static=True, default="forward")
    _square = True
    _kernel = staticmethod(sor)


class GaussSeidel(AbstractRelaxation):
    """:func:`gauss_seidel` as a lineax solver."""

    max_steps: int = eqx.field(static=True)
    rtol: float = 0.0
    atol: float = 0.0
    sweep: Sweep = eqx.field(static=True, default="forward")
    _square = True
    _kernel = staticmethod(gauss_seidel)


class SSOR(AbstractRelaxation):
    """:func:`ssor` as a lineax solver."""

    omega: float | Array
    max_steps: int = eqx.field(static=True)
    rtol: float = 0.0
    atol: float = 0.0
    _square = True
    _kernel = staticmethod(ssor)


class SIRT(AbstractRelaxation):
    """:func:`sirt` (eq. 11) as a lineax solver: least squares for any (m, n) operator."""

    omega: float | Array
    max_steps: int = eqx.field(static=True)
    rtol: float = 0.0
    atol: float = 0.0
    _square = False
    _kernel = staticmethod(sirt)


class Kaczmarz(AbstractRelaxation):
    """:func:`kaczmarz` as a lineax solver (consistent systems)."""

    max_steps: int = eqx.field(static=True)
    omega: float | Array = 1.0
    rtol: float = 0.0
    atol: float = 0.0
    sweep: Sweep = eqx.field(static=True, default="forward")
    _square = False
    _kernel = staticmethod(kaczmarz)
