"""Where a fresh process's first fit spends its compile time: XLA compilations by program.

One canonical dot (`jaxblur.synth.synthesize`, one target) fitted by `fit_capture` in this
process without the on-disk cache, then fitted again (warm). JAX's compile log
(`jax_log_compiles`) names every program it compiles and how long XLA took; the programs
are listed by their summed compile time, the many one-operation programs of eager code
(`jit(add)`, `jit(dynamic_slice)`, …) among them.

    python experiments/compile_profile.py                # 10 px, seed 0, 16 moments
    python experiments/compile_profile.py --blur 30 --top 20
    python experiments/compile_profile.py --then-seed 1  # and a second capture after it
    python experiments/compile_profile.py --capture CAP --cache C   # twice: then cached

`--capture` fits a capture folder instead of the synthetic dot; `--cache` turns jaxblur's
compile cache on in a folder (`jaxblur.enable_compile_cache`): a second run in a new
process with the same folder shows what a cached run still pays (XLA's figures are then
mostly loads from the cache).

The last printed line is one JSON object: first_fit_s, warm_fit_s, compilations, xla_s
(their summed XLA time), lowering_s, tracing_s, and by_program ({name: [count, seconds]},
the `--top` longest); with `--then-seed S` also second_capture: the same for a capture of
the same kind (seed S, same blur) fitted next in this process, what it compiles anew.
"""

from __future__ import annotations

import argparse
import collections
import json
import logging
import re
import tempfile
import time
import warnings
from pathlib import Path

import jax

_XLA = re.compile(r"Finished XLA compilation of (.*?) in ([0-9.e+-]+) sec")
_LOWER = re.compile(r"Finished jaxpr to MLIR module conversion (.*?) in ([0-9.e+-]+) sec")
_TRACE = re.compile(r"Finished tracing (.*?) for jit in ([0-9.e+-]+) sec")


class _Log(logging.Handler):
    """Keeps (kind, program, seconds) of JAX's compile log lines."""

    def __init__(self):
        super().__init__(logging.DEBUG)
        self.records: list[tuple[str, str, float]] = []

    def emit(self, record):
        msg = record.getMessage()
        for kind, pattern in (("xla", _XLA), ("lower", _LOWER), ("trace", _TRACE)):
            m = pattern.search(msg)
            if m:
                self.records.append((kind, m.group(1), float(m.group(2))))


def _xla(records) -> tuple[int, float]:
    """The XLA compilations among log records, and their summed seconds."""
    secs = [s for kind, _, s in records if kind == "xla"]
    return len(secs), round(sum(secs), 2)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--blur", type=float, default=10.0, help="blur of the dot (px)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--moments", type=int, default=16)
    ap.add_argument("--top", type=int, default=12, help="programs listed")
    ap.add_argument("--then-seed", type=int, default=None, help="a second capture's seed")
    ap.add_argument("--capture", type=Path, default=None, help="fit this capture folder")
    ap.add_argument("--cache", type=Path, default=None, help="compile cache folder to use")
    args = ap.parse_args(argv)
    if jax.config.jax_compilation_cache_dir:
        print(f"WARNING: the persistent cache is on ({jax.config.jax_compilation_cache_dir})")
    if args.cache is not None:
        from jaxblur import enable_compile_cache

        enable_compile_cache(args.cache)

    log = _Log()
    jax.config.update("jax_log_compiles", True)
    for name in ("jax._src.dispatch", "jax._src.interpreters.pxla", "jax._src.compiler"):
        logger = logging.getLogger(name)
        logger.addHandler(log)
        logger.setLevel(logging.DEBUG)
        logger.propagate = False  # counted here, not printed

    from jaxblur import Settings, fit_capture
    from jaxblur.io import load_capture
    from jaxblur.synth import synthesize

    with tempfile.TemporaryDirectory() as tmp, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if args.capture is None:
            synthesize(Path(tmp) / "cap", seed=args.seed, blur_px=args.blur, moments=args.moments)
        capture = load_capture(args.capture or Path(tmp) / "cap")
        start = len(log.records)
        t0 = time.perf_counter()
        fit_capture(capture, Settings())
        t1 = time.perf_counter()
        fit_capture(capture, Settings())
        t2 = time.perf_counter()
        records = log.records[start:]
        second = None
        if args.then_seed is not None:
            folder = Path(tmp) / "second"
            synthesize(folder, seed=args.then_seed, blur_px=args.blur, moments=args.moments)
            start = len(log.records)
            t3 = time.perf_counter()
            fit_capture(load_capture(folder), Settings())
            n2, s2 = _xla(log.records[start:])
            second = {
                "seed": args.then_seed,
                "fit_s": round(time.perf_counter() - t3, 2),
                "compilations": n2,
                "xla_s": s2,
            }
    jax.config.update("jax_log_compiles", False)

    by = collections.defaultdict(lambda: [0, 0.0])
    for kind, program, secs in records:
        if kind == "xla":
            by[program][0] += 1
            by[program][1] += secs
    top = sorted(by.items(), key=lambda kv: -kv[1][1])[: args.top]
    n, xla_s = _xla(records)
    figures = {
        "first_fit_s": round(t1 - t0, 2),
        "warm_fit_s": round(t2 - t1, 3),
        "compilations": n,
        "xla_s": xla_s,
        "lowering_s": round(sum(r[2] for r in records if r[0] == "lower"), 2),
        "tracing_s": round(sum(r[2] for r in records if r[0] == "trace"), 2),
        "by_program": {name: [n, round(s, 2)] for name, (n, s) in top},
    }
    if second is not None:
        figures["second_capture"] = second
    what = args.capture or f"{args.blur:g} px, seed {args.seed}, {args.moments} moments"
    print(f"{what}, {jax.devices()[0]}" + (f", cache {args.cache}" if args.cache else ""))
    print(
        f"first fit {figures['first_fit_s']} s (warm {figures['warm_fit_s']} s): "
        f"{figures['compilations']} compilations, XLA {figures['xla_s']} s, "
        f"lowering {figures['lowering_s']} s, tracing {figures['tracing_s']} s"
    )
    for name, (n, s) in top:
        print(f"  {n:4d} × {s:7.2f} s  {name}")
    if second is not None:
        print(
            f"then seed {second['seed']}: {second['fit_s']} s, {second['compilations']} "
            f"compilations, XLA {second['xla_s']} s"
        )
    print(json.dumps(figures))
    return figures


if __name__ == "__main__":
    main()
