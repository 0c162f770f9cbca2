"""Tests of jaxblur.synth: the canonical rig, the paths, the high-fidelity renderer (against
analytic areas and against the fit's own model), noise, quantisation, the capture folder and
its truth, determinism and the `jaxblur synth` command; the conditions off the canonical
scenario (path families, the wide lens off the image centre, 12-bit files, touching pairs)
by their geometry and their files, without fitting.

Full 1920×1080 captures are written a few times only (module fixtures); everything that can
be checked on one crop is checked on one crop. One crop shape (48×48) is reused where
possible: compilation dominates on CPU.
"""

import json
import math

import cv2
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxblur import cli, io, synth
from jaxblur.render import DotTarget, Photometry, make_ray_grid, mean_coverage, render_smp
from jaxblur.rotation import euler_to_matrix

SEED = 7
BLUR = 10.0

# The references are jitted: op by op, they cost ~10 s of dispatch on a 2-core machine.
_make_ray_grid = jax.jit(
    make_ray_grid, static_argnums=(1, 2, 3, 4), static_argnames=("supersample",)
)


@jax.jit
def _hard_reference(crop, r, D):
    return mean_coverage(crop, DotTarget(synth.RADIUS_MM), r, D, edge="hard")


@jax.jit
def _fit_model(crop, r, D):
    return render_smp(crop, DotTarget(synth.RADIUS_MM), Photometry(0.0, 180.0), r, D)


@pytest.fixture(scope="module")
def rig():
    return synth.canonical_rig(SEED)


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    """One canonical capture with two dots and hints, written once."""
    folder = tmp_path_factory.mktemp("synth") / "cap"
    truth = synth.synthesize(folder, seed=SEED, blur_px=BLUR, n_targets=2, hints=True)
    return folder, truth


# ---------------------------------------------------------------------------------- the rig
def test_canonical_rig_geometry():
    rig = synth.canonical_rig()
    # The right camera's centre is 300 mm to the right of the left one, in the left frame.
    np.testing.assert_allclose(np.asarray(rig.right.center), [300.0, 0.0, 0.0], atol=1e-12)
    # Its optical axis is turned 12° about Y toward the left camera's axis (−x).
    axis = np.asarray(rig.right.R).T @ np.array([0.0, 0.0, 1.0])
    np.testing.assert_allclose(axis, [-math.sin(math.radians(12)), 0, math.cos(math.radians(12))])
    # cv2.stereoCalibrate's convention: X_right = R X_left + T.
    X = np.array([40.0, -30.0, 1000.0])
    R, T = rig.relative_pose()
    np.testing.assert_allclose(R @ X + T, np.asarray(rig.right.world_to_camera(X)), atol=1e-9)
    # A point ≈ 1 m in front, between the two axes, is seen well inside both images.
    for uv in rig.project(jnp.array([40.0, 0.0, 1000.0])):
        assert 200 < float(uv[0]) < 1720 and 200 < float(uv[1]) < 880
    K, dist, _, _ = rig.left.to_opencv()
    assert K[0, 0] == 2500.0 and abs(K[0, 2] - 959.5) < 5 and abs(K[1, 2] - 539.5) < 5
    np.testing.assert_allclose(dist, [-0.12, 0.05, 1e-4, 1e-4, 0.0])
    assert rig.image_size == (1920, 1080)


def test_canonical_rig_jitter():
    nominal = synth.canonical_rig()
    a, b = synth.canonical_rig(1), synth.canonical_rig(2)
    for cam, ref in ((a.left, nominal.left), (a.right, nominal.right)):
        ratio = np.concatenate([np.asarray(cam.K).ravel()[[0, 2, 4, 5]], np.asarray(cam.dist)[:4]])
        ratio = ratio / np.concatenate(
            [np.asarray(ref.K).ravel()[[0, 2, 4, 5]], np.asarray(ref.dist)[:4]]
        )
        assert np.all(np.abs(ratio - 1) <= 0.01) and np.any(ratio != 1)
    assert float(a.left.fx) != float(b.left.fx)
    assert float(synth.canonical_rig(1).left.fx) == float(a.left.fx)
    np.testing.assert_allclose(np.asarray(a.right.center), [300.0, 0.0, 0.0], atol=1e-12)


# ---------------------------------------------------------------------------------- paths
@pytest.mark.parametrize("blur", [0.0, 3.0, 30.0])
def test_random_path_blur_and_moments(rig, blur):
    tr = synth.random_path(np.random.default_rng(3), 16, blur, rig)
    assert tr.blur_px == pytest.approx(blur, abs=1e-6)
    np.testing.assert_allclose(np.asarray(tr.t), (np.arange(16) + 0.5) / 16)
    r, D = tr.path.pose(tr.t)
    np.testing.assert_array_equal(np.asarray(r), np.asarray(tr.r))
    np.testing.assert_array_equal(np.asarray(D), np.asarray(tr.D))
    assert 900 < float(tr.D[:, 2].mean()) < 1100
    assert np.all(np.asarray(tr.r[:, 2]) == 0.0)  # the invisible spin is not used
    size = rig.image_size
    for cam in rig.cameras:
        u0, v0, u1, v1 = synth.path_bbox(cam, tr.path)
        assert u0 > 40 and v0 > 40 and u1 < size[0] - 40 and v1 < size[1] - 40


def test_random_paths_do_not_overlap(rig):
    paths = synth.random_paths(np.random.default_rng(0), 16, [5.0, 20.0, 30.0], rig, n_targets=3)
    assert [round(p.blur_px, 6) for p in paths] == [5.0, 20.0, 30.0]
    for cam in rig.cameras:
        boxes = [synth.path_bbox(cam, p.path) for p in paths]
        for i in range(3):
            for j in range(i):
                a, b = boxes[i], boxes[j]
                assert a[2] < b[0] or b[2] < a[0] or a[3] < b[1] or b[3] < a[1]


def test_path_dict_round_trip(rig):
    tr = synth.random_path(np.random.default_rng(4), 8, 12.0, rig)
    back = synth.HelicalPath.from_dict(json.loads(json.dumps(tr.path.to_dict())))
    t = np.linspace(0, 1, 11)
    for x, y in zip(back.pose(t), tr.path.pose(t), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=1e-12)


# ---------------------------------------------------------------------------------- renderer
def _crop_of(rig, tr):
    return synth.crop_box(synth.path_bbox(rig.left, tr.path), rig.image_size)


def test_kernel_is_renders_hard_edge(rig):
    """The fast elementwise kernel is render.mean_coverage(edge="hard"), to rounding."""
    tr = synth.random_path(np.random.default_rng(1), 16, 6.0, rig)
    u0, v0, w, h = _crop_of(rig, tr)
    hifi = synth.render_path_crop(rig.left, tr.path, u0, v0, w, h, time_samples=8, supersample=3)
    crop = _make_ray_grid(rig.left, u0, v0, w, h, supersample=3)
    r, D = tr.path.pose((jnp.arange(8) + 0.5) / 8)
    ref = _hard_reference(crop, r, D)
    np.testing.assert_allclose(np.asarray(hifi), np.asarray(ref), atol=1e-12)


def _ellipse_area_px(camera, r, D, radius):
    """Exact area (px²) of the pinhole image of the dot: the conic of the circle mapped
    through the plane homography, area = π |det M| / det(M₂₂)^{3/2}."""
    H = np.asarray(camera.plane_homography(euler_to_matrix(jnp.asarray(r)), D))
    Hi = np.linalg.inv(H)
    M = Hi.T @ np.diag([1.0, 1.0, -(radius**2)]) @ Hi
    return math.pi * abs(np.linalg.det(M)) / np.linalg.det(M[:2, :2]) ** 1.5


def test_static_dot_area_matches_the_projected_ellipse(rig):
    # A tilted dot on the principal axis: there the distortion is the identity to second
    # order, so the image is the pinhole ellipse.
    cam = rig.left
    r = np.array([0.35, -0.25, 0.1])
    D = np.array([0.0, 0.0, 1000.0])
    path = synth.HelicalPath.static(D, r)
    u0, v0, w, h = synth.crop_box(synth.path_bbox(cam, path), rig.image_size)
    cov = np.asarray(synth.render_path_crop(cam, path, u0, v0, w, h))
    expected = _ellipse_area_px(cam, r, D, synth.RADIUS_MM)
    assert 400 < expected < 480  # ≈ π 12.5² · cos(tilt)
    assert cov.sum() == pytest.approx(expected, rel=2e-3)
    # The quantised image (no noise): bright gray levels above background / contrast.
    img = synth.add_noise(20.0 + 180.0 * cov, np.random.default_rng(0), noise_sigma=0.0)
    assert (img.astype(float) - 20.0).sum() / 180.0 == pytest.approx(expected, rel=3e-3)


def test_high_fidelity_render_is_close_to_but_not_the_fit_model(rig):
    """The independence check: synth's images agree with the fit's model (render_smp with
    its defaults, from the 16 moments) to ≤ 0.5 % of the contrast (RMS over the crop),
    but are not the same images."""
    tr = synth.random_path(np.random.default_rng(5), 16, BLUR, rig)
    u0, v0, w, h = _crop_of(rig, tr)
    hifi = 180.0 * np.asarray(synth.render_path_crop(rig.left, tr.path, u0, v0, w, h))
    fast = _fit_model(_make_ray_grid(rig.left, u0, v0, w, h), tr.r, tr.D)
    d = hifi - np.asarray(fast)
    rms = float(np.sqrt(np.mean(d**2)))
    assert rms <= 0.005 * 180.0
    assert float(np.abs(d).max()) > 1e-3 * 180.0  # a different renderer, not a copy
    assert abs(hifi.sum() - float(fast.sum())) < 0.005 * hifi.sum()


def _feret(points):
    """Largest distance between two of the points (through their convex hull)."""
    hull = cv2.convexHull(np.asarray(points, np.float32)).reshape(-1, 2).astype(float)
    return float(np.sqrt(np.max(np.sum((hull[:, None] - hull[None]) ** 2, axis=-1))))


@pytest.mark.parametrize("blur", [BLUR, 25.0])
def test_blur_is_achieved_in_the_image(rig, blur):
    """Measured on the rendered image, not on the truth's own bookkeeping."""
    tr = synth.random_path(np.random.default_rng(11), 16, blur, rig)
    assert tr.blur_px == pytest.approx(blur, abs=1e-6)
    u0, v0, w, h = _crop_of(rig, tr)
    cov = np.asarray(synth.render_path_crop(rig.left, tr.path, u0, v0, w, h))
    vs, us = np.nonzero(cov > 0)
    support = _feret(np.stack([us + u0, vs + v0], axis=-1))
    # 1. The streak covers exactly the union of the dot's true images over the exposure
    # (its rim projected at 513 times): the centres of partly covered pixels reach up to
    # about a pixel beyond it, never short of it.
    t = np.linspace(0.0, 1.0, 513)
    a = np.linspace(0.0, 2.0 * np.pi, 128, endpoint=False)
    r, D = tr.path.pose(t)
    rim = synth.RADIUS_MM * np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], axis=-1)
    X = jnp.einsum("tij,kj->tki", euler_to_matrix(r), rim) + D[:, None, :]
    rim_extent = _feret(np.asarray(rig.left.project(X)).reshape(-1, 2))
    assert 0.0 <= support - rim_extent <= 1.5
    # 2. The streak's length less the dot's diameter is the requested blur. Error budget:
    # the tilt (≤ 0.4 rad) narrows the ellipse by ≤ 2 px, the support adds ≤ 1.5 px.
    radius_px = float(rig.left.fx) * synth.RADIUS_MM / float(tr.path.centre_mm[2])
    assert support - 2.0 * radius_px == pytest.approx(blur, rel=0.15)


def test_add_noise_levels_and_dtypes():
    flat = np.full((400, 400), 20.0)
    flat[:, 200:] = 200.0
    rng = np.random.default_rng(0)
    img = synth.add_noise(flat, rng, noise_sigma=2.0)
    assert img.dtype == np.uint8
    # Rounding adds the variance of a uniform quantisation error, 1/12.
    expected = math.sqrt(4.0 + 1.0 / 12.0)
    assert img[:, :200].std() == pytest.approx(expected, rel=0.03)
    assert img[:, 200:].std() == pytest.approx(expected, rel=0.03)
    shot = synth.add_noise(flat, rng, noise_sigma=2.0, shot_noise=True, gain=0.05)
    assert shot[:, :200].var() == pytest.approx(4.0 + 0.05 * 20 + 1 / 12, rel=0.06)
    assert shot[:, 200:].var() == pytest.approx(4.0 + 0.05 * 200 + 1 / 12, rel=0.06)
    img16 = synth.add_noise(flat * 257.0, rng, bits=16, noise_sigma=2.0)
    assert img16.dtype == np.uint16
    assert img16[:, :200].std() == pytest.approx(2.0 * 257.0, rel=0.03)
    clipped = synth.add_noise(np.array([[-5.0, 300.0]]), rng, noise_sigma=0.0)
    assert clipped.tolist() == [[0, 255]]
    with pytest.raises(ValueError, match="bits"):
        synth.add_noise(flat, rng, bits=10)


# ---------------------------------------------------------------------------------- folders
def test_capture_folder_matches_the_contract(capture):
    folder, truth = capture
    assert sorted(p.name for p in folder.iterdir()) == sorted(synth.CAPTURE_FILES)
    assert not list(folder.parent.glob(".cap.tmp-*"))  # no temporary folder left behind
    cap = io.load_capture(folder)
    assert cap.image_size == (1920, 1080) and cap.bit_depth == 8
    assert (cap.radius_mm, cap.polarity, cap.moments) == (5.0, "bright", 16)
    for raw in (
        cv2.imread(str(folder / n), cv2.IMREAD_UNCHANGED) for n in ("left.png", "right.png")
    ):
        assert raw.dtype == np.uint8 and raw.shape == (1080, 1920)
    # The calibration written is the (jittered) canonical rig of the seed.
    ref = synth.canonical_rig(SEED)
    for got, want in zip(cap.rig.cameras, ref.cameras, strict=True):
        np.testing.assert_allclose(np.asarray(got.K), np.asarray(want.K), rtol=1e-12)
        np.testing.assert_allclose(np.asarray(got.dist), np.asarray(want.dist), rtol=1e-12)
        np.testing.assert_allclose(np.asarray(got.t), np.asarray(want.t), atol=1e-9)
    # Hints: the dot centre's image at mid-exposure, sitting on the streak.
    cj = json.loads((folder / "capture.json").read_text())
    assert set(cj) == {"target", "moments", "targets"}
    assert cj["target"] == {"kind": "dot", "radius_mm": 5.0, "polarity": "bright"}
    assert len(cap.hints) == 2
    for (hl, hr), t in zip(cap.hints, truth["targets"], strict=True):
        np.testing.assert_allclose(hl, t["left_px"], atol=1e-3)
        np.testing.assert_allclose(hr, t["right_px"], atol=1e-3)
        for img, (u, v) in ((cap.left, hl), (cap.right, hr)):
            assert img[round(v), round(u)] > 150


def test_truth_json_round_trips(capture):
    folder, truth = capture
    on_disk = json.loads((folder / "truth.json").read_text())
    assert on_disk == json.loads(json.dumps(truth))
    assert on_disk["seed"] == SEED and on_disk["moments"] == 16
    assert on_disk["noise_sigma"] == 2.0 and (on_disk["background"], on_disk["dot"]) == (20, 200)
    assert [t["id"] for t in on_disk["targets"]] == [0, 1]
    for t in on_disk["targets"]:
        assert t["blur_px"] == pytest.approx(BLUR, abs=1e-6)
        ms = t["moments"]
        assert [m["t"] for m in ms] == pytest.approx(((np.arange(16) + 0.5) / 16).tolist())
        path = synth.HelicalPath.from_dict(t["path"])
        r, D = path.pose(np.array([m["t"] for m in ms]))
        np.testing.assert_allclose(np.asarray(D), [m["D_mm"] for m in ms], atol=1e-9)
        np.testing.assert_allclose(np.asarray(r), [m["r_rad"] for m in ms], atol=1e-12)


def test_noise_on_the_background(capture):
    folder, truth = capture
    cap = io.load_capture(folder)
    for img in (cap.left, cap.right):
        bg = img[:200, :400]  # dots keep ≥ 48 px from the borders and both lie elsewhere
        if bg.max() > 60:
            bg = img[-200:, -400:]
        assert bg.mean() == pytest.approx(20.0, abs=0.05)
        assert bg.std() == pytest.approx(math.sqrt(4.0 + 1.0 / 12.0), rel=0.05)


def test_same_seed_same_images_other_seed_other(tmp_path, capture):
    folder, truth = capture
    again = synth.synthesize(tmp_path / "a", seed=SEED, blur_px=BLUR, n_targets=2, hints=True)
    assert again == truth
    for name in ("left.png", "right.png", "capture.json", "calibration.yaml"):
        assert (tmp_path / "a" / name).read_bytes() == (folder / name).read_bytes()
    other = synth.synthesize(tmp_path / "b", seed=SEED + 1, blur_px=BLUR, n_targets=2)
    assert other["targets"][0]["moments"] != truth["targets"][0]["moments"]
    a = cv2.imread(str(tmp_path / "a" / "left.png"), cv2.IMREAD_UNCHANGED)
    b = cv2.imread(str(tmp_path / "b" / "left.png"), cv2.IMREAD_UNCHANGED)
    assert np.any(a != b)
    # Writing over a previous synthetic capture replaces it; a foreign folder is refused.
    synth.synthesize(tmp_path / "a", seed=SEED + 1, blur_px=BLUR, n_targets=2)
    assert (tmp_path / "a" / "left.png").read_bytes() == (tmp_path / "b" / "left.png").read_bytes()
    assert json.loads((tmp_path / "a" / "truth.json").read_text()) == json.loads(
        (tmp_path / "b" / "truth.json").read_text()
    )
    (tmp_path / "a" / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="notes.txt"):
        synth.synthesize(tmp_path / "a", seed=SEED, blur_px=BLUR)
    assert (tmp_path / "a" / "notes.txt").read_text() == "mine"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "b"]


def test_sixteen_bit_dark(tmp_path):
    truth = synth.synthesize(
        tmp_path / "d", seed=3, blur_px=BLUR, bits=16, polarity="dark", noise_sigma=1.0
    )
    cap = io.load_capture(tmp_path / "d")
    assert cap.bit_depth == 16 and cap.polarity == "dark"
    assert cv2.imread(str(tmp_path / "d" / "left.png"), cv2.IMREAD_UNCHANGED).dtype == np.uint16
    assert (truth["background"], truth["dot"], truth["noise_sigma"]) == (200 * 257, 20 * 257, 257)
    assert np.median(cap.left) == pytest.approx(200 * 257, abs=300)
    u, v = truth["targets"][0]["left_px"]
    assert cap.left[round(v), round(u)] < 60 * 257  # the dark dot at mid-exposure
    assert cap.hints is None


def test_cli(tmp_path, capsys):
    out = tmp_path / "x"
    rc = cli.main(["synth", str(out), "--seed", str(SEED), "--blur", str(BLUR), "--hints"])
    lines = capsys.readouterr().out.strip().splitlines()
    assert rc == 0 and len(lines) == 2
    assert str(out) in lines[0] and "1 bright dot(s), blur 10.0 px, 16 moments" in lines[1]
    assert io.load_capture(out).hints is not None
    (out / "mine.txt").write_text("")
    assert cli.main(["synth", str(out), "--seed", "1", "--blur", "10"]) == cli.EXIT_BAD_INPUT
    assert "mine.txt" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["synth", str(out), "--seed", "1"])  # --blur is required


# ---------------------------------------------------------------------- off the canonical
def _normal(r):
    return np.asarray(euler_to_matrix(jnp.asarray(r)))[..., :, 2]


def _angle(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    c = a @ b / (np.linalg.norm(a) * np.linalg.norm(b))
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


@pytest.mark.parametrize("theta", [30.0, 50.0, 65.0, 75.0])
def test_oblique_normal_is_theta_from_the_line_of_sight(rig, theta):
    eye = 0.5 * (np.asarray(rig.left.center) + np.asarray(rig.right.center))
    np.testing.assert_allclose(eye, synth.RIG_EYE_MM, atol=1e-9)
    draw = lambda g: synth.draw_oblique(g, theta_deg=theta)  # noqa: E731
    tr = synth.random_path(np.random.default_rng(int(theta)), 16, BLUR, rig, draw_shape=draw)
    assert tr.blur_px == pytest.approx(BLUR, abs=1e-6)
    r, D = tr.path.pose(np.array([0.0, 0.5, 1.0]))
    np.testing.assert_allclose(np.asarray(D[1]), np.asarray(tr.path.centre_mm), atol=1e-12)
    n = _normal(r)
    # θ from the direction of sight eye → dot (the unsigned angle of the normal's line with
    # the line of sight; the normal points away from the rig, as the fit's start orients it).
    sight = np.asarray(D[1]) - eye
    assert math.degrees(_angle(n[1], sight)) == pytest.approx(theta, abs=1e-9)
    assert math.degrees(_angle(n[1], -sight)) == pytest.approx(180.0 - theta, abs=1e-9)
    assert 0.0 < _angle(n[0], n[2]) <= 0.0708  # the slow turn
    assert np.all(np.asarray(r)[:, 2] == 0.0)
    d = tr.path.to_dict()
    assert d["family"] == "oblique" and d["theta_rad"] == pytest.approx(math.radians(theta))


def test_accelerating_line_triples_its_speed(rig):
    tr = synth.random_path(
        np.random.default_rng(2), 16, BLUR, rig, draw_shape=synth.draw_accelerating_line
    )
    assert tr.blur_px == pytest.approx(BLUR, abs=1e-6)
    h = 1e-6
    _, D = tr.path.pose(np.array([0.0, h, 1.0 - h, 1.0]))
    D = np.asarray(D)
    v0, v1 = np.linalg.norm(D[1] - D[0]) / h, np.linalg.norm(D[3] - D[2]) / h
    assert v1 / v0 == pytest.approx(3.0, rel=1e-5)
    assert float(tr.path.speed(1.0) / tr.path.speed(0.0)) == pytest.approx(3.0, rel=1e-12)
    # Straight: every position on the line through the ends.
    _, P = tr.path.pose(np.linspace(0.0, 1.0, 9))
    P = np.asarray(P) - D[0]
    u = (D[3] - D[0]) / np.linalg.norm(D[3] - D[0])
    np.testing.assert_allclose(np.cross(P, u), 0.0, atol=1e-9)


def test_bezier_normal_turns_by_the_drawn_angle(rig):
    tr = synth.random_path(np.random.default_rng(3), 16, BLUR, rig, draw_shape=synth.draw_bezier)
    turn = float(tr.path.turn_rad)
    assert 0.3 <= turn <= 0.6
    r, D = tr.path.pose(np.linspace(0.0, 1.0, 5))
    n = _normal(r)
    assert _angle(n[0], n[-1]) == pytest.approx(turn, abs=1e-9)
    np.testing.assert_allclose(n[2], np.asarray(tr.path.normal_mid), atol=1e-12)
    # At a constant rate about one axis: a quarter of the turn between samples.
    for a, b in zip(n[:-1], n[1:], strict=True):
        assert _angle(a, b) == pytest.approx(turn / 4, abs=1e-9)
    # Not linear in the Euler angles.
    assert np.max(np.abs(np.asarray(r[2]) - 0.5 * np.asarray(r[0] + r[4]))) > 1e-4
    np.testing.assert_allclose(np.asarray(D[2]), np.asarray(tr.path.centre_mm), atol=1e-9)


def test_sightline_moves_along_the_left_cameras_line_of_sight(rig):
    tr = synth.random_path(np.random.default_rng(4), 16, BLUR, rig, draw_shape=synth.draw_sightline)
    assert tr.blur_px == pytest.approx(BLUR, abs=1e-6)
    v = np.asarray(tr.path.velocity())
    sight = np.asarray(tr.path.centre_mm) - np.asarray(rig.left.center)
    along = abs(v @ sight) / np.linalg.norm(sight)
    lateral = np.linalg.norm(np.cross(v, sight)) / np.linalg.norm(sight)
    assert lateral / along == pytest.approx(synth.SIGHTLINE_LATERAL, rel=1e-9)
    assert along > 25.0  # mm of depth for 10 px of image blur
    assert synth.image_extent(rig.right, tr.path) > 1.5 * BLUR  # seen across in the right


def test_wide_rig_and_dots_off_the_image_centre():
    nominal = synth.wide_rig()
    for cam in nominal.cameras:
        K, dist, _, _ = cam.to_opencv()
        assert K[0, 0] == K[1, 1] == 1400.0
        np.testing.assert_array_equal(dist, [-0.3, 0.1, 1e-4, 1e-4, 0.0])
    assert nominal.image_size == (1920, 1080)
    wide = synth.wide_rig(SEED)
    ratio = np.asarray(wide.left.dist)[:2] / np.array([-0.3, 0.1])
    assert np.all(np.abs(ratio - 1.0) <= 0.01)
    for s in range(3):
        tr = synth.random_path(
            np.random.default_rng(s), 16, BLUR, wide, place=synth.place_off_centre
        )
        uv = np.array(synth.mid_exposure_px(wide.left, tr.path))
        pp = np.array([float(wide.left.cx), float(wide.left.cy)])
        assert np.linalg.norm(uv - pp) == pytest.approx(600.0, abs=1e-6)
        assert np.linalg.norm(uv - np.array([959.5, 539.5])) >= 550.0
        for cam in wide.cameras:
            u0, v0, u1, v1 = synth.path_bbox(cam, tr.path)
            assert u0 >= 48 and v0 >= 48 and u1 <= 1920 - 1 - 48 and v1 <= 1080 - 1 - 48
        # Where the distortion matters: tens of pixels between the distorted image and the
        # pinhole one.
        pinhole = eqx.tree_at(lambda c: c.dist, wide.left, jnp.zeros(5))
        assert np.linalg.norm(uv - np.asarray(pinhole.project(tr.path.centre_mm))) > 30.0


def test_twelve_bit_files_clip_the_core(tmp_path):
    truth = synth.synthesize(tmp_path / "c", seed=3, blur_px=BLUR, bits=12, contrast=300.0)
    assert (truth["bits"], truth["saturation"]) == (12, 4095)
    assert truth["background"] == pytest.approx(20 * 4095 / 255)
    assert json.loads((tmp_path / "c" / "capture.json").read_text())["saturation"] == 4095
    cap = io.load_capture(tmp_path / "c")  # no warning: the saturation is given
    assert (cap.bit_depth, cap.saturation) == (16, 4095.0)
    for side in ("left", "right"):
        raw = cv2.imread(str(tmp_path / "c" / f"{side}.png"), cv2.IMREAD_UNCHANGED)
        assert raw.dtype == np.uint16 and int(raw.max()) == 4095
        assert np.count_nonzero(raw == 4095) >= 100  # the clipped core
        u, v = truth["targets"][0][f"{side}_px"]
        assert raw[round(v), round(u)] == 4095
        assert np.median(raw) == pytest.approx(20 * 4095 / 255, abs=5)
    synth.synthesize(
        tmp_path / "n", seed=3, blur_px=BLUR, bits=12, contrast=300.0, saturation=False
    )
    assert "saturation" not in json.loads((tmp_path / "n" / "capture.json").read_text())
    with pytest.warns(UserWarning, match="4095"):
        io.load_capture(tmp_path / "n")


def test_touching_pair_streaks_touch(tmp_path):
    truth = synth.synthesize(tmp_path / "p", seed=SEED, blur_px=BLUR, pair_mm=12.0)
    assert truth["pair_mm"] == 12.0
    a, b = truth["targets"]
    assert (a["id"], b["id"], a["part"], b["part"]) == (0, 1, 0, 0)
    assert b["path"]["family"] == "rigid_offset"
    assert "targets" not in json.loads((tmp_path / "p" / "capture.json").read_text())
    # The same motion: the same attitude, the second 12 mm away in the dots' plane.
    for ma, mb in zip(a["moments"], b["moments"], strict=True):
        np.testing.assert_allclose(ma["r_rad"], mb["r_rad"], atol=1e-12)
        d = np.subtract(mb["D_mm"], ma["D_mm"])
        assert np.linalg.norm(d) == pytest.approx(12.0, abs=1e-9)
        assert abs(d @ _normal(ma["r_rad"])) < 1e-9
    # The pair that synthesize drew (its scene stream), each streak rendered alone on the
    # crops render_clean uses (one shape for all: the kernels it compiled).
    rig = synth.canonical_rig(SEED)
    rng = np.random.default_rng([synth.scene.SCENE_STREAM, SEED])
    pair = synth.random_paths(rng, 16, BLUR, rig, pair_mm=12.0)
    np.testing.assert_allclose(np.asarray(pair[1].D), [m["D_mm"] for m in b["moments"]])
    size = rig.image_size
    bbox = {(c, k): synth.path_bbox(rig.cameras[c], pair[k].path) for c in (0, 1) for k in (0, 1)}
    boxes = {ck: synth.crop_box(bb, size) for ck, bb in bbox.items()}
    shape = (max(bx[2] for bx in boxes.values()), max(bx[3] for bx in boxes.values()))
    touching = []
    for c, cam in enumerate(rig.cameras):
        canvas = np.zeros((2, size[1], size[0]))
        for k in (0, 1):
            u0, v0, w, h = synth.crop_box(bbox[c, k], size, shape)
            cov = synth.render_path_crop(cam, pair[k].path, u0, v0, w, h)
            canvas[k, v0 : v0 + h, u0 : u0 + w] = np.asarray(cov)
        assert float(canvas.sum(0).max()) <= 1.0 + 1e-12  # a pixel sees one marker at a time
        near_a = cv2.dilate((canvas[0] > 0).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        touch = bool(np.any(near_a & (canvas[1] > 0)))  # ≤ 1 px apart (8-neighbours) or overlap
        if synth.streak_gap_px(cam, pair[0].path, pair[1].path) <= 0.0:  # overlapping streaks
            assert touch
        touching.append(touch)
    assert any(touching), touching
