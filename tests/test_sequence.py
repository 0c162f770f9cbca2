"""`jaxblur fit` on a synthetic sequence (markers on a spinning disc, rendered at high
fidelity over continuous motion): one result file per frame, trajectories against the
truth, a missing frame reported, a second run resumed, and two processes sharing the frames
through `jax.distributed` giving the same paths as one."""

from __future__ import annotations

import csv
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from jaxblur.io import CaptureError, FrameError, load_sequence
from jaxblur.synth import synthesize_sequence

FRAMES, MARKERS, MOMENTS = 5, 2, 8
RATE, EXPOSURE = 2000.0, 2.5e-4
LOST = 4  # the frame whose right image is deleted


def _cli(args: list[str], cache: Path, timeout: float = 600) -> subprocess.CompletedProcess:
    env = dict(os.environ, JAXBLUR_CACHE_DIR=str(cache))
    return subprocess.run(
        [sys.executable, "-m", "jaxblur", *args],
        capture_output=True,
        text=True,
        env=env,
        timeout=timeout,
    )


@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    root = tmp_path_factory.mktemp("sequence")
    seq = root / "seq"
    truth = synthesize_sequence(
        seq,
        seed=1,
        blur_px=8.0,
        frames=FRAMES,
        frame_rate_hz=RATE,
        exposure_s=EXPOSURE,
        motion="disc",
        n_markers=MARKERS,
        moments=MOMENTS,
    )
    (seq / "cam1" / f"frame_{LOST:06d}.png").unlink()
    # The session's compile cache (tests/conftest.py): the runs below, and the fits in this
    # process, load what this one compiled.
    cache = Path(os.environ["JAXBLUR_CACHE_DIR"])
    # Runs of 2 frames (`--chain`): frames 1 and 3 start from their previous frame's paths,
    # and two processes (below) take a run each in turn.
    run = _cli(["fit", str(seq), "--out", str(root / "out"), "-q", "--chain", "2"], cache)
    return root, seq, truth, cache, run


def _rows(path: Path) -> list[dict]:
    with open(path) as f:
        return list(csv.DictReader(f))


def test_a_sequence_writes_a_result_per_frame_and_reports_the_lost_frame(sequence):
    root, _, _, _, run = sequence
    assert run.returncode == 1, run.stderr  # a frame was skipped: not all good
    out = root / "out"
    assert sorted(p.name for p in out.glob("frame_*.json")) == [
        f"frame_{k:06d}.json" for k in range(FRAMES) if k != LOST
    ]
    skipped = json.loads((out / "skipped_frames.json").read_text())["skipped_frames"]
    assert [s["frame"] for s in skipped] == [LOST]
    assert f"frame_{LOST:06d}.png" in skipped[0]["reason"]
    assert "1 frames skipped" in run.stderr or "frames skipped" in run.stdout


def test_trajectories_follow_the_truth_with_one_id_a_marker(sequence):
    root, _, truth, _, _ = sequence
    rows = _rows(root / "out" / "trajectories.csv")
    true_rows = _rows(root / "seq" / "truth_trajectories.csv")
    true = {
        (int(r["id"]), int(r["frame"]), int(r["moment"])): r for r in true_rows
    }  # moment from 1, as trajectories.csv
    # Each track is the truth marker nearest to it in its first frame, and stays so.
    tracks = sorted({int(r["id"]) for r in rows})
    assert len(tracks) == MARKERS
    errors, bounds, verr, vbound = [], [], [], []
    for tid in tracks:
        mine = [r for r in rows if int(r["id"]) == tid]
        first = mine[0]
        xyz = np.array([float(first[c]) for c in ("x_mm", "y_mm", "z_mm")])
        marker = min(
            range(MARKERS),
            key=lambda m: np.linalg.norm(
                xyz
                - np.array(
                    [
                        float(true[(m, int(first["frame"]), int(first["moment"]))][c])
                        for c in ("x_mm", "y_mm", "z_mm")
                    ]
                )
            ),
        )
        for r in mine:
            tr = true[(marker, int(r["frame"]), int(r["moment"]))]
            assert float(r["time_s"]) == pytest.approx(float(tr["time_s"]), abs=1e-12)
            d = np.array([float(r[c]) - float(tr[c]) for c in ("x_mm", "y_mm", "z_mm")])
            sd = np.array([float(r[c]) for c in ("sd_x_mm", "sd_y_mm", "sd_z_mm")])
            v = np.array([float(r[c]) - float(tr[c]) for c in ("vx_mm_s", "vy_mm_s", "vz_mm_s")])
            vsd = np.array([float(r[c]) for c in ("sd_vx_mm_s", "sd_vy_mm_s", "sd_vz_mm_s")])
            errors.append(np.linalg.norm(d))
            bounds.append(np.linalg.norm(sd))
            verr.append(np.linalg.norm(v))
            vbound.append(np.linalg.norm(vsd))
            assert r["direction"] == "resolved"
    # A swapped id or a reversed frame would put errors at the markers' spacing (tens of
    # mm) or the path's length (~3 mm); the bound is ~0.02 mm.
    assert np.mean(errors) < 2.0 * np.mean(bounds), (np.mean(errors), np.mean(bounds))
    assert np.mean(verr) < 2.0 * np.mean(vbound), (np.mean(verr), np.mean(vbound))
    speed = np.mean(
        [
            np.linalg.norm([float(r[c]) for c in ("vx_mm_s", "vy_mm_s", "vz_mm_s")])
            for r in true_rows
        ]
    )
    assert np.mean(verr) < 0.1 * speed


def test_a_second_run_keeps_the_frames_it_has(sequence):
    root, seq, _, cache, _ = sequence
    out = root / "out"
    before = {p.name: p.read_text() for p in out.glob("frame_*.json")}
    again = _cli(["fit", str(seq), "--out", str(out), "-q"], cache)
    assert again.returncode == 1, again.stderr
    assert f"kept {FRAMES - 1} already fitted" in again.stdout
    assert "fitted 0 frames" in again.stdout
    assert {p.name: p.read_text() for p in out.glob("frame_*.json")} == before


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_processes_share_the_frames_and_get_the_same_paths(sequence):
    """jax.distributed with a coordinator on 127.0.0.1, one CPU device a process: each
    fits every other run of 2 frames (`--chain 2`: process 0 frames 0, 1 and 4, process 1
    frames 2 and 3), process 0 links them; the paths are those of one process, the frames
    after a run's first started from their previous frame's paths in both."""
    root, seq, _, cache, _ = sequence
    out = root / "out2"
    address = f"127.0.0.1:{_free_port()}"
    env = dict(os.environ, JAXBLUR_CACHE_DIR=str(cache))
    procs = [
        subprocess.Popen(
            [
                sys.executable,
                "-m",
                "jaxblur",
                "fit",
                str(seq),
                "--out",
                str(out),
                "-q",
                "--processes",
                "2",
                "--process-id",
                str(i),
                "--coordinator",
                address,
                "--chain",
                "2",
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )  # fmt: skip
        for i in range(2)
    ]
    outs = [p.communicate(timeout=600) for p in procs]
    assert procs[0].returncode == 1, outs[0][1]
    assert procs[1].returncode == 0, outs[1][1]
    assert "process 0/2: fitted 2 frames" in outs[0][0]
    assert "process 1/2: fitted 2 frames" in outs[1][0]
    one, two = _rows(root / "out" / "trajectories.csv"), _rows(out / "trajectories.csv")
    assert len(one) == len(two) == MARKERS * (FRAMES - 1) * MOMENTS
    for a, b in zip(one, two, strict=True):
        assert (a["id"], a["frame"], a["moment"], a["direction"]) == (
            b["id"], b["frame"], b["moment"], b["direction"],
        )  # fmt: skip
        for c in ("x_mm", "y_mm", "z_mm", "vx_mm_s"):
            assert float(a[c]) == pytest.approx(float(b[c]), abs=1e-6)


def test_bad_sequences_name_the_key_before_any_fit(sequence, tmp_path):
    _, seq, _, _, _ = sequence
    good = json.loads((seq / "capture.json").read_text())
    import shutil

    def with_sequence(**change):
        folder = tmp_path / f"case{len(list(tmp_path.iterdir()))}"
        shutil.copytree(seq, folder)
        cj = json.loads(json.dumps(good))
        for k, v in change.items():
            if v is None:
                cj["sequence"].pop(k)
            else:
                cj["sequence"][k] = v
        (folder / "capture.json").write_text(json.dumps(cj))
        return folder

    cases = [
        (dict(frame_rate_hz=None), "sequence.frame_rate_hz"),
        (dict(frame_rate_hz=0), "sequence.frame_rate_hz"),
        (dict(exposure_s=-1e-4), "sequence.exposure_s"),
        (dict(exposure_s=1e-3), "sequence.exposure_s"),  # longer than the frame period
        (dict(left="cam0/other_%06d.png"), "sequence.left"),
        (dict(right="cam1/frame_%06d.png", first=50), "sequence.left"),
    ]
    for change, key in cases:
        with pytest.raises(CaptureError, match=key.replace(".", r"\.")):
            load_sequence(with_sequence(**change))
    # A frame of another size is skipped when it is read, naming its file.
    import cv2

    folder = with_sequence()
    small = np.zeros((100, 120), np.uint8)
    cv2.imwrite(str(folder / "cam0" / "frame_000002.png"), small)
    s = load_sequence(folder)
    with pytest.raises(FrameError, match="frame_000002.png"):
        s.frame(2)
    assert s.frame(1).left.shape == (1080, 1920)


def test_a_frame_without_dots_is_written_empty_and_the_run_goes_on(sequence, tmp_path, monkeypatch):
    """A frame whose markers are out of view (here: blank images) has nothing to fit: its
    file lists why, and the frames around it are fitted and linked. Each frame after the
    first is read and detected ahead, in a thread, while the one before it fits (the
    blank frame's `DetectionError` too)."""
    import shutil
    import threading

    import cv2

    from jaxblur.io import SequenceCapture
    from jaxblur.sequence import finish_sequence, fit_sequence, frame_path

    readers = []
    frame = SequenceCapture.frame

    def logged(self, k):
        readers.append((k, threading.current_thread().name))
        return frame(self, k)

    monkeypatch.setattr(SequenceCapture, "frame", logged)

    _, seq, _, _, _ = sequence
    folder = tmp_path / "blank"
    shutil.copytree(seq, folder)
    blank = np.full((1080, 1920), 20, np.uint8)
    for cam in ("cam0", "cam1"):
        cv2.imwrite(str(folder / cam / "frame_000001.png"), blank)
    cj = json.loads((folder / "capture.json").read_text())
    cj["sequence"]["count"] = 3
    (folder / "capture.json").write_text(json.dumps(cj))
    s = load_sequence(folder)
    out = tmp_path / "out"
    run = fit_sequence(s, out)
    fitting = sorted((k, who.split("_")[0]) for k, who in readers if "probe" not in who)
    assert fitting == [(0, "MainThread"), (1, "jaxblur-read-ahead"), (2, "jaxblur-read-ahead")]
    assert run.fitted == [0, 1, 2] and not run.skipped
    empty = json.loads(frame_path(out, 1).read_text())
    assert empty["targets"] == [] and "no bright dot found" in empty["skipped"][0]["reason"]
    summary = finish_sequence(s, out, shapes=run.shapes)
    assert len(summary["tracks"]) == MARKERS  # each marker's track spans the empty frame
    assert all(t["missing_frames"] == [1] for t in summary["tracks"])


def test_a_sequence_of_video_files_reads_as_its_frames(sequence, tmp_path):
    """`sequence.left`/`right` naming video files (lossless FFV1 here): `first`/`count` are
    frame indices, each frame reads back as the PNG it was made from, and a frame past the
    video's end is a FrameError naming the file."""
    import shutil

    import cv2

    _, seq, _, _, _ = sequence
    folder = tmp_path / "video"
    folder.mkdir()
    shutil.copy(seq / "calibration.yaml", folder)
    for cam in ("cam0", "cam1"):
        first = cv2.imread(str(seq / cam / "frame_000000.png"), cv2.IMREAD_UNCHANGED)
        h, w = first.shape
        fourcc = cv2.VideoWriter_fourcc(*"FFV1")
        out = cv2.VideoWriter(str(folder / f"{cam}.avi"), fourcc, 100, (w, h), isColor=False)
        assert out.isOpened()
        for k in range(LOST):  # frames 0 … 3 (frame 4 lost its right image)
            out.write(cv2.imread(str(seq / cam / f"frame_{k:06d}.png"), cv2.IMREAD_UNCHANGED))
        out.release()
    cj = json.loads((seq / "capture.json").read_text())
    cj["sequence"].update(left="cam0.avi", right="cam1.avi", first=1, count=4)
    (folder / "capture.json").write_text(json.dumps(cj))
    s = load_sequence(folder)
    assert s.frames == (1, 2, 3, 4)
    for k in (2, 1, 3):  # out of order: the reader seeks
        png = cv2.imread(str(seq / "cam0" / f"frame_{k:06d}.png"), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(s.frame(k).left, png.astype(float))
    assert s.time_s(3) == pytest.approx(2 / RATE)
    with pytest.raises(FrameError, match="cam0.avi"):
        s.frame(4)


def test_single_pair_flags_on_a_sequence_are_refused_by_name(sequence, capsys):
    from jaxblur.cli import main

    _, seq, _, _, _ = sequence
    for flag in (["--plot"], ["--csv", "t.csv"], ["--left", "a.png"]):
        assert main(["fit", str(seq), *flag]) == 3
        assert f"{flag[0]}: " in capsys.readouterr().err


def test_a_frame_started_from_the_path_its_previous_frame_predicts(sequence):
    """Frame 1's dots started from the paths that frame 0's fits predict (`predicted_starts`,
    matched by `nearest_starts`) skip the race of the single pair's starts (no monocular
    fit runs) and reach the path that race reaches to within half its bound (where the two
    fits' stall rules stop: 0.29 of it measured; another minimum lies mm away); the prediction
    itself lies within 1 mm of the truth (the hi-fi render's motion) at every moment."""
    from jaxblur.pipeline import Settings, nearest_starts
    from jaxblur.prepare import prepare_capture
    from jaxblur.search import SearchSettings, one_by_one, search_dots
    from jaxblur.sequence import frame_path, predicted_starts, probe_shapes

    root, seq_dir, _, _, _ = sequence
    seq = load_sequence(seq_dir)
    shapes = probe_shapes(seq, Settings(), seq.frames)
    prep = prepare_capture(seq.frame(1), shapes=shapes)
    before = json.loads(frame_path(root / "out", 0).read_text())
    starts = predicted_starts(before, 1.0 / (RATE * EXPOSURE))
    assert len(starts) == 2 * MARKERS  # both orders of each good dot
    hints = nearest_starts(prep, starts, gate_mm=5.0, gate_paths=1.0)
    assert sorted(hints) == list(range(MARKERS))
    xyz = ("x_mm", "y_mm", "z_mm")
    true = {}
    for t in _rows(seq_dir / "truth_trajectories.csv"):
        if int(t["frame"]) == 1:
            true.setdefault(int(t["id"]), []).append([float(t[c]) for c in xyz])
    for _, D0 in hints.values():
        off = min(np.max(np.linalg.norm(D0 - np.array(D), axis=1)) for D in true.values())
        assert off < 1.0, off

    kinds = []
    inner = one_by_one(prep.config, SearchSettings())

    def run(problems, plan, best=None):
        kinds.extend(all(bool(np.any(np.asarray(w) > 0)) for w in p.weight) for p in problems)
        return inner(problems, plan, best)

    hinted = search_dots(prep, range(MARKERS), run, SearchSettings(), hints)
    assert kinds and all(kinds), "a monocular fit ran for a dot with a good predicted start"
    searched = search_dots(prep, range(MARKERS), inner, SearchSettings())
    for a, b in zip(hinted, searched, strict=True):
        shift = float(
            np.max(np.linalg.norm(np.asarray(a.result.D) - np.asarray(b.result.D), axis=1))
        )
        assert shift < 0.5 * float(b.result.crlb_mm), (shift, float(b.result.crlb_mm))
        assert bool(a.result.converged)
    # A start outside every dot's gate is not taken: the dots are searched as a pair is.
    far = [(r, D + 100.0) for r, D in starts]
    assert nearest_starts(prep, far, gate_mm=5.0, gate_paths=1.0) == {}
