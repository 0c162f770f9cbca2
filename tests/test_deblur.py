"""Tests of jaxblur.deblur: the sparse blur operators against dense materialisation and the
renderer's own PMP warp, and SIRT deblurring (eq. 11) vmapped over relaxation factors."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import canonical_rig

from jaxblur import deblur as db
from jaxblur import relax
from jaxblur.render import DotTarget, Photometry, make_crop, moment_times, pmp_image, sharp_coverage

S = 16  # crop side (pixels): small, compile time dominates


@pytest.fixture(scope="module")
def scene():
    cam = canonical_rig().cameras[0]
    D0 = np.array([0.0, 0.0, 1000.0])
    uc = np.asarray(cam.project(jnp.asarray(D0)))
    crop = make_crop(cam, int(uc[0]) - S // 2, int(uc[1]) - S // 2, S, S)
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


def test_stack_operators_vmaps_over_crops(scene):
    cam, crop, r, D, grid, op = scene
    op2 = db.smp_operator(crop, r, D + jnp.array([0.5, 0.0, 0.0]), grid)
    both = db.stack_operators([op, op2])
    y = jnp.stack([op(jnp.ones(op.in_shape)), op2(jnp.ones(op.in_shape))])
    out = jax.vmap(lambda o, b: db.sirt_deblur(o, b, omega=0.1, max_steps=5).value)(both, y)
    one = db.sirt_deblur(op2, y[1], omega=0.1, max_steps=5).value
    np.testing.assert_allclose(out[1], one, rtol=1e-12)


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
