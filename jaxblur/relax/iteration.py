"""The iteration engine shared by all methods: run sweeps, stop, judge the outcome.

Stopping. With ``rtol = atol = 0`` (the default) a solve runs exactly ``max_steps`` sweeps, as a
``lax.scan``. Otherwise it stops after the first sweep whose residual 2-norm is at most
``atol + rtol * ||b||`` (for SIRT: the normal-equation residual ``||Rᵀ(y − Rx)||`` against
``atol + rtol * ||Rᵀy||``, since a least-squares residual ``y − Rx`` need not vanish).
`finish` turns the last residuals into the status of ``results.RESULTS``.
"""

import jax
import jax.numpy as jnp
import jax.tree_util as jtu

from .results import RESULTS, RelaxSolution, Sweep, all_finite, is_static_number

__all__ = ["iterate", "iterate_columns", "finish", "run", "run_residual", "row_sweep"]


# A residual that grew by this factor over its start (plus ||b||, so that x0 = exact solution
# with round-off growth is not flagged) is called diverged. SOR with ω near 2 on non-normal
# iteration matrices grows transiently by 10–100×; 1e6 leaves room for that.
_DIVERGENCE_FACTOR = 1e6


def _has_tolerance(rtol, atol) -> bool:
    # Only literal zeros select the fixed-sweep-count path; traced tolerances use the loop.
    return not (is_static_number(rtol) and is_static_number(atol) and rtol == 0 and atol == 0)


def iterate(step, norms, carry0, *, max_steps, rtol, atol, scale, key, record):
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


def iterate_columns(step, norms, carry0, *, max_steps, rtol, atol, scale, key, record):
    """:func:`iterate` for F independent solves stored along the last axis of every carry
    leaf, with ``norms`` returning (F,) arrays: the same result as ``jax.vmap`` of
    :func:`iterate` over that axis. Histories come back as (F, max_steps), steps as (F,).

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


def finish(
    x, n_final, n0, hist, num_steps, *, key, omega, inputs_finite, scale, rtol, atol, throw
) -> RelaxSolution:
    """The solution from the last iterate x, its residual norms `n_final` and the starting
    ones `n0` (dicts, judged by `key`): the status, the stats, and with `throw` an error."""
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


def run(
    step,
    norms,
    carry0,
    *,
    key,
    scale,
    omega,
    inputs_finite,
    max_steps,
    rtol,
    atol,
    record,
    throw,
    value=None,
    columns=False,
) -> RelaxSolution:
    """Iterate ``step`` from ``carry0`` (:func:`iterate`) and judge the outcome (:func:`finish`).

    ``value`` picks the iterate x out of a carry (by default the carry is x). With
    ``columns=True`` the carry holds independent solves along its last axis
    (:func:`iterate_columns`); ``omega`` and ``scale`` then hold one entry per column, and the
    status and stats are judged per column, which becomes the leading axis of the solution.
    """
    loop = iterate_columns if columns else iterate
    carry, num_steps, hist = loop(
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

    def judge(x, n_final, n_start, hist, num_steps, omega, scale):
        return finish(
            x,
            n_final,
            n_start,
            hist,
            num_steps,
            key=key,
            omega=omega,
            inputs_finite=inputs_finite,
            scale=scale,
            rtol=rtol,
            atol=atol,
            throw=throw,
        )

    if columns:
        # The bookkeeping (status, stats) is per column: vmap it, column axis last → first.
        judge = jax.vmap(judge, in_axes=(-1, 0, 0, 0, 0, 0, 0))
    x = carry if value is None else value(carry)
    return judge(x, norms(carry), norms(carry0), hist, num_steps, omega, scale)


def run_residual(A, b, x0, omega, step, *, max_steps, rtol, atol, record, throw) -> RelaxSolution:
    """:func:`run` for a ``step`` on the iterate x of ``A x = b``, measured (stopping rule and
    status) by the residual ``||b − A x||`` against ``||b||``."""

    def norms(x):
        return {"residual_norm": jnp.linalg.norm(b - A @ x)}

    return run(
        step,
        norms,
        x0,
        key="residual_norm",
        scale=jnp.linalg.norm(b),
        omega=omega,
        inputs_finite=all_finite(A, b, x0, omega),
        max_steps=max_steps,
        rtol=rtol,
        atol=atol,
        record=record,
        throw=throw,
    )


def row_sweep(update, rows: int, sweep: Sweep):
    """One step of a row-action method: ``x ← update(i, x)`` for the rows i = 0 … rows − 1 in
    order (``"forward"``), in reverse (``"backward"``), or forward then backward
    (``"symmetric"``, counted as one step), as a ``lax.fori_loop``."""

    def visit(x, backward: bool):
        def one(k, x):
            return update(rows - 1 - k if backward else k, x)

        return jax.lax.fori_loop(0, rows, one, x)

    if sweep == "forward":
        return lambda x: visit(x, False)
    if sweep == "backward":
        return lambda x: visit(x, True)
    return lambda x: visit(visit(x, False), True)
