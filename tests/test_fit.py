"""The fit against synthetic truth: accuracy vs the Cramér–Rao bound, solver agreement,
non-convergence reported as such, batched and sharded fits equal to single ones.

The truth is rendered by `jaxblur.synth` at much higher fidelity than the fit's model (hard
edges, 8×8 supersamples, 256 time samples on the continuous path), never by the fit's own
renderer. Compilation dominates on CPU, so one small capture (two dots, 6 px of blur, 8
moments) is synthesised once, its problems are built once the way `pipeline.fit_capture`
builds them (one crop size, one substep count: one compilation), and every test reuses
them; each distinct `FitConfig` costs one compilation.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import os
import pickle
import subprocess
import sys
import textwrap
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import pytest

from jaxblur import fit, relax, synth
from jaxblur.diagnostics import shot_gain
from jaxblur.fit import (
    FitConfig,
    FitProblem,
    FitResult,
    initial_params,
    residuals,
    stack_problems,
)
from jaxblur.io import Capture, load_capture
from jaxblur.metrics import path_error
from jaxblur.prepare import monocular, prepare_capture
from jaxblur.render import PSF_RADIUS, mean_coverage, psf_blur
from jaxblur.search import Plan, SearchSettings, solve

SEED, BLUR, MOMENTS, N_TARGETS = 1, 6.0, 8, 2
# Measured (seed 1, 2 CPU cores): path errors 0.022 and 0.012 mm (the arc; the best
# polynomial 0.027 and 0.015), initial errors ~0.7 mm (≥ 24× larger). The bounds leave
# room for noise in other seeds without letting a biased or stuck fit through.
CRLB_FACTOR = 3.0
INITIAL_FACTOR = 5.0


def capture_problems(
    capture: Capture, config: FitConfig, moments: int
) -> tuple[list[FitProblem], list[np.ndarray]]:
    """Problems for every dot of `capture`, built by `prepare.prepare_capture` (one crop
    size, substep count and patch for all: one compiled fit), and each dot's left-image
    centroid (to pair fits with truth)."""
    prep = prepare_capture(capture, config, moments=moments)
    return prep.problems, [np.asarray(t.left.centroid) for t in prep.targets]


def true_path(truth: dict, centroid: np.ndarray) -> np.ndarray:
    """The true moments (N, 3) of the synthetic dot nearest to a detected left centroid."""
    d = [np.linalg.norm(np.asarray(t["left_px"]) - centroid) for t in truth["targets"]]
    k = int(np.argmin(d))
    assert d[k] < 10.0, f"no synthetic dot near the detection at {centroid}"
    return np.array([m["D_mm"] for m in truth["targets"][k]["moments"]])


# The child of the sharding test: it fits the pickled batch on 2 host devices.
_SHARDED_CHILD = textwrap.dedent(
    """
    import pickle, sys
    import jax
    import numpy as np
    import jaxblur  # noqa: F401  (float64)
    from jaxblur.search import fit_batch

    assert jax.device_count() == 2, jax.devices()
    with open(sys.argv[1], "rb") as f:
        problems, config = pickle.load(f)
    res = fit_batch(problems, config)
    np.savez(
        sys.argv[2],
        D=np.asarray(res.D),
        D_sd=np.asarray(res.D_sd),
        converged=np.asarray(res.converged),
        devices=jax.device_count(),
        shards=len(res.D.sharding.device_set),
    )
    """
)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """(truth, problems, true paths, sharded child, rig) of one small canonical capture.

    The batch of all problems is handed at once to a child process with 2 forced host
    devices (`fit_batch`, sharded): it compiles and fits while this process does the
    single fits, so the two compilations overlap on the 2 cores.
    """
    tmp = tmp_path_factory.mktemp("fit")
    truth = synth.synthesize(
        tmp / "cap", seed=SEED, blur_px=BLUR, moments=MOMENTS, n_targets=N_TARGETS
    )
    capture = load_capture(tmp / "cap")
    problems, centroids = capture_problems(capture, FitConfig(), MOMENTS)
    assert len(problems) == N_TARGETS
    with open(tmp / "problems.pkl", "wb") as f:
        pickle.dump((stack_problems(problems), FitConfig()), f)
    env = dict(os.environ)
    env["XLA_FLAGS"] = (
        env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
    ).strip()
    env["JAX_PLATFORMS"] = "cpu"
    child = subprocess.Popen(
        [sys.executable, "-c", _SHARDED_CHILD, str(tmp / "problems.pkl"), str(tmp / "out.npz")],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        paths = [true_path(truth, c) for c in centroids]
        yield truth, problems, paths, (child, tmp / "out.npz"), capture.rig
    finally:
        if child.poll() is None:
            child.kill()
            child.communicate()
        if child.stdout is not None and not child.stdout.closed:
            child.stdout.close()  # unread when the sharding test was deselected


@pytest.fixture(scope="module")
def fits(scene) -> list[FitResult]:
    """The default fit of every dot, one at a time (one compilation for all)."""
    _, problems, _, _, _ = scene
    assert jax.device_count() == 1
    return [jax.block_until_ready(solve(p)) for p in problems]


# ------------------------------------------------------------------------------ accuracy
def test_fit_recovers_the_synthetic_truth(scene, fits):
    _, _, true_paths, _, _ = scene
    for k, (res, Dt) in enumerate(zip(fits, true_paths, strict=True)):
        err = path_error(np.asarray(res.D), Dt)
        err0 = path_error(np.asarray(res.D0), Dt)
        crlb = float(res.crlb_mm)
        assert bool(res.converged), f"dot {k}: not converged in {int(res.steps)} steps"
        assert err <= CRLB_FACTOR * crlb, f"dot {k}: {err:.4f} mm > {CRLB_FACTOR} × CRLB {crlb:.4f}"
        assert err <= err0 / INITIAL_FACTOR, f"dot {k}: {err:.4f} mm vs initial {err0:.4f} mm"


def test_the_arc_is_kept_on_helical_truth(scene, fits):
    """The truth is helical (the canonical scenario): after the polynomial degrees the fit
    tries the elliptic arc and keeps it (FitResult.degree −1); its path is no worse than
    the best polynomial's (`arc=False`: the same compiled stages without the arc)."""
    _, problems, true_paths, _, _ = scene
    assert all(int(r.degree) == -1 for r in fits), [int(r.degree) for r in fits]
    err = [path_error(np.asarray(r.D), Dt) for r, Dt in zip(fits, true_paths, strict=True)]
    poly = [solve(p, plan=Plan(arc=False)) for p in problems]
    assert all(int(r.degree) >= 2 for r in poly)
    err_poly = [path_error(np.asarray(r.D), Dt) for r, Dt in zip(poly, true_paths, strict=True)]
    # Measured (seed 1): arc 0.022 / 0.012 mm, best polynomial 0.027 / 0.015 mm.
    assert np.mean(err) <= np.mean(err_poly), (err, err_poly)


def test_the_arc_stage_runs_the_polynomial_stages_compiled_fit(scene, fits):
    """The arc is a flag of the path model, not a static field (`path.PathModel.arc`): an
    arc stage and a polynomial stage on the same crops are one program (one lowering, so
    one compilation per crop size), and the arc reports itself as such (degree −1)."""
    from jaxblur.search import _as_arc

    _, problems, _, _, _ = scene
    p = fit.without_offsets(problems[0])
    stop = fit.Stopping.of(0.01)
    poly = fit.fit_stage(p, FitConfig(), stop)
    arc = _as_arc(p, poly)
    assert not bool(p.path.arc) and bool(arc.path.arc)
    lowered = [fit._stage_jit.lower(q, FitConfig(), stop) for q in (p, arc)]
    assert lowered[0].as_text() == lowered[1].as_text()
    out = fit.fit_stage(arc, FitConfig(), stop)
    assert int(out.degree) == -1 and int(poly.degree) >= 0
    # `fit_stage` ran the program kept beside the session's compile cache (jax.export,
    # `jaxblur._exported`): the same numbers as the plain jit's, to the bit.
    plain = lowered[0].compile()(p, FitConfig(), stop)
    for name in ("D", "params", "chi2", "steps"):
        np.testing.assert_array_equal(getattr(plain, name), getattr(poly, name), err_msg=name)


def test_uncertainty_is_consistent(fits):
    for res in fits:
        sd = np.asarray(res.D_sd)
        assert sd.shape == (MOMENTS, 3) and np.all(np.isfinite(sd)) and np.all(sd > 0)
        # D_sd is the square root of D_cov's diagonal, and D_cov is symmetric PSD.
        cov = np.asarray(res.D_cov)
        np.testing.assert_allclose(np.sqrt(np.diagonal(cov, axis1=1, axis2=2)), sd, rtol=1e-10)
        np.testing.assert_allclose(cov, np.swapaxes(cov, 1, 2), atol=1e-15)
        assert np.all(np.linalg.eigvalsh(cov) > -1e-12)
        # crlb_mm = mean_i E‖e_i‖ ≤ mean_i sqrt(E‖e_i‖²) = mean_i ‖sd_i‖ (Jensen), and not
        # far below it for a 3-D Gaussian (≥ ~0.8 of it); 512 Monte Carlo draws: ±5 %.
        rms = float(np.mean(np.linalg.norm(sd, axis=-1)))
        assert 0.6 * rms <= float(res.crlb_mm) <= 1.05 * rms
        # The residuals are at the noise level: the model explains the image.
        assert 0.8 <= float(res.residual_rms) / float(res.noise_sigma) <= 1.3


def test_a_stage_bounds_its_own_fit(scene, fits):
    """Every stage ends with the bound at its solution, from the Jacobian LM linearised
    there: the figures of `fit.bound` (a Jacobian pass of its own) on the stage's problem,
    the PSF held sharp or free. `Plan(psf_stage=False)` (the search's monocular and race
    fits) is the fit of `FitConfig(psf="none")` (which shares the compiled fit), bound
    included, and no better in AIC than the default (the PSF stage keeps only what lowers
    it, and runs only where it is predicted to, `SearchSettings.psf_gain`)."""
    _, problems, _, _, _ = scene
    prob = fit.without_offsets(problems[0])
    two = dataclasses.replace(prob, pin=fit.degree_pins(prob, 2))
    freed = dataclasses.replace(two, pin=fit.psf_pins(two.pin, free=True))
    for problem in (two, freed):  # the PSF held sharp (the search's stages) and free
        res = fit.fit_stage(problem, FitConfig(), fit.Stopping.of(FitConfig.stall_chi2))
        again, gain = fit.bound(problem, res)
        assert np.all(np.isfinite(np.asarray(res.D_sd))) and float(res.crlb_mm) > 0
        for name in ("D_cov", "D_sd", "V_sd", "crlb_mm"):
            np.testing.assert_allclose(
                np.asarray(getattr(res, name)), np.asarray(getattr(again, name)), rtol=1e-8
            )
        assert float(res.psf_gain) == pytest.approx(float(gain), rel=1e-6, abs=1e-6)
    bare = solve(problems[0], plan=Plan(psf_stage=False))
    sharp = solve(problems[0], FitConfig(psf="none"))
    np.testing.assert_allclose(np.asarray(bare.D), np.asarray(sharp.D), atol=1e-12, rtol=0)
    assert int(bare.steps) == int(sharp.steps) and float(bare.aic) == float(sharp.aic)
    assert float(bare.crlb_mm) == float(sharp.crlb_mm)
    assert float(fits[0].aic) <= float(bare.aic) and int(fits[0].steps) >= int(bare.steps)


def test_psf_score_predicts_the_psf_stage(scene):
    """The χ² that freeing the PSF gains, predicted from the bound's Jacobian at the fit
    held sharp (`fit.psf_score`), equals what the PSF stage then gains, to second order:
    on the scene's first dot with its crops blurred by a PSF of 0.15 px² (measured: 731
    predicted, 736 gained) and on its own crops (5.32 and 5.30). The default fit runs the
    stage only where the prediction exceeds `SearchSettings.psf_gain`."""
    _, problems, _, _, _ = scene
    prob = problems[0]
    blurred = dataclasses.replace(
        prob,
        observed=tuple(
            prob.phot0[c, 0] + psf_blur(prob.observed[c] - prob.phot0[c, 0], 0.15, PSF_RADIUS)
            for c in range(2)
        ),
    )
    gains = []
    for p in (blurred, prob):
        held = solve(p, FitConfig(psf="none"))
        freed = solve(p, FitConfig(psf="fit"))
        gain = held.psf_gain  # its stage's, as the search reads it
        gained = float(held.chi2 - freed.chi2)
        assert abs(float(gain) - gained) < 0.5 + 0.05 * gained, (float(gain), gained)
        gains.append(float(gain))
    assert gains[0] > 100.0 and gains[1] < 20.0, gains
    sharp = held  # the loop's last: the own crops' fit, held sharp
    skipped = solve(prob, search=SearchSettings(psf_gain=gains[1] + 1.0))
    assert int(skipped.steps) == int(sharp.steps) and float(skipped.aic) == float(sharp.aic)
    assert int(solve(prob, search=SearchSettings(psf_gain=gains[1] - 1.0)).steps) > int(sharp.steps)


def test_jaxopt_agrees_with_optimistix(scene):
    """jaxopt's LevenbergMarquardt (`FitConfig(solver="jaxopt")`) and optimistix's end a
    stage (degree 2, with its bound) at the same path and bound. One stage: the solver is
    the only difference between the two, and each of the other stages calls it alike."""
    _, problems, _, _, _ = scene
    one = Plan(degrees=(2,), arc=False)
    ref = solve(problems[0], plan=one)
    res = solve(problems[0], FitConfig(solver="jaxopt"), plan=one)
    assert bool(res.converged) and bool(ref.converged)
    diff = float(np.max(np.abs(np.asarray(res.D) - np.asarray(ref.D))))
    assert diff <= 1e-3, f"jaxopt and optimistix differ by {diff:.2e} mm"
    assert float(res.crlb_mm) == pytest.approx(float(ref.crlb_mm), rel=1e-3)


def test_relaxation_solves_lms_step_as_cholesky_does(scene):
    """LM's damped step by the paper's relaxation method: SSOR on the step's normal
    equations (`lineax.Normal(relax.SSOR(...))`, `FitConfig(linear_solver=)`) gives the
    path that Cholesky gives, to 1e-6 mm (one stage, degree 2: one more compilation)."""
    _, problems, _, _, _ = scene
    one = Plan(degrees=(2,), arc=False, psf_stage=False)
    chol = solve(problems[0], plan=one)
    ssor = lx.Normal(relax.SSOR(omega=1.2, max_steps=20000, rtol=1e-14))
    relaxed = solve(problems[0], FitConfig(linear_solver=ssor), plan=one)
    assert bool(relaxed.converged) and int(relaxed.steps) == int(chol.steps)
    np.testing.assert_allclose(np.asarray(relaxed.D), np.asarray(chol.D), rtol=0, atol=1e-6)


def test_non_convergence_is_reported(scene, fits):
    """A fit stopped by its step limit, the config's (compiled) or the plan's own
    (`Plan(max_steps=)`, data), says so and is not passed off as the full fit."""
    _, problems, _, _, _ = scene
    res = solve(problems[1], FitConfig(max_steps=2))
    # Every stage stopped at 2 steps, short of the full fit's; the path may well be near
    # (on this easy dot its error is the full fit's, 0.011 mm), but it says it stopped.
    assert not bool(res.converged) and int(res.steps) < int(fits[1].steps)
    # The dynamic limit, on one stage (degree 2): at most 2 steps, not converged; with a
    # limit it does not reach, the same fit as without one.
    one = Plan(degrees=(2,), arc=False, psf_stage=False)
    capped = solve(problems[1], plan=dataclasses.replace(one, max_steps=2))
    assert int(capped.steps) <= 2 and not bool(capped.converged)
    free = solve(problems[1], plan=one)
    assert bool(free.converged) and int(free.steps) > 2
    roomy = solve(problems[1], plan=dataclasses.replace(one, max_steps=99))
    assert bool(roomy.converged) and int(roomy.steps) == int(free.steps)
    np.testing.assert_array_equal(np.asarray(roomy.D), np.asarray(free.D))


def test_stall_threshold_is_data_of_the_stopping_rule(scene):
    """`Plan(stall_chi2=)` sets the threshold of the solver's stall rule (`fit.StallStop`,
    data: no recompilation): the same fit as one stage run with that `fit.Stopping`; a
    threshold above any step's gain stops at the first accepted step, one below the
    default runs longer."""
    _, problems, _, _, _ = scene
    one = Plan(degrees=(2,), arc=False, psf_stage=False)
    p = problems[1]
    default = solve(p, plan=one)
    loose = solve(p, plan=dataclasses.replace(one, stall_chi2=1e12))
    assert int(loose.steps) == 1 and bool(loose.converged)
    stage = fit.fit_stage(
        fit.without_offsets(dataclasses.replace(p, pin=fit.degree_pins(p, 2))),
        FitConfig(),
        fit.Stopping.of(1e12),
    )
    np.testing.assert_array_equal(np.asarray(stage.D), np.asarray(loose.D))
    tight = solve(p, plan=dataclasses.replace(one, stall_chi2=1e-9))
    assert int(tight.steps) > int(default.steps) > 1


def test_shot_gain_reads_the_noise_off_the_residuals(scene, fits):
    """`shot_gain` on the fit's own residuals: no gain on the scene's Gaussian noise;
    on a copy whose observation is the fitted model plus Gaussian noise of variance
    4 + g·(m − b) (a known gain, so the estimator alone is tested), g back within 4
    standard errors; nothing to tell it by where no pixel is weighted."""
    _, problems, _, _, _ = scene
    p, res = problems[0], fits[0]
    g, se = shot_gain(p, res)
    assert abs(g) < 4.0 * se < 0.02, (g, se)
    rng = np.random.default_rng(1)
    observed = []
    for c in range(2):
        crop = dataclasses.replace(p.crops[c], u0=0, v0=0)
        b, a, v = np.asarray(res.photometry[c])
        cov = mean_coverage(crop, p.target, res.r_sub, res.D_sub)
        cov = np.asarray(psf_blur(cov, v, PSF_RADIUS))  # the fit's model image, as shot_gain
        var = 4.0 + 0.05 * a * cov
        observed.append(jnp.asarray(b + a * cov + np.sqrt(var) * rng.normal(size=cov.shape)))
    noisy = dataclasses.replace(p, observed=tuple(observed))
    g, se = shot_gain(noisy, res)
    assert abs(g - 0.05) < 4.0 * se and se < 0.01, (g, se)
    blind = dataclasses.replace(p, weight=tuple(jnp.zeros_like(w) for w in p.weight))
    assert shot_gain(blind, res) == (0.0, float("inf"))


def test_monocular_fit_finds_the_view_path(scene):
    """One camera's crop alone fixes the dot's image path in that camera (the start that
    `search` builds from each view): the path projected into that camera matches the
    truth's projection, the other crop has no weight, and the depth prior holds the
    depth, which one view cannot see, near the start instead of letting it wander."""
    _, problems, true_paths, _, rig = scene
    prob, Dt = problems[0], true_paths[0]
    for c, cam in enumerate(rig.cameras):
        mono = monocular(prob, c, rig)
        assert float(np.sum(np.asarray(mono.weight[1 - c]))) == 0.0
        res = solve(mono)
        uv = np.asarray(cam.project(res.D))
        uv_true = np.asarray(cam.project(Dt))
        uv_0 = np.asarray(cam.project(res.D0))
        err = min(np.mean(np.linalg.norm(x - uv_true, axis=1)) for x in (uv, uv[::-1]))
        err0 = min(np.mean(np.linalg.norm(x - uv_true, axis=1)) for x in (uv_0, uv_0[::-1]))
        assert err < 0.1 and err < err0 / 5, (c, err, err0)
        depth = np.asarray((res.D - mono.depth_origin) @ mono.depth_axis)
        assert np.all(np.abs(depth - float(mono.depth_ref)) < 5.0), depth
    with pytest.raises(ValueError, match="camera"):
        monocular(prob, 2, rig)


def test_residual_jacobian_equals_plain_ad(scene):
    """The residuals' Jacobian that LM uses (a dense per-camera matrix assembled from the
    renderer's per-sample blocks by the image's custom_jvp in `fit`) equals plain AD of the
    whole image (`jacobian="generic"`) with respect to the parameters, for the stereo and
    a monocular problem, with both cameras' PSF at 0.3 px² (its blur of the coverage's
    columns and its own column), and so does the derivative with respect to the problem's
    data (the left crop's rays, as in the calibration sensitivities of
    experiments/gradcheck.py)."""
    _, problems, _, _, rig = scene
    rng = np.random.default_rng(0)
    for prob in (problems[0], monocular(problems[0], 1, rig)):
        z = initial_params(prob) + 0.05 * rng.standard_normal(initial_params(prob).shape)
        z = z.at[jnp.array([-4, -1])].set(3.0)  # the PSF variances, in units of 0.1 px²
        block = np.asarray(jax.jit(jax.jacfwd(residuals))(z, prob))
        plain = np.asarray(jax.jit(jax.jacfwd(lambda z, p: residuals(z, p, "generic")))(z, prob))
        assert np.abs(block).max() > 1.0  # the images do depend on the parameters
        np.testing.assert_allclose(block, plain, rtol=0, atol=1e-9 * np.abs(plain).max())

    prob = problems[0]
    z = initial_params(prob)

    def tangent_of(x):
        if jnp.issubdtype(jnp.result_type(x), jnp.inexact):
            return jnp.zeros_like(x)
        return np.zeros(jnp.shape(x), jax.dtypes.float0)

    dprob = jax.tree.map(tangent_of, prob)
    ddirs = 1e-3 * rng.standard_normal(prob.crops[0].dirs.shape)
    dprob = eqx.tree_at(lambda q: q.crops[0].dirs, dprob, jnp.asarray(ddirs))
    outs = [
        jax.jvp(lambda q, j=j: residuals(z, q, j), (prob,), (dprob,))[1]
        for j in ("block", "generic")
    ]
    assert float(jnp.abs(outs[1]).max()) > 0.1
    np.testing.assert_allclose(outs[0], outs[1], rtol=0, atol=1e-9 * float(jnp.abs(outs[1]).max()))


# ------------------------------------------------------------------------------ batches
def test_stack_problems_refuses_mismatched_shapes(scene):
    _, problems, _, _, _ = scene
    # Another substep count: the path's sub-sample basis has another shape.
    path = problems[1].path
    path = dataclasses.replace(path, sub_basis_D=path.sub_basis_D[:-1])
    other = dataclasses.replace(problems[1], path=path)
    with pytest.raises(ValueError, match="problem 1 differs"):
        stack_problems([problems[0], other])


def test_capture_problems_share_one_patch_and_stack(scene):
    # `prepare` gives every dot the same static sizes, so they share one compiled fit
    # and stack for fit_batch; a problem with another patch is refused by name.
    _, problems, _, _, _ = scene
    patches = {c.patch for p in problems for c in p.crops}
    assert len(patches) == 1, patches
    stack_problems(problems)
    crops = tuple(c.with_patch((c.patch or 48) - 4) for c in problems[1].crops)
    with pytest.raises(ValueError, match="problem 1 differs"):
        stack_problems([problems[0], dataclasses.replace(problems[1], crops=crops)])


def test_a_batch_is_padded_to_its_bucket_and_placed_alike():
    """Batches pad to `devices` × a power of two (at most log2(n) + 1 sizes for a run of n
    dots), and `placed` commits every leaf to the batch's sharding with a strong type: the
    vmapped programs are keyed by both."""
    from jaxblur.fit import batch_bucket, batch_sharding, placed, shard

    assert [batch_bucket(n) for n in range(1, 10)] == [1, 2, 4, 4, 8, 8, 8, 8, 16]
    assert [batch_bucket(n, 2) for n in (1, 2, 3, 5)] == [2, 2, 4, 8]
    assert [batch_bucket(n, 3) for n in (1, 3, 4, 7)] == [3, 3, 6, 12]
    tree = {"a": jnp.arange(3.0), "b": jnp.zeros((3, 2)) + 1}
    batch, pad = shard(tree)
    assert pad == 1 and batch["a"].shape == (4,) and float(batch["a"][3]) == 2.0
    batch, pad = shard(tree, size=5)
    assert pad == 5 and batch["b"].shape == (8, 2)
    sharding = batch_sharding()
    weak = jnp.where(jnp.arange(4) > 1, 0, 1.0)  # a Python 0 in a `where` types it weakly
    assert weak.weak_type
    out = placed({"w": weak, "n": np.arange(4), "s": "static"}, sharding)
    assert not out["w"].weak_type and out["w"].sharding == sharding
    assert out["n"].committed and out["n"].sharding == sharding and out["s"] == "static"


def test_sharded_batch_equals_single_fits(scene, fits):
    """`fit_batch(stack_problems(...))` over 2 devices gives each dot's `solve` result.

    Measured: 6e-9 mm between the vmapped batch and the single fits (the LM iterates agree
    to rounding; a vmapped while loop only freezes the finished members), and no
    difference between one and two devices.
    """
    child, out = scene[3]
    try:
        log, _ = child.communicate(timeout=420)
    except subprocess.TimeoutExpired:
        child.kill()
        raise
    assert child.returncode == 0, log
    got = np.load(out)
    assert int(got["devices"]) == 2
    assert int(got["shards"]) == 2, "the batch was not split over both devices"
    for k, one in enumerate(fits):
        np.testing.assert_allclose(got["D"][k], np.asarray(one.D), atol=1e-7, rtol=0)
        np.testing.assert_allclose(got["D_sd"][k], np.asarray(one.D_sd), rtol=1e-5)
        assert bool(got["converged"][k]) == bool(one.converged)


# ------------------------------------------------------------------------------ the benchmark
BENCH = Path(__file__).resolve().parents[1] / "experiments" / "bench_fit.py"


def test_bench_fit_quick(capsys):
    """experiments/bench_fit.py runs (small: the scene above, so its fits are compiled)."""
    spec = importlib.util.spec_from_file_location("bench_fit", BENCH)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    figures = bench.main(["--quick"])
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert json.loads(last) == json.loads(json.dumps(figures))
    for key in ("fit_s_per_target", "median_steps", "vs_scipy", "vs_generic"):
        assert figures[key] > 0, key
    assert figures["compile_s"] >= 0  # ≈ 0 here: the fits above compiled the default solve
    # The NumPy port is the same model as render's (whitened residuals at the start).
    assert figures["port_gap"] < 1e-8, "update NumpyModel in bench_fit.py to render's model"
    # Equal accuracy: every method that ran to convergence reached the noise's bound.
    errs = {
        name: m["error_mm"] for name, m in figures["methods"].items() if m.get("converged", True)
    }
    assert len(errs) >= 4 and max(errs.values()) <= 3.0 * figures["crlb_mm"], errs
