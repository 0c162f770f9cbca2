"""Sequences: accuracy against the truth and throughput, one process against two.

Synthetic sequences (`jaxblur.synth.synthesize_sequence`: markers on a spinning disc or a
vibrating beam, rendered at high fidelity over the continuous motion) are fitted as
`jaxblur fit SEQ --out DIR` does (`sequence.fit_sequence`, then `finish_sequence`:
linking, the continuity check and its refits), and scored against truth_trajectories.csv:

- ids: a track whose dots are not all the same truth marker is a swap;
- direction: the share of dot-frames whose order is "resolved", among those that move at
  least 2 px in the left image, and whether the resolved order is the truth's;
- path: the per-moment error ‖D − D_true‖ against the bound √(sd_x² + sd_y² + sd_z²), as
  the mean error over the mean bound (the single-pair ratio of docs/results.md);
- velocity: the same for (vx, vy, vz) against the analytic dD/dt;
- quality: good / suspect / failed, and the good dots beyond 3× their bound.

Throughput: the dots fitted per second after the first frame (which compiles), in one
process (the search's starts in threads: dots_per_s_dot_by_dot), for each `--chains` value
in turn (`fit_sequence(chain=)`; default 8, then 1: every frame searched alone), each scored
as above (the per-seed rows' "chains"; the main figures are the first value's); and, on the
first seed,
`jaxblur fit` from the compile cache the first run filled, in one process (two threads for
a dot's starts) and with the frames shared by two processes (`--processes 2`,
`jax.distributed` on 127.0.0.1, one CPU device and one thread each): dots per second of
wall time, process start and loading included. The in-process vmapped batch
(`Settings(batch=True)`) is not timed: on 2 CPU cores its compilation alone takes more than
6 minutes for 3 dots.
`--rss 40 200`: peak RSS of `jaxblur fit` on sequences of that many frames (one marker).

    python experiments/bench_sequence.py                       # 3 seeds, 40 frames, disc
    python experiments/bench_sequence.py --seeds 0 --frames 8  # a quick look

The last line is one JSON object: dots_per_s (two processes), dots_per_s_cli_one_process,
dots_per_s_dot_by_dot (in process, after compilation),
compile_s, frames, direction_resolved (share of moving dot-frames), id_swaps, path_ratio,
velocity_ratio, and per-seed rows.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import re
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import jaxblur
from jaxblur.io import load_sequence
from jaxblur.pipeline import Settings
from jaxblur.sequence import finish_sequence, fit_sequence
from jaxblur.synth import canonical_rig, synthesize_sequence

XYZ, VXYZ = ("x_mm", "y_mm", "z_mm"), ("vx_mm_s", "vy_mm_s", "vz_mm_s")
SD, VSD = ("sd_x_mm", "sd_y_mm", "sd_z_mm"), ("sd_vx_mm_s", "sd_vy_mm_s", "sd_vz_mm_s")


def _rows(path: Path) -> list[dict]:
    with open(path) as f:
        return list(csv.DictReader(f))


def _vec(row: dict, cols) -> np.ndarray:
    return np.array([float(row[c]) for c in cols])


def score(seq_dir: Path, out_dir: Path) -> dict:
    """The fitted trajectories of a sequence against its truth (see the module docstring)."""
    truth = json.loads((seq_dir / "truth.json").read_text())
    rig = canonical_rig(int(truth["seed"]))
    true = {
        (int(r["id"]), int(r["frame"]), int(r["moment"])): r
        for r in _rows(seq_dir / "truth_trajectories.csv")
    }
    markers = sorted({k[0] for k in true})
    rows = _rows(out_dir / "trajectories.csv")
    frames_of: dict[tuple[int, int], list[dict]] = {}
    for r in rows:
        frames_of.setdefault((int(r["id"]), int(r["frame"])), []).append(r)
    swaps, err, bound, verr, vbound = 0, [], [], [], []
    moving = resolved = right_way = 0
    quality = {"good": 0, "suspect": 0, "failed": 0}
    good_beyond_3 = 0
    for tid in sorted({k[0] for k in frames_of}):
        seen = set()
        for (t, frame), fr in sorted(frames_of.items()):
            if t != tid:
                continue
            D = np.array([_vec(r, XYZ) for r in fr])
            c = D.mean(axis=0)
            m = min(
                markers,
                key=lambda m: np.linalg.norm(
                    c - np.mean([_vec(true[(m, frame, int(r["moment"]))], XYZ) for r in fr], axis=0)
                ),
            )
            seen.add(m)
            Dt = np.array([_vec(true[(m, frame, int(r["moment"]))], XYZ) for r in fr])
            Vt = np.array([_vec(true[(m, frame, int(r["moment"]))], VXYZ) for r in fr])
            e = np.linalg.norm(D - Dt, axis=1)
            b = np.linalg.norm(np.array([_vec(r, SD) for r in fr]), axis=1)
            ve = np.linalg.norm(np.array([_vec(r, VXYZ) for r in fr]) - Vt, axis=1)
            vb = np.linalg.norm(np.array([_vec(r, VSD) for r in fr]), axis=1)
            err += e.tolist()
            bound += b.tolist()
            verr += ve.tolist()
            vbound += vb.tolist()
            q = fr[0]["quality"]
            quality[q] = quality.get(q, 0) + 1
            good_beyond_3 += q == "good" and e.mean() > 3 * b.mean()
            uv = np.asarray(rig.left.project(Dt[[0, -1]]))
            if np.linalg.norm(uv[1] - uv[0]) >= 2.0:
                moving += 1
                if fr[0]["direction"] == "resolved":
                    resolved += 1
                    rev = np.linalg.norm(D[::-1] - Dt, axis=1).mean()
                    right_way += e.mean() < rev
        swaps += len(seen) > 1
    return {
        "tracks": len({k[0] for k in frames_of}),
        "markers": len(markers),
        "id_swaps": swaps,
        "dot_frames": len(frames_of),
        "moving": moving,
        "direction_resolved": resolved / max(moving, 1),
        "resolved_right_way": right_way / max(resolved, 1),
        "path_error_mm": float(np.mean(err)),
        "path_bound_mm": float(np.mean(bound)),
        "path_ratio": float(np.mean(err) / np.mean(bound)),
        "velocity_error_mm_s": float(np.mean(verr)),
        "velocity_bound_mm_s": float(np.mean(vbound)),
        "velocity_ratio": float(np.mean(verr) / np.mean(vbound)),
        "quality": quality,
        "good_beyond_3x": int(good_beyond_3),
        "join_gain": join_gain(rows),
    }


def join_gain(rows: list[dict]) -> float:
    """What a joint fit of consecutive frames with continuity as a prior could gain, at
    most, where it gains most: at each frame's first moment, the ratio of its own sd to
    the sd after fusing it with the previous frame's last moment carried across the gap
    (position sd and, times half the gap, both velocity sds; the motion's jerk over the
    gap, which adds to the carried sd, left out). Mean over the joins, per axis."""
    by = {}
    for r in rows:
        by.setdefault((int(r["id"]), int(r["frame"])), []).append(r)
    gains = []
    for (tid, k), fr in by.items():
        prev = by.get((tid, k - 1))
        if prev is None:
            continue
        a, b = prev[-1], fr[0]
        gap = float(b["time_s"]) - float(a["time_s"])  # last moment to first: the gap
        s_own = _vec(b, SD)
        s_pred2 = _vec(a, SD) ** 2 + (0.5 * gap) ** 2 * (_vec(a, VSD) ** 2 + _vec(b, VSD) ** 2)
        fused = 1.0 / np.sqrt(1.0 / s_own**2 + 1.0 / s_pred2)
        gains.append(np.mean(s_own / fused))
    return float(np.mean(gains)) if gains else float("nan")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def cli_wall(seq_dir: Path, out_dir: Path, cache: Path, processes: int, workers: int) -> float:
    """Wall seconds of `jaxblur fit SEQ` in `processes` processes (`--processes`, on
    localhost), each with `workers` threads for a dot's starts, from the compile cache."""
    env = dict(os.environ, JAXBLUR_CACHE_DIR=str(cache))
    address = f"127.0.0.1:{_free_port()}"
    command = [sys.executable, "-m", "jaxblur", "fit", str(seq_dir), "--out", str(out_dir)]
    command += ["-q", "--workers", str(workers), "--processes", str(processes)]
    command += ["--coordinator", address]
    t0 = time.perf_counter()
    procs = [
        subprocess.Popen(
            command + ["--process-id", str(i)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )
        for i in range(processes)
    ]
    outs = [p.communicate() for p in procs]
    wall = time.perf_counter() - t0
    for p, (_, err) in zip(procs, outs, strict=True):
        if p.returncode not in (0, 1):
            raise RuntimeError(f"jaxblur fit failed ({p.returncode}): {err[-2000:]}")
    return wall


def peak_rss_mb(seq_dir: Path, out_dir: Path, cache: Path) -> float:
    """Peak resident memory (MiB) of one `jaxblur fit` process on a sequence."""
    code = (
        "import resource, sys; from jaxblur.cli import main; rc = main(sys.argv[1:]); "
        "print('RSS', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)"
    )
    env = dict(os.environ, JAXBLUR_CACHE_DIR=str(cache))
    p = subprocess.run(
        [sys.executable, "-c", code, "fit", str(seq_dir), "--out", str(out_dir), "-q"],
        capture_output=True, text=True, env=env,
    )  # fmt: skip
    m = re.search(r"RSS (\d+)", p.stdout)
    if m is None:
        raise RuntimeError(f"jaxblur fit failed: {p.stderr[-2000:]}")
    return int(m.group(1)) / 1024.0


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--markers", type=int, default=3)
    ap.add_argument("--motion", choices=("disc", "beam"), default="disc")
    ap.add_argument("--blur", type=float, default=10.0, help="peak blur per exposure, px")
    ap.add_argument("--rate", type=float, default=2000.0, help="frame rate, Hz")
    ap.add_argument("--exposure", type=float, default=None, help="s (default: half the period)")
    ap.add_argument("--moments", type=int, default=16)
    ap.add_argument("--rss", type=int, nargs="*", default=[], help="frame counts for peak RSS")
    ap.add_argument(
        "--chains",
        type=int,
        nargs="+",
        default=[8, 1],
        help="`fit_sequence(chain=)` values, each fitted in turn (the first gives the main "
        "figures; 1: every frame searched alone)",
    )
    ap.add_argument("--no-two", action="store_true", help="skip the two-process run")
    ap.add_argument("--keep", type=Path, default=None, help="keep the sequences and outputs here")
    args = ap.parse_args(argv)
    exposure = args.exposure or 0.5 / args.rate
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp) if args.keep is None else args.keep
        tmp.mkdir(parents=True, exist_ok=True)
        cache = tmp / "cache"
        jaxblur.enable_compile_cache(cache)
        for seed in args.seeds:
            seq_dir = tmp / f"seq{seed}"
            t0 = time.perf_counter()
            synthesize_sequence(
                seq_dir, seed=seed, blur_px=args.blur, frames=args.frames,
                frame_rate_hz=args.rate, exposure_s=exposure, motion=args.motion,
                n_markers=args.markers, moments=args.moments,
            )  # fmt: skip
            render_s = time.perf_counter() - t0
            seq = load_sequence(seq_dir)
            by_chain = {}
            for chain in args.chains:
                events = []
                out = tmp / f"out{seed}_chain{chain}"
                run = fit_sequence(seq, out, Settings(), on_frame=events.append, chain=chain)
                t1 = time.perf_counter()
                summary = finish_sequence(seq, out, Settings(), shapes=run.shapes)
                finish_s = time.perf_counter() - t1
                fitted = [e for e in events if e.stage == "fitted"]
                later = fitted[1:]
                dots = sum(e.dots for e in later)
                secs = sum(e.seconds for e in later)
                by_chain[chain] = {
                    "first_frame_s": fitted[0].seconds,
                    "compile_count": run.compile_count,
                    "compiles_after_first": run.compiles_after_first,
                    "dots_per_s_dot_by_dot": dots / secs,
                    "median_frame_s": float(np.median([e.seconds for e in later])),
                    "finish_s": finish_s,
                    "repaired": summary.get("repaired", []),
                    **score(seq_dir, out),
                }
                print(f"seed {seed}, chain {chain}: {json.dumps(by_chain[chain], default=float)}")
            row = {"seed": seed, "render_s": render_s, **by_chain[args.chains[0]]}
            # The later chains run warm: their first frame compiles nothing.
            row["compile_s"] = row["first_frame_s"] - row["median_frame_s"]
            row["chains"] = {str(c): v for c, v in by_chain.items()}
            if not args.no_two and seed == args.seeds[0]:
                # The command line from the warm cache: one process (two threads for a
                # dot's starts) against two processes (one thread each), same frames.
                for key, procs, workers in (("one", 1, 2), ("two", 2, 1)):
                    wall = cli_wall(seq_dir, tmp / f"{key}{seed}", cache, procs, workers)
                    row[f"cli_{key}_process_wall_s"] = wall
                    row[f"dots_per_s_cli_{key}_process"] = summary["dot_frames"] / wall
            rows.append(row)
            print(json.dumps({k: v for k, v in row.items()}, default=float))
        rss = {}
        for n in args.rss:
            seq_dir = tmp / f"rss{n}"
            synthesize_sequence(
                seq_dir, seed=0, blur_px=args.blur, frames=n, frame_rate_hz=args.rate,
                exposure_s=exposure, motion=args.motion, n_markers=1, moments=args.moments,
            )  # fmt: skip
            rss[str(n)] = peak_rss_mb(seq_dir, tmp / f"rss_out{n}", cache)
            print(f"peak RSS, {n} frames: {rss[str(n)]:.0f} MiB")

    def mean(key):
        return float(np.mean([r[key] for r in rows]))

    out = {
        "machine": f"{os.cpu_count()} CPU cores, {sys.platform}",
        "frames": args.frames,
        "markers": args.markers,
        "motion": args.motion,
        "dots_per_s": None if args.no_two else rows[0]["dots_per_s_cli_two_process"],
        "dots_per_s_cli_one_process": None
        if args.no_two
        else rows[0]["dots_per_s_cli_one_process"],
        "dots_per_s_dot_by_dot": mean("dots_per_s_dot_by_dot"),
        # The first seed's: the later ones reuse its compiled fit (one process).
        "compile_s": rows[0]["compile_s"],
        "direction_resolved": mean("direction_resolved"),
        "id_swaps": int(sum(r["id_swaps"] for r in rows)),
        "path_ratio": mean("path_ratio"),
        "velocity_ratio": mean("velocity_ratio"),
        "peak_rss_mb": rss,
        "seeds": rows,
    }
    print(json.dumps(out, default=float))
    return out


if __name__ == "__main__":
    main()
