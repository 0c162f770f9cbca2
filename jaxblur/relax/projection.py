"""SIRT (eq. 11) and Kaczmarz (the row-action form of eq. 10) on a rectangular system R x = y.

SIRT updates every unknown at once from one residual (`sirt`, and `sirt_factors` for many
relaxation factors with the factor axis last); Kaczmarz projects onto one row at a time
(`kaczmarz`). `column_sq_norms` gives SIRT's weights Σ_s r_si².
"""

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from .iteration import row_sweep, run, run_residual
from .results import (
    RelaxSolution,
    Sweep,
    all_finite,
    as_shaped,
    check_omega,
    check_steps,
    common_dtype,
    is_traced,
)

__all__ = ["sirt", "sirt_factors", "kaczmarz", "column_sq_norms"]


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
    check_omega(name, omega)
    check_steps(name, max_steps, rtol, atol)
    y = jnp.asarray(y)
    if callable(R):
        like = col_sq_norms if col_sq_norms is not None else x0
        if like is None:
            raise ValueError(
                f"`{name}(R=<function>)` needs `x0` or `col_sq_norms` to know the shape of x."
            )
        dtype = common_dtype(y, x0, col_sq_norms, omega)
        x_struct = jax.ShapeDtypeStruct(jnp.shape(like), dtype)
        out_shape = jax.eval_shape(R, x_struct).shape
        y = as_shaped(name, "y", y, out_shape, dtype, "the output of `R`")
    else:
        R = jnp.asarray(R)
        if R.ndim != 2:
            raise ValueError(f"`{name}(R)` must be an (m, n) matrix or a function; got {R.shape}.")
        dtype = common_dtype(R, y, x0, col_sq_norms, omega)
        R = R.astype(dtype)
        x_struct = jax.ShapeDtypeStruct((R.shape[1],), dtype)
        y = as_shaped(name, "y", y, (R.shape[0],), dtype, f"`R` of shape {R.shape}")
    shape = x_struct.shape
    if x0 is None:
        x0 = jnp.zeros(shape, dtype)
    else:
        x0 = as_shaped(name, "x0", x0, shape, dtype, "the unknowns of `R`")
    if col_sq_norms is not None:
        col_sq_norms = as_shaped(name, "col_sq_norms", col_sq_norms, shape, dtype, "`x0`")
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

        finite = all_finite(y, x0, d, omega)
    else:

        def forward(x):
            return R @ x

        def rmv(r):
            return R.T @ r

        finite = all_finite(R, y, x0, d, omega)
    if d is None:
        d = column_sq_norms(R, x_struct)
    init, step, norms = _sirt_steps(forward, rmv, y, d, omega, jnp.linalg.norm)
    return run(
        step,
        norms,
        init(x0),
        value=lambda carry: carry[0],
        key="normal_residual_norm",
        scale=jnp.linalg.norm(rmv(y)),
        omega=omega,
        inputs_finite=finite,
        max_steps=max_steps,
        rtol=rtol,
        atol=atol,
        record=record,
        throw=throw,
    )


def _sirt_steps(forward, transpose, y, d, omega, norm):
    """SIRT's sweep (eq. 11) on a carry (x, y − R x, Rᵀ(y − R x)): ``init(x)`` makes the carry,
    ``step`` updates x by ω D⁻¹ Rᵀ(y − R x) with D = diag(d), ``norms`` measures both
    residuals with ``norm``. Unseen unknowns (zero columns, d = 0) get no update rather than
    a division by zero."""
    safe = d > 0
    dinv = jnp.where(safe, 1 / jnp.where(safe, d, 1), 0)

    def init(x):
        r = y - forward(x)
        return x, r, transpose(r)

    def step(carry):
        x, _, g = carry
        return init(x + omega * dinv * g)

    def norms(carry):
        _, r, g = carry
        return {"normal_residual_norm": norm(g), "residual_norm": norm(r)}

    return init, step, norms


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
    if not is_traced(omegas):
        for w in np.asarray(omegas).tolist():
            check_omega(name, w)
    check_steps(name, max_steps, rtol, atol)
    if not callable(R) or (RT is not None and not callable(RT)):
        raise ValueError(f"`{name}(R, RT)` must be functions of (*shape, F) arrays.")
    shape = tuple(jnp.shape(x_like))
    dtype = common_dtype(y, x0, col_sq_norms, omegas, jnp.zeros((), x_like.dtype))
    f = omegas.shape[0]
    cols_struct = jax.ShapeDtypeStruct(shape + (f,), dtype)
    out_shape = jax.eval_shape(R, cols_struct).shape[:-1]
    y = as_shaped(name, "y", y, out_shape, dtype, "the output of `R`")
    if x0 is None:
        x0 = jnp.zeros(shape, dtype)
    x0 = as_shaped(name, "x0", x0, shape, dtype, "`x_like`")
    if col_sq_norms is None:
        col_sq_norms = column_sq_norms(lambda e: R(e[..., None])[..., 0], x0)
    col_sq_norms = as_shaped(name, "col_sq_norms", col_sq_norms, shape, dtype, "`x_like`")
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

    yc = y[..., None]

    def column_norms(a):  # jnp.linalg.norm of each factor's array
        return jnp.sqrt(jnp.sum(a * a, axis=tuple(range(a.ndim - 1))))

    init, step, norms = _sirt_steps(R, RT, yc, d[..., None], omegas, column_norms)
    return run(
        step,
        norms,
        init(x0),
        value=lambda carry: carry[0],
        columns=True,
        key="normal_residual_norm",
        scale=column_norms(RT(jnp.broadcast_to(yc, y.shape + (f,)))),
        omega=omegas,
        inputs_finite=all_finite(y, x0, d, omegas),
        max_steps=max_steps,
        rtol=rtol,
        atol=atol,
        record=record,
        throw=throw,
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
    check_omega(name, omega)
    check_steps(name, max_steps, rtol, atol, sweep)
    R = jnp.asarray(R)
    if R.ndim != 2:
        raise ValueError(f"`{name}(R)` must be an (m, n) matrix; got shape {R.shape}.")
    m, n = R.shape
    dtype = common_dtype(R, y, x0, omega)
    R = R.astype(dtype)
    y = as_shaped(name, "y", y, (m,), dtype, f"`R` of shape {R.shape}")
    x0 = jnp.zeros(n, dtype) if x0 is None else as_shaped(name, "x0", x0, (n,), dtype, "`R`")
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
    row_sq = jnp.sum(R * R, axis=1)
    safe = row_sq > 0
    inv_row_sq = jnp.where(safe, 1 / jnp.where(safe, row_sq, 1), 0)

    def update(s, x):
        r_s = R[s]
        return x + (omega * (y[s] - r_s @ x) * inv_row_sq[s]) * r_s

    step = row_sweep(update, R.shape[0], sweep)
    return run_residual(
        R,
        y,
        x0,
        omega,
        step,
        max_steps=max_steps,
        rtol=rtol,
        atol=atol,
        record=record,
        throw=throw,
    )
