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
"dots" (dots fitted), "gain" (the mean shot-noise gain the fits used, None if none),
"psf_var_px2" (the mean of each dot's larger fitted PSF variance), "good", "suspect",
"failed" (the dots of each verdict, `FittedTarget.quality`), "good_beyond_3x" (good dots
more than 3× their own bound off: the verdict's failures), "found" (true dots fitted / true
dots: each fitted dot is matched to the true dot nearest its mean position, merged blobs
not counted), "skipped" (dots `fit_capture` skipped; the per-capture lines on stderr give
each one's reason), "merged" (fitted dots that are one blob of a touching pair: nearer to
the mean of the pair's two paths than to either)}}; the error figures are None for a
variant with no dot fitted. Shot noise
(variance growing with the signal, gain 0.05 gray levels per electron) three ways: "shot"
as `jaxblur fit` runs by default (gain="auto": estimated from the residuals of a fit at the
background's σ, then fitted again with it), "shot,none" at the background's σ alone
(`--gain none`: expect ratios and rms_sigma above 1), "shot,given" with the true gain.

Off the canonical paths and optics, for captures of a kind the canonical scenario does not
draw (`jaxblur.synth.families`, through `synth.synthesize(draw_shape=)`): "fullturn" (arcs
of 290–360° instead of 90–270°), "decel" (the angular speed changing by ±50 % over the
exposure: an impact, a braking rotor), "accel" (a quadratic drift half the arc's radius),
"tumble" (the normal tilted up to 0.6 rad and turning 0.2–0.4 rad about a random axis, not
linear in the Euler angles), all `OffPath`; "psf0.7" (the optics blur the dots by a
Gaussian of σ = 0.7 px, `synthesize(psf_sigma_px=)`), "threedots" (three dots a capture,
each matched to its nearest true path); "oblique30", "oblique50", "oblique65", "oblique75"
(`ObliquePath`: the normal 30–75° from the line of sight from the rig at mid-exposure,
turning ≤ 0.07 rad), "accel3" (`AcceleratingLine`: a straight path whose speed triples over
the exposure), "bezier" (`BezierPath`: a random cubic Bézier curve, the normal turning
0.3–0.6 rad about an axis), "sightline" (`SightlinePath`: along the left camera's line of
sight, 10 % of the speed lateral: ≈ 40 mm in depth for 10 px of blur); "wide" (`wide_rig`:
f = 1400 px, k1 = −0.3, k2 = 0.1, the dots 600 px off the image centre,
`place_off_centre`); "touching" (two dots 12 mm apart on one part, their streaks touching or
overlapping, `synthesize(pair_mm=)`, no hints: a merged blob fitted as one dot is the
failure, counted in "merged"); "12bit" (a 12-bit camera in 16-bit files, the dot's core
clipped at 4095, capture.json's "saturation": 4095) and "12bit,nosat" (the same captures
without "saturation": the loader warns of the clip plateau and the clipped pixels are
weighted as data).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

from jaxblur.detect import DetectionError
from jaxblur.io import load_capture
from jaxblur.metrics import path_error
from jaxblur.pipeline import Settings, fit_capture
from jaxblur.synth import (
    ObliquePath,
    OffPath,
    draw_accelerating_line,
    draw_bezier,
    draw_oblique,
    draw_off_path,
    draw_sightline,
    place_off_centre,
    synthesize,
    wide_rig,
)


def _family(**kw) -> Callable[[np.random.Generator], OffPath]:
    return lambda rng: draw_off_path(rng, **kw)


def _oblique(theta_deg: float) -> Callable[[np.random.Generator], ObliquePath]:
    return lambda rng: draw_oblique(rng, theta_deg=theta_deg)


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
    # The other path families of `jaxblur.synth.families`.
    "oblique30": {"draw_shape": _oblique(30.0)},
    "oblique50": {"draw_shape": _oblique(50.0)},
    "oblique65": {"draw_shape": _oblique(65.0)},
    "oblique75": {"draw_shape": _oblique(75.0)},
    "accel3": {"draw_shape": draw_accelerating_line},
    "bezier": {"draw_shape": draw_bezier},
    "sightline": {"draw_shape": draw_sightline},
    # A wide distorting lens, the dots 600 px off the image centre ("rig": the seed's rig).
    "wide": {"rig": wide_rig, "place": place_off_centre},
    # Two dots 12 mm apart on one part, their streaks touching.
    "touching": {"pair_mm": 12.0},
    # A 12-bit camera in 16-bit files, the dot's core clipped at 4095 (dot level 320 in
    # 8-bit units), with capture.json's "saturation": 4095 and without it.
    "12bit": {"bits": 12, "contrast": 300.0},
    "12bit,nosat": {"bits": 12, "contrast": 300.0, "saturation": False},
}
# name: `Settings` fields other than the default (gain="auto"): the shot-noise captures
# fitted at the background's σ alone, and with the camera's gain given.
FIT_KW: dict[str, dict] = {"shot,none": {"gain": None}, "shot,given": {"gain": 0.05}}


def _merged(mean: np.ndarray, k: int, truth: dict, means: list[np.ndarray]) -> bool:
    """Whether a fitted path (mean position `mean`, nearest true dot k) is one blob of a pair
    passing for one dot: nearer to the mean of the pair's two paths than to either."""
    part = truth["targets"][k].get("part")
    if part is None:
        return False
    pair = [i for i, t in enumerate(truth["targets"]) if t.get("part") == part]
    mid = np.mean([means[i] for i in pair], axis=0)
    return bool(np.linalg.norm(mean - mid) < min(np.linalg.norm(mean - means[i]) for i in pair))


def run_variant(
    name: str, seeds: list[int], blur: float, captures: list[dict] | None = None
) -> list[dict]:
    """One row per fitted dot of the `len(seeds)` captures of variant `name`; one record a
    capture appended to `captures` if given: {"seed", "dots" (true), "found" (true dots
    fitted), "skipped" (the reasons), "merged"}."""
    rows = []
    for seed in seeds:
        with tempfile.TemporaryDirectory() as tmp:
            folder = Path(tmp) / "capture"
            kw = {"moments": 16, "n_targets": 1, **VARIANTS[name]}
            if callable(kw.get("rig")):
                kw["rig"] = kw["rig"](seed)
            truth = synthesize(folder, seed=seed, blur_px=blur, **kw)
            settings = Settings(**FIT_KW.get(name, {}))
            try:
                fitted, skipped = fit_capture(load_capture(folder), settings)
            except DetectionError as err:  # counted as not found; the other captures go on
                fitted, skipped = [], [{"reason": "not detected", "detail": str(err)}]
        for sk in skipped:
            detail = f": {sk['detail']}" if sk.get("detail") else ""
            print(
                f"{name:10} seed {seed}: skipped ({sk['reason']}{detail}) at left "
                f"{sk.get('left_px', '?')}",
                file=sys.stderr,
            )
        truths = [np.array([m["D_mm"] for m in t["moments"]]) for t in truth["targets"]]
        means = [t.mean(0) for t in truths]
        found = set()
        merged = 0
        for f in fitted:
            r = f.result
            # The true dot nearest the fitted path's mean (dots are ≥ 12 px apart).
            mean = np.mean(np.asarray(r.D), 0)
            k = int(np.argmin([np.linalg.norm(mean - m) for m in means]))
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
                "merged": _merged(mean, k, truth, means),
            }
            rows.append(row)
            if row["merged"]:
                merged += 1
            else:
                found.add(k)
            print(
                f"{name:10} seed {seed} dot {k}: initial {row['initial_mm']:.3f} mm, fitted "
                f"{row['error_mm']:.4f} mm, bound {row['crlb_mm']:.4f} mm "
                f"({row['error_mm'] / row['crlb_mm']:.2f}×), RMS {row['rms_sigma']:.2f} σ, "
                f"{f.model}, PSF {row['psf_var_px2']:.3f} px², "
                f"{'converged' if row['converged'] else 'NOT converged'}, "
                f"{row['quality']} {row['warnings'] or ''}"
                f"{', MERGED (one blob of the pair)' if row['merged'] else ''}, "
                f"{row['seconds']:.1f} s",
                file=sys.stderr,
                flush=True,
            )
        if len(found) < len(truths):
            print(
                f"{name:10} seed {seed}: {len(found)} of {len(truths)} dots found",
                file=sys.stderr,
            )
        if captures is not None:
            captures.append(
                {
                    "seed": seed,
                    "dots": len(truths),
                    "found": len(found),
                    "skipped": [sk["reason"] for sk in skipped],
                    "merged": merged,
                }
            )
    return rows


def summary(rows: list[dict], captures: list[dict] | None = None) -> dict:
    """A variant's figures over its fitted dots `rows` (None where there are none), and with
    `captures` (`run_variant`'s records) "found", "skipped" and "merged"."""
    out: dict = {}
    if rows:
        err = np.array([r["error_mm"] for r in rows])
        bound = np.array([r["crlb_mm"] for r in rows])
        # The gain each dot's fit used (None: weighted by the background's σ alone).
        gains = [r["gain"] for r in rows if r["gain"] is not None]
        out = {
            "mean_mm": float(err.mean()),
            "crlb_mm": float(bound.mean()),
            "ratio": float(err.mean() / bound.mean()),
            "worst_ratio": float(np.max(err / bound)),
            "rms_sigma": float(np.mean([r["rms_sigma"] for r in rows])),
            "converged": f"{sum(r['converged'] for r in rows)}/{len(rows)}",
            "dots": len(rows),
            "gain": float(np.mean(gains)) if gains else None,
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
    else:
        keys = ("mean_mm", "crlb_mm", "ratio", "worst_ratio", "rms_sigma", "gain", "psf_var_px2")
        out = {k: None for k in keys} | {"converged": "0/0", "dots": 0}
        out |= {"good": 0, "suspect": 0, "failed": 0, "good_beyond_3x": 0}
    if captures is not None:
        out["found"] = f"{sum(c['found'] for c in captures)}/{sum(c['dots'] for c in captures)}"
        out["skipped"] = sum(len(c["skipped"]) for c in captures)
        out["merged"] = sum(c["merged"] for c in captures)
    return out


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
        captures: list[dict] = []
        rows = run_variant(name, list(range(seeds)), args.blur, captures)
        out[name] = summary(rows, captures)
    head = ("variant", "mean mm", "bound mm", "ratio", "worst", "RMS/σ", "conv")
    widths = (11, 8, 9, 6, 6, 6, 5)
    print(
        " ".join(f"{h:>{w}}" for h, w in zip(head, widths, strict=True)),
        "PSF px²",
        "gain",
        "good/suspect/failed",
        "good>3×",
        "found",
        "skipped",
        "merged",
    )

    def num(x, width, digits):
        return f"{'-':>{width}}" if x is None else f"{x:>{width}.{digits}f}"

    for name, s in out.items():
        g = "-" if s["gain"] is None else f"{s['gain']:.4f}"
        print(
            f"{name:11} {num(s['mean_mm'], 8, 4)} {num(s['crlb_mm'], 9, 4)} "
            f"{num(s['ratio'], 6, 2)} {num(s['worst_ratio'], 6, 2)} {num(s['rms_sigma'], 6, 2)} "
            f"{s['converged']:>5} {num(s['psf_var_px2'], 7, 3)} {g} "
            f"{s['good']}/{s['suspect']}/{s['failed']} {s['good_beyond_3x']} "
            f"{s['found']} {s['skipped']} {s['merged']}"
        )
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
