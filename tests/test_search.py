"""The search on oblique dots: the two attitudes a circle's image allows (`mirrored_tilt`),
checked against OpenCV's ellipse fit of the projected rim, and a dot seen 60° from face on
that only the pairing of the views' attitudes recovers; a folded path that its places in
order along the streak unfold; a pair of dots whose streaks touch is never returned as one
dot."""

from __future__ import annotations

import cv2
import jax.numpy as jnp
import numpy as np
import pytest

from jaxblur import synth
from jaxblur.diagnostics import view_angles_deg
from jaxblur.io import load_capture
from jaxblur.metrics import path_error
from jaxblur.pipeline import Settings, fit_capture
from jaxblur.prepare import prepare_capture
from jaxblur.rotation import euler_to_matrix, normal_to_euler
from jaxblur.search import (
    Plan,
    Rival,
    SearchSettings,
    _closer,
    mirrored_tilt,
    one_by_one,
    search_dots,
    solve,
    unfold_dots,
    unfolded_start,
)

RADIUS_MM = 5.0


def _ellipse(camera, r, D) -> tuple[np.ndarray, np.ndarray, float]:
    """OpenCV's ellipse through the projected rim of a 5 mm circle at pose (r, D):
    centre (px), sorted axes (px) and the major axis' angle (degrees, mod 180)."""
    phi = np.linspace(0.0, 2.0 * np.pi, 720, endpoint=False)
    rim = RADIUS_MM * np.stack([np.cos(phi), np.sin(phi), np.zeros_like(phi)], axis=1)
    X = np.asarray(D) + rim @ np.asarray(euler_to_matrix(r)).T
    uv = np.asarray(camera.project(X), dtype=np.float32)
    (cu, cv_), (a, b), angle = cv2.fitEllipse(uv)
    if a < b:  # OpenCV's first axis need not be the major one
        a, b, angle = b, a, angle + 90.0
    return np.array([cu, cv_]), np.array([a, b]), angle % 180.0


@pytest.mark.parametrize("theta_deg", [30.0, 55.0, 70.0])
def test_the_mirrored_tilt_draws_the_same_ellipse(theta_deg):
    """A circle seen θ from face-on and its tilt mirrored about the line of sight image as
    the same ellipse (OpenCV's fit of the projected rim: centre, axes and orientation
    within 0.05 px and 0.2°; weak perspective is exact to ~ρ/z ≈ 0.5 %), and
    `mirrored_tilt` reports θ; the same normal turned 90° about the line of sight draws
    another ellipse (so the comparison can fail)."""
    camera = synth.canonical_rig(0).left
    D = np.array([60.0, -40.0, 1000.0])
    v = (D - np.asarray(camera.center)) / np.linalg.norm(D - np.asarray(camera.center))
    a = np.cross(v, [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(v, a)
    t = np.radians(theta_deg)

    def tilt(psi):
        n = np.cos(t) * v + np.sin(t) * (np.cos(psi) * a + np.sin(psi) * b)
        return np.asarray(normal_to_euler(n))

    r = tilt(0.7)
    mirrored, angle = mirrored_tilt(np.tile(r, (8, 1)), np.tile(D, (8, 1)), camera.center)
    assert angle == pytest.approx(theta_deg, abs=1e-9)
    n0 = np.asarray(euler_to_matrix(r))[:, 2]
    n1 = np.asarray(euler_to_matrix(mirrored[4]))[:, 2]
    # Another plane (the normals 2θ apart as lines), at the same angle to the sight.
    assert abs(n0 @ n1) == pytest.approx(abs(np.cos(2.0 * t)), abs=1e-12)
    assert abs(n1 @ v) == pytest.approx(np.cos(t), abs=1e-12)
    c0, ax0, ang0 = _ellipse(camera, r, D)
    c1, ax1, ang1 = _ellipse(camera, mirrored[4], D)
    np.testing.assert_allclose(c1, c0, atol=0.05)
    np.testing.assert_allclose(ax1, ax0, atol=0.05)
    assert min(abs(ang1 - ang0), 180.0 - abs(ang1 - ang0)) < 0.2
    _, ax2, ang2 = _ellipse(camera, tilt(0.7 + np.pi / 2), D)
    assert min(abs(ang2 - ang0), 180.0 - abs(ang2 - ang0)) > 20.0


# A dot 60° from face on as the rig sees it (54° from the left camera's line of sight, 67°
# from the right's), on a helical arc: the left view's monocular fit ends at the mirrored
# plane, and a search without the pairing folds the path (docs/design/search.md).
OBLIQUE_CENTRE_MM = (266.90145751033594, 110.22557698907576, 981.8146600615374)
OBLIQUE_ARC = {
    "axis": (0.2729806805560048, -0.7548144548445554, -0.5964366578278845),
    "e1": (-0.9547979220409656, -0.13675334361245664, -0.2639307694776563),
    "radius_mm": 2.429284109801725,
    "phase_rad": 3.5328193511135773,
    "span_rad": 2.0422308307759978,
    "pitch_mm": 0.24676274235566412,
    "drift_mm": (0.0, 0.0, -0.37515593251605384),
}
OBLIQUE_AZIMUTH_RAD = 0.6809412564547146


def _oblique_shape(rng):
    f = lambda x: jnp.asarray(x, jnp.float64)  # noqa: E731
    return synth.ObliquePath(
        centre_mm=f(np.zeros(3)),
        eye_mm=f(synth.RIG_EYE_MM),
        arc=synth.HelicalPath(np.zeros(3), **OBLIQUE_ARC),
        theta_rad=f(np.radians(60.0)),
        azimuth_rad=f(OBLIQUE_AZIMUTH_RAD),
        turn_rad=f(np.zeros(3)),
    )


def test_the_paired_planes_recover_an_oblique_dot_a_single_plane_misses(tmp_path):
    """The 60° dot above (8 moments, 10 px): with the two planes of each view paired
    across the views (the default), the path is within 2× its bound (measured 0.012 mm,
    0.7×); with one plane a view (`twofold_deg` = 90: no pairing, no mirrored starts, no
    rivals) the same search ends many bounds off (measured 0.86 mm, 12.6×)."""
    truth = synth.synthesize(
        tmp_path / "cap",
        seed=0,
        blur_px=10.0,
        moments=8,
        n_targets=1,
        draw_shape=_oblique_shape,
        place=lambda rng, rig: np.asarray(OBLIQUE_CENTRE_MM),
    )
    true_D = np.array([m["D_mm"] for m in truth["targets"][0]["moments"]])
    prep = prepare_capture(load_capture(tmp_path / "cap"))
    angles = []
    errors = {}
    for name, search in (
        ("single", SearchSettings(twofold_deg=90.0, rival_misfit=np.inf)),
        ("paired", SearchSettings()),
    ):
        (res,) = search_dots(prep, [0], one_by_one(prep.config, search), search)
        r = res.result
        errors[name] = path_error(np.asarray(r.D), true_D) / float(r.crlb_mm)
        angles.append(view_angles_deg(prep.capture.rig, r))
    assert min(angles[1]) > 50.0 and max(angles[1]) > 65.0, angles
    assert errors["paired"] <= 2.0, errors
    assert errors["single"] >= 5.0, errors


def test_unfolded_start_orders_a_zigzag_along_its_axis():
    """A straight path never doubles back (ratio 1); visited out and back in a zigzag, the
    same places travel 15 steps where in order along the axis they travel 8, and
    `unfolded_start` returns them in that order (either sense)."""
    t = np.linspace(0.0, 1.0, 9)
    line = np.stack([3.0 * t, -2.0 * t, 5.0 + 0.5 * t], axis=1)
    start, ratio = unfolded_start(line)
    assert ratio == pytest.approx(1.0)
    zigzag = line[[0, 2, 4, 6, 8, 7, 5, 3, 1]]
    start, ratio = unfolded_start(zigzag)
    assert ratio == pytest.approx(15.0 / 8.0)
    assert np.allclose(start, line) or np.allclose(start, line[::-1])


@pytest.mark.parametrize("n", [8, 16])
@pytest.mark.parametrize("span_deg", [90.0, 180.0, 270.0, 330.0])
def test_an_arc_is_not_folded_however_far_it_turns(n, span_deg):
    """An arc of more than 180° turns back along its principal axis (a marker on a disc
    spinning fast), but it is no fold: its places in order along the axis jump between
    its two sides, a longer path (ratio ≤ 1, below `fold_ratio`: no refit). The same arc's
    places visited out and back are a fold (ratio ≈ 2)."""
    phi = np.radians(np.linspace(0.0, span_deg, n))
    arc = np.stack([20.0 * np.cos(phi), 20.0 * np.sin(phi), 1000.0 + 0.0 * phi], axis=1)
    _, ratio = unfolded_start(arc)
    assert ratio <= 1.0 + 1e-12
    if span_deg <= 180.0:
        zigzag = arc[np.r_[np.arange(0, n, 2), np.arange(n - 1, 0, -2)]]
        assert unfolded_start(zigzag)[1] > 1.8 > SearchSettings().fold_ratio


def test_a_folded_fit_is_unfolded_by_its_places_in_order(tmp_path):
    """The SMP image of one camera is the mean of its moments' images in any order: a fit
    started from the true places visited out and back (a zigzag) stays in that folded basin
    (measured, 8 moments, 10 px, seed 0: degree 6, 1.28 mm off, 22× its bound, AIC 1135
    above the unfolded fit; 16 moments, seeds 0 and 1: 1.30 and 2.12 mm); from the same
    fit's places in order along the streak (`unfold_dots`, the stage of `search_dots` for a
    path that doubles back by more than `fold_ratio`) it ends within 2× its bound (measured
    0.019 mm, 0.98×), the folded fit its rival."""
    truth = synth.synthesize(tmp_path / "cap", seed=0, blur_px=10.0, moments=8, n_targets=1)
    true_D = np.array([m["D_mm"] for m in truth["targets"][0]["moments"]])
    prep = prepare_capture(load_capture(tmp_path / "cap"))
    n = len(true_D)
    zigzag = true_D[np.r_[np.arange(0, n, 2), np.arange(n - 1, 0, -2)]]
    tilt = np.repeat(np.asarray(prep.inits[0][0]).mean(0, keepdims=True), n, 0)
    folded = solve(prep.problem_for(0, tilt, zigzag), prep.config, Plan())
    start, ratio = unfolded_start(np.asarray(folded.D))
    assert ratio > SearchSettings().fold_ratio
    assert path_error(np.asarray(folded.D), true_D) > 5.0 * float(folded.crlb_mm)
    search = SearchSettings()
    (unfolded,), rivals = unfold_dots(prep, [0], one_by_one(prep.config, search), [folded], search)
    assert float(unfolded.aic) < float(folded.aic) - 10.0
    assert path_error(np.asarray(unfolded.D), true_D) <= 2.0 * float(unfolded.crlb_mm)
    # The folded fit is the unfolded one's rival, far behind in AIC: not a doubt.
    assert rivals[0].aic_gap == pytest.approx(float(folded.aic) - float(unfolded.aic))
    assert rivals[0].shift_mm > 0.5


def test_of_two_rivals_the_nearer_in_aic_to_the_same_kept_fit_is_reported():
    """A dot both unfolded and raced from the other starts has two fits it did not keep;
    its rival is the nearer in AIC while both are measured from the same kept fit (a close
    fold far away must still make the dot suspect), and the race's where the race replaced
    the kept fit (the replaced fit is then its rival)."""
    near, far = Rival(aic_gap=4.0, shift_mm=1.0), Rival(aic_gap=40.0, shift_mm=0.01)
    assert _closer(far, near, same_kept=True) is near
    assert _closer(near, far, same_kept=True) is near
    assert _closer(far, near, same_kept=False) is far
    assert _closer(None, near, same_kept=True) is near
    assert _closer(far, None, same_kept=True) is far
    assert _closer(None, None, same_kept=True) is None


def test_a_touching_pair_is_never_returned_as_one_dot(tmp_path):
    """Two 5 mm dots 12 mm apart on one part, moving together, whose streaks touch (8
    moments, 10 px; `synth.synthesize(pair_mm=)`): detected as one blob, the pair is
    skipped as "touching" (measured: two maxima of its light 2.3–2.4 dot radii apart with
    a 35 % dip between, in each camera, that the one-dot fit, 6.9 mm off its nearer dot,
    does not explain), and no fitted dot is nearer to the pair's mean path than to either
    dot's."""
    truth = synth.synthesize(tmp_path / "cap", seed=0, blur_px=10.0, moments=8, pair_mm=12.0)
    paths = [np.array([m["D_mm"] for m in t["moments"]]) for t in truth["targets"]]
    assert len(paths) == 2
    # The verdict reads the crops and the kept fit, whichever search found it: the
    # streak-end start alone, without rivals, loops or capture-level refits, is enough.
    search = SearchSettings(starts="ends", rival_misfit=np.inf, loop_misfit=np.inf)
    settings = Settings(search=search, gain=None, psf_search_var=np.inf)
    with pytest.warns(UserWarning, match="touch"):
        fitted, skipped = fit_capture(load_capture(tmp_path / "cap"), settings)
    mean_path = 0.5 * (paths[0] + paths[1])
    for f in fitted:
        D = np.asarray(f.result.D)
        assert min(path_error(D, p) for p in paths) < path_error(D, mean_path), f.id
    assert "touching" in {s["reason"] for s in skipped}, skipped
