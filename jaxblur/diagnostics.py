"""What a fit says beyond χ²: signal-dependent noise, an unexplained streak, masked pixels
on the streak, two maxima of the light where one dot makes one (streaks that touch), and
how obliquely each camera sees the dot.

The first three compare the observed crops with the model image of a fit (`FitResult`: its
sub-sample path and photometry, whatever path model it kept) on a problem's crops.
"""

from __future__ import annotations

import collections
import threading
from typing import NamedTuple

import cv2
import numpy as np
from jaxtyping import Float

from .camera import StereoRig
from .fit import FitProblem, FitResult, coverage
from .render import PSF_RADIUS, Photometry
from .rotation import euler_to_matrix

__all__ = [
    "Streak",
    "model_images",
    "shot_gain",
    "plateau_variance",
    "streak",
    "Peaks",
    "dot_radius_px",
    "light_peaks",
    "view_angles_deg",
]


def model_images(problem: FitProblem, result: FitResult):
    """(camera, model image, weighted-pixel mask) of each camera with weighted pixels: the
    model of the fit `result` (its sub-sample path and photometry, whatever path model it
    kept) on `problem`'s crops. Read-only arrays."""
    key = (problem, result.r_sub, result.D_sub, result.photometry)
    with _lock:
        for entry in _recent:
            if all(a is b for a, b in zip(entry[0], key, strict=True)):
                return iter(entry[1])
    images = []
    for c in range(2):
        keep = np.asarray(problem.weight[c]) > 0
        if not np.any(keep):
            continue
        cov = coverage(problem.crops[c], problem.target, result.r_sub, result.D_sub)
        m = np.asarray(Photometry(*result.photometry[c]).apply(cov, PSF_RADIUS))
        for a in (m, keep):
            a.flags.writeable = False
        images.append((c, m, keep))
    with _lock:
        _recent.appendleft((key, images))
    return iter(images)


# The same fit's model is asked for by several checks in turn (the search's loop and
# rival tests, the verdict, the shot-noise gain): the last few, by the identity of the
# problem and of the result's path and photometry arrays (kept alive here, so an identity
# is never another object's).
_recent: collections.deque = collections.deque(maxlen=8)
_lock = threading.Lock()


def shot_gain(problem: FitProblem, result: FitResult) -> tuple[float, float]:
    """How the residuals' variance grows with the signal: (gain, its standard error).

    The weighted least-squares line var(o − m) = v₀ + gain · (m − b) through the squared
    residuals of both crops' weighted pixels, m the model image of the fit `result` (its
    sub-sample path and photometry, whatever path model it kept), b each camera's fitted
    background. Where the signal-dependent part of the noise is shot noise, gain
    estimates the camera's gray levels per electron (`prepare.prepare_problem(gain=)`); ≈ 0 where
    every pixel has the same noise. `problem` is any problem on the same crops (the
    result's own, or its start's). (0, inf) where no weighted pixel carries signal
    (nothing to tell the gain by).
    """
    xs, ys = [], []
    for c, m, keep in model_images(problem, result):
        b = float(result.photometry[c, 0])
        xs.append((m - b)[keep])
        ys.append((np.asarray(problem.observed[c]) - m)[keep] ** 2)
    x = np.concatenate(xs) if xs else np.zeros(0)
    if x.size < 3 or np.ptp(x) <= 0.0:
        return 0.0, float("inf")
    y = np.concatenate(ys)
    X = np.stack([np.ones_like(x), x], axis=1)
    # Weighted least squares: a squared Gaussian residual of variance v has variance 2v²,
    # so the squares on the dot (large v) are the noisy ones; plain least squares there
    # understates the error (measured: a known gain 0.05 read as 0.058 ± 0.002). Weights
    # from the line of the previous pass, twice; the covariance is scaled up by the
    # weighted residuals' spread where it exceeds the Gaussian 2v² (quantised data).
    coef, *_ = np.linalg.lstsq(X, y, rcond=None)
    for _ in range(2):
        v = np.maximum(X @ coef, 1e-3 * max(float(np.mean(y)), 1e-12))
        omega = 1.0 / (2.0 * v**2)
        A = np.linalg.inv(X.T @ (omega[:, None] * X))
        coef = A @ (X.T @ (omega * y))
    e = y - X @ coef
    spread = float(np.sum(omega * e**2)) / max(len(y) - 2, 1)
    return float(coef[1]), float(np.sqrt(A[1, 1] * max(spread, 1.0)))


def plateau_variance(
    problem: FitProblem, result: FitResult, top: float = 0.7, inset_px: int = 2
) -> tuple[float, float, int]:
    """The residuals on the dot's plateau, where shot noise is largest: (their sum of
    squares, the sum of their signal m − b, their count), over the weighted pixels of each
    camera whose model signal, and that of every pixel within `inset_px` of them, is at
    least `top` of that camera's largest (as in `shot_gain`). Shot noise of gain g predicts
    a mean square of σ² + g · (mean signal) there; a model misfit (a wrong radius, PSF or
    calibration) leaves its residuals where the model image changes, at the dot's edge,
    which the inset keeps out (a PSF of σ = 0.7 px reaches 2 px in by 0.2 % of its
    edge step), and the plateau at σ². (0, 0, 0) where no pixel carries signal."""
    sq, sig, n = 0.0, 0.0, 0
    side = 2 * int(inset_px) + 1
    for c, m, keep in model_images(problem, result):
        x = m - float(result.photometry[c, 0])
        peak = float(np.max(x[keep]))
        if peak <= 0.0:
            continue  # a dark dot: less light on the dot, so no bright plateau to test
        high = (x >= top * peak).astype(np.uint8)
        inner = cv2.erode(high, np.ones((side, side), np.uint8), borderValue=0).astype(bool)
        on = keep & inner
        sq += float(np.sum((np.asarray(problem.observed[c]) - m)[on] ** 2))
        sig += float(np.sum(x[on]))
        n += int(on.sum())
    return sq, sig, n


class Streak(NamedTuple):
    """How a fit explains the dot's streak (`streak`): `misfit`, the χ² per pixel of the
    whitened residuals on it (NaN where no pixel carries signal); `masked_share`, the
    share of its pixels that carry no weight (0 where none is)."""

    misfit: float
    masked_share: float


def streak(problem: FitProblem, result: FitResult) -> Streak:
    """The streak: the pixels where the fit's model image (`result` on `problem`'s crops,
    as in `shot_gain`) differs from its background by more than 2 % of the contrast, in
    each camera with weighted pixels.

    `misfit` takes the weighted ones and the 2 pixels around them (where a misplaced model
    leaves the data's own streak): ≈ 1 where the model explains the streak to the noise.
    The crop's residual RMS says the same diluted by the background pixels around the
    streak, and it is read against a σ that is itself estimated from the crop's border (a
    few % error): a fit in a wrong basin shows here first
    (`search.SearchSettings.loop_misfit`). `masked_share` counts the streak's pixels with
    no weight: clipped at the sensor's range, or outside the camera's valid rays.
    """
    chi2, n, masked, total = 0.0, 0, 0, 0
    for c, m, keep in model_images(problem, result):
        b, a = (float(x) for x in result.photometry[c, :2])
        dot = (np.abs(m - b) > 0.02 * abs(a)).astype(np.uint8)
        near = cv2.dilate(dot, np.ones((5, 5), np.uint8)).astype(bool) & keep
        w = np.asarray(problem.weight[c])[near]
        chi2 += float(np.sum(((np.asarray(problem.observed[c])[near] - m[near]) * w) ** 2))
        n += int(near.sum())
        masked += int(np.sum(dot.astype(bool) & ~keep))
        total += int(dot.sum())
    return Streak(chi2 / n if n else float("nan"), masked / total if total else 0.0)


def dot_radius_px(
    rig: StereoRig, radius_mm: float, D: Float[np.ndarray, "N 3"]
) -> tuple[float, float]:
    """The dot's radius (px) in each camera at the path's mean position
    (`Camera.dot_radius_px`)."""
    X = np.mean(np.asarray(D, dtype=float), axis=0)
    left, right = (float(cam.dot_radius_px(radius_mm, X)) for cam in rig.cameras)
    return left, right


class Peaks(NamedTuple):
    """The two strongest separate maxima of one camera's light (`light_peaks`): how far
    apart they are (px; 0 where there is one) and how deep the light dips between them
    (1 − the lowest light on the segment joining them / the lower maximum; 0 where there
    is one maximum)."""

    separation_px: float
    dip: float


def light_peaks(
    problem: FitProblem, result: FitResult, radius_px: tuple[float, float]
) -> list[Peaks]:
    """Each camera's two strongest separate maxima of its crop's light, smoothed at the
    dot's scale (`Peaks`; NaN for a camera without weighted pixels).

    The crop less the fit's background, times the dot's polarity, is smoothed by a Gaussian
    of σ = ρ/2 (`radius_px` ρ: the dot's radius in each camera); its maxima are the pixels
    that equal the largest value within ρ of them and exceed half the largest overall. Two
    dots whose streaks touch give two maxima about their spacing apart (≥ 2ρ: the markers do
    not overlap) with a dip between; one dot gives one, or two at the ends of a streak it
    dwelt at (a turning point of a vibration), which its fit then explains.
    """
    out = []
    for c in range(2):
        keep = np.asarray(problem.weight[c]) > 0
        if not np.any(keep):
            out.append(Peaks(float("nan"), float("nan")))
            continue
        b, a = (float(x) for x in result.photometry[c, :2])
        light = (1.0 if a >= 0 else -1.0) * (np.asarray(problem.observed[c], np.float64) - b)
        rho = max(float(radius_px[c]), 1.0)
        smooth = cv2.GaussianBlur(light, (0, 0), rho / 2.0)
        k = 2 * int(np.ceil(rho)) + 1
        disk = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
        top = (smooth >= cv2.dilate(smooth, disk)) & (smooth > 0.5 * smooth.max()) & keep
        v, u = np.nonzero(top)
        if len(u) < 2:
            out.append(Peaks(0.0, 0.0))
            continue
        order = np.argsort(-smooth[v, u])[:2]
        (u0, u1), (v0, v1) = u[order], v[order]
        s = np.linspace(0.0, 1.0, 4 * int(np.hypot(u1 - u0, v1 - v0)) + 2)
        path = smooth[
            np.rint(v0 + s * (v1 - v0)).astype(int), np.rint(u0 + s * (u1 - u0)).astype(int)
        ]
        lower = min(smooth[v0, u0], smooth[v1, u1])
        out.append(Peaks(float(np.hypot(u1 - u0, v1 - v0)), float(1.0 - path.min() / lower)))
    return out


def view_angles_deg(rig: StereoRig, result: FitResult) -> tuple[float, float]:
    """The angle (degrees) between the dot's normal and each camera's line of sight to it,
    at mid-exposure: 0 for a dot facing the camera, 90 for one seen edge-on."""
    r = np.asarray(result.r)
    D = np.asarray(result.D)
    k = len(r) // 2
    normal = np.asarray(euler_to_matrix(r[k]))[:, 2]
    out = []
    for cam in rig.cameras:
        sight = D[k] - np.asarray(cam.center, float)
        cos = abs(float(normal @ sight)) / float(np.linalg.norm(sight))
        out.append(float(np.degrees(np.arccos(min(cos, 1.0)))))
    return out[0], out[1]
