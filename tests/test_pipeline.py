"""Capture folder → `fit_capture` → result.json: the output contract, atomic writing, and the
inputs that must not be fitted silently (dots cut by the border, saturated pixels, no dot).

One small canonical capture (the same scene as test_fit.py: two dots, 6 px of blur, 8
moments, so the compiled fit is shared within a session) is fitted once; a second one with
the same dots saturated and a third dot cut by the image border is fitted once more.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys
import textwrap
import warnings

import cv2
import jax
import numpy as np
import pytest

import jaxblur
from jaxblur import pipeline, prepare, synth
from jaxblur.detect import DetectionError
from jaxblur.fit import FitConfig
from jaxblur.io import load_capture, write_capture, write_result
from jaxblur.metrics import path_error
from jaxblur.pipeline import Settings, fit_capture
from jaxblur.prepare import monocular, prepare_capture, prepare_problem
from jaxblur.render import DotTarget
from jaxblur.result import result_dict
from jaxblur.search import SearchSettings, fit_dots, loop_starts, one_by_one, solve

SEED, BLUR, MOMENTS, N_TARGETS = 1, 6.0, 8, 2
CRLB_FACTOR = 3.0  # see test_fit.py: measured 1.2–1.3× on this scene


def _true_paths(truth: dict) -> list[np.ndarray]:
    return [np.array([m["D_mm"] for m in t["moments"]]) for t in truth["targets"]]


def _nearest_error(D: np.ndarray, truths: list[np.ndarray]) -> float:
    """Path error against the nearest true path (detection order need not be synthesis order)."""
    return min(path_error(D, Dt) for Dt in truths)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """(folder, truth, capture, fitted, skipped, result.json path) of one fitted capture."""
    tmp = tmp_path_factory.mktemp("pipeline")
    folder = tmp / "cap"
    truth = synth.synthesize(folder, seed=SEED, blur_px=BLUR, moments=MOMENTS, n_targets=N_TARGETS)
    capture = load_capture(folder)
    fitted, skipped = fit_capture(capture)
    out = tmp / "out" / "result.json"
    write_result(out, result_dict(capture, fitted, skipped))
    return folder, truth, capture, fitted, skipped, out


# ---------------------------------------------------------------------------- the contract
def test_result_json_follows_the_contract(run):
    folder, _, _, _, _, out = run
    res = json.loads(out.read_text())
    assert {"jaxblur_version", "capture", "moments", "targets", "skipped"} <= set(res)
    assert res["jaxblur_version"] == jaxblur.__version__
    assert res["capture"] == str(folder)
    assert res["moments"] == MOMENTS
    assert res["skipped"] == []
    assert [t["id"] for t in res["targets"]] == list(range(N_TARGETS))
    t_i = (np.arange(1, MOMENTS + 1) - 0.5) / MOMENTS
    for tg in res["targets"]:
        assert {
            "id",
            "left_px",
            "right_px",
            "converged",
            "steps",
            "residual_rms",
            "noise_sigma",
            "moments",
            "initial_moments",
        } <= set(tg)
        assert len(tg["left_px"]) == 2 and len(tg["right_px"]) == 2
        assert tg["converged"] is True
        assert tg["quality"] == "good" and tg["warnings"] == [], tg["warnings"]
        assert isinstance(tg["steps"], int) and tg["steps"] > 0
        assert tg["path_model"] == "arc" or tg["path_model"] in {"poly2", "poly4", "poly6"}
        assert tg["noise_sigma"] > 0 and tg["residual_rms"] > 0
        assert len(tg["psf_var_px2"]) == 2 and all(abs(v) < 0.05 for v in tg["psf_var_px2"])
        for key, fields in (
            ("moments", {"t", "D_mm", "r_rad", "D_sd_mm"}),
            ("initial_moments", {"t", "D_mm", "r_rad"}),
        ):
            ms = tg[key]
            assert len(ms) == MOMENTS
            assert all(set(m) >= fields for m in ms)
            np.testing.assert_allclose([m["t"] for m in ms], t_i, rtol=0, atol=1e-15)
            for f in fields - {"t"}:
                a = np.array([m[f] for m in ms], dtype=float)
                assert a.shape == (MOMENTS, 3) and np.all(np.isfinite(a)), (key, f)
        sd = np.array([m["D_sd_mm"] for m in tg["moments"]])
        assert np.all(sd > 0)
        # Depth is the weakest direction of a stereo pair 1 m away with a 300 mm baseline.
        assert np.all(sd[:, 2] > sd[:, 0])


def test_result_json_paths_match_the_truth(run):
    _, truth, _, _, _, out = run
    truths = _true_paths(truth)
    for tg in json.loads(out.read_text())["targets"]:
        D = np.array([m["D_mm"] for m in tg["moments"]])
        D0 = np.array([m["D_mm"] for m in tg["initial_moments"]])
        err = _nearest_error(D, truths)
        assert err <= CRLB_FACTOR * tg["crlb_mm"], (err, tg["crlb_mm"])
        assert err <= _nearest_error(D0, truths) / 5.0


# ---------------------------------------------------------------------------- atomic writes
def test_write_result_leaves_no_temporary_file(run, tmp_path):
    _, _, capture, fitted, skipped, _ = run
    path = tmp_path / "result.json"
    write_result(path, result_dict(capture, fitted, skipped))
    write_result(path, result_dict(capture, fitted[:1], skipped))  # replaces
    assert [p.name for p in tmp_path.iterdir()] == ["result.json"]
    assert len(json.loads(path.read_text())["targets"]) == 1


@pytest.mark.parametrize("fail", ["fsync", "replace"])
def test_a_failed_write_keeps_the_old_result(run, tmp_path, monkeypatch, fail):
    _, _, capture, fitted, skipped, _ = run
    path = tmp_path / "result.json"
    write_result(path, result_dict(capture, fitted[:1], skipped))
    before = path.read_bytes()

    def boom(*args, **kwargs):
        raise OSError(f"simulated failure in os.{fail}")

    # After the temporary file is written (fsync) or just before it replaces the old one.
    monkeypatch.setattr(os, fail, boom)
    with pytest.raises(OSError, match="simulated"):
        write_result(path, result_dict(capture, fitted, skipped))
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["result.json"]


# ---------------------------------------------------------------------------- hard inputs
BORDER_DOT_MM = (120.0, -213.0, 1000.0)  # its image crosses the top border of both images
SATURATING_CONTRAST = 300.0  # dot at 320 gray levels: clipped to 255 in its core


@pytest.fixture(scope="module")
def hard(run, tmp_path_factory):
    """The same two dots, saturated, plus a static dot cut by the top image border."""
    _, truth, _, _, _, _ = run
    rig = synth.canonical_rig(SEED)
    paths = [synth.HelicalPath.from_dict(t["path"]) for t in truth["targets"]]
    paths.append(synth.HelicalPath.static(BORDER_DOT_MM))
    left, right = synth.render_capture(rig, paths, seed=SEED, contrast=SATURATING_CONTRAST)
    folder = tmp_path_factory.mktemp("hard") / "cap"
    write_capture(
        folder,
        rig,
        left,
        right,
        {"target": {"kind": "dot", "radius_mm": 5.0, "polarity": "bright"}, "moments": MOMENTS},
    )
    capture = load_capture(folder)
    # One start a dot (the four-start default is exercised by `run`): these tests are about
    # what is masked and skipped, not which basin the fit finds.
    with pytest.warns(UserWarning, match="touches the image border: skipped"):
        fitted, skipped = fit_capture(capture, Settings(search=SearchSettings(starts="ends")))
    return truth, capture, fitted, skipped


def test_border_dot_is_skipped_and_listed(hard):
    _, capture, fitted, skipped = hard
    assert len(fitted) == N_TARGETS
    assert [s["reason"] for s in skipped] == ["touches_border"]
    u, v = skipped[0]["left_px"]
    assert v < 15.0, "the skipped dot is the one at the top border"
    res = result_dict(capture, fitted, skipped)
    assert res["skipped"] == skipped and len(res["targets"]) == N_TARGETS


def test_saturated_pixels_are_masked(hard):
    _, capture, fitted, _ = hard
    for f in fitted:
        assert "saturated" in f.target.flags
        (u0, v0, w, h), _ = f.boxes
        crop = capture.left[v0 : v0 + h, u0 : u0 + w]
        problem = prepare_problem(
            capture.rig,
            (capture.left, capture.right),
            f.boxes,
            DotTarget(capture.radius_mm),
            np.asarray(f.result.r0),
            np.asarray(f.result.D0),
            FitConfig(),
            levels=(0.0, 255.0),
        )
        weight = np.asarray(problem.weight[0])
        clipped = crop >= 255
        assert clipped.sum() >= 20, "the scene must saturate for this test to mean anything"
        assert np.all(weight[clipped] == 0.0)
        assert np.all(weight[~clipped] > 0.0)


def test_saturated_dots_are_still_fitted(hard):
    truth, _, fitted, _ = hard
    truths = _true_paths(truth)
    for f in fitted:
        assert "saturated" in {w["code"] for w in f.warnings}
        err = _nearest_error(np.asarray(f.result.D), truths)
        assert bool(f.result.converged)
        assert err <= CRLB_FACTOR * float(f.result.crlb_mm), (err, float(f.result.crlb_mm))
        # The clipped core carries no information, so the bound is looser than unclipped.
        assert float(f.result.residual_rms) <= 1.3 * float(f.result.noise_sigma)


def test_starts_are_named_strategies():
    with pytest.raises(ValueError, match="starts=4"):
        SearchSettings(starts=4)
    with pytest.raises(ValueError, match="starts='stereo'"):
        SearchSettings(starts="stereo")


def test_shot_noise_is_found_and_weighted(run):
    """Signal-dependent noise (shot noise, variance 0.2 × the signal: σ ≈ 6 at the dot's
    peak against 2 on the background). Fitted at the background's σ (gain=None), the
    residuals sit above the noise and the fit warns that its D_sd is optimistic; with the
    gain given, or estimated from those residuals (the default "auto"), each pixel is
    weighted by its own noise: the residuals are at the noise again (no warning: the suite
    turns warnings into errors) and the bound, now on the true noise, is wider than the
    one that assumed σ everywhere. On Gaussian noise (the fixture) "auto" keeps σ."""
    _, truth, capture, fitted, _, _ = run
    assert all(f.gain is None for f in fitted)  # the fixture's default fit: no gain found
    misfit = Settings().misfit_rms
    assert all(float(f.result.residual_rms) <= misfit * float(f.result.noise_sigma) for f in fitted)
    rng = np.random.default_rng(0)

    def shot(img):
        signal = np.clip(img - 20.0, 0.0, None)
        return np.clip(np.round(img + rng.normal(size=img.shape) * np.sqrt(0.2 * signal)), 0, 255)

    noisy = dataclasses.replace(capture, left=shot(capture.left), right=shot(capture.right))
    with pytest.warns(UserWarning, match=r"residual RMS .*× the background noise σ"):
        blind, _ = fit_capture(noisy, Settings(gain=None))
    # Measured: bounds 1.3× and 1.95× the blind ones; errors 0.053 / 0.059 mm blind,
    # 0.029 / 0.042 mm with the gain given.
    for gain in (0.2, "auto"):
        aware, _ = fit_capture(noisy, Settings(gain=gain))
        for a, b in zip(aware, blind, strict=True):
            assert a.gain == pytest.approx(0.2, rel=0.25), a.gain
            assert float(a.result.residual_rms) <= 1.05 * float(a.result.noise_sigma)
            assert float(a.result.crlb_mm) > 1.2 * float(b.result.crlb_mm)
            err = _nearest_error(np.asarray(a.result.D), _true_paths(truth))
            assert err <= 2.0 * float(a.result.crlb_mm), (gain, err, float(a.result.crlb_mm))
    for bad in (-1.0, "bogus"):
        with pytest.raises(ValueError, match=f"gain={bad!r}"):
            fit_capture(noisy, Settings(gain=bad))


def test_the_optics_blur_is_found_and_fitted(run, tmp_path):
    """The fixture's dots (a sharp lens) fit PSF variances near 0 px². The same scene
    seen through optics that blur it (a Gaussian of σ = 0.7 px: 0.49 px²): the fit finds
    both cameras' variances, its residuals are at the noise and its paths near the
    truth; held sharp (`FitConfig(psf="none")`), the paths are far off and neither dot is
    "good": the misfit reads as a shot-noise gain (0.020), but it leaves the dots' plateaus
    at the background's noise (0.15 of the variance that gain adds there), so the gain is
    not used (weighted by it, one dot would come out "good", 0.75 mm off against a bound of
    0.04 mm) and both leave their streaks unexplained. Measured: 0.50–0.53 px², errors
    0.027 / 0.017 mm."""
    _, _, _, fitted, _, _ = run
    for f in fitted:
        assert np.all(np.abs(np.asarray(f.result.photometry)[:, 2]) < 0.05), f.result.photometry
    folder = tmp_path / "psf"
    truth = synth.synthesize(
        folder, seed=SEED, blur_px=BLUR, moments=MOMENTS, n_targets=N_TARGETS, psf_sigma_px=0.7
    )
    capture = load_capture(folder)
    blurred, _ = fit_capture(capture)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # held sharp, a fit may not converge: not the point
        sharp, _ = fit_capture(capture, Settings(fit=FitConfig(psf="none")))
    assert len(blurred) == len(sharp) == N_TARGETS
    for f, g in zip(blurred, sharp, strict=True):
        v = np.asarray(f.result.photometry)[:, 2]
        assert np.all(np.abs(v - 0.49) < 0.12), v
        assert np.all(np.abs(np.asarray(g.result.photometry)[:, 2]) < 1e-4)  # held (pinned)
        assert float(f.result.residual_rms) <= 1.05 * float(f.result.noise_sigma)
        err = _nearest_error(np.asarray(f.result.D), _true_paths(truth))
        assert err <= 2.0 * float(f.result.crlb_mm), (err, float(f.result.crlb_mm))
        assert _nearest_error(np.asarray(g.result.D), _true_paths(truth)) > 4.0 * err
        assert g.quality == "suspect", (g.quality, g.warnings)
        assert g.gain is None  # fitted at the background's σ alone


def test_a_path_that_moves_with_the_noise_model_is_suspect(run):
    """A dot whose path moved by more than `Settings.gain_shift_bounds` × its bound when
    refitted with the auto gain is "suspect" ("gain_shift", naming the gain and the
    shift); within it, or never refitted, it keeps its verdict."""
    _, _, capture, fitted, _, _ = run
    prep = prepare_capture(capture)
    f, problem = fitted[0], prep.problems[0]
    assert f.quality == "good" and f.gain_shift_mm is None
    bound = float(f.result.crlb_mm)
    for shift, quality in ((0.5 * bound, "good"), (10.0 * bound, "suspect")):
        moved = dataclasses.replace(f, gain=0.02, gain_shift_mm=shift)
        verdict, notes = pipeline._verdict(prep, moved, problem, Settings())
        assert verdict == quality, notes
        said = [w["message"] for w in notes if w["code"] == "gain_shift"]
        assert len(said) == (quality == "suspect")
        if said:
            assert "0.02" in said[0] and "10.0× crlb_mm" in said[0], said


def test_workers_must_be_positive():
    with pytest.raises(ValueError, match="workers=0"):
        SearchSettings(workers=0)


def test_starts_in_threads_fit_as_one_after_another(run):
    """A dot's starts raced in two threads (whatever `default_workers()` is here) give
    the same fit, bit for bit, as one after another: the threads share compiled
    functions, never state."""
    _, _, capture, _, _, _ = run
    prep = prepare_capture(capture)
    run_fits = one_by_one(FitConfig(), SearchSettings())
    (one,) = fit_dots(prep, [0], run_fits, SearchSettings(workers=1))
    (two,) = fit_dots(prep, [0], run_fits, SearchSettings(workers=2))
    for a, b in zip(jax.tree.leaves(one), jax.tree.leaves(two), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_crops_of_either_direction_share_one_size():
    """A capture's common crop is square where its sides differ by at most
    `SQUARE_CROP_RATIO`, so that a streak running the other way (64 × 48 against 48 × 64,
    10 px dots of two seeds) compiles nothing new; a long streak keeps its shape."""
    assert prepare.crop_size([49], [44]) == prepare.crop_size([44], [52]) == (64, 64)
    assert prepare.crop_size([42, 41], [44, 42]) == (48, 48)
    assert prepare.crop_size([200], [40]) == (208, 48)


def test_a_still_dot_gets_the_sub_samples_of_a_short_streak(run):
    """`problem_sizes` gives at least `MIN_SUBSTEPS` sub-samples a moment (a dot that does
    not move needs 1, a 3 px streak 1 or 2: one compilation serves both), unless the
    configuration names a count."""
    _, _, capture, fitted, _, _ = run
    still = np.repeat(np.asarray(fitted[0].result.D)[:1], MOMENTS, axis=0)
    target = DotTarget(capture.radius_mm, capture.polarity)
    assert prepare.problem_sizes(capture.rig, target, [still]).substeps == prepare.MIN_SUBSTEPS
    one = prepare.problem_sizes(capture.rig, target, [still], FitConfig(substeps=1))
    assert one.substeps == 1


def test_every_start_shares_one_compiled_fit(run):
    """The problems of a dot's starts (the streak-end one, its constant-depth variant,
    each view's monocular fit, a stereo problem built from a path) have the same pytree
    and the same leaf types, weak typing included: what keys jit's cache, so one
    compilation of the fit serves them all. A weakly typed scalar in one of them (a
    Python float through `jnp.asarray`) once cost a second compilation, ~6 s a process."""
    _, _, capture, _, _, _ = run
    prep = prepare_capture(capture)
    p = prep.problems[0]

    def key(q):
        return jax.tree.structure(q), [jax.typeof(x) for x in jax.tree.leaves(q)]

    others = {
        "depth": prep.alternative(0),
        "left view": monocular(p, 0, capture.rig),
        "right view": monocular(p, 1, capture.rig),
        "from a path": prep.problem_for(0, np.asarray(p.r0), np.asarray(p.D0) + 1.0),
    }
    for name, q in others.items():
        assert key(q) == key(p), name


def test_a_dot_without_a_start_is_skipped_and_listed(run, monkeypatch):
    """A dot whose straight start cannot be built (`detect.initial_path` raises) is
    skipped with a warning naming it and listed; the capture's other dot is prepared."""
    _, _, capture, _, _, _ = run
    real = prepare.initial_path
    calls = []

    def second_fails(rig, left, right, *args, **kw):
        calls.append(left.centroid)
        if len(calls) == 2:
            raise DetectionError("the blob centres triangulate behind a camera")
        return real(rig, left, right, *args, **kw)

    monkeypatch.setattr(prepare, "initial_path", second_fails)
    with pytest.warns(UserWarning, match="no initial path"):
        prep = prepare_capture(capture)
    assert len(prep.targets) == 1 and len(prep.problems) == 1
    np.testing.assert_array_equal(prep.targets[0].left.centroid, calls[0])  # the first dot
    (entry,) = [s for s in prep.skipped if s["reason"] == "no_initial_path"]
    np.testing.assert_allclose(entry["left_px"], np.round(calls[1], 1))
    assert "behind a camera" in entry["detail"]


def test_no_dot_found_names_the_image(run, tmp_path):
    folder = tmp_path / "blank"
    shutil.copytree(run[0], folder)
    rng = np.random.default_rng(0)
    blank = np.clip(np.rint(20.0 + 2.0 * rng.standard_normal((1080, 1920))), 0, 255)
    cv2.imwrite(str(folder / "left.png"), blank.astype(np.uint8))
    with pytest.raises(DetectionError, match=r"no bright dot found in .*left\.png"):
        fit_capture(load_capture(folder))


def test_a_preparation_of_another_capture_is_refused(run):
    """`fit_capture(prepared=)` (a sequence reads its next frame ahead, `prepared_for`)
    fits only a preparation of the capture it is given, the same object."""
    folder, _, capture, _, _, _ = run
    prep = pipeline.prepared_for(capture, Settings())
    assert prep.capture is capture and len(prep.problems) == N_TARGETS
    with pytest.raises(ValueError, match="prepared=.*another capture"):
        fit_capture(load_capture(folder), prepared=prep)


def _race_log(prep, sabotage: bool):
    """`fit_dots` on dot 0 with `solve`, logging the problems each race fit started from;
    with `sabotage`, the race fits of every start but the two stereo ones are reported at
    10 σ (as if the view starts had all gone astray)."""
    raced = []
    stereo = {id(prep.problems[0]), id(prep.alternative(0))}

    def run(ps, plan, best=None):
        best = [None] * len(ps) if best is None else best
        out = [solve(p, plan=plan, best=b) for p, b in zip(ps, best, strict=True)]
        # A race fit: the lowest degree, stereo (a monocular fit has its depth prior).
        race = plan.degrees == (2,) and plan.arc is False
        if race and float(ps[0].depth_weight) == 0.0:
            raced.extend(ps)
            if sabotage and id(ps[0]) not in stereo:
                out = [dataclasses.replace(r, residual_rms=10.0 * r.noise_sigma) for r in out]
        return out

    (res,) = fit_dots(prep, [0], run)
    return res, raced, stereo


# What the race's threads run besides the LM stage, two at once (`search._race`): each
# dot's problem from another start (`PreparedCapture.problem_for`). Prints "done" when
# both threads have finished.
_THREADS = textwrap.dedent(
    """
    import sys, threading
    import numpy as np
    import jaxblur
    from jaxblur.io import load_capture
    from jaxblur.prepare import prepare_capture

    jaxblur.enable_compile_cache()
    prep = prepare_capture(load_capture(sys.argv[1]))
    r0, D0 = prep.inits[0]

    def work(seed):
        rng = np.random.default_rng(seed)
        for _ in range(150):
            np.asarray(prep.problem_for(0, r0 + 1e-3 * rng.normal(size=r0.shape), D0).cD0)

    threads = [threading.Thread(target=work, args=(s,)) for s in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    print("done")
    """
)


def test_two_threads_build_problems_at_once(tmp_path):
    """Two threads that build a dot's problems at once, as the race's do, both finish.
    XLA:CPU can wait forever when two threads run programs that nest a batch of LAPACK
    solves (docs/design/threads.md: `path.fit_coefficients` jitted whole, whose arc fit
    solves a batch of least-squares problems, stopped both threads within ~100 calls on
    16 moments, 2 cores): a change that puts such a program in the race's way fails here
    instead of hanging a user's fit. 16 moments, so that the path model has the arc."""
    synth.synthesize(tmp_path / "cap", seed=0, blur_px=10.0, n_targets=1)
    try:
        out = subprocess.run(
            [sys.executable, "-c", _THREADS, str(tmp_path / "cap")],
            capture_output=True,
            text=True,
            timeout=240,
        )
    except subprocess.TimeoutExpired:
        pytest.fail("two threads building problems were still waiting after 240 s")
    assert out.returncode == 0 and out.stdout.strip() == "done", out.stderr[-2000:]


def test_stereo_starts_are_raced_only_when_no_view_start_fits(run):
    """Default starts: the view starts (each view's, and the paired one where a view sees
    the dot obliquely); the streak-end and constant-depth starts join the race only for a
    dot whose view starts all fit badly (`SearchSettings.fallback_rms`)."""
    _, _, capture, _, _, _ = run
    prep = prepare_capture(capture)
    res, raced, stereo = _race_log(prep, sabotage=False)
    assert len(raced) >= 2 and not stereo & {id(p) for p in raced}
    res_bad, raced_bad, _ = _race_log(prep, sabotage=True)
    assert stereo <= {id(p) for p in raced_bad}
    # Still one finished fit with its uncertainty (the kept fit's, whichever start won).
    assert bool(res_bad.converged) and np.isfinite(float(res_bad.crlb_mm))
    assert np.isfinite(float(res.crlb_mm))


def test_view_starts_find_the_basin_a_straight_start_misses(tmp_path):
    """A 3 px streak of a tilted dot (seed 4): the streak-end start alone ends in a wrong
    minimum (measured: 0.61 mm off, residual RMS 3.08 against σ = 2, yet "converged"); the
    default monocular-view starts find the right one (measured with all four starts: 0.053
    mm, 1.06× the Cramér–Rao prediction, RMS 2.01). Held: within 2× the bound and
    residuals at the noise level."""
    truth = synth.synthesize(tmp_path / "cap", seed=4, blur_px=3.0, n_targets=1)
    capture = load_capture(tmp_path / "cap")
    fitted, _ = fit_capture(capture)
    (f,) = fitted
    err = path_error(np.asarray(f.result.D), _true_paths(truth)[0])
    assert bool(f.result.converged)
    assert err <= 2.0 * float(f.result.crlb_mm), (err, float(f.result.crlb_mm))
    assert float(f.result.residual_rms) <= 1.1 * float(f.result.noise_sigma)


def test_loop_starts_sweep_the_paths_ellipse():
    """`loop_starts` of a path that sweeps an ellipse once (16 moments, uniform, tilted in
    3D) give back that ellipse: with 16 phases, every start visits exactly the path's own
    points (the same centre, axes and spread, read from its principal axes), in one sense
    or the other."""
    t = np.asarray(jaxblur.render.moment_times(16))
    u1 = np.array([0.6, 0.8, 0.0])
    u2 = np.array([0.0, 0.0, 1.0])
    phi = 2.0 * np.pi * t
    D = np.array([10.0, -5.0, 1000.0]) + 3.0 * np.cos(phi)[:, None] * u1
    D = D + 1.2 * np.sin(phi)[:, None] * u2
    starts = loop_starts(D, phases=16)
    assert len(starts) == 16
    for S in starts:
        dist = np.linalg.norm(S[:, None, :] - D[None, :, :], axis=-1)
        assert dist.min(axis=1).max() < 1e-9
        # Moment after moment round the loop: the path's points in cyclic order.
        hops = set(np.diff(dist.argmin(axis=1)) % 16)
        assert hops in ({1}, {15}), hops
    assert not np.allclose(starts[0], starts[1])


def test_ids_are_stable_and_a_hints_id_names_its_dot(run, hard, tmp_path):
    """Without hints a dot's id is its place in the detection order, counted before any dot
    is skipped: the skipped border dot keeps its own, and the fitted dots' and the skipped
    one's ids are the three dots' 0, 1, 2. A hint's "id" (any string or number) is its
    dot's id."""
    _, _, fitted, skipped = hard
    assert sorted([f.id for f in fitted] + [s["id"] for s in skipped]) == [0, 1, 2]
    folder, _, capture, fitted, _, _ = run
    copy = tmp_path / "hinted"
    shutil.copytree(folder, copy)
    cj = json.loads((copy / "capture.json").read_text())
    names = ["A3", 7]
    cj["targets"] = [
        {
            "id": name,
            "left_px": f.target.left.centroid.tolist(),
            "right_px": f.target.right.centroid.tolist(),
        }
        for name, f in zip(names, fitted, strict=True)
    ]
    (copy / "capture.json").write_text(json.dumps(cj))
    prep = prepare_capture(load_capture(copy))
    assert prep.ids == names
    cj["targets"][1]["id"] = "A3"
    (copy / "capture.json").write_text(json.dumps(cj))
    with pytest.raises(ValueError, match=r"targets\[1\]\.id"):
        load_capture(copy)
