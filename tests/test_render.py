"""Tests of jaxblur.render: the SMP renderer (eqs. 16–20) against a high-fidelity truth,
its derivatives (block custom_jvp = plain AD, finite differences for every input), the
evaluation patches, degenerate poses and bad input.

Sizes are small on purpose (compile time dominates on CPU): the accuracy checks use the
canonical 64 × 64 crops, the derivative checks 24 × 24 crops with a 2 mm dot.
"""

from __future__ import annotations

import importlib.util
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import canonical_opencv, canonical_rig
from jax.test_util import check_grads

from jaxblur import render
from jaxblur.camera import Camera

BG, CONTRAST = 20.0, 180.0
ROOT = pathlib.Path(__file__).resolve().parents[1]


def _path(moments: int, blur_mm: float, centre=(60.0, -20.0, 1000.0), tilt=(0.25, -0.15)):
    """A helical arc with a drift in depth and a slow tilt (the canonical kind of path)."""
    t = render.moment_times(moments)
    th = 2.0 * np.pi * 0.4 * t
    D = np.stack(
        [
            centre[0] + blur_mm * (t - 0.5) + 0.1 * blur_mm * np.sin(th),
            centre[1] + 0.4 * blur_mm * (t - 0.5) + 0.1 * blur_mm * np.cos(th),
            centre[2] + 6.0 * (t - 0.5),
        ],
        axis=-1,
    )
    r = np.stack([tilt[0] + 0.06 * t, tilt[1] + 0.04 * t, 0.1 * t], axis=-1)
    return jnp.asarray(r), jnp.asarray(D)


def _crop(camera, D, size, **kw):
    uv = np.asarray(camera.project(jnp.asarray(np.mean(np.asarray(D), axis=0))))
    u0 = int(round(float(uv[0]))) - size // 2
    v0 = int(round(float(uv[1]))) - size // 2
    return render.make_ray_grid(camera, u0, v0, size, size, **kw)


@pytest.fixture(scope="module")
def rig():
    return canonical_rig()


@pytest.fixture(scope="module")
def target():
    return render.DotTarget(5.0)


@pytest.fixture(scope="module")
def phot():
    return render.Photometry(BG, CONTRAST)


@pytest.fixture(scope="module")
def fast_render():
    """The default fast model, compiled once: (crop, target, photometry, r, D) → image."""
    return jax.jit(
        lambda c, tg, ph, r, D, substeps=4: render.render_smp(c, tg, ph, r, D, substeps=substeps),
        static_argnames="substeps",
    )


@pytest.fixture(scope="module")
def truth_render():
    return jax.jit(
        lambda c, tg, ph, r, D: render.render_smp(c, tg, ph, r, D, substeps=32, edge="hard")
    )


# ----------------------------------------------------------------------------- accuracy
@pytest.mark.parametrize(("blur_px", "cam"), [(3.0, 0), (18.0, 1), (30.0, 0)])
def test_fast_model_matches_high_fidelity_truth(
    rig, target, phot, fast_render, truth_render, blur_px, cam
):
    """Default settings (box edges, supersample 1, 4 sub-samples a moment) are within
    0.5 % of the contrast of a hard-edged 8 × 8-supersampled, 32-sub-sample truth."""
    camera = rig.cameras[cam]
    r, D = _path(16, blur_px / 2.5)  # ≈ 2.5 px per mm at 1 m
    uv = np.asarray(camera.project(D))
    assert abs(np.linalg.norm(uv[-1] - uv[0]) - blur_px) < 0.35 * blur_px
    r_sub, _ = render.substep_poses(r, D, 32)
    win = render.patch_for(camera, target, render.substep_poses(r, D, 32)[1])
    # One crop position per camera (centred on the path's centre): shared compilations.
    at = jnp.asarray([[60.0, -20.0, 1000.0]])
    fast = fast_render(_crop(camera, at, 64, patch=win), target, phot, r, D)
    truth = truth_render(_crop(camera, at, 64, supersample=8, patch=win), target, phot, r, D)
    assert float(truth.max()) > BG + 0.5 * CONTRAST  # the dot is there, and inside the crop
    assert float(jnp.max(jnp.abs(truth[jnp.array([0, -1])] - BG))) == 0.0
    err = float(jnp.max(jnp.abs(fast - truth)))
    assert err <= 0.005 * CONTRAST, f"max |fast − truth| = {err:.3f} gray levels"
    if blur_px >= 30.0:
        # One image per moment ghosts the streak: the exposure integration is what passes.
        ghost = fast_render(_crop(camera, at, 64, patch=win), target, phot, r, D, substeps=1)
        assert float(jnp.max(jnp.abs(ghost - truth))) > 0.005 * CONTRAST


_cov = jax.jit(render.mean_coverage)
_jac = jax.jit(jax.jacfwd(render.mean_coverage, argnums=(2, 3)))


def test_patch_equals_every_pixel_including_dot_partly_outside(rig, target):
    """The evaluation in patches equals the full one, image and Jacobian, for a dot that
    moves out through the crop's edge (the late patches are clamped to the crop)."""
    r, D = _path(4, 6.0)
    cam = rig.left
    r_sub, D_sub = render.substep_poses(r, D, 2)
    win = render.patch_for(cam, target, D_sub)
    uv = np.asarray(cam.project(D))
    full = render.make_ray_grid(cam, int(uv[-1, 0]) - 44, int(uv[-1, 1]) - 24, 48, 48)
    crop = full.with_patch(win)
    assert win < 48
    a, b = _cov(full, target, r_sub, D_sub), _cov(crop, target, r_sub, D_sub)
    assert float(jnp.max(a)) > 0.5
    assert float(jnp.max(a[:, -1])) > 0.5  # really cut by the crop's edge
    np.testing.assert_allclose(b, a, atol=1e-14, rtol=0)
    Jw, Jf = _jac(crop, target, r_sub, D_sub), _jac(full, target, r_sub, D_sub)
    for x, y in zip(Jw, Jf, strict=True):
        np.testing.assert_allclose(x, y, atol=1e-12, rtol=0)
    # The public per-sample blocks place the same patches.
    c1, j1 = jax.jit(render.sample_jacobian)(crop, target, r_sub, D_sub)
    np.testing.assert_allclose(jnp.mean(c1, axis=0), a, atol=1e-14)
    m = r_sub.shape[0]
    np.testing.assert_allclose(jnp.moveaxis(j1[..., 3:], 0, -2) / m, Jf[1], atol=1e-12)


def _check_ring(crop, target, r_sub, D_sub, J_ref, at_least: int):
    """The crop's ring holds every partly covered pixel (more than `at_least` of them),
    its Jacobian equals `J_ref`, and a ring of half that count does not (so the
    comparison can fail)."""
    each = jax.jit(render.coverage_samples, static_argnums=4)(crop, target, r_sub, D_sub, "box")
    partly = int(jnp.max(jnp.sum((each > 0) & (each < 1), axis=(1, 2))))
    assert at_least < partly <= render.ring_size(crop)
    for x, y in zip(_jac(crop, target, r_sub, D_sub), J_ref, strict=True):
        np.testing.assert_allclose(x, y, atol=1e-12, rtol=0)
    short = _jac(crop.with_ring(partly // 2), target, r_sub, D_sub)
    assert float(jnp.max(jnp.abs(short[1] - J_ref[1]))) > 1e-3


@pytest.mark.parametrize(("tilt", "supersample"), [((0.25, -0.15), 1), ((1.05, 0.3), 2)])
def test_ring_holds_every_partly_covered_pixel(rig, target, tilt, supersample):
    """The pose Jacobian is evaluated on each sample's ring of partly covered pixels
    (`RayGrid.ring`, sized by `ring_for`): for a dot tilted by 17° and by 62°, and a
    supersampled crop, the ring holds them all and the Jacobian equals the full one."""
    r, D = _path(2, 3.0, tilt=tilt)
    cam = rig.left
    r_sub, D_sub = render.substep_poses(r, D, 2)
    full = _crop(cam, D, 48, supersample=supersample)
    crop = full.with_patch(render.patch_for(cam, target, D_sub)).with_ring(
        render.ring_for(cam, target, D_sub, supersample=supersample)
    )
    assert render.ring_size(crop) == crop.ring
    _check_ring(crop, target, r_sub, D_sub, _jac(full, target, r_sub, D_sub), at_least=40)


def test_ring_of_a_dot_larger_than_its_crop(rig, target):
    """Without a patch the ring is bounded by the crop's perimeter, whatever the dot's
    size: a 16 × 16 crop inside a dot ~25 px across, against plain AD of the whole crop."""
    r, D = _path(2, 1.0)
    r_sub, D_sub = render.substep_poses(r, D, 2)
    uv = np.asarray(rig.left.project(jnp.mean(D, axis=0)))
    crop = render.make_ray_grid(rig.left, int(uv[0]) + 2, int(uv[1]) - 8, 16, 16)
    cov = _cov(crop, target, r_sub, D_sub)
    assert float(jnp.min(cov)) < 0.1 and float(jnp.max(cov)) > 0.9  # the edge crosses it
    plain = jax.jit(
        jax.jacfwd(
            lambda r_, D_: render.mean_coverage(crop, target, r_, D_, jacobian="generic"),
            argnums=(0, 1),
        )
    )
    _check_ring(crop, target, r_sub, D_sub, plain(r_sub, D_sub), at_least=10)


def test_patch_too_small_is_not_the_full_render(rig, target):
    """Sanity of the test above: a patch smaller than the dot does change the image."""
    r, D = _path(2, 0.0)
    full = _crop(rig.left, D, 48)
    a = render.mean_coverage(full, target, r, D)
    b = render.mean_coverage(full.with_patch(12), target, r, D)
    assert float(jnp.max(jnp.abs(a - b))) > 0.1


# ----------------------------------------------------------------------------- derivatives
SMALL = 24


@pytest.fixture(scope="module")
def small():
    """A 24 × 24 crop of the canonical left camera, a 2 mm dot, 2 moments × 2 sub-samples."""
    c = canonical_opencv()
    K, dist = c["K1"], c["D1"]
    r, D = _path(2, 1.5, centre=(60.0, -20.0, 1000.0))
    cam = Camera.from_opencv(K, dist)
    uv = np.asarray(cam.project(jnp.mean(D, axis=0)))
    u0, v0 = int(uv[0]) - SMALL // 2, int(uv[1]) - SMALL // 2
    return {"K": K, "dist": dist, "r": r, "D": D, "u0": u0, "v0": v0, "cam": cam}


def _small_image(K, dist, r, D, radius, bg, contrast, sigma, u0, v0, patch=None):
    cam = Camera(K[0, 0], K[1, 1], K[0, 2], K[1, 2], 0.0, dist)
    crop = render.make_ray_grid(cam, u0, v0, SMALL, SMALL, patch=patch)
    tg = render.DotTarget(radius)
    ph = render.Photometry(bg, contrast, sigma)
    return render.render_smp(crop, tg, ph, r, D, substeps=2, psf_radius=2)


def test_block_jacobian_equals_plain_ad(small):
    """mean_coverage's custom_jvp (closed-form per-sample blocks) = plain forward- and
    reverse-mode AD through sharp_coverage, to 1e-9."""
    crop = render.make_ray_grid(small["cam"], small["u0"], small["v0"], SMALL, SMALL)
    tg = render.DotTarget(2.0)
    r_sub, D_sub = render.substep_poses(small["r"], small["D"], 2)

    def plain(rs, Ds):
        return jnp.mean(jax.vmap(lambda a, b: render.sharp_coverage(crop, tg, a, b))(rs, Ds), 0)

    def block(rs, Ds):
        return render.mean_coverage(crop, tg, rs, Ds)

    ref = jax.jit(jax.jacfwd(plain, argnums=(0, 1)))(r_sub, D_sub)
    fwd = jax.jit(jax.jacfwd(block, argnums=(0, 1)))(r_sub, D_sub)
    rev = jax.jit(jax.jacrev(block, argnums=(0, 1)))(r_sub, D_sub)
    assert float(jnp.max(jnp.abs(ref[1]))) > 0.1  # a real, non-trivial Jacobian
    for a, b, c in zip(ref, fwd, rev, strict=True):
        np.testing.assert_allclose(b, a, atol=1e-9, rtol=0)
        np.testing.assert_allclose(c, a, atol=1e-9, rtol=0)


def test_gradients_poses(small):
    """Poses, through the block custom_jvp evaluated in patches, with a PSF of variance 0.7 px²."""
    crop = render.make_ray_grid(small["cam"], small["u0"], small["v0"], SMALL, SMALL, patch=16)
    tg = render.DotTarget(2.0)
    ph = render.Photometry(BG, CONTRAST, 0.7)
    f = jax.jit(lambda r, D: render.render_smp(crop, tg, ph, r, D, substeps=2, psf_radius=2))
    check_grads(f, (small["r"], small["D"]), order=1, modes=("fwd", "rev"), eps=1e-5, atol=2e-3)


def test_gradients_intrinsics_distortion_radius_photometry(small):
    s = small
    args = (jnp.asarray(s["K"]), jnp.asarray(s["dist"]), 2.0, BG, CONTRAST, 0.7)

    def f(K, dist, radius, bg, contrast, sigma):
        return _small_image(K, dist, s["r"], s["D"], radius, bg, contrast, sigma, s["u0"], s["v0"])

    f = jax.jit(f)
    out = f(*args)
    assert float(out.max()) > BG + 0.5 * CONTRAST
    check_grads(f, args, order=1, modes=("fwd", "rev"), eps=1e-5, atol=2e-3)


# ----------------------------------------------------------------------------- degenerate
@jax.jit
def _jac_and_grad(crop, target, r_sub, D_sub):
    J = jax.jacfwd(render.mean_coverage, argnums=(2, 3))(crop, target, r_sub, D_sub)
    g = jax.grad(lambda a, b: jnp.sum(render.mean_coverage(crop, target, a, b)), (0, 1))(
        r_sub, D_sub
    )
    return J, g


def _finite_jacobian(crop, target, r_sub, D_sub):
    J, g = _jac_and_grad(crop, target, r_sub, D_sub)
    for x in (*J, *g):
        assert bool(jnp.all(jnp.isfinite(x)))
    return J


# One 48 × 48 crop at the image centre and M = 4 for the degenerate cases: one compilation.
CENTRE = (936, 516)


@pytest.fixture(scope="module")
def centre_crop(rig):
    return render.make_ray_grid(rig.left, *CENTRE, 48, 48, patch=40)


def test_psf_kernel_is_the_binomial_and_blurs_as_opencv():
    """`render.psf_kernel`: at var = radius/2 the binomial kernel C(2r, k)/4^r (Pascal's
    triangle), unit sum, variance var, the identity at 0 with a non-zero derivative there
    (a fit can leave 0); `psf_blur` = OpenCV's separable filter with a zero border."""
    import math

    import cv2

    r = render.PSF_RADIUS
    binom = np.array([math.comb(2 * r, k) for k in range(2 * r + 1)]) / 4.0**r
    np.testing.assert_allclose(render.psf_kernel(r / 2, r), binom, rtol=0, atol=1e-15)
    x = np.arange(-r, r + 1)
    for var in (0.0, 0.1, 0.49, 1.0, float(r)):
        k = np.asarray(render.psf_kernel(var, r))
        assert abs(k.sum() - 1.0) < 1e-14 and abs((k * x * x).sum() - var) < 1e-14
        assert k.min() >= -1e-15, var
    np.testing.assert_array_equal(render.psf_kernel(0.0, r), (x == 0).astype(float))
    dk = jax.jacfwd(lambda v: render.psf_kernel(v, r))(0.0)
    np.testing.assert_allclose(dk, np.where(np.abs(x) == 1, 0.5, np.where(x == 0, -1.0, 0.0)))
    img = np.random.default_rng(0).random((20, 17))
    k = np.asarray(render.psf_kernel(0.49, r))
    ref = cv2.sepFilter2D(img, -1, k, k, borderType=cv2.BORDER_CONSTANT)
    np.testing.assert_allclose(render.psf_blur(jnp.asarray(img), 0.49, r), ref, atol=1e-12)


def test_no_motion_is_the_sharp_image(centre_crop, target, phot, fast_render):
    r, D = _path(2, 0.0, centre=(0.0, 0.0, 1000.0))
    r = jnp.broadcast_to(r[:1], r.shape)
    D = jnp.broadcast_to(D[:1], D.shape)
    img = fast_render(centre_crop, target, phot, r, D, substeps=2)
    sharp = render.sharp_image(centre_crop, target, phot, r[0], D[0])
    np.testing.assert_allclose(img, sharp, atol=1e-12)
    assert float(img.max()) > BG + 0.99 * CONTRAST
    J = _finite_jacobian(centre_crop, target, *render.substep_poses(r, D, 2))
    assert float(jnp.max(jnp.abs(J[1]))) > 0.1


@pytest.mark.parametrize(("deg", "rtol"), [(85.0, 0.01), (89.0, 1.0)])
def test_dot_almost_edge_on(rig, centre_crop, target, deg, rtol):
    """rx → 90°: finite values and gradients. At 85° (a 2 px wide ellipse) the light is
    right to 1 %; at 89° the ellipse is a 0.4 px sliver whose two edges share a pixel,
    which the one-edge pixel model over-covers (known limit, within a factor 2)."""
    r, D = _path(2, 0.0, centre=(0.0, 0.0, 1000.0), tilt=(np.deg2rad(deg), 0.0))
    r = r.at[:, 2].set(0.0)
    r_sub, D_sub = render.substep_poses(r, D, 2)
    cov = _cov(centre_crop, target, r_sub, D_sub)
    fine = render.make_ray_grid(rig.left, *CENTRE, 48, 48, supersample=8, patch=40)
    truth = render.mean_coverage(fine, target, r_sub, D_sub, edge="hard")
    assert 0.0 < float(jnp.sum(truth)) <= float(jnp.sum(cov))
    np.testing.assert_allclose(float(jnp.sum(cov)), float(jnp.sum(truth)), rtol=rtol)
    _finite_jacobian(centre_crop, target, r_sub, D_sub)


@pytest.mark.parametrize("case", ["behind", "parallel"])
def test_behind_camera_or_parallel_ray_gives_background(centre_crop, target, phot, case):
    if case == "behind":
        r = jnp.zeros((4, 3))
        D = jnp.array([[0.0, 0.0, -1000.0], [1.0, 0.0, -1000.0]] * 2)
    else:
        # The target plane holds the camera centre (rx = 90°, D on the optical axis):
        # every ray is parallel to the plane or meets it at the centre itself.
        r = jnp.array([[np.pi / 2, 0.0, 0.0]] * 4)
        D = jnp.array([[0.0, 0.0, 1000.0], [0.0, 0.0, 1001.0]] * 2)
    img = render.blurred_image(centre_crop, target, phot, r, D)
    assert float(jnp.max(jnp.abs(img - BG))) == 0.0
    J = _finite_jacobian(centre_crop, target, r, D)
    assert float(jnp.max(jnp.abs(J[1]))) == 0.0


# ----------------------------------------------------------------------------- bad input
def test_bad_input_is_a_clear_error(rig, target):
    with pytest.raises(ValueError, match="radius_mm"):
        render.DotTarget(0.0)
    with pytest.raises(ValueError, match="radius_mm"):
        render.DotTarget(-2.0)
    with pytest.raises(ValueError, match="polarity"):
        render.DotTarget(5.0, "grey")
    with pytest.raises(ValueError, match="positive size"):
        render.make_ray_grid(rig.left, 0, 0, 0, 16)
    with pytest.raises(ValueError, match="positive size"):
        render.make_ray_grid(rig.left, 0, 0, 16, -1)
    with pytest.raises(ValueError, match="supersample"):
        render.make_ray_grid(rig.left, 0, 0, 16, 16, supersample=0)
    crop = render.make_ray_grid(rig.left, 950, 530, 8, 8)
    with pytest.raises(ValueError, match="patch"):
        crop.with_patch(0)
    r, D = jnp.zeros((1, 3)), jnp.array([[0.0, 0.0, 1000.0]])
    with pytest.raises(ValueError, match="edge"):
        render.sharp_coverage(crop, target, r[0], D[0], edge="soft")
    with pytest.raises(ValueError, match="edge"):
        render.mean_coverage(crop, target, r, D, edge="gauss")
    with pytest.raises(ValueError, match="edge"):
        render.render_smp(crop, target, render.Photometry(BG, CONTRAST), r, D, edge="")
    with pytest.raises(ValueError, match="substeps"):
        render.sample_matrix(4, 0)


def test_sample_matrix_and_substeps():
    W = render.sample_matrix(5, 4)
    np.testing.assert_allclose(W.sum(axis=1), 1.0)
    t_sub = W @ render.moment_times(5)  # linear in t: the sub-times themselves
    np.testing.assert_allclose(t_sub, (np.arange(20) + 0.5) / 20)
    assert render.substeps_for(0.2) == 1 and render.substeps_for(1.9) == 4
    # 2^k or 3·2^k: 1.2 px a moment needs 2.4 samples at ≤ 0.5 px: 3, not 4.
    assert [render.substeps_for(x) for x in (0.75, 1.2, 2.1, 3.1)] == [2, 3, 6, 8]


def test_bench_render_quick():
    spec = importlib.util.spec_from_file_location(
        "bench_render", ROOT / "experiments" / "bench_render.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    fig = mod.main(["--quick", "--repeats", "1"])
    assert fig["jacobian_max_abs_diff"] < 1e-9
    assert fig["render_ms"] > 0 and fig["plain_jacfwd_ms"] > 0
