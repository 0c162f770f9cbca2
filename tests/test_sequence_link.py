"""Linking a sequence's frames (`jaxblur.sequence.link_sequence`) on frame files written
from a known continuous motion: markers on a rotating disc, each frame's moments put in a
random order and its dots shuffled, one marker missing from a frame and one frame missing.
No fit: the frames are the truth plus noise at the size of a fit's bound, so what is
checked is the linking alone (ids, direction, velocities, the reports)."""

from __future__ import annotations

import csv
import json
from types import SimpleNamespace

import numpy as np
import pytest

from jaxblur.io import write_result
from jaxblur.render import moment_times
from jaxblur.sequence import (
    LinkSettings,
    _carry_crop_warnings,
    continuity_start,
    frame_path,
    link_sequence,
    predicted_starts,
    process_frames,
)

RATE, EXPOSURE, N = 2000.0, 2.5e-4, 8
FIRST, COUNT = 40, 12
SD = 0.02  # mm: a fit's bound at ~10 px of blur


def _disc(marker: int, time_s: np.ndarray):
    """Position and velocity (mm, mm/s) of marker m on a disc spinning at 60 rad/s, 800 mm
    away, seen tilted."""
    w, R = 60.0, (40.0, 55.0, 70.0)[marker]
    phase = 2.1 * marker
    a = w * time_s + phase
    tilt = np.deg2rad(25.0)
    x = R * np.cos(a)
    y = R * np.sin(a) * np.cos(tilt)
    z = 800.0 + R * np.sin(a) * np.sin(tilt)
    vx = -R * w * np.sin(a)
    vy = R * w * np.cos(a) * np.cos(tilt)
    vz = R * w * np.cos(a) * np.sin(tilt)
    return np.stack([x, y, z], -1), np.stack([vx, vy, vz], -1)


def _frame_result(k: int, dots: list[dict]) -> dict:
    return {
        "complete": True,
        "settings": None,
        "targets": dots,
        "skipped": [],
        "sequence": {
            "frame": k,
            "time_s": (k - FIRST) / RATE,
            "frame_rate_hz": RATE,
            "exposure_s": EXPOSURE,
            "linked": False,
        },
    }


@pytest.fixture(scope="module")
def linked(tmp_path_factory):
    out = tmp_path_factory.mktemp("linked")
    rng = np.random.default_rng(3)
    t = moment_times(N)
    truth, flipped = {}, {}
    for k in range(FIRST, FIRST + COUNT):
        if k == FIRST + 6:
            continue  # a frame that was never fitted (e.g. unreadable)
        dots = []
        for m in range(3):
            if (k, m) == (FIRST + 3, 1):
                continue  # marker 1 not found in this frame
            time_s = (k - FIRST) / RATE + t * EXPOSURE
            D, V = _disc(m, time_s)
            truth[(k, m)] = (D, V)
            Dn = D + rng.normal(0.0, SD, D.shape)
            Vn = V * EXPOSURE + rng.normal(0.0, 5 * SD, V.shape)  # mm per exposure
            flip = bool(rng.integers(2))
            flipped[(k, m)] = flip
            if flip:
                Dn, Vn = Dn[::-1], -Vn[::-1]
            moments = [
                {
                    "t": float(t[i]),
                    "D_mm": Dn[i].tolist(),
                    "r_rad": [0.0, 0.0, 0.0],
                    "D_sd_mm": [SD] * 3,
                    "dD_dt_mm": Vn[i].tolist(),
                    "dD_dt_sd_mm": [5 * SD] * 3,
                }
                for i in range(N)
            ]
            dots.append(
                {"id": 10 + m, "quality": "good", "moments": moments, "initial_moments": moments}
            )
        rng.shuffle(dots)  # the detection order is not the markers' order
        write_result(frame_path(out, k), _frame_result(k, dots))
    seq = SimpleNamespace(
        frames=tuple(range(FIRST, FIRST + COUNT)),
        spec=SimpleNamespace(frame_rate_hz=RATE, exposure_s=EXPOSURE),
    )
    summary = link_sequence(seq, out)
    return out, summary, truth, flipped


def _marker_of(dot: dict) -> int:
    return int(dot["detection"]) - 10


def test_each_marker_keeps_one_id_across_frames(linked):
    out, summary, _, _ = linked
    ids = {}
    for k in range(FIRST, FIRST + COUNT):
        p = frame_path(out, k)
        if not p.is_file():
            continue
        for tg in json.loads(p.read_text())["targets"]:
            ids.setdefault(_marker_of(tg), set()).add(tg["id"])
    assert all(len(v) == 1 for v in ids.values()), ids
    assert len({next(iter(v)) for v in ids.values()}) == 3
    # One track per marker, across the missing frame and the frame marker 1 was not found in.
    assert len(summary["tracks"]) == 3
    by_frames = sorted(t["frames"] for t in summary["tracks"])
    assert by_frames == [COUNT - 2, COUNT - 1, COUNT - 1]
    gap = [t for t in summary["tracks"] if t["frames"] == COUNT - 2][0]
    assert gap["missing_frames"] == [FIRST + 3, FIRST + 6]


def test_every_frames_order_is_restored_and_resolved(linked):
    """Whatever order each frame's moments came in, the linked files run forward in time,
    and their velocities point the way the dot moves."""
    out, summary, truth, flipped = linked
    assert any(flipped.values()) and not all(flipped.values())
    for k in range(FIRST, FIRST + COUNT):
        p = frame_path(out, k)
        if not p.is_file():
            continue
        res = json.loads(p.read_text())
        assert res["sequence"]["linked"] is True
        for tg in res["targets"]:
            D_true, V_true = truth[(k, _marker_of(tg))]
            D = np.array([m["D_mm"] for m in tg["moments"]])
            V = np.array([m["dD_dt_mm"] for m in tg["moments"]]) / EXPOSURE
            assert tg["direction"] == "resolved"
            assert np.max(np.linalg.norm(D - D_true, axis=-1)) < 6 * SD
            assert np.all(np.sum(V * V_true, axis=-1) > 0.0)
            assert np.max(np.abs(V - V_true)) < 5 * (5 * SD / EXPOSURE)
    assert summary["direction_resolved"] == summary["dot_frames"] == 3 * (COUNT - 1) - 1


def test_trajectories_csv_has_the_columns_and_the_times(linked):
    out, *_ = linked
    with open(out / "trajectories.csv") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == [
        "id", "frame", "moment", "time_s", "x_mm", "y_mm", "z_mm", "sd_x_mm", "sd_y_mm",
        "sd_z_mm", "vx_mm_s", "vy_mm_s", "vz_mm_s", "sd_vx_mm_s", "sd_vy_mm_s", "sd_vz_mm_s",
        "quality", "direction",
    ]  # fmt: skip
    assert len(rows) == N * (3 * (COUNT - 1) - 1)
    r = [x for x in rows if x["frame"] == str(FIRST + 2) and x["moment"] == "3"][0]
    want = 2 / RATE + (2.5 / N) * EXPOSURE
    assert float(r["time_s"]) == pytest.approx(want, rel=1e-12)
    assert float(r["sd_vx_mm_s"]) == pytest.approx(5 * SD / EXPOSURE)
    # Time runs forward along each marker's rows.
    for tid in {x["id"] for x in rows}:
        ts = [float(x["time_s"]) for x in rows if x["id"] == tid]
        assert ts == sorted(ts)


def test_the_missing_frame_is_reported(linked):
    out, summary, *_ = linked
    skipped = json.loads((out / "skipped_frames.json").read_text())["skipped_frames"]
    assert [s["frame"] for s in skipped] == [FIRST + 6]
    assert summary["frames_skipped"] == 1


def test_a_still_dot_is_ambiguous(tmp_path):
    """A dot that does not move between its moments gives no direction: both orders join
    alike, and the frame says so."""
    t = moment_times(N)
    for k in range(FIRST, FIRST + 3):
        moments = [
            {
                "t": float(t[i]),
                "D_mm": [0.0, 0.0, 800.0],
                "r_rad": [0.0, 0.0, 0.0],
                "D_sd_mm": [SD] * 3,
                "dD_dt_mm": [0.0, 0.0, 0.0],
                "dD_dt_sd_mm": [SD] * 3,
            }
            for i in range(N)
        ]
        dot = {"id": 0, "quality": "good", "moments": moments, "initial_moments": moments}
        write_result(frame_path(tmp_path, k), _frame_result(k, [dot]))
    seq = SimpleNamespace(
        frames=(FIRST, FIRST + 1, FIRST + 2),
        spec=SimpleNamespace(frame_rate_hz=RATE, exposure_s=EXPOSURE),
    )
    summary = link_sequence(seq, tmp_path, LinkSettings())
    assert summary["direction_resolved"] == 0
    res = json.loads(frame_path(tmp_path, FIRST + 1).read_text())
    assert res["targets"][0]["direction"] == "ambiguous"


def _one_marker(folder, odd_shift_mm=(0.0, 0.0, 0.0), odd_sd=SD):
    """Five frames of marker 0, frame FIRST + 2 moved by `odd_shift_mm` and given the
    position sd `odd_sd` (the others: the truth, sd `SD`); the sequence to link them."""
    t = moment_times(N)
    for k in range(FIRST, FIRST + 5):
        D, V = _disc(0, (k - FIRST) / RATE + t * EXPOSURE)
        odd = k == FIRST + 2
        D = D + np.asarray(odd_shift_mm) if odd else D
        sd = odd_sd if odd else SD
        moments = [
            {
                "t": float(t[i]),
                "D_mm": D[i].tolist(),
                "r_rad": [0.0, 0.0, 0.0],
                "D_sd_mm": [sd] * 3,
                "dD_dt_mm": (V[i] * EXPOSURE).tolist(),
                "dD_dt_sd_mm": [5 * sd] * 3,
            }
            for i in range(N)
        ]
        dot = {"id": 0, "quality": "good", "warnings": [], "moments": moments,
               "initial_moments": moments}  # fmt: skip
        write_result(frame_path(folder, k), _frame_result(k, [dot]))
    return SimpleNamespace(
        frames=tuple(range(FIRST, FIRST + 5)),
        spec=SimpleNamespace(frame_rate_hz=RATE, exposure_s=EXPOSURE),
    )


def test_a_path_that_does_not_join_its_neighbours_is_suspect(tmp_path):
    """One frame's path moved 1 mm off the marker's motion (what a fit in another basin
    gives): that dot, and neither its neighbours nor the track's ends, is flagged
    "discontinuous" and suspect; linking again gives the same files."""
    seq = _one_marker(tmp_path, odd_shift_mm=(1.0, 0.0, 0.0))
    summary = link_sequence(seq, tmp_path)
    assert [d["frame"] for d in summary["discontinuous"]] == [FIRST + 2]
    files = {k: json.loads(frame_path(tmp_path, k).read_text()) for k in seq.frames}
    for k, res in files.items():
        tg = res["targets"][0]
        codes = [w["code"] for w in tg["warnings"]]
        assert (k == FIRST + 2) == ("discontinuous" in codes), (k, codes)
        assert tg["quality"] == ("suspect" if k == FIRST + 2 else "good")
        assert tg["frame_quality"] == "good"
    again = link_sequence(seq, tmp_path)
    assert again["discontinuous"] == summary["discontinuous"]
    assert {k: json.loads(frame_path(tmp_path, k).read_text()) for k in seq.frames} == files


def test_continuity_start_follows_a_constant_acceleration_across_the_gap():
    """The start a missing frame's neighbours predict (`continuity_start`): the cubic
    Hermite between the end of the frame before and the start of the frame after, from
    their positions and velocities (per exposure in result.json), is exact for a motion of
    constant acceleration; the tilt goes linearly from one end's to the other's."""
    x0, v0, acc = np.array([1.0, -2.0, 800.0]), np.array([3000.0, -500.0, 800.0]), 4e6

    def at(time_s):
        time_s = np.asarray(time_s)[..., None]
        return x0 + v0 * time_s + 0.5 * acc * time_s**2, v0 + acc * time_s

    t = np.asarray(moment_times(N))
    period = 1.0 / RATE

    def entry(frame, r):
        D, V = at(frame * period + t * EXPOSURE)
        moments = [
            {"t": float(ti), "D_mm": list(d), "r_rad": list(r), "dD_dt_mm": list(v * EXPOSURE)}
            for ti, d, v in zip(t, D, V, strict=True)
        ]
        return (frame * period, {"moments": moments})

    r0, r2 = np.array([0.1, 0.0, 0.0]), np.array([0.3, -0.2, 0.0])
    r, D = continuity_start(t, period, EXPOSURE, entry(0, r0), entry(2, r2))
    assert np.allclose(D, at(period + t * EXPOSURE)[0], atol=1e-9)
    s = (period + t * EXPOSURE - t[-1] * EXPOSURE) / (
        2 * period + t[0] * EXPOSURE - t[-1] * EXPOSURE
    )
    assert np.allclose(r, (1 - s)[:, None] * r0 + s[:, None] * r2)
    # One side only: carried on at its end's velocity (exact for constant velocity).
    _, D1 = continuity_start(t, period, EXPOSURE, entry(0, r0), None)
    E, vE = at(t[-1] * EXPOSURE)
    assert np.allclose(D1, E + vE * (period + t * EXPOSURE - t[-1] * EXPOSURE)[:, None])


def test_a_dot_whose_bound_is_far_above_its_tracks_is_a_refit_candidate(tmp_path):
    """One frame's sd 8× the others' (what a fit in another basin gives) puts that dot, and
    no other, among the `sd_outliers` that `repair_sequence` fits again, though its path
    lies on the track and its joins do not call it discontinuous: the sd alone flags it."""
    seq = _one_marker(tmp_path, odd_sd=8 * SD)
    summary = link_sequence(seq, tmp_path)
    assert [d["frame"] for d in summary["sd_outliers"]] == [FIRST + 2], summary["sd_outliers"]
    assert summary["sd_outliers"][0]["sd_ratio"] == pytest.approx(8.0)
    assert summary["discontinuous"] == []


def test_a_continuity_refit_keeps_the_verdict_on_its_crops():
    # `repair_sequence` refits with the frame's gain only: a dot whose path moved with the
    # noise model (gain_shift) stays suspect whichever start its kept fit came from.
    shifted = {"code": "gain_shift", "message": "moved"}
    old = {"quality": "suspect", "warnings": [shifted, {"code": "misfit", "message": "x"}]}
    new = {"quality": "good", "warnings": []}
    kept = _carry_crop_warnings(old, new)
    assert kept["quality"] == "suspect"
    assert [w["code"] for w in kept["warnings"]] == ["gain_shift"]
    assert new == {"quality": "good", "warnings": []}  # the refit's own entry is not changed
    failed = _carry_crop_warnings(old, {"quality": "failed", "warnings": [shifted]})
    assert failed["quality"] == "failed" and len(failed["warnings"]) == 1
    assert _carry_crop_warnings({"quality": "good", "warnings": []}, new) == new


def test_the_previous_frame_predicts_a_steadily_accelerating_path_in_either_order():
    """`predicted_starts` carries a dot's last moment on at its velocity and the
    acceleration between its end velocities: exact for constant acceleration, whichever
    order the frame's moments came in (one candidate each way), the next frame's moments
    in time order; a dot judged anything but good predicts nothing."""
    t = moment_times(N)
    period = 1.0 / (RATE * EXPOSURE)  # exposures from one frame's start to the next's
    p0, v0, a = (
        np.array([10.0, -5.0, 800.0]),
        np.array([3.0, 1.0, -2.0]),
        np.array([0.4, -0.3, 0.2]),
    )

    def motion(s):  # s in exposures from frame 0's start
        s = np.asarray(s)[:, None]
        return p0 + v0 * s + 0.5 * a * s**2, v0 + a * s

    D, V = motion(t)
    for flip in (False, True):
        Dm, Vm = (D[::-1], -V[::-1]) if flip else (D, V)
        moments = [
            {
                "t": float(t[i]),
                "D_mm": Dm[i].tolist(),
                "r_rad": [0.1, 0.2, 0.3],
                "dD_dt_mm": Vm[i].tolist(),
            }
            for i in range(N)
        ]
        result = {"targets": [{"quality": "good", "moments": moments}]}
        starts = predicted_starts(result, 2 * period)  # two frames on
        assert len(starts) == 2
        want, _ = motion(2 * period + t)
        errs = [float(np.max(np.abs(D0 - want))) for _, D0 in starts]
        assert min(errs) < 1e-9 and max(errs) > 1.0, errs
        r0, _ = starts[int(np.argmin(errs))]
        np.testing.assert_array_equal(r0, np.tile([0.1, 0.2, 0.3], (N, 1)))
        result["targets"][0]["quality"] = "suspect"
        assert predicted_starts(result, period) == []


def test_processes_take_whole_runs_of_frames_in_turn():
    frames = list(range(100, 111))
    parts = [process_frames(frames, i, 3, chain=2) for i in range(3)]
    assert parts == [[100, 101, 106, 107], [102, 103, 108, 109], [104, 105, 110]]
    assert sorted(sum(parts, [])) == frames
    assert process_frames(frames, 1, 2, chain=1) == frames[1::2]
