"""A sequence's frames fitted with and without reading the next frame ahead, in one process.

`fit_sequence(read_ahead=True)` (the default) reads, detects and prepares frame k + 1 in a
thread while frame k fits; `read_ahead=False` does it in turn. The same frames are fitted
`--rounds` times each way, the order alternating from round to round (this 2-core
machine's speed drifts by a third within minutes: only alternated runs compare), each into
a fresh folder, after one fit of the frames before them (which compiles, or loads what the
compile cache holds). The frame files of the two ways are compared, all but their timings.

    python experiments/bench_read_ahead.py                   # disc seed 0, frames 8-23
    python experiments/bench_read_ahead.py --motion beam --seed 0 --rounds 4
    python experiments/bench_read_ahead.py --sequence SEQ --first 8 --count 16

Without `--sequence`, the sequence is `jaxblur.synth.synthesize_sequence`'s, as
experiments/bench_sequence.py renders it (3 markers, 10 px, 2 kHz, half-period exposure,
16 moments). The last line is one JSON object: read_ahead_s and in_turn_s (each round's
seconds for the frames, the shape probe included), ratio (mean in turn over mean read
ahead), dots_per_s_read_ahead, dots_per_s_in_turn, same_files.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import jaxblur
from jaxblur.io import load_sequence
from jaxblur.sequence import fit_sequence
from jaxblur.synth import synthesize_sequence

_TIMINGS = ("seconds",)


def _untimed(x):
    """A result with its timings dropped (the rest must agree to the bit)."""
    if isinstance(x, dict):
        return {k: _untimed(v) for k, v in x.items() if k not in _TIMINGS}
    if isinstance(x, list):
        return [_untimed(v) for v in x]
    return x


def _files(out: Path) -> dict[str, object]:
    return {p.name: _untimed(json.loads(p.read_text())) for p in sorted(out.glob("frame_*.json"))}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sequence", type=Path, default=None, help="a sequence folder to fit")
    ap.add_argument("--motion", choices=("disc", "beam"), default="disc")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--first", type=int, default=8, help="frames fitted once before (compile)")
    ap.add_argument("--count", type=int, default=16, help="frames timed")
    ap.add_argument("--rounds", type=int, default=4)
    args = ap.parse_args(argv)
    jaxblur.enable_compile_cache()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        folder = args.sequence
        if folder is None:
            folder = tmp / "seq"
            synthesize_sequence(
                folder, seed=args.seed, blur_px=10.0, frames=args.first + args.count,
                frame_rate_hz=2000.0, exposure_s=2.5e-4, motion=args.motion, n_markers=3,
                moments=16,
            )  # fmt: skip
        seq = load_sequence(folder)
        frames = list(seq.frames)
        fit_sequence(seq, tmp / "warm", frames=frames[: args.first])
        timed = frames[args.first : args.first + args.count]
        seconds: dict[bool, list[float]] = {True: [], False: []}
        dots: dict[bool, int] = {}
        files: dict[bool, dict] = {}
        for r in range(args.rounds):
            for ahead in (True, False) if r % 2 == 0 else (False, True):
                out = tmp / f"{'ahead' if ahead else 'turn'}{r}"
                events = []
                t0 = time.perf_counter()
                fit_sequence(seq, out, frames=timed, read_ahead=ahead, on_frame=events.append)
                seconds[ahead].append(time.perf_counter() - t0)
                dots[ahead] = sum(e.dots for e in events if e.stage == "fitted")
                files[ahead] = _files(out)
                print(f"round {r}, read ahead {ahead!s:5}: {seconds[ahead][-1]:6.2f} s", flush=True)
    ahead_s, turn_s = statistics.mean(seconds[True]), statistics.mean(seconds[False])
    figures = {
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs",
        "sequence": str(args.sequence) if args.sequence else f"{args.motion} seed {args.seed}",
        "frames": [timed[0], timed[-1]] if timed else [],
        "read_ahead_s": [round(s, 2) for s in seconds[True]],
        "in_turn_s": [round(s, 2) for s in seconds[False]],
        "ratio": turn_s / ahead_s,
        "dots_per_s_read_ahead": dots[True] / ahead_s,
        "dots_per_s_in_turn": dots[False] / turn_s,
        "same_files": files[True] == files[False],
    }
    print(json.dumps(figures))
    return figures


if __name__ == "__main__":
    main()
