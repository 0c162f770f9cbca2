"""Where a dot's fit spends its time after compilation: LM stage by stage.

One of Table 1's captures (`jaxblur.synth.synthesize`: one canonical dot, 16 moments) is
fitted by `pipeline.fit_capture` as `jaxblur fit` does, first to compile, then `--repeats`
times more; each call of the LM stage that the search makes (`search.fit_stage`, wrapped
here to time it to completion) is listed with its steps, its wall time, the time a step and
the thread it ran in (the race's starts run in `search.default_workers()` threads at once,
so the stages' times add up to more than the dot's). Then each camera's image and its
Jacobian (`render.mean_coverage_jacobian`), the image alone as the primal renders it, and one
linearisation of the whole residual vector (what an LM step costs besides its small linear
algebra), timed at the problem's start; beside them the coverage kernel vmapped over the
sub-samples on one fixed patch, nothing sliced or placed (the scan's arithmetic alone).

    python experiments/stage_profile.py                 # 10 px, seed 1
    python experiments/stage_profile.py --blur 30 --seed 2 --repeats 3

The last printed line is one JSON object: dot_s (the fastest repeat's `fit_capture`), steps,
stages ([kind, steps, ms] of that repeat, "mono" for a fit that weights one camera only),
and the component times in ms.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import threading
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import jaxblur  # noqa: F401  (float64)
from jaxblur import fit, search
from jaxblur.io import load_capture
from jaxblur.pipeline import fit_capture
from jaxblur.prepare import prepare_capture
from jaxblur.render import coverage, smp
from jaxblur.render.rays import patch_shape
from jaxblur.synth import synthesize


def _timed_stages(log: list):
    """Wrap the search's stage so that each call is logged (kind, steps, seconds, thread)."""
    inner = search.fit_stage
    lock = threading.Lock()

    def stage(problem, config, stop):
        t = time.perf_counter()
        out = jax.block_until_ready(inner(problem, config, stop))
        dt = time.perf_counter() - t
        mono = not all(bool(np.any(np.asarray(w) > 0)) for w in problem.weight)
        with lock:
            log.append(
                ("mono" if mono else "stereo", int(out.steps), dt, threading.current_thread().name)
            )
        return out

    search.fit_stage = stage
    return inner


def _median_ms(f, *args, n: int = 20) -> float:
    jax.block_until_ready(f(*args))
    ts = []
    for _ in range(n):
        t = time.perf_counter()
        jax.block_until_ready(f(*args))
        ts.append(time.perf_counter() - t)
    return 1e3 * float(np.median(ts))


def components(capture) -> dict:
    """Each camera's image and Jacobian, the image alone (the primal's scan, not part of
    the Jacobian's), one linearisation (ms)."""
    p = fit.without_offsets(prepare_capture(capture).problems[0])
    z = fit.initial_params(p)
    cD, cr, _ = fit.unpack(z, p)
    r_sub, D_sub = p.path.sub_poses(cD, cr)
    dpose = jnp.ones(r_sub.shape[:1] + (6, z.shape[0]))
    crop = p.crops[0]

    def linearised(z, p):
        r, lin = jax.linearize(lambda z: fit.residuals(z, p), z)
        return r, jax.vmap(lin, out_axes=1)(jnp.eye(z.shape[0]))

    # The kernel's arithmetic alone: every sub-sample on one fixed patch of the patch's
    # size, vmapped, nothing sliced or placed.
    hp, wp = patch_shape(crop)
    planes, ok = coverage.ray_planes(crop)
    planes, ok = planes[:, :, :hp, :wp], ok[:, :hp, :wp]

    def kernel(r, D):
        cov = coverage.coverage_kernel
        return jax.vmap(lambda r, D: cov(planes, ok, crop.origin, p.target.radius_mm, r, D, "box"))(
            r, D
        )

    return {
        "sub_samples": int(r_sub.shape[0]),
        "patch": [hp, wp],
        "kernel_vmapped_ms": _median_ms(jax.jit(kernel), r_sub, D_sub),
        "crop": list(crop.shape),
        "image_and_jacobian_ms": _median_ms(
            jax.jit(smp.mean_coverage_jacobian), crop, p.target, r_sub, D_sub, dpose
        ),
        "image_scan_ms": _median_ms(
            jax.jit(lambda g, t, r, D: smp._scan_samples(g, t, r, D, "box")[0]),
            crop,
            p.target,
            r_sub,
            D_sub,
        ),
        "linearisation_ms": _median_ms(jax.jit(linearised), z, p),
    }


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--blur", type=float, default=10.0, help="px of blur (default 10)")
    ap.add_argument("--seed", type=int, default=1, help="Table 1's seed (default 1)")
    ap.add_argument("--repeats", type=int, default=3, help="timed fits after the first (3)")
    args = ap.parse_args(argv)
    folder = Path(tempfile.mkdtemp(prefix="jaxblur-stages-")) / "cap"
    synthesize(folder, seed=args.seed, blur_px=args.blur, moments=16, n_targets=1)
    capture = load_capture(folder)
    log: list = []
    inner = _timed_stages(log)
    try:
        fit_capture(capture)  # compiles
        runs = []
        for _ in range(args.repeats):
            log.clear()
            t = time.perf_counter()
            fit_capture(capture)
            runs.append((time.perf_counter() - t, list(log)))
    finally:
        search.fit_stage = inner
    dot_s, stages = min(runs, key=lambda r: r[0])
    print(
        f"{args.blur:g} px, seed {args.seed}: a dot {dot_s:.2f} s (the fastest of {args.repeats})"
    )
    print("| stage | steps | ms | ms a step | thread |")
    print("| --- | --- | --- | --- | --- |")
    for kind, steps, dt, thread in stages:
        print(f"| {kind} | {steps} | {1e3 * dt:.0f} | {1e3 * dt / max(steps, 1):.1f} | {thread} |")
    parts = components(capture)
    print(
        f"{sum(s[1] for s in stages)} steps in {len(stages)} stages; at the start, "
        f"{parts['sub_samples']} sub-samples on {parts['crop']} crops: a camera's image and "
        f"Jacobian {parts['image_and_jacobian_ms']:.1f} ms (the image alone "
        f"{parts['image_scan_ms']:.1f} ms; the kernel vmapped over the sub-samples on one "
        f"{parts['patch']} patch {parts['kernel_vmapped_ms']:.1f} ms), one linearisation "
        f"{parts['linearisation_ms']:.1f} ms"
    )
    out = {
        "dot_s": dot_s,
        "steps": sum(s[1] for s in stages),
        "stages": [[k, s, round(1e3 * dt, 1)] for k, s, dt, _ in stages],
        **parts,
    }
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
