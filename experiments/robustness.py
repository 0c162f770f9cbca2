"""The fit off the canonical scenario: capture conditions, optics and path families.

The fits are meant for captures this project did not render, so this sweeps the capture
conditions one at a time away from the canonical scenario (docs/results.md: a bright 5 mm dot,
Gaussian σ = 2 on 8 bits, 16 moments) and checks that the default `jaxblur fit` still
ends where the data allow: each dot's path error (`metrics.path_error` against
truth.json) beside the error its Cramér–Rao bound predicts (`FitResult.crlb_mm`), and the
residual RMS in units of the background noise σ the fit weights by (≈ 1 when the noise
model holds). Each capture is `jaxblur.synth.synthesize` (high fidelity: 8×8 supersamples,
256 time samples) with one dot, fitted by `pipeline.fit_capture` as the CLI does.

    python experiments/robustness.py                    # every variant, 3 seeds, 10 px
    python experiments/robustness.py --quick            # canonical and dark, 1 seed
    python experiments/robustness.py --variants shot noise4 --seeds 5 --blur 3

The last printed line is one JSON object: {variant: {"mean_mm", "crlb_mm", "ratio" (mean
error / mean bound), "worst_ratio", "rms_sigma" (mean residual RMS / σ), "converged",
"dots", "gain" (the mean shot-noise gain the fits used, None if none), "psf_var_px2" (the
mean of each dot's larger fitted PSF variance), "good", "suspect", "failed" (the dots of
each verdict, `FittedTarget.quality`), "good_beyond_3x" (good dots more than 3× their own
bound off: the verdict's failures)}}. Shot noise
(variance growing with the signal, gain 0.05 gray levels per electron) three ways: "shot"
as `jaxblur fit` runs by default (gain="auto": estimated from the residuals of a fit at the
background's σ, then fitted again with it), "shot,none" at the background's σ alone
(`--gain none`: expect ratios and rms_sigma above 1), "shot,given" with the true gain.

Off the canonical paths and optics, for captures of a kind this project's synth does not
draw (`OffPath`, through `synth.synthesize(draw_shape=)`): "fullturn" (arcs of 290–360°
instead of 90–270°), "decel" (the angular speed changing by ±50 % over the exposure: an
impact, a braking rotor), "accel" (a quadratic drift half the arc's radius), "tumble"
(the normal tilted up to 0.6 rad and turning 0.2–0.4 rad about a random axis, not linear
in the Euler angles), "psf0.7" (the optics blur the dots by a Gaussian of σ = 0.7 px,
`synthesize(psf_sigma_px=)`), "threedots" (three dots a capture, each matched to its
nearest true path).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from jaxblur.io import load_capture
from jaxblur.metrics import path_error
from jaxblur.pipeline import Settings, fit_capture
from jaxblur.render import moment_times
from jaxblur.rotation import euler_to_matrix, matrix_to_euler, rodrigues_to_matrix
from jaxblur.synth import synthesize


class OffPath(eqx.Module):
    """A path the canonical scenario does not draw (and the fit's arc does not model).

    With τ = t − ½ and φ(τ) = phase + span · (τ + bend · τ²) (the angular speed varies by
    1 ± bend over the exposure: an impact or a braking rotor):

        D(t) = centre + radius · (c(φ) − c(phase)) + pitch · (φ − phase) · axis
               + drift · τ + accel · τ²,
        R(t) = R(r_mid) · exp(τ [ω]×)  (a tumble about a fixed axis, not linear in the angles).

    `synth.random_path(draw_shape=...)` places and scales it like a canonical arc.
    """

    centre_mm: Float[Array, "3"]
    axis: Float[Array, "3"]
    e1: Float[Array, "3"]
    e2: Float[Array, "3"]
    radius_mm: Float[Array, ""]
    phase_rad: Float[Array, ""]
    span_rad: Float[Array, ""]
    bend: Float[Array, ""]
    pitch_mm: Float[Array, ""]
    drift_mm: Float[Array, "3"]
    accel_mm: Float[Array, "3"]
    r_mid_rad: Float[Array, "3"]
    omega_rad: Float[Array, "3"]

    def pose(self, t):
        tau = (jnp.asarray(t, jnp.float64) - 0.5)[..., None]
        dphi = self.span_rad * (tau + self.bend * tau * tau)
        phi = self.phase_rad + dphi
        circ = (jnp.cos(phi) - jnp.cos(self.phase_rad)) * self.e1 + (
            jnp.sin(phi) - jnp.sin(self.phase_rad)
        ) * self.e2
        D = (
            self.centre_mm
            + self.radius_mm * circ
            + self.pitch_mm * dphi * self.axis
            + self.drift_mm * tau
            + self.accel_mm * tau * tau
        )
        R = euler_to_matrix(self.r_mid_rad) @ rodrigues_to_matrix(self.omega_rad * tau)
        return matrix_to_euler(R), D

    def moments(self, n: int):
        t = moment_times(n)
        r, D = self.pose(t)
        return t, r, D

    def scaled(self, s: float) -> OffPath:
        return eqx.tree_at(
            lambda p: (p.radius_mm, p.pitch_mm, p.drift_mm, p.accel_mm),
            self,
            (self.radius_mm * s, self.pitch_mm * s, self.drift_mm * s, self.accel_mm * s),
        )

    def to_dict(self) -> dict:
        return {k: np.asarray(v).tolist() for k, v in vars(self).items()}


def draw_off_path(
    rng: np.random.Generator,
    *,
    span: tuple[float, float] = (0.5, 1.5),
    bend: float = 0.0,
    accel: float = 0.0,
    tumble: bool = False,
) -> OffPath:
    """A unit-radius `OffPath` at 0; the defaults draw the canonical helical arcs' family.

    span: the arc's range in units of π; bend: |bend| (its sign drawn); accel: the size of
    a random quadratic term against the arc's unit radius; tumble: the normal tilted up to
    ±0.6 rad and turning by 0.2–0.4 rad about a random axis (canonical: ±0.25, ≤ 0.07).
    """
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    e1 = rng.normal(size=3)
    e1 -= (e1 @ axis) * axis
    e1 /= np.linalg.norm(e1)
    if tumble:
        w = rng.normal(size=3)
        r_mid = (*rng.uniform(-0.6, 0.6, size=2), 0.0)
        omega = w / np.linalg.norm(w) * rng.uniform(0.2, 0.4)
    else:
        r_mid = (*rng.uniform(-0.25, 0.25, size=2), 0.0)
        omega = (*rng.uniform(-0.05, 0.05, size=2), 0.0)
    f = lambda x: jnp.asarray(x, jnp.float64)  # noqa: E731
    return OffPath(
        centre_mm=f(np.zeros(3)),
        axis=f(axis),
        e1=f(e1),
        e2=f(np.cross(axis, e1)),
        radius_mm=f(1.0),
        phase_rad=f(rng.uniform(0.0, 2.0 * np.pi)),
        span_rad=f(rng.uniform(*span) * np.pi),
        bend=f(bend * rng.choice([-1.0, 1.0])),
        pitch_mm=f(rng.uniform(-0.3, 0.3)),
        drift_mm=f((0.0, 0.0, rng.uniform(-1.0, 1.0))),
        accel_mm=f(accel * rng.normal(size=3) / np.sqrt(3.0)),
        r_mid_rad=f(r_mid),
        omega_rad=f(omega),
    )


def _family(**kw):
    return lambda rng: draw_off_path(rng, **kw)


# name: synthesize() keywords that differ from the canonical capture.
VARIANTS: dict[str, dict] = {
    "canonical": {},
    "dark": {"polarity": "dark"},
    "noise4": {"noise_sigma": 4.0},
    "16bit": {"bits": 16},
    "moments8": {"moments": 8},
    "radius3mm": {"radius_mm": 3.0},
    "shot": {"shot_noise": True, "gain": 0.05},
    "shot,none": {"shot_noise": True, "gain": 0.05},
    "shot,given": {"shot_noise": True, "gain": 0.05},
    # Off the canonical paths (`OffPath`) and optics.
    "fullturn": {"draw_shape": _family(span=(1.6, 2.0))},
    "decel": {"draw_shape": _family(bend=0.5)},
    "accel": {"draw_shape": _family(accel=0.5)},
    "tumble": {"draw_shape": _family(tumble=True)},
    "psf0.7": {"psf_sigma_px": 0.7},
    "threedots": {"n_targets": 3},
}
# name: `Settings` fields other than the default (gain="auto"): the shot-noise captures
# fitted at the background's σ alone, and with the camera's gain given.
FIT_KW: dict[str, dict] = {"shot,none": {"gain": None}, "shot,given": {"gain": 0.05}}


def run_variant(name: str, seeds: list[int], blur: float) -> list[dict]:
    """One row per dot of the `len(seeds)` captures of variant `name`."""
    rows = []
    for seed in seeds:
        with tempfile.TemporaryDirectory() as tmp:
            folder = Path(tmp) / "capture"
            kw = {"moments": 16, "n_targets": 1, **VARIANTS[name]}
            truth = synthesize(folder, seed=seed, blur_px=blur, **kw)
            settings = Settings(**FIT_KW.get(name, {}))
            fitted, skipped = fit_capture(load_capture(folder), settings)
        if skipped or len(fitted) != len(truth["targets"]):
            print(
                f"{name} seed {seed}: {len(fitted)} of {len(truth['targets'])} dots fitted, "
                f"skipped {skipped}",
                file=sys.stderr,
            )
        truths = [np.array([m["D_mm"] for m in t["moments"]]) for t in truth["targets"]]
        for f in fitted:
            r = f.result
            # The true dot nearest the fitted path's mean (dots are ≥ 12 px apart).
            k = int(np.argmin([np.linalg.norm(np.mean(r.D, 0) - t.mean(0)) for t in truths]))
            row = {
                "variant": name,
                "seed": seed,
                "dot": k,
                "initial_mm": path_error(np.asarray(r.D0), truths[k]),
                "error_mm": path_error(np.asarray(r.D), truths[k]),
                "crlb_mm": float(r.crlb_mm),
                "rms_sigma": float(r.residual_rms) / float(r.noise_sigma),
                "converged": bool(r.converged),
                "seconds": f.seconds,
                "gain": f.gain,
                "model": f.model,
                "psf_var_px2": float(np.max(np.asarray(r.photometry)[:, 2])),
                "quality": f.quality,
                "warnings": [w["code"] for w in f.warnings],
            }
            rows.append(row)
            print(
                f"{name:10} seed {seed} dot {k}: initial {row['initial_mm']:.3f} mm, fitted "
                f"{row['error_mm']:.4f} mm, bound {row['crlb_mm']:.4f} mm "
                f"({row['error_mm'] / row['crlb_mm']:.2f}×), RMS {row['rms_sigma']:.2f} σ, "
                f"{f.model}, PSF {row['psf_var_px2']:.3f} px², "
                f"{'converged' if row['converged'] else 'NOT converged'}, "
                f"{row['quality']} {row['warnings'] or ''}, {row['seconds']:.1f} s",
                file=sys.stderr,
                flush=True,
            )
    return rows


def summary(rows: list[dict]) -> dict:
    err = np.array([r["error_mm"] for r in rows])
    bound = np.array([r["crlb_mm"] for r in rows])
    gains = [r["gain"] for r in rows]
    return {
        "mean_mm": float(err.mean()),
        "crlb_mm": float(bound.mean()),
        "ratio": float(err.mean() / bound.mean()),
        "worst_ratio": float(np.max(err / bound)),
        "rms_sigma": float(np.mean([r["rms_sigma"] for r in rows])),
        "converged": f"{sum(r['converged'] for r in rows)}/{len(rows)}",
        "dots": len(rows),
        "gain": None if gains[0] is None else float(np.mean(gains)),
        "psf_var_px2": float(np.mean([r["psf_var_px2"] for r in rows])),
        "good": sum(r["quality"] == "good" for r in rows),
        "suspect": sum(r["quality"] == "suspect" for r in rows),
        "failed": sum(r["quality"] == "failed" for r in rows),
        # A dot judged good although its error exceeds 3× its own bound: the defect the
        # verdict exists to prevent.
        "good_beyond_3x": sum(
            r["quality"] == "good" and r["error_mm"] > 3.0 * r["crlb_mm"] for r in rows
        ),
    }


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variants", nargs="+", choices=list(VARIANTS), default=list(VARIANTS))
    ap.add_argument("--seeds", type=int, default=3, help="captures (seeds 0, 1, …) a variant")
    ap.add_argument("--blur", type=float, default=10.0, help="blur in pixels")
    ap.add_argument("--quick", action="store_true", help="canonical and dark, one seed")
    args = ap.parse_args(argv)
    variants, seeds = (["canonical", "dark"], 1) if args.quick else (args.variants, args.seeds)
    out = {}
    for name in variants:
        rows = run_variant(name, list(range(seeds)), args.blur)
        if rows:
            out[name] = summary(rows)
    head = ("variant", "mean mm", "bound mm", "ratio", "worst", "RMS/σ", "conv")
    widths = (10, 8, 9, 6, 6, 6, 5)
    print(
        " ".join(f"{h:>{w}}" for h, w in zip(head, widths, strict=True)),
        "PSF px²",
        "gain",
        "good/suspect/failed",
        "good>3×",
    )
    for name, s in out.items():
        g = "-" if s["gain"] is None else f"{s['gain']:.4f}"
        print(
            f"{name:10} {s['mean_mm']:>8.4f} {s['crlb_mm']:>9.4f} {s['ratio']:>6.2f} "
            f"{s['worst_ratio']:>6.2f} {s['rms_sigma']:>6.2f} {s['converged']:>5} "
            f"{s['psf_var_px2']:>7.3f} {g} {s['good']}/{s['suspect']}/{s['failed']} "
            f"{s['good_beyond_3x']}"
        )
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
