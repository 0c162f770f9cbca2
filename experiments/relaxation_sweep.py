"""Convergence factor against the relaxation factor ω, measured and in theory (paper §2).

On the 2D Poisson model problem (5-point Laplacian on an m×m interior grid, h = 1/(m + 1)):
Jacobi has spectral radius cos(πh), Gauss–Seidel cos²(πh), and SOR is best at
ω_opt = 2/(1 + sin πh) with ρ = ω_opt − 1 (Young). SIRT (eq. 11) applied to the same matrix
is Jacobi on AᵀA; its radius max|1 − ωμ| over the spectrum μ of D⁻¹AᵀA comes from numpy.

Each method's 64 relaxation factors run as one vmapped call; the script also times that call
against a Python loop over the factors (same compiled kernel) and prints the ratios.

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
from jaxblur.render import make_crop, moment_times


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
    crop = make_crop(cam, int(uc[0]) - side // 2, int(uc[1]) - side // 2, side, side)
    t = moment_times(moments) - 0.5
    D = jnp.asarray(D0 + np.outer(t, [5.0, 1.5, 0.0]) + np.outer(t**2, [0.0, 2.0, 0.0]))
    r = jnp.asarray(np.outer(t, [0.02, 0.01, 0.0]))
    grid = deblur.TextureGrid.centred(side * 0.4 / 2, side)  # 0.4 mm ≈ one pixel at 1 m
    return deblur.smp_operator(crop, r, D, grid)


def _deblur_section(side, iters, n_factors, out_dir, plt):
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

    batched = jax.jit(jax.vmap(one))
    out = batched(ws)
    hist = np.asarray(out.stats["residual_norms"]) / float(jnp.linalg.norm(blurred))
    err = np.asarray(jnp.linalg.norm((out.value - truth).reshape(len(ws), -1), axis=1))
    err = err / float(jnp.linalg.norm(truth))

    t_cpu0, t0 = time.process_time(), time.perf_counter()
    jax.block_until_ready(batched(ws))
    t_vmap, cpu_vmap = time.perf_counter() - t0, time.process_time() - t_cpu0
    single = jax.jit(one)
    jax.block_until_ready(single(ws[0]))
    t0 = time.perf_counter()
    jax.block_until_ready([single(w) for w in ws])
    t_loop = time.perf_counter() - t0

    fig, ax = plt.subplots(figsize=(7, 4.5))
    w_np = np.asarray(ws)
    ax.semilogy(w_np, hist[:, -1], "o-", ms=3, label=f"data residual after {iters} sweeps")
    ax.semilogy(w_np, err, "s-", ms=3, label="image error vs truth")
    ax.axvline(bound, color="k", ls="--", lw=1)
    ax.annotate(f"2/λ_max = {bound:.3f} ", (bound, 3e-4), ha="right")
    ax.set(xlabel="relaxation factor ω", ylabel="relative norm", ylim=(1e-4, 1e2))
    ax.set_title(f"SIRT deblur (eq. 11), {side}×{side} crop, SMP operator")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out_dir / "deblur_sirt.png", dpi=120)
    plt.close(fig)
    finite = np.isfinite(hist[:, -1])
    best = int(np.nanargmin(np.where(finite, hist[:, -1], np.nan)))
    return {
        "crop": side,
        "sweeps": iters,
        "factors": len(ws),
        "omega_bound_2_over_lambda_max": bound,
        "best_omega_on_grid": float(w_np[best]),
        "best_rel_residual": float(hist[best, -1]),
        "best_rel_image_error": float(err[best]),
        "diverged_factors": int(np.sum(~(out.result == relax.RESULTS.successful))),
        "vmap_wall_s": t_vmap,
        "vmap_cpu_s": cpu_vmap,
        "loop_wall_s": t_loop,
        "loop_over_vmap": t_loop / t_vmap,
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
    deblur_figures = _deblur_section(side, iters, 32, args.out, plt)
    print(
        f"SIRT deblur {side}×{side}, {iters} sweeps, 32 factors: vmap "
        f"{deblur_figures['vmap_wall_s']:.2f} s wall ({deblur_figures['vmap_cpu_s']:.2f} s CPU), "
        f"loop {deblur_figures['loop_wall_s']:.2f} s; "
        f"converges for ω < {deblur_figures['omega_bound_2_over_lambda_max']:.3f}"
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
        "deblur": deblur_figures,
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
