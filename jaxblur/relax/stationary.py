"""Jacobi, Gauss–Seidel, SOR and SSOR on a square matrix (paper eqs. 3, 4, 7–9)."""

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Float

from .iteration import row_sweep, run_residual
from .results import (
    RelaxSolution,
    Sweep,
    as_shaped,
    check_omega,
    check_steps,
    common_dtype,
    is_traced,
)

__all__ = ["jacobi", "gauss_seidel", "sor", "ssor"]


def _square_system(name, A, b, x0, omega):
    A = jnp.asarray(A)
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise ValueError(f"`{name}(A)` must be a square matrix (n, n); got shape {A.shape}.")
    n = A.shape[0]
    dtype = common_dtype(A, b, x0, omega)
    A = A.astype(dtype)
    b = as_shaped(name, "b", b, (n,), dtype, f"`A` of shape {A.shape}")
    x0 = jnp.zeros(n, dtype) if x0 is None else as_shaped(name, "x0", x0, (n,), dtype, "`b`")
    d = jnp.diagonal(A)
    msg = f"`{name}(A)` has a zero on its diagonal; relaxation divides by a_ii (paper eq. 3)."
    if is_traced(d):
        d = eqx.error_if(d, jnp.any(d == 0), msg)
    else:
        rows = np.flatnonzero(np.asarray(d) == 0)
        if rows.size:
            raise ValueError(msg[:-1] + f", in row {int(rows[0])}.")
    return A, b, x0, d, dtype


def jacobi(
    A: Float[ArrayLike, "n n"],
    b: Float[ArrayLike, " n"],
    *,
    omega: float | Float[ArrayLike, ""] = 1.0,
    x0: Float[ArrayLike, " n"] | None = None,
    max_steps: int,
    rtol: float = 0.0,
    atol: float = 0.0,
    record_residuals: bool = False,
    throw: bool = False,
) -> RelaxSolution:
    """(Damped) Jacobi iteration for ``A x = b``: x ← x + ω D⁻¹ (b − A x).

    The simultaneous form of eq. (3) with the relaxation of eq. (4): every x_i is updated
    from the previous iterate only. It is eq. (11) applied to a square system (SIRT on the
    normal equations is Jacobi on RᵀR). Converges for SPD A iff 0 < ω < 2/λ_max(D⁻¹A).
    """
    return _square("jacobi", A, b, omega, x0, max_steps, rtol, atol, None, record_residuals, throw)


def _sor_sweep(A, b, d, omega, sweep: Sweep):
    """One SOR sweep, row by row as in eq. (4): x_i ← x_i + ω (b_i − A_i·x)/a_ii.

    A_i·x includes a_ii x_i, so this is x_i ← (1 − ω) x_i + ω (b_i − Σ_{j≠i} a_ij x_j)/a_ii
    with the newest x_j, the iteration matrix of eq. (9) without forming (L + D/ω)⁻¹.

    Why a loop over rows and not one triangular solve with D + ωL: the matrix D + ωL differs
    per ω, so under ``jax.vmap`` over 64 factors a triangular solve becomes 64 batched
    triangular solves, which XLA's CPU backend runs about 10× slower than this loop, whose
    rows vectorise over the batch (measured on the 256-unknown Poisson problem). Reverse-mode
    differentiation stores one iterate per row, O(n²) memory per sweep.
    """

    def update(i, x):
        return x.at[i].add(omega * (b[i] - A[i] @ x) / d[i])

    return row_sweep(update, A.shape[0], sweep)


def sor(
    A: Float[ArrayLike, "n n"],
    b: Float[ArrayLike, " n"],
    *,
    omega: float | Float[ArrayLike, ""],
    x0: Float[ArrayLike, " n"] | None = None,
    max_steps: int,
    rtol: float = 0.0,
    atol: float = 0.0,
    sweep: Sweep = "forward",
    record_residuals: bool = False,
    throw: bool = False,
) -> RelaxSolution:
    """Successive over-relaxation for ``A x = b`` (paper eqs. 3, 4, 7–9).

    Each sweep visits the rows in order (``"forward"``), in reverse (``"backward"``), or both
    (``"symmetric"``: forward then backward, counted as one step, i.e. SSOR). ω = 1 is
    Gauss–Seidel (eq. 3). Converges for SPD A iff 0 < ω < 2 (Ostrowski–Reich); on the model
    problem the optimum is ω = 2/(1 + sqrt(1 − ρ_J²)) with ρ_SOR = ω − 1.

    Unlike ``pyamg.relaxation.relaxation.sor(..., sweep="symmetric")``, which ignores ω and does
    symmetric Gauss–Seidel, the symmetric sweep here uses ω in both half-sweeps.
    """
    return _square("sor", A, b, omega, x0, max_steps, rtol, atol, sweep, record_residuals, throw)


def _square(name, A, b, omega, x0, max_steps, rtol, atol, sweep, record, throw):
    """Validate eagerly (so static mistakes are ValueErrors), then run one jitted core."""
    check_omega(name, omega)
    check_steps(name, max_steps, rtol, atol, sweep)
    A, b, x0, d, dtype = _square_system(name, A, b, x0, omega)
    # omega as an array: one compilation serves every factor.
    omega = jnp.asarray(omega, dtype)
    return _square_core(
        A,
        b,
        x0,
        d,
        omega,
        jacobi=name == "jacobi",
        sweep=sweep,
        max_steps=max_steps,
        rtol=rtol,
        atol=atol,
        record=record,
        throw=throw,
    )


@eqx.filter_jit
def _square_core(A, b, x0, d, omega, *, jacobi, sweep, max_steps, rtol, atol, record, throw):
    if jacobi:

        def step(x):
            return x + omega * (b - A @ x) / d

    else:
        step = _sor_sweep(A, b, d, omega, sweep)
    return run_residual(
        A,
        b,
        x0,
        omega,
        step,
        max_steps=max_steps,
        rtol=rtol,
        atol=atol,
        record=record,
        throw=throw,
    )


def gauss_seidel(
    A: Float[ArrayLike, "n n"],
    b: Float[ArrayLike, " n"],
    *,
    x0: Float[ArrayLike, " n"] | None = None,
    max_steps: int,
    rtol: float = 0.0,
    atol: float = 0.0,
    sweep: Sweep = "forward",
    record_residuals: bool = False,
    throw: bool = False,
) -> RelaxSolution:
    """Gauss–Seidel iteration, eq. (3): SOR with ω = 1."""
    return _square(
        "gauss_seidel", A, b, 1.0, x0, max_steps, rtol, atol, sweep, record_residuals, throw
    )


def ssor(
    A: Float[ArrayLike, "n n"],
    b: Float[ArrayLike, " n"],
    *,
    omega: float | Float[ArrayLike, ""],
    x0: Float[ArrayLike, " n"] | None = None,
    max_steps: int,
    rtol: float = 0.0,
    atol: float = 0.0,
    record_residuals: bool = False,
    throw: bool = False,
) -> RelaxSolution:
    """Symmetric SOR: a forward SOR sweep then a backward one, per step (eqs. 4, 9)."""
    return _square(
        "ssor", A, b, omega, x0, max_steps, rtol, atol, "symmetric", record_residuals, throw
    )
