"""How far the auto gain's refit moves each path, on shot noise and on a misfit.

`jaxblur fit`'s default `--gain auto` fits a capture at the background's σ, reads a
shot-noise gain off the residuals and, where it shows, fits again with it
(docs/design/noise.md). On real shot noise the two fits are two estimates from the same
data, a fraction of the bound apart; where the residuals are a misfit the weighting moves
the answer, and the verdict calls such a dot "suspect" (`gain_shift`,
`Settings.gain_shift_bounds`). For each capture (`jaxblur.synth.synthesize`) this fits it
both ways (`Settings(gain=0)` and the default) and prints, per dot, the shift between the
two paths (`metrics.path_error`) in units of the refit's bound, each fit's error against
truth.json and its verdict, and the gain test's figures at σ: the pooled gain read off
the residuals and the share of the variance it predicts on the dots' plateaus (above the
background's σ²) that the plateaus show (`Settings.auto_gain_plateau`: at least 0.5 for
the refit to run):

- shot noise of gain 0.01 / 0.02 / 0.05, seeds 0–2, one 10 px dot each;
- the CLI tests' scene (seed 1, 6 px, 8 moments, 2 dots) through optics that blur it
  (a Gaussian PSF of σ = 0.7 px), fitted with the PSF held sharp (`FitConfig(psf="none")`);
- the same scene, sharp, with capture.json's radius 5.5 mm for its 5 mm dots.

    python experiments/gain_shift.py [--out DIR]

The last line is one JSON object: a list of {"capture", "dot", "gain", "shift_bounds",
"bound_mm", "error_sigma_mm", "error_auto_mm", "quality_sigma", "quality_auto",
"warnings_auto", "gain_read", "plateau_share"}.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np

from jaxblur.fit import FitConfig
from jaxblur.io import load_capture
from jaxblur.metrics import path_error
from jaxblur.pipeline import Settings, _plateau, _pooled_gain, fit_capture
from jaxblur.prepare import prepare_capture
from jaxblur.synth import synthesize


def captures(root: Path):
    """(name, folder, FitConfig) of each capture, synthesized under `root`."""
    for gain in (0.01, 0.02, 0.05):
        for seed in (0, 1, 2):
            folder = root / f"shot{gain:g}_seed{seed}"
            synthesize(folder, seed=seed, blur_px=10.0, shot_noise=True, gain=gain)
            yield f"shot noise, gain {gain:g}, seed {seed}", folder, FitConfig()
    folder = root / "psf0.7_held_sharp"
    synthesize(folder, seed=1, blur_px=6.0, moments=8, n_targets=2, psf_sigma_px=0.7)
    yield "PSF σ 0.7 px fitted sharp", folder, FitConfig(psf="none")
    folder = root / "radius5.5"
    synthesize(folder, seed=1, blur_px=6.0, moments=8, n_targets=2)
    cj = json.loads((folder / "capture.json").read_text())
    cj["target"]["radius_mm"] = 5.5
    (folder / "capture.json").write_text(json.dumps(cj))
    yield "radius 5.5 mm given for 5 mm", folder, FitConfig()


def measure(name: str, folder: Path, config: FitConfig) -> list[dict]:
    capture = load_capture(folder)
    truth = json.loads((folder / "truth.json").read_text())
    paths = [np.array([m["D_mm"] for m in t["moments"]]) for t in truth["targets"]]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the verdicts below say what the warnings would
        at_sigma, _ = fit_capture(capture, Settings(fit=config, gain=0.0))
        auto, _ = fit_capture(capture, Settings(fit=config))
    # The gain test of `fit_capture` on the fit at σ (the same problems as its first pass).
    prep = prepare_capture(capture, config)
    read, _, _ = _pooled_gain(prep, at_sigma)
    seen, expected, floor = _plateau(prep, at_sigma, read)
    share = (seen - floor) / (expected - floor) if expected > floor else float("nan")
    rows = []
    for k, (a, b) in enumerate(zip(at_sigma, auto, strict=True)):
        Da, Db = np.asarray(a.result.D), np.asarray(b.result.D)
        bound = float(b.result.crlb_mm)
        rows.append(
            {
                "capture": name,
                "dot": k,
                "gain": b.gain,
                "shift_bounds": float(path_error(Da, Db)) / bound,
                "bound_mm": bound,
                "error_sigma_mm": min(float(path_error(Da, t)) for t in paths),
                "error_auto_mm": min(float(path_error(Db, t)) for t in paths),
                "quality_sigma": a.quality,
                "quality_auto": b.quality,
                "warnings_auto": [w["code"] for w in b.warnings],
                "gain_read": read,
                "plateau_share": share,
            }
        )
    return rows


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, help="keep the captures here (default: a temporary folder)")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        root = args.out or Path(tmp)
        rows = []
        print(
            "| capture | dot | gain read | plateau share | gain used | shift / bound | bound (mm) "
            "| error at σ | error, auto | verdict at σ → auto |"
        )
        print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
        for name, folder, config in captures(root):
            for r in measure(name, folder, config):
                rows.append(r)
                gain = "—" if r["gain"] is None else f"{r['gain']:.4f}"
                print(
                    f"| {name} | {r['dot']} | {r['gain_read']:.4f} | {r['plateau_share']:.2f} "
                    f"| {gain} | {r['shift_bounds']:.2f} | "
                    f"{r['bound_mm']:.4f} | {r['error_sigma_mm']:.4f} | {r['error_auto_mm']:.4f} | "
                    f"{r['quality_sigma']} → {r['quality_auto']} "
                    f"{' '.join(r['warnings_auto'])} |",
                    flush=True,
                )
    print(json.dumps(rows))
    return rows


if __name__ == "__main__":
    main(sys.argv[1:])
