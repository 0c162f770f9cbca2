"""Tests of jaxblur.deblur: the sparse blur operators against dense materialisation and the
renderer's own PMP warp, and SIRT deblurring (eq. 11) over many relaxation factors, vmapped
and factor-last (a 1-D omega), against each other and against SIRT on the dense matrix."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import canonical_rig

from jaxblur import deblur as db
from jaxblur import relax
from jaxblur.render import (
    DotTarget,
    Photometry,
    make_ray_grid,
    moment_times,
    pmp_image,
    sharp_coverage,
)

S = 16  # crop side (pixels): small, compile time dominates


@pytest.fixture(scope="module")
def scene():
    cam = canonical_rig().cameras[0]
    D0 = np.array([0.0, 0.0, 1000.0])
    uc = np.asarray(cam.project(jnp.asarray(D0)))
    crop = make_ray_grid(cam, int(uc[0]) - S // 2, int(uc[1]) - S // 2, S, S)
    t = moment_times(8)
    D = jnp.asarray(D0 + np.outer(t - 0.5, [2.0, 0.8, 0.0]))  # ≈ 5 px of blur
    r = jnp.asarray(np.outer(t - 0.5, [0.02, 0.01, 0.0]))
    grid = db.TextureGrid.centred(S * 0.4 / 2, S)  # texels ≈ the pixel footprint (0.4 mm)
    return cam, crop, r, D, grid, db.smp_operator(crop, r, D, grid)


def test_operator_transpose_and_column_norms(scene):
    *_, op = scene
    Rm = np.asarray(op.as_matrix())
    rng = np.random.default_rng(0)
    x = rng.random(op.in_shape)
    y = rng.random(op.out_shape)
    np.testing.assert_allclose(op(jnp.asarray(x)).ravel(), Rm @ x.ravel(), rtol=1e-12)
    np.testing.assert_allclose(op.transpose(jnp.asarray(y)).ravel(), Rm.T @ y.ravel(), rtol=1e-12)
    np.testing.assert_allclose(op.col_sq.ravel(), (Rm**2).sum(axis=0), rtol=1e-12)
    # trailing axes ride along: R acts on each column (the factor-last layout of the solve)
    X = rng.random(op.in_shape + (3, 2))
    Y = rng.random(op.out_shape + (5,))
    np.testing.assert_allclose(
        op(jnp.asarray(X)).reshape(-1, 6), Rm @ X.reshape(-1, 6), rtol=1e-12, atol=1e-15
    )
    np.testing.assert_allclose(
        op.transpose(jnp.asarray(Y)).reshape(-1, 5), Rm.T @ Y.reshape(-1, 5), rtol=1e-12
    )
    # each pixel averages the texture: its weights sum to 1 where every sample lands inside
    assert np.median(Rm.sum(axis=1)) == pytest.approx(1.0)


def test_pmp_operator_matches_render_pmp_image(scene):
    """The PMP operator applied to the reference-moment sharp image is render.pmp_image."""
    cam, crop, r, D, *_ = scene
    target = DotTarget(2.0)
    op = db.pmp_operator(crop, cam, r, D)
    sharp = sharp_coverage(crop, target, r[4], D[4])  # moment 4 = N // 2, the reference
    expect = pmp_image(crop, cam, target, Photometry(0.0, 1.0), r, D)
    np.testing.assert_allclose(op(sharp), expect, rtol=1e-12, atol=1e-12)


def test_sirt_deblur_vmapped_over_factors(scene):
    *_, op = scene
    rng = np.random.default_rng(2)
    x_true = jnp.asarray(rng.random(op.in_shape))
    y = op(x_true)
    ws = jnp.linspace(0.02, 0.3, 8)
    out = jax.jit(jax.vmap(lambda w: db.sirt_deblur(op, y, omega=w, max_steps=60)))(ws)
    hist = np.asarray(out.stats["residual_norms"])
    assert hist.shape == (8, 60)
    ok = np.asarray(out.result == relax.RESULTS.successful)
    assert ok[:3].all()
    # the data residual falls steadily for the small factors, and more for a larger one
    assert np.all(np.diff(hist[0]) <= 1e-12)
    assert hist[2, -1] < hist[0, -1] < 0.5 * hist[0, 0]
    # same iterates as SIRT on the dense matrix (an independent route to R and Rᵀ)
    dense = relax.sirt(op.as_matrix(), y.ravel(), omega=float(ws[2]), max_steps=60)
    np.testing.assert_allclose(out.value[2].ravel(), dense.value, rtol=1e-9, atol=1e-12)


def _assert_same_solutions(a, b, rtol=1e-12):
    """Two batched RelaxSolutions (leading factor axis) agree to round-off."""
    np.testing.assert_allclose(a.value, b.value, rtol=rtol, atol=1e-13)
    np.testing.assert_array_equal(np.asarray(a.result == b.result), True)
    assert set(a.stats) == set(b.stats)
    for key in a.stats:
        np.testing.assert_allclose(a.stats[key], b.stats[key], rtol=rtol, atol=1e-13, err_msg=key)


@pytest.mark.parametrize("rtol", [0.0, 0.02])
def test_factor_last_solve_equals_vmap(scene, rtol):
    """A 1-D omega (factor axis last) gives jax.vmap's solves: values, status, histories; with a
    tolerance each factor stops at its own step (the converged ones are frozen)."""
    *_, op = scene
    y = op(jnp.asarray(np.random.default_rng(3).random(op.in_shape)))
    ws = jnp.linspace(0.02, 0.6, 6)  # the last ones diverge (2/λ_max ≈ 0.3 here)
    kw = dict(max_steps=80, rtol=rtol)
    many = jax.jit(lambda ws: db.sirt_deblur(op, y, omega=ws, **kw))(ws)
    each = jax.jit(jax.vmap(lambda w: db.sirt_deblur(op, y, omega=w, **kw)))(ws)
    _assert_same_solutions(many, each)
    assert many.value.shape == (6,) + op.in_shape
    steps = np.asarray(many.stats["num_steps"])
    if rtol:
        assert len(set(steps[:3].tolist())) == 3 and steps.max() == 80  # stopped apart
        assert np.isnan(np.asarray(many.stats["residual_norms"])[0, steps[0] :]).all()
    else:
        assert (steps == 80).all()
    ok = np.asarray(many.result == relax.RESULTS.successful)
    assert ok[:2].all() and not ok[-1]


def test_factor_last_solve_equals_dense_sirt(scene):
    """The factor-last solve against SIRT on the explicit dense matrix, one factor at a time."""
    *_, op = scene
    y = op(jnp.asarray(np.random.default_rng(4).random(op.in_shape)))
    ws = [0.05, 0.2]
    many = db.sirt_deblur(op, y, omega=jnp.asarray(ws), max_steps=40)
    Rm = op.as_matrix()
    for i, w in enumerate(ws):
        dense = relax.sirt(Rm, y.ravel(), omega=w, max_steps=40, record_residuals=True)
        np.testing.assert_allclose(many.value[i].ravel(), dense.value, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(
            many.stats["residual_norms"][i], dense.stats["residual_norms"], rtol=1e-9
        )


def test_sirt_factors_checks_and_generic_operator():
    """relax.sirt_factors on a plain matrix acting on columns equals vmapped relax.sirt, with
    probed column norms and a linear_transpose; bad factors are ValueErrors."""
    rng = np.random.default_rng(5)
    A = jnp.asarray(rng.random((7, 5)))
    b = jnp.asarray(rng.random(7))
    ws = jnp.asarray([0.3, 0.9, 1.5])
    x_like = jax.ShapeDtypeStruct((5,), A.dtype)
    many = relax.sirt_factors(
        lambda X: A @ X, b, omegas=ws, x_like=x_like, max_steps=30, record_residuals=True
    )
    each = jax.vmap(lambda w: relax.sirt(A, b, omega=w, max_steps=30, record_residuals=True))(ws)
    _assert_same_solutions(many, each, rtol=1e-10)

    # reverse mode through the iteration, w.r.t. the data and the factors
    def loss(solve):
        return lambda b, ws: jnp.sum(solve(b, ws).value ** 2)

    g_many = jax.grad(
        loss(
            lambda b, ws: relax.sirt_factors(
                lambda X: A @ X, b, omegas=ws, x_like=x_like, max_steps=30
            )
        ),
        argnums=(0, 1),
    )(b, ws)
    g_each = jax.grad(
        loss(lambda b, ws: jax.vmap(lambda w: relax.sirt(A, b, omega=w, max_steps=30))(ws)),
        argnums=(0, 1),
    )(b, ws)
    for gm, ge in zip(g_many, g_each, strict=True):
        np.testing.assert_allclose(gm, ge, rtol=1e-10)
    with pytest.raises(ValueError, match="must lie in"):
        relax.sirt_factors(lambda X: A @ X, b, omegas=[0.5, 2.5], x_like=x_like, max_steps=3)
    with pytest.raises(ValueError, match="1-D"):
        relax.sirt_factors(lambda X: A @ X, b, omegas=0.5, x_like=x_like, max_steps=3)


def test_stack_operators_vmaps_over_crops(scene):
    cam, crop, r, D, grid, op = scene
    op2 = db.smp_operator(crop, r, D + jnp.array([0.5, 0.0, 0.0]), grid)
    both = db.stack_operators([op, op2])
    y = jnp.stack([op(jnp.ones(op.in_shape)), op2(jnp.ones(op.in_shape))])
    out = jax.vmap(lambda o, b: db.sirt_deblur(o, b, omega=0.1, max_steps=5).value)(both, y)
    one = db.sirt_deblur(op2, y[1], omega=0.1, max_steps=5).value
    np.testing.assert_allclose(out[1], one, rtol=1e-12)
    # crops × factors: vmap over crops of the factor-last solve
    ws = jnp.asarray([0.05, 0.1])
    grid_ = jax.vmap(lambda o, b: db.sirt_deblur(o, b, omega=ws, max_steps=5).value)(both, y)
    assert grid_.shape == (2, 2) + op.in_shape
    np.testing.assert_allclose(grid_[1, 1], one, rtol=1e-12)


@pytest.mark.slow
def test_relaxation_sweep_experiment_quick(tmp_path, capsys):
    """experiments/relaxation_sweep.py --quick runs, and its figures agree with theory."""
    import importlib.util
    import json
    from pathlib import Path

    path = Path(__file__).parents[1] / "experiments" / "relaxation_sweep.py"
    spec = importlib.util.spec_from_file_location("relaxation_sweep", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    module.main(["--quick", "--out", str(tmp_path)])
    figures = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert (tmp_path / "convergence_factor.png").exists()
    assert (tmp_path / "deblur_sirt.png").exists()
    rho = figures["rho_jacobi"]
    assert rho["measured"] == pytest.approx(rho["theory"], rel=1e-3)
    sor = figures["rho_sor_at_omega_opt"]
    assert sor["measured"] == pytest.approx(sor["theory"], rel=0.02)
    assert figures["sor_max_rel_err_vs_theory"] < 0.03
    d = figures["deblur"]
    assert d["best_omega_on_grid"] < d["omega_bound_2_over_lambda_max"]
    assert d["best_rel_residual"] < 1e-2
    # the convergence factor crosses 1 at the bound 2/λ_max, and beyond it is the top mode's
    assert d["max_factor_below_bound"] < 1 < d["min_factor_above_bound"]
    assert d["max_rel_err_vs_top_mode_above_bound"] < 0.02
    assert d["loop_over_batched"] > 1
