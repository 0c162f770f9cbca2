"""Relaxation kernels: Jacobi, Gauss–Seidel, SOR, SSOR, SIRT and Kaczmarz (paper §2, eqs. 1–11).

Two faces of the same kernels:

- functions ``jacobi``, ``gauss_seidel``, ``sor``, ``ssor`` (`stationary`) and ``sirt``,
  ``kaczmarz`` (`projection`) that take a matrix (or, for ``sirt``, a linear function) and a
  right-hand side and return a :class:`RelaxSolution` (``.value``, ``.result``, ``.stats``;
  `results`);
- ``sirt_factors``: SIRT for many relaxation factors at once with the factor axis last, for
  matrix-free operators that act on a trailing axis of columns faster than ``jax.vmap``
  batches them (the sparse blur of ``jaxblur.deblur``);
- lineax solvers ``Jacobi``, ``GaussSeidel``, ``SOR``, ``SSOR``, ``SIRT``, ``Kaczmarz``
  (subclasses of :class:`lineax.AbstractLinearSolver`; `solvers`), so a relaxation can stand
  in wherever lineax solvers are accepted, e.g. ``optimistix.LevenbergMarquardt(...,
  linear_solver=lineax.Normal(SOR(omega=1.2, max_steps=500, rtol=1e-12, atol=1e-12)))``.

Every kernel jits, vmaps (over ``omega``, over right-hand sides, over matrices: sweeping 64
relaxation factors is one ``jax.vmap`` call) and differentiates (forward and reverse mode,
through the iteration as computed). How a solve stops is in `iteration`, what its status
means in `results`.
"""

from .. import _config  # noqa: F401  (float64 before any array is made)
from .projection import column_sq_norms, kaczmarz, sirt, sirt_factors
from .results import RESULTS, RelaxSolution
from .solvers import SIRT, SOR, SSOR, AbstractRelaxation, GaussSeidel, Jacobi, Kaczmarz
from .stationary import gauss_seidel, jacobi, sor, ssor

__all__ = [
    "RESULTS",
    "RelaxSolution",
    "jacobi",
    "gauss_seidel",
    "sor",
    "ssor",
    "sirt",
    "sirt_factors",
    "kaczmarz",
    "column_sq_norms",
    "AbstractRelaxation",
    "Jacobi",
    "GaussSeidel",
    "SOR",
    "SSOR",
    "SIRT",
    "Kaczmarz",
]
