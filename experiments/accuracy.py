"""Path accuracy on synthetic canonical captures against the Cramér–Rao bound.

For each blur level and seed: `jaxblur.synth.synthesize` writes a capture rendered at high
fidelity (hard edges, 8×8 supersamples, 256 time samples on the continuous helical path),
`jaxblur.pipeline.fit_capture` detects and fits it with the fast model, and the fitted and
initial paths are compared with truth.json (`jaxblur.metrics.path_error`).

    python experiments/accuracy.py --blur 3 10 30 --seeds 10 --out out/accuracy
    python experiments/accuracy.py --quick

The last printed line is a JSON object: per blur level, mean errors (mm), the mean CRLB
prediction, their ratio, and the converged fraction.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from jaxblur.fit import FitConfig
from jaxblur.io import load_capture
from jaxblur.metrics import path_error
from jaxblur.pipeline import fit_capture
from jaxblur.synth import synthesize


def run_one(folder: Path, seed: int, blur: float, config: FitConfig) -> dict:
    truth = synthesize(folder, seed=seed, blur_px=blur, n_targets=1)
    capture = load_capture(folder)
    fitted, skipped = fit_capture(capture, config, progress=False)
    if not fitted:
        return {"seed": seed, "blur_px": blur, "fitted": False, "skipped": skipped}
    f = fitted[0]
    Dt = np.array([m["D_mm"] for m in truth["targets"][0]["moments"]])
    return {
        "seed": seed,
        "blur_px": blur,
        "fitted": True,
        "eps_initial_mm": float(path_error(np.asarray(f.result.D0), Dt)),
        "eps_mm": float(path_error(np.asarray(f.result.D), Dt)),
        "crlb_mm": float(f.result.crlb_mm),
        "converged": bool(f.result.converged),
        "steps": int(f.result.steps),
        "residual_rms": float(f.result.residual_rms),
        "seconds": f.seconds,
    }


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--blur", type=float, nargs="+", default=[3.0, 10.0, 30.0])
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--path", default="poly", choices=["poly", "spline", "free"])
    p.add_argument("--degree", type=int, default=None)
    p.add_argument("--quick", action="store_true", help="one blur level, two seeds")
    p.add_argument("--out", type=Path, default=None, help="write rows.json here")
    args = p.parse_args(argv)
    if args.quick:
        args.blur, args.seeds = [10.0], 2
    kw = {} if args.degree is None else {"degree": args.degree}
    config = FitConfig(path=args.path, **kw)
    rows = []
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        total = len(args.blur) * args.seeds
        for blur in args.blur:
            for seed in range(args.seeds):
                row = run_one(Path(tmp) / f"b{blur}_s{seed}", seed, blur, config)
                rows.append(row)
                done = len(rows)
                print(
                    f"[{done}/{total} {time.perf_counter() - t0:6.0f}s] "
                    f"blur {blur:5.1f} seed {seed}: "
                    + (
                        f"eps {row['eps_mm']:.4f} mm  crlb {row['crlb_mm']:.4f}  "
                        f"init {row['eps_initial_mm']:.3f}  steps {row['steps']}  "
                        f"conv {row['converged']}  rms {row['residual_rms']:.2f}"
                        if row["fitted"]
                        else f"not fitted: {row['skipped']}"
                    ),
                    file=sys.stderr,
                )
    summary = {}
    for blur in args.blur:
        rs = [r for r in rows if r["blur_px"] == blur and r["fitted"]]
        if not rs:
            continue
        eps = float(np.mean([r["eps_mm"] for r in rs]))
        crlb = float(np.mean([r["crlb_mm"] for r in rs]))
        summary[str(blur)] = {
            "eps_mm": eps,
            "crlb_mm": crlb,
            "ratio": eps / crlb,
            "eps_initial_mm": float(np.mean([r["eps_initial_mm"] for r in rs])),
            "converged": float(np.mean([r["converged"] for r in rs])),
            "median_steps": float(np.median([r["steps"] for r in rs])),
            "n": len(rs),
        }
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "rows.json").write_text(json.dumps(rows, indent=1))
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main()
