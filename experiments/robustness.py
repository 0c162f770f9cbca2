"""The fit off the canonical scenario: polarity, noise, bit depth, moments, dot size, shot noise.

The fits are meant for captures this project did not render, so this sweeps the capture
conditions one at a time away from the canonical scenario (DESIGN.md: a bright 5 mm dot,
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
"dots", "gain" (the mean shot-noise gain the fits used, None if none)}}. Shot noise
(variance growing with the signal, gain 0.05 gray levels per electron) three ways: "shot"
as `jaxblur fit` runs by default (gain="auto": estimated from the residuals of a fit at the
background's σ, then fitted again with it), "shot,none" at the background's σ alone
(`--gain none`: expect ratios and rms_sigma above 1), "shot,given" with the true gain.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from jaxblur.io import load_capture
from jaxblur.metrics import path_error
from jaxblur.pipeline import fit_capture
from jaxblur.synth import synthesize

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
}
# name: fit_capture() keywords other than the default (gain="auto"): the shot-noise captures
# fitted at the background's σ alone, and with the camera's gain given.
FIT_KW: dict[str, dict] = {"shot,none": {"gain": None}, "shot,given": {"gain": 0.05}}


def run_variant(name: str, seeds: list[int], blur: float) -> list[dict]:
    """One row per dot of `len(seeds)` one-dot captures of variant `name`."""
    rows = []
    for seed in seeds:
        with tempfile.TemporaryDirectory() as tmp:
            folder = Path(tmp) / "capture"
            kw = {"moments": 16, **VARIANTS[name]}
            truth = synthesize(folder, seed=seed, blur_px=blur, n_targets=1, **kw)
            fitted, skipped = fit_capture(
                load_capture(folder), progress=False, **FIT_KW.get(name, {})
            )
        true_D = np.array([m["D_mm"] for m in truth["targets"][0]["moments"]])
        if skipped or not fitted:
            print(f"{name} seed {seed}: skipped {skipped}", file=sys.stderr)
            continue
        r = fitted[0].result
        row = {
            "variant": name,
            "seed": seed,
            "initial_mm": path_error(np.asarray(r.D0), true_D),
            "error_mm": path_error(np.asarray(r.D), true_D),
            "crlb_mm": float(r.crlb_mm),
            "rms_sigma": float(r.residual_rms) / float(r.noise_sigma),
            "converged": bool(r.converged),
            "seconds": fitted[0].seconds,
            "gain": fitted[0].gain,
        }
        rows.append(row)
        print(
            f"{name:10} seed {seed}: initial {row['initial_mm']:.3f} mm, fitted "
            f"{row['error_mm']:.4f} mm, bound {row['crlb_mm']:.4f} mm "
            f"({row['error_mm'] / row['crlb_mm']:.2f}×), RMS {row['rms_sigma']:.2f} σ, "
            f"{'converged' if row['converged'] else 'NOT converged'}, {row['seconds']:.1f} s",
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
    print(" ".join(f"{h:>{w}}" for h, w in zip(head, widths, strict=True)), "gain")
    for name, s in out.items():
        g = "-" if s["gain"] is None else f"{s['gain']:.4f}"
        print(
            f"{name:10} {s['mean_mm']:>8.4f} {s['crlb_mm']:>9.4f} {s['ratio']:>6.2f} "
            f"{s['worst_ratio']:>6.2f} {s['rms_sigma']:>6.2f} {s['converged']:>5} {g}"
        )
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
