"""Detection, matching, crops and the initial path on synthetic images.

Two small renderers, independent of jaxblur's camera code: `_streak` sweeps a disk along an image
segment with the exposure integrated analytically; `_render` images a 3D disk moving along a
straight 3D segment through OpenCV's camera model (cv2.undistortPoints for the pixel rays,
ray–plane intersection per time sample), so the detector meets perspective and distortion.
"""

import json
import math

import cv2
import numpy as np
import pytest
from helpers import canonical_opencv, canonical_rig

from jaxblur.detect import (
    Crop,
    DetectionError,
    crop_window,
    detect_blobs,
    epipolar_distance,
    essential_matrix,
    find_targets,
    image_statistics,
    initial_path,
)
from jaxblur.metrics import path_error
from jaxblur.rotation import euler_to_matrix

CAL = canonical_opencv()
SIZE = (CAL["image_size"][1], CAL["image_size"][0])  # (H, W)
R_R, T_R = CAL["R"], CAL["T"]
RADIUS = 5.0
CRIT = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
# per camera: (rvec, tvec, K, dist) of the world (= left camera) → camera map
CAMS = {
    "left": (np.zeros(3), np.zeros(3), CAL["K1"], CAL["D1"]),
    "right": (cv2.Rodrigues(R_R)[0].ravel(), T_R, CAL["K2"], CAL["D2"]),
}


def _rig():
    """The canonical scenario's rig (docs/results.md), from tests/helpers.py."""
    return canonical_rig()


def _project(X, cam):
    rvec, tvec, K, dist = CAMS[cam]
    return cv2.projectPoints(np.asarray(X, float).reshape(-1, 3), rvec, tvec, K, dist)[0].reshape(
        -1, 2
    )


def _center(cam):
    rvec, tvec, _, _ = CAMS[cam]
    return -cv2.Rodrigues(rvec)[0].T @ tvec


def _triangulate(ul, ur):
    """OpenCV's DLT on undistorted points: an independent check of the pairs."""
    _, _, K1, D1 = CAMS["left"]
    _, _, K2, D2 = CAMS["right"]
    xl = cv2.undistortPoints(np.reshape(ul, (-1, 1, 2)), K1, D1, criteria=CRIT)
    xr = cv2.undistortPoints(np.reshape(ur, (-1, 1, 2)), K2, D2, criteria=CRIT)
    P1 = np.hstack([np.eye(3), np.zeros((3, 1))])
    P2 = np.hstack([R_R, T_R[:, None]])
    Xh = cv2.triangulatePoints(P1, P2, xl.reshape(-1, 2).T, xr.reshape(-1, 2).T)
    return (Xh[:3] / Xh[3]).T


def _facing_normal(P0, P1):
    mid = 0.5 * (np.asarray(P0) + np.asarray(P1))
    n = sum((mid - _center(c)) / np.linalg.norm(mid - _center(c)) for c in CAMS)
    return n / np.linalg.norm(n)


def _render(cam, paths, bg=20.0, fg=200.0, n_time=96, ss=4, img=None):
    """bg + (fg − bg) · coverage of 3D disks (radius RADIUS) moving along (P0, P1[, normal])."""
    rvec, tvec, K, dist = CAMS[cam]
    Rm = cv2.Rodrigues(rvec)[0]
    C = -Rm.T @ tvec
    img = np.full(SIZE, bg, float) if img is None else img
    t = (np.arange(n_time) + 0.5) / n_time
    for path in paths:
        P0, P1 = np.asarray(path[0], float), np.asarray(path[1], float)
        n = np.asarray(path[2], float) if len(path) > 2 else _facing_normal(P0, P1)
        Ds = P0 + t[:, None] * (P1 - P0)
        uv = _project(Ds, cam)
        depth = (Ds @ Rm.T + tvec)[:, 2]
        rho = K[0, 0] * RADIUS / depth.min() * 1.3 + 3
        u0 = max(int(math.floor(uv[:, 0].min() - rho)), 0)
        v0 = max(int(math.floor(uv[:, 1].min() - rho)), 0)
        u1 = min(int(math.ceil(uv[:, 0].max() + rho)), SIZE[1] - 1)
        v1 = min(int(math.ceil(uv[:, 1].max() + rho)), SIZE[0] - 1)
        w, h = u1 - u0 + 1, v1 - v0 + 1
        if w <= 0 or h <= 0:
            continue  # entirely outside the image
        gu = u0 - 0.5 + (np.arange(w * ss) + 0.5) / ss
        gv = v0 - 0.5 + (np.arange(h * ss) + 0.5) / ss
        uu, vv = np.meshgrid(gu, gv)
        pts = np.stack([uu.ravel(), vv.ravel()], -1)[:, None, :]
        xn = cv2.undistortPoints(pts, K, dist, criteria=CRIT)[:, 0]
        d = np.concatenate([xn, np.ones((xn.shape[0], 1))], 1) @ Rm  # world ray directions
        nd = d @ n
        cov = np.zeros(d.shape[0])
        for D in Ds:
            s = (n @ (D - C)) / nd
            X = C + s[:, None] * d
            cov += np.sum((X - D) ** 2, axis=1) <= RADIUS**2
        cov = (cov / n_time).reshape(h, ss, w, ss).mean(axis=(1, 3))
        img[v0 : v1 + 1, u0 : u1 + 1] += (fg - bg) * cov
    return img


def _noisy(img, sigma, seed, top=255):
    rng = np.random.default_rng(seed)
    return np.clip(np.round(img + rng.normal(0.0, sigma, img.shape)), 0, top).astype(np.uint8)


def _streak(shape, a, b, radius, bg=20.0, fg=200.0, ss=4):
    """A disk swept from a to b ((u, v) px) with the exposure integrated in closed form:
    a subsample p is covered for the t ∈ [0, 1] where |p − a − t(b − a)| ≤ radius."""
    H, W = shape
    v, u = np.mgrid[0 : H * ss, 0 : W * ss]
    p = np.stack([(u + 0.5) / ss - 0.5, (v + 0.5) / ss - 0.5], -1)
    a, b = np.asarray(a, float), np.asarray(b, float)
    ab, q = b - a, p - a
    A, B, C = ab @ ab, -2 * q @ ab, np.sum(q * q, -1) - radius**2
    if A == 0:
        cov = (C <= 0).astype(float)
    else:
        disc = B * B - 4 * A * C
        sq = np.sqrt(np.maximum(disc, 0))
        t1, t2 = (-B - sq) / (2 * A), (-B + sq) / (2 * A)
        cov = np.where(disc > 0, np.clip(t2, 0, 1) - np.clip(t1, 0, 1), 0.0)
    return bg + (fg - bg) * cov.reshape(H, ss, W, ss).mean(axis=(1, 3))


def _ends_error(found, a, b):
    """Largest end-point error (px), whichever way round the ends were found."""
    e1 = max(np.linalg.norm(found[0] - a), np.linalg.norm(found[1] - b))
    e2 = max(np.linalg.norm(found[0] - b), np.linalg.norm(found[1] - a))
    return min(e1, e2)


# --------------------------------------------------------------------------- single image


@pytest.mark.parametrize("a, b", [((80, 60), (80, 60)), ((70, 55), (90, 62)), ((60, 80), (75, 40))])
def test_streak_moments(a, b):
    a, b = np.array(a, float), np.array(b, float)
    img = _noisy(_streak((130, 160), a, b, 12.5), 2.0, seed=0)
    (blob,) = detect_blobs(img)
    mid = 0.5 * (a + b)
    assert np.linalg.norm(blob.centroid - mid) < 0.3
    assert _ends_error(blob.ends, a, b) < 1.0
    # abs 1.5: at σ = 2 noise alone gives a static dot L ≈ 1 px (L = √(12 Δvar) is steep at 0)
    assert blob.length == pytest.approx(np.linalg.norm(b - a), abs=1.5)
    assert blob.radius_px == pytest.approx(12.5, abs=0.3)
    if np.linalg.norm(b - a) > 0:
        axis = (b - a) / np.linalg.norm(b - a)
        assert abs(blob.axis @ axis) > 0.999
    assert blob.axis[0] >= 0
    assert blob.background == pytest.approx(20.0, abs=0.6)
    assert blob.noise_sigma == pytest.approx(2.0, rel=0.2)
    assert not blob.touches_border and not blob.saturated
    # the centre of the streak is covered for 2ρ/L of the exposure (all of it when L ≤ 2ρ)
    expected = 180.0 * min(1.0, 25.0 / max(np.linalg.norm(b - a), 1e-9))
    assert blob.contrast == pytest.approx(expected, abs=8.0)
    assert blob.peak == pytest.approx(20.0 + blob.contrast, abs=1.0)


def test_dark_polarity():
    a, b = np.array([60.0, 50.0]), np.array([95.0, 70.0])
    img = _noisy(_streak((120, 160), a, b, 10.0, bg=200.0, fg=20.0), 2.0, seed=1)
    (blob,) = detect_blobs(img, "dark")
    assert np.linalg.norm(blob.centroid - 0.5 * (a + b)) < 0.3
    assert _ends_error(blob.ends, a, b) < 1.0
    assert blob.polarity == "dark"
    assert blob.contrast == pytest.approx(180.0 * 20.0 / np.linalg.norm(b - a), abs=8.0)
    assert blob.peak == pytest.approx(200.0 - blob.contrast, abs=1.0)
    assert detect_blobs(img, "bright") == []
    with pytest.raises(ValueError, match="polarity"):
        detect_blobs(img, "grey")


def _median_statistics(f):
    # The definition, by NumPy's sorts: the median level and 1.4826 MAD / √2 of the
    # horizontal differences.
    f = np.asarray(f, dtype=np.float64)
    d = np.diff(f, axis=1).ravel()
    mad = np.median(np.abs(d - np.median(d))) if d.size else 0.0
    return float(np.median(f)), 1.4826 * float(mad) / math.sqrt(2.0)


@pytest.mark.parametrize("top", [1, 255, 4095, 65535])
def test_image_statistics_equal_numpys_medians(top):
    """Integer gray levels take histograms, others NumPy's medians: the same numbers to
    the bit, odd and even pixel counts, one column, negative levels, fractions."""
    rng = np.random.default_rng(top)
    for trial in range(200):
        H, W = (int(x) for x in rng.integers(1, 24, 2))
        f = rng.integers(0, top + 1, (H, W)).astype(np.float64)
        if trial % 3 == 1:
            f = np.round(rng.normal(20.0, 2.0, (H, W))) - 30.0
        if trial % 5 == 2:
            f = f + 0.5  # not integers
        assert image_statistics(f) == _median_statistics(f), (top, trial)
    img = _noisy(np.full((120, 160), 20.0), 2.0, seed=1)  # uint8
    got = image_statistics(img)
    assert got == _median_statistics(img)
    assert got[0] == 20.0 and abs(got[1] - 2.0) < 0.2


def test_noise_only_has_no_blobs():
    img = _noisy(np.full((200, 300), 20.0), 2.0, seed=2)
    assert detect_blobs(img) == []


def test_several_blobs_and_tiny_rejected():
    img = _streak((120, 200), (40, 40), (60, 50), 8.0)
    img += _streak((120, 200), (150, 80), (150, 80), 10.0) - 20.0
    img[100, 10] = 255.0  # a hot pixel
    blobs = detect_blobs(img)
    assert len(blobs) == 2
    assert blobs[0].mass > blobs[1].mass  # sorted by mass
    assert {round(float(b.centroid[0])) for b in blobs} == {50, 150}


def test_border_flag_and_clipped_crop():
    img = _streak((100, 150), (3, 50), (25, 55), 10.0)  # part of the streak outside column 0
    img += _streak((100, 150), (90, 50), (110, 45), 10.0) - 20.0
    blobs = sorted(detect_blobs(img), key=lambda b: b.centroid[0])
    assert [b.touches_border for b in blobs] == [True, False]
    crop = crop_window(blobs[0], img.shape)
    assert crop.u0 == 0 and crop.clipped
    inner = crop_window(blobs[1], img.shape, margin_px=6)
    assert not inner.clipped
    # The crop holds the streak (ends ± radius) with the margin on every side.
    r = blobs[1].radius_px
    assert inner.u0 <= blobs[1].ends[:, 0].min() - r - 6 + 1
    assert inner.u0 + inner.width - 1 >= blobs[1].ends[:, 0].max() + r + 6 - 1
    assert inner.v0 <= blobs[1].ends[:, 1].min() - r - 6 + 1
    sub = img[inner.slices]
    assert sub.shape == (inner.height, inner.width)
    # the crop's rim is background
    rim = np.concatenate([sub[0], sub[-1], sub[:, 0], sub[:, -1]])
    assert np.all(np.abs(rim - 20.0) < 1e-9)


def test_saturation_and_bit_depth():
    img = _streak((100, 120), (50, 50), (70, 52), 9.0, bg=200.0, fg=5000.0)
    img16 = np.clip(np.round(img), 0, 4095).astype(np.uint16)  # a 12-bit camera
    (blob,) = detect_blobs(img16, bit_depth=12)
    assert blob.saturated and blob.peak == 4095
    (blob16,) = detect_blobs(img16)  # the dtype says 16 bits: not saturated
    assert not blob16.saturated
    unclipped = np.clip(np.round(_streak((100, 120), (50, 50), (70, 52), 9.0)), 0, 255)
    (blob8,) = detect_blobs(unclipped.astype(np.uint8))
    assert not blob8.saturated
    (blobf,) = detect_blobs(np.minimum(_streak((100, 120), (50, 50), (70, 52), 9.0, fg=300), 255))
    assert blobf.saturated  # float image: 8 bits inferred


def test_crop_type():
    c = Crop(10, 20, 30, 40)
    assert c.offset == (10, 20) and not c.clipped
    assert c.slices == (slice(20, 60), slice(10, 40))
    u0, v0, w, h, clipped = c
    assert (u0, v0, w, h) == (10, 20, 30, 40)


# --------------------------------------------------------------------------- stereo

# Three dots at about 1 m, at distinct heights (epipolar lines are nearly horizontal), with
# 3–30 px of blur in different directions, one moving in depth.
PATHS = [
    ((-80.0, -90.0, 1000.0), (-70.0, -85.0, 1000.0)),
    ((30.0, 10.0, 980.0), (33.0, 4.0, 990.0)),
    ((120.0, 100.0, 1030.0), (121.0, 100.5, 1020.0)),
]


@pytest.fixture(scope="module")
def stereo_images():
    left = _noisy(_render("left", PATHS), 2.0, seed=10)
    right = _noisy(_render("right", PATHS), 2.0, seed=11)
    return left, right


def test_essential_matrix_and_epipolar_distance():
    rig = _rig()
    E = essential_matrix(rig)
    rng = np.random.default_rng(4)
    X = rng.uniform([-200, -150, 800], [200, 150, 1400], size=(10, 3))
    ul, ur = _project(X, "left"), _project(X, "right")
    xl = cv2.undistortPoints(ul[:, None], CAL["K1"], CAL["D1"], criteria=CRIT)[:, 0]
    xr = cv2.undistortPoints(ur[:, None], CAL["K2"], CAL["D2"], criteria=CRIT)[:, 0]
    hl = np.concatenate([xl, np.ones((10, 1))], 1)
    hr = np.concatenate([xr, np.ones((10, 1))], 1)
    np.testing.assert_allclose(np.einsum("ni,ij,nj->n", hr, E, hl), 0.0, atol=1e-12)
    D = epipolar_distance(rig, ul, ur)
    assert np.all(np.diag(D) < 1e-6)
    # Moving the right point 3 px off its epipolar line (near the centre, where the
    # distortion's local scale is ~1) gives ≈ 3 px in both images.
    Xc = np.array([[0.0, 0.0, 1000.0]])
    ul0, ur0 = _project(Xc, "left"), _project(Xc, "right")
    d = epipolar_distance(rig, ul0, ur0 + [0.0, 3.0])[0, 0]
    assert d == pytest.approx(3.0, rel=0.1)


def test_matching_three_dots(stereo_images):
    rig = _rig()
    left, right = stereo_images
    res = find_targets(rig, left, right, RADIUS, names=("left.png", "right.png"))
    assert len(res.targets) == 3 and res.skipped == []
    found = []
    for tg in res.targets:
        assert tg.flags == () and tg.epipolar_px < 1.0
        assert tg.size_ratio == pytest.approx(1.0, abs=0.1)
        X = _triangulate(tg.left.centroid, tg.right.centroid)[0]
        err = [np.linalg.norm(X - 0.5 * (np.array(p[0]) + p[1])) for p in PATHS]
        assert min(err) < 1.0  # the right pair: a wrong one is off by tens of mm
        found.append(int(np.argmin(err)))
        for cam, blob in (("left", tg.left), ("right", tg.right)):
            crop = tg.crop_left if cam == "left" else tg.crop_right
            u, v = blob.centroid
            assert crop.u0 < u < crop.u0 + crop.width and crop.v0 < v < crop.v0 + crop.height
    assert sorted(found) == [0, 1, 2]  # each dot matched once


def test_streak_ends_in_stereo_images(stereo_images):
    left, right = stereo_images
    for cam, img in (("left", left), ("right", right)):
        blobs = detect_blobs(img)
        assert len(blobs) == 3
        for P0, P1 in PATHS:
            a, b = _project([P0, P1], cam)
            blob = min(blobs, key=lambda bl: np.linalg.norm(bl.centroid - 0.5 * (a + b)))
            assert np.linalg.norm(blob.centroid - 0.5 * (a + b)) < 0.3
            assert _ends_error(blob.ends, a, b) < 1.0


def test_no_dot_error():
    rig = _rig()
    blank = _noisy(np.full(SIZE, 20.0), 2.0, seed=5)
    dot = _noisy(_render("right", PATHS[:1]), 2.0, seed=6)
    with pytest.raises(DetectionError, match=r"no bright dot found in left\.png"):
        find_targets(rig, blank, dot, RADIUS, names=("left.png", "right.png"))
    with pytest.raises(DetectionError, match=r"no dark dot found in right\.png"):
        find_targets(rig, 255 - dot, 255 - blank, RADIUS, "dark", names=("l", "right.png"))


def test_no_match_error_and_unmatched_skipped(stereo_images):
    rig = _rig()
    left, right = stereo_images
    only_left = _noisy(_render("left", [((0.0, -200.0, 1000.0), (5.0, -200.0, 1000.0))]), 2, 7)
    with pytest.raises(DetectionError, match="epipolar"):
        find_targets(rig, only_left, right, RADIUS)
    # A fourth dot seen only in the left image is reported, the three others match.
    left4 = np.maximum(left, only_left)
    res = find_targets(rig, left4, right, RADIUS, names=("left.png", "right.png"))
    assert len(res.targets) == 3
    assert len(res.skipped) == 1 and "left.png has no match" in res.skipped[0].reason
    assert res.skipped[0].left is not None


def test_dark_stereo_and_border_flag():
    rig = _rig()
    # dot 0 runs off the top of the left image; dot 1 is whole
    paths = [((-100.0, -215.0, 1000.0), (-90.0, -210.0, 1000.0)), PATHS[1]]
    left = _noisy(_render("left", paths, bg=200.0, fg=20.0), 2.0, seed=8)
    right = _noisy(_render("right", paths, bg=200.0, fg=20.0), 2.0, seed=9)
    res = find_targets(rig, left, right, RADIUS, "dark")
    assert len(res.targets) == 2
    by_border = sorted(res.targets, key=lambda t: t.touches_border)
    assert not by_border[0].touches_border and by_border[0].flags == ()
    assert by_border[1].touches_border and "touches_border" in by_border[1].flags
    assert by_border[1].crop_left.v0 == 0


def test_hints(stereo_images):
    rig = _rig()
    left, right = stereo_images
    hints = []
    for k in (2, 0):  # out of order, and near one end of the streak (a person clicked there)
        P0, P1 = PATHS[k]
        hints.append(
            {
                "left_px": (_project(P0, "left")[0] + 3).tolist(),
                "right_px": (_project(P1, "right")[0] - 2).tolist(),
            }
        )
    hints.append({"left_px": [1800.0, 100.0], "right_px": [1800.0, 100.0]})  # nothing there
    res = find_targets(rig, left, right, RADIUS, hints=hints)
    assert [t.hint for t in res.targets] == [0, 1]
    for t, k in zip(res.targets, (2, 0), strict=True):
        a, b = _project(PATHS[k], "left")
        assert np.linalg.norm(t.left.centroid - 0.5 * (a + b)) < 0.5
    assert len(res.skipped) == 1 and res.skipped[0].hint == 2
    assert "no dot within" in res.skipped[0].reason
    with pytest.raises(DetectionError, match="no hinted target"):
        find_targets(rig, left, right, RADIUS, hints=hints[2:])
    with pytest.raises(ValueError, match="hint 0"):
        find_targets(rig, left, right, RADIUS, hints=[{"left": [1, 2]}])


@pytest.mark.parametrize(
    "P0, P1",
    [
        ((20.0, -30.0, 1000.0), (28.0, -25.0, 995.0)),  # oblique: the epipolar check pairs
        ((-40.0, 40.0, 1000.0), (-30.0, 40.0, 1000.0)),  # along the epipolar lines: depth pairs
        ((60.0, 20.0, 990.0), (60.0, 30.0, 1010.0)),  # vertical, moving in depth
    ],
)
def test_initial_path(P0, P1):
    rig = _rig()
    P0, P1 = np.array(P0), np.array(P1)
    left = _noisy(_render("left", [(P0, P1)]), 2.0, seed=12)
    right = _noisy(_render("right", [(P0, P1)]), 2.0, seed=13)
    (tg,) = find_targets(rig, left, right, RADIUS).targets
    N = 16
    r, D = initial_path(rig, tg.left, tg.right, N)
    assert r.shape == (N, 3) and D.shape == (N, 3)
    t = (np.arange(1, N + 1) - 0.5) / N
    true = P0 + t[:, None] * (P1 - P0)
    err = path_error(D, true)
    assert err < 1.0, err
    # ends (t = 0, 1) from the sampled moments
    step = (D[-1] - D[0]) / (N - 1)
    ends = np.stack([D[0] - 0.5 * step, D[-1] + 0.5 * step])
    assert _ends_error(ends, P0, P1) < 1.0
    # orientation: rz = 0 and the normal along the mean viewing direction
    np.testing.assert_allclose(r[:, 2], 0.0)
    normal = np.asarray(euler_to_matrix(r[0]))[:, 2]
    assert normal @ _facing_normal(P0, P1) > 1 - 1e-6
    with pytest.raises(ValueError, match="moments"):
        initial_path(rig, tg.left, tg.right, 0)


def test_a_curved_streak_whose_ends_do_not_triangulate_starts_at_the_centres_depth(tmp_path):
    """A 270° helical arc of 30 px (the canonical capture of seed 10): its ends, from the
    streak's principal axis, lie ~8 px off each other's epipolar lines in either pairing,
    and both pairings triangulate behind the cameras (depths −3.6e14 and −2.7e17 mm). The
    start is then the left streak's ends at the blob centres' depth, not an error (it was:
    the whole capture failed). From it `jaxblur fit` fits the dot to 0.020 mm (bound
    0.026)."""
    from jaxblur import synth
    from jaxblur.detect import PAIRING_DEPTH_FACTOR, depths, triangulate_np
    from jaxblur.io import load_capture

    synth.synthesize(tmp_path / "cap", seed=10, blur_px=30.0, n_targets=1)
    cap = load_capture(tmp_path / "cap")
    (tg,) = find_targets(cap.rig, cap.left, cap.right, cap.radius_mm, cap.polarity).targets
    centre = triangulate_np(cap.rig, tg.left.centroid, tg.right.centroid)
    z = float(depths(cap.rig, centre)[0][0])
    for right_ends in (tg.right.ends, tg.right.ends[::-1]):  # the fallback is what is tested
        ends_z = depths(cap.rig, triangulate_np(cap.rig, tg.left.ends, right_ends))[0]
        assert not np.all((ends_z > z / PAIRING_DEPTH_FACTOR) & (ends_z < z * PAIRING_DEPTH_FACTOR))
    r, D = initial_path(cap.rig, tg.left, tg.right, 16)
    np.testing.assert_allclose(np.asarray(cap.rig.left.depth(D)), z, rtol=1e-9)
    # On the left rays of the streak's ends (to the undistortion's 1e-4 px): the left image
    # of the start is the streak's axis.
    uv = np.asarray(cap.rig.left.project(D[[0, -1]]))
    step = (uv[1] - uv[0]) / 15
    np.testing.assert_allclose(
        np.stack([uv[0] - step / 2, uv[1] + step / 2]), tg.left.ends, atol=1e-3
    )
    truth = json.loads((tmp_path / "cap" / "truth.json").read_text())["targets"][0]
    truth = np.array([m["D_mm"] for m in truth["moments"]])
    assert path_error(D, truth) < 10.0  # a start: within the streak's extent (7.9 mm)
