"""XLA:CPU compile options: compile time against step time and the fit's answer.

Each variant fits the same canonical capture (`jaxblur.synth.synthesize`, one dot) in a
fresh process with no compile cache, twice: the first fit pays every compilation
(cold_s), the second reuses them all (warm_s); compile_s = cold_s − warm_s. The fitted
path is compared with the default variant's (max_dD_mm) and with the truth (error_mm).
Variants run interleaved over --rounds so that a busy machine biases none of them.

    python experiments/bench_compile_options.py              # 10 px, 16 moments, 2 rounds
    python experiments/bench_compile_options.py --quick      # 6 px, 8 moments, 1 round

The last printed line is one JSON object: per variant its median cold_s, warm_s,
compile_s, error_mm, max_dD_mm, and compile_ratio / warm_ratio against the default.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# name: environment of the child process. --xla_backend_optimization_level=0 was measured
# too: half the compile time, 33x the time of a compiled fit (docs/results.md).
VARIANTS = {
    "default": {},
    "xla_O1": {"XLA_FLAGS": "--xla_backend_optimization_level=1"},
    "no_expensive_llvm": {"XLA_FLAGS": "--xla_llvm_disable_expensive_passes=true"},
    "effort_-1": {"JAX_EXEC_TIME_OPTIMIZATION_EFFORT": "-1.0"},
    "effort_-1_no_expensive": {
        "JAX_EXEC_TIME_OPTIMIZATION_EFFORT": "-1.0",
        "XLA_FLAGS": "--xla_llvm_disable_expensive_passes=true",
    },
}


def child(folder: Path) -> dict:
    """Fit `folder` twice in this process; the timings, the path and its error."""
    import jax
    import numpy as np

    jax.config.update("jax_enable_x64", True)
    from jaxblur import compile_count
    from jaxblur.io import load_capture
    from jaxblur.metrics import path_error
    from jaxblur.pipeline import fit_capture

    truth = json.loads((folder / "truth.json").read_text())
    true_D = np.array([m["D_mm"] for m in truth["targets"][0]["moments"]])
    capture = load_capture(folder)
    compile_count()  # counting from here
    t0 = time.perf_counter()
    fit_capture(capture)
    t1 = time.perf_counter()
    again, _ = fit_capture(capture)
    t2 = time.perf_counter()
    D = np.asarray(again[0].result.D)
    return {
        "cold_s": t1 - t0,
        "warm_s": t2 - t1,
        "compile_s": (t1 - t0) - (t2 - t1),
        "compiles": compile_count(),
        "error_mm": float(path_error(D, true_D)),
        "bound_mm": float(again[0].result.crlb_mm),
        "D": D.tolist(),
    }


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--blur", type=float, default=10.0)
    ap.add_argument("--moments", type=int, default=16)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--quick", action="store_true", help="6 px, 8 moments, 1 round")
    ap.add_argument("--child", type=Path, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child is not None:
        print(json.dumps(child(args.child)))
        return {}
    if args.quick:
        args.blur, args.moments, args.rounds = 6.0, 8, 1
    from jaxblur import synth

    runs: dict[str, list[dict]] = {v: [] for v in args.variants}
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "cap"
        synth.synthesize(folder, seed=args.seed, blur_px=args.blur, moments=args.moments)
        for rnd in range(args.rounds):
            for name in args.variants:
                env = dict(os.environ, JAXBLUR_CACHE_DIR="", **VARIANTS[name])
                out = subprocess.run(
                    [sys.executable, __file__, "--child", str(folder)],
                    env=env,
                    capture_output=True,
                    text=True,
                    check=False,
                )
                if out.returncode != 0:
                    sys.exit(f"variant {name}: exit {out.returncode}\n{out.stderr[-2000:]}")
                r = json.loads(out.stdout.strip().splitlines()[-1])
                runs[name].append(r)
                print(
                    f"round {rnd} {name:18s} cold {r['cold_s']:6.1f} s  warm {r['warm_s']:5.2f} s"
                    f"  compile {r['compile_s']:6.1f} s  error {r['error_mm']:.4f} mm",
                    flush=True,
                )
    import numpy as np

    ref = np.array(runs[args.variants[0]][0]["D"])
    summary: dict = {"machine": f"{platform.machine()}, {os.cpu_count()} CPUs"}
    for name, rs in runs.items():
        summary[name] = {
            k: statistics.median(r[k] for r in rs)
            for k in ("cold_s", "warm_s", "compile_s", "error_mm", "bound_mm", "compiles")
        }
        summary[name]["max_dD_mm"] = max(float(np.abs(np.array(r["D"]) - ref).max()) for r in rs)
    base = summary[args.variants[0]]
    for name in runs:
        summary[name]["compile_ratio"] = summary[name]["compile_s"] / base["compile_s"]
        summary[name]["warm_ratio"] = summary[name]["warm_s"] / base["warm_s"]
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main()
