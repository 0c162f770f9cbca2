"""Tests of jaxblur.synth's sequences: the motions' analytic velocities, the truth's continuity
from frame to frame, the written images against the truth (projected with OpenCV from the
calibration file, not with jaxblur's camera), the markers' separation, the capture folder's
layout and its refusals, and `jaxblur synth --frames`.

Two small sequences are written once (module fixtures: a few frames, two markers, a coarse
renderer where only the geometry is checked); the command line renders at full fidelity.
"""

import csv
import json
import math

import cv2
import numpy as np
import pytest

from jaxblur import cli, synth
from jaxblur.rotation import euler_to_matrix

SEED = 4
FRAME_RATE = 2000.0
COARSE = dict(time_samples=64, supersample=4)  # the geometry's checks need no finer


@pytest.fixture(scope="module")
def disc(tmp_path_factory):
    """A spinning disc: 5 frames numbered from 7, exposures of half the frame period."""
    folder = tmp_path_factory.mktemp("seq") / "disc"
    truth = synth.synthesize_sequence(
        folder,
        seed=SEED,
        blur_px=8.0,
        frames=5,
        frame_rate_hz=FRAME_RATE,
        exposure_s=2.5e-4,
        motion="disc",
        n_markers=2,
        first=7,
        **COARSE,
    )
    return folder, truth


@pytest.fixture(scope="module")
def beam(tmp_path_factory):
    """A vibrating beam: 5 frames, exposed for the whole frame period (a 360° shutter)."""
    folder = tmp_path_factory.mktemp("seq") / "beam"
    truth = synth.synthesize_sequence(
        folder,
        seed=SEED,
        blur_px=8.0,
        frames=5,
        frame_rate_hz=FRAME_RATE,
        exposure_s=1.0 / FRAME_RATE,
        motion="beam",
        n_markers=2,
        **COARSE,
    )
    return folder, truth


@pytest.fixture(params=["disc", "beam"])
def written(request):
    return request.getfixturevalue(request.param)


# ----------------------------------------------------------------------------- the motions
@pytest.mark.parametrize("kind", ["disc", "beam"])
def test_velocity_is_the_derivative_of_the_position(kind):
    """The analytic dD/dtime equals a central finite difference of D(time), at times spread
    over several periods (the beam's turning points included)."""
    rng = np.random.default_rng(0)
    if kind == "disc":
        motion = synth.draw_disc(rng, 3).scaled(150.0)  # 150 rad/s
        span = 2.0 * math.pi / 150.0
    else:
        motion = synth.draw_beam(rng, 3, duration_s=0.02, exposure_s=2.5e-4).scaled(20.0)
        span = 1.0 / float(motion.frequency_hz)
    times = np.linspace(0.0, 3.0 * span, 41)
    h = 1e-7 * span
    _, up = motion.pose(times + h)
    _, down = motion.pose(times - h)
    numeric = (np.asarray(up) - np.asarray(down)) / (2.0 * h)
    analytic = np.asarray(motion.velocity(times))
    assert analytic.shape == (41, 3, 3)
    speed = np.max(np.linalg.norm(analytic, axis=-1))
    assert speed > 1000.0  # mm/s: a real motion, not a still part
    np.testing.assert_allclose(analytic, numeric, atol=1e-6 * speed)


def test_the_markers_normals_follow_the_part():
    """The disc's markers share its constant normal; the beam's twist about its axis, so
    their normals stay ⊥ the beam and turn by at most the twist."""
    rng = np.random.default_rng(1)
    disc = synth.draw_disc(rng, 3).scaled(100.0)
    r, _ = disc.pose(np.linspace(0.0, 0.05, 7))
    n = np.asarray(euler_to_matrix(r))[..., :, 2]
    np.testing.assert_allclose(n, np.broadcast_to(np.asarray(disc.normal), n.shape), atol=1e-12)
    tilt = math.degrees(math.acos(float(disc.normal[2])))
    assert 10.0 <= tilt <= 30.0
    beam = synth.draw_beam(rng, 3, duration_s=0.02, exposure_s=2.5e-4)
    r, _ = beam.pose(np.linspace(0.0, 0.02, 101))
    n = np.asarray(euler_to_matrix(r))[..., :, 2]
    np.testing.assert_allclose(n @ np.asarray(beam.axis), 0.0, atol=1e-12)
    turn = np.arccos(np.clip(n @ np.asarray(beam.normal_rest), -1.0, 1.0))
    assert 0.5 * abs(float(beam.twist_rad)) < turn.max() <= abs(float(beam.twist_rad)) + 1e-9


# ------------------------------------------------------------------------------- the truth
def test_truth_is_continuous_from_frame_to_frame(written):
    """Frame k + 1's first moment is where frame k's last moment's position and velocity take
    the marker over the gap between them; every moment's time is (k − first) / rate + t · E."""
    _, truth = written
    rate, exposure, first = truth["frame_rate_hz"], truth["exposure_s"], truth["first"]
    n = truth["moments"]
    t = (np.arange(n) + 0.5) / n
    speeds = [
        np.linalg.norm(mo["V_mm_s"])
        for f in truth["frames"]
        for g in f["targets"]
        for mo in g["moments"]
    ]
    gap = 1.0 / rate - exposure + exposure / n  # from t_N of frame k to t_1 of frame k + 1
    scale = max(speeds) * gap  # the largest displacement over one gap, mm
    assert scale > 0.1  # mm: the markers move between the moments compared
    for f in truth["frames"]:
        for g in f["targets"]:
            times = [mo["time_s"] for mo in g["moments"]]
            np.testing.assert_allclose(
                times, (f["frame"] - first) / rate + t * exposure, atol=1e-15
            )
    for a, b in zip(truth["frames"], truth["frames"][1:], strict=False):
        assert b["frame"] == a["frame"] + 1
        for ga, gb in zip(a["targets"], b["targets"], strict=True):
            last, next_ = ga["moments"][-1], gb["moments"][0]
            D0, V0 = np.array(last["D_mm"]), np.array(last["V_mm_s"])
            D1, V1 = np.array(next_["D_mm"]), np.array(next_["V_mm_s"])
            assert next_["time_s"] - last["time_s"] == pytest.approx(gap, rel=1e-9)
            # Linear: off by ½ a gap², a few % of the gap's displacement at these speeds.
            assert np.linalg.norm(D0 + V0 * gap - D1) < 0.1 * scale
            # Trapezoidal: off by the jerk's gap³ / 12, far less.
            assert np.linalg.norm(D0 + 0.5 * (V0 + V1) * gap - D1) < 2e-3 * scale


def test_truth_rebuilds_its_motion(written):
    """truth.json's marker parameters give back the motion, whose poses at the moments'
    times are the moments written."""
    _, truth = written
    motion = synth.motion_from_truth(truth)
    assert motion.n_markers == len(truth["markers"]) == 2
    for f in truth["frames"]:
        for g in f["targets"]:
            times = np.array([mo["time_s"] for mo in g["moments"]])
            r, D = motion.pose(times)
            np.testing.assert_allclose(np.asarray(D)[:, g["id"]], [m["D_mm"] for m in g["moments"]])
            np.testing.assert_allclose(
                np.asarray(r)[:, g["id"]], [m["r_rad"] for m in g["moments"]]
            )


def test_trajectory_csv_is_the_truth(written):
    folder, truth = written
    with open(folder / "truth_trajectories.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert tuple(rows[0]) == synth.TRUTH_TRAJECTORY_COLUMNS
    n = truth["moments"]
    assert len(rows) == truth["count"] * len(truth["markers"]) * n
    for row in rows[:: n - 1]:
        f = next(f for f in truth["frames"] if f["frame"] == int(row["frame"]))
        mo = f["targets"][int(row["id"])]["moments"][int(row["moment"]) - 1]
        assert float(row["time_s"]) == mo["time_s"]
        assert [float(row[c]) for c in ("x_mm", "y_mm", "z_mm")] == mo["D_mm"]
        assert [float(row[c]) for c in ("vx_mm_s", "vy_mm_s", "vz_mm_s")] == mo["V_mm_s"]


# ------------------------------------------------------------------------------ the images
def _calibration(folder):
    fs = cv2.FileStorage(str(folder / "calibration.yaml"), cv2.FILE_STORAGE_READ)
    K1, D1 = fs.getNode("K1").mat(), fs.getNode("D1").mat()
    K2, D2 = fs.getNode("K2").mat(), fs.getNode("D2").mat()
    R, T = fs.getNode("R").mat(), fs.getNode("T").mat()
    fs.release()
    zero = np.zeros(3)
    return [(K1, D1, zero, zero), (K2, D2, cv2.Rodrigues(R)[0].ravel(), T.ravel())]


def _project(camera, points):
    K, D, rvec, tvec = camera
    uv, _ = cv2.projectPoints(np.asarray(points, float).reshape(-1, 1, 3), rvec, tvec, K, D)
    return uv.reshape(-1, 2)


def test_images_show_each_marker_where_the_truth_projects_it(written):
    """In every image, the light above the background falls in one blob per marker (they never
    touch), ≥ 10 px inside the border; each blob's light centroid is within 0.25 px of the mean
    of the marker's projected moments (the light's centroid over the exposure) and within 1 px
    of its projected mid-exposure position, projected by cv2.projectPoints from calibration.yaml;
    the truth's left_px / right_px agree with OpenCV's projection to 0.001 px."""
    folder, truth = written
    cameras = _calibration(folder)
    capture = json.loads((folder / "capture.json").read_text())
    bg, dot = truth["background"], truth["dot"]
    n = truth["moments"]
    for f in truth["frames"]:
        for cam, side in zip(cameras, ("left", "right"), strict=True):
            img = cv2.imread(str(folder / (capture["sequence"][side] % f["frame"])), -1)
            assert img.dtype == np.uint8 and img.shape == (1080, 1920)
            light = img.astype(float) - bg
            mask = (light > 10.0 * truth["noise_sigma"]).astype(np.uint8)
            count, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
            blobs = [i for i in range(1, count) if stats[i, cv2.CC_STAT_AREA] > 20]
            assert len(blobs) == len(f["targets"]), (f["frame"], side)
            for i in blobs:
                x, y, w, h = stats[i, :4]
                assert min(x, y) >= 10 and x + w <= 1910 and y + h <= 1070
            seen = set()
            for g in f["targets"]:
                uv = _project(cam, [m["D_mm"] for m in g["moments"]])
                # D(½) from the four moments about it (cubic interpolation, off by O((E/N)⁴)).
                about = np.array([g["moments"][n // 2 + i]["D_mm"] for i in (-2, -1, 0, 1)])
                mid = _project(cam, [np.array([-1.0, 9.0, 9.0, -1.0]) @ about / 16.0])[0]
                np.testing.assert_allclose(g[f"{side}_px"], mid, atol=1e-3)
                label = labels[int(round(mid[1])), int(round(mid[0]))]
                assert label in blobs and label not in seen
                seen.add(label)
                x, y, w, h = stats[label, :4]
                win = light[y - 4 : y + h + 4, x - 4 : x + w + 4]
                vv, uu = np.mgrid[y - 4 : y + h + 4, x - 4 : x + w + 4]
                centroid = np.array([np.sum(win * uu), np.sum(win * vv)]) / np.sum(win)
                assert np.linalg.norm(centroid - uv.mean(axis=0)) < 0.25, (
                    f["frame"],
                    side,
                    g["id"],
                )
                assert np.linalg.norm(centroid - mid) < 1.0
                # The streak's whole light is one dot's: nothing clipped, nothing shared.
                area = np.sum(win) / (dot - bg)
                assert area == pytest.approx(_dot_area_px(cam, g["moments"][n // 2]), rel=0.05)


def _dot_area_px(camera, moment, radius_mm=synth.RADIUS_MM):
    """The area (px²) of a dot's image, from its solid angle: π R² |n · s| / d² for a dot at
    distance d along the unit sight line s, its normal n (R(r) e_z, the paper's angles), and
    f² / cos³ θ pixels per steradian at θ off the optical axis (distortion neglected)."""
    K, _, rvec, tvec = camera
    Rc = cv2.Rodrigues(np.asarray(rvec, float).reshape(3, 1))[0]
    rx, ry, _ = moment["r_rad"]
    normal = Rc @ [math.sin(ry) * math.cos(rx), -math.sin(rx), math.cos(ry) * math.cos(rx)]
    X = Rc @ moment["D_mm"] + tvec
    d = np.linalg.norm(X)
    s = X / d
    steradians = math.pi * radius_mm**2 * abs(normal @ s) / d**2
    return K[0, 0] * K[1, 1] * steradians / s[2] ** 3


def test_the_truth_keeps_the_markers_apart(written):
    """At every pair of moments of one frame, two markers' projected centres are more than two
    dot radii (in px) apart, with a margin: the streaks never touch."""
    folder, truth = written
    cameras = _calibration(folder)
    for f in truth["frames"]:
        a, b = f["targets"]
        for cam in cameras:
            ua = _project(cam, [m["D_mm"] for m in a["moments"]])
            ub = _project(cam, [m["D_mm"] for m in b["moments"]])
            r_px = cam[0][0, 0] * truth["radius_mm"] / 900.0  # ≥ the radius at ≥ 900 mm
            gap = np.min(np.linalg.norm(ua[:, None] - ub[None], axis=-1)) - 2.0 * r_px
            assert gap > 12.0


def test_blur_is_scaled_to_the_request(written):
    """The largest marker blur over the frames is the requested one; the beam's markers almost
    stop at a turning point, so its blurs vary from frame to frame."""
    _, truth = written
    blurs = np.array([[g["blur_px"] for g in f["targets"]] for f in truth["frames"]])
    assert blurs.max() == pytest.approx(truth["blur_px"], rel=1e-4)
    if truth["motion"] == "beam":
        assert blurs.min() < 0.8 * blurs.max()


# ------------------------------------------------------------------------------ the folder
def test_capture_folder_layout(disc):
    folder, truth = disc
    capture = json.loads((folder / "capture.json").read_text())
    assert capture == {
        "target": {"kind": "dot", "radius_mm": 5.0, "polarity": "bright"},
        "moments": 16,
        "sequence": {
            "left": "cam0/frame_%06d.png",
            "right": "cam1/frame_%06d.png",
            "first": 7,
            "count": 5,
            "frame_rate_hz": FRAME_RATE,
            "exposure_s": 2.5e-4,
        },
    }
    names = sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file())
    frames = [f"cam{c}/frame_{k:06d}.png" for c in (0, 1) for k in range(7, 12)]
    assert names == sorted([*synth.SEQUENCE_FILES, *frames])
    assert truth["kind"] == "sequence" and truth["motion"] == "disc"
    assert (truth["first"], truth["count"], truth["bits"]) == (7, 5, 8)
    assert [f["frame"] for f in truth["frames"]] == list(range(7, 12))
    assert json.loads((folder / "truth.json").read_text())["frames"] == truth["frames"]


def test_refusals(disc, tmp_path):
    kw = dict(seed=1, blur_px=5.0, frames=2, frame_rate_hz=2000.0)
    with pytest.raises(ValueError, match="longer than the frame period"):
        synth.synthesize_sequence(tmp_path / "a", exposure_s=5.1e-4, **kw)
    with pytest.raises(ValueError, match="motion"):
        synth.synthesize_sequence(tmp_path / "a", exposure_s=2e-4, motion="wave", **kw)
    with pytest.raises(ValueError, match="not empty"):
        synth.synthesize_sequence(disc[0], exposure_s=2e-4, **kw)
    assert not (tmp_path / "a").exists()
    assert list(tmp_path.iterdir()) == []  # no temporary folder left behind


def test_cli_writes_a_sequence(tmp_path, capsys):
    """`jaxblur synth --frames` at full fidelity (16-bit), and its usage errors."""
    out = tmp_path / "seq"
    argv = ["synth", str(out), "--seed", "2", "--blur", "6", "--frames", "2"]
    timing = ["--frame-rate", "1000", "--exposure", "4e-4"]
    assert cli.main([*argv, *timing, "--targets", "2", "--bits", "16", "--first", "3"]) == 0
    assert "wrote" in capsys.readouterr().out
    truth = json.loads((out / "truth.json").read_text())
    assert (truth["count"], truth["first"], len(truth["markers"])) == (2, 3, 2)
    assert (truth["time_samples"], truth["supersample"]) == (256, 8)
    img = cv2.imread(str(out / "cam1" / "frame_000004.png"), -1)
    assert img.dtype == np.uint16 and img.max() > 200 * 257 * 0.9
    for extra, message in [
        ([], "--frames needs --frame-rate and --exposure"),
        (["--frame-rate", "1000", "--exposure", "2e-3"], "longer than the frame period"),
        ([*timing, "--hints"], "--hints: not with --frames"),
    ]:
        with pytest.raises(SystemExit) as e:
            cli.main([argv[0], str(tmp_path / "x"), *argv[2:], *extra])
        assert e.value.code == 2 and message in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["synth", "x", "--seed", "1", "--blur", "6", "--motion", "beam"])
    assert "--motion: only with --frames" in capsys.readouterr().err
