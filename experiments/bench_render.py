"""Speed and accuracy of the SMP renderer (paper eqs. 16–20) on the canonical stereo crops.

Both cameras of the canonical rig (docs/results.md: f ≈ 2500 px, k1 ≈ −0.12, k2 ≈ 0.05, right
camera 300 mm to the right, verged 12°), one 64 × 64 crop each around a bright dot of
radius 5 mm at ≈ 1000 mm moving on a helical arc with a drift in depth and a slow tilt
(≈ 18 px of blur), 16 moments, 4 sub-samples per moment. Timed (jit-compiled, best of
several runs, after one warm-up):

- render: both blurred crops (`render_smp`), with the evaluation patch of `patch_for`
  and, for reference, every pixel evaluated;
- Jacobian: ∂(both crops)/∂(16 × 6 pose parameters), `jax.jacfwd` through
  `mean_coverage`'s block-structured custom_jvp, against a plain `jax.jacfwd` of the same
  images through `sharp_coverage` (plain forward-mode AD, no custom_jvp, whole crop);
- accuracy: the fast model (box edges, supersample 1, 4 sub-samples) against a
  high-fidelity truth (hard edges, 8 × 8 supersampling, 32 sub-samples per moment), in
  % of the dot's contrast.

    python experiments/bench_render.py [--quick] [--repeats K]

--quick runs a small version (32 × 32 crops, 4 moments, a coarse 2 × 2 / 8 sub-sample
truth, no every-pixel rows) for the test suite: its figures are not the goals'. The last
printed line is a JSON object of the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

import jaxblur  # noqa: F401  (float64)
from jaxblur import render
from jaxblur.camera import StereoRig

CONTRAST = 180.0
BACKGROUND = 20.0


def canonical_rig() -> StereoRig:
    """The canonical rig (docs/results.md), as cv2.stereoCalibrate would return it."""
    K1 = np.array([[2500.0, 0.0, 959.5], [0.0, 2498.0, 539.5], [0.0, 0.0, 1.0]])
    D1 = np.array([-0.12, 0.05, 1.0e-4, -1.0e-4, 0.0])
    K2 = np.array([[2510.0, 0.0, 964.0], [0.0, 2507.0, 536.0], [0.0, 0.0, 1.0]])
    D2 = np.array([-0.115, 0.048, -1.2e-4, 0.9e-4, 0.0])
    a = np.deg2rad(12.0)  # right camera's axis turned towards the left one: R = Ry(12°)
    R = np.array([[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]])
    T = -R @ np.array([300.0, 0.0, 0.0])
    return StereoRig.from_opencv(K1, D1, K2, D2, R, T, (1920, 1080))


def canonical_path(moments: int, blur_mm: float = 7.0):
    """A helical arc with a drift in depth and a slow tilt: (r, D), (N, 3) each."""
    t = render.moment_times(moments)
    th = 2.0 * np.pi * 0.4 * t
    D = np.stack(
        [
            60.0 + blur_mm * (t - 0.5) + 0.8 * np.sin(th),
            -20.0 + 0.4 * blur_mm * (t - 0.5) + 0.8 * np.cos(th),
            1000.0 + 6.0 * (t - 0.5),
        ],
        axis=-1,
    )
    r = np.stack([0.25 + 0.06 * t, -0.15 + 0.04 * t, 0.1 * t], axis=-1)
    return jnp.asarray(r), jnp.asarray(D)


def crop_at(camera, D, size: int, **kw):
    """A size × size crop of `camera` centred on the path's mean projection."""
    uv = np.asarray(camera.project(jnp.asarray(np.mean(np.asarray(D), axis=0))))
    u0 = int(round(float(uv[0]))) - size // 2
    v0 = int(round(float(uv[1]))) - size // 2
    return render.make_ray_grid(camera, u0, v0, size, size, **kw)


def best_ms(f, *args, repeats: int) -> float:
    jax.block_until_ready(f(*args))  # compile and warm up
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        ts.append(time.perf_counter() - t0)
    return 1e3 * min(ts)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes, for the tests")
    parser.add_argument("--repeats", type=int, default=None, help="timed runs (best is kept)")
    args = parser.parse_args(argv)
    size, moments, repeats = (32, 4, 2) if args.quick else (64, 16, 20)
    truth_ss, truth_sub = (2, 8) if args.quick else (8, 32)
    repeats = args.repeats or repeats
    substeps = 4

    rig = canonical_rig()
    target = render.DotTarget(5.0)
    phot = render.Photometry(BACKGROUND, CONTRAST)
    r, D = canonical_path(moments, blur_mm=7.0 * moments / 16)
    r_sub, D_sub = render.substep_poses(r, D, substeps)
    patches = [render.patch_for(cam, target, D_sub) for cam in rig.cameras]
    full = [crop_at(cam, D, size) for cam in rig.cameras]
    crops = [c.with_patch(w) for c, w in zip(full, patches, strict=True)]
    blur_px = [
        float(np.linalg.norm(np.diff(np.asarray(cam.project(D))[[0, -1]], axis=0)))
        for cam in rig.cameras
    ]

    def render_both(crops, r, D):
        return [render.render_smp(c, target, phot, r, D, substeps=substeps) for c in crops]

    def block_images(r, D, crops):
        rs, Ds = render.substep_poses(r, D, substeps)
        return jnp.stack([render.mean_coverage(c, target, rs, Ds) for c in crops])

    def plain_one(crop, rs, Ds):
        sharp = jax.vmap(lambda a, b: render.sharp_coverage(crop, target, a, b))(rs, Ds)
        return jnp.mean(sharp, axis=0)

    def plain_images(r, D, crops):
        rs, Ds = render.substep_poses(r, D, substeps)
        return jnp.stack([plain_one(c, rs, Ds) for c in crops])

    f_render = jax.jit(render_both)
    f_block = jax.jit(jax.jacfwd(block_images, argnums=(0, 1)))
    f_plain = jax.jit(jax.jacfwd(plain_images, argnums=(0, 1)))
    t_render = best_ms(f_render, crops, r, D, repeats=repeats)
    t_block = best_ms(f_block, r, D, crops, repeats=repeats)
    # Every pixel evaluated (no patch): the reference rows, skipped in --quick.
    t_render_full = None if args.quick else best_ms(f_render, full, r, D, repeats=repeats)
    t_block_full = None if args.quick else best_ms(f_block, r, D, full, repeats=repeats // 4)
    t_plain = best_ms(f_plain, r, D, full, repeats=max(1, min(3, repeats)))
    Jb = f_block(r, D, crops)
    Jp = f_plain(r, D, full)
    jac_diff = max(float(jnp.max(jnp.abs(a - b))) for a, b in zip(Jb, Jp, strict=True))

    # Accuracy against the high-fidelity truth (its crops use the same patches).
    f_truth = jax.jit(
        lambda c, r, D: render.render_smp(c, target, phot, r, D, substeps=truth_sub, edge="hard")
    )
    err = []
    for cam, c, w, fast in zip(rig.cameras, crops, patches, f_render(crops, r, D), strict=True):
        fine = render.make_ray_grid(cam, c.u0, c.v0, size, size, supersample=truth_ss, patch=w)
        err.append(float(jnp.max(jnp.abs(fast - f_truth(fine, r, D)))))
    err_pct = 100.0 * max(err) / CONTRAST

    rows = [
        ("render, 2 crops, in patches", t_render),
        ("render, 2 crops, every pixel", t_render_full),
        ("Jacobian, block custom_jvp, in patches", t_block),
        ("Jacobian, block custom_jvp, every pixel", t_block_full),
        ("Jacobian, plain jax.jacfwd", t_plain),
    ]
    print(
        f"{len(crops)} crops {size}x{size}, {moments} moments x {substeps} sub-samples, "
        f"patches {patches}, blur {blur_px[0]:.1f} / {blur_px[1]:.1f} px, "
        f"{os.cpu_count()} CPUs, {jax.default_backend()}, dtype {jnp.asarray(r).dtype}"
    )
    print(f"{'what':44s} {'ms':>10s}")
    for name, ms in rows:
        print(f"{name:44s} {'—' if ms is None else f'{ms:.2f}':>10s}")
    print(f"plain jacfwd / block Jacobian: {t_plain / t_block:.1f}x")
    print(f"block Jacobian vs plain AD: max |diff| {jac_diff:.2e}")
    print(
        f"fast vs truth (hard, {truth_ss}x{truth_ss} supersample, {truth_sub} sub-samples): "
        f"max |diff| {max(err):.3f} gray levels = {err_pct:.3f} % of contrast"
    )
    figures = {
        "crop": size,
        "moments": moments,
        "substeps": substeps,
        "patches": patches,
        "blur_px": blur_px,
        "render_ms": t_render,
        "render_full_ms": t_render_full,
        "jacobian_ms": t_block,
        "jacobian_full_ms": t_block_full,
        "plain_jacfwd_ms": t_plain,
        "speedup_vs_plain": t_plain / t_block,
        "jacobian_max_abs_diff": jac_diff,
        "max_err_gray": max(err),
        "max_err_pct_contrast": err_pct,
    }
    print(json.dumps(figures))
    return figures


if __name__ == "__main__":
    main()
