"""What a relaxation solve returns, and the argument checks every kernel shares.

Status (``RESULTS``). ``nonfinite`` when an input holds NaN/inf; ``diverged`` when ``omega`` is a
traced value outside (0, 2), or the final residual is non-finite, or it exceeds
``1e6 × (||r₀|| + ||b||)``; ``max_steps_reached`` when a tolerance was given and not met;
``successful`` otherwise. A Python-float ``omega`` outside (0, 2) is a ``ValueError`` at call time.

Why (0, 2) for every method: for SOR, ρ(L_ω) ≥ |ω − 1| for any matrix (Kahan), so ω ∉ (0, 2)
never converges, and for SPD matrices every ω ∈ (0, 2) converges (Ostrowski–Reich). For damped
Jacobi and SIRT the iteration matrix is I − ω D⁻¹A whose eigenvalues average 1 − ω (the trace
of D⁻¹A is n), so again ω ∉ (0, 2) cannot converge; inside it convergence needs
ω < 2/λ_max(D⁻¹A), which depends on the problem and is therefore left to the status. For
Kaczmarz, each row projection is a contraction only for ω ∈ (0, 2).
"""

from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

# The checks (`check_omega`, `check_steps`, `as_shaped`, ...) are public for the kernels'
# files; the package exports these.
__all__ = ["RESULTS", "RelaxSolution", "Sweep"]


Sweep = Literal["forward", "backward", "symmetric"]


class RESULTS(eqx.Enumeration):
    """Status of a relaxation solve (cf. ``lineax.RESULTS``, ``optimistix.RESULTS``)."""

    successful = ""
    max_steps_reached = (
        "The relaxation did not reach `rtol`/`atol` within `max_steps` sweeps. Increase "
        "`max_steps`, or choose a better relaxation factor `omega`."
    )
    diverged = (
        "The relaxation diverged: `omega` lies outside (0, 2), or the residual became "
        "non-finite or grew by more than 1e6. For Jacobi and SIRT try a smaller `omega`; "
        "Gauss-Seidel/SOR are only guaranteed to converge on SPD or diagonally dominant "
        "matrices."
    )
    nonfinite = "The relaxation received non-finite input (NaN or inf in `A`/`R`, `b`/`y`, `x0`)."


class RelaxSolution(eqx.Module):
    """The outcome of a relaxation solve.

    - ``value``: the last iterate x⁽ᵏ⁾.
    - ``result``: a :class:`RESULTS` item.
    - ``stats``: ``num_steps`` (sweeps done), ``residual_norm`` (2-norm of the final residual)
      and, when ``record_residuals=True``, ``residual_norms`` of shape ``(max_steps,)``: the
      residual after sweep k at index k − 1, NaN after the last sweep. SIRT also reports
      ``normal_residual_norm(s)``, ``||Rᵀ(y − Rx)||``.
    """

    value: Float[Array, "*shape"]
    result: RESULTS
    stats: dict[str, Array]


# ---------------------------------------------------------------------------------------------
# argument checks (static ones raise ValueError; traced ones become a status or eqx.error_if)


def is_static_number(x) -> bool:
    """A Python or NumPy number (not a bool, not an array): checked at call time."""
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, bool)


def check_omega(name: str, omega) -> None:
    """Refuse a static relaxation factor outside (0, 2), naming the function."""
    if is_static_number(omega) and not 0 < float(omega) < 2:
        raise ValueError(
            f"`{name}(omega={omega})` must lie in (0, 2): outside it the iteration cannot "
            "converge (for SOR ρ ≥ |ω − 1| by Kahan's theorem; for Jacobi/SIRT the "
            "eigenvalues of the iteration matrix average 1 − ω)."
        )


def check_steps(name: str, max_steps, rtol, atol, sweep=None) -> None:
    """Refuse a bad step count, negative tolerances or an unknown sweep order."""
    if not isinstance(max_steps, (int, np.integer)) or isinstance(max_steps, bool) or max_steps < 1:
        raise ValueError(f"`{name}(max_steps={max_steps!r})` must be a positive Python int.")
    for tol_name, tol in (("rtol", rtol), ("atol", atol)):
        if is_static_number(tol) and not float(tol) >= 0:
            raise ValueError(f"`{name}({tol_name}={tol})` must be non-negative.")
    if sweep is not None and sweep not in ("forward", "backward", "symmetric"):
        raise ValueError(f"`{name}(sweep={sweep!r})` must be 'forward', 'backward' or 'symmetric'.")


def is_traced(x) -> bool:
    """Whether x is a tracer, whose checks must wait for run time."""
    return isinstance(x, jax.core.Tracer)


def common_dtype(*xs):
    """The floating dtype that all given inputs (None skipped) promote to."""
    return jnp.result_type(*[jnp.asarray(x).dtype for x in xs if x is not None], float)


def as_shaped(name: str, arg: str, v, shape, dtype, what: str) -> Array:
    """`v` as an array of `dtype`, refused unless it has `shape` (to match `what`)."""
    v = jnp.asarray(v)
    if v.shape != shape:
        raise ValueError(
            f"`{name}({arg})` must have shape {shape} to match {what}; got {v.shape}. "
            "For several right-hand sides use `jax.vmap`."
        )
    return v.astype(dtype)


def all_finite(*xs) -> Array:
    """Whether every entry of every given input (None skipped) is finite, as a traced bool."""
    ok = jnp.asarray(True)
    for x in xs:
        if x is not None:
            ok = ok & jnp.all(jnp.isfinite(jnp.asarray(x)))
    return ok
