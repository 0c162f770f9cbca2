"""Fitting the SMP model to the observed blurred crops of both cameras.

The least-squares problem: for each camera c and pixel p of its crop,
    e_cp = w_cp · (I_cp − b_c − a_c · (K(v_c) ⊛ Cov)_cp(r, D)),
where Cov is the mean coverage of eq. 19 (rendered by `render.mean_coverage` over the
exposure's sub-samples, at which `path.PathModel.sub_poses` evaluates the path itself),
(r, D) the per-moment poses produced by a `path.PathModel` from its coefficients
(polynomial by default, or the elliptic arc), (b_c, a_c) per-camera background and contrast
and K(v_c) the optics' point spread function of variance v_c px² (`render.psf_kernel`;
nuisance parameters), and w_cp = 1/σ_c (0 for saturated or masked pixels), σ_c the read
noise estimated from the crop's border. The "free" path adds a smoothness prior on second
differences of the moments.

Parameters are scaled before LM (position in pixels at the dot's depth, angles in 0.1 rad,
gray levels in σ), so that one unit of each moves the image by a comparable amount.
`optimistix.LevenbergMarquardt` (or `jaxopt.LevenbergMarquardt`) minimises Σ e². Its
Jacobian comes from `jax.linearize` of the residuals: each camera's image has a
`custom_jvp` (`_camera_image`) whose primal part is the image's dense Jacobian with
respect to the parameters, assembled from the renderer's block-structured `custom_jvp`
(one closed-form pose Jacobian per sub-sample instead of one render per parameter).

Uncertainty: the Fisher information F = JᵀJ of the whitened residuals at the solution; its
inverse is the Cramér–Rao bound on the parameters, propagated (exactly for the linear path
models, to first order for the arc) to per-moment covariances of D_i. `FitResult.crlb_mm`
is the mean path error that bound predicts (E‖e_i‖ for e ~ N(0, Σ), averaged over moments,
by a fixed-seed Monte Carlo).
"""

from __future__ import annotations

import dataclasses
import functools
import warnings
from collections.abc import Sequence
from typing import Literal

import cv2
import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
from jaxtyping import Array, Bool, Float, Int

from .autodiff import all_zero, instantiate, is_zero
from .camera import StereoRig
from .path import ARC_ROWS, PathModel, make_path_model
from .render import (
    PSF_RADIUS,
    DotTarget,
    Photometry,
    RayGrid,
    make_ray_grid,
    mean_coverage,
    mean_coverage_jacobian,
    patch_for,
    psf_blur,
    ring_for,
    substeps_for,
)

__all__ = [
    "FitConfig",
    "FitProblem",
    "FitResult",
    "estimate_noise",
    "prepare_problem",
    "monocular",
    "moment_step_px",
    "residuals",
    "initial_params",
    "solve",
    "fit_target",
    "fit_batch",
    "streak_misfit",
    "stack_problems",
    "shot_gain",
]


class FitConfig(eqx.Module):
    """Static settings of a fit (all hashable: they select what is compiled).

    path: "poly" (default), "spline", "free" or "arc" (see `jaxblur.path`).
    degree: the position polynomial's degree, or "auto" (default): fit the degrees in
        `degrees` in turn, each warm-started from the last, until one does not lower the
        Akaike information criterion χ² + 2k (`FitResult.aic`), and keep the one with the
        smallest (see `_staged`). Low degrees first
        also steer LM around the local minima that a curved streak has for a straight
        start. Akaike, not Bayes (χ² + k·ln n): the aim is the path's accuracy, not the
        "true" degree, and ln n over thousands of background pixels that carry no
        information on the path over-penalises; on Table 1's 30 captures BIC kept degree 2
        too often (biased arcs): mean path error 0.063 mm against 0.051 mm with AIC.
    degrees: the candidate degrees for degree="auto".
    arc: with path="poly" and degree="auto", after the degrees also fit the elliptic arc
        (`jaxblur.path`, "arc"), started from the best polynomial's path, and keep it
        unless the polynomial's AIC is lower by more than `ARC_AIC_MARGIN` (10: clear
        evidence against the arc; needs a largest degree ≥ 4, room for the arc's layout).
        A helix or a rotation needs degree 5–6 as a polynomial and only 13 parameters as
        an arc, so the arc is both unbiased and more precise on such paths.
    tilt_degree / knots: the tilt polynomial's degree; the spline's interior knots.
    smoothness_mm: for path="free", the scale (mm) of the prior on the second
        difference of D between moments (residual Δ²D / smoothness_mm); 0.05 mm is
        loose for paths of a few mm over an exposure.
    substeps: sub-samples per moment for the exposure integration; None picks it from
        the initial path's blur (≤ 0.5 px between samples, see `render.substeps_for`).
    solver: "optimistix" (default) or "jaxopt".
    jacobian: "block" (default): the renderer's block-structured custom_jvp and windowed
        evaluation; "generic": plain AD of the whole image (for benchmarks).
    rtol, atol: LM's Cauchy termination on the scaled parameters and the whitened
        residuals; optimistix's LM also stops when an accepted step lowers χ² by less
        than 0.01 (`_StallingLM`).
    max_steps: LM's step limit; a fit that reaches it is reported as not converged.
    psf: each camera's point spread function, the variance (px²) of the optics' blur on
        top of the pixel's box (`render.psf_kernel`, `FitResult.photometry[:, 2]`). The
        search (starts, degrees, arc) holds it at 0; the kept fit is then fitted once
        more with both variances free, and that fit is kept if its AIC is lower ("auto",
        the default: only where its bound's Jacobian predicts a gain, `PSF_GAIN`),
        always ("fit"), or never: "none" (a lens known to be sharp). A
        Gaussian blur of σ = 0.7 px that the model lacked biased the paths by 0.1–1 mm
        (experiments/robustness.py, "psf0.7"); free during the search too, the variance
        opened valleys that LM followed from straight starts (a 30 px dot to 6.7 mm, its
        PSF at 2.3 px²).
    """

    path: str = eqx.field(static=True, default="poly")
    degree: int | str = eqx.field(static=True, default="auto")
    degrees: tuple[int, ...] = eqx.field(static=True, default=(2, 4, 6))
    arc: bool = eqx.field(static=True, default=True)
    tilt_degree: int = eqx.field(static=True, default=1)
    knots: int = eqx.field(static=True, default=2)
    smoothness_mm: float = eqx.field(static=True, default=0.05)
    substeps: int | None = eqx.field(static=True, default=None)
    solver: Literal["optimistix", "jaxopt"] = eqx.field(static=True, default="optimistix")
    jacobian: Literal["block", "generic"] = eqx.field(static=True, default="block")
    rtol: float = eqx.field(static=True, default=1e-5)
    atol: float = eqx.field(static=True, default=1e-5)
    max_steps: int = eqx.field(static=True, default=100)
    psf: Literal["auto", "fit", "none"] = eqx.field(static=True, default="auto")

    @property
    def max_degree(self) -> int:
        return max(self.degrees) if self.degree == "auto" else int(self.degree)

    def __check_init__(self):
        if self.solver not in ("optimistix", "jaxopt"):
            raise ValueError(
                f"`FitConfig(solver={self.solver!r})` must be 'optimistix' or 'jaxopt'"
            )
        if self.path not in ("poly", "spline", "free", "arc"):
            raise ValueError(
                f"`FitConfig(path={self.path!r})` must be 'poly', 'spline', 'free' or 'arc'"
            )
        if self.degree != "auto" and not (isinstance(self.degree, int) and self.degree >= 0):
            raise ValueError(f"`FitConfig(degree={self.degree!r})` must be 'auto' or an int ≥ 0")
        if self.degree == "auto" and (not self.degrees or min(self.degrees) < 0):
            raise ValueError(f"`FitConfig(degrees={self.degrees!r})` must be non-empty, ≥ 0")
        if self.jacobian not in ("block", "generic"):
            raise ValueError(
                f"`FitConfig(jacobian={self.jacobian!r})` must be 'block' or 'generic'"
            )
        if self.max_steps < 1:
            raise ValueError(f"`FitConfig(max_steps={self.max_steps})` must be ≥ 1")
        if self.psf not in ("auto", "fit", "none"):
            raise ValueError(f"`FitConfig(psf={self.psf!r})` must be 'auto', 'fit' or 'none'")


# LM also stops when an accepted step lowers χ² by less than this (see `_StallingLM`).
_CHI2_STALL = 0.01


class FitProblem(eqx.Module):
    """Everything one target's fit needs, as arrays (vmappable across targets)."""

    crops: tuple[RayGrid, RayGrid]
    observed: tuple[Float[Array, "H W"], Float[Array, "H W"]]
    weight: tuple[Float[Array, "H W"], Float[Array, "H W"]]
    sigma: Float[Array, "2"]
    target: DotTarget
    path: PathModel
    cD0: Float[Array, "K 3"]
    cr0: Float[Array, "Kr 2"]
    phot0: Float[Array, "2 3"]  # per camera: background, contrast, PSF variance (px²)
    scale_D: Float[Array, ""]
    r0: Float[Array, "N 3"]
    D0: Float[Array, "N 3"]
    smooth_weight: Float[Array, ""]
    pin: Float[Array, "P"]
    # A soft prior on each moment's depth along one camera's axis (`monocular`; weight 0
    # in the stereo fit): (D_i − origin)·axis − ref, in mm, times weight.
    depth_axis: Float[Array, "3"]
    depth_origin: Float[Array, "3"]
    depth_ref: Float[Array, ""]
    depth_weight: Float[Array, ""]
    # LM's step limit for this problem, at most `FitConfig.max_steps` (data, not static:
    # `solve(max_steps=)` lowers it without recompiling); a fit stopped by it is not
    # converged. The optimistix solver only; jaxopt runs to `FitConfig.max_steps`.
    step_limit: Int[Array, ""]
    # LM stops once a step lowers χ² (or is predicted to) by less than this
    # (`_StallingLM`; `_CHI2_STALL` by default): looser for fits that only bring a start
    # near (`pipeline.MONO_STALL`). Data, like `step_limit`.
    stall_chi2: Float[Array, ""]


class FitResult(eqx.Module):
    """The fitted path and its uncertainty (coordinates in the world frame, mm, rad)."""

    r: Float[Array, "N 3"]
    D: Float[Array, "N 3"]
    r_sub: Float[Array, "M 3"]  # the fitted path at the exposure's sub-sample times
    D_sub: Float[Array, "M 3"]
    D_cov: Float[Array, "N 3 3"]
    D_sd: Float[Array, "N 3"]
    crlb_mm: Float[Array, ""]
    photometry: Float[Array, "2 3"]  # per camera: background, contrast, PSF variance (px²)
    # The whitened residuals' RMS × the background σ: the gray-level RMS where every pixel
    # has the background's noise (≈ noise_sigma when the noise model holds).
    residual_rms: Float[Array, ""]
    noise_sigma: Float[Array, ""]  # the background's σ, mean of the two crops
    steps: Int[Array, ""]
    converged: Bool[Array, ""]
    r0: Float[Array, "N 3"]
    D0: Float[Array, "N 3"]
    params: Float[Array, "P"]
    chi2: Float[Array, ""]
    degree: Int[Array, ""]  # the polynomial's degree; −1 for the arc
    aic: Float[Array, ""]


# ----------------------------------------------------------------------------- preparation
def estimate_noise(crop: np.ndarray, border: int = 3) -> tuple[float, float]:
    """(background level, read-noise σ) from the crop's outer ring of `border` pixels.

    A clipped standard deviation rather than the MAD: on 8-bit data with σ ≈ 2 the MAD of
    integer gray levels is itself quantised (1.48 or 2.97), the clipped SD is not.
    """
    a = np.asarray(crop, dtype=float)
    ring = np.concatenate(
        [
            a[:border].ravel(),
            a[-border:].ravel(),
            a[border:-border, :border].ravel(),
            a[border:-border, -border:].ravel(),
        ]
    )
    mu, sd = float(np.median(ring)), float(np.std(ring))
    for _ in range(5):
        keep = np.abs(ring - mu) <= 3.5 * max(sd, 1e-3)
        mu, sd = float(np.mean(ring[keep])), float(np.std(ring[keep]))
    return mu, max(sd, 0.5)


def _box3(a: np.ndarray) -> np.ndarray:
    """The 3 × 3 mean of each pixel (edges repeated)."""
    p = np.pad(a, 1, mode="edge")
    h, w = a.shape
    return sum(p[i : i + h, j : j + w] for i in range(3) for j in range(3)) / 9.0


def moment_step_px(rig: StereoRig, D: np.ndarray) -> float:
    """The largest image motion (px) between consecutive moments of a path, in either camera
    (what `render.substeps_for` needs to choose the exposure sub-samples)."""
    step = 0.0
    for cam in rig.cameras:
        uv = np.asarray(cam.project(jnp.asarray(D)))
        step = max(step, float(np.max(np.linalg.norm(np.diff(uv, axis=0), axis=-1), initial=0.0)))
    return step


_coverage_jit = eqx.filter_jit(mean_coverage)


def prepare_problem(
    rig: StereoRig,
    images: tuple[np.ndarray, np.ndarray],
    windows: tuple[tuple[int, int, int, int], tuple[int, int, int, int]],
    target: DotTarget,
    r0: np.ndarray,
    D0: np.ndarray,
    config: FitConfig = FitConfig(),
    *,
    levels: tuple[float, float] | None = (0.0, 255.0),
    substeps: int | None = None,
    window: int | None = None,
    ring: int | None = None,
    gain: float | None = None,
    psf_search: bool = False,
) -> tuple[FitProblem, int]:
    """Build a `FitProblem` from full images, crop windows (u0, v0, w, h) and an initial path.

    `window` (px) is the evaluation window of each sub-sample (`render.RayGrid.patch`);
    None sizes it from the initial path with `render.patch_for`; `ring` likewise the
    pixels per sub-sample its pose Jacobian is evaluated at (`render.RayGrid.ring`,
    `render.ring_for`). Problems that are to be batched, or to share one compilation,
    need the same window and ring: pass common ones. `psf_search` frees each camera's
    PSF variance for the whole fit (except its `monocular` starts) instead of for the
    kept fit alone (`FitConfig.psf`; the pins are data: no new compilation).

    Each pixel is weighted by 1/σ, σ the noise of the crop's background
    (`estimate_noise`). With the camera's `gain` (gray levels of the file per electron,
    > 0), by the shot noise as well: σ² = σ_bg² + gain · (I − b), I the observed level
    smoothed 3 × 3 (a weight that followed the pixel's own noise would bias the fit), b
    the background, σ² at least σ_bg²/4 (a dark dot). Returns (problem, substeps). Pixels
    clipped at either end of the sensor's range (≤ levels[0] or ≥ levels[1]) get zero
    weight: a clipped value is not Gaussian about the model, and keeping it would bias
    the fit.
    """
    if gain is not None and not gain >= 0.0:
        raise ValueError(f"`gain={gain!r}` must be ≥ 0 (gray levels per electron)")
    r0 = np.asarray(r0, dtype=float)
    D0 = np.asarray(D0, dtype=float)
    n = r0.shape[0]
    if r0.shape != (n, 3) or D0.shape != (n, 3):
        raise ValueError(f"initial path `r0` {r0.shape} and `D0` {D0.shape} must both be (N, 3)")
    crops, obs, wts, sig, phot = [], [], [], [], []
    for cam, img, (u0, v0, w, h) in zip(rig.cameras, images, windows, strict=True):
        img = np.asarray(img, dtype=float)
        sub = img[v0 : v0 + h, u0 : u0 + w]
        if sub.shape != (h, w):
            raise ValueError(
                f"crop window {(u0, v0, w, h)} does not lie inside the image {img.shape}"
            )
        # Evaluate each sub-sample only in a window around the dot's projected centre
        # (exact while the window holds the dot; sized from the initial path with a margin
        # for the fit's moves): a 64×64 crop holds a ~25 px dot, so this is ~3× less work.
        win = window if window is not None else patch_for(cam, target, D0, margin_px=6.0)
        ring_px = ring if ring is not None else ring_for(cam, target, D0)
        crop = make_ray_grid(
            cam, u0, v0, w, h, patch=win if win < min(w, h) else None, ring=ring_px
        )
        b0, s0 = estimate_noise(sub)
        if gain:
            var = s0**2 + gain * (_box3(sub) - b0)
            wt = 1.0 / np.sqrt(np.maximum(var, 0.25 * s0**2))
        else:
            wt = np.full(sub.shape, 1.0 / s0)
        if levels is not None:
            wt[(sub <= levels[0]) | (sub >= levels[1])] = 0.0
        wt[~np.asarray(jnp.all(crop.ok, axis=-1))] = 0.0
        crops.append(crop)
        obs.append(jnp.asarray(sub))
        wts.append(jnp.asarray(wt))
        sig.append(s0)
        phot.append(b0)
    # Sub-samples: enough that the dot moves ≤ 0.5 px between them on the initial path.
    S = substeps or config.substeps or substeps_for(moment_step_px(rig, D0))
    path = make_path_model(
        config.path,
        n,
        degree=config.max_degree,
        tilt_degree=config.tilt_degree,
        knots=config.knots,
        rz=r0[:, 2],
        substeps=S,
    )
    cD0, cr0 = path.fit_coefficients(jnp.asarray(r0), jnp.asarray(D0))
    r_init, D_init = path.poses(cD0, cr0)
    r_sub, D_sub = path.sub_poses(cD0, cr0)
    # Contrast from the flux: Σ(I − b) = a · Σ coverage at the initial path.
    phot0 = []
    for crop, o, b0 in zip(crops, obs, phot, strict=True):
        # Jitted, with the crop's static offsets zeroed so that one compilation serves
        # every dot of a capture (unused here: the rays are computed): run eagerly this
        # took ~0.4 s a crop, most of the cost of building a problem.
        cov = _coverage_jit(dataclasses.replace(crop, u0=0, v0=0), target, r_sub, D_sub)
        flux = float(jnp.sum(o - b0))
        area = float(jnp.sum(cov))
        sign = 1.0 if target.polarity == "bright" else -1.0
        a0 = flux / area if area > 1.0 else sign * 100.0
        if np.sign(a0) != sign:
            a0 = sign * abs(a0)
        phot0.append([b0, a0, 0.0])  # the PSF from a sharp lens
    # Position scale: one pixel at the dot's depth in the left camera.
    z = float(np.mean(np.asarray(rig.left.depth(jnp.asarray(D0)))))
    scale_D = z / float(rig.left.fx)
    problem = FitProblem(
        crops=tuple(crops),
        observed=tuple(obs),
        weight=tuple(wts),
        sigma=jnp.asarray(sig),
        target=target,
        path=path,
        cD0=cD0,
        cr0=cr0,
        phot0=jnp.asarray(phot0),
        # The scalars get an explicit dtype: `jnp.asarray` of a Python float is weakly
        # typed, and a weak leaf where another problem of the same shapes has a strong one
        # (`monocular`'s depth_ref) keys a second compilation of the whole fit (~6 s).
        scale_D=jnp.asarray(scale_D, float),
        r0=jnp.asarray(r_init),
        D0=jnp.asarray(D_init),
        smooth_weight=jnp.asarray(
            1.0 / config.smoothness_mm if config.path == "free" else 0.0, float
        ),
        pin=_psf_pins(
            _layout_pins(path, cD0.shape[0], cr0.shape[0]),
            free=psf_search and config.psf != "none",
        ),
        depth_axis=jnp.asarray(rig.left.R)[2],
        depth_origin=jnp.asarray(rig.left.center),
        depth_ref=jnp.asarray(z, float),
        depth_weight=jnp.asarray(0.0, float),
        step_limit=jnp.asarray(NO_STEP_LIMIT, jnp.int32),
        stall_chi2=jnp.asarray(_CHI2_STALL, float),
    )
    return problem, S


def monocular(
    problem: FitProblem, camera: int, rig: StereoRig, depth_sd_mm: float = 1.0
) -> FitProblem:
    """The problem restricted to one camera's crop (the other's pixels weighted 0).

    One view fixes the dot's image path but hardly its depth (only through the dot's
    size, ~0.01 px per mm at 1 m), so a soft prior holds every moment's depth along that
    camera's axis near the start's mean depth (sd `depth_sd_mm`); without it LM wanders
    along the null direction for hundreds of steps. Same shapes as the stereo problem: the
    same compiled fit serves both. Used by `jaxblur.pipeline` to start the stereo fit from
    each view's own path (robust against the wrong left ↔ right pairing of moments that a
    straight start falls into on folded or short streaks).
    """
    if camera not in (0, 1):
        raise ValueError(f"`camera={camera!r}` must be 0 (left) or 1 (right)")
    cam = rig.cameras[camera]
    axis = jnp.asarray(cam.R)[2]  # the optical axis in the world frame
    origin = jnp.asarray(cam.center)
    weight = tuple(w if c == camera else jnp.zeros_like(w) for c, w in enumerate(problem.weight))
    return dataclasses.replace(
        problem,
        weight=weight,
        depth_axis=axis,
        depth_origin=origin,
        depth_ref=jnp.mean((problem.D0 - origin) @ axis),
        depth_weight=jnp.asarray(1.0 / depth_sd_mm, float),
        # One view's PSF trades off against its path's length (a short streak or a
        # blurred blob): held sharp, the start is the path's shape alone.
        pin=_psf_pins(problem.pin, free=False),
    )


# ----------------------------------------------------------------------------- residuals
_SCALE_R = 0.1  # rad per scaled unit
# The arc is kept unless a polynomial's AIC is lower by more than this: Burnham & Anderson
# (Model Selection and Multimodel Inference, 2002, §2.6) read an AIC difference > 10 as
# "essentially no support" for the worse model, 4–7 as "considerably less". The arc is the
# physical model of the rotating and vibrating parts this tool is for (the canonical
# scenario's helices exactly), so it yields only to clear evidence. Measured on Table 1's
# captures: with a margin of 2, AIC kept a polynomial on 3 of 10 dots at 3 and 10 px, with
# errors 1.0–3× the arc's (10 px seed 3: degree 2, 0.065 mm, arc 0.022 mm, AIC 3.9
# apart), because the image hardly tells those paths apart; on a path that is not an arc,
# a 10 px streak gives AIC differences in the hundreds.
ARC_AIC_MARGIN = 10.0
_PIN = 1e4  # whitened residual per scaled unit: holds a pinned coefficient to ~1e-4 px


# Photometry per camera: background and contrast (scaled by the crop's σ and 10 σ), and
# the PSF's variance in px² (scaled by 0.1 px²: 0.01 px² moves a 12 px dot's edge pixels
# by about σ/10, like the other parameters' units).
_N_PHOT = 3
_SCALE_PSF = 0.1


def _phot_scale(problem: FitProblem):
    s = problem.sigma[:, None]
    return jnp.concatenate([s, 10.0 * s, jnp.full_like(s, _SCALE_PSF)], axis=1)


def _unpack(z, problem: FitProblem):
    K = problem.cD0.shape[0]
    Kr = problem.cr0.shape[0]
    cD = z[: 3 * K].reshape(K, 3) * problem.scale_D
    cr = z[3 * K : 3 * K + 2 * Kr].reshape(Kr, 2) * _SCALE_R
    ph = z[3 * K + 2 * Kr :].reshape(2, _N_PHOT) * _phot_scale(problem)
    return cD, cr, ph


def _pack(cD, cr, ph, problem: FitProblem):
    return jnp.concatenate(
        [
            (cD / problem.scale_D).ravel(),
            (cr / _SCALE_R).ravel(),
            (ph / _phot_scale(problem)).ravel(),
        ]
    )


def _camera_model(z, problem: FitProblem, c: int, jacobian: str):
    """Camera c's model image (gray levels) at scaled parameters z."""
    cD, cr, ph = _unpack(z, problem)
    r_sub, D_sub = problem.path.sub_poses(cD, cr)
    cov = mean_coverage(problem.crops[c], problem.target, r_sub, D_sub, jacobian=jacobian)
    return Photometry(*ph[c]).apply(cov, PSF_RADIUS)  # background, contrast, PSF


@functools.partial(jax.custom_jvp, nondiff_argnums=(2,))
def _camera_image(z, problem: FitProblem, c: int):
    """`_camera_model` with the dense Jacobian rule below (jacobian="block")."""
    return _camera_model(z, problem, c, "block")


def _camera_image_jvp(c, primals, tangents):
    # The image's Jacobian with respect to z, dense (H, W, P), as the primal part of the
    # rule: `jax.linearize` (at every LM step) then keeps this small matrix instead of the
    # renderer's per-sample Jacobians, and the damped solves and the trust region's
    # predictions are plain products with it (24 → 16 ms an LM step at 15 px of blur when
    # it replaced the renderer's dense planes in the loop state). The coverage's columns
    # come from `render.mean_coverage_jacobian` along the sub-poses' derivatives (the
    # path model's Jacobian, M × 6 × P); the photometry is chained here as
    # `_camera_model` applies it.
    z, problem = primals
    dz, dproblem = tangents
    if is_zero(dz):
        out = _camera_model(z, problem, c, "block")
        tangent = jnp.zeros_like(out)
    else:

        def poses(zz):
            cD, cr, ph = _unpack(zz, problem)
            r_sub, D_sub = problem.path.sub_poses(cD, cr)
            return jnp.concatenate([r_sub, D_sub], axis=-1), ph[c]

        (pose, ph), (dpose, dph) = poses(z), jax.jacfwd(poses)(z)
        cov, Jcov = mean_coverage_jacobian(
            problem.crops[c], problem.target, pose[:, :3], pose[:, 3:], dpose
        )
        # The PSF is linear: it blurs the coverage's Jacobian column by column; its own
        # column is the blur's derivative in the variance (a polynomial, `psf_kernel`).
        blurred, dblurred = jax.jvp(
            lambda v: psf_blur(cov, v, PSF_RADIUS), (ph[2],), (jnp.ones_like(ph[2]),)
        )
        Jblur = jax.vmap(lambda a: psf_blur(a, ph[2], PSF_RADIUS), in_axes=-1, out_axes=-1)(Jcov)
        out = ph[0] + ph[1] * blurred
        J = (
            dph[0]
            + dph[1] * blurred[..., None]
            + ph[1] * Jblur
            + ph[1] * dblurred[..., None] * dph[2]
        )
        tangent = J @ dz
    if not all_zero(dproblem):
        # Derivatives with respect to the problem's data (the crops' rays in the
        # calibration sensitivities of experiments/gradcheck.py): plain forward mode.
        _, t2 = jax.jvp(
            lambda q: _camera_model(z, q, c, "block"),
            (problem,),
            (instantiate(dproblem, problem),),
        )
        tangent = tangent + t2
    return out, tangent


_camera_image.defjvp(_camera_image_jvp, symbolic_zeros=True)


def residuals(
    z: Float[Array, "P"], problem: FitProblem, jacobian: str = "block"
) -> Float[Array, "R"]:
    """The whitened residual vector at scaled parameters z (`initial_params` gives z0):
    both crops' pixels, then the smoothness prior, then the pins of inactive coefficients."""
    cD, cr, _ = _unpack(z, problem)  # the images unpack z themselves (`_camera_model`)
    _, D = problem.path.poses(cD, cr)
    out = []
    for c in range(2):

        def model(c=c):
            if jacobian == "block":
                return _camera_image(z, problem, c)
            return _camera_model(z, problem, c, jacobian)

        # A camera with no weight (the other view of a `monocular` fit) is not rendered:
        # half of each step of those fits. Under vmap (batches) `cond` evaluates both.
        seen = jnp.any(problem.weight[c] > 0)
        image = jax.lax.cond(seen, model, lambda c=c: jnp.zeros_like(problem.observed[c]))
        out.append(((problem.observed[c] - image) * problem.weight[c]).ravel())
    # Smoothness prior (path="free"; weight 0 otherwise): second differences of D.
    d2 = D[2:] - 2.0 * D[1:-1] + D[:-2]
    out.append((problem.smooth_weight * d2).ravel())
    # Depth prior (`monocular` fits only; weight 0 otherwise).
    depth = (D - problem.depth_origin) @ problem.depth_axis
    out.append(problem.depth_weight * (depth - problem.depth_ref))
    # Pinned parameters (degree selection): a stiff residual holds them at their start.
    out.append(problem.pin * (z - _pack(problem.cD0, problem.cr0, problem.phot0, problem)))
    return jnp.concatenate(out)


# ----------------------------------------------------------------------------- solve
def initial_params(problem: FitProblem) -> Float[Array, "P"]:
    """The scaled parameter vector at the problem's starting path and photometry."""
    return _pack(problem.cD0, problem.cr0, problem.phot0, problem)


# A stage of the staged fit that a later stage continues stops once an LM step gains less
# than this in χ² (the kept stage is then finished at `FitProblem.stall_chi2`): the last
# steps of a stage from a straight start shrink slowly (the 15 px bench dot, degree 2:
# Δχ² 45, 14, 3.4, 0.8, 0.2, 0.03 in its last six of 16 steps), and the next stage moves
# every coefficient again.
_STAGE_STALL = 2.0
# `FitProblem.step_limit` of a new problem: none beyond `FitConfig.max_steps`.
NO_STEP_LIMIT = 2**30


class _StallingLM(optx.LevenbergMarquardt):
    """optimistix's Levenberg–Marquardt that also stops once an accepted step lowers χ² by
    less than `_CHI2_STALL`.

    Its Cauchy test asks every one of thousands of whitened pixel residuals to settle to
    `atol`. On a flat valley (degree 6 on a 3 px streak) LM instead alternates between two
    points across the valley floor: each step accepted, residuals moving by ~0.1 in L2,
    χ² lower by ~1e-4, for all 100 steps (measured). With this test the same stage stops
    after 11 steps, its χ² 0.11 above where the 100 steps end: since Δχ² = δᵀFδ bounds
    each |δ_i| by √(Δχ² (F⁻¹)_ii), no parameter is more than 0.33 of its standard error
    from that end point. A fit still descending (χ² lower by ~1 a step, as out of a poor
    basin) goes on.

    It stops one step sooner when the Gauss–Newton model at an accepted point predicts
    less than `_CHI2_STALL` for the next step: the same bound without evaluating the step
    (an image and a Jacobian) to confirm it. On Table 1's 30 captures: the kept fits'
    steps 697 → 588 in all (median 20 → 16.5), every dot's error within 0.003 mm of before.
    """

    def step(self, fn, y, args, options, state, tags):
        y, new, aux = super().step(fn, y, args, options, state, tags)
        # A rejected step keeps f_info (no change); the first compares against zeros
        # (a rise): neither counts as a stall.
        before = jnp.sum(state.f_info.residual**2)
        after = jnp.sum(new.f_info.residual**2)
        stalled = (after < before) & (before - after < args.stall_chi2)
        # Or the next step's predicted reduction (the Gauss–Newton model at the new point)
        # is below the same threshold: no need to evaluate it to know.
        accepted = new.num_accepted_steps > state.num_accepted_steps
        pred = -2.0 * self.search.predict_reduction(new.y_eval - y, new.f_info)
        stalled = stalled | (accepted & (pred < args.stall_chi2))
        # The problem's own step limit (`FitProblem.step_limit`; `_solve_z` reports a fit
        # stopped by it as not converged).
        stop = new.terminate | stalled | (new.num_steps >= args.step_limit)
        return y, eqx.tree_at(lambda s: s.terminate, new, stop), aux


def _solve_z(problem: FitProblem, config: FitConfig):
    z0 = initial_params(problem)
    if config.solver == "optimistix":
        # Normal equations with Cholesky: the damped JᵀJ + λI is well conditioned after
        # the parameter scaling, and is ~2× faster per step here than QR of the stacked
        # (J; √λ I) that optimistix uses by default.
        solver = _StallingLM(
            rtol=config.rtol, atol=config.atol, linear_solver=lx.Normal(lx.Cholesky())
        )
        sol = optx.least_squares(
            lambda z, p: residuals(z, p, config.jacobian),
            solver,
            z0,
            args=problem,
            max_steps=config.max_steps,
            throw=False,
        )
        steps = sol.stats["num_steps"]
        ok = (sol.result == optx.RESULTS.successful) & (steps < problem.step_limit)
        # The residuals at the solution are the solver's own at its last accepted point
        # (LM accepts its first step, and `max_steps` ≥ 1): `_fit_one` need not render
        # them again (one render of both crops a stage).
        return sol.value, steps, ok, sol.state.f_info.residual
    with warnings.catch_warnings():
        # jaxopt ≥ 0.8.5 warns on import that it is unmaintained; it is a deliberate,
        # optional comparison solver here, and the warning would fail every run under
        # `-W error` (the test suite's setting).
        warnings.filterwarnings("ignore", "JAXopt is no longer maintained", DeprecationWarning)
        import jaxopt

    # Materialised Jacobian (jacfwd through the renderer's block custom_jvp) and QR, as
    # optimistix does; jaxopt's default (matrix-free CG) is ~30× slower here.
    lm = jaxopt.LevenbergMarquardt(
        residual_fun=lambda z, p: residuals(z, p, config.jacobian),
        maxiter=config.max_steps,
        stop_criterion="madsen-nielsen",
        xtol=config.rtol,
        gtol=1e-6,
        solver="qr",
        materialize_jac=True,
        jit=True,
    )
    z, state = lm.run(z0, problem)
    return z, state.iter_num, state.iter_num < config.max_steps, residuals(z, problem)


def _pinv_psd(F):
    """Pseudo-inverse of a symmetric positive semi-definite matrix through eigh: a
    parameter the data do not constrain (e.g. a tilt of a dot seen face-on) shows as a
    huge variance instead of a NaN."""
    evals, evecs = jnp.linalg.eigh(F)
    tiny = evals.max() * 1e-14
    inv = jnp.where(evals > tiny, 1.0 / jnp.where(evals > tiny, evals, 1.0), 0.0)
    return (evecs * inv) @ evecs.T


def _psf_gain(J, res, z):
    """The χ² that freeing both cameras' PSF variances would gain from z, to second
    order: the Gauss–Newton step's predicted decrease gᵀF⁺g from the residuals `res` at
    z and their Jacobian J, with the variances' pins (their rows of J and res) taken out.
    At a fit held sharp and converged, this is the score test of the PSF; ≈ 0 where the
    PSF is free already."""
    P = z.shape[0]
    rows = res.shape[0] - P + _psf_index(P)  # the PSF's pin rows (`residuals`: pins last)
    J = J.at[rows].set(0.0)
    g = J.T @ res.at[rows].set(0.0)
    return g @ (_pinv_psd(J.T @ J) @ g)


def _uncertainty(z, problem: FitProblem, key):
    def with_value(zz):
        res = residuals(zz, problem)
        return res, res

    # The residuals come along as the aux output: the primal pass of the Jacobian's.
    J, res = jax.jacfwd(with_value, has_aux=True)(z)
    cov_z = _pinv_psd(J.T @ J)  # the inverse Fisher information of the whitened residuals

    def positions(zz):
        cD, cr, _ = _unpack(zz, problem)
        return problem.path.poses(cD, cr)[1].ravel()

    G = jax.jacfwd(positions)(z)  # exact for the linear models; the arc's linearisation
    cov_D = G @ cov_z @ G.T
    n = problem.path.moments
    blocks = cov_D.reshape(n, 3, n, 3)
    D_cov = jnp.stack([blocks[i, :, i, :] for i in range(n)])
    D_sd = jnp.sqrt(jnp.clip(jnp.diagonal(D_cov, axis1=-2, axis2=-1), 0.0))
    # The mean path error the bound predicts, E‖e_i‖ averaged over moments.
    ev, V = jnp.linalg.eigh(cov_D)
    L = V * jnp.sqrt(jnp.clip(ev, 0.0))
    e = jax.random.normal(key, (512, 3 * n), dtype=z.dtype) @ L.T
    crlb = jnp.mean(jnp.linalg.norm(e.reshape(512, n, 3), axis=-1))
    return D_cov, D_sd, crlb, _psf_gain(J, res, z)


def _image_fit(res, problem: FitProblem):
    """χ² of the image residuals and their RMS in gray levels (the whitening undone), from
    the whole residual vector `res` (`residuals`)."""
    n0 = problem.observed[0].size
    npx = n0 + problem.observed[1].size
    rms = jnp.sqrt(
        jnp.mean(
            jnp.concatenate([res[:n0] * problem.sigma[0], res[n0:npx] * problem.sigma[1]]) ** 2
        )
    )
    return jnp.sum(res[:npx] ** 2), rms


def _fit_one(problem: FitProblem, config: FitConfig) -> FitResult:
    """LM on one problem; the uncertainty fields are NaN until `_bound` fills them."""
    z, steps, ok, res = _solve_z(problem, config)
    cD, cr, ph = _unpack(z, problem)
    r, D = problem.path.poses(cD, cr)
    r_sub, D_sub = problem.path.sub_poses(cD, cr)
    K = problem.cD0.shape[0]
    free_orders = jnp.sum(problem.pin[: 3 * K : 3] == 0)
    degree = -1 if problem.path.kind == "arc" else free_orders - 1
    chi2, rms = _image_fit(res, problem)
    n = problem.path.moments
    nan = jnp.full((), jnp.nan, z.dtype)
    return FitResult(
        r=r,
        D=D,
        r_sub=r_sub,
        D_sub=D_sub,
        D_cov=jnp.full((n, 3, 3), nan),
        D_sd=jnp.full((n, 3), nan),
        crlb_mm=nan,
        photometry=ph,
        residual_rms=rms,
        noise_sigma=jnp.mean(problem.sigma),
        steps=jnp.asarray(steps),
        converged=ok & jnp.all(jnp.isfinite(z)),
        r0=problem.r0,
        D0=problem.D0,
        params=z,
        chi2=chi2,
        degree=jnp.asarray(degree),
        # Akaike's criterion over the free parameters (pinned ones are not free).
        aic=chi2 + 2.0 * jnp.sum(problem.pin == 0),
    )


def _without_offsets(problem: FitProblem) -> FitProblem:
    """The problem with its crops' offsets zeroed.

    Crop offsets are static metadata that the fit never reads (the rays are already
    computed), but as static fields they key the jit cache: left in, every dot at a new
    place in the image would recompile the whole fit (~15 s on 2 CPU cores).
    """
    return dataclasses.replace(
        problem, crops=tuple(dataclasses.replace(c, u0=0, v0=0) for c in problem.crops)
    )


def _bound(problem: FitProblem, result: FitResult) -> tuple[FitResult, Array]:
    """`result` with its Fisher covariance and Cramér–Rao prediction (`_uncertainty`), for
    the problem (path model and pins) it was fitted on; and, from the same Jacobian, the
    χ² that freeing the PSF would gain (`_psf_gain`)."""
    D_cov, D_sd, crlb, gain = _uncertainty(result.params, problem, jax.random.PRNGKey(0))
    return dataclasses.replace(result, D_cov=D_cov, D_sd=D_sd, crlb_mm=crlb), gain


_solve_jit = eqx.filter_jit(_fit_one)
_batch_jit = eqx.filter_jit(jax.vmap(_fit_one, in_axes=(0, None)))
# The uncertainty is a separate compilation, run once on the fit that is kept: a
# Jacobian, two eigendecompositions and a Monte Carlo, ~15 ms on a 10 px dot, which the
# staged fits (up to four stages, and the pipeline's monocular and race fits) would
# otherwise pay at every stage.
_bound_jit = eqx.filter_jit(_bound)
_bound_batch = eqx.filter_jit(jax.vmap(_bound))


def _layout_pins(path: PathModel, K: int, Kr: int) -> Array:
    """The pins a path model's parameter layout needs: for the arc, the coefficient
    entries it does not use (`path.PathModel`); none for the other models; and the PSF
    variances, held at 0 until `_psf_stage` frees them (or `prepare_problem(psf_search=)`)."""
    pin = np.zeros((K, 3))
    if path.kind == "arc":
        pin[ARC_ROWS - 1, 1:] = _PIN
        pin[ARC_ROWS:] = _PIN
    phot = np.zeros((2, _N_PHOT))
    phot[:, 2] = _PIN
    return jnp.asarray(np.concatenate([pin.ravel(), np.zeros(2 * Kr), phot.ravel()]))


def _psf_index(P: int) -> np.ndarray:
    """The PSF variances' places in a parameter vector of length P: entry 2 of each
    camera's photometry, the last 2 × 3 parameters."""
    return P - 2 * _N_PHOT + 2 + _N_PHOT * np.arange(2)


def _psf_pins(pin: Array, free: bool) -> Array:
    """`pin` with both cameras' PSF variances free or held (batched or not)."""
    return pin.at[..., _psf_index(pin.shape[-1])].set(0.0 if free else _PIN)


def _psf_stage(run, problem: FitProblem, result: FitResult, config: FitConfig, always: bool):
    """`result` (a fit of `problem`) once more with both cameras' PSF variances free,
    warm-started: kept `always` (`FitConfig.psf` "fit") or where its AIC is lower (batched
    or not).
    Returns (the problem with the kept fit's pins, for its bound; the kept fit; the PSF
    fit's steps)."""
    free = dataclasses.replace(_warm(problem, result), pin=_psf_pins(problem.pin, free=True))
    res = run(free, config)
    better = jnp.ones(res.aic.shape, bool) if always else res.aic < result.aic
    keep = jnp.isfinite(res.aic) & better
    pin = jnp.where(keep[..., None], free.pin, problem.pin)
    return dataclasses.replace(problem, pin=pin), _where(keep, res, result), res.steps


# The kept fit's PSF stage (`FitConfig.psf` "auto") runs only where the bound's Jacobian
# predicts that freeing the two variances lowers χ² by more than this (`_psf_gain`); the
# AIC keeps them where χ² falls by more than 4 (their 2 × 2). Measured, predicted against
# the stage's gain: 0.98–5.49 against 1.04–5.47 on five sharp dots of Table 1; 120.9
# against 120.8 through a 0.08 px² blur; 4514 and 2015 against 4834 and 2503 through
# σ = 0.7 px optics (second order: low where the blur is large, but far above this).
PSF_GAIN = 2.0


def _finish(run, bound, problem: FitProblem, result: FitResult, config: FitConfig, psf, always):
    """The kept fit's bound and, with `psf`, its PSF stage (`_psf_stage`), `always` or
    where the bound predicts a gain (`PSF_GAIN`), then that fit's own bound (batched or
    not). Returns (the kept fit, the PSF stage's steps)."""
    held, gain = bound(problem, result)
    tried = jnp.full(gain.shape, always) | (gain > PSF_GAIN)
    if not (psf and bool(jnp.any(tried))):
        return held, 0
    freed_problem, freed, steps = _psf_stage(run, problem, result, config, always)
    freed, _ = bound(freed_problem, freed)
    return _where(tried, freed, held), jnp.where(tried, steps, 0)


def _with_phot_pins(pin: Array, problem: FitProblem) -> Array:
    """`pin` with the photometry's pins (the PSF held or not) kept from `problem`'s."""
    n = 2 * _N_PHOT
    return pin.at[..., -n:].set(problem.pin[..., -n:])


def _as_arc(problem: FitProblem, result: FitResult) -> FitProblem:
    """The problem with the arc path model, started from `result`'s path (batched or not)."""
    arc = dataclasses.replace(problem.path, kind="arc")

    def one(problem, arc, params):
        cD, cr, ph = _unpack(params, problem)
        r, D = problem.path.poses(cD, cr)
        cDa, _ = arc.fit_coefficients(r, D)
        return cDa, cr, ph

    f = jax.vmap(one) if result.params.ndim > 1 else one
    cD, cr, ph = f(problem, arc, result.params)
    pin = jnp.broadcast_to(_layout_pins(arc, cD.shape[-2], cr.shape[-2]), problem.pin.shape)
    return dataclasses.replace(
        problem,
        path=arc,
        cD0=cD,
        cr0=cr,
        phot0=ph,
        pin=_with_phot_pins(pin, problem),
    )


def _pin_vector(problem: FitProblem, degree) -> Array:
    """Pins for the Legendre position coefficients of order > degree: an int, or one per
    batch member (a batched result's `degree`); batched or not."""
    K = problem.cD0.shape[-2]
    Kr = problem.cr0.shape[-2]
    # Tilt and photometry entries get order −1: never pinned by the degree (the PSF's
    # pins, if held, are kept).
    orders = np.concatenate([np.repeat(np.arange(K), 3), np.full(2 * Kr + 2 * _N_PHOT, -1)])
    pin = jnp.where(orders > jnp.asarray(degree)[..., None], _PIN, 0.0)
    pin = jnp.broadcast_to(pin.astype(problem.pin.dtype), problem.pin.shape)
    return _with_phot_pins(pin, problem)


def _where(mask, new, old):
    """Elementwise choice between two pytrees of (batched or single) results."""

    def pick(x, y):
        return jnp.where(mask.reshape(mask.shape + (1,) * (x.ndim - mask.ndim)), x, y)

    return jax.tree.map(pick, new, old)


def _warm(problem: FitProblem, result: FitResult) -> FitProblem:
    """The problem started where `result` ended (batched or not)."""
    unpack = jax.vmap(_unpack) if result.params.ndim > 1 else _unpack
    cD, cr, ph = unpack(result.params, problem)
    return dataclasses.replace(problem, cD0=cD, cr0=cr, phot0=ph)


def _staged(
    run,
    bound,
    problem: FitProblem,
    config: FitConfig,
    degrees: Sequence[int] | None = None,
    best: FitResult | None = None,
    arc: bool | None = None,
    uncertainty: bool = True,
    max_steps: int | None = None,
    stall_chi2: float | None = None,
) -> FitResult:
    """Fit the candidate degrees in turn, each warm-started from the last; stop at the
    first degree whose AIC is no better than the best so far; then (`arc`, default
    `config.arc`) the arc from the best; keep the smallest AIC.

    `run` solves one stage (a single or a vmapped problem), `bound` adds the uncertainty
    to a result (`_bound`, single or vmapped), for the kept fit only (`uncertainty`); the
    selection is elementwise, so the same code serves `solve` and `fit_batch` (a batch
    stops when none of its problems improved; the others keep their best). `degrees`
    overrides `config.degrees` without recompiling (they are not read inside the jit);
    `best` is a fit of this problem to continue from (its stages' steps are counted).
    `max_steps` lowers every stage's step limit (`FitProblem.step_limit`) without
    recompiling; `stall_chi2` replaces the problem's `FitProblem.stall_chi2` the same way.
    A stage that a higher degree continues stops at the looser
    `_STAGE_STALL`; if the degree kept is such a stage, it is finished at the problem's
    own `stall_chi2` from where it stopped (the polish) before the arc and the bound.
    With `uncertainty`, the model kept is fitted once more with the PSF free
    (`_psf_stage`, `FitConfig.psf`) where its bound predicts a gain (`_finish`).
    Stopping early: on Table 1's 29 captures × 4 starts, a degree that did not improve on
    the last never led to a better AIC at the next, and skipping it saves the longest
    stages (degree 6 often runs to `max_steps` when degree 4 already fits).
    """
    if max_steps is not None:
        limit = jnp.full_like(problem.step_limit, min(int(max_steps), NO_STEP_LIMIT))
        problem = dataclasses.replace(problem, step_limit=limit)
    if stall_chi2 is not None:
        stall = jnp.full_like(problem.stall_chi2, float(stall_chi2))
        problem = dataclasses.replace(problem, stall_chi2=stall)
    # The PSF stage (`FitConfig.psf`) is for the kept fit: the one whose bound is wanted.
    # `psf` is read here only, not by the compiled fit: one compilation serves every mode.
    psf = uncertainty and config.psf != "none"
    keep_psf = config.psf == "fit"
    config = dataclasses.replace(config, psf="auto")
    if config.path != "poly" or config.degree != "auto":
        res = run(problem, config)
        if not uncertainty:
            return res
        best, steps = _finish(run, bound, problem, res, config, psf, keep_psf)
        return dataclasses.replace(best, steps=res.steps + steps)
    degrees = sorted(set(config.degrees if degrees is None else degrees))
    total_steps = 0 if best is None else best.steps
    active = None if best is None else jnp.ones(best.aic.shape, bool)
    if best is not None:
        problem = _warm(problem, best)
    loose = None if best is None else jnp.zeros(best.aic.shape, bool)
    for i, d in enumerate(degrees):
        problem = dataclasses.replace(problem, pin=_pin_vector(problem, d))
        # A stage that a later one continues only brings the path near: it stops at the
        # looser `_STAGE_STALL`; the stage kept is finished at the problem's own threshold
        # below (the polish).
        later = i < len(degrees) - 1
        stage = problem
        if later:
            stall = jnp.maximum(problem.stall_chi2, _STAGE_STALL)
            stage = dataclasses.replace(problem, stall_chi2=stall)
        res = run(stage, config)
        total_steps = total_steps + res.steps
        if best is None:
            best, active = res, jnp.ones(res.aic.shape, bool)
            loose = jnp.full(res.aic.shape, later)
        else:
            active = active & (res.aic < best.aic)
            best = _where(active, res, best)
            loose = jnp.where(active, later, loose)
            if not bool(jnp.any(active)):
                break
        # Warm start: the next stage begins where this one ended (the orders it adds at
        # the values they had, pinned, in this stage: 0 for a straight start).
        problem = _warm(problem, res)
    poly = dataclasses.replace(problem, pin=_pin_vector(problem, best.degree))
    if bool(jnp.any(loose)):
        # The polish: the kept degree's fit, stopped loosely, goes on from where it ended.
        res = run(_warm(poly, best), config)
        total_steps = total_steps + jnp.where(loose, res.steps, 0)
        best = _where(loose, res, best)
    if (config.arc if arc is None else arc) and problem.cD0.shape[-2] >= ARC_ROWS:
        arc_problem = _as_arc(problem, best)
        res = run(arc_problem, config)
        total_steps = total_steps + res.steps
        keep = res.aic < best.aic + ARC_AIC_MARGIN
        if uncertainty:  # the model kept, its PSF and bound (both, in a mixed batch)
            if bool(jnp.any(keep)):
                res, steps = _finish(run, bound, arc_problem, res, config, psf, keep_psf)
                total_steps = total_steps + jnp.where(keep, steps, 0)
            if not bool(jnp.all(keep)):
                best, steps = _finish(run, bound, poly, best, config, psf, keep_psf)
                total_steps = total_steps + jnp.where(keep, 0, steps)
        best = _where(keep, res, best)
    elif uncertainty:
        best, steps = _finish(run, bound, poly, best, config, psf, keep_psf)
        total_steps = total_steps + steps
    return dataclasses.replace(best, steps=total_steps)


def solve(
    problem: FitProblem,
    config: FitConfig = FitConfig(),
    *,
    degrees: Sequence[int] | None = None,
    best: FitResult | None = None,
    arc: bool | None = None,
    uncertainty: bool = True,
    max_steps: int | None = None,
    stall_chi2: float | None = None,
) -> FitResult:
    """Fit one target: LM from the problem's initial path, then the Fisher covariance.

    With `config.degree == "auto"` the candidate degrees are fitted in turn (see
    `_staged`); `FitResult.steps` is then the total over the stages and
    `FitResult.degree` the degree kept. `degrees` fits only those candidates (e.g. the
    lowest, to compare starts cheaply), `best` continues from an earlier fit of the same
    problem (e.g. that comparison's winner), both without recompiling; `arc` overrides
    `config.arc` (the arc is one more compilation: a new path model).
    `uncertainty=False` skips the covariance (D_cov, D_sd and crlb_mm are NaN): for fits
    that only start or compare others. `max_steps` caps each LM solve below
    `config.max_steps` without recompiling (a capped fit is not converged; optimistix
    only): for fits that only compare starts. `stall_chi2` replaces the problem's χ²
    stall threshold (`FitProblem.stall_chi2`, optimistix only), also without recompiling:
    for fits that only start others.
    """
    return _staged(
        _solve_jit,
        _bound_jit,
        _without_offsets(problem),
        config,
        degrees,
        best,
        arc,
        uncertainty,
        max_steps,
        stall_chi2,
    )


def fit_target(
    rig: StereoRig,
    images: tuple[np.ndarray, np.ndarray],
    windows,
    target: DotTarget,
    r0: np.ndarray,
    D0: np.ndarray,
    config: FitConfig = FitConfig(),
    **kwargs,
) -> FitResult:
    """`prepare_problem` then `solve`: one target from full images and an initial path."""
    problem, _ = prepare_problem(rig, images, windows, target, r0, D0, config, **kwargs)
    return solve(problem, config)


# ----------------------------------------------------------------------------- noise
def _model_images(problem: FitProblem, result: FitResult):
    """(camera, model image, weighted-pixel mask) of each camera with weighted pixels: the
    model of the fit `result` (its sub-sample path and photometry, whatever path model it
    kept) on `problem`'s crops."""
    for c in range(2):
        keep = np.asarray(problem.weight[c]) > 0
        if not np.any(keep):
            continue
        crop = dataclasses.replace(problem.crops[c], u0=0, v0=0)
        cov = _coverage_jit(crop, problem.target, result.r_sub, result.D_sub)
        yield c, np.asarray(Photometry(*result.photometry[c]).apply(cov, PSF_RADIUS)), keep


def shot_gain(problem: FitProblem, result: FitResult) -> tuple[float, float]:
    """How the residuals' variance grows with the signal: (gain, its standard error).

    The weighted least-squares line var(o − m) = v₀ + gain · (m − b) through the squared
    residuals of both crops' weighted pixels, m the model image of the fit `result` (its
    sub-sample path and photometry, whatever path model it kept), b each camera's fitted
    background. Where the signal-dependent part of the noise is shot noise, gain
    estimates the camera's gray levels per electron (`prepare_problem(gain=)`); ≈ 0 where
    every pixel has the same noise. `problem` is any problem on the same crops (the
    result's own, or its start's). (0, inf) where no weighted pixel carries signal
    (nothing to tell the gain by).
    """
    xs, ys = [], []
    for c, m, keep in _model_images(problem, result):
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


def streak_misfit(problem: FitProblem, result: FitResult) -> float:
    """χ² per pixel of the whitened residuals on the dot's streak: the weighted pixels
    where the fit's model image (`result` on `problem`'s crops, as in `shot_gain`)
    differs from its background by more than 2 % of the contrast, and the 2 pixels
    around them (where a misplaced model leaves the data's own streak).

    ≈ 1 where the model explains the streak to the noise. The crop's residual RMS says
    the same diluted by the background pixels around the streak, and it is read against a
    σ that is itself estimated from the crop's border (a few % error): a fit in a wrong
    basin shows here first (`pipeline.LOOP_MISFIT`). NaN where no pixel carries signal.
    """
    chi2, n = 0.0, 0
    for c, m, keep in _model_images(problem, result):
        b, a = (float(x) for x in result.photometry[c, :2])
        dot = (np.abs(m - b) > 0.02 * abs(a)).astype(np.uint8)
        near = cv2.dilate(dot, np.ones((5, 5), np.uint8)).astype(bool) & keep
        w = np.asarray(problem.weight[c])[near]
        chi2 += float(np.sum(((np.asarray(problem.observed[c])[near] - m[near]) * w) ** 2))
        n += int(near.sum())
    return chi2 / n if n else float("nan")


# ----------------------------------------------------------------------------- batches
def stack_problems(problems: list[FitProblem]) -> FitProblem:
    """Stack problems of identical shapes (same crop sizes, moments, substeps) on axis 0."""
    problems = [_without_offsets(p) for p in problems]
    leaves0, tree0 = jax.tree.flatten(problems[0])
    for i, p in enumerate(problems[1:], start=1):
        leaves, tree = jax.tree.flatten(p)
        if tree != tree0 or any(a.shape != b.shape for a, b in zip(leaves, leaves0, strict=True)):
            raise ValueError(
                f"problem {i} differs in structure or shape from problem 0: batch problems "
                "need the same crop size, moments, substeps and path model"
            )
    return jax.tree.map(lambda *xs: jnp.stack(xs), *problems)


def fit_batch(
    problems: FitProblem,
    config: FitConfig = FitConfig(),
    *,
    devices=None,
    degrees: Sequence[int] | None = None,
    best: FitResult | None = None,
    arc: bool | None = None,
    uncertainty: bool = True,
    max_steps: int | None = None,
    stall_chi2: float | None = None,
) -> FitResult:
    """Fit a stacked batch of problems (`stack_problems`), vmapped and sharded over devices.

    The batch axis is split over `devices` (default: all of `jax.devices()`, across hosts
    when `jax.distributed` is initialised) with a `NamedSharding`; the batch is padded to a
    multiple of the device count and the padding dropped from the result. `degrees`,
    `best` (a stacked result of the same batch), `arc`, `uncertainty`, `max_steps` and
    `stall_chi2` are as for `solve`.
    """
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    devices = list(jax.devices() if devices is None else devices)
    b = jax.tree.leaves(problems)[0].shape[0]
    nd = len(devices)
    pad = (-b) % nd

    def padded(tree):  # repeat the last element up to a multiple of the device count
        return jax.tree.map(lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)]), tree)

    if pad:
        problems = padded(problems)
        best = None if best is None else padded(best)
    mesh = Mesh(np.array(devices), ("batch",))
    shard = NamedSharding(mesh, PartitionSpec("batch"))
    problems = jax.device_put(problems, shard)
    out = _staged(
        _batch_jit,
        _bound_batch,
        problems,
        config,
        degrees,
        best,
        arc,
        uncertainty,
        max_steps,
        stall_chi2,
    )
    return jax.tree.map(lambda x: x[:b], out)
