"""Convergence factor against the relaxation factor ω, measured and in theory (paper §2).

On the 2D Poisson model problem (5-point Laplacian on an m×m interior grid, h = 1/(m + 1)):
Jacobi has spectral radius cos(πh), Gauss–Seidel cos²(πh), and SOR is best at
ω_opt = 2/(1 + sin πh) with ρ = ω_opt − 1 (Young). SIRT (eq. 11) applied to the same matrix
is Jacobi on AᵀA; its radius max|1 − ωμ| over the spectrum μ of D⁻¹AᵀA comes from numpy.

Each method's 64 relaxation factors run as one vmapped call; the script also times that call
against a Python loop over the factors (same compiled kernel) and prints the ratios.

The deblur problem (issue 5): SIRT on the SMP blur operator of a canonical-scenario crop
(64×64, 16 moments; 32×32 with ``--quick``), 32 factors at once with the factor axis last
(``deblur.sirt_deblur(..., omega=<1-D array>)``), timed (min of repeats, wall and CPU) against
``jax.vmap`` and a Python loop over the factors; its convergence factor against ω is plotted
with the bound 2/λ_max(D⁻¹RᵀR) marked (``deblur_sirt.png``).

Measured factors use A x = 0 from a random x0: the error is x itself and decays geometrically
down to underflow instead of stalling at round-off, so the late window [K/2, K] sees the
asymptotic rate.

    python experiments/relaxation_sweep.py [--quick] [--out DIR]

The last printed line is a JSON object of the key figures.
"""

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxblur import Camera, deblur, relax
from jaxblur.render import make_ray_grid, moment_times


def poisson_2d(m: int) -> np.ndarray:
    """The 5-point Laplacian (4 on the diagonal, −1 to the neighbours) on an m×m grid."""
    t = 2 * np.eye(m) - np.eye(m, k=1) - np.eye(m, k=-1)
    return np.kron(t, np.eye(m)) + np.kron(np.eye(m), t)


def young_rho(w: np.ndarray, mu: float) -> np.ndarray:
    """ρ(L_ω) for a consistently ordered matrix whose Jacobi radius is mu."""
    w = np.asarray(w, float)
    disc = np.maximum(w**2 * mu**2 - 4 * (w - 1), 0)
    below = ((w * mu + np.sqrt(disc)) / 2) ** 2
    return np.where(w >= 2 / (1 + np.sqrt(1 - mu**2)), np.abs(w - 1), below)


def _factor(history: np.ndarray, k1: int, k2: int) -> np.ndarray:
    h = np.asarray(history)
    with np.errstate(divide="ignore", invalid="ignore"):
        return (h[..., k2 - 1] / h[..., k1 - 1]) ** (1 / (k2 - k1))


def _best_time(fn, *args, repeats: int = 3) -> float:
    jax.block_until_ready(fn(*args))  # compile
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return best


def _time_vmap_vs_loop(kernel, ws: jnp.ndarray, steps: int) -> dict:
    one = jax.jit(kernel)
    batched = jax.jit(jax.vmap(kernel))
    t_vmap = _best_time(batched, ws)

    def loop(ws):
        return [one(w) for w in ws]

    t_loop = _best_time(loop, list(ws))
    return {
        "vmap_s_per_sweep": t_vmap / steps,
        "loop_s_per_sweep": t_loop / steps,
        "loop_over_vmap": t_loop / t_vmap,
    }


def deblur_problem(side: int, moments: int = 16):
    """A canonical-scenario crop (f = 2500 px, k1 = −0.12, dot plane at 1000 mm) blurred by
    ≈ 12 px along a tilted arc, and its SMP operator on a texture of ≈ 1 texel per pixel."""
    K = np.array([[2500.0, 0, 959.5], [0, 2500.0, 539.5], [0, 0, 1]])
    cam = Camera.from_opencv(K, [-0.12, 0.05, 1e-4, 1e-4, 0.0])
    D0 = np.array([0.0, 0.0, 1000.0])
    uc = np.asarray(cam.project(jnp.asarray(D0)))
    crop = make_ray_grid(cam, int(uc[0]) - side // 2, int(uc[1]) - side // 2, side, side)
    t = moment_times(moments) - 0.5
    D = jnp.asarray(D0 + np.outer(t, [5.0, 1.5, 0.0]) + np.outer(t**2, [0.0, 2.0, 0.0]))
    r = jnp.asarray(np.outer(t, [0.02, 0.01, 0.0]))
    grid = deblur.TextureGrid.centred(side * 0.4 / 2, side)  # 0.4 mm ≈ one pixel at 1 m
    return deblur.smp_operator(crop, r, D, grid)


def _time(fn, *args, repeats: int) -> tuple[float, float]:
    """Min wall and min CPU (process) seconds of ``fn(*args)`` over ``repeats`` calls, after
    one call that compiles. The CPU time counts every thread of this process."""
    jax.block_until_ready(fn(*args))
    wall, cpu = np.inf, np.inf
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        jax.block_until_ready(fn(*args))
        wall, cpu = min(wall, time.perf_counter() - t0), min(cpu, time.process_time() - c0)
    return wall, cpu


def _deblur_section(side, iters, n_factors, out_dir, plt, repeats):
    op = deblur_problem(side)
    # λ_max(D⁻¹RᵀR) by power iteration: SIRT (eq. 11) converges only for ω < 2/λ_max, which
    # for a blur of L texels is about 2/L, far inside (0, 2). The factors span 0–1.2× that.
    v = jnp.ones(op.in_shape)
    for _ in range(100):
        v = op.transpose(op(v)) / op.col_sq
        lam = float(jnp.linalg.norm(v))
        v = v / lam
    bound = 2 / lam
    ws = jnp.linspace(0.04, 1.2, n_factors) * bound
    yy, xx = np.mgrid[0:side, 0:side] / side
    truth = jnp.asarray(0.5 + 0.4 * np.sin(7 * xx) * np.cos(5 * yy) + 0.1 * (xx > 0.5))
    blurred = op(truth)

    def one(w):
        return deblur.sirt_deblur(op, blurred, omega=w, max_steps=iters)

    # All factors in one solve, factor axis last (a 1-D omega); the same solves as jax.vmap.
    batched = jax.jit(lambda ws: deblur.sirt_deblur(op, blurred, omega=ws, max_steps=iters))
    out = batched(ws)
    hist = np.asarray(out.stats["residual_norms"]) / float(jnp.linalg.norm(blurred))
    err = np.asarray(jnp.linalg.norm((out.value - truth).reshape(len(ws), -1), axis=1))
    err = err / float(jnp.linalg.norm(truth))

    t_fact, cpu_fact = _time(batched, ws, repeats=repeats)
    t_vmap, cpu_vmap = _time(jax.jit(jax.vmap(one)), ws, repeats=1)
    single = jax.jit(one)
    t_loop, cpu_loop = _time(lambda ws: [single(w) for w in ws], list(ws), repeats=1)

    # Convergence factor per sweep of the data residual, over the second half of the sweeps.
    # Above the bound the top eigenmode of D⁻¹RᵀR grows as |1 − ω λ_max| per sweep and soon
    # dominates, so there the measured factor should follow that line.
    w_np = np.asarray(ws)
    rho = _factor(hist, iters // 2, iters)
    rho_top = np.abs(1 - w_np * lam)
    above = w_np > 1.05 * bound
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(11, 4.5))
    ax0.plot(w_np, rho, "o", ms=3, label=f"measured (sweeps {iters // 2}–{iters})")
    ax0.plot(w_np, rho_top, "-", lw=1, label="|1 − ω λ_max|: top mode, a lower bound")
    ax0.axhline(1.0, color="0.6", lw=0.8)
    ax0.axvline(bound, color="k", ls="--", lw=1)
    ax0.annotate(f"2/λ_max = {bound:.3f} ", (bound, 0.3), ha="right")
    ax0.set(xlabel="relaxation factor ω", ylabel="convergence factor per sweep", ylim=(0, 1.6))
    ax0.set_title("SIRT (eq. 11) on the deblur problem")
    ax0.legend(fontsize=8, loc="lower left")
    ax1.semilogy(w_np, hist[:, -1], "o-", ms=3, label=f"data residual after {iters} sweeps")
    ax1.semilogy(w_np, err, "s-", ms=3, label="image error vs truth")
    ax1.axvline(bound, color="k", ls="--", lw=1)
    ax1.set(xlabel="relaxation factor ω", ylabel="relative norm", ylim=(1e-4, 1e2))
    ax1.set_title(f"{side}×{side} crop, SMP operator, {len(ws)} factors")
    ax1.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out_dir / "deblur_sirt.png", dpi=120)
    plt.close(fig)
    finite = np.isfinite(hist[:, -1])
    best = int(np.nanargmin(np.where(finite, hist[:, -1], np.nan)))
    return {
        "crop": side,
        "sweeps": iters,
        "factors": len(ws),
        "lambda_max": lam,
        "omega_bound_2_over_lambda_max": bound,
        "best_omega_on_grid": float(w_np[best]),
        "best_rel_residual": float(hist[best, -1]),
        "best_rel_image_error": float(err[best]),
        "diverged_factors": int(np.sum(~(out.result == relax.RESULTS.successful))),
        "convergence_factor": rho.tolist(),
        "max_factor_below_bound": float(np.max(rho[w_np < 0.95 * bound])),
        "min_factor_above_bound": float(np.min(rho[above])) if above.any() else None,
        "max_rel_err_vs_top_mode_above_bound": (
            float(np.max(np.abs(rho[above] / rho_top[above] - 1))) if above.any() else None
        ),
        "repeats": repeats,
        "batched_wall_s": t_fact,
        "batched_cpu_s": cpu_fact,
        "vmap_wall_s": t_vmap,
        "vmap_cpu_s": cpu_vmap,
        "loop_wall_s": t_loop,
        "loop_cpu_s": cpu_loop,
        "loop_over_batched": t_loop / t_fact,
        "loop_over_batched_cpu": cpu_loop / cpu_fact,
    }


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small grid, few sweeps")
    parser.add_argument("--out", type=Path, default=Path("out/relaxation_sweep"))
    args = parser.parse_args(argv)
    m, steps = (8, 120) if args.quick else (16, 400)
    args.out.mkdir(parents=True, exist_ok=True)

    h = 1 / (m + 1)
    rho_j = np.cos(np.pi * h)
    w_opt = 2 / (1 + np.sin(np.pi * h))
    A = jnp.asarray(poisson_2d(m))
    n = A.shape[0]
    x0 = jnp.asarray(np.random.default_rng(0).normal(size=n))
    zero = jnp.zeros(n)
    ws = jnp.linspace(0.03, 1.97, 64)
    k1, k2 = steps // 2, steps

    # theory
    Anp = np.asarray(A)
    w_np = np.asarray(ws)
    jac_theory = np.maximum(np.abs(1 - w_np * (1 - rho_j)), np.abs(1 - w_np * (1 + rho_j)))
    sor_theory = young_rho(w_np, rho_j)
    AtA = Anp.T @ Anp
    dn = np.diag(AtA)
    mu = np.linalg.eigvalsh(AtA / np.sqrt(np.outer(dn, dn)))  # spectrum of D⁻¹AᵀA
    sirt_theory = np.abs(1 - np.outer(w_np, mu)).max(axis=1)
    sirt_w_opt = 2 / (mu.min() + mu.max())
    sirt_rho_opt = (mu.max() - mu.min()) / (mu.max() + mu.min())

    def history(solve, w_special, key="residual_norms"):
        """Histories for the 64 grid factors plus one special factor (the optimum), last."""

        def one(w):
            return solve(w).stats[key]

        return np.asarray(jax.jit(jax.vmap(one))(jnp.append(ws, w_special)))

    runs = {
        "Jacobi": history(
            lambda w: relax.jacobi(A, zero, omega=w, x0=x0, max_steps=steps, record_residuals=True),
            1.0,
        ),
        "SOR": history(
            lambda w: relax.sor(A, zero, omega=w, x0=x0, max_steps=steps, record_residuals=True),
            w_opt,
        ),
        "SIRT": history(
            lambda w: relax.sirt(A, zero, omega=w, x0=x0, max_steps=steps, record_residuals=True),
            sirt_w_opt,
            key="normal_residual_norms",
        ),
    }
    measured = {k: _factor(v, k1, k2) for k, v in runs.items()}

    # Gauss–Seidel is SOR at ω = 1
    gs = relax.gauss_seidel(A, zero, x0=x0, max_steps=steps, record_residuals=True)
    gs_measured = float(_factor(np.asarray(gs.stats["residual_norms"]), k1, k2))

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for (name, theory), colour in zip(
        [("Jacobi", jac_theory), ("SOR", sor_theory), ("SIRT", sirt_theory)],
        ["tab:blue", "tab:red", "tab:green"],
        strict=True,
    ):
        ax.plot(w_np, measured[name][:-1], "o", ms=3, color=colour, label=f"{name} measured")
        ax.plot(w_np, theory, "-", lw=1, color=colour, alpha=0.7, label=f"{name} theory")
    ax.plot([1.0], [gs_measured], "ks", label="Gauss–Seidel (SOR ω=1)")
    ax.axvline(w_opt, color="tab:red", ls="--", lw=1)
    ax.annotate(f"ω_opt = {w_opt:.3f}", (w_opt, 0.05), color="tab:red", ha="right")
    ax.axvline(sirt_w_opt, color="tab:green", ls=":", lw=1)
    ax.set(
        xlabel="relaxation factor ω",
        ylabel="convergence factor per sweep",
        ylim=(0, 1.2),
        title=f"2D Poisson {m}×{m}: measured (sweeps {k1}–{k2}) vs theory",
    )
    ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    fig.savefig(args.out / "convergence_factor.png", dpi=120)
    plt.close(fig)

    # timing: 64 factors in one vmapped call vs a Python loop over the same jitted kernel
    b = jnp.ones(n)
    t_steps = 50 if args.quick else 100
    timing = {
        "Jacobi": _time_vmap_vs_loop(
            lambda w: relax.jacobi(A, b, omega=w, max_steps=t_steps).value, ws, t_steps
        ),
        "SOR": _time_vmap_vs_loop(
            lambda w: relax.sor(A, b, omega=w, max_steps=t_steps).value, ws, t_steps
        ),
        "SIRT": _time_vmap_vs_loop(
            lambda w: relax.sirt(A, b, omega=w, max_steps=t_steps).value, ws, t_steps
        ),
    }
    for name, t in timing.items():
        print(
            f"{name:7s} 64 factors: vmap {t['vmap_s_per_sweep'] * 1e6:8.1f} µs/sweep, "
            f"loop {t['loop_s_per_sweep'] * 1e6:8.1f} µs/sweep, "
            f"loop/vmap = {t['loop_over_vmap']:.1f}"
        )

    side, iters = (32, 50) if args.quick else (64, 100)
    d = _deblur_section(side, iters, 32, args.out, plt, repeats=2 if args.quick else 5)
    print(
        f"SIRT deblur {side}×{side}, {iters} sweeps, 32 factors at once: "
        f"{d['batched_wall_s']:.3f} s wall, {d['batched_cpu_s']:.3f} s CPU "
        f"(min of {d['repeats']}); jax.vmap {d['vmap_wall_s']:.2f} s wall "
        f"({d['vmap_cpu_s']:.2f} s CPU); Python loop over factors {d['loop_wall_s']:.2f} s wall "
        f"({d['loop_cpu_s']:.2f} s CPU): loop/batched = {d['loop_over_batched']:.1f} wall, "
        f"{d['loop_over_batched_cpu']:.1f} CPU; converges for ω < "
        f"{d['omega_bound_2_over_lambda_max']:.4f} = 2/λ_max"
    )

    best = int(np.nanargmin(measured["SOR"][:-1]))
    figures = {
        "grid": m,
        "n": n,
        "sweeps": steps,
        "rho_jacobi": {"theory": rho_j, "measured": float(measured["Jacobi"][-1])},
        "rho_gauss_seidel": {"theory": rho_j**2, "measured": gs_measured},
        "omega_opt_sor": {"theory": w_opt, "best_on_grid": float(w_np[best])},
        "rho_sor_at_omega_opt": {"theory": w_opt - 1, "measured": float(measured["SOR"][-1])},
        "sirt": {
            "omega_opt_theory": float(sirt_w_opt),
            "rho_opt_theory": float(sirt_rho_opt),
            "rho_opt_measured": float(measured["SIRT"][-1]),
            "max_rel_err_vs_theory": float(
                np.nanmax(np.abs(measured["SIRT"][:-1] / sirt_theory - 1)[sirt_theory < 1])
            ),
        },
        "sor_max_rel_err_vs_theory": float(
            np.nanmax(np.abs(measured["SOR"][:-1] / sor_theory - 1))
        ),
        "timing": timing,
        "deblur": d,
        "plot": str(args.out / "convergence_factor.png"),
    }
    print(
        f"Jacobi rho {figures['rho_jacobi']['measured']:.5f} (theory {rho_j:.5f}); "
        f"GS {gs_measured:.5f} ({rho_j**2:.5f}); SOR at w_opt={w_opt:.4f}: "
        f"{figures['rho_sor_at_omega_opt']['measured']:.5f} ({w_opt - 1:.5f})"
    )
    (args.out / "figures.json").write_text(json.dumps(figures, indent=2))
    print(json.dumps(figures))
    return figures


if __name__ == "__main__":
    main()
