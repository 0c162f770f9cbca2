"""What the shared shapes cost: square crops and ≥ 2 sub-samples against each capture's own.

A fit compiles once per crop size and sub-step count (`prepare.Shapes`). `prepare_capture`
makes a crop square unless one side exceeds `prepare.SQUARE_CROP_RATIO` × the other, and
gives each moment at least `prepare.MIN_SUBSTEPS` sub-samples, so that captures whose
streaks run another way, or are a little shorter, reuse one compiled fit. This fits Table
1's captures (`jaxblur.synth.synthesize`, one dot, 16 moments) both ways, each timed on its
fastest of two `fit_capture`s after compilation (the two ways alternating: the same fit
timed twice in a row differs by up to 20 % here), against truth.json:

- "own": each side rounded up to 16 px alone, the sub-samples `render.substeps_for` needs
  (`prepare.SQUARE_CROP_RATIO` 0 and `prepare.MIN_SUBSTEPS` 1);
- "shared": the default.

    python experiments/shape_buckets.py [--blur 3 10 30] [--seeds 4]

The last line is one JSON object: per-capture rows and the median and mean time ratio
(shared / own), the largest |error change| in mm, and how many distinct shapes each way.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import statistics
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

from jaxblur import prepare
from jaxblur.io import load_capture
from jaxblur.metrics import path_error
from jaxblur.pipeline import Settings, fit_capture
from jaxblur.prepare import prepare_capture
from jaxblur.synth import synthesize


@contextlib.contextmanager
def own_shapes():
    """Each capture's own shapes: no square crops, no sub-sample floor."""
    saved = prepare.SQUARE_CROP_RATIO, prepare.MIN_SUBSTEPS
    prepare.SQUARE_CROP_RATIO, prepare.MIN_SUBSTEPS = 0.0, 1
    try:
        yield
    finally:
        prepare.SQUARE_CROP_RATIO, prepare.MIN_SUBSTEPS = saved


def way(name: str):
    """The context that fits the `name` way ("own" or "shared")."""
    return own_shapes() if name == "own" else contextlib.nullcontext()


def fit(capture, name: str):
    """(seconds, the fitted dot) of one `fit_capture` the `name` way."""
    with way(name), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t0 = time.perf_counter()
        (f,), _ = fit_capture(capture, Settings())
        return time.perf_counter() - t0, f


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--blur", type=float, nargs="+", default=[3.0, 10.0, 30.0])
    ap.add_argument("--seeds", type=int, default=4)
    args = ap.parse_args(argv)
    rows = []
    print(
        "| blur | seed | own shapes | shared shapes | own s | shared s | own error | shared error |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    with tempfile.TemporaryDirectory() as tmp:
        for blur in args.blur:
            for seed in range(args.seeds):
                folder = Path(tmp) / f"b{blur:g}_s{seed}"
                truth = synthesize(folder, seed=seed, blur_px=blur)
                capture = load_capture(folder)
                T = np.array([m["D_mm"] for m in truth["targets"][0]["moments"]])
                row = {"blur": blur, "seed": seed}
                order = ("own", "shared", "own", "shared", "own", "shared")
                runs = [(name, fit(capture, name)) for name in order]  # the first two compile
                for name in ("own", "shared"):
                    times = [r[0] for n, r in runs[2:] if n == name]
                    _, f = next(r for n, r in runs if n == name)
                    with way(name):
                        used = prepare_capture(capture, build=False).shapes
                    row[name] = {
                        "crop": list(used.crop),
                        "substeps": used.sizes.substeps,
                        "s": min(times),
                        "error_mm": float(path_error(np.asarray(f.result.D), T)),
                        "crlb_mm": float(f.result.crlb_mm),
                        "quality": f.quality,
                    }
                rows.append(row)
                o, s = row["own"], row["shared"]
                print(
                    f"| {blur:g} px | {seed} | {o['crop'][0]}×{o['crop'][1]}, S {o['substeps']} | "
                    f"{s['crop'][0]}×{s['crop'][1]}, S {s['substeps']} | {o['s']:.2f} | "
                    f"{s['s']:.2f} | {o['error_mm']:.4f} | {s['error_mm']:.4f} |",
                    flush=True,
                )
    ratios = [r["shared"]["s"] / r["own"]["s"] for r in rows]

    def distinct(name):
        return len({(tuple(r[name]["crop"]), r[name]["substeps"]) for r in rows})

    out = {
        "rows": rows,
        "median_time_ratio": statistics.median(ratios),
        "mean_time_ratio": statistics.mean(ratios),
        "max_abs_error_change_mm": max(
            abs(r["shared"]["error_mm"] - r["own"]["error_mm"]) for r in rows
        ),
        "distinct_shapes_own": distinct("own"),
        "distinct_shapes_shared": distinct("shared"),
    }
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main(sys.argv[1:])
