"""Relaxation kernels: Jacobi, Gauss–Seidel, SOR, SSOR, SIRT and Kaczmarz (paper §2, eqs. 1–11).

Two faces of the same kernels:

- functions ``jacobi``, ``gauss_seidel``, ``sor``, ``ssor``, ``sirt``, ``kaczmarz`` that take a
  matrix (or, for ``sirt``, a linear function) and a right-hand side and return a
  :class:`RelaxSolution` (``.value``, ``.result``, ``.stats``);
- ``sirt_factors``: SIRT for many relaxation factors at once with the factor axis last, for
  matrix-free operators that act on a trailing axis of columns faster than ``jax.vmap``
  batches them (the sparse blur of ``jaxblur.deblur``);
- lineax solvers ``Jacobi``, ``GaussSeidel``, ``SOR``, ``SSOR``, ``SIRT``, ``Kaczmarz``
  (subclasses of :class:`lineax.AbstractLinearSolver`), so a relaxation can stand in wherever
  lineax solvers are accepted, e.g. ``optimistix.LevenbergMarquardt(...,
  linear_solver=lineax.Normal(SOR(omega=1.2, max_steps=500, rtol=1e-12, atol=1e-12)))``.

Every kernel jits, vmaps (over ``omega``, over right-hand sides, over matrices: sweeping 64
relaxation factors is one ``jax.vmap`` call) and differentiates (forward and reverse mode,
through the iteration as computed).

Stopping. With ``rtol = atol = 0`` (the default) a solve runs exactly ``max_steps`` sweeps, as a
``lax.scan``. Otherwise it stops after the first sweep whose residual 2-norm is at most
``atol + rtol * ||b||`` (for SIRT: the normal-equation residual ``||Rᵀ(y − Rx)||`` against
``atol + rtol * ||Rᵀy||``, since a least-squares residual ``y − Rx`` need not vanish).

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

import dataclasses
from collections.abc import Callable
from typing import Any, Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.tree_util as jtu
import lineax as lx
import numpy as np
from jaxtyping import Array, ArrayLike, Float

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

Sweep = Literal["forward", "backward", "symmetric"]

# A residual that grew by this factor over its start (plus ||b||, so that x0 = exact solution
# with round-off growth is not flagged) is called diverged. SOR with ω near 2 on non-normal
# iteration matrices grows transiently by 10–100×; 1e6 leaves room for that.
_DIVERGENCE_FACTOR = 1e6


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


def _is_static_number(x) -> bool:
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, bool)


def _check_omega(name: str, omega) -> None:
    if _is_static_number(omega) and not 0 < float(omega) < 2:
        raise ValueError(
            f"`{name}(omega={omega})` must lie in (0, 2): outside it the iteration cannot "
            "converge (for SOR ρ ≥ |ω − 1| by Kahan's theorem; for Jacobi/SIRT the "
            "eigenvalues of the iteration matrix average 1 − ω)."
        )


def _check_steps(name: str, max_steps, rtol, atol, sweep=None) -> None:
    if not isinstance(max_steps, (int, np.integer)) or isinstance(max_steps, bool) or max_steps < 1:
        raise ValueError(f"`{name}(max_steps={max_steps!r})` must be a positive Python int.")
    for tol_name, tol in (("rtol", rtol), ("atol", atol)):
        if _is_static_number(tol) and not float(tol) >= 0:
            raise ValueError(f"`{name}({tol_name}={tol})` must be non-negative.")
    if sweep is not None and sweep not in ("forward", "backward", "symmetric"):
        raise ValueError(f"`{name}(sweep={sweep!r})` must be 'forward', 'backward' or 'symmetric'.")


def _has_tolerance(rtol, atol) -> bool:
    # Only literal zeros select the fixed-sweep-count path; traced tolerances use the loop.
    return not (_is_static_number(rtol) and _is_static_number(atol) and rtol == 0 and atol == 0)


def _is_traced(x) -> bool:
    return isinstance(x, jax.core.Tracer)


def _dtype(*xs):
    return jnp.result_type(*[jnp.asarray(x).dtype for x in xs if x is not None], float)


def _vector(name: str, arg: str, v, shape, dtype, what: str) -> Array:
    v = jnp.asarray(v)
    if v.shape != shape:
        raise ValueError(
            f"`{name}({arg})` must have shape {shape} to match {what}; got {v.shape}. "
            "For several right-hand sides use `jax.vmap`."
        )
    return v.astype(dtype)


def _square_system(name, A, b, x0, omega):
    A = jnp.asarray(A)
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise ValueError(f"`{name}(A)` must be a square matrix (n, n); got shape {A.shape}.")
    n = A.shape[0]
    dtype = _dtype(A, b, x0, omega)
    A = A.astype(dtype)
    b = _vector(name, "b", b, (n,), dtype, f"`A` of shape {A.shape}")
    x0 = jnp.zeros(n, dtype) if x0 is None else _vector(name, "x0", x0, (n,), dtype, "`b`")
    d = jnp.diagonal(A)
    msg = f"`{name}(A)` has a zero on its diagonal; relaxation divides by a_ii (paper eq. 3)."
    if _is_traced(d):
        d = eqx.error_if(d, jnp.any(d == 0), msg)
    else:
        rows = np.flatnonzero(np.asarray(d) == 0)
        if rows.size:
            raise ValueError(msg[:-1] + f", in row {int(rows[0])}.")
    return A, b, x0, d, dtype


def _finite(*xs) -> Array:
    ok = jnp.asarray(True)
    for x in xs:
        if x is not None:
            ok = ok & jnp.all(jnp.isfinite(jnp.asarray(x)))
    return ok


# ---------------------------------------------------------------------------------------------
# the iteration engine shared by all methods


def _iterate(step, norms, carry0, *, max_steps, rtol, atol, scale, key, record):
    """Apply ``step`` to ``carry0`` ``max_steps`` times, or until ``norms(carry)[key]`` is at
    most ``atol + rtol * scale``. Returns (carry, num_steps, history or None).

    The fixed-count path is a ``lax.scan`` (cheap to compile, reverse-differentiable); the
    tolerance path is an equinox checkpointed while loop, so it is reverse-differentiable too.
    """
    if not _has_tolerance(rtol, atol):

        def body(carry, _):
            carry = step(carry)
            return carry, (norms(carry) if record else None)

        carry, hist = jax.lax.scan(body, carry0, None, length=max_steps)
        return carry, jnp.asarray(max_steps), hist

    tol = atol + rtol * scale
    n0 = norms(carry0)
    hist0 = {k: jnp.full((max_steps,), jnp.nan, v.dtype) for k, v in n0.items()} if record else None

    def cond(state):
        _, k, n, _ = state
        # NaN > tol is False: a non-finite residual also ends the loop.
        return (k < max_steps) & (n[key] > tol)

    def body(state):
        carry, k, _, hist = state
        carry = step(carry)
        n = norms(carry)
        if record:
            hist = {name: h.at[k].set(n[name]) for name, h in hist.items()}
        return carry, k + 1, n, hist

    import equinox.internal as eqxi  # the public eqx API has no reverse-differentiable while

    carry, k, _, hist = eqxi.while_loop(
        cond, body, (carry0, jnp.asarray(0), n0, hist0), max_steps=max_steps, kind="checkpointed"
    )
    return carry, k, hist


def _iterate_columns(step, norms, carry0, *, max_steps, rtol, atol, scale, key, record):
    """:func:`_iterate` for F independent solves stored along the last axis of every carry
    leaf, with ``norms`` returning (F,) arrays: the same result as ``jax.vmap`` of
    :func:`_iterate` over that axis. Histories come back as (F, max_steps), steps as (F,).

    With a tolerance, as under ``vmap``, the loop runs until every column has met it or
    ``max_steps``; a column that has met it is frozen (its carry, step count and history
    stop changing), so each column sees exactly the iterates of its own solve.
    """
    n0 = norms(carry0)
    f = n0[key].shape[0]
    if not _has_tolerance(rtol, atol):

        def body(carry, _):
            carry = step(carry)
            return carry, (norms(carry) if record else None)

        carry, hist = jax.lax.scan(body, carry0, None, length=max_steps)
        hist = None if hist is None else {k: v.T for k, v in hist.items()}
        return carry, jnp.full((f,), max_steps), hist

    tol = atol + rtol * scale
    hist0 = None
    if record:
        hist0 = {k: jnp.full((f, max_steps), jnp.nan, v.dtype) for k, v in n0.items()}
    cols = jnp.arange(f)

    def active(k, n):
        # NaN > tol is False: a non-finite residual also ends that column.
        return (k < max_steps) & (n[key] > tol)

    def cond(state):
        _, k, n, _ = state
        return jnp.any(active(k, n))

    def body(state):
        carry, k, n, hist = state
        on = active(k, n)
        new = step(carry)
        carry = jtu.tree_map(lambda a, b: jnp.where(on, a, b), new, carry)
        n_new = norms(new)
        if record:
            at = jnp.minimum(k, max_steps - 1)
            hist = {
                name: h.at[cols, at].set(jnp.where(on, n_new[name], h[cols, at]))
                for name, h in hist.items()
            }
        n = {name: jnp.where(on, n_new[name], v) for name, v in n.items()}
        return carry, k + on, n, hist

    import equinox.internal as eqxi  # the public eqx API has no reverse-differentiable while

    carry, k, _, hist = eqxi.while_loop(
        cond,
        body,
        (carry0, jnp.zeros((f,), jnp.asarray(0).dtype), n0, hist0),
        max_steps=max_steps,
        kind="checkpointed",
    )
    return carry, k, hist


def _finish(
    x, n_final, n0, hist, num_steps, *, key, omega, inputs_finite, scale, rtol, atol, throw
) -> RelaxSolution:
    r_final, r0 = n_final[key], n0[key]
    omega = jnp.asarray(omega)
    omega_ok = (omega > 0) & (omega < 2)
    diverged = ~omega_ok | ~jnp.isfinite(r_final) | (r_final > _DIVERGENCE_FACTOR * (r0 + scale))
    result = RESULTS.successful
    if _has_tolerance(rtol, atol):
        unmet = r_final > atol + rtol * scale
        result = RESULTS.where(unmet, RESULTS.max_steps_reached, result)
    result = RESULTS.where(diverged, RESULTS.diverged, result)
    result = RESULTS.where(~inputs_finite, RESULTS.nonfinite, result)
    stats = {"num_steps": num_steps}
    stats.update(n_final)
    if hist is not None:
        stats.update({name + "s": h for name, h in hist.items()})
    if throw:
        x = result.error_if(x, result != RESULTS.successful)
    return RelaxSolution(value=x, result=result, stats=stats)


def _run_square(A, b, x0, omega, sweep_fn, *, max_steps, rtol, atol, record, throw):
    def norms(x):
        return {"residual_norm": jnp.linalg.norm(b - A @ x)}

    scale = jnp.linalg.norm(b)
    x, num_steps, hist = _iterate(
        sweep_fn,
        norms,
        x0,
        max_steps=max_steps,
        rtol=rtol,
        atol=atol,
        scale=scale,
        key="residual_norm",
        record=record,
    )
    return _finish(
        x,
        norms(x),
        norms(x0),
        hist,
        num_steps,
        key="residual_norm",
        omega=omega,
        inputs_finite=_finite(A, b, x0, omega),
        scale=scale,
        rtol=rtol,
        atol=atol,
        throw=throw,
    )


# ---------------------------------------------------------------------------------------------
# Jacobi, Gauss–Seidel, SOR, SSOR on a square matrix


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
    n = A.shape[0]

    def rows(x, backward: bool):
        def one(k, x):
            i = n - 1 - k if backward else k
            return x.at[i].add(omega * (b[i] - A[i] @ x) / d[i])

        return jax.lax.fori_loop(0, n, one, x)

    if sweep == "forward":
        return lambda x: rows(x, False)
    if sweep == "backward":
        return lambda x: rows(x, True)
    return lambda x: rows(rows(x, False), True)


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
    _check_omega(name, omega)
    _check_steps(name, max_steps, rtol, atol, sweep)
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
    return _run_square(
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


# ---------------------------------------------------------------------------------------------
# SIRT (eq. 11) and Kaczmarz (the row-action form of eq. 10) on a rectangular system R x = y


def column_sq_norms(
    R: Float[ArrayLike, "m n"] | Callable[[Array], Array],
    x_like: jax.ShapeDtypeStruct | Array | None = None,
    *,
    batch_size: int = 64,
) -> Float[Array, "*shape"]:
    """The SIRT weights of eq. (11): Σ_s r_si², the squared norm of each column of R.

    For a matrix this is ``sum(R**2, axis=0)``. For a linear function it is computed exactly by
    probing: ``||R e_i||²`` for every basis vector e_i, ``batch_size`` at a time (``lax.map``), so
    it costs n applications of R and O(batch_size · m) memory. There is no exact shortcut for a
    general linear function (RᵀR's diagonal is not a transpose of R), and a stochastic estimate
    (Hutchinson) would make the step sizes random; operators with known structure (e.g. the
    blur operator of ``jaxblur.deblur``) compute it from their weights and pass it to ``sirt``.
    """
    if not callable(R):
        R = jnp.asarray(R)
        return jnp.sum(R * R, axis=0)
    if x_like is None:
        raise ValueError("`column_sq_norms(x_like=...)` is needed for a function `R`.")
    x_like = jax.ShapeDtypeStruct(jnp.shape(x_like), x_like.dtype)
    return _probe_column_sq_norms(R, x_like, batch_size)


@eqx.filter_jit
def _probe_column_sq_norms(R, x_like, batch_size):
    shape, dtype = x_like.shape, x_like.dtype
    size = int(np.prod(shape))

    def one(i):
        e = jnp.zeros(size, dtype).at[i].set(1).reshape(shape)
        out = R(e)
        return jnp.sum(out * out)

    return jax.lax.map(one, jnp.arange(size), batch_size=batch_size).reshape(shape)


def sirt(
    R: Float[ArrayLike, "m n"] | Callable[[Float[Array, "*shape"]], Float[Array, "*out"]],
    y: Float[ArrayLike, "*out"],
    *,
    omega: float | Float[ArrayLike, ""],
    x0: Float[ArrayLike, "*shape"] | None = None,
    col_sq_norms: Float[ArrayLike, "*shape"] | None = None,
    RT: Callable[[Float[Array, "*out"]], Float[Array, "*shape"]] | None = None,
    max_steps: int,
    rtol: float = 0.0,
    atol: float = 0.0,
    record_residuals: bool = False,
    throw: bool = False,
) -> RelaxSolution:
    """SIRT, the paper's eq. (11): x_i ← x_i + ω / Σ_s r_si² · Σ_s r_si (y_s − R_s x).

    All x_i are updated at once from the same residual y − R x (the simultaneous form of
    eq. 10), i.e. Jacobi on the normal equations RᵀR x = Rᵀy (eqs. 5–6) whose diagonal is
    Σ_s r_si². It converges to a least-squares solution for 0 < ω < 2/λ_max(D⁻¹RᵀR) ≤ 2.

    ``R`` is an (m, n) matrix or a linear function of an array of any shape; for a function,
    Rᵀ comes from ``jax.linear_transpose`` and the weights Σ_s r_si² from ``col_sq_norms`` if
    given, else from :func:`column_sq_norms` (exact, n applications of R). ``RT`` may supply
    the transpose of a function ``R`` (e.g. a gather, where ``jax.linear_transpose`` would give
    a slow scatter-add); it must be the exact transpose. The shape of x is
    that of ``col_sq_norms`` or ``x0`` (one of them is needed for a function). Columns with
    Σ_s r_si² = 0 (unknowns that no measurement sees) are left at their initial value.

    The tolerance test is on the normal-equation residual ||Rᵀ(y − Rx)|| against
    ``atol + rtol·||Rᵀy||``; ``stats`` holds both it and the data residual ||y − Rx||.
    """
    name = "sirt"
    _check_omega(name, omega)
    _check_steps(name, max_steps, rtol, atol)
    y = jnp.asarray(y)
    if callable(R):
        like = col_sq_norms if col_sq_norms is not None else x0
        if like is None:
            raise ValueError(
                f"`{name}(R=<function>)` needs `x0` or `col_sq_norms` to know the shape of x."
            )
        dtype = _dtype(y, x0, col_sq_norms, omega)
        x_struct = jax.ShapeDtypeStruct(jnp.shape(like), dtype)
        out_shape = jax.eval_shape(R, x_struct).shape
        y = _vector(name, "y", y, out_shape, dtype, "the output of `R`")
    else:
        R = jnp.asarray(R)
        if R.ndim != 2:
            raise ValueError(f"`{name}(R)` must be an (m, n) matrix or a function; got {R.shape}.")
        dtype = _dtype(R, y, x0, col_sq_norms, omega)
        R = R.astype(dtype)
        x_struct = jax.ShapeDtypeStruct((R.shape[1],), dtype)
        y = _vector(name, "y", y, (R.shape[0],), dtype, f"`R` of shape {R.shape}")
    shape = x_struct.shape
    if x0 is None:
        x0 = jnp.zeros(shape, dtype)
    else:
        x0 = _vector(name, "x0", x0, shape, dtype, "the unknowns of `R`")
    if col_sq_norms is not None:
        col_sq_norms = _vector(name, "col_sq_norms", col_sq_norms, shape, dtype, "`x0`")
    if RT is not None and not callable(R):
        raise ValueError(f"`{name}(RT=...)` is only for a function `R`.")
    return _sirt_core(
        R,
        RT,
        y,
        x0,
        col_sq_norms,
        jnp.asarray(omega, dtype),
        max_steps=max_steps,
        rtol=rtol,
        atol=atol,
        record=record_residuals,
        throw=throw,
    )


@eqx.filter_jit
def _sirt_core(R, RT, y, x0, d, omega, *, max_steps, rtol, atol, record, throw):
    x_struct = jax.ShapeDtypeStruct(x0.shape, x0.dtype)
    if callable(R):
        forward = R
        if RT is None:
            transpose = jax.linear_transpose(R, x_struct)

            def rmv(r):
                return transpose(r)[0]

        else:
            rmv = RT

        finite = _finite(y, x0, d, omega)
    else:

        def forward(x):
            return R @ x

        def rmv(r):
            return R.T @ r

        finite = _finite(R, y, x0, d, omega)
    if d is None:
        d = column_sq_norms(R, x_struct)
    # Unseen unknowns (zero columns) get no update rather than a division by zero.
    safe = d > 0
    dinv = jnp.where(safe, 1 / jnp.where(safe, d, 1), 0)

    def init(x):
        r = y - forward(x)
        return x, r, rmv(r)

    def step(carry):
        x, _, g = carry
        return init(x + omega * dinv * g)

    def norms(carry):
        _, r, g = carry
        return {"normal_residual_norm": jnp.linalg.norm(g), "residual_norm": jnp.linalg.norm(r)}

    carry0 = init(x0)
    scale = jnp.linalg.norm(rmv(y))
    key = "normal_residual_norm"
    carry, num_steps, hist = _iterate(
        step,
        norms,
        carry0,
        max_steps=max_steps,
        rtol=rtol,
        atol=atol,
        scale=scale,
        key=key,
        record=record,
    )
    return _finish(
        carry[0],
        norms(carry),
        norms(carry0),
        hist,
        num_steps,
        key=key,
        omega=omega,
        inputs_finite=finite,
        scale=scale,
        rtol=rtol,
        atol=atol,
        throw=throw,
    )


def sirt_factors(
    R: Callable[[Float[Array, "*shape F"]], Float[Array, "*out F"]],
    y: Float[ArrayLike, "*out"],
    *,
    omegas: Float[ArrayLike, " F"],
    x_like: jax.ShapeDtypeStruct | Array,
    x0: Float[ArrayLike, "*shape"] | None = None,
    col_sq_norms: Float[ArrayLike, "*shape"] | None = None,
    RT: Callable[[Float[Array, "*out F"]], Float[Array, "*shape F"]] | None = None,
    max_steps: int,
    rtol: float = 0.0,
    atol: float = 0.0,
    record_residuals: bool = False,
    throw: bool = False,
) -> RelaxSolution:
    """SIRT (eq. 11) for F relaxation factors at once, with the factor axis last.

    The same solves, and the same outputs, as ``jax.vmap(lambda w: sirt(R, y, omega=w, ...))
    (omegas)``: ``value`` of shape (F, *shape), ``result`` and the stats with a leading axis
    of F (``residual_norms`` (F, max_steps)). The difference is the layout: the F iterates are
    one (*shape, F) array and ``R`` (and ``RT``) are applied to all of them at once, so ``R``
    must map x of shape (*shape, F) to (*out, F) column by column (a linear operator applied
    to each trailing column, as a matrix acts on the columns of a matrix). Why: ``jax.vmap``
    puts the batch axis first, so a sparse operator stored as index lists (e.g. the blur of
    ``jaxblur.deblur``) becomes F separate scalar gathers per entry; with the factors last,
    each entry is one gather of a contiguous row of F values, which the CPU vectorises (the
    64×64 deblur of ``experiments/relaxation_sweep.py``: ≈ 10× faster than ``jax.vmap``).

    ``x_like`` gives the shape of one factor's x (``*shape``); ``x0`` (the same start for every
    factor), ``col_sq_norms``, tolerances and status are as in :func:`sirt`; without
    ``col_sq_norms`` they are probed (n applications of ``R`` to one column), without ``RT``
    it is ``jax.linear_transpose`` of ``R``. Tolerances are per factor: as under ``vmap``, a
    factor that has met its tolerance stops changing while the others go on.
    """
    name = "sirt_factors"
    omegas = jnp.asarray(omegas)
    if omegas.ndim != 1:
        raise ValueError(f"`{name}(omegas)` must be a 1-D array of factors; got {omegas.shape}.")
    if not _is_traced(omegas):
        for w in np.asarray(omegas).tolist():
            _check_omega(name, w)
    _check_steps(name, max_steps, rtol, atol)
    if not callable(R) or (RT is not None and not callable(RT)):
        raise ValueError(f"`{name}(R, RT)` must be functions of (*shape, F) arrays.")
    shape = tuple(jnp.shape(x_like))
    dtype = _dtype(y, x0, col_sq_norms, omegas, jnp.zeros((), x_like.dtype))
    f = omegas.shape[0]
    cols_struct = jax.ShapeDtypeStruct(shape + (f,), dtype)
    out_shape = jax.eval_shape(R, cols_struct).shape[:-1]
    y = _vector(name, "y", y, out_shape, dtype, "the output of `R`")
    if x0 is None:
        x0 = jnp.zeros(shape, dtype)
    x0 = _vector(name, "x0", x0, shape, dtype, "`x_like`")
    if col_sq_norms is None:
        col_sq_norms = column_sq_norms(lambda e: R(e[..., None])[..., 0], x0)
    col_sq_norms = _vector(name, "col_sq_norms", col_sq_norms, shape, dtype, "`x_like`")
    return _sirt_factors_core(
        R,
        RT,
        y,
        x0,
        col_sq_norms,
        omegas.astype(dtype),
        max_steps=max_steps,
        rtol=rtol,
        atol=atol,
        record=record_residuals,
        throw=throw,
    )


@eqx.filter_jit
def _sirt_factors_core(R, RT, y, x0, d, omegas, *, max_steps, rtol, atol, record, throw):
    f = omegas.shape[0]
    x0 = jnp.broadcast_to(x0[..., None], x0.shape + (f,))
    if RT is None:
        transpose = jax.linear_transpose(R, jax.ShapeDtypeStruct(x0.shape, x0.dtype))

        def RT(r):
            return transpose(r)[0]

    safe = d > 0
    dinv = jnp.where(safe, 1 / jnp.where(safe, d, 1), 0)[..., None]
    yc = y[..., None]

    def column_norms(a):  # jnp.linalg.norm of each factor's array
        return jnp.sqrt(jnp.sum(a * a, axis=tuple(range(a.ndim - 1))))

    def init(x):
        r = yc - R(x)
        return x, r, RT(r)

    def step(carry):
        x, _, g = carry
        return init(x + omegas * dinv * g)

    def norms(carry):
        _, r, g = carry
        return {"normal_residual_norm": column_norms(g), "residual_norm": column_norms(r)}

    carry0 = init(x0)
    scale = column_norms(RT(jnp.broadcast_to(yc, y.shape + (f,))))
    key = "normal_residual_norm"
    carry, num_steps, hist = _iterate_columns(
        step,
        norms,
        carry0,
        max_steps=max_steps,
        rtol=rtol,
        atol=atol,
        scale=scale,
        key=key,
        record=record,
    )
    finite = _finite(y, x0, d, omegas)

    def finish(x, n_final, n_start, hist, num_steps, omega, scale):
        return _finish(
            x,
            n_final,
            n_start,
            hist,
            num_steps,
            key=key,
            omega=omega,
            inputs_finite=finite,
            scale=scale,
            rtol=rtol,
            atol=atol,
            throw=throw,
        )

    # The bookkeeping (status, stats) is per factor: vmap it, factor axis last → first.
    return jax.vmap(finish, in_axes=(-1, 0, 0, 0, 0, 0, 0))(
        carry[0], norms(carry), norms(carry0), hist, num_steps, omegas, scale
    )


def kaczmarz(
    R: Float[ArrayLike, "m n"],
    y: Float[ArrayLike, " m"],
    *,
    omega: float | Float[ArrayLike, ""] = 1.0,
    x0: Float[ArrayLike, " n"] | None = None,
    max_steps: int,
    rtol: float = 0.0,
    atol: float = 0.0,
    sweep: Sweep = "forward",
    record_residuals: bool = False,
    throw: bool = False,
) -> RelaxSolution:
    """Kaczmarz (ART): for each row s in turn, x ← x + ω (y_s − R_s x)/||R_s||² R_sᵀ.

    The row-action counterpart of eq. (10): each row's update uses the newest x, as SOR
    does, and one sweep is Gauss–Seidel on R Rᵀ z = y with x = Rᵀ z. For a consistent system
    it converges for 0 < ω < 2 (to the minimum-norm solution from x0 = 0); for an
    inconsistent one it ends in a limit cycle around the least-squares solution, for which
    use :func:`sirt`. Zero rows are skipped. The tolerance tests ||y − Rx|| against
    ``atol + rtol·||y||``.
    """
    name = "kaczmarz"
    _check_omega(name, omega)
    _check_steps(name, max_steps, rtol, atol, sweep)
    R = jnp.asarray(R)
    if R.ndim != 2:
        raise ValueError(f"`{name}(R)` must be an (m, n) matrix; got shape {R.shape}.")
    m, n = R.shape
    dtype = _dtype(R, y, x0, omega)
    R = R.astype(dtype)
    y = _vector(name, "y", y, (m,), dtype, f"`R` of shape {R.shape}")
    x0 = jnp.zeros(n, dtype) if x0 is None else _vector(name, "x0", x0, (n,), dtype, "`R`")
    return _kaczmarz_core(
        R,
        y,
        x0,
        jnp.asarray(omega, dtype),
        sweep=sweep,
        max_steps=max_steps,
        rtol=rtol,
        atol=atol,
        record=record_residuals,
        throw=throw,
    )


@eqx.filter_jit
def _kaczmarz_core(R, y, x0, omega, *, sweep, max_steps, rtol, atol, record, throw):
    m = R.shape[0]
    row_sq = jnp.sum(R * R, axis=1)
    safe = row_sq > 0
    inv_row_sq = jnp.where(safe, 1 / jnp.where(safe, row_sq, 1), 0)

    def rows(x, backward: bool):
        def one(k, x):
            s = m - 1 - k if backward else k
            r_s = R[s]
            return x + (omega * (y[s] - r_s @ x) * inv_row_sq[s]) * r_s

        return jax.lax.fori_loop(0, m, one, x)

    if sweep == "forward":
        step = lambda x: rows(x, False)  # noqa: E731
    elif sweep == "backward":
        step = lambda x: rows(x, True)  # noqa: E731
    else:
        step = lambda x: rows(rows(x, False), True)  # noqa: E731

    def norms(x):
        return {"residual_norm": jnp.linalg.norm(y - R @ x)}

    scale = jnp.linalg.norm(y)
    x, num_steps, hist = _iterate(
        step,
        norms,
        x0,
        max_steps=max_steps,
        rtol=rtol,
        atol=atol,
        scale=scale,
        key="residual_norm",
        record=record,
    )
    return _finish(
        x,
        norms(x),
        norms(x0),
        hist,
        num_steps,
        key="residual_norm",
        omega=omega,
        inputs_finite=_finite(R, y, x0, omega),
        scale=scale,
        rtol=rtol,
        atol=atol,
        throw=throw,
    )


# ---------------------------------------------------------------------------------------------
# lineax solvers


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
            _check_omega(name, self.omega)
        _check_steps(name, self.max_steps, self.rtol, self.atol, getattr(self, "sweep", None))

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
