"""The least-squares problem of the SMP model, one Levenberg–Marquardt stage, and its bound.

The problem: for each camera c and pixel p of its crop,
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
`optimistix.LevenbergMarquardt` (or `jaxopt.LevenbergMarquardt`) minimises Σ e², stopped
by `StallStop` as well as its own Cauchy test. Its Jacobian comes from `jax.linearize` of
the residuals: each camera's image has a `custom_jvp` (`_camera_image`) whose primal part
is the image's dense Jacobian with respect to the parameters, assembled from the
renderer's block-structured `custom_jvp` (one closed-form pose Jacobian per sub-sample
instead of one render per parameter).

Uncertainty: the Fisher information F = JᵀJ of the whitened residuals at the solution (J
the Jacobian LM linearised at its last accepted point: every stage bounds its own fit); its
inverse is the Cramér–Rao bound on the parameters, propagated (exactly for the linear path
models, to first order for the arc) to per-moment covariances of D_i. `FitResult.crlb_mm`
is the mean path error that bound predicts (E‖e_i‖ for e ~ N(0, Σ), averaged over moments,
by a fixed-seed Monte Carlo).

Which stages run (degrees, arc, PSF) and from which starts is `jaxblur.search`'s business;
problems are built by `jaxblur.prepare`. docs/design/stopping.md has the stopping rules'
measurements.
"""

from __future__ import annotations

import dataclasses
import functools
import warnings
from typing import Any, Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
from jaxtyping import Array, Bool, Float, Int, PyTree

from ._exported import persistent_jit
from .autodiff import all_zero, instantiate, is_zero
from .path import ARC_ROWS, PathModel
from .render import (
    PSF_RADIUS,
    DotTarget,
    Photometry,
    RayGrid,
    mean_coverage,
    mean_coverage_jacobian,
    psf_blur,
)

__all__ = [
    "FitConfig",
    "FitProblem",
    "FitResult",
    "Stopping",
    "StallStop",
    "residuals",
    "initial_params",
    "fit_stage",
    "fit_stage_batch",
    "bound",
    "coverage",
    "stack_problems",
    "pad_batch",
    "batch_bucket",
    "batch_sharding",
    "placed",
    "shard",
    # The parameter layout, for the search's stages.
    "PIN",
    "pack",
    "unpack",
    "layout_pins",
    "psf_index",
    "psf_pins",
    "degree_pins",
    "with_photometry_pins",
    "psf_score",
    "select",
    "warm_start",
    "without_offsets",
]


PATH_MODELS = ("poly", "spline", "free", "arc")  # `FitConfig.path`, see `jaxblur.path`


class FitConfig(eqx.Module):
    """Static settings of a fit (all hashable: they select what is compiled).

    path: "poly" (default), "spline", "free" or "arc" (see `jaxblur.path`).
    degree: the position polynomial's degree, or "auto" (default): fit the degrees in
        `degrees` in turn, each warm-started from the last, until one does not lower the
        Akaike information criterion χ² + 2k (`FitResult.aic`), and keep the one with the
        smallest (`jaxblur.search.solve`; docs/design/search.md says why Akaike).
    degrees: the candidate degrees for degree="auto".
    arc: with path="poly" and degree="auto", after the degrees also fit the elliptic arc
        (`jaxblur.path`, "arc"), started from the best polynomial's path, and keep it
        unless the polynomial's AIC is lower by `SearchSettings.arc_aic_margin` (needs a
        largest degree ≥ 4, room for the arc's layout).
    tilt_degree / knots: the tilt polynomial's degree; the spline's interior knots.
    smoothness_mm: for path="free", the scale (mm) of the prior on the second
        difference of D between moments (residual Δ²D / smoothness_mm).
    substeps: sub-samples per moment for the exposure integration; None picks it from
        the initial path's blur (≤ 0.5 px between samples, see `render.substeps_for`, and
        at least `prepare.MIN_SUBSTEPS`).
    solver: "optimistix" (default) or "jaxopt".
    jacobian: "block" (default): the renderer's block-structured custom_jvp and windowed
        evaluation; "generic": plain AD of the whole image (for benchmarks).
    rtol, atol: LM's Cauchy termination on the scaled parameters and the whitened
        residuals.
    stall_chi2: LM (optimistix) also stops once an accepted step lowers χ², or the next
        step is predicted to lower it, by less than this (`StallStop`).
    linear_solver: the lineax solver of LM's damped step, a linear least-squares problem
        [J; √λ I] δ = [r; 0] (optimistix only). Default: the normal equations by Cholesky;
        `lx.Normal(jaxblur.relax.SSOR(...))` solves the same normal equations by the
        paper's relaxation method.
    max_steps: LM's step limit; a fit that reaches it is reported as not converged.
    psf: each camera's point spread function, the variance (px²) of the optics' blur on
        top of the pixel's box (`render.psf_kernel`, `FitResult.photometry[:, 2]`). The
        search (starts, degrees, arc) holds it at 0; the kept fit is then fitted once
        more with both variances free, and that fit is kept if its AIC is lower ("auto",
        the default: only where its bound's Jacobian predicts a gain,
        `SearchSettings.psf_gain`), always ("fit"), or never: "none" (a lens known to be
        sharp). docs/design/optics.md has the measurements.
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
    stall_chi2: float = eqx.field(static=True, default=0.01)
    # The normal equations by Cholesky: the damped JᵀJ + λI is well conditioned after the
    # parameter scaling, and ~2× faster per step here than QR of the stacked [J; √λ I].
    linear_solver: lx.AbstractLinearSolver = eqx.field(
        static=True, default=lx.Normal(lx.Cholesky())
    )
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
        if self.path not in PATH_MODELS:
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
        if not self.stall_chi2 >= 0.0:
            raise ValueError(f"`FitConfig(stall_chi2={self.stall_chi2!r})` must be ≥ 0")
        if not isinstance(self.linear_solver, lx.AbstractLinearSolver):
            raise ValueError(
                f"`FitConfig(linear_solver={self.linear_solver!r})` must be a lineax solver"
            )
        if self.psf not in ("auto", "fit", "none"):
            raise ValueError(f"`FitConfig(psf={self.psf!r})` must be 'auto', 'fit' or 'none'")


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
    # A soft prior on each moment's depth along one camera's axis (`prepare.monocular`;
    # weight 0 in the stereo fit): (D_i − origin)·axis − ref, in mm, times weight.
    depth_axis: Float[Array, "3"]
    depth_origin: Float[Array, "3"]
    depth_ref: Float[Array, ""]
    depth_weight: Float[Array, ""]


class FitResult(eqx.Module):
    """The fitted path and its uncertainty (coordinates in the world frame, mm, rad)."""

    r: Float[Array, "N 3"]
    D: Float[Array, "N 3"]
    r_sub: Float[Array, "M 3"]  # the fitted path at the exposure's sub-sample times
    D_sub: Float[Array, "M 3"]
    D_cov: Float[Array, "N 3 3"]
    D_sd: Float[Array, "N 3"]
    # dD/dt at the moments (mm per unit of t, i.e. per exposure; `PathModel.velocities`)
    # and its standard deviation from the same Fisher covariance as D_sd.
    V: Float[Array, "N 3"]
    V_sd: Float[Array, "N 3"]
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
    # The χ² that freeing both PSF variances would gain from this fit (`psf_score`), from
    # the same Jacobian as the bound.
    psf_gain: Float[Array, ""]


# ----------------------------------------------------------------------------- residuals
_SCALE_R = 0.1  # rad per scaled unit
PIN = 1e4  # whitened residual per scaled unit: holds a pinned coefficient to ~1e-4 px


# Photometry per camera: background and contrast (scaled by the crop's σ and 10 σ), and
# the PSF's variance in px² (scaled by 0.1 px²: 0.01 px² moves a 12 px dot's edge pixels
# by about σ/10, like the other parameters' units).
_N_PHOT = 3
_SCALE_PSF = 0.1


def _phot_scale(sigma):
    s = sigma[:, None]
    return jnp.concatenate([s, 10.0 * s, jnp.full_like(s, _SCALE_PSF)], axis=1)


def unpack(z, problem: FitProblem):
    return _unpack(z, problem.scale_D, problem.sigma, problem.cD0.shape[0], problem.cr0.shape[0])


def _unpack(z, scale_D, sigma, K: int, Kr: int):
    cD = z[: 3 * K].reshape(K, 3) * scale_D
    cr = z[3 * K : 3 * K + 2 * Kr].reshape(Kr, 2) * _SCALE_R
    ph = z[3 * K + 2 * Kr :].reshape(2, _N_PHOT) * _phot_scale(sigma)
    return cD, cr, ph


def pack(cD, cr, ph, problem: FitProblem):
    return jnp.concatenate(
        [
            (cD / problem.scale_D).ravel(),
            (cr / _SCALE_R).ravel(),
            (ph / _phot_scale(problem.sigma)).ravel(),
        ]
    )


def _camera_model(z, problem: FitProblem, c: int, jacobian: str):
    """Camera c's model image (gray levels) at scaled parameters z."""
    cD, cr, ph = unpack(z, problem)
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
    # predictions are plain products with it (docs/design/rendering.md). The coverage's columns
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
            cD, cr, ph = unpack(zz, problem)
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
    cD, cr, _ = unpack(z, problem)  # the images unpack z themselves (`_camera_model`)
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
    out.append(problem.pin * (z - pack(problem.cD0, problem.cr0, problem.phot0, problem)))
    return jnp.concatenate(out)


# ----------------------------------------------------------------------------- one LM stage
def initial_params(problem: FitProblem) -> Float[Array, "P"]:
    """The scaled parameter vector at the problem's starting path and photometry."""
    return pack(problem.cD0, problem.cr0, problem.phot0, problem)


# A stage's step limit when none is asked for below `FitConfig.max_steps`.
NO_STEP_LIMIT = 2**30


class Stopping(eqx.Module):
    """When one LM stage stops, besides LM's own Cauchy test: arrays, so that a stage with
    other thresholds reuses the compiled fit. `stall_chi2`: `StallStop`'s threshold;
    `step_limit`: the stage's step cap, at most `FitConfig.max_steps` (a fit stopped by it
    is not converged)."""

    # Always arrays of these dtypes: a Python number would be static, and a weakly typed
    # leaf would key a second compilation.
    stall_chi2: Float[Array, ""] = eqx.field(converter=lambda x: jnp.asarray(x, float))
    step_limit: Int[Array, ""] = eqx.field(converter=lambda x: jnp.asarray(x, jnp.int32))

    @staticmethod
    def of(stall_chi2: float, step_limit: int | None = None) -> Stopping:
        """Thresholds from Python numbers; `step_limit` None: no cap below
        `FitConfig.max_steps`."""
        if step_limit is not None and not step_limit >= 1:
            raise ValueError(f"`Stopping.of(step_limit={step_limit!r})` must be ≥ 1 (or None)")
        limit = NO_STEP_LIMIT if step_limit is None else min(int(step_limit), NO_STEP_LIMIT)
        return Stopping(stall_chi2, limit)


class _StallState(eqx.Module):
    inner: Any  # the wrapped solver's state
    y: Array  # the accepted point after the last step
    chi2_before: Float[Array, ""]  # χ² at the accepted point before the last step
    accepted_before: Int[Array, ""]


class StallStop(optx.AbstractLeastSquaresSolver):
    """A Gauss–Newton solver (optimistix's Levenberg–Marquardt here) that also stops once
    an accepted step lowers χ² by less than `stall_chi2`, or once the Gauss–Newton model
    at a newly accepted point predicts less than that for the next step, or after
    `step_limit` steps.

    The Cauchy test asks each of thousands of whitened pixel residuals to settle to
    `atol`; on a flat valley LM instead alternates across the valley floor, every step
    accepted and χ² lower by ~1e-4. Since Δχ² = δᵀFδ bounds each |δ_i| by √(Δχ² (F⁻¹)_ii),
    a step that gains less than 0.01 moves no parameter by more than a tenth of its
    standard error. A rejected step keeps χ², and the first step compares against zeros
    (a rise): neither counts as a stall. docs/design/stopping.md has the measurements.
    """

    solver: optx.AbstractGaussNewton
    stall_chi2: Float[Array, ""]
    step_limit: Int[Array, ""]

    @property
    def rtol(self):
        return self.solver.rtol

    @property
    def atol(self):
        return self.solver.atol

    @property
    def norm(self):
        return self.solver.norm

    def init(self, fn, y, args, options, f_struct, aux_struct, tags):
        inner = self.solver.init(fn, y, args, options, f_struct, aux_struct, tags)
        chi2 = jnp.sum(inner.f_info.residual**2)
        return _StallState(inner, y, chi2, inner.num_accepted_steps)

    def step(self, fn, y, args, options, state, tags):
        new_y, inner, aux = self.solver.step(fn, y, args, options, state.inner, tags)
        chi2 = jnp.sum(state.inner.f_info.residual**2)
        return new_y, _StallState(inner, new_y, chi2, state.inner.num_accepted_steps), aux

    def terminate(self, fn, y, args, options, state, tags):
        done, result = self.solver.terminate(fn, y, args, options, state.inner, tags)
        inner = state.inner
        before, after = state.chi2_before, jnp.sum(inner.f_info.residual**2)
        stalled = (after < before) & (before - after < self.stall_chi2)
        # The next step's predicted reduction: no need to evaluate the step to know.
        accepted = inner.num_accepted_steps > state.accepted_before
        pred = -2.0 * self.solver.search.predict_reduction(inner.y_eval - state.y, inner.f_info)
        stalled = stalled | (accepted & (pred < self.stall_chi2))
        return done | stalled | (inner.num_steps >= self.step_limit), result

    def postprocess(self, fn, y, aux, args, options, state, tags, result):
        return self.solver.postprocess(fn, y, aux, args, options, state.inner, tags, result)


def _solve_z(problem: FitProblem, config: FitConfig, stop: Stopping):
    z0 = initial_params(problem)
    if config.solver == "optimistix":
        lm = optx.LevenbergMarquardt(
            rtol=config.rtol, atol=config.atol, linear_solver=config.linear_solver
        )
        sol = optx.least_squares(
            lambda z, p: residuals(z, p, config.jacobian),
            StallStop(lm, stop.stall_chi2, stop.step_limit),
            z0,
            args=problem,
            max_steps=config.max_steps,
            throw=False,
        )
        steps = sol.stats["num_steps"]
        ok = (sol.result == optx.RESULTS.successful) & (steps < stop.step_limit)
        # The residuals at the solution and their Jacobian are the solver's own at its last
        # accepted point (LM accepts its first step, and `max_steps` ≥ 1): no render of
        # both crops again, and the bound needs no program of its own, which traced and
        # compiled the renderer's Jacobian pass a second time.
        f_info = sol.state.inner.f_info
        return sol.value, steps, ok, f_info.residual, f_info.jac.as_matrix()
    with warnings.catch_warnings():
        # jaxopt ≥ 0.8.5 warns on import that it is unmaintained; it is a deliberate,
        # optional comparison solver here, and the warning would fail every run under
        # `-W error` (the test suite's setting).
        warnings.filterwarnings("ignore", "JAXopt is no longer maintained", DeprecationWarning)
        import jaxopt

    # Materialised Jacobian (jacfwd through the renderer's block custom_jvp) and QR, as
    # optimistix does; jaxopt's default (matrix-free CG) is ~30× slower here. jaxopt has
    # no stall rule and runs to `FitConfig.max_steps`.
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
    J, res = jax.jacfwd(_with_value, has_aux=True)(z, problem)
    return z, state.iter_num, state.iter_num < config.max_steps, res, J


def _pinv_psd(F):
    """Pseudo-inverse of a symmetric positive semi-definite matrix through eigh: a
    parameter the data do not constrain (e.g. a tilt of a dot seen face-on) shows as a
    huge variance instead of a NaN."""
    evals, evecs = jnp.linalg.eigh(F)
    tiny = evals.max() * 1e-14
    inv = jnp.where(evals > tiny, 1.0 / jnp.where(evals > tiny, evals, 1.0), 0.0)
    return (evecs * inv) @ evecs.T


def psf_score(J, res, z):
    """The χ² that freeing both cameras' PSF variances would gain from z, to second
    order: the Gauss–Newton step's predicted decrease gᵀF⁺g from the residuals `res` at
    z and their Jacobian J, with the variances' pins (their rows of J and res) taken out.
    At a fit held sharp and converged, this is the score test of the PSF; ≈ 0 where the
    PSF is free already."""
    P = z.shape[0]
    rows = res.shape[0] - P + psf_index(P)  # the PSF's pin rows (`residuals`: pins last)
    J = J.at[rows].set(0.0)
    g = J.T @ res.at[rows].set(0.0)
    return g @ (_pinv_psd(J.T @ J) @ g)


def _with_value(z, problem: FitProblem):
    # The residuals as the aux output too: the primal pass of their Jacobian's.
    res = residuals(z, problem)
    return res, res


def _uncertainty(J, res, z, problem: FitProblem, key):
    """The bound at z from the whitened residuals `res` there and their Jacobian J:
    (D_cov, D_sd, V_sd, crlb_mm, psf_gain)."""
    cov_z = _pinv_psd(J.T @ J)  # the inverse Fisher information of the whitened residuals

    def positions(zz):
        cD, cr, _ = unpack(zz, problem)
        return problem.path.poses(cD, cr)[1].ravel()

    def velocities(zz):
        cD, cr, _ = unpack(zz, problem)
        return problem.path.velocities(cD, cr).ravel()

    G = jax.jacfwd(positions)(z)  # exact for the linear models; the arc's linearisation
    cov_D = G @ cov_z @ G.T
    Gv = jax.jacfwd(velocities)(z)
    V_sd = jnp.sqrt(jnp.clip(jnp.einsum("ij,jk,ik->i", Gv, cov_z, Gv), 0.0)).reshape(-1, 3)
    n = problem.path.moments
    blocks = cov_D.reshape(n, 3, n, 3)
    D_cov = jnp.stack([blocks[i, :, i, :] for i in range(n)])
    D_sd = jnp.sqrt(jnp.clip(jnp.diagonal(D_cov, axis1=-2, axis2=-1), 0.0))
    # The mean path error the bound predicts, E‖e_i‖ averaged over moments.
    ev, V = jnp.linalg.eigh(cov_D)
    L = V * jnp.sqrt(jnp.clip(ev, 0.0))
    e = jax.random.normal(key, (512, 3 * n), dtype=z.dtype) @ L.T
    crlb = jnp.mean(jnp.linalg.norm(e.reshape(512, n, 3), axis=-1))
    return D_cov, D_sd, V_sd, crlb, psf_score(J, res, z)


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


def _fit_one(problem: FitProblem, config: FitConfig, stop: Stopping) -> FitResult:
    """LM on one problem, and the bound at its solution (from the solver's last Jacobian)."""
    z, steps, ok, res, J = _solve_z(problem, config, stop)
    D_cov, D_sd, V_sd, crlb, gain = _uncertainty(J, res, z, problem, jax.random.PRNGKey(0))
    cD, cr, ph = unpack(z, problem)
    r, D = problem.path.poses(cD, cr)
    r_sub, D_sub = problem.path.sub_poses(cD, cr)
    K = problem.cD0.shape[0]
    free_orders = jnp.sum(problem.pin[: 3 * K : 3] == 0)
    degree = jnp.where(problem.path.arc, -1, free_orders - 1)
    chi2, rms = _image_fit(res, problem)
    return FitResult(
        r=r,
        D=D,
        r_sub=r_sub,
        D_sub=D_sub,
        D_cov=D_cov,
        D_sd=D_sd,
        V=problem.path.velocities(cD, cr),
        V_sd=V_sd,
        crlb_mm=crlb,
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
        psf_gain=gain,
    )


def without_offsets(problem: FitProblem) -> FitProblem:
    """The problem with its crops' offsets zeroed.

    Crop offsets are static metadata that the fit never reads (the rays are already
    computed), but as static fields they key the jit cache: left in, every dot at a new
    place in the image would recompile the whole fit.
    """
    return dataclasses.replace(
        problem, crops=tuple(dataclasses.replace(c, u0=0, v0=0) for c in problem.crops)
    )


def _bound(problem: FitProblem, result: FitResult) -> tuple[FitResult, Array]:
    z = result.params
    J, res = jax.jacfwd(_with_value, has_aux=True)(z, problem)
    D_cov, D_sd, V_sd, crlb, gain = _uncertainty(J, res, z, problem, jax.random.PRNGKey(0))
    bounded = dataclasses.replace(
        result, D_cov=D_cov, D_sd=D_sd, V_sd=V_sd, crlb_mm=crlb, psf_gain=gain
    )
    return bounded, gain


_stage_jit = persistent_jit(_fit_one)
_stage_batch_jit = eqx.filter_jit(jax.vmap(_fit_one, in_axes=(0, None, None)))
# The bound of a given result on a given problem, a program of its own (its Jacobian
# pass through the renderer): the stages bound their fits themselves.
_bound_jit = persistent_jit(_bound)
_coverage_jit = persistent_jit(mean_coverage)


def fit_stage(problem: FitProblem, config: FitConfig, stop: Stopping) -> FitResult:
    """One LM stage from the problem's start, stopped by `stop` (and LM's own test), with
    the bound at its solution (the Fisher information from the Jacobian LM linearised
    there; `bound`'s figures to rounding). Jitted."""
    return _stage_jit(problem, config, stop)


def fit_stage_batch(problems: FitProblem, config: FitConfig, stop: Stopping) -> FitResult:
    """`fit_stage` vmapped over a stacked batch (`stack_problems`), one `stop` for all."""
    return _stage_batch_jit(problems, config, stop)


def bound(problem: FitProblem, result: FitResult) -> tuple[FitResult, Array]:
    """`result` with its Fisher covariance and Cramér–Rao prediction on `problem` (its
    path model, pins and weights: e.g. the same fit under another noise model); and, from
    the same Jacobian, the χ² that freeing the PSF would gain (`psf_score`, also
    `FitResult.psf_gain`). A stage's own result carries these already. Jitted."""
    return _bound_jit(problem, result)


def coverage(
    crop: RayGrid, target: DotTarget, r_sub: Float[Array, "M 3"], D_sub: Float[Array, "M 3"]
) -> Float[Array, "H W"]:
    """`render.mean_coverage` of a crop at sub-sample poses, jitted, with the crop's
    offsets zeroed so that one compilation serves every dot of a capture."""
    return _coverage_jit(dataclasses.replace(crop, u0=0, v0=0), target, r_sub, D_sub)


def layout_pins(path: PathModel, K: int, Kr: int) -> Array:
    """The pins a path model's parameter layout needs: for the arc, the coefficient
    entries it does not use (`path.PathModel`); none for the other models; and the PSF
    variances, held at 0 until the search frees them (`psf_pins`)."""
    pin = np.zeros((K, 3))
    if path.is_arc():
        pin[ARC_ROWS - 1, 1:] = PIN
        pin[ARC_ROWS:] = PIN
    phot = np.zeros((2, _N_PHOT))
    phot[:, 2] = PIN
    return jnp.asarray(np.concatenate([pin.ravel(), np.zeros(2 * Kr), phot.ravel()]))


def psf_index(P: int) -> np.ndarray:
    """The PSF variances' places in a parameter vector of length P: entry 2 of each
    camera's photometry, the last 2 × 3 parameters."""
    return P - 2 * _N_PHOT + 2 + _N_PHOT * np.arange(2)


# The search's glue below runs on concrete arrays between its stages: one program each
# (kept beside the compile cache) instead of a dozen one-operation programs a call; inside
# another trace, the plain function. They take the problem's small arrays, not the problem
# (its crops' offsets are static and would key a program per dot).
_glue = functools.partial(persistent_jit, inline=True)


@_glue
def psf_pins(pin: Array, free: bool) -> Array:
    """`pin` with both cameras' PSF variances free or held (batched or not)."""
    return pin.at[..., psf_index(pin.shape[-1])].set(0.0 if free else PIN)


def with_photometry_pins(pin: Array, problem: FitProblem) -> Array:
    """`pin` with the photometry's pins (the PSF held or not) kept from `problem`'s."""
    return _photometry_pins(pin, problem.pin)


@_glue
def _photometry_pins(pin, kept):
    n = 2 * _N_PHOT
    return pin.at[..., -n:].set(kept[..., -n:])


def degree_pins(problem: FitProblem, degree) -> Array:
    """Pins for the Legendre position coefficients of order > degree: an int, or one per
    batch member (a batched result's `degree`); batched or not."""
    # The degree as an array: one program serves every degree.
    K, Kr = problem.cD0.shape[-2], problem.cr0.shape[-2]
    return _degree_pins(problem.pin, jnp.asarray(degree), K, Kr)


@_glue
def _degree_pins(kept, degree, K: int, Kr: int):
    # Tilt and photometry entries get order −1: never pinned by the degree (the PSF's
    # pins, if held, are kept).
    orders = np.concatenate([np.repeat(np.arange(K), 3), np.full(2 * Kr + 2 * _N_PHOT, -1)])
    pin = jnp.where(orders > degree[..., None], PIN, 0.0)
    pin = jnp.broadcast_to(pin.astype(kept.dtype), kept.shape)
    return _photometry_pins(pin, kept)


@_glue
def select(mask, new, old):
    """Elementwise choice between two pytrees of (batched or single) results."""

    def pick(x, y):
        return jnp.where(mask.reshape(mask.shape + (1,) * (x.ndim - mask.ndim)), x, y)

    return jax.tree.map(pick, new, old)


def warm_start(problem: FitProblem, result: FitResult) -> FitProblem:
    """The problem started where `result` ended (batched or not)."""
    K, Kr = problem.cD0.shape[-2], problem.cr0.shape[-2]
    cD, cr, ph = _split(result.params, problem.scale_D, problem.sigma, K, Kr)
    return dataclasses.replace(problem, cD0=cD, cr0=cr, phot0=ph)


@_glue
def _split(params, scale_D, sigma, K: int, Kr: int):
    """`unpack` of one or a batch of parameter vectors."""
    if params.ndim > 1:
        return jax.vmap(lambda z, s, g: _unpack(z, s, g, K, Kr))(params, scale_D, sigma)
    return _unpack(params, scale_D, sigma, K, Kr)


# ----------------------------------------------------------------------------- batches
def stack_problems(problems: list[FitProblem]) -> FitProblem:
    """Stack problems of identical shapes (same crop sizes, moments, substeps) on axis 0."""
    problems = [without_offsets(p) for p in problems]
    leaves0, tree0 = jax.tree.flatten(problems[0])
    for i, p in enumerate(problems[1:], start=1):
        leaves, tree = jax.tree.flatten(p)
        if tree != tree0 or any(a.shape != b.shape for a, b in zip(leaves, leaves0, strict=True)):
            raise ValueError(
                f"problem {i} differs in structure or shape from problem 0: batch problems "
                "need the same crop size, moments, substeps and path model"
            )
    return jax.tree.map(lambda *xs: jnp.stack(xs), *problems)


def pad_batch(tree: PyTree, pad: int) -> PyTree:
    """A stacked batch with its last member repeated `pad` times."""
    if not pad:
        return tree
    return jax.tree.map(lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)]), tree)


def batch_bucket(size: int, devices: int = 1) -> int:
    """The batch size a batch of `size` problems is padded to: `devices` times the power
    of two at or above its share of each device. Each batch size compiles the vmapped fit
    again (seconds a program), and a search's batches shrink as dots leave its later
    stages; with buckets a run compiles at most log2(size) + 1 sizes of each program."""
    per_device = -(-size // devices)
    return devices * (1 << max(per_device - 1, 0).bit_length())


def batch_sharding(devices: list[jax.Device] | None = None) -> jax.sharding.NamedSharding:
    """The sharding of a stacked batch: axis 0 split over `devices` (default: this
    process's, `jax.local_devices()`)."""
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    devices = list(jax.local_devices() if devices is None else devices)
    return NamedSharding(Mesh(np.array(devices), ("batch",)), PartitionSpec("batch"))


def placed(tree: PyTree, sharding: jax.sharding.Sharding) -> PyTree:
    """Every array leaf of a stacked batch (problems or results) on `sharding`, weak types
    made strong. The vmapped programs are keyed by their inputs' shardings and weak types
    as well as their shapes: the search's glue hands back uncommitted (or weakly typed: a
    Python 0 in a `where`) arrays, and each mixture would compile the fit again."""

    def put(x):
        if not isinstance(x, jax.Array | np.ndarray):
            return x
        if getattr(x, "weak_type", False):
            x = x.astype(x.dtype)
        return jax.device_put(x, sharding)

    return jax.tree.map(put, tree)


def shard(problems: FitProblem, devices=None, size: int = 0) -> tuple[FitProblem, int]:
    """A stacked batch split over `devices` (default: this process's, `jax.local_devices()`)
    along axis 0 (`batch_sharding`), padded (`pad_batch`, the last problem repeated) to
    the `batch_bucket` of its size or of `size`, whichever is larger. Returns (the sharded
    batch, the padding to drop from its results).
    Across hosts (`jax.distributed`) each process fits its own dots (a sequence's frames
    are shared out by process): the search's control flow differs from dot to dot, so the
    processes cannot run one program in lockstep."""
    devices = list(jax.local_devices() if devices is None else devices)
    n = jax.tree.leaves(problems)[0].shape[0]
    pad = batch_bucket(max(n, size), len(devices)) - n
    return placed(pad_batch(problems, pad), batch_sharding(devices)), pad
