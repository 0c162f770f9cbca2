"""Gradient checks: the renderer against finite differences, and the fitted path's
sensitivity to the calibration through the Levenberg–Marquardt solve.

Part 1 (renderer). For each parameter group of the SMP renderer (`render.render_smp`,
with the crop's rays rebuilt by `render.make_ray_grid` from the camera inside the function):
the moments' rotations r and positions D, the camera's intrinsics (fx, fy, cx, cy), its
distortion (k1, k2, p1, p2, k3), its pose (rvec, t), the dot's radius and the photometry
(background, contrast). `jax.test_util.check_grads` (forward and reverse mode, first order)
passes or fails per group, and a table gives the relative error
‖jvp − central difference‖ / ‖jvp‖ along a random direction at several step sizes h
(in units of each group's typical scale). The image is C¹ but piecewise quadratic in the
parameters (a pixel's coverage by a straight edge is the CDF of a trapezoid), so central
differences fall like h² only where no step crosses a piece boundary; at large h the
pixels that do cross one make the error fall more slowly (≈ h^1.5), and at small h it
drops to rounding.

Part 2 (fit). The fitted path D (`FitResult.D`) as a function of the calibration: the left
camera's fx and the stereo baseline ‖T‖ (T scaled along itself). The function
calibration → D_fit rebuilds both crops' rays from the perturbed rig (`make_ray_grid`),
swaps them into the `fit.FitProblem` (`equinox.tree_at`) and calls `search.solve`; its
derivative is `jax.jvp` through optimistix's implicit adjoint (the implicit function
theorem at the optimum, `optx.ImplicitAdjoint`, the default), compared with central
differences of re-solved fits (tight tolerances, so the solver's stopping error stays
below the difference). The problem's data side (observed crops, noise weights, initial
coefficients) is built once by `prepare.prepare_problem`, which is NumPy-side and not
traceable; only the model's geometry (the crops) depends on the calibration, and that is
all the derivative needs.

    python experiments/gradcheck.py            # all groups apart, 6 steps h, fx and baseline
    python experiments/gradcheck.py --quick    # 3 steps h, fx only

`main` returns a dict of the results; the process exits 1 if a check fails.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.test_util import check_grads

from jaxblur.camera import Camera
from jaxblur.fit import FitConfig
from jaxblur.io import load_capture
from jaxblur.prepare import prepare_problem, problem_sizes
from jaxblur.render import (
    DotTarget,
    Photometry,
    make_ray_grid,
    moment_times,
    render_smp,
    substeps_for,
)
from jaxblur.rotation import matrix_to_rodrigues, rodrigues_to_matrix
from jaxblur.search import solve
from jaxblur.synth import canonical_rig, synthesize


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# ----------------------------------------------------------------------------- part 1
def renderer_problem(moments: int = 4, size: int = 40):
    """A small scene: the canonical right camera (distorted, rotated, translated), a dot
    at ≈ 1 m moving ≈ 4 px and tilting over `moments` moments, in a `size`² crop."""
    cam = canonical_rig(0).right
    t = moment_times(moments)
    D = np.stack([30.0 + 1.5 * t, 20.0 - 0.8 * t, 1000.0 + 2.0 * t], axis=-1)
    r = np.stack([0.25 + 0.1 * t, -0.15 + 0.05 * t, 0.1 * t], axis=-1)
    uv = np.asarray(cam.project(jnp.asarray(D))).mean(axis=0)
    u0, v0 = (int(round(x - size / 2)) for x in uv)
    return cam, (u0, v0, size, size), jnp.asarray(r), jnp.asarray(D)


def renderer_groups(substeps: int = 2) -> dict[str, tuple[Callable, jnp.ndarray, jnp.ndarray]]:
    """{group: (f(u) → image, u0 = 0, scale)}: each group's parameters as one flat vector
    x = x0 + scale · u, in units of its typical step `scale` (one per parameter).

    Every group is a slice of one jitted image of all the parameters at once (moments'
    r and D, fx fy cx cy, k1 k2 p1 p2 k3, rvec t, radius, background and contrast), moved
    along that group's coordinates only: its jvp and vjp are compiled once for all the
    groups rather than once a group."""
    cam, (u0, v0, w, h), r0, D0 = renderer_problem()
    n = r0.size
    rvec0 = matrix_to_rodrigues(cam.R)
    k0 = jnp.stack([cam.fx, cam.fy, cam.cx, cam.cy])
    x_all = jnp.concatenate(
        [r0.ravel(), D0.ravel(), k0, cam.dist, rvec0, cam.t, jnp.array([5.0, 20.0, 180.0])]
    )

    @jax.jit
    def image(x):
        k, d, p = x[2 * n : 2 * n + 4], x[2 * n + 4 : 2 * n + 9], x[2 * n + 9 : 2 * n + 15]
        c = Camera(k[0], k[1], k[2], k[3], cam.skew, d, rodrigues_to_matrix(p[:3]))
        crop = make_ray_grid(eqx.tree_at(lambda c: c.t, c, p[3:]), u0, v0, w, h)
        radius, b, a = x[2 * n + 15], x[2 * n + 16], x[2 * n + 17]
        r, D = x[:n].reshape(r0.shape), x[n : 2 * n].reshape(D0.shape)
        return render_smp(crop, DotTarget(radius), Photometry(b, a), r, D, substeps=substeps)

    at = 2 * n
    groups = {
        "rotations r": (slice(0, n), 0.01),
        "positions D": (slice(n, at), 0.1),
        "intrinsics fx fy cx cy": (slice(at, at + 4), 1.0),
        "distortion k1 k2 p1 p2 k3": (slice(at + 4, at + 9), 1e-3),
        "camera pose rvec t": (slice(at + 9, at + 15), 1e-3),
        "radius": (slice(at + 15, at + 16), 0.01),
        "photometry b a": (slice(at + 16, at + 18), 1.0),
    }

    def in_units(where, sc):
        E = sc * jnp.eye(x_all.size)[:, where]  # the group's columns, scaled: x = x_all + E u
        m = E.shape[1]
        return (lambda u: image(x_all + E @ u)), jnp.zeros(m), jnp.full(m, sc)

    return {k: in_units(where, sc) for k, (where, sc) in groups.items()}


def fd_table(f: Callable, x0, steps: list[float], seed: int = 0) -> dict:
    """Relative error of jvp against central differences along a random unit direction."""
    v = jax.random.normal(jax.random.PRNGKey(seed), x0.shape, x0.dtype)
    v = v / jnp.linalg.norm(v)
    _, t = jax.jvp(f, (x0,), (v,))
    nt = float(jnp.linalg.norm(t))
    out = {}
    for h in steps:
        fd = (f(x0 + h * v) - f(x0 - h * v)) / (2.0 * h)
        out[h] = float(jnp.linalg.norm(fd - t)) / max(nt, 1e-300)
    return {"jvp_norm": nt, "rel_err": out}


def check_renderer(quick: bool) -> dict:
    """Part 1: check_grads pass/fail and the finite-difference table per group."""
    steps = [1e-1, 1e-3, 1e-5] if quick else [1e-1, 1e-2, 1e-3, 1e-4, 1e-5, 1e-6]
    results = {}
    for name, (f, x0, _scale) in renderer_groups().items():
        t0 = time.perf_counter()
        try:
            # eps in the group's own units, small enough that few pixels cross a piece
            # boundary of the coverage (see the module docstring).
            check_grads(f, (x0,), order=1, modes=("fwd", "rev"), eps=1e-5, atol=1e-5, rtol=1e-5)
            ok, msg = True, ""
        except AssertionError as e:
            ok, msg = False, str(e).splitlines()[0][:200]
        tab = fd_table(f, x0, steps)
        best = min(tab["rel_err"].values())
        results[name] = {"check_grads": ok, "message": msg, "best_rel_err": best, **tab}
        _log(
            f"  {name:36s} check_grads {'ok  ' if ok else 'FAIL'}  best rel err {best:.1e}  "
            f"({time.perf_counter() - t0:.1f}s)"
        )
    return results


def print_renderer_table(results: dict) -> None:
    steps = list(next(iter(results.values()))["rel_err"])
    head = f"{'group':36s} {'check_grads':>11s} " + " ".join(f"h={h:<7.0e}" for h in steps)
    print("relative error of jvp vs central differences (h in units of each group's scale)")
    print(head)
    for name, r in results.items():
        cells = " ".join(f"{r['rel_err'][h]:9.1e}" for h in steps)
        print(f"{name:36s} {'ok' if r['check_grads'] else 'FAIL':>11s} {cells}")


# ----------------------------------------------------------------------------- part 2
def _window(cam: Camera, D: np.ndarray, margin: float, size: tuple[int, int] | None):
    uv = np.asarray(cam.project(jnp.asarray(D)))
    lo, hi = uv.min(axis=0) - margin, uv.max(axis=0) + margin
    w, h = size or tuple(int(16 * np.ceil((b - a) / 16)) for a, b in zip(lo, hi, strict=True))
    c = 0.5 * (lo + hi)
    return int(round(c[0] - w / 2)), int(round(c[1] - h / 2)), int(w), int(h)


def fit_problem(folder: Path, blur: float, seed: int, config: FitConfig):
    """A one-dot canonical capture and its FitProblem, started 0.3 mm off the truth."""
    truth = synthesize(folder, seed=seed, blur_px=blur, n_targets=1)
    capture = load_capture(folder)
    rig = capture.rig
    m = truth["targets"][0]["moments"]
    D_true = np.array([x["D_mm"] for x in m])
    r_true = np.array([x["r_rad"] for x in m])
    # The dot's radius in pixels plus a margin around the streak (≈ 12.5 px at 1 m).
    f = float(rig.left.fx)
    margin = capture.radius_mm * f / float(np.mean(D_true[:, 2])) + 8.0
    wl = _window(rig.left, D_true, margin, None)
    wr = _window(rig.right, D_true, margin, wl[2:])
    step = max(
        float(np.max(np.linalg.norm(np.diff(np.asarray(c.project(D_true)), axis=0), axis=-1)))
        for c in rig.cameras
    )
    r0 = r_true + np.array([0.02, -0.02, 0.0])
    D0 = D_true + np.array([0.3, -0.2, 0.3])
    target = DotTarget(capture.radius_mm, capture.polarity)
    # The sub-samples from the true path's blur, the patch and ring from the start's.
    sizes = problem_sizes(rig, target, [D0], config)
    sizes = dataclasses.replace(sizes, substeps=substeps_for(step))
    problem = prepare_problem(
        rig,
        (capture.left, capture.right),
        (wl, wr),
        target,
        r0,
        D0,
        config,
        sizes=sizes,
        levels=(0.0, float(2**capture.bit_depth - 1)),
    )
    return rig, problem, (wl, wr), D_true


def calibration_to_fit(rig, problem, windows, config: FitConfig) -> Callable:
    """θ = (fx of the left camera, baseline scale s) → the fitted D (N, 3).

    The right camera's T = s · T₀ (X_right = R X_left + T): s = 1 + δ lengthens the
    baseline by δ · ‖T₀‖ mm. Both crops' rays are rebuilt from the perturbed rig.
    """
    (wl, wr) = windows

    def fn(theta):
        left = eqx.tree_at(lambda c: c.fx, rig.left, theta[0])
        right = eqx.tree_at(lambda c: c.t, rig.right, rig.right.t * theta[1])
        crops = (make_ray_grid(left, *wl), make_ray_grid(right, *wr))
        return solve(eqx.tree_at(lambda p: p.crops, problem, crops), config).D

    return jax.jit(fn)


def check_fit(quick: bool, folder: Path) -> dict:
    """Part 2: jvp of the fitted path through the LM solve against re-solved differences."""
    config = FitConfig(rtol=1e-11, atol=1e-11, max_steps=200)
    t0 = time.perf_counter()
    rig, problem, windows, D_true = fit_problem(folder, blur=3.0, seed=0, config=config)
    fn = calibration_to_fit(rig, problem, windows, config)
    theta0 = jnp.array([float(rig.left.fx), 1.0])
    D_fit = fn(theta0)
    _log(
        f"  fit: path error {float(np.mean(np.linalg.norm(D_fit - D_true, axis=-1))):.4f} mm "
        f"({time.perf_counter() - t0:.1f}s)"
    )
    baseline = float(jnp.linalg.norm(rig.right.t))
    # (name, unit tangent in θ, central-difference step in θ, θ units per reported unit)
    params = [("fx_left", jnp.array([1.0, 0.0]), 0.2, 1.0, "mm per px of fx")]
    if not quick:
        # θ[1] is the scale of T: one mm of baseline is 1/‖T₀‖ of it.
        params.append(("baseline", jnp.array([0.0, 1.0]), 1e-3, 1.0 / baseline, "mm per mm"))
    out = {}
    for name, e, h, per, unit in params:
        t1 = time.perf_counter()
        dD = jax.block_until_ready(jax.jvp(fn, (theta0,), (e,))[1])
        t_jvp = time.perf_counter() - t1
        fd = (fn(theta0 + h * e) - fn(theta0 - h * e)) / (2.0 * h)
        dD, fd = dD * per, fd * per
        rel = float(jnp.linalg.norm(dD - fd) / jnp.linalg.norm(fd))
        out[name] = {
            "unit": unit,
            "dD_mean_jvp": np.asarray(dD.mean(axis=0)).tolist(),
            "dD_mean_fd": np.asarray(fd.mean(axis=0)).tolist(),
            "rel_err": rel,
            "finite": bool(jnp.all(jnp.isfinite(dD))),
            "seconds_jvp": t_jvp,
        }
        _log(f"  d D_fit / d {name}: rel err {rel:.1e} ({time.perf_counter() - t1:.1f}s)")
    return out


def print_fit_table(results: dict) -> None:
    print("fitted path sensitivity to calibration: jvp through the LM solve (implicit adjoint)")
    print(f"{'parameter':10s} {'mean dD jvp (x, y, z)':>34s} {'mean dD fd (x, y, z)':>34s} rel err")
    for name, r in results.items():
        j = " ".join(f"{x:+10.4f}" for x in r["dD_mean_jvp"])
        f = " ".join(f"{x:+10.4f}" for x in r["dD_mean_fd"])
        print(f"{name:10s} {j:>34s} {f:>34s} {r['rel_err']:.1e}   ({r['unit']})")


# ----------------------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> dict:
    """Run both parts; return {"renderer": ..., "fit": ..., "ok": bool}."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="fewer steps h; fx only for the fit")
    p.add_argument("--no-fit", action="store_true", help="renderer checks only")
    p.add_argument("--fit-tol", type=float, default=1e-3, help="pass threshold, fit part")
    p.add_argument("--out", type=Path, default=None, help="write gradcheck.json here")
    args = p.parse_args(argv)
    _log("renderer: check_grads and finite differences per parameter group")
    rend = check_renderer(args.quick)
    print_renderer_table(rend)
    result = {"renderer": rend, "fit": {}}
    ok = all(r["check_grads"] for r in rend.values())
    if not args.no_fit:
        _log("fit: d(fitted D)/d(calibration) through optimistix's implicit adjoint")
        with tempfile.TemporaryDirectory() as tmp:
            fit = check_fit(args.quick, Path(tmp) / "capture")
        print_fit_table(fit)
        result["fit"] = fit
        ok = ok and all(r["finite"] and r["rel_err"] < args.fit_tol for r in fit.values())
    result["ok"] = bool(ok)
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        clean = json.loads(json.dumps(result, default=str))
        (args.out / "gradcheck.json").write_text(json.dumps(clean, indent=1))
    print("all checks passed" if ok else "SOME CHECKS FAILED")
    return result


if __name__ == "__main__":
    sys.exit(0 if main()["ok"] else 1)
