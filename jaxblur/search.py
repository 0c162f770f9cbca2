"""The per-dot search: which starts, which stages, which fit is kept.

A dot's fit is a sequence of LM stages (`jaxblur.fit.fit_stage`) chosen here:

- `solve` / `fit_batch` — the staged fit of one problem (or a stacked batch): the
  candidate polynomial degrees in turn, each warm-started from the last, while the AIC
  falls; then the elliptic arc from the best polynomial; where the kept model's bound
  predicts a gain, its PSF stage.
- `fit_dots` — a dot from several starts: each view's monocular fit put at constant depth,
  the streak-end start and its constant-depth variant (`SearchSettings.starts`), raced at
  the lowest degree; the winner goes on through the higher degrees and the arc; a fit
  whose tilt turns is fitted again with the tilt reversed; one that leaves its streak
  unexplained is raced again from closed-loop starts; one whose path doubles back along
  its streak is fitted again from its places in order; one still not quite explained is
  fitted from every other start, and the fit it does not keep is its `Rival`.

Every threshold is a field of `SearchSettings`; what one call of the staged fit does is a
`Plan`. docs/design/search.md gives the reasons and the measurements behind the defaults.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Float

from .diagnostics import streak
from .fit import (
    FitConfig,
    FitProblem,
    FitResult,
    Stopping,
    degree_pins,
    fit_stage,
    fit_stage_batch,
    layout_pins,
    pad_batch,
    placed,
    psf_pins,
    select,
    shard,
    stack_problems,
    unpack,
    warm_start,
    with_photometry_pins,
    without_offsets,
)
from .metrics import path_error
from .path import ARC_ROWS
from .prepare import PreparedCapture, monocular, view_start
from .render import moment_times
from .rotation import euler_to_matrix, normal_to_euler

__all__ = [
    "SearchSettings",
    "Plan",
    "Runner",
    "solve",
    "fit_batch",
    "one_by_one",
    "as_batch",
    "fit_dots",
    "search_dots",
    "Searched",
    "Rival",
    "loop_starts",
    "mirrored_tilt",
    "unfolded_start",
    "unfold_dots",
    "default_workers",
]

# A dot's starts by strategy (`SearchSettings.starts`).
STARTS = {
    "views": ("left", "right", "paired"),
    "ends": ("ends",),
    "all": ("ends", "depth", "left", "right", "paired"),
}


@dataclass(frozen=True)
class SearchSettings:
    """How a dot is searched for: its starts and the thresholds of its stages.

    docs/design/search.md (starts, race, reversal, loops), optics.md (PSF) and
    stopping.md (stalls) give the measurements behind each default.
    """

    # "views": each view's monocular path at constant depth, the stereo starts only where
    # both fit badly; "all": all four starts always; "ends": the streak-end start alone.
    starts: Literal["views", "ends", "all"] = "views"
    # A race winner whose residual RMS exceeds this multiple of σ brings in the stereo starts.
    fallback_rms: float = 1.25
    # Of two fits of one dot the second wins unless the first's AIC is lower by more than this.
    aic_tie: float = 2.0
    # The race's fits at the lowest degree stop after this many LM steps.
    race_steps: int = 20
    # Each stage of a monocular (view) fit stops after this many LM steps.
    mono_steps: int = 30
    # A monocular fit's lowest-degree stage stops at this looser χ² stall.
    mono_stall: float = 2.0
    # A stage that a higher degree continues stops at this looser χ² stall.
    stage_stall: float = 2.0
    # The arc is kept unless a polynomial's AIC is lower by more than this.
    arc_aic_margin: float = 10.0
    # The kept fit's PSF stage runs where freeing the PSF is predicted to lower χ² by more.
    psf_gain: float = 2.0
    # A race winner whose normal is further than this (degrees) from a camera's line of
    # sight races again from its tilt mirrored about that line: the other pose that the
    # view's ellipse allows (`mirrored_tilt`).
    twofold_deg: float = 25.0
    # A kept fit whose χ² per streak pixel exceeds this is fitted through all stages from
    # the race's other starts too (`search_dots`: the lower AIC kept, the other its rival).
    rival_misfit: float = 1.15
    # A fit whose normal turns by more than this (rad) is fitted again with the tilt reversed.
    tilt_reversal_rad: float = 0.05
    # A kept fit whose streak misfit (χ² per streak pixel) exceeds this gets loop starts.
    loop_misfit: float = 1.3
    # How many closed-loop starts (phases round the loop) such a dot is raced from.
    loop_phases: int = 6
    # A kept polynomial (or spline, free) path whose travel exceeds this multiple of its
    # places' travel in order along its principal axis (it doubles back on itself) is
    # fitted again from them in that order (`unfolded_start`; the lower AIC kept, the other
    # the dot's `Rival`).
    fold_ratio: float = 1.25
    # Threads for a dot's starts; None: the usable CPU cores, at most 4.
    workers: int | None = None

    def __post_init__(self):
        if self.starts not in STARTS:
            raise ValueError(
                f"`SearchSettings(starts={self.starts!r})` must be one of {sorted(STARTS)}"
            )
        if self.workers is not None and not (isinstance(self.workers, int) and self.workers >= 1):
            raise ValueError(f"`SearchSettings(workers={self.workers!r})` must be at least 1")
        for name in ("race_steps", "mono_steps", "loop_phases"):
            if getattr(self, name) < 1:
                raise ValueError(f"`SearchSettings({name}={getattr(self, name)!r})` must be ≥ 1")


@dataclass(frozen=True)
class Plan:
    """What one call of the staged fit (`solve`, `fit_batch`) does; no field compiles the
    stage's fit again (the degrees are pins, the arc a flag of the path model, `PathModel`).

    degrees: the candidate degrees (None: `FitConfig.degrees`). arc: fit the arc after
    them (None: `FitConfig.arc`). psf_stage: the kept fit's PSF stage (`FitConfig.psf`;
    False for fits that only start or compare others). Every stage's fit carries the bound
    at its own solution (`fit.fit_stage`).
    max_steps: each stage's step cap below `FitConfig.max_steps` (a capped fit is not
    converged; optimistix only). stall_chi2: each stage's χ² stall (None:
    `FitConfig.stall_chi2`; optimistix only).
    """

    degrees: tuple[int, ...] | None = None
    arc: bool | None = None
    psf_stage: bool = True
    max_steps: int | None = None
    stall_chi2: float | None = None

    def __post_init__(self):
        if self.max_steps is not None and not self.max_steps >= 1:
            raise ValueError(f"`Plan(max_steps={self.max_steps!r})` must be ≥ 1 (or None)")
        if self.stall_chi2 is not None and not self.stall_chi2 >= 0.0:
            raise ValueError(f"`Plan(stall_chi2={self.stall_chi2!r})` must be ≥ 0 (or None)")


# `run(problems, plan, best)`: the fits of a list of problems under one plan, each
# continuing from its `best` (or from its own start).
Runner = Callable[[list[FitProblem], Plan, "list[FitResult] | None"], list[FitResult]]


# ----------------------------------------------------------------------------- staged fit
def _psf_stage(stage, stop, problem: FitProblem, result: FitResult, config, always: bool):
    """`result` (a fit of `problem`) once more with both cameras' PSF variances free,
    warm-started: kept `always` (`FitConfig.psf` "fit") or where its AIC is lower (batched
    or not), with its own bound. Returns (the kept fit, the PSF fit's steps)."""
    free = dataclasses.replace(warm_start(problem, result), pin=psf_pins(problem.pin, free=True))
    res = stage(free, config, stop)
    better = jnp.ones(res.aic.shape, bool) if always else res.aic < result.aic
    keep = jnp.isfinite(res.aic) & better
    return select(keep, res, result), res.steps


def _finish(stage, stop, problem, result, config, search, psf: bool, always: bool):
    """With `psf`, the kept fit's PSF stage (`_psf_stage`), `always` or where its bound
    predicts a gain (`FitResult.psf_gain` over `SearchSettings.psf_gain`; every stage
    bounds its own fit, batched or not). Returns (the kept fit, the PSF stage's steps)."""
    if not psf:
        return result, 0
    tried = jnp.full(result.psf_gain.shape, always) | (result.psf_gain > search.psf_gain)
    if not bool(jnp.any(tried)):
        return result, 0
    freed, steps = _psf_stage(stage, stop, problem, result, config, always)
    return select(tried, freed, result), jnp.where(tried, steps, 0)


def _as_arc(problem: FitProblem, result: FitResult) -> FitProblem:
    """The problem with the arc path model, started from `result`'s path (batched or not)."""
    arc = dataclasses.replace(problem.path, arc=jnp.ones_like(problem.path.arc))

    def one(problem, arc, params):
        cD, cr, ph = unpack(params, problem)
        r, D = problem.path.poses(cD, cr)
        cDa, _ = arc.fit_coefficients(r, D)
        return cDa, cr, ph

    f = jax.vmap(one) if result.params.ndim > 1 else one
    cD, cr, ph = f(problem, arc, result.params)
    pin = jnp.broadcast_to(layout_pins(arc, cD.shape[-2], cr.shape[-2]), problem.pin.shape)
    return dataclasses.replace(
        problem, path=arc, cD0=cD, cr0=cr, phot0=ph, pin=with_photometry_pins(pin, problem)
    )


def _staged(
    stage,
    problem: FitProblem,
    config: FitConfig,
    plan: Plan,
    best: FitResult | None,
    search: SearchSettings,
) -> FitResult:
    """Fit the candidate degrees in turn, each warm-started from the last; stop at the
    first degree whose AIC is no better than the best so far; then the arc from the best;
    keep the smallest AIC.

    `stage` solves one stage (`fit_stage`, or its batch), each fit with its own bound;
    the PSF stage is for the kept fit only (`plan.psf_stage`). The selection is
    elementwise, so the same code serves `solve` and `fit_batch` (a batch
    stops when none of its problems improved; the others keep their best). `best` is a
    fit of this problem to continue from (its stages' steps are counted). A stage that a
    higher degree continues stops at the looser `SearchSettings.stage_stall`; if the
    degree kept is such a stage, it is finished at the plan's own stall from where it
    stopped (the polish) before the arc.
    """
    stall = config.stall_chi2 if plan.stall_chi2 is None else plan.stall_chi2
    stop = Stopping.of(stall, plan.max_steps)
    loose_stop = Stopping.of(max(stall, search.stage_stall), plan.max_steps)
    # The PSF stage (`FitConfig.psf`) is for the kept fit: the one whose bound is wanted.
    # `psf` is read here only, not by the compiled fit: one compilation serves every mode.
    psf = plan.psf_stage and config.psf != "none"
    keep_psf = config.psf == "fit"
    # Neither is read by the compiled stage (the stall is `stop`'s data): one compilation
    # serves every PSF mode and stall threshold.
    config = dataclasses.replace(config, psf="auto", stall_chi2=FitConfig.stall_chi2)
    finish = functools.partial(
        _finish, stage, stop, config=config, search=search, psf=psf, always=keep_psf
    )
    if config.path != "poly" or config.degree != "auto":
        res = stage(problem, config, stop)
        kept, steps = finish(problem, res)
        return dataclasses.replace(kept, steps=res.steps + steps)
    degrees = sorted(set(config.degrees if plan.degrees is None else plan.degrees))
    total_steps = 0 if best is None else best.steps
    active = None if best is None else jnp.ones(best.aic.shape, bool)
    if best is not None:
        problem = warm_start(problem, best)
    loose = None if best is None else jnp.zeros(best.aic.shape, bool)
    for i, d in enumerate(degrees):
        problem = dataclasses.replace(problem, pin=degree_pins(problem, d))
        # A stage that a later one continues only brings the path near (the looser stall);
        # the stage kept is finished at the plan's own threshold below (the polish).
        later = i < len(degrees) - 1
        res = stage(problem, config, loose_stop if later else stop)
        total_steps = total_steps + res.steps
        if best is None:
            best, active = res, jnp.ones(res.aic.shape, bool)
            loose = jnp.full(res.aic.shape, later)
        else:
            active = active & (res.aic < best.aic)
            best = select(active, res, best)
            loose = jnp.where(active, later, loose)
            if not bool(jnp.any(active)):
                break
        # Warm start: the next stage begins where this one ended (the orders it adds at
        # the values they had, pinned, in this stage: 0 for a straight start).
        problem = warm_start(problem, res)
    poly = dataclasses.replace(problem, pin=degree_pins(problem, best.degree))
    if bool(jnp.any(loose)):
        # The polish: the kept degree's fit, stopped loosely, goes on from where it ended.
        res = stage(warm_start(poly, best), config, stop)
        total_steps = total_steps + jnp.where(loose, res.steps, 0)
        best = select(loose, res, best)
    if (config.arc if plan.arc is None else plan.arc) and problem.cD0.shape[-2] >= ARC_ROWS:
        arc_problem = _as_arc(problem, best)
        res = stage(arc_problem, config, stop)
        total_steps = total_steps + res.steps
        keep = res.aic < best.aic + search.arc_aic_margin
        # The model kept and its PSF stage (both, in a mixed batch).
        if bool(jnp.any(keep)):
            res, steps = finish(arc_problem, res)
            total_steps = total_steps + jnp.where(keep, steps, 0)
        if not bool(jnp.all(keep)):
            best, steps = finish(poly, best)
            total_steps = total_steps + jnp.where(keep, 0, steps)
        best = select(keep, res, best)
    else:
        best, steps = finish(poly, best)
        total_steps = total_steps + steps
    return dataclasses.replace(best, steps=total_steps)


def solve(
    problem: FitProblem,
    config: FitConfig = FitConfig(),
    plan: Plan = Plan(),
    *,
    best: FitResult | None = None,
    search: SearchSettings = SearchSettings(),
) -> FitResult:
    """Fit one problem: its staged LM fit, then the Fisher covariance of the fit kept.

    With `config.degree == "auto"` the candidate degrees are fitted in turn (`_staged`);
    `FitResult.steps` is then the total over the stages and `FitResult.degree` the degree
    kept. `plan` (`Plan`) narrows the stages without recompiling; `best` continues from an
    earlier fit of the same problem (e.g. a race's winner). The arc is one more
    compilation (a new path model).
    """
    return _staged(fit_stage, without_offsets(problem), config, plan, best, search)


def fit_batch(
    problems: FitProblem,
    config: FitConfig = FitConfig(),
    plan: Plan = Plan(),
    *,
    best: FitResult | None = None,
    search: SearchSettings = SearchSettings(),
    devices=None,
    size: int = 0,
) -> FitResult:
    """`solve` on a stacked batch of problems (`fit.stack_problems`), vmapped and sharded
    over `devices` (`fit.shard`; default this process's, `jax.local_devices()`); `best` a
    stacked result of the same batch. The batch is padded to the `fit.batch_bucket` of its
    size or of `size` (a runner's largest batch: then every smaller batch of the run
    shares its programs), and every stage's inputs are placed alike (`fit.placed`), so
    that each program compiles once for a bucket."""
    b = jax.tree.leaves(problems)[0].shape[0]
    problems, pad = shard(problems, devices, size)
    sharding = jax.tree.leaves(problems)[0].sharding  # the batch's, as `shard` placed it
    best = None if best is None else placed(pad_batch(best, pad), sharding)

    def stage(p, cfg, stop):
        return fit_stage_batch(placed(p, sharding), cfg, stop)

    out = _staged(stage, problems, config, plan, best, search)
    return jax.tree.map(lambda x: x[:b], out)


def one_by_one(config: FitConfig, search: SearchSettings) -> Runner:
    """A `Runner` that solves each problem on its own (`solve`)."""

    def run(problems, plan, best=None):
        best = [None] * len(problems) if best is None else best
        return [
            solve(p, config, plan, best=b, search=search)
            for p, b in zip(problems, best, strict=True)
        ]

    return run


def as_batch(config: FitConfig, search: SearchSettings, size: int = 0) -> Runner:
    """A `Runner` that solves the problems as one batch (`fit_batch`), padded to the
    bucket of `size` at least (the pass's dot count: one compilation of each program for
    all the pass's batches, the later, smaller ones included)."""

    def run(problems, plan, best=None):
        if best is not None:
            best = jax.tree.map(lambda *xs: jnp.stack(xs), *best)
        res = fit_batch(stack_problems(problems), config, plan, best=best, search=search, size=size)
        return [jax.tree.map(lambda x, k=k: x[k], res) for k in range(len(problems))]

    return run


# ----------------------------------------------------------------------------- starts
def default_workers() -> int:
    """Threads for a dot's starts: the CPU cores this process may use, at most 4 (the most
    starts raced at once)."""
    try:
        n = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        n = os.cpu_count() or 1
    return max(1, min(n, 4))


def _second_wins(a: FitResult, b: FitResult, search: SearchSettings) -> bool:
    """Of two fits of the same dot, whether the second has the smaller AIC (χ² + 2k);
    within `SearchSettings.aic_tie` of each other (no evidence either way), the second."""
    return not bool(a.aic < b.aic - search.aic_tie)


def _fits_badly(r: FitResult, search: SearchSettings) -> bool:
    """A race winner that did not converge or leaves residuals above `fallback_rms` σ."""
    rms = float(r.residual_rms)
    return not (bool(r.converged) and rms <= search.fallback_rms * float(r.noise_sigma))


def _tilt_turn(r: FitResult) -> float:
    """How far (rad) a fit's normal turns over the exposure: the largest change of rx or
    ry from the first moment to the last."""
    rr = np.asarray(r.r)
    return float(np.max(np.abs(rr[-1, :2] - rr[0, :2])))


def mirrored_tilt(
    r: Float[np.ndarray, "N 3"], D: Float[np.ndarray, "N 3"], centre: Float[np.ndarray, "3"]
) -> tuple[Float[np.ndarray, "N 3"], float]:
    """The other attitude a circle's image allows: each moment's normal n reflected about
    the line of sight v from the camera centre `centre` to the path's mean, n' = 2(n·v)v − n,
    with the spin rz kept; and the angle (degrees) between n and v at mid-exposure.

    Seen along v (weak perspective), a circle of normal n images as an ellipse whose axis
    ratio is |n·v| and whose minor axis is n's projection on the image plane, up to sign: n
    and n' give the same ellipse (the two classical solutions of the circle-pose problem).
    The other camera tells them apart, but a fit started from one may stay there.
    """
    r = np.asarray(r, dtype=float)
    v = np.mean(np.asarray(D, dtype=float), axis=0) - np.asarray(centre, dtype=float)
    v /= np.linalg.norm(v)
    R = np.asarray(euler_to_matrix(r))
    n = R[:, :, 2]
    m = 2.0 * (n @ v)[:, None] * v - n
    # R = Rz·Ry·Rx: with rz kept, Ry·Rx e_z = Rz(rz)ᵀ n' = (sin ry cos rx, −sin rx, cos ry cos rx).
    c, s = np.cos(r[:, 2]), np.sin(r[:, 2])
    mx, my = c * m[:, 0] + s * m[:, 1], -s * m[:, 0] + c * m[:, 1]
    rx = np.arctan2(-my, np.hypot(mx, m[:, 2]))
    ry = np.arctan2(mx, m[:, 2])
    k = len(r) // 2
    angle = float(np.degrees(np.arccos(min(abs(float(n[k] @ v)), 1.0))))
    return np.stack([rx, ry, r[:, 2]], axis=1), angle


def _mirrored(prep, ks, best, search, skip=()) -> list[tuple[int, FitProblem]]:
    """Problems from the kept fits' tilts mirrored about each camera's line of sight
    (`mirrored_tilt`), for the dots seen further than `twofold_deg` from it, except the
    dots `skip` (indices into `ks`)."""
    out = []
    for j, (k, b) in enumerate(zip(ks, best, strict=True)):
        if j in skip:
            continue
        for cam in prep.capture.rig.cameras:
            r, angle = mirrored_tilt(np.asarray(b.r), np.asarray(b.D), np.asarray(cam.center))
            if angle > search.twofold_deg:
                out.append((j, prep.problem_for(k, r, np.asarray(b.D))))
    return out


def loop_starts(D: Float[np.ndarray, "N 3"], phases: int = 6) -> list[np.ndarray]:
    """Closed-loop starts from a fitted path D (N, 3): the ellipse in the plane of D's two
    principal axes, of the same spread (a uniform sweep of a semi-axis a has standard
    deviation a/√2), traversed once over the exposure from `phases` evenly spaced starting
    angles. One sense of rotation: the other sense from angle φ is the time reversal of
    this one from another angle, and draws the same streak."""
    D = np.asarray(D, dtype=float)
    c = D.mean(axis=0)
    _, S, Vt = np.linalg.svd(D - c, full_matrices=False)
    a = S[:2] * np.sqrt(2.0 / len(D))
    turn = 2.0 * np.pi * np.asarray(moment_times(len(D)))
    out = []
    for k in range(phases):
        phi = 2.0 * np.pi * k / phases + turn
        out.append(c + a[0] * np.cos(phi)[:, None] * Vt[0] + a[1] * np.sin(phi)[:, None] * Vt[1])
    return out


def unfolded_start(D: Float[np.ndarray, "N 3"]) -> tuple[np.ndarray, float]:
    """A path D (N, 3) put in order along its principal axis, and how much shorter that
    makes it: its travel over the travel of its places in that order (1 for a path that
    never turns back along the axis, ≈ 2 for one visited out and back, < 1 for an arc of
    more than 180°, whose places in order along the axis jump between its two sides).

    Each camera's blurred image is the mean of the moments' images, whatever their order;
    only the pairing of the views' moments and the path model's smoothness order them. A
    fit can end in a folded path that visits the streak's places in a zigzag and explains
    both images nearly as well; the same places in order along the streak start the fit
    in the basin of the monotone path. A path that turns round a curve is not folded: its
    places in order along the axis make a longer path, not a shorter one."""
    D = np.asarray(D, dtype=float)
    c = D.mean(axis=0)
    _, _, Vt = np.linalg.svd(D - c, full_matrices=False)
    ordered = D[np.argsort((D - c) @ Vt[0], kind="stable")]

    def travel(P):
        return float(np.sum(np.linalg.norm(np.diff(P, axis=0), axis=-1)))

    sorted_travel = travel(ordered)
    return ordered, travel(D) / sorted_travel if sorted_travel > 0 else 1.0


def _pair_tilts(rig, left: FitResult, right: FitResult, min_deg: float):
    """The attitudes two monocular fits allow, paired across the views.

    Each view's fit fixes its dot's normal only up to the mirror about that view's line of
    sight (`mirrored_tilt`) where the view sees the dot further than `min_deg` from face
    on; of the two views' candidates, the pair whose normals agree best is the attitude
    both images allow. Returns each view's candidate of that pair and their mean (per
    moment, rz = 0), or None where neither view is that oblique (nothing to pair)."""
    cands = []
    for cam, m in zip(rig.cameras, (left, right), strict=True):
        own = np.asarray(m.r)
        mirror, angle = mirrored_tilt(own, np.asarray(m.D), np.asarray(cam.center))
        cands.append([own, mirror] if angle > min_deg else [own])
    if len(cands[0]) == len(cands[1]) == 1:
        return None

    def normals(r):
        return np.asarray(euler_to_matrix(r))[:, :, 2]

    k = len(cands[0][0]) // 2
    a, b = min(
        ((a, b) for a in cands[0] for b in cands[1]),
        key=lambda ab: -abs(float(normals(ab[0])[k] @ normals(ab[1])[k])),
    )
    na, nb = normals(a), normals(b)
    mean = na + np.sign(np.sum(na * nb, axis=1, keepdims=True)) * nb
    return a, b, normal_to_euler(mean)


def _race(
    prep,
    ks,
    run,
    plan,
    which,
    search,
    workers,
    best=None,
    best_problem=None,
    best_name=None,
    hints=None,
):
    """Race dots `ks` from the starts named in `which` ("ends", "depth", "left", "right",
    "paired", "predicted": each dot's (r0, D0) in `hints`) under `plan` (the lowest
    degree, or all stages where there is no degree race): the winning fit, problem and
    start's name of each dot. `best`, `best_problem`, `best_name`: earlier winners to race
    against (raced first: a later start wins an AIC tie).

    With both view starts, their monocular fits' attitudes are paired across the views
    (`_pair_tilts`): each view start takes its view's candidate of the pair, and, where
    `which` names it and a view is oblique, the "paired" start (the streak-end path at the
    pair's mean attitude) races too. The monocular fits, then the race fits, of different
    starts are independent: with `workers` > 1 they run in that many threads (XLA runs a
    small fit's ops on one core, and releases the GIL)."""
    first = [prep.problems[k] for k in ks]
    rig = prep.capture.rig
    cfg = prep.config
    degree_race = plan.degrees is not None
    # A view start needs the image path's shape, not its finest detail: the monocular
    # fits stop at the second-lowest candidate degree.
    mono_degrees = tuple(sorted(set(cfg.degrees))[:2]) if degree_race else None
    mono_plan = Plan(arc=False, psf_stage=False, max_steps=search.mono_steps)

    def pool_map(f, items):
        items = list(items)
        if workers > 1 and len(items) > 1:
            with ThreadPoolExecutor(min(workers, len(items))) as pool:
                return list(pool.map(f, items))
        return [f(x) for x in items]

    def mono_fits(name):
        mono = [monocular(p, ("left", "right").index(name), rig) for p in first]
        if mono_degrees is None:
            return run(mono, mono_plan, None)
        # The lowest degree only brings the path near (the looser `mono_stall`); the next
        # goes on from it at the usual threshold.
        near_plan = dataclasses.replace(
            mono_plan, degrees=mono_degrees[:1], stall_chi2=search.mono_stall
        )
        near = run(mono, near_plan, None)
        return run(mono, dataclasses.replace(mono_plan, degrees=mono_degrees[1:]), near)

    views = [n for n in which if n in ("left", "right")]
    monos = dict(zip(views, pool_map(mono_fits, views), strict=True))
    tilts = {n: [np.asarray(m.r) for m in monos[n]] for n in views}
    paired: dict[int, np.ndarray] = {}
    if len(views) == 2 and "paired" in which:
        for j in range(len(ks)):
            pair = _pair_tilts(rig, monos["left"][j], monos["right"][j], search.twofold_deg)
            if pair is not None:
                tilts["left"][j], tilts["right"][j], paired[j] = pair
    names = [n for n in which if n != "paired" or paired]

    def problems(name) -> list[tuple[int, FitProblem]]:
        """One start's (dot index, problem) pairs."""
        if name == "ends":
            return list(enumerate(first))
        if name == "depth":
            return [(j, prep.alternative(k)) for j, k in enumerate(ks)]
        if name == "predicted":
            return [(j, prep.problem_for(k, *hints[k])) for j, k in enumerate(ks)]
        if name == "paired":
            return [
                (j, prep.problem_for(ks[j], r, prep.inits[ks[j]][1])) for j, r in paired.items()
            ]
        c = ("left", "right").index(name)
        return [
            (j, prep.problem_for(k, tilts[name][j], view_start(rig, prep.targets[k], m.D, c)))
            for j, (k, m) in enumerate(zip(ks, monos[name], strict=True))
        ]

    def race(name):
        js, ps = zip(*problems(name), strict=True)
        return js, ps, run(list(ps), plan, None)

    raced = pool_map(race, names)
    if best is None:
        (_, best_problem, best), raced = raced[0], raced[1:]
        best, best_problem, best_name = list(best), list(best_problem), [names[0]] * len(ks)
        names = names[1:]
    for name, (js, ps, rs) in zip(names, raced, strict=True):
        for j, p, r in zip(js, ps, rs, strict=True):
            if _second_wins(best[j], r, search):
                best[j], best_problem[j], best_name[j] = r, p, name
    return best, best_problem, best_name


def _loops(prep, ks, run, best, degree: int, arc: bool, search, workers) -> list[FitResult]:
    """The dots whose kept fit leaves their streak unexplained (`loop_misfit`) or, with
    the arc fitted (`arc`), kept a polynomial over it, raced from the loop starts around
    their path at `degree` (`race_steps` each); the best goes on through the remaining
    stages (the arc, the PSF, the bound) and is kept where its AIC is lower."""
    looped = [
        j
        for j, (k, b) in enumerate(zip(ks, best, strict=True))
        if (arc and int(b.degree) >= 0) or streak(prep.problems[k], b).misfit > search.loop_misfit
    ]
    if not looped:
        return best
    # Each dot's starts: its loops, at its kept fit's mean tilt.
    starts = {j: loop_starts(best[j].D, search.loop_phases) for j in looped}
    tilts = {
        j: np.repeat(np.asarray(best[j].r).mean(0, keepdims=True), len(best[j].r), 0)
        for j in looped
    }
    race_plan = Plan(degrees=(degree,), arc=False, psf_stage=False, max_steps=search.race_steps)

    def phase(i):
        ps = [prep.problem_for(ks[j], tilts[j], starts[j][i]) for j in looped]
        return ps, run(ps, race_plan, None)

    with ThreadPoolExecutor(max(1, min(workers, search.loop_phases))) as pool:
        raced = list(pool.map(phase, range(search.loop_phases)))
    best = list(best)
    for n, j in enumerate(looped):
        ps, rs = min(((ps[n], rs[n]) for ps, rs in raced), key=lambda x: float(x[1].aic))
        (alt,) = run([ps], Plan(degrees=(degree,)), [rs])
        if float(alt.aic) < float(best[j].aic):
            best[j] = alt
    return best


def unfold_dots(
    prep: PreparedCapture,
    ks: Sequence[int],
    run: Runner,
    best: Sequence[FitResult],
    search: SearchSettings = SearchSettings(),
) -> tuple[list[FitResult], dict[int, Rival]]:
    """Of dots `ks` with kept fits `best`, those whose kept path doubles back on itself
    (`unfolded_start`'s ratio above `fold_ratio`) fitted again, all stages, from their
    positions in order along their principal axis at their mean tilt; the lower AIC kept,
    the other its `Rival`. A path that really turns back (a vibrating dot at its turning
    point) keeps its own fit. A kept arc is left as it is: it sweeps its ellipse one way
    and cannot zigzag. Returns (the kept fits, {index into `ks`: Rival} for the dots
    refitted)."""
    cfg = prep.config
    best = list(best)
    rivals: dict[int, Rival] = {}
    folded = []
    for j, b in enumerate(best):
        if cfg.path == "arc" or (cfg.path == "poly" and int(b.degree) < 0):
            continue
        start, ratio = unfolded_start(np.asarray(b.D))
        if ratio > search.fold_ratio:
            r = np.repeat(np.asarray(b.r).mean(0, keepdims=True), len(start), 0)
            folded.append((j, prep.problem_for(ks[j], r, start)))
    if folded:
        js, ps = zip(*folded, strict=True)
        for j, alt in zip(js, run(list(ps), Plan(), None), strict=True):
            kept, other = (alt, best[j]) if float(alt.aic) < float(best[j].aic) else (best[j], alt)
            best[j], rivals[j] = kept, _rival(kept, other)
    return best, rivals


@dataclass(frozen=True)
class Rival:
    """The best full fit of a dot from the starts its kept fit did not come from (or from
    its places unfolded, `unfolded_start`): how much higher its AIC is (≥ 0) and how far
    its path lies from the kept one (mm, the mean distance over the moments, either order,
    `metrics.path_error`). A rival within a few
    AIC units but many bounds away says that the data do not decide between two paths."""

    aic_gap: float
    shift_mm: float


def _rival(kept: FitResult, other: FitResult) -> Rival:
    return Rival(
        aic_gap=float(other.aic) - float(kept.aic),
        shift_mm=float(path_error(np.asarray(other.D), np.asarray(kept.D))),
    )


def _closer(raced: Rival | None, unfolded: Rival | None, same_kept: bool) -> Rival | None:
    """A dot's rival when both the race from the other starts and the unfolding fitted
    one: the one nearer in AIC while both are measured against the same kept fit; the
    race's where the race replaced the kept fit (its rival is then the fit it replaced,
    which is no worse than the unfolding's)."""
    if raced is None or unfolded is None:
        return unfolded if raced is None else raced
    if same_kept and unfolded.aic_gap < raced.aic_gap:
        return unfolded
    return raced


@dataclass(frozen=True)
class Searched:
    """A dot's kept fit and, where the search fitted one, its `Rival`."""

    result: FitResult
    rival: Rival | None = None


def search_dots(
    prep: PreparedCapture,
    ks: Sequence[int],
    run: Runner,
    search: SearchSettings = SearchSettings(),
    hints: dict[int, tuple[np.ndarray, np.ndarray]] | None = None,
) -> list[Searched]:
    """Fit dots `ks` of a prepared capture from several starts each; keep the smallest AIC.

    The starts: for each camera, the path of a fit to that camera's crop alone
    (`prepare.monocular`) put at constant depth (`prepare.view_start`); the streak-end
    path; its constant-depth variant. A straight stereo start can pair the moments of the
    two views wrongly (the two images are each explained, but the depth trend is reversed
    or folded), a local minimum that no small perturbation leaves; one view alone has no
    pairing to get wrong, and its path is a start from which the stereo fit only has the
    depth to find. `search.starts` picks them (`SearchSettings`); with "views" the stereo
    starts join only for a dot whose best view start fits badly.

    With the default degree="auto", the starts race at the lowest candidate degree; a
    race winner seen obliquely (further than `twofold_deg` from a camera's line of sight)
    races again from its tilt mirrored about each such line (`mirrored_tilt`); only the
    winner goes on to the higher degrees and the arc. Then, in this order: a kept fit
    whose normal turns by more than `tilt_reversal_rad` is fitted once more, all stages,
    from its own path with the tilt reversed in time (lower AIC kept); one that leaves its
    streak unexplained or keeps a polynomial over the arc is raced from closed-loop starts
    around its path (`loop_starts`; lower AIC kept); one whose path doubles back along its
    principal axis is fitted again from its places in order along it (`unfolded_start`;
    lower AIC kept, the other its `Rival`); one that still leaves its streak not quite
    explained (`rival_misfit`) is fitted through all stages from every other start of the
    race, the lower AIC kept and the other its `Rival` (of two rivals, the nearer in
    AIC). `run` fits a list of problems under a `Plan` (`one_by_one`, `as_batch`); the
    starts of a race run in `search.workers` threads, so `run` must be safe to call from
    several threads at once.

    `hints`: a start (r0, D0) for some dots (by index k), e.g. the path that a marker's
    previous frame predicts (`sequence.predicted_starts`). Such a dot is first fitted from
    it alone; only where that fit is bad (`fallback_rms`) does the race above run, with
    it as the first entrant. Every later check is the same, but for the mirrored tilt,
    which the fit that predicted the start went through.
    """
    ks = list(ks)
    cfg = prep.config
    degree_race = cfg.path == "poly" and cfg.degree == "auto"
    # The race's fits are final only when there is no degree race; otherwise they only
    # compare starts, and stop at `race_steps` (the winner goes on).
    if degree_race:
        lowest = min(cfg.degrees)
        plan = Plan(degrees=(lowest,), arc=False, psf_stage=False, max_steps=search.race_steps)
    else:
        plan = Plan(arc=False)
    workers = default_workers() if search.workers is None else search.workers
    hints = hints or {}
    best, best_problem, best_name = [None] * len(ks), [None] * len(ks), [None] * len(ks)

    def race(js, which, earlier=False):
        if not js:
            return
        got = _race(
            prep,
            [ks[j] for j in js],
            run,
            plan,
            which,
            search,
            workers,
            *([[x[j] for j in js] for x in (best, best_problem, best_name)] if earlier else []),
            hints=hints,
        )
        for j, b, p, name in zip(js, *got, strict=True):
            best[j], best_problem[j], best_name[j] = b, p, name

    hinted = [j for j, k in enumerate(ks) if k in hints]
    race(hinted, ("predicted",))
    race([j for j in range(len(ks)) if j not in hinted], STARTS[search.starts])
    race([j for j in hinted if _fits_badly(best[j], search)], STARTS[search.starts], True)
    bad = (
        [j for j, b in enumerate(best) if _fits_badly(b, search)]
        if search.starts == "views"
        else []
    )
    # The stereo starts, for the dots that neither view start fits (a monocular fit gone
    # astray in both views); no warning: the result is judged on its own.
    race(bad, ("ends", "depth"), True)
    # A predicted start's attitude is that of a fit that went through this check (its
    # frame's, or the frame that predicted it): where its fit explains the dot, a mirrored
    # race would only confirm it.
    predicted = {
        j
        for j, name in enumerate(best_name)
        if name == "predicted" and not _fits_badly(best[j], search)
    }
    mirrored = _mirrored(prep, ks, best, search, skip=predicted)
    if mirrored:
        js, ps = zip(*mirrored, strict=True)
        for j, p, r in zip(js, ps, run(list(ps), plan, None), strict=True):
            if float(r.aic) < float(best[j].aic):
                best[j], best_problem[j], best_name[j] = r, p, "mirrored"
    if degree_race:
        higher = tuple(d for d in sorted(set(cfg.degrees)) if d > lowest)
        best = run(best_problem, Plan(degrees=higher), best)  # then the arc, with `cfg.arc`
    turned = [j for j, b in enumerate(best) if _tilt_turn(b) > search.tilt_reversal_rad]
    if turned:
        flipped = [
            prep.problem_for(ks[j], np.asarray(best[j].r)[::-1], np.asarray(best[j].D))
            for j in turned
        ]
        for j, alt in zip(turned, run(flipped, Plan(), None), strict=True):
            if float(alt.aic) < float(best[j].aic):
                best[j] = alt
    if degree_race:
        best = _loops(prep, ks, run, best, max(cfg.degrees), cfg.arc, search, workers)
    best, unfolded = unfold_dots(prep, ks, run, best, search)
    before = list(best)
    best, rivals = _rivals(prep, ks, run, best, best_name, search, workers)
    rivals = [_closer(r, unfolded.get(j), best[j] is before[j]) for j, r in enumerate(rivals)]
    # Report the streak-end path as the initial path (the contract's initial_moments).
    first = [prep.problems[k] for k in ks]
    return [
        Searched(dataclasses.replace(b, r0=p.r0, D0=p.D0), rival)
        for b, p, rival in zip(best, first, rivals, strict=True)
    ]


def fit_dots(
    prep: PreparedCapture,
    ks: Sequence[int],
    run: Runner,
    search: SearchSettings = SearchSettings(),
) -> list[FitResult]:
    """The kept fit of each of dots `ks` (`search_dots` without the rivals)."""
    return [s.result for s in search_dots(prep, ks, run, search)]


def _rivals(prep, ks, run, best, names, search, workers):
    """The dots whose kept fit leaves their streak not quite explained (`rival_misfit`)
    fitted through all stages from each start of the race that their kept fit did not
    come from; the lower AIC is kept, and each such dot's `Rival` is the other."""
    rivals: list[Rival | None] = [None] * len(ks)
    flagged = [
        j
        for j, (k, b) in enumerate(zip(ks, best, strict=True))
        if streak(prep.problems[k], b).misfit > search.rival_misfit
    ]
    best = list(best)
    for name in sorted({names[j] for j in flagged}):
        js = [j for j in flagged if names[j] == name]
        others = tuple(s for s in STARTS["all"] if s != name)
        alt, _, _ = _race(prep, [ks[j] for j in js], run, Plan(), others, search, workers)
        for j, a in zip(js, alt, strict=True):
            kept, other = (a, best[j]) if float(a.aic) < float(best[j].aic) else (best[j], a)
            best[j], rivals[j] = kept, _rival(kept, other)
    return best, rivals
