"""What the bound does not cover: a calibration that is off.

`crlb_mm` and `D_sd_mm` are the image noise's uncertainty for the rig as calibrated. An
error in the calibration moves the fitted paths as well, and only some errors leave a
misfit that the verdict can see. This renders one capture (`jaxblur.synth.synthesize`: the
CLI tests' scene, seed 1, 6 px, 8 moments, two dots), fits it with the true rig and with
the right camera's calibration changed one way at a time (as `fit_capture` runs it, every
default), and prints each dot's error against truth.json, its bound and its verdict:

- the principal point 2 px off along the image rows (cx, the epipolar direction of this
  side-by-side rig) and across them (cy);
- the focal length 0.5 % off (fx and fy);
- the translation 1 mm off along the baseline (T's x).

    python experiments/calibration_error.py [--out DIR]

The last line is one JSON object: a list of {"calibration", "dot", "error_mm",
"bound_mm", "quality", "warnings"}.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxblur.io import load_capture
from jaxblur.metrics import path_error
from jaxblur.pipeline import fit_capture
from jaxblur.synth import synthesize

jax.config.update("jax_enable_x64", True)

CHANGES = {
    "as calibrated": {},
    "right cx + 2 px": {"cx": lambda v: v + 2.0},
    "right cy + 2 px": {"cy": lambda v: v + 2.0},
    "right fx, fy + 0.5 %": {"fx": lambda v: v * 1.005, "fy": lambda v: v * 1.005},
    "right T x + 1 mm": {"t": lambda v: v + jnp.array([1.0, 0.0, 0.0])},
}


def off(capture, change: dict):
    """The capture with the right camera's fields changed by `change` ({field: f})."""
    cam = capture.rig.right
    for field, f in change.items():
        cam = dataclasses.replace(cam, **{field: f(getattr(cam, field))})
    return dataclasses.replace(capture, rig=dataclasses.replace(capture.rig, right=cam))


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, help="keep the capture here (default: a temporary folder)")
    args = ap.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        folder = (args.out or Path(tmp)) / "capture"
        truth = synthesize(folder, seed=1, blur_px=6.0, moments=8, n_targets=2)
        paths = [np.array([m["D_mm"] for m in t["moments"]]) for t in truth["targets"]]
        capture = load_capture(folder)
        print("| calibration | dot | error (mm) | bound (mm) | verdict |")
        print("| --- | --- | --- | --- | --- |")
        for name, change in CHANGES.items():
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # the verdicts below say what they would
                fitted, _ = fit_capture(off(capture, change))
            for k, f in enumerate(fitted):
                row = {
                    "calibration": name,
                    "dot": k,
                    "error_mm": min(float(path_error(np.asarray(f.result.D), t)) for t in paths),
                    "bound_mm": float(f.result.crlb_mm),
                    "quality": f.quality,
                    "warnings": [w["code"] for w in f.warnings],
                }
                rows.append(row)
                print(
                    f"| {name} | {k} | {row['error_mm']:.3f} | {row['bound_mm']:.3f} | "
                    f"{f.quality} {' '.join(row['warnings'])} |",
                    flush=True,
                )
    print(json.dumps(rows))
    return rows


if __name__ == "__main__":
    main(sys.argv[1:])
