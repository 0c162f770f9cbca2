"""A capture in, its fitted dots out: prepare → search each dot → capture-level refits.

`fit_capture` detects and prepares the dots (`jaxblur.prepare`), fits each one through the
per-dot search (`jaxblur.search`), then looks at the capture as a whole: where the
residuals show signal-dependent noise, it fits again with each pixel weighted by its shot
noise; where the dots come out blurred by the optics, it fits again with the PSF free in
the search. It warns about fits that did not converge or do not explain their crops.
Progress goes to a callback; files, the command line and plots are elsewhere
(`jaxblur.io`, `jaxblur.cli`, `jaxblur.plot`).
"""

from __future__ import annotations

import dataclasses
import logging
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import jax
import numpy as np

from .diagnostics import (
    dot_radius_px,
    light_peaks,
    plateau_variance,
    shot_gain,
    streak,
    view_angles_deg,
)
from .fit import FitConfig
from .io import Capture
from .metrics import path_error
from .prepare import PreparedCapture, Shapes, prepare_capture
from .result import FittedTarget, model_name
from .search import Plan, SearchSettings, as_batch, one_by_one, search_dots

__all__ = ["Settings", "DotEvent", "fit_capture", "prepared_for", "nearest_starts", "refit_dot"]

logger = logging.getLogger("jaxblur")


@dataclass(frozen=True)
class Settings:
    """Everything `fit_capture` is told: the fit, the search, and the capture-level rules.

    docs/design/noise.md and optics.md give the measurements behind the defaults.
    """

    fit: FitConfig = FitConfig()
    search: SearchSettings = SearchSettings()
    # Moments N of each path; None: the capture's.
    moments: int | None = None
    # Gray levels per electron to weight pixels by shot noise too; "auto": estimated from
    # the residuals and used where they show it; None or 0: the background's σ everywhere.
    gain: float | str | None = "auto"
    # Fit all dots of a pass as one vmapped batch (sharded over devices) instead of in turn.
    batch: bool = False
    # "auto" gain: refit where the pooled estimate exceeds this many standard errors ...
    auto_gain_z: float = 4.0
    # ... and adds more than this × σ² to the brightest dot pixels' variance.
    auto_gain_var: float = 0.2
    # ... unless the residuals on the dots' plateaus, where shot noise is largest, show less
    # than this share of the variance that gain adds there (above the background's σ²): a
    # misfit at the edges, not noise.
    auto_gain_plateau: float = 0.5
    # A dot whose path moves by more than this many bounds (crlb_mm) between its fit at
    # the background's σ and its refit with the auto gain is suspect (gain_shift): its
    # answer depends on how its residuals are weighted, so they are not noise alone.
    gain_shift_bounds: float = 3.0
    # Refit with the PSF free in the search where the dots' median PSF variance exceeds this (px²).
    psf_search_var: float = 0.1
    # A kept fit whose residual RMS exceeds this multiple of the noise σ warns (misfit).
    misfit_rms: float = 1.1
    # A kept fit whose χ² per streak pixel exceeds this is suspect (streak_misfit).
    streak_chi2: float = 1.3
    # A dot whose normal is further than this (degrees) from a camera's line of sight is
    # suspect (near_edge_on): near edge-on the model over-covers the sliver the dot becomes
    # (1 % of its light at 85°; fits measured at the bound with one camera at 80–84°).
    edge_on_deg: float = 85.0
    # A dot with more than this share of its streak's pixels masked (clipped) is suspect.
    masked_share: float = 0.5
    # A dot whose rival fit (`search.Rival`) lies more than `rival_bounds` × its bound away
    # with an AIC less than `rival_aic` higher is suspect (bound_exceeded): the data do not
    # decide between the two paths.
    rival_aic: float = 10.0
    rival_bounds: float = 3.0
    # A dot whose fit leaves its streak unexplained (`streak_chi2`) and whose light has two
    # maxima at least `touching_spacing` dot radii apart with a dip deeper than
    # `touching_dip` between (`diagnostics.light_peaks`) is one blob of two dots whose
    # streaks touch (or of a dot and another object): skipped, "touching".
    touching_spacing: float = 1.5
    touching_dip: float = 0.15

    def __post_init__(self):
        g = self.gain
        if not (g is None or g == "auto" or (not isinstance(g, str) and g >= 0.0)):
            raise ValueError(f"`Settings(gain={g!r})` must be a number ≥ 0, 'auto' or None")
        if self.moments is not None and not (isinstance(self.moments, int) and self.moments >= 1):
            raise ValueError(f"`Settings(moments={self.moments!r})` must be a positive integer")


@dataclass(frozen=True)
class DotEvent:
    """What `fit_capture` reports to its `on_dot` callback: `stage` is "compiling" (the
    first dot of a pass, whose fit compiles), "fitted" (a dot done) or "refit" (a
    capture-level refit begins; `note` says why, as the "jaxblur" logger does); `done` of
    `total` dots in this pass."""

    stage: str
    done: int
    total: int
    fitted: FittedTarget | None = None
    note: str = ""
    # The crops' size (width, height in px) that the fit compiles for ("compiling" only).
    crop_px: tuple[int, int] | None = None
    # All the shapes that key the compilation (`prepare.Shapes`; "compiling" only).
    shapes: Shapes | None = None


def _fit_pass(
    prep: PreparedCapture,
    settings: Settings,
    on_dot: Callable[[DotEvent], None],
    hints: dict[int, tuple[np.ndarray, np.ndarray]] | None = None,
) -> list[FittedTarget]:
    """Every dot of a prepared capture through the search, at its noise model: one dot
    after another, or all of them as one batch (`Settings.batch`; each dot's `seconds`
    then the batch's share). `hints`: the dots' predicted starts (`search.search_dots`)."""
    cfg, search = prep.config, settings.search
    gain = float(prep.gain) if prep.gain else None
    n = len(prep.problems)
    if settings.batch:
        groups, run = [list(range(n))], as_batch(cfg, search, size=n)
    else:
        groups, run = [[k] for k in range(n)], one_by_one(cfg, search)
    fitted: list[FittedTarget] = []
    for ks in groups:
        if not fitted:
            w, h = prep.boxes[ks[0]][0][2:4]
            on_dot(DotEvent("compiling", 0, n, crop_px=(int(w), int(h)), shapes=prep.shapes))
        t0 = time.perf_counter()
        found = search_dots(prep, ks, run, search, hints)
        jax.block_until_ready([s.result for s in found])
        dt = (time.perf_counter() - t0) / len(ks)
        for k, s in zip(ks, found, strict=True):
            r = s.result
            f = FittedTarget(
                prep.ids[k],
                prep.targets[k],
                prep.boxes[k],
                r,
                dt,
                model_name(cfg, r),
                gain,
                rival=s.rival,
            )
            fitted.append(f)
            on_dot(DotEvent("fitted", len(fitted), n, f))
    return fitted


def _pooled_gain(prep: PreparedCapture, fitted: list[FittedTarget]) -> tuple[float, float, float]:
    """`diagnostics.shot_gain` over a capture's converged dots, inverse-variance pooled:
    (gain, its standard error, the extra variance it gives the brightest dot pixels in
    units of σ²); (0, inf, 0) without a converged dot (a fit that went astray leaves
    residuals that say nothing of the noise)."""
    pairs = [(p, f) for p, f in zip(prep.problems, fitted, strict=True) if f.result.converged]
    if not pairs:
        return 0.0, float("inf"), 0.0
    est = [shot_gain(p, f.result) for p, f in pairs]
    fitted = [f for _, f in pairs]
    w = np.array([1.0 / max(se, 1e-300) ** 2 for _, se in est])
    g = float(np.sum(w * np.array([g for g, _ in est])) / np.sum(w))
    contrast = max(float(np.max(np.abs(np.asarray(f.result.photometry)[:, 1]))) for f in fitted)
    var = float(np.mean([float(f.result.noise_sigma) ** 2 for f in fitted]))
    return g, float(1.0 / np.sqrt(np.sum(w))), g * contrast / var


def _plateau(
    prep: PreparedCapture, fitted: list[FittedTarget], gain: float
) -> tuple[float, float, float]:
    """The mean square of the residuals on the converged dots' plateaus
    (`diagnostics.plateau_variance`), the mean that shot noise of `gain` predicts there
    (each dot's σ² plus gain × its mean signal) and the mean without it (σ² alone);
    (inf, 0, 0) where the plateaus have fewer than `_PLATEAU_PIXELS` pixels (too few to
    tell) or the gain is not positive."""
    sq, signal, floor, n = 0.0, 0.0, 0.0, 0
    for p, f in zip(prep.problems, fitted, strict=True):
        if not f.result.converged:
            continue
        s, sig, k = plateau_variance(p, f.result)
        sq, signal, n = sq + s, signal + sig, n + k
        floor += k * float(f.result.noise_sigma) ** 2
    if n < _PLATEAU_PIXELS or gain <= 0.0:
        return float("inf"), 0.0, 0.0
    return sq / n, (floor + gain * signal) / n, floor / n


# Pixels the plateau test needs: with 50, the mean square of Gaussian residuals has a
# standard error of 20 % (√(2/50)): half the predicted mean is 2.5 standard errors below it.
_PLATEAU_PIXELS = 50


def _pooled_psf(fitted: list[FittedTarget]) -> float:
    """The median over converged dots of the larger of each dot's two PSF variances
    (px²); 0 without a converged dot."""
    v = [float(np.max(np.asarray(f.result.photometry)[:, 2])) for f in fitted if f.result.converged]
    return float(np.median(v)) if v else 0.0


def _verdict(
    prep: PreparedCapture, f: FittedTarget, problem, settings: Settings
) -> tuple[str, list[dict]]:
    """A fitted dot's quality ("good", "suspect" or "failed") and its warnings, each a
    machine-readable code with a sentence (docs/formats.md lists them)."""
    r = f.result
    rms, sigma = float(r.residual_rms), float(r.noise_sigma)
    out = []

    def warn(code: str, message: str) -> None:
        out.append({"code": code, "message": message})

    if not bool(r.converged):
        warn("not_converged", f"the fit did not converge in {int(r.steps)} steps")
    if not np.isfinite(float(r.crlb_mm)):
        warn("no_bound", "the Fisher information gives no finite bound")
    failed = bool(out)
    if rms > settings.misfit_rms * sigma:
        warn(
            "misfit",
            f"residual RMS {rms:.2f} is {rms / sigma:.2f}× the background noise σ {sigma:.2f}: "
            "the model does not explain the crops to the noise; D_sd_mm and crlb_mm are "
            "optimistic",
        )
    fit_of_streak = streak(problem, r)
    if fit_of_streak.misfit > settings.streak_chi2:
        warn(
            "streak_misfit",
            f"χ² per pixel on the streak is {fit_of_streak.misfit:.2f}: the fitted path "
            "leaves the streak unexplained (another basin, or a model that does not fit this "
            "motion)",
        )
        rho = dot_radius_px(prep.capture.rig, prep.capture.radius_mm, np.asarray(r.D))
        for c, pk in enumerate(light_peaks(problem, r, rho)):
            if (
                pk.separation_px >= settings.touching_spacing * rho[c]
                and pk.dip > settings.touching_dip
            ):
                sep = pk.separation_px
                warn(
                    "touching",
                    f"the {('left', 'right')[c]} crop's light has two maxima {sep:.0f} px apart "
                    f"({sep / rho[c]:.1f} dot radii) with a {100 * pk.dip:.0f} % dip between, "
                    "which one dot's fit does not explain: two dots whose streaks touch (or a "
                    "dot and another object) seen as one blob",
                )
                break
        if any(w["code"] == "touching" for w in out):
            failed = True
    angle = max(view_angles_deg(prep.capture.rig, r))
    if angle > settings.edge_on_deg:
        warn(
            "near_edge_on",
            f"the dot's normal is {angle:.0f}° from a camera's line of sight (> "
            f"{settings.edge_on_deg:g}°): near edge-on the model over-covers the dot",
        )
    rival, bound_mm = f.rival, float(r.crlb_mm)
    if (
        rival is not None
        and rival.aic_gap < settings.rival_aic
        and rival.shift_mm > settings.rival_bounds * bound_mm
    ):
        warn(
            "bound_exceeded",
            f"a fit from another start lies {rival.shift_mm:.3g} mm away "
            f"({rival.shift_mm / bound_mm:.1f}× crlb_mm) and explains the crops almost as well "
            f"(AIC {rival.aic_gap:+.1f}): the data do not decide between the two paths, and "
            "the error can exceed the bound",
        )
    shift = f.gain_shift_mm
    if shift is not None and shift > settings.gain_shift_bounds * bound_mm:
        warn(
            "gain_shift",
            f"weighted by the shot-noise gain {f.gain:.4g} read off the residuals, the path "
            f"moved {shift:.3g} mm ({shift / bound_mm:.1f}× crlb_mm) from its fit at the "
            "background's σ: the answer depends on how the residuals are weighted, so they "
            "are not noise alone (a model that does not fit: a wrong radius, PSF or "
            "calibration)",
        )
    share = fit_of_streak.masked_share
    if share > 0.0:
        warn(
            "saturated",
            f"{100 * share:.0f} % of the streak's pixels are masked (clipped at the sensor's "
            "range): they carry no information",
        )
    suspect = any(
        w["code"] in ("misfit", "streak_misfit", "near_edge_on", "bound_exceeded", "gain_shift")
        for w in out
    ) or (share > settings.masked_share)
    return ("failed" if failed else "suspect" if suspect else "good"), out


def _judge(prep: PreparedCapture, fitted: list[FittedTarget], settings: Settings):
    """Each dot with its verdict; the fits that did not converge or do not explain their
    crops also warn (Python warnings)."""
    judged = []
    for f, problem in zip(fitted, prep.problems, strict=True):
        quality, notes = _verdict(prep, f, problem, settings)
        judged.append(dataclasses.replace(f, quality=quality, warnings=notes))
        codes = {w["code"]: w["message"] for w in notes}
        if "touching" in codes:
            continue  # not a dot: `fit_capture` skips it with its own warning
        if "not_converged" in codes:
            warnings.warn(
                f"target {f.id}: {codes['not_converged']}; written with converged=false",
                stacklevel=3,
            )
        elif "misfit" in codes:
            warnings.warn(
                f"target {f.id}: {codes['misfit']} (signal-dependent noise, a wrong radius or "
                "calibration, another object in the crop)",
                stacklevel=3,
            )
    return judged


def nearest_starts(
    prep: PreparedCapture,
    starts: Sequence[tuple[np.ndarray, np.ndarray]],
    gate_mm: float,
    gate_paths: float,
) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Each dot's nearest of the candidate paths `starts` (r0, D0), by the distance from
    the candidate's centroid to the centroid of the dot's streak-end path, where it is
    within `gate_mm` + `gate_paths` × the candidate's travel (first to last moment); the
    dots with none so near are left out."""
    out: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    if not starts:
        return out
    centre = np.array([np.mean(np.asarray(D), axis=0) for _, D in starts])
    travel = np.array([np.linalg.norm(np.asarray(D)[-1] - np.asarray(D)[0]) for _, D in starts])
    for k, (_, D0) in enumerate(prep.inits):
        far = np.linalg.norm(centre - np.mean(np.asarray(D0), axis=0), axis=1)
        i = int(np.argmin(far))
        if far[i] <= gate_mm + gate_paths * travel[i]:
            r, D = starts[i]
            if np.shape(D) == np.shape(D0):
                out[k] = (np.asarray(r, dtype=float), np.asarray(D, dtype=float))
    return out


def prepared_for(
    capture: Capture, settings: Settings, shapes: Shapes | None = None
) -> PreparedCapture:
    """The capture's dots detected and their problems built as `fit_capture` fits them
    (`prepare.prepare_capture` with `settings`' fit configuration, moments and, unless it
    is "auto", gain)."""
    gain = None if settings.gain == "auto" else settings.gain
    return prepare_capture(
        capture, settings.fit, moments=settings.moments, gain=gain, shapes=shapes
    )


def fit_capture(
    capture: Capture,
    settings: Settings | None = None,
    on_dot: Callable[[DotEvent], None] | None = None,
    *,
    shapes: Shapes | None = None,
    starts: Sequence[tuple[np.ndarray, np.ndarray]] = (),
    gate_mm: float = 5.0,
    gate_paths: float = 1.0,
    prepared: PreparedCapture | None = None,
) -> tuple[list[FittedTarget], list[dict]]:
    """Detect, match and fit every dot of a capture. Returns (fitted dots, skipped dots
    with their reasons).

    Each dot goes through the per-dot search (`search.fit_dots`, `settings.search`),
    one after another or, with `settings.batch`, all at once. `settings.gain` "auto" (the
    default): fit with the background's σ, estimate the shot-noise gain from the
    residuals (pooled over the dots) and, where it is significant and matters
    (`Settings.auto_gain_z`, `auto_gain_var`) and reaches the dots' plateaus as shot noise
    would (`auto_gain_plateau`: a misfit's residuals do not), fit again with it (each
    dot's `seconds` then count both fits); a number weights every pass with that gain.
    Where the dots come out blurred by the optics (`Settings.psf_search_var`), the capture is fitted
    again with the PSF free throughout and each dot keeps the fit with the lower AIC. Each
    dot's `quality` and `warnings` say whether to trust it: "failed" (not converged, or no
    finite bound), "suspect" (residuals above the noise, `misfit_rms`; an unexplained
    streak, `streak_chi2`; seen nearer edge-on than `edge_on_deg`; more than
    `masked_share` of the streak masked; a rival fit from other starts as good by AIC but
    beyond `rival_bounds` × the bound, `rival_aic`; a path that the auto gain's refit moved by
    more than `gain_shift_bounds` × the bound) or "good". A fit that did not converge, or whose
    residuals exceed the noise, also warns.
    `on_dot(DotEvent)` hears of each dot as it finishes. `shapes`: fit at least this crop
    size and these sizes (`prepare.Shapes`; a sequence's frames share one compilation so).
    `starts`: paths (r0, D0) at the capture's moments that its dots may follow, e.g. as
    a sequence's previous frame predicts them (`sequence.predicted_starts`): a dot within
    the gate of one (`nearest_starts`) is fitted from it first, and searched from the
    usual starts only where that fit is bad (`search.search_dots`).
    `prepared`: this capture already detected and prepared, as this function would
    (`prepared_for`), e.g. by a sequence's fit reading the next frame ahead.
    """
    settings = Settings() if settings is None else settings
    on_dot = on_dot or (lambda event: None)
    if settings.batch and jax.default_backend() == "cpu":
        warnings.warn(
            "a vmapped batch (--batch, Settings.batch) on CPU is no faster than dot by dot "
            "and compiles for longer (docs/results.md, 'Batches on CPU'): batches are for "
            "accelerators",
            stacklevel=2,
        )
    auto = settings.gain == "auto"
    if prepared is None:
        prep = prepared_for(capture, settings, shapes)
    elif prepared.capture is not capture:
        raise ValueError("fit_capture(prepared=) holds another capture than the one to fit")
    else:
        prep = prepared
    hints = nearest_starts(prep, starts, gate_mm, gate_paths)
    fitted = _fit_pass(prep, settings, on_dot, hints)
    if auto and fitted:
        g, se, extra = _pooled_gain(prep, fitted)
        shows = g > settings.auto_gain_z * se and extra > settings.auto_gain_var
        seen, expected, floor = _plateau(prep, fitted, g) if shows else (0.0, 0.0, 0.0)
        if shows and seen - floor < settings.auto_gain_plateau * (expected - floor):
            # Residuals that grow at the dot's edge but not on its plateau are a misfit,
            # not shot noise: weighting them away would hide it (docs/design/noise.md).
            logger.info(
                "the residuals' variance grows with the signal (gain %.4g) but not on the "
                "dots' plateaus (%.3g gray levels² against %.3g for shot noise and %.3g for "
                "the background's σ): no refit",
                g,
                seen,
                expected,
                floor,
            )
        elif shows:
            note = (
                f"the residuals' variance grows with the signal: shot-noise gain {g:.4g} ± "
                f"{se:.2g} gray levels per electron; fitting again with it"
            )
            logger.info(note)
            on_dot(DotEvent("refit", 0, len(fitted), note=note))
            first = fitted
            prep = prep.rebuilt(gain=g)
            fitted = [
                dataclasses.replace(
                    f,
                    seconds=f.seconds + a.seconds,
                    gain_shift_mm=float(path_error(np.asarray(f.result.D), np.asarray(a.result.D))),
                )
                for f, a in zip(_fit_pass(prep, settings, on_dot, hints), first, strict=True)
            ]
    v = _pooled_psf(fitted) if settings.fit.psf != "none" else 0.0
    if v > settings.psf_search_var:
        note = (
            f"the dots are blurred by the optics (PSF variance {v:.3g} px², a Gaussian σ of "
            f"{np.sqrt(v):.2f} px); fitting again with the PSF free in the search"
        )
        logger.info(note)
        on_dot(DotEvent("refit", 0, len(fitted), note=note))
        again = _fit_pass(prep.rebuilt(psf_search=True), settings, on_dot, hints)
        fitted = [
            dataclasses.replace(
                b if b.result.aic < a.result.aic else a,
                seconds=a.seconds + b.seconds,
                gain_shift_mm=a.gain_shift_mm,  # the weighting's effect, as refitted
            )
            for a, b in zip(fitted, again, strict=True)
        ]
    judged, skipped = [], list(prep.skipped)
    for f in _judge(prep, fitted, settings):
        touching = [w for w in f.warnings if w["code"] == "touching"]
        if not touching:
            judged.append(f)
            continue
        # Never a merged blob as one dot: listed with the reason instead.
        where = np.asarray(f.target.left.centroid).tolist()
        at = np.round(where, 1).tolist()
        warnings.warn(
            f"target {f.id} at left {at}: {touching[0]['message']}: skipped", stacklevel=2
        )
        skipped.append(
            {"id": f.id, "reason": "touching", "left_px": where, "detail": touching[0]["message"]}
        )
    return judged, skipped


def refit_dot(
    capture: Capture,
    settings: Settings,
    detection: int | str | float,
    starts: list[tuple[np.ndarray, np.ndarray]],
    *,
    gain: float | None = None,
    shapes: Shapes | None = None,
) -> list[FittedTarget] | None:
    """The dot `detection` (its id in `fit_capture`'s results) of a capture fitted again,
    through every stage (degrees, arc, PSF, bound), from each start (r0, D0) of `starts`
    instead of the search's starts, each judged as `fit_capture` judges (`quality`,
    `warnings`). None where the capture has no such dot. The fits share one problem (crops,
    noise model, `shapes`), so their AICs compare: a sequence fits a dot from the path
    that its marker's neighbouring frames predict and from its own path, and keeps the
    lower AIC (`sequence.repair_sequence`)."""
    prep = prepare_capture(
        capture, settings.fit, moments=settings.moments, gain=gain, shapes=shapes
    )
    if detection not in prep.ids:
        return None
    k = prep.ids.index(detection)
    out = []
    for r0, D0 in starts:
        t0 = time.perf_counter()
        problem = prep.problem_for(k, np.asarray(r0), np.asarray(D0))
        r = one_by_one(prep.config, settings.search)([problem], Plan(), None)[0]
        r = dataclasses.replace(r, r0=prep.problems[k].r0, D0=prep.problems[k].D0)
        f = FittedTarget(
            prep.ids[k],
            prep.targets[k],
            prep.boxes[k],
            r,
            time.perf_counter() - t0,
            model_name(prep.config, r),
            gain,
        )
        quality, notes = _verdict(prep, f, prep.problems[k], settings)
        out.append(dataclasses.replace(f, quality=quality, warnings=notes))
    return out
