"""Tests of jaxblur.path: the bases against NumPy's Legendre polynomials, the exposure's
sub-sample poses against the renderer's interpolation (free poses) and against the paths
evaluated at the sub-times, and the elliptic arc against `synth.HelicalPath`, an
independent implementation of the canonical scenario's helices."""

import dataclasses

import jax
import numpy as np
import pytest
from numpy.polynomial import legendre

from jaxblur import render, synth
from jaxblur.path import arc_shapes, make_path_model

N, S = 16, 4


def _sub_times(n, s):
    """The sub-times as `render.sample_matrix` spreads them: (i + (j + ½)/S) / N."""
    return np.array([(i + (j + 0.5) / s) / n for i in range(n) for j in range(s)])


def test_poly_bases_are_legendre_at_moments_and_sub_times():
    pm = make_path_model("poly", N, degree=5, tilt_degree=2, substeps=S)
    t, ts = render.moment_times(N), _sub_times(N, S)
    np.testing.assert_allclose(pm.basis_D, legendre.legvander(2 * t - 1, 5), atol=1e-13)
    np.testing.assert_allclose(pm.sub_basis_D, legendre.legvander(2 * ts - 1, 5), atol=1e-13)
    np.testing.assert_allclose(pm.sub_basis_r, legendre.legvander(2 * ts - 1, 2), atol=1e-13)


def test_poly_sub_poses_are_the_polynomial_at_the_sub_times():
    """Not a chord between moments: a quadratic path's sub-poses lie on the quadratic."""
    pm = make_path_model("poly", N, degree=2, substeps=S)
    cD = np.array([[1.0, 2.0, 1000.0], [3.0, -1.0, 0.5], [0.7, 0.2, -0.4]])
    cr = np.array([[0.1, -0.2], [0.03, 0.01]])
    r, D = pm.sub_poses(cD, cr)
    x = 2 * _sub_times(N, S) - 1
    np.testing.assert_allclose(D, legendre.legval(x, cD).T, atol=1e-12)
    np.testing.assert_allclose(r[:, :2], legendre.legval(x, cr).T, atol=1e-14)
    chord = render.substep_poses(*pm.poses(cD, cr), S)[1]
    assert np.abs(np.asarray(chord) - np.asarray(D)).max() > 1e-3  # the difference is real


def test_free_sub_poses_interpolate_like_the_renderer():
    pm = make_path_model("free", N, substeps=S, rz=0.3)
    rng = np.random.default_rng(0)
    cD, cr = rng.normal(size=(N, 3)), rng.normal(size=(N, 2))
    r, D = pm.poses(cD, cr)
    rs, Ds = pm.sub_poses(cD, cr)
    r_ref, D_ref = render.substep_poses(r, D, S)
    np.testing.assert_allclose(Ds, D_ref, atol=1e-14)
    np.testing.assert_allclose(rs, r_ref, atol=1e-14)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_arc_reproduces_a_helix_that_a_quartic_does_not(seed):
    """The canonical scenario's paths (helical arc, drift, linear tilt) are arcs exactly:
    fitted to the moments, the arc matches `HelicalPath` at the moments and between them
    (the sub-times); a degree-4 polynomial is off by orders of magnitude more."""
    rig = synth.canonical_rig(seed)
    path = synth.random_path(np.random.default_rng(seed), N, 30.0, rig).path
    _, r, D = path.moments(N)
    rs_true, Ds_true = path.pose(_sub_times(N, S))
    arc = make_path_model("arc", N, degree=6, substeps=S)
    cD, cr = arc.fit_coefficients(r, D)
    assert cD.shape == (7, 3)  # the degree-6 polynomial's layout
    np.testing.assert_allclose(cD[4, 0], path.span_rad, rtol=1e-3)
    rs, Ds = arc.sub_poses(cD, cr)
    np.testing.assert_allclose(arc.poses(cD, cr)[1], D, atol=1e-9)
    np.testing.assert_allclose(Ds, Ds_true, atol=1e-9)
    np.testing.assert_allclose(rs, rs_true, atol=1e-12)
    quartic = make_path_model("poly", N, degree=4, substeps=S)
    q = quartic.sub_poses(*quartic.fit_coefficients(r, D))[1]
    assert np.abs(np.asarray(q) - np.asarray(Ds_true)).max() > 1e-3
    # The arc is the Legendre model with its flag set; traced (as in the fit), the flag
    # chooses at run time: the concrete models' poses, to rounding.
    sextic = make_path_model("poly", N, degree=6, substeps=S)
    assert arc.kind == sextic.kind == "poly" and arc.is_arc() and not sextic.is_arc()
    poses = jax.jit(lambda m, c, t: m.sub_poses(c, t)[1])
    np.testing.assert_allclose(poses(arc, cD, cr), Ds, rtol=0, atol=1e-12)
    np.testing.assert_allclose(poses(sextic, cD, cr), sextic.sub_poses(cD, cr)[1], atol=1e-12)
    assert np.abs(np.asarray(poses(arc, cD, cr) - poses(sextic, cD, cr))).max() > 1.0


def test_arc_shapes_near_zero_span():
    """Finite and continuous through s = 0 (the floor), where they are the quadratic and
    the cubic less their constant and linear parts."""
    x = 2 * render.moment_times(N) - 1
    f1, f2 = arc_shapes(x, 0.0)
    g1, g2 = arc_shapes(x, 1e-3)
    assert np.all(np.isfinite(f1)) and np.all(np.isfinite(f2))
    np.testing.assert_allclose(f1, g1, atol=1e-6)
    np.testing.assert_allclose(f2, g2, atol=1e-6)
    for f, p in ((f1, legendre.legval(x, [0, 0, 1])), (f2, legendre.legval(x, [0, 0, 0, 1]))):
        A = np.stack([np.ones_like(x), x], axis=-1)
        p = p - A @ np.linalg.lstsq(A, p, rcond=None)[0]
        assert abs(np.corrcoef(f, p)[0, 1]) > 1 - 1e-6


def test_bad_models_are_refused():
    with pytest.raises(ValueError, match="moments"):
        make_path_model("arc", 4)
    with pytest.raises(ValueError, match="substeps"):
        make_path_model("poly", N, substeps=0)
    with pytest.raises(ValueError, match="'arc'"):
        make_path_model("helix", N)
    with pytest.raises(ValueError, match="make_path_model"):
        dataclasses.replace(make_path_model("poly", N), kind="arc")
