"""Fit speed on the canonical problem: jaxblur's LM against a generic Jacobian, jaxopt and scipy.

One synthetic canonical capture (`jaxblur.synth.synthesize`: high-fidelity images with
known truth), its dots detected and their problems prepared as `pipeline.fit_capture` does
(`jaxblur.prepare.prepare_capture`: one crop size, one set of static sizes), every
method started from the same initial path. Timed after compilation, side by side:

- what `jaxblur fit` runs for a dot: the two view starts (each from a monocular fit)
  racing at degree 2, the winner's higher degrees and the arc (`search.fit_dots`,
  default `starts="views"`), the starts in `search.default_workers()` threads: the
  headline, fit_s_per_target; and the same with the starts one after another
  (workers=1, "fit_capture, 1 worker");
- `search.solve` with the default `FitConfig` from the streak-end start alone (the
  `--starts ends` fit; its steps are median_steps), and the same `solve` with
  `FitConfig(solver="jaxopt")`;
- one fixed least-squares problem (poly path of degree 3), solved by
  1. `search.solve`, Jacobian through the renderer's block-structured custom_jvp and windowed
     evaluation (`render.mean_coverage`): "block";
  2. `search.solve` with `FitConfig(jacobian="generic")`: a plain average of
     `render.sharp_coverage` over the whole crop, so AD goes through every op: "generic";
  3. `scipy.optimize.least_squares` (trf, x_scale="jac", 2-point finite differences) on a
     NumPy port of the same model: ray–plane intersection and box (trapezoid) coverage per
     sub-sample over the same precomputed pixel rays (undistortion is outside the loop for
     every method). The port is checked against the JAX model at the start ("port_gap").
  Each method's mean path error against the truth is reported: speeds at equal accuracy.

    python experiments/bench_fit.py            # 3 dots, 15 px of blur, 16 moments
    python experiments/bench_fit.py --quick    # 1 dot fitted, 6 px, 8 moments, scipy capped

The last printed line is one JSON object: fit_s_per_target (default starts), compile_s,
median_steps (of one default fit), single_start_s_per_target, multistart_median_steps
(summed over every fit a dot gets: the race, the monocular fits, the winner's stages),
workers (threads for a dot's starts) and vs_one_worker (the 1-worker time / the default),
vs_scipy and vs_generic (time ratios against "block"; with scipy capped, as in --quick,
vs_scipy is a lower bound), vs_jaxopt (jaxopt / default time), per-method rows. Goals:
≤ 0.5 s a dot after compilation, compile ≤ 30 s, ≤ 25 steps, ≥ 20× scipy.

Without --quick (or with --runs) also: first_run_s and cached_run_s (`jaxblur fit` on the
bench's capture in a fresh process, with an empty compile cache and then with it warm),
median_s_per_dot (Table 1's dots: one canonical dot at 3, 10 and 30 px of blur, seeds
0 … --set-seeds − 1, each timed on its second fit), compile_count (XLA compilations of the
first of those captures) and compile_count_second (of a second one at the same blur).
Goals of the run-level keys: ≤ 25 s first, ≤ 8 s cached, ≤ 0.25 s a dot, 0 compilations
on a second capture of the same kind.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import scipy.optimize

import jaxblur  # noqa: F401  (float64)
from jaxblur.fit import FitConfig, FitProblem, initial_params, residuals
from jaxblur.io import load_capture
from jaxblur.metrics import path_error
from jaxblur.prepare import prepare_capture
from jaxblur.rotation import euler_to_matrix
from jaxblur.search import SearchSettings, default_workers, fit_dots, solve
from jaxblur.synth import synthesize

# One path model, one LM solve, the lens held sharp (no PSF stage): the same problem for
# all methods.
FIXED = FitConfig(degree=3, psf="none")
_SCALE_R = 0.1  # rad per scaled unit, as in jaxblur.fit


# ----------------------------------------------------------------------------- problems
def canonical_problems(folder: Path, seed: int, blur: float, moments: int, n_targets: int):
    """Synthesise a capture; return its truth paths and (default, fixed-model) problems,
    built by `prepare.prepare_capture` exactly as `jaxblur fit` builds them."""
    truth = synthesize(folder, seed=seed, blur_px=blur, moments=moments, n_targets=n_targets)
    cap = load_capture(folder)
    out, preps = {}, {}
    for name, cfg in (("default", FitConfig()), ("fixed", FIXED)):
        prep = prepare_capture(cap, cfg, moments=moments)
        out[name], preps[name] = prep.problems, prep
    c0 = prep.problems[0].crops[0]
    size = (c0.shape[1], c0.shape[0])
    # The true path of each detected dot: the synthetic dot nearest to its left centroid.
    true_paths = []
    for t in prep.targets:
        d = [np.linalg.norm(np.asarray(s["left_px"]) - t.left.centroid) for s in truth["targets"]]
        k = int(np.argmin(d))
        true_paths.append(np.array([m["D_mm"] for m in truth["targets"][k]["moments"]]))
    return true_paths, out, prep.sizes.substeps, size, preps["default"]


# ----------------------------------------------------------------------------- NumPy port
class NumpyModel:
    """The fixed-model residuals in NumPy: the peer a scipy user would write.

    Same rays (the crops' precomputed dirs, ∂/∂u, ∂/∂v), same ray–plane intersection, same
    box coverage (trapezoid CDF of the straight-edge approximation), same exposure
    integration and photometry, vectorised over sub-samples and pixels.
    """

    def __init__(self, p: FitProblem):
        a = lambda x: np.asarray(x, dtype=float)  # noqa: E731
        self.K, self.Kr = p.cD0.shape[0], p.cr0.shape[0]
        self.BD, self.Br, self.rz = a(p.path.basis_D), a(p.path.basis_r), a(p.path.rz)
        self.BDs, self.Brs, self.rzs = (
            a(p.path.sub_basis_D),
            a(p.path.sub_basis_r),
            a(p.path.sub_rz),
        )
        self.scale_D, self.sigma = float(p.scale_D), a(p.sigma)
        self.radius = float(p.target.radius_mm)
        self.obs = [a(o) for o in p.observed]
        self.n_pixels = sum(o.size for o in self.obs)
        self.wt = [a(w) for w in p.weight]
        # Rays as (S, H, W, 3) with S the pixel supersamples.
        self.rays = [
            tuple(np.moveaxis(a(x), 2, 0) for x in (c.dirs, c.du, c.dv))
            + (np.moveaxis(np.asarray(c.ok), 2, 0), a(c.origin))
            for c in p.crops
        ]

    @staticmethod
    def euler(r: np.ndarray) -> np.ndarray:
        """(M, 3) → (M, 3, 3), R = Rz · Ry · Rx (docs/formats.md)."""
        cx, sx = np.cos(r[:, 0]), np.sin(r[:, 0])
        cy, sy = np.cos(r[:, 1]), np.sin(r[:, 1])
        cz, sz = np.cos(r[:, 2]), np.sin(r[:, 2])
        return np.stack(
            [
                np.stack([cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx], -1),
                np.stack([sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx], -1),
                np.stack([-sy, cy * sx, cy * cx], -1),
            ],
            -2,
        )

    def coverage(self, cam: int, r_sub: np.ndarray, D_sub: np.ndarray) -> np.ndarray:
        """Mean box coverage (H, W) over the sub-sample poses (M, 3)."""
        dirs, du, dv, ok, origin = self.rays[cam]
        Rm = self.euler(r_sub)  # (M, 3, 3)
        o = np.einsum("mij,mi->mj", Rm, origin - D_sub)  # Rᵀ (C − D), (M, 3)

        def rt(v):  # Rᵀ v for v (S, H, W, 3) → (M, S, H, W, 3), one BLAS product
            return np.matmul(v.reshape(1, -1, 3), Rm).reshape((len(Rm),) + v.shape)

        e, eu, ev = rt(dirs), rt(du), rt(dv)
        ez = e[..., 2]
        good = np.abs(ez) > 1e-9
        k = 1.0 / np.where(good, ez, 1.0)
        s = -o[:, 2, None, None, None] * k
        valid = good & (s > 0) & ok[None]
        s = np.where(valid, s, 0.0)
        px = o[:, 0, None, None, None] + s * e[..., 0]
        py = o[:, 1, None, None, None] + s * e[..., 1]
        wu, wv = eu[..., 2] * k, ev[..., 2] * k
        pux, puy = s * (eu[..., 0] - e[..., 0] * wu), s * (eu[..., 1] - e[..., 1] * wu)
        pvx, pvy = s * (ev[..., 0] - e[..., 0] * wv), s * (ev[..., 1] - e[..., 1] * wv)
        rho = np.sqrt(px * px + py * py)
        A = px * pux + py * puy
        B = px * pvx + py * pvy
        G2 = A * A + B * B
        ok_g = G2 > 0
        ig = 1.0 / np.sqrt(np.where(ok_g, G2, 1.0))
        # Distance inside the edge in pixels, less the edge's mean curvature over the pixel
        # footprint (|Pᵀ t|² / 24R over |∇ sd|, as render's box edge).
        Cu, Cv = px * puy - py * pux, px * pvy - py * pvx
        inv_rho = np.where(rho > 0, 1.0 / np.where(rho > 0, rho, 1.0), 0.0)
        x = (self.radius - rho) * rho * ig - (Cu * Cu + Cv * Cv) * ig * inv_rho / (
            24.0 * self.radius
        )
        a, b = np.abs(A) * ig, np.abs(B) * ig
        hi, lo = np.maximum(a, b), np.maximum(np.minimum(a, b), 1e-3)
        y = -np.abs(x)
        z1 = np.maximum(y + 0.5 * (hi + lo), 0.0)
        z2 = np.maximum(y + 0.5 * (hi - lo), 0.0)
        g = (z1 * z1 - z2 * z2) / (2.0 * hi * lo)
        cov = np.clip(np.where(x > 0, 1.0 - g, g), 0.0, 1.0)
        cov = np.where(valid & ok_g, cov, 0.0)
        return cov.mean(axis=(0, 1))

    def poses(self, z: np.ndarray, sub: bool = False):
        """(r, D, photometry) at the moments, or with `sub` at the sub-sample times (the
        path evaluated there, as `PathModel.sub_poses` does)."""
        K, Kr = self.K, self.Kr
        cD = z[: 3 * K].reshape(K, 3) * self.scale_D
        cr = z[3 * K : 3 * K + 2 * Kr].reshape(Kr, 2) * _SCALE_R
        # Background, contrast and the PSF variance, which the fixed problem holds at 0
        # (FIXED's psf="none"): the port has no PSF and never reads it.
        ph = z[3 * K + 2 * Kr :].reshape(2, 3) * self.sigma[:, None] * np.array([1.0, 10.0, 0.0])
        BD, Br, rz = (self.BDs, self.Brs, self.rzs) if sub else (self.BD, self.Br, self.rz)
        return np.concatenate([Br @ cr, rz[:, None]], axis=1), BD @ cD, ph

    def residuals(self, z: np.ndarray) -> np.ndarray:
        r_sub, D_sub, ph = self.poses(z, sub=True)
        out = []
        for c in range(2):
            model = ph[c, 0] + ph[c, 1] * self.coverage(c, r_sub, D_sub)
            out.append(((self.obs[c] - model) * self.wt[c]).ravel())
        return np.concatenate(out)


# ----------------------------------------------------------------------------- runs
def cli_runs(folder: Path, cache: Path) -> dict:
    """`jaxblur fit` as a user runs it, each a fresh process: with an empty compile cache
    (first_run_s), then again with the cache that run filled (cached_run_s); wall times."""
    env = dict(os.environ, JAXBLUR_CACHE_DIR=str(cache))
    out = {}
    for key in ("first_run_s", "cached_run_s"):
        t0 = time.perf_counter()
        p = subprocess.run(
            [sys.executable, "-m", "jaxblur", "fit", str(folder), "--out",
             str(folder / f"{key}.json"), "-q"],
            capture_output=True, text=True, env=env,
        )  # fmt: skip
        out[key] = time.perf_counter() - t0
        if p.returncode not in (0, 1):
            raise RuntimeError(f"jaxblur fit failed ({p.returncode}): {p.stderr[-2000:]}")
    return out


def dot_set(folder: Path, blurs, seeds) -> dict:
    """Table 1's captures (one canonical dot each, at each blur and seed): each fitted
    twice in this process; the second fit's `seconds` is the dot's time after compilation.
    compile_count: the XLA compilations of the first capture's fit; compile_count_second:
    those of a second capture at the same blur (another seed: a capture of the same kind)."""
    from jaxblur import Settings, compile_count, fit_capture

    times, compiles = [], {}
    for blur in blurs:
        for seed in seeds:
            cap_dir = folder / f"b{blur:g}_s{seed}"
            synthesize(cap_dir, seed=seed, blur_px=blur, n_targets=1)
            cap = load_capture(cap_dir)
            c0 = compile_count()
            fit_capture(cap, Settings())
            compiles[(blur, seed)] = compile_count() - c0
            fitted, _ = fit_capture(cap, Settings())
            times += [float(f.seconds) for f in fitted]
    first = (blurs[0], seeds[0])
    second = (blurs[0], seeds[1]) if len(seeds) > 1 else None
    return {
        "median_s_per_dot": float(np.median(times)),
        "dots_timed": len(times),
        "compile_count": compiles[first],
        "compile_count_second": None if second is None else compiles[second],
        "compile_counts": {f"{b:g}px seed {s}": n for (b, s), n in compiles.items()},
    }


# ----------------------------------------------------------------------------- timing
def _timed(f, *args):
    t0 = time.perf_counter()
    out = jax.block_until_ready(f(*args))
    return out, time.perf_counter() - t0


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--blur", type=float, default=15.0)
    ap.add_argument("--moments", type=int, default=16)
    ap.add_argument("--targets", type=int, default=3, help="dots in the capture")
    ap.add_argument("--fit-dots", type=int, default=None, help="dots fitted (default: all)")
    ap.add_argument("--scipy-max-nfev", type=int, default=None, help="cap scipy's iterations")
    ap.add_argument("--quick", action="store_true", help="1 dot fitted, 6 px, 8 moments, capped")
    ap.add_argument(
        "--runs",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="also time `jaxblur fit` in fresh processes, and Table 1's dot set "
        "(default: on, off with --quick)",
    )
    ap.add_argument("--set-seeds", type=int, default=3, help="seeds per blur of the dot set")
    args = ap.parse_args(argv)
    if args.runs is None:
        args.runs = not args.quick
    if args.quick:
        # The scene of tests/test_fit.py (its second dot only sets the common crop size), so
        # that in a test session the default fits are already compiled.
        args.seed, args.blur, args.moments, args.targets, args.fit_dots = 1, 6.0, 8, 2, 1
        args.scipy_max_nfev = args.scipy_max_nfev or 3

    if jax.config.jax_compilation_cache_dir:
        # The bench never turns it on (`jaxblur.enable_compile_cache`); JAX's own setting
        # (JAX_COMPILATION_CACHE_DIR) would make compile_s a load from disk.
        print(
            "WARNING: JAX's persistent compilation cache is on "
            f"({jax.config.jax_compilation_cache_dir}): compile_s may be loads from it"
        )
    runs_figures = {}
    with tempfile.TemporaryDirectory() as tmp:
        truths, probs, S, size, prep = canonical_problems(
            Path(tmp) / "cap", args.seed, args.blur, args.moments, args.targets
        )
        if args.runs:
            # Before anything here compiles: the runs are separate processes anyway.
            runs_figures.update(cli_runs(Path(tmp) / "cap", Path(tmp) / "cache"))
            print(
                f"jaxblur fit, a fresh process: {runs_figures['first_run_s']:.1f} s with an "
                f"empty compile cache, {runs_figures['cached_run_s']:.1f} s with it warm"
            )
    k = len(truths) if args.fit_dots is None else min(args.fit_dots, len(truths))
    truths = truths[:k]
    probs = {name: ps[:k] for name, ps in probs.items()}
    print(
        f"canonical problem: {k} dot(s) fitted, {args.blur} px blur, {args.moments} moments × "
        f"{S} substeps, crops {size[0]}×{size[1]} px, {jax.device_count()} "
        f"{jax.default_backend()} device(s)"
    )

    # The port is the same model: compare it with render.mean_coverage at the start.
    p0 = probs["fixed"][0]
    port = NumpyModel(p0)
    Rz = np.asarray(jax.jit(euler_to_matrix)(jnp.asarray(np.asarray(p0.r0))))
    assert np.allclose(port.euler(np.asarray(p0.r0)), Rz, atol=1e-14)
    z0 = initial_params(p0)
    model_gap = float(
        np.max(
            np.abs(port.residuals(np.asarray(z0)) - np.asarray(residuals(z0, p0))[: port.n_pixels])
        )
    )
    if not model_gap < 1e-8:
        print(f"WARNING: the NumPy port differs from render's model by {model_gap:.2e}: update it")

    rows: dict[str, dict] = {}

    def record(name, runs, compile_s, steps_of, D_of, **extra):
        """Per-dot time after compilation, compile time, median steps, mean path error."""
        times = [t for _, t in runs]
        errs = [
            path_error(np.asarray(D_of(r)), Dt) for (r, _), Dt in zip(runs, truths, strict=True)
        ]
        rows[name] = {
            "fit_s": float(np.mean(times)),
            "compile_s": None if compile_s is None else float(max(compile_s, 0.0)),
            "median_steps": float(np.median([steps_of(r) for r, _ in runs])),
            "error_mm": float(np.mean(errs)),
            **extra,
        }

    # The headline: what `jaxblur fit` runs for each dot, the default fit from its default
    # starts (`search.fit_dots`, steps summed over the starts and monocular fits),
    # the starts in `default_workers()` threads as `jaxblur fit` runs them; and the same
    # one start after another (workers=1), for the ratio.
    def pipeline_fit(k, workers=None):
        steps = []

        def run(ps, plan, best=None):
            best = [None] * len(ps) if best is None else best
            out = [solve(p, plan=plan, best=b) for p, b in zip(ps, best, strict=True)]
            # A continued fit's steps include those of the fit it continued.
            steps.extend(
                int(r.steps) - int(b.steps if b else 0) for r, b in zip(out, best, strict=True)
            )
            return out

        (res,) = fit_dots(prep, [k], run, SearchSettings(workers=workers))
        return dataclasses.replace(res, steps=sum(steps))

    _, first = _timed(pipeline_fit, 0)
    runs = [_timed(pipeline_fit, j) for j in range(k)]
    record("fit_capture (default)", runs, first - runs[0][1], lambda r: int(r.steps), lambda r: r.D)
    runs = [_timed(pipeline_fit, j, 1) for j in range(k)]
    record("fit_capture, 1 worker", runs, None, lambda r: int(r.steps), lambda r: r.D)

    # One start: search.solve with the default config; and jaxopt through the same `solve`
    # (same config, same staging, same uncertainty step).
    for name, cfg in (
        ("solve (default)", FitConfig()),
        ("solve, jaxopt", FitConfig(solver="jaxopt")),
    ):
        _, first = _timed(solve, probs["default"][0], cfg)
        runs = [_timed(solve, p, cfg) for p in probs["default"]]
        # In a warm process (the test suite) `first` is no compilation: compile_s ≈ 0.
        record(name, runs, first - runs[0][1], lambda r: int(r.steps), lambda r: r.D)
        if name == "solve (default)":
            crlb = float(np.mean([float(r.crlb_mm) for r, _ in runs]))

    # The fixed problem (one LM solve, no uncertainty step), three ways.
    for name, cfg in (
        ("LM, block custom_jvp", FIXED),
        ("LM, generic jvp", dataclasses.replace(FIXED, jacobian="generic")),
    ):
        _, first = _timed(solve, probs["fixed"][0], cfg)
        runs = [_timed(solve, p, cfg) for p in probs["fixed"]]
        record(name, runs, first - runs[0][1], lambda r: int(r.steps), lambda r: r.D)
    runs = []
    for p in probs["fixed"]:
        m = NumpyModel(p)
        t0 = time.perf_counter()
        sol = scipy.optimize.least_squares(
            m.residuals,
            np.asarray(initial_params(p)),
            jac="2-point",
            method="trf",
            x_scale="jac",
            ftol=1e-10,
            xtol=1e-10,
            gtol=1e-10,
            max_nfev=args.scipy_max_nfev,
        )
        runs.append(((sol, m.poses(sol.x)[1]), time.perf_counter() - t0))
    record(
        "scipy trf, NumPy port",
        runs,
        None,
        lambda r: int(r[0].nfev),
        lambda r: r[1],
        converged=all(r[0].status > 0 for r, _ in runs),
    )

    print(f"{'method':24} {'fit s/dot':>10} {'compile s':>10} {'steps':>6} {'error mm':>9}")
    for name, r in rows.items():
        c = "-" if r["compile_s"] is None else f"{r['compile_s']:.1f}"
        print(
            f"{name:24} {r['fit_s']:>10.3f} {c:>10} {r['median_steps']:>6.0f} {r['error_mm']:>9.4f}"
        )
    print(
        f"CRLB-predicted error {crlb:.4f} mm; NumPy port vs JAX model {model_gap:.1e} "
        "(whitened residuals); scipy's steps are its iterations"
        + ("" if rows["scipy trf, NumPy port"]["converged"] else " (capped: not converged)")
    )
    head, block = rows["solve (default)"], rows["LM, block custom_jvp"]["fit_s"]
    multi = rows["fit_capture (default)"]
    figures = {
        "fit_s_per_target": multi["fit_s"],
        "compile_s": multi["compile_s"],
        "median_steps": head["median_steps"],
        "single_start_s_per_target": head["fit_s"],
        "multistart_median_steps": multi["median_steps"],
        "workers": default_workers(),
        "vs_one_worker": rows["fit_capture, 1 worker"]["fit_s"] / multi["fit_s"],
        "vs_scipy": rows["scipy trf, NumPy port"]["fit_s"] / block,
        "vs_generic": rows["LM, generic jvp"]["fit_s"] / block,
        "vs_jaxopt": rows["solve, jaxopt"]["fit_s"] / head["fit_s"],
        "crlb_mm": crlb,
        "port_gap": model_gap,
        "methods": rows,
        "setup": {
            "dots": k,
            "blur_px": args.blur,
            "moments": args.moments,
            "substeps": S,
            "crop": list(size),
            "scipy_max_nfev": args.scipy_max_nfev,
            "backend": jax.default_backend(),
        },
    }
    if args.runs:
        with tempfile.TemporaryDirectory() as tmp:
            runs_figures.update(dot_set(Path(tmp), (3.0, 10.0, 30.0), tuple(range(args.set_seeds))))
        print(
            f"Table 1's dots: median {runs_figures['median_s_per_dot']:.3f} s a dot after "
            f"compilation ({runs_figures['dots_timed']} dots); compilations: "
            f"{runs_figures['compile_count']} for the first capture, "
            f"{runs_figures['compile_count_second']} for a second of the same kind"
        )
    figures.update(runs_figures)
    figures["machine"] = f"{os.cpu_count()} CPU cores, {jax.default_backend()}"
    print(json.dumps(figures))
    return figures


if __name__ == "__main__":
    main()
