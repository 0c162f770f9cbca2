"""Capture folder in, result.json out: detection, initial paths, fits, and the CLI around them.

This is the edge of the package (files, progress, warnings); the physics is in `fit` and
`render`. All targets of one capture are fitted on crops of one common size and one
substep count, so the fit compiles once per capture and not once per dot.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import __version__
from .detect import DetectionError, Target, find_targets, initial_path
from .fit import (
    FitConfig,
    FitProblem,
    FitResult,
    fit_batch,
    moment_step_px,
    monocular,
    prepare_problem,
    shot_gain,
    solve,
    stack_problems,
    streak_misfit,
)
from .io import Capture, load_capture, write_result
from .render import DotTarget, moment_times, patch_for, ring_for, substeps_for

__all__ = [
    "FittedTarget",
    "PreparedCapture",
    "prepare_capture",
    "fit_capture",
    "default_workers",
    "result_dict",
    "add_fit_arguments",
    "add_demo_arguments",
]


@dataclass
class FittedTarget:
    """One target's detection, windows and fit; `model` names the path model kept
    (`model_name`)."""

    id: int
    target: Target
    windows: tuple[tuple[int, int, int, int], tuple[int, int, int, int]]
    result: FitResult
    seconds: float
    model: str = ""
    gain: float | None = None  # the shot-noise gain its pixels were weighted with, if any


def model_name(config: FitConfig, result: FitResult) -> str:
    """The path model a fit kept: "arc", "poly<degree>" (e.g. "poly4"), "spline", "free"."""
    if config.path == "arc" or (config.path == "poly" and int(result.degree) == -1):
        return "arc"
    return f"poly{int(result.degree)}" if config.path == "poly" else config.path


class _Progress:
    """A one-line progress bar on stderr (no dependency; silent when disabled)."""

    def __init__(self, total: int, label: str, enabled: bool = True):
        self.total, self.label, self.enabled, self.n = total, label, enabled, 0
        self.t0 = time.perf_counter()
        self._draw()

    def _draw(self, note: str = ""):
        if not self.enabled:
            return
        width = 24
        done = int(width * self.n / max(self.total, 1))
        el = time.perf_counter() - self.t0
        bar = "#" * done + "." * (width - done)
        print(
            f"\r{self.label} [{bar}] {self.n}/{self.total} {el:6.1f}s {note}",
            end="",
            file=sys.stderr,
        )

    def update(self, note: str = ""):
        self.n += 1
        self._draw(note)

    def close(self):
        if self.enabled:
            print(file=sys.stderr)


def _window(crop, size: tuple[int, int], shape: tuple[int, int]) -> tuple[int, int, int, int]:
    """A window of the common `size` (w, h) centred on a detector crop, inside the image."""
    w, h = size
    H, W = shape
    cu = crop.u0 + crop.width / 2.0
    cv = crop.v0 + crop.height / 2.0
    u0 = int(np.clip(round(cu - w / 2.0), 0, max(W - w, 0)))
    v0 = int(np.clip(round(cv - h / 2.0), 0, max(H - h, 0)))
    return u0, v0, min(w, W), min(h, H)


def _round_up(x: float, m: int = 16) -> int:
    return int(m * np.ceil(x / m))


@dataclass
class PreparedCapture:
    """A capture's dots ready to fit: detections, crop windows and `FitProblem`s.

    All problems share one crop size, one substep count and one evaluation window, so they
    share one compiled fit and can be stacked for `fit_batch`. `problems` start from the
    streak-end path, `alternatives` from its constant-depth variant (`_view_start`);
    `problem_for` builds a dot's problem from any other start on the same crops, and
    `rebuilt` the same problems with another noise model or PSF search (`inits`: each
    dot's streak-end path).
    """

    targets: list[Target]
    windows: list[tuple[tuple[int, int, int, int], tuple[int, int, int, int]]]
    problems: list[FitProblem]
    skipped: list[dict]
    substeps: int
    alternatives: list[FitProblem] = dataclasses.field(default_factory=list)
    capture: Capture | None = None
    config: FitConfig | None = None
    window: int | None = None
    ring: int | None = None
    gain: float | None = None
    inits: list[tuple[np.ndarray, np.ndarray]] = dataclasses.field(default_factory=list)
    psf_search: bool = False

    def rebuilt(self, **changes) -> PreparedCapture:
        """The same dots, detections and starts, their problems built again with
        `changes` to `gain` and `psf_search` (`fit.prepare_problem`)."""
        prep = dataclasses.replace(self, **changes, problems=[], alternatives=[])
        for k, (tg, (r0, D0)) in enumerate(zip(prep.targets, prep.inits, strict=True)):
            prep.problems.append(prep.problem_for(k, r0, D0))
            prep.alternatives.append(prep.problem_for(k, r0, _view_start(prep.capture, tg, D0, 0)))
        return prep

    def problem_for(self, k: int, r0: np.ndarray, D0: np.ndarray) -> FitProblem:
        """Dot k's problem (same crops, substeps and window) from the start (r0, D0)."""
        cap = self.capture
        return prepare_problem(
            cap.rig,
            (cap.left, cap.right),
            self.windows[k],
            DotTarget(cap.radius_mm, cap.polarity),
            np.asarray(r0),
            np.asarray(D0),
            self.config,
            levels=(0.0, float(2**cap.bit_depth - 1)),
            substeps=self.substeps,
            window=self.window,
            ring=self.ring,
            gain=self.gain,
            psf_search=self.psf_search,
        )[0]


def prepare_capture(
    capture: Capture,
    config: FitConfig | None = None,
    *,
    moments: int | None = None,
    gain: float | None = None,
) -> PreparedCapture:
    """Detect and match every dot, triangulate initial paths, and build their problems.

    Dots whose streak touches the image border are skipped with a warning (a cut streak
    would bias the fit) and listed in `skipped`; saturated pixels get zero weight. `gain`
    (gray levels per electron): weight the pixels by shot noise too (`fit.prepare_problem`).
    """
    config = FitConfig() if config is None else config
    n = int(moments or capture.moments)
    search = find_targets(
        capture.rig,
        capture.left,
        capture.right,
        capture.radius_mm,
        capture.polarity,
        hints=capture.hints,
        bit_depth=capture.bit_depth,
        names=(str(capture.folder / "left.png"), str(capture.folder / "right.png")),
    )
    skipped = [
        {"reason": s.reason, "hint": None if s.hint is None else np.asarray(s.hint).tolist()}
        for s in search.skipped
    ]
    usable: list[Target] = []
    for tg in search.targets:
        if "touches_border" in tg.flags:
            msg = (
                f"target at left {np.round(tg.left.centroid, 1).tolist()} touches the image "
                "border: skipped"
            )
            warnings.warn(msg, stacklevel=2)
            skipped.append(
                {"reason": "touches_border", "left_px": np.asarray(tg.left.centroid).tolist()}
            )
            continue
        usable.append(tg)
    # Each dot's straight start; a dot that has none (its blob centres triangulate behind a
    # camera, or its streak's ends cannot be undistorted) is skipped and listed, as a dot
    # cut by the border is, and the others are fitted.
    started, inits = [], []
    for tg in usable:
        try:
            inits.append(initial_path(capture.rig, tg.left, tg.right, n, capture.radius_mm))
        except DetectionError as err:
            where = np.round(tg.left.centroid, 1).tolist()
            warnings.warn(f"target at left {where}: no initial path ({err}): skipped", stacklevel=2)
            skipped.append({"reason": "no_initial_path", "left_px": where, "detail": str(err)})
            continue
        started.append(tg)
    usable = started
    if not usable:
        return PreparedCapture([], [], [], skipped, 0)
    shape = capture.left.shape
    # One crop size, one substep count, one evaluation window and one Jacobian ring (static
    # sizes: they key the compilation) for all dots: one compilation per capture.
    w = _round_up(max(max(t.crop_left.width, t.crop_right.width) for t in usable))
    h = _round_up(max(max(t.crop_left.height, t.crop_right.height) for t in usable))
    target = DotTarget(capture.radius_mm, capture.polarity)
    S = config.substeps or substeps_for(max(moment_step_px(capture.rig, D0) for _r0, D0 in inits))
    window = max(
        patch_for(cam, target, D0, margin_px=6.0)
        for _r0, D0 in inits
        for cam in capture.rig.cameras
    )
    ring = max(ring_for(cam, target, D0) for _r0, D0 in inits for cam in capture.rig.cameras)
    windows = [
        (_window(tg.crop_left, (w, h), shape), _window(tg.crop_right, (w, h), shape))
        for tg in usable
    ]
    prep = PreparedCapture(
        usable,
        windows,
        [],
        skipped,
        S,
        [],
        capture=capture,
        config=config,
        window=window,
        ring=ring,
        inits=inits,
    )
    return prep.rebuilt(gain=gain)


def _view_start(capture: Capture, tg: Target, D: np.ndarray, camera: int) -> np.ndarray:
    """A start from one view: the image of path D in `camera`, put at one depth (that of
    the triangulated blob centres, along that camera's axis).

    On short or folded streaks the stereo start is unreliable in depth: a tilted dot's
    ellipse reads as ~5 px of motion with different axes in the two views, so the two
    "ends" triangulate at different depths (12 mm apart on a 3 px capture), and the
    images hardly constrain that depth trend afterwards. A start that keeps one view's
    image path and no depth trend leaves the fit only the depth to find.
    """
    return np.asarray(
        _view_points(
            capture.rig,
            camera,
            jnp.asarray(tg.left.centroid),
            jnp.asarray(tg.right.centroid),
            jnp.asarray(D),
        )
    )


@eqx.filter_jit
def _view_points(rig, camera: int, left_px, right_px, D):
    # Jitted: run eagerly, the triangulation and the iterative undistortion compiled their
    # loops anew on every call, ~1.4 s a start (most of a small dot's whole fit).
    cam = rig.cameras[camera]
    z = cam.depth(rig.triangulate(left_px, right_px))
    _, dirs, _ = cam.pixel_rays(cam.project(D))
    # Rays from the camera centre, scaled to camera-frame depth z (their z component is 1).
    return cam.center + z * dirs


def _second_wins(a: FitResult, b: FitResult) -> bool:
    """Of two fits of the same dot, whether the second has the smaller AIC (χ² + 2k, see
    `FitConfig.degree`); within 2 of each other (no evidence either way), the second."""
    return not bool(a.aic < b.aic - 2.0)


STARTS = (1, 2, 4)
# With the two view starts (starts=2), a dot whose best race fit leaves residuals above this
# multiple of the noise (χ²/n > 1.56) is raced again from the two stereo starts: the view
# starts' winners measured 0.97–1.09 σ at degree 2 on Table 1's 30 captures, and a monocular
# fit that went astray (3 px seed 4, left view: 5.6 σ, 4.5 mm off) is far above it.
FALLBACK_RMS = 1.25
# A kept fit whose residual RMS exceeds this multiple of the background σ warns: the fit
# weights every pixel by that σ (or, given the gain, by its shot noise too), so its D_sd
# and bound hold only where the residuals are at that noise. Measured
# (experiments/robustness.py, 10 px, 3 seeds a variant): 1.00 on canonical, dark, σ = 4,
# 16-bit, 8-moment and 3 mm captures (Table 1's 30: 0.96–1.05); with shot noise (gain
# 0.05: σ ≈ 3.7 on the dot against 2.2 on the background) 1.09–1.16, and errors 1.40× the
# bound (with `gain=0.05` given: 1.00, and 0.98×).
MISFIT_RMS = 1.1
# `fit_capture(gain="auto")` (the default) refits a capture with the shot-noise weights of
# `fit.shot_gain`'s estimate, pooled over its dots, when that estimate is both significant
# (> AUTO_GAIN_Z standard errors) and large enough to matter (the extra variance it puts
# on the brightest dot pixels > AUTO_GAIN_VAR × σ²). Measured (10 px, one dot a capture):
# on Table 1's 30 canonical captures (Gaussian σ = 2) |z| ≤ 1.5 and the extra variance
# −0.08…+0.11 σ²; on shot-noise captures of gain 0.01 / 0.02 / 0.05 (seeds 0–2) the
# estimates 0.009–0.012 / 0.018–0.022 / 0.047–0.055, z 4.9–14.3, extra 0.36–2.1 σ².
AUTO_GAIN_Z = 4.0
AUTO_GAIN_VAR = 0.2
# A capture whose dots' fitted PSF (the median over converged dots of the larger of the
# two cameras' variances, `FitConfig.psf`) exceeds this (px²; a Gaussian σ of 0.32 px) is
# fitted again with the PSF free during the whole search (`fit.prepare_problem(
# psf_search=)`), and each dot keeps the fit with the lower AIC. The search holds the PSF
# sharp, as a free PSF from a straight start can trade for the path (a 3 px dot of Table
# 1 went to 0.64 mm against 0.14 held); but a search that lacks a real blur picks the
# wrong model and basin (σ = 0.7 px: 0.62 mm against 0.06 with the PSF free). Table 1's
# captures fit |v| ≤ 0.03 px².
PSF_SEARCH_VAR = 0.1
# The race's fits at the lowest degree stop after this many LM steps. On Table 1's 30
# captures the winning start's race fit took 4–11 steps; the four losers that took more
# than 20 (34, 52, 87 and 92 steps: a start in the wrong basin grinding on, most of such a
# dot's time) ended 815 to 140 000 above the winner's AIC. A capped fit's χ² only bounds
# where it would end; if it wins anyway it goes on from where it stopped (and, not
# converged, brings in the stereo starts: `_fits_badly`).
RACE_STEPS = 20
# A dot whose fitted normal turns by more than this over the exposure (rad, the largest
# change of rx or ry from the first moment to the last) is fitted once more from its own
# path with the tilt reversed in time (the normal of moment i that of moment N + 1 − i),
# all stages, and keeps the fit with the lower AIC. From a start that faces the rig the
# direction in which the tilt changes is a coin toss that the path then follows: a dot
# whose normal turned by 0.3 rad (experiments/robustness.py, "tumble", seed 1) ended
# 0.36 mm off, AIC 4937.7, where the fit from its reversed tilt found the arc at 4769.5,
# 0.041 mm (the fit started from the truth: the same). Below the threshold the two basins
# are one (Table 1's tilts turn by at most 0.05 rad).
TILT_REVERSAL_RAD = 0.05
# A kept fit that leaves the dot's streak unexplained (`fit.streak_misfit`, χ² per pixel on
# the streak, above this) is raced once more from `LOOP_PHASES` closed-loop starts
# (`loop_starts`), and keeps the best of them where its AIC is lower. A near-full turn
# (290–360°, experiments/robustness.py "fullturn") seen nearly edge-on makes a streak that
# a back-and-forth path also draws: from the straight starts, 2 of 6 such dots at 10 px
# ended 1.7 mm off, in a folded path (misfit 3.1 and 1.9; AIC 7295 where the fit from
# the truth ends at 6073), and 2 of the 6 loop starts of one of them found the truth's
# minimum. The kept fits of Table 1's 30 captures and the other full turns measured
# 0.86–1.14 (its spread is the noise's and the border σ estimate's, a few %). A dot
# whose kept model is a polynomial though the arc was fitted is raced from them too: the
# arc was kept on all of Table 1's 30 dots (helical arcs), and a 3 px full turn ended
# 0.53 mm off at degree 6, misfit 1.07 (AIC 4697.8; its loop race: the arc, 4621.5,
# 0.045 mm, as the fit from the truth).
LOOP_MISFIT = 1.3
LOOP_PHASES = 6
# Each stage of a monocular fit (a view start) stops after this many LM steps. One view
# leaves a long, shallow valley (the moments' depth and spacing along the image path): at
# 30 px, seed 9's degree-4 stage ran to its 100 steps with χ² still falling (8943 after 5
# steps, 5985 after 40, 5746 after 100), yet the stereo fit from it needs only the depth.
# Measured on Table 1's nine captures with the longest monocular fits (30 px seeds 1, 3,
# 5, 8, 9; 3 px seeds 4, 9; 10 px seeds 8, 9): the same fitted paths to 1e-4 mm; where
# the cap bites, the two views' monocular steps 100–201 → 83–104 (30 px seeds 5, 8, 9,
# 10 px seed 9). A cap of 10 was too tight (3 px seed 9: 0.136 → 0.37 mm).
MONO_STEPS = 30
# A monocular fit's lowest-degree stage stops once an LM step lowers χ² by less than this
# (`FitProblem.stall_chi2`, 0.01 elsewhere); its next stage goes on from there at 0.01.
# Those last steps creep along one view's depth–tilt valley (the 15 px bench dot, left
# view, degree 2: χ² 8021 → 8016 over the last 15 of its 30 steps, 0.2–1.6 a step). On
# the bench dot: a whole dot's steps 82 → 62, the same path (0.0223 mm). Loose at the
# next stage as well (60 steps) moved 3 px seed 9 into another minimum (0.136 → 0.38 mm).
MONO_STALL = 2.0


def _race(prep, ks, run, lowest, which, best=None, best_problem=None, workers=1):
    """Race dots `ks` from the starts named in `which` ("ends", "depth", "left", "right";
    see `_multistart`) at degrees `lowest`: the winning fit and problem of each dot.
    `best`/`best_problem`: earlier winners to race against (raced first: a later start
    wins an AIC tie, `_second_wins`). Each start's fits (a view start's monocular stages,
    then its race fit) are independent of the other starts': with `workers` > 1 they run
    in that many threads (XLA runs a small fit's ops on one core, and releases the GIL)."""
    first = [prep.problems[k] for k in ks]
    # A view start needs the image path's shape, not its finest detail: the monocular
    # fits stop at the second-lowest candidate degree (4). On Table 1's 30 captures the
    # same errors to 1e-4 mm as with degree 6, 15–20 % fewer steps; degree 2 alone
    # was worse (3 px seeds 5 and 9: 0.20 and 0.43 mm against 0.02 and 0.14).
    cfg = prep.config or FitConfig()
    mono_degrees = sorted(set(cfg.degrees))[:2] if lowest is not None else None
    # The race's fits are final only when there are no higher stages (`lowest` None);
    # otherwise they only compare starts, and stop at RACE_STEPS (the winner goes on).
    race_kw = {} if lowest is None else {"uncertainty": False, "max_steps": RACE_STEPS}

    def start(name):
        """One start's problems for dots `ks`, and their race fits."""
        if name == "ends":
            ps = first
        elif name == "depth":
            ps = [prep.alternatives[k] for k in ks]
        else:
            c = ("left", "right").index(name)
            mono = [monocular(p, c, prep.capture.rig) for p in first]
            kw = {"arc": False, "uncertainty": False, "max_steps": MONO_STEPS}
            if mono_degrees is None:
                mono = run(mono, None, **kw)
            else:
                # The lowest degree only brings the path near: it stops at the looser
                # `MONO_STALL`; the next goes on from it at the usual threshold.
                near = run(mono, mono_degrees[:1], stall_chi2=MONO_STALL, **kw)
                mono = run(mono, mono_degrees[1:], near, **kw)
            ps = [
                prep.problem_for(
                    k,
                    np.asarray(m.r),
                    _view_start(prep.capture, prep.targets[k], np.asarray(m.D), c),
                )
                for k, m in zip(ks, mono, strict=True)
            ]
        return ps, run(ps, lowest, arc=False, **race_kw)

    if workers > 1 and len(which) > 1:
        with ThreadPoolExecutor(min(workers, len(which))) as pool:
            raced = list(pool.map(start, which))
    else:
        raced = [start(name) for name in which]
    if best is None:
        (best_problem, best), raced = raced[0], raced[1:]
        best, best_problem = list(best), list(best_problem)
    for ps, rs in raced:
        for j, (p, r) in enumerate(zip(ps, rs, strict=True)):
            if _second_wins(best[j], r):
                best[j], best_problem[j] = r, p
    return best, best_problem


def _tilt_turn(r: FitResult) -> float:
    """How far (rad) a fit's normal turns over the exposure (`TILT_REVERSAL_RAD`)."""
    rr = np.asarray(r.r)
    return float(np.max(np.abs(rr[-1, :2] - rr[0, :2])))


def loop_starts(D: np.ndarray, phases: int = LOOP_PHASES) -> list[np.ndarray]:
    """Closed-loop starts from a fitted path D (N, 3): the ellipse in the plane of D's two
    principal axes, of the same spread (a uniform sweep of a semi-axis a has standard
    deviation a/√2), swept once over the exposure from `phases` evenly spaced starting
    angles (`LOOP_MISFIT`). One sense of rotation: the other sense from angle φ is the
    time reversal of this one from another angle, and draws the same streak."""
    D = np.asarray(D, dtype=float)
    c = D.mean(axis=0)
    _, S, Vt = np.linalg.svd(D - c, full_matrices=False)
    a = S[:2] * np.sqrt(2.0 / len(D))
    sweep = 2.0 * np.pi * np.asarray(moment_times(len(D)))
    out = []
    for k in range(phases):
        phi = 2.0 * np.pi * k / phases + sweep
        out.append(c + a[0] * np.cos(phi)[:, None] * Vt[0] + a[1] * np.sin(phi)[:, None] * Vt[1])
    return out


def _fits_badly(r: FitResult) -> bool:
    """A race winner that did not converge or leaves residuals above `FALLBACK_RMS` σ."""
    return not (bool(r.converged) and float(r.residual_rms) <= FALLBACK_RMS * float(r.noise_sigma))


def default_workers() -> int:
    """Threads for a dot's starts (`fit_capture(workers=)`): the CPU cores this process
    may use, at most 4 (the most starts raced at once)."""
    try:
        n = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        n = os.cpu_count() or 1
    return max(1, min(n, 4))


def _multistart(
    prep: PreparedCapture, ks: list[int], run, starts: int = 2, workers: int | None = None
) -> list[FitResult]:
    """Fit dots `ks` of a prepared capture from several starts each; keep the smallest AIC.

    The starts: for each camera, the path of a fit to that camera's crop alone
    (`fit.monocular`) put at constant depth (`_view_start`); the streak-end path; its
    constant-depth variant. A straight stereo start can pair the moments of the two views
    wrongly (the two images are each explained, but the depth trend is reversed or
    folded), a local minimum that no small perturbation leaves; one view alone has no
    pairing to get wrong, and its path is a start from which the stereo fit only has the
    depth to find. `starts` = 2 (default): the two view starts, and the two stereo starts
    only for a dot whose best view start fits badly (not converged, or residual RMS above
    `FALLBACK_RMS` σ). On Table 1's 30 captures a stereo start never won the race (AIC
    27–79 000 above the best view start) and costs ~10 % of a dot's steps. 4: all four
    always; 1: the streak-end start alone (fastest, fails on short or folded streaks).

    With the default degree="auto", the starts race at the lowest candidate degree and
    only the winner goes on to the higher ones (`fit.solve(degrees=, best=)`): on Table
    1's 29 captures the start with the lowest χ² at degree 2 was always the one whose
    full staged fit had the lowest AIC, and the higher-degree stages are the long ones.
    The winner alone gets the arc stage (`FitConfig.arc`), as do fits from one start.
    A kept fit whose normal turns by more than `TILT_REVERSAL_RAD` is fitted once more,
    all stages, from its own path with the tilt reversed in time (lower AIC kept); one
    that leaves its streak unexplained or keeps a polynomial over the arc is raced from
    closed-loop starts around its path (`LOOP_MISFIT`, `loop_starts`; lower AIC kept).
    `run(problems, degrees=None, best=None, **kw)` fits a list of problems (one by one,
    or as one batch; the keywords as for `fit.solve`: `arc`, `uncertainty`,
    `max_steps`, `stall_chi2`) and returns their results. The monocular and race fits
    skip the uncertainty. The starts of a race run in `workers` threads (None:
    `default_workers()`), so `run` must be safe to call from several threads at once
    (`fit.solve` and `fit.fit_batch` are).
    """
    if starts not in STARTS:
        raise ValueError(f"`starts={starts!r}` must be one of {STARTS}")
    cfg = prep.config or FitConfig()
    race = cfg.path == "poly" and cfg.degree == "auto"
    lowest = [min(cfg.degrees)] if race else None
    which = {1: ("ends",), 2: ("left", "right"), 4: ("ends", "depth", "left", "right")}
    workers = default_workers() if workers is None else workers
    best, best_problem = _race(prep, ks, run, lowest, which[starts], workers=workers)
    bad = [j for j, b in enumerate(best) if _fits_badly(b)] if starts == 2 else []
    if bad:
        # The stereo starts, for the dots that neither view start fits (a monocular fit
        # gone astray in both views); no warning: the result is judged on its own.
        more, more_problem = _race(
            prep,
            [ks[j] for j in bad],
            run,
            lowest,
            ("ends", "depth"),
            best=[best[j] for j in bad],
            best_problem=[best_problem[j] for j in bad],
            workers=workers,
        )
        for j, r, p in zip(bad, more, more_problem, strict=True):
            best[j], best_problem[j] = r, p
    if race:
        higher = [d for d in sorted(set(cfg.degrees)) if d > lowest[0]]
        best = run(best_problem, higher, best)  # then the arc, with `config.arc`
    turned = [j for j, b in enumerate(best) if _tilt_turn(b) > TILT_REVERSAL_RAD]
    if turned:
        flipped = [
            prep.problem_for(ks[j], np.asarray(best[j].r)[::-1], np.asarray(best[j].D))
            for j in turned
        ]
        for j, alt in zip(turned, run(flipped), strict=True):
            if float(alt.aic) < float(best[j].aic):
                best[j] = alt
    if race:
        best = _loops(prep, ks, run, best, max(cfg.degrees), cfg.arc, workers)
    # Report the streak-end path as the initial path (the contract's initial_moments).
    first = [prep.problems[k] for k in ks]
    return [dataclasses.replace(b, r0=p.r0, D0=p.D0) for b, p in zip(best, first, strict=True)]


def _loops(prep, ks, run, best, degree: int, arc: bool, workers: int) -> list[FitResult]:
    """The dots whose kept fit leaves their streak unexplained (`LOOP_MISFIT`) or, with
    the arc fitted (`arc`), kept a polynomial over it, raced from the loop starts around
    their path at `degree` (`RACE_STEPS` each); the best goes on through the remaining
    stages (the arc, the PSF, the bound) and is kept where its AIC is lower."""
    looped = [
        j
        for j, (k, b) in enumerate(zip(ks, best, strict=True))
        if (arc and int(b.degree) >= 0) or streak_misfit(prep.problems[k], b) > LOOP_MISFIT
    ]
    if not looped:
        return best
    # Each dot's starts: its loops, at its kept fit's mean tilt.
    starts = {j: loop_starts(best[j].D) for j in looped}
    tilts = {
        j: np.repeat(np.asarray(best[j].r).mean(0, keepdims=True), len(best[j].r), 0)
        for j in looped
    }

    def phase(i):
        ps = [prep.problem_for(ks[j], tilts[j], starts[j][i]) for j in looped]
        kw = {"arc": False, "uncertainty": False, "max_steps": RACE_STEPS}
        return ps, run(ps, [degree], **kw)

    with ThreadPoolExecutor(max(1, min(workers, LOOP_PHASES))) as pool:
        raced = list(pool.map(phase, range(LOOP_PHASES)))
    best = list(best)
    for n, j in enumerate(looped):
        ps, rs = min(((ps[n], rs[n]) for ps, rs in raced), key=lambda x: float(x[1].aic))
        (alt,) = run([ps], [degree], [rs])
        if float(alt.aic) < float(best[j].aic):
            best[j] = alt
    return best


def _pooled_gain(prep: PreparedCapture, fitted: list[FittedTarget]) -> tuple[float, float, float]:
    """`fit.shot_gain` over a capture's converged dots, inverse-variance pooled: (gain, its
    standard error, the extra variance it gives the brightest dot pixels in units of σ²);
    (0, inf, 0) without a converged dot (a fit that went astray leaves residuals that say
    nothing of the noise)."""
    fitted = [f for f in fitted if bool(f.result.converged)]
    if not fitted:
        return 0.0, float("inf"), 0.0
    est = [shot_gain(prep.problems[f.id], f.result) for f in fitted]
    w = np.array([1.0 / max(se, 1e-300) ** 2 for _, se in est])
    g = float(np.sum(w * np.array([g for g, _ in est])) / np.sum(w))
    contrast = max(float(np.max(np.abs(np.asarray(f.result.photometry)[:, 1]))) for f in fitted)
    var = float(np.mean([float(f.result.noise_sigma) ** 2 for f in fitted]))
    return g, float(1.0 / np.sqrt(np.sum(w))), g * contrast / var


def _pooled_psf(fitted: list[FittedTarget]) -> float:
    """The median over converged dots of the larger of each dot's two PSF variances
    (px²); 0 without a converged dot."""
    v = [float(np.max(np.asarray(f.result.photometry)[:, 2])) for f in fitted if f.result.converged]
    return float(np.median(v)) if v else 0.0


def fit_capture(
    capture: Capture,
    config: FitConfig | None = None,
    *,
    moments: int | None = None,
    batch: bool = False,
    progress: bool = True,
    starts: int = 2,
    workers: int | None = None,
    gain: float | str | None = "auto",
) -> tuple[list[FittedTarget], list[dict]]:
    """Detect, match and fit every dot of a capture (`prepare_capture`, then the fits).

    Each dot is fitted from `starts` starts (2: the two view starts, with the stereo
    starts as a fallback; 4: all four; 1: the streak-end start; see `_multistart`) and
    the fit with the smallest AIC is kept; a dot's starts run in `workers` threads (None:
    `default_workers()`, the usable CPU cores up to 4; 1: one after another). Returns
    (fitted targets, skipped targets with reasons). `batch=True` fits all dots at once
    with `fit.fit_batch` (vmapped, sharded over devices); otherwise one by one with a
    progress bar. A fit that did not converge warns and keeps `converged=False`; one whose
    residuals exceed the noise (`MISFIT_RMS`) warns.

    `gain`, the camera's gray levels per electron, weights each pixel by its shot noise as
    well as the background's σ (`fit.prepare_problem`). "auto" (default): fit with the
    background's σ, estimate the gain from the residuals (`fit.shot_gain`, pooled over the
    dots) and, where it is significant and matters (`AUTO_GAIN_Z`, `AUTO_GAIN_VAR`), fit
    again with it (each dot's `seconds` then count both fits). None or 0: the background's
    σ for every pixel. `FittedTarget.gain` says which gain a dot's fit used.

    The optics' blur (`FitConfig.psf`): the search holds each camera's PSF sharp and the
    kept fit frees it; where the dots turn out blurred (`PSF_SEARCH_VAR`), the capture is
    fitted again with the PSF free throughout and each dot keeps the fit with the lower
    AIC (its `seconds` count both).
    """
    if starts not in STARTS:
        raise ValueError(f"`fit_capture(starts={starts!r})` must be one of {STARTS}")
    if workers is not None and workers < 1:
        raise ValueError(f"`fit_capture(workers={workers!r})` must be at least 1")
    if isinstance(gain, str) and gain != "auto":
        raise ValueError(f"`fit_capture(gain={gain!r})` must be a number ≥ 0, 'auto' or None")
    config = FitConfig() if config is None else config
    auto = gain == "auto"
    prep = prepare_capture(capture, config, moments=moments, gain=None if auto else gain)
    kw = dict(batch=batch, progress=progress, starts=starts, workers=workers)
    fitted = _fit_prepared(prep, config, **kw)
    if auto and fitted:
        g, se, extra = _pooled_gain(prep, fitted)
        if g > AUTO_GAIN_Z * se and extra > AUTO_GAIN_VAR:
            if progress:
                print(
                    f"the residuals' variance grows with the signal: shot-noise gain "
                    f"{g:.4g} ± {se:.2g} gray levels per electron; fitting again with it",
                    file=sys.stderr,
                )
            first = {f.id: f.seconds for f in fitted}
            prep = prep.rebuilt(gain=g)
            fitted = _fit_prepared(prep, config, **kw)
            fitted = [dataclasses.replace(f, seconds=f.seconds + first[f.id]) for f in fitted]
    v = _pooled_psf(fitted) if config.psf != "none" else 0.0
    if v > PSF_SEARCH_VAR:
        if progress:
            print(
                f"the dots are blurred by the optics (PSF variance {v:.3g} px², a Gaussian "
                f"σ of {np.sqrt(v):.2f} px); fitting again with the PSF free in the search",
                file=sys.stderr,
            )
        again = _fit_prepared(prep.rebuilt(psf_search=True), config, **kw)
        fitted = [
            dataclasses.replace(
                b if b.result.aic < a.result.aic else a, seconds=a.seconds + b.seconds
            )
            for a, b in zip(fitted, again, strict=True)
        ]
    for f in fitted:
        r = f.result
        if not bool(r.converged):
            warnings.warn(
                f"target {f.id}: the fit did not converge in {int(r.steps)} steps; "
                "written with converged=false",
                stacklevel=2,
            )
        elif float(r.residual_rms) > MISFIT_RMS * float(r.noise_sigma):
            warnings.warn(
                f"target {f.id}: residual RMS {float(r.residual_rms):.2f} is "
                f"{float(r.residual_rms) / float(r.noise_sigma):.2f}× the background noise σ "
                f"{float(r.noise_sigma):.2f}: the model does not explain the crops to the "
                "noise (signal-dependent noise, a wrong radius or calibration, another "
                "object in the crop); its D_sd is then optimistic",
                stacklevel=2,
            )
    return fitted, prep.skipped


def _fit_prepared(
    prep: PreparedCapture,
    config: FitConfig,
    *,
    batch: bool,
    progress: bool,
    starts: int,
    workers: int | None,
) -> list[FittedTarget]:
    """`fit_capture`'s fits of a prepared capture (at its noise model), without its
    warnings."""
    usable, windows, problems = prep.targets, prep.windows, prep.problems
    gain = float(prep.gain) if prep.gain else None
    if not problems:
        return []
    fitted = []
    if batch:

        def run(ps, degrees=None, best=None, **kw):
            if best is not None:
                best = jax.tree.map(lambda *xs: jnp.stack(xs), *best)
            res = fit_batch(stack_problems(ps), config, degrees=degrees, best=best, **kw)
            return [jax.tree.map(lambda x, k=k: x[k], res) for k in range(len(ps))]

        t0 = time.perf_counter()
        res = _multistart(prep, list(range(len(problems))), run, starts, workers)
        jax.block_until_ready(res)
        dt = (time.perf_counter() - t0) / len(problems)
        for k, (tg, win) in enumerate(zip(usable, windows, strict=True)):
            fitted.append(FittedTarget(k, tg, win, res[k], dt, model_name(config, res[k]), gain))
    else:
        bar = _Progress(len(problems), "fitting dots", progress)

        def run(ps, degrees=None, best=None, **kw):
            best = [None] * len(ps) if best is None else best
            return [
                solve(p, config, degrees=degrees, best=b, **kw)
                for p, b in zip(ps, best, strict=True)
            ]

        for k, (tg, win) in enumerate(zip(usable, windows, strict=True)):
            t0 = time.perf_counter()
            (res,) = _multistart(prep, [k], run, starts, workers)
            jax.block_until_ready(res)
            dt = time.perf_counter() - t0
            fitted.append(FittedTarget(k, tg, win, res, dt, model_name(config, res), gain))
            bar.update(
                f"dot {k}: {fitted[-1].model}, {int(res.steps)} steps"
                f"{'' if bool(res.converged) else ' NOT converged'}"
            )
        bar.close()
    return fitted


def _moments_list(t, r, D, D_sd=None):
    out = []
    for i in range(len(t)):
        m = {
            "t": float(t[i]),
            "D_mm": np.asarray(D[i]).tolist(),
            "r_rad": np.asarray(r[i]).tolist(),
        }
        if D_sd is not None:
            m["D_sd_mm"] = np.asarray(D_sd[i]).tolist()
        out.append(m)
    return out


def result_dict(capture: Capture, fitted: list[FittedTarget], skipped: list[dict]) -> dict:
    """The result.json of DESIGN.md's output contract (world frame, mm, rad)."""
    targets = []
    for f in fitted:
        res = f.result
        n = res.D.shape[0]
        t = moment_times(n)
        targets.append(
            {
                "id": f.id,
                "left_px": np.asarray(f.target.left.centroid).tolist(),
                "right_px": np.asarray(f.target.right.centroid).tolist(),
                "converged": bool(res.converged),
                "path_model": f.model,
                "steps": int(res.steps),
                "residual_rms": float(res.residual_rms),
                "noise_sigma": float(res.noise_sigma),
                "noise_gain": f.gain,
                # Each camera's fitted PSF variance (px², σ² of a Gaussian; 0: held sharp).
                "psf_var_px2": np.asarray(res.photometry)[:, 2].tolist(),
                "crlb_mm": float(res.crlb_mm),
                "seconds": float(f.seconds),
                "flags": list(f.target.flags),
                "windows": [list(map(int, w)) for w in f.windows],
                "moments": _moments_list(t, res.r, res.D, res.D_sd),
                "initial_moments": _moments_list(t, res.r0, res.D0),
            }
        )
    return {
        "jaxblur_version": __version__,
        "capture": str(capture.folder),
        "moments": int(fitted[0].result.D.shape[0]) if fitted else int(capture.moments),
        "targets": targets,
        "skipped": skipped,
    }


# ----------------------------------------------------------------------------- CLI
def _config_from_args(args) -> FitConfig:
    return FitConfig(path=args.path, solver=args.solver, max_steps=args.max_steps, psf=args.psf)


def _fit_from_args(capture: Capture, args) -> tuple[list[FittedTarget], list[dict]]:
    return fit_capture(
        capture,
        _config_from_args(args),
        moments=args.moments,
        batch=args.batch,
        progress=not args.quiet,
        starts=args.starts,
        workers=args.workers,
        gain=args.gain,
    )


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r} is not a positive integer")
    return value


def _gain_arg(text: str) -> float | str | None:
    if text in ("auto", "none"):
        return None if text == "none" else text
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not value >= 0.0:
        raise argparse.ArgumentTypeError(f"{text!r} is not 'auto', 'none' or a number ≥ 0")
    return value


def _add_common(p: argparse.ArgumentParser):
    p.add_argument("--moments", type=int, default=None, help="moments N (default: capture.json's)")
    p.add_argument(
        "--path",
        default="poly",
        choices=["poly", "spline", "free", "arc"],
        help="path model (poly: degree chosen per dot by AIC, then the arc, kept unless a "
        "polynomial's AIC is lower by > 10)",
    )
    p.add_argument("--solver", default="optimistix", choices=["optimistix", "jaxopt"])
    p.add_argument("--max-steps", type=int, default=100, help="LM step limit")
    p.add_argument(
        "--psf",
        default="auto",
        choices=["auto", "fit", "none"],
        help="the optics' blur (PSF variance per camera): auto (default: fitted where the "
        "AIC says it is there), fit (always), none (a lens known sharp)",
    )
    p.add_argument("--batch", action="store_true", help="fit all dots at once (vmapped, sharded)")
    p.add_argument(
        "--starts",
        type=int,
        default=2,
        choices=STARTS,
        help="starts per dot: 2 (default: the two view starts), 4 (also both stereo "
        "starts, always) or 1 (the streak-end start alone, fastest); see README",
    )
    p.add_argument(
        "--gain",
        type=_gain_arg,
        default="auto",
        help="camera gain, gray levels per electron, to weight pixels by shot noise too; "
        "'auto' (default): estimated from the residuals, used where they show it; "
        "'none': every pixel at the background's noise",
    )
    p.add_argument(
        "--workers",
        type=_positive_int,
        default=None,
        help="threads for a dot's starts (default: the usable CPU cores, at most 4)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def add_fit_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "capture", type=Path, help="capture folder (calibration.yaml, left/right.png, capture.json)"
    )
    p.add_argument(
        "--out", type=Path, default=None, help="result.json path (default CAPTURE/result.json)"
    )
    p.add_argument(
        "--plot", type=Path, default=None, help="write a PNG of observed/rendered/residual crops"
    )
    _add_common(p)
    p.set_defaults(func=_run_fit)


def _run_fit(args) -> int:
    capture = load_capture(args.capture)
    fitted, skipped = _fit_from_args(capture, args)
    if not fitted:
        raise ValueError(f"{args.capture}: no dot could be fitted ({len(skipped)} skipped)")
    out = args.out or (args.capture / "result.json")
    write_result(out, result_dict(capture, fitted, skipped))
    ok = sum(bool(f.result.converged) for f in fitted)
    print(f"wrote {out}: {len(fitted)} dots fitted ({ok} converged), {len(skipped)} skipped")
    if fitted[0].gain is not None:
        how = "estimated from the residuals" if args.gain == "auto" else "given"
        print(f"pixels weighted by shot noise too: gain {fitted[0].gain:.4g} ({how})")
    if args.plot is not None:
        from .plot import plot_fit

        plot_fit(capture, fitted, args.plot)
        print(f"wrote {args.plot}")
    return 0 if ok == len(fitted) else 1


def add_demo_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--blur", type=float, default=15.0, help="blur in pixels (3–30 typical)")
    p.add_argument("--targets", type=int, default=3, help="dots in the synthetic capture")
    p.add_argument("--keep", type=Path, default=None, help="keep the capture folder here")
    _add_common(p)
    p.set_defaults(func=_run_demo)


def _run_demo(args) -> int:
    import tempfile

    from .metrics import path_error
    from .synth import synthesize

    with tempfile.TemporaryDirectory() as tmp:
        folder = args.keep or Path(tmp) / "capture"
        print(f"synthesising the canonical capture ({args.targets} dots, {args.blur} px blur) ...")
        # The truth at the moments the fit reports (path_error compares moment by moment).
        truth = synthesize(
            folder,
            seed=args.seed,
            blur_px=args.blur,
            n_targets=args.targets,
            moments=args.moments or 16,
        )
        capture = load_capture(folder)
        fitted, skipped = _fit_from_args(capture, args)
        write_result(folder / "result.json", result_dict(capture, fitted, skipped))
        true_paths = [np.array([m["D_mm"] for m in tt["moments"]]) for tt in truth["targets"]]
        head = ("dot", "initial mm", "fitted mm", "CRLB mm", "model", "steps", "conv", "s")
        widths = (3, 10, 10, 8, 6, 5, 5, 6)
        print(" ".join(f"{h:>{w}}" for h, w in zip(head, widths, strict=True)))
        for f in fitted:
            # The truth dot nearest to this fit (detection order need not be synthesis order).
            D = np.asarray(f.result.D)
            errs = [path_error(D, tp) for tp in true_paths]
            j = int(np.argmin(errs))
            e0 = path_error(np.asarray(f.result.D0), true_paths[j])
            print(
                f"{f.id:>3} {e0:>10.4f} {errs[j]:>10.4f} {float(f.result.crlb_mm):>8.4f} "
                f"{f.model:>6} {int(f.result.steps):>5} {str(bool(f.result.converged)):>5} "
                f"{f.seconds:>6.2f}"
            )
        if skipped:
            print(f"skipped: {skipped}")
        if args.keep:
            print(f"capture and result.json kept in {folder}")
    return 0
