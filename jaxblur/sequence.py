"""A stereo video in, marker trajectories out: each frame fitted, the frames linked.

`fit_sequence` fits every frame of a `io.SequenceCapture` through `pipeline.fit_capture`
(the single-pair search; in a run of `chain` frames each frame after the first is started
from the paths its previous frame predicts, `predicted_starts`) and writes each frame's
result file as it is done (`DIR/frame_000100.json`, the single-pair contract), so an
interrupted run resumes where it stopped. Every frame is fitted at one set of shapes
(`prepare.Shapes`, probed on a few frames first), so the fit compiles once per run, not
once per frame; while a frame fits, the next one is read, detected and prepared in a thread.

`link_sequence` then reads the frame files back (a few numbers a dot: memory does not grow
with the images) and links them:

- tracking: each dot of frame k is assigned to a marker's track by the Hungarian method on
  the 3-D distance between its path's centroid and the track's predicted centroid (constant
  velocity from the track's last two frames; from one frame, the path's own chord carried
  across the frame period in either direction), within a gate. A dot outside every gate
  starts a track; a track unseen for more than `max_missing` frames ends.
- direction: one blurred pair does not show which way a dot moved. Along a track, each
  frame's moment order is chosen so that consecutive paths join: the end of frame k,
  carried across the gap between exposures with the mean of the two end velocities
  (exact for constant acceleration), must meet the start of frame k + 1. A Viterbi pass
  over the two orders of each frame finds the best joins; a frame's order is "resolved"
  where the other order costs at least `resolve_chi2` more in χ² (the joins' mismatch over
  their uncertainty), else "ambiguous".

The frame files are rewritten with the track ids (`id`; the detection's own id in
`detection`) and the chosen order; trajectories.csv has one row per marker, frame and
moment, with velocities from the path model's derivative (`FitResult.V`).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ._config import compile_count
from .detect import DetectionError
from .formats import TRAJECTORY_COLUMNS
from .io import FrameError, SequenceCapture, write_csv, write_result
from .pipeline import Settings, fit_capture, prepared_for, refit_dot
from .prepare import Shapes, prepare_capture
from .result import result_dict, rig_hash, settings_dict, target_dict

__all__ = [
    "TRAJECTORY_COLUMNS",
    "LinkSettings",
    "FrameEvent",
    "SequenceRun",
    "frame_path",
    "probe_shapes",
    "predicted_starts",
    "process_frames",
    "fit_sequence",
    "link_sequence",
    "continuity_start",
    "repair_sequence",
    "finish_sequence",
]

logger = logging.getLogger("jaxblur")


@dataclass(frozen=True)
class LinkSettings:
    """How frames are linked into tracks and directions (`link_sequence`)."""

    # A dot joins a track only within this distance (mm) of the track's prediction, plus
    # `gate_paths` × the length of the track's last path (a fast marker's prediction is
    # less certain than a slow one's).
    gate_mm: float = 5.0
    gate_paths: float = 1.0
    # A track unseen for more frames than this ends; a marker seen again later is a new one.
    max_missing: int = 2
    # A frame's order is resolved where the other order's joins cost this much more χ².
    resolve_chi2: float = 25.0
    # The joins' uncertainty floor (mm): what the path models cannot say about the motion
    # between exposures.
    join_floor_mm: float = 0.01
    # A dot whose every join to its track's neighbours exceeds this χ² (3 degrees of
    # freedom; joins of good fits measured at 2–10) does not continue its marker's motion:
    # fitted again from the path its neighbours predict (`repair_sequence`), else suspect
    # ("discontinuous").
    discontinuous_chi2: float = 50.0
    # A dot between two neighbours whose path lies, on average over its moments, further
    # than this many standard deviations (its own and the prediction's, in quadrature, with
    # `join_floor_mm`) from the path the neighbours predict (a cubic through their ends and
    # velocities: within µm of a disc's or a beam's motion across two gaps) is
    # discontinuous too: this catches a fit whose own large sd hides its bad joins.
    bridge_sigmas: float = 5.0
    # A dot whose position sd (mean over its moments) exceeds this multiple of its track's
    # median is fitted again from its neighbours' path too (`repair_sequence`; kept only
    # where the AIC prefers it, and not judged otherwise): along a smooth motion the bound
    # changes slowly, and a fit in another basin (a polynomial of high degree where the
    # motion is an arc) has a bound 6–8× its neighbours' (measured on synthetic discs).
    outlier_sd: float = 3.0


def frame_path(out_dir: str | Path, frame: int) -> Path:
    """The result file of frame `frame`: DIR/frame_000100.json."""
    return Path(out_dir) / f"frame_{int(frame):06d}.json"


@dataclass(frozen=True)
class FrameEvent:
    """What `fit_sequence` reports per frame: `stage` is "fitted", "resumed" (an existing
    result with the same settings kept) or "skipped" (the frame cannot be read); `done` of
    `total` frames; `dots` fitted in it and `compiled` (new XLA compilations it caused)."""

    stage: str
    frame: int
    done: int
    total: int
    dots: int = 0
    seconds: float = 0.0
    compiled: int = 0
    note: str = ""


@dataclass
class SequenceRun:
    """What `fit_sequence` did: the frames fitted, resumed and skipped (with reasons), the
    shapes fitted at, and the compilations counted (`compile_count`: all XLA compilations
    of the run; `compiles_after_first`: those after the first fitted frame)."""

    fitted: list[int] = dataclasses.field(default_factory=list)
    resumed: list[int] = dataclasses.field(default_factory=list)
    skipped: list[dict] = dataclasses.field(default_factory=list)
    shapes: Shapes | None = None
    compile_count: int = 0
    compiles_after_first: int = 0
    seconds: float = 0.0


def probe_shapes(
    seq: SequenceCapture, settings: Settings, frames: Sequence[int], probes: int = 8
) -> Shapes | None:
    """The union of the shapes (`prepare.Shapes`) of up to `probes` frames spread over
    `frames`: detection and starts only, no fit. Frames that cannot be read are passed
    over (the fit reports them)."""
    frames = list(frames)
    if not frames:
        return None
    pick = sorted(
        {frames[int(i)] for i in np.linspace(0, len(frames) - 1, min(probes, len(frames)))}
    )

    def probe(k: int) -> Shapes | None:
        try:
            cap = seq.frame(k)
            return prepare_capture(cap, settings.fit, moments=settings.moments, build=False).shapes
        except (FrameError, DetectionError):
            return None

    # Two frames at a time: reading and detection run mostly outside the GIL.
    with ThreadPoolExecutor(2, thread_name_prefix="jaxblur-probe") as pool:
        probed = list(pool.map(probe, pick))
    shapes = None
    for own in probed:
        shapes = own if shapes is None else shapes.union(own)
    return shapes


def predicted_starts(result: dict, ahead: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """The paths that the good dots of a frame's result predict for a frame `ahead`
    exposures later (its start after theirs; the frame period over the exposure, times the
    frames between), at the same moments: two a dot, one for each order of its moments
    (one pair does not tell which way it went). Each carries the path's last moment on,
    at its velocity and at the acceleration between its end moments' velocities, with the
    last moment's attitude held. They are starts for `pipeline.fit_capture(starts=)`,
    nothing more: a fit from one is judged as any other."""
    out = []
    for tg in result.get("targets", []):
        ms = tg.get("moments") or []
        if tg.get("quality") != "good" or len(ms) < 2:
            continue
        if any(m.get("dD_dt_mm") is None or None in m["dD_dt_mm"] for m in (ms[0], ms[-1])):
            continue
        t = np.array([m["t"] for m in ms])
        (D0, V0, r0, t0), (D1, V1, r1, t1) = _end(tg, False), _end(tg, True)
        A = (V1 - V0) / (t1 - t0)  # mm per exposure², the same either way in time
        for D, V, r, s in ((D1, V1, r1, t1), (D0, -V0, r0, 1.0 - t0)):
            dt = (ahead + t - s)[:, None]
            out.append((np.broadcast_to(r, (len(t), 3)).copy(), D + V * dt + 0.5 * A * dt**2))
    return out


def process_frames(frames: Sequence[int], index: int, count: int, chain: int) -> list[int]:
    """The frames that process `index` of `count` fits: whole runs of `chain` consecutive
    frames (`fit_sequence`), dealt out in turn, so that every frame is started as it
    would be in one process."""
    chain = max(int(chain), 1)
    return [k for i, k in enumerate(frames) if (i // chain) % count == index]


def _frame_info(seq: SequenceCapture, k: int, linked: bool = False) -> dict:
    return {
        "frame": int(k),
        "time_s": float(seq.time_s(k)),
        "frame_rate_hz": float(seq.spec.frame_rate_hz),
        "exposure_s": float(seq.spec.exposure_s),
        "linked": bool(linked),
    }


def _resumable(path: Path, seq: SequenceCapture, k: int, settings: dict, rig: str) -> dict | None:
    """Frame k's existing result where it was written by a complete run with these
    settings, this calibration and this sequence's timing; else None."""
    try:
        old = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    info = old.get("sequence") or {}
    want = _frame_info(seq, k)
    same = (
        old.get("complete") is True
        and old.get("settings") == settings
        and old.get("calibration_sha256") == rig
        and all(info.get(key) == want[key] for key in ("frame", "frame_rate_hz", "exposure_s"))
    )
    return old if same else None


def _starts_from_previous(seq, out_dir: Path, k: int, chain: int, settings: dict, rig: str):
    """The starts that frame k's previous frame in its run predicts (`fit_sequence`), read
    from its result file; none for a run's first frame, or where that file is missing or
    was not written by a complete run with these settings (`_resumable`)."""
    i = seq.frames.index(k) if k in seq.frames else 0
    if chain <= 1 or i % chain == 0:
        return []
    prev = seq.frames[i - 1]
    result = _resumable(frame_path(out_dir, prev), seq, prev, settings, rig)
    if result is None:
        return []
    period = 1.0 / (float(seq.spec.frame_rate_hz) * float(seq.spec.exposure_s))
    return predicted_starts(result, (int(k) - int(prev)) * period)


def _read_frame(seq: SequenceCapture, k: int, settings: Settings, shapes: Shapes | None):
    """Frame k read, and its dots detected and prepared as `fit_capture` fits them at
    `shapes`; in place of the preparation, the `DetectionError` of a frame without dots.
    A frame that cannot be read raises its `FrameError`."""
    cap = seq.frame(k)
    try:
        return cap, prepared_for(cap, settings, shapes)
    except DetectionError as err:
        return cap, err


def fit_sequence(
    seq: SequenceCapture,
    out_dir: str | Path,
    settings: Settings | None = None,
    *,
    frames: Sequence[int] | None = None,
    resume: bool = True,
    on_frame: Callable[[FrameEvent], None] | None = None,
    shapes: Shapes | None = None,
    chain: int = 8,
    link: LinkSettings | None = None,
    read_ahead: bool = True,
) -> SequenceRun:
    """Fit frames of a sequence, one result file per frame (`frame_path`), written
    atomically as each frame is done.

    `chain`: the sequence's frames (`seq.frames`) fall into runs of this many; in a run,
    each frame's dots are first fitted from the paths that the previous frame's good dots
    predict (`predicted_starts`, matched within `link`'s gate: `pipeline.nearest_starts`),
    and searched from the usual starts only where such a fit is bad; a run's first frame
    (or one whose previous frame has no result) is searched as a single pair is. 1: every
    frame searched alone. The runs, not the processes, decide each frame's starts: a
    sequence shared by processes (`process_frames`) gets the same paths as one process.

    `frames` (default: all of `seq.frames`) lets several processes share a sequence (in
    whole runs: `process_frames`).
    `resume`: a frame whose file exists, complete and with the same settings, calibration
    and timing, is kept as it is. A frame that cannot be read (missing, unreadable, another
    size) is reported in the returned `SequenceRun.skipped` and the run goes on. `shapes`
    (default: `probe_shapes`) are the crop size and sizes every frame is fitted at, grown
    where a frame needs more (one more compilation, logged). `read_ahead`: read, detect
    and prepare the next frame in a thread while one fits (the same files; one frame more
    in memory)."""
    settings = Settings() if settings is None else settings
    on_frame = on_frame or (lambda event: None)
    frames = list(seq.frames if frames is None else frames)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    c0, t0 = compile_count(), time.perf_counter()
    wanted = settings_dict(settings)
    rig = rig_hash(seq.rig)
    run = SequenceRun()
    todo = []
    for k in frames:
        if resume and frame_path(out_dir, k).is_file():
            if _resumable(frame_path(out_dir, k), seq, k, wanted, rig) is not None:
                run.resumed.append(k)
                on_frame(FrameEvent("resumed", k, len(run.resumed), len(frames)))
                continue
        todo.append(k)
    shapes = shapes if shapes is not None else probe_shapes(seq, settings, todo)
    run.shapes = shapes
    link = LinkSettings() if link is None else link
    c_first = None
    # The next frame is read, detected and prepared in a thread while this one fits: the
    # fit keeps little more than one core busy, and reading and detection (OpenCV, NumPy)
    # run mostly outside the GIL. It is used where it was prepared at this frame's shapes.
    ahead = ThreadPoolExecutor(1, thread_name_prefix="jaxblur-read-ahead")
    pending: tuple[int, Shapes | None, Future] | None = None
    try:
        for i, k in enumerate(todo):
            done = len(run.fitted) + len(run.resumed) + len(run.skipped) + 1
            c_k, t_k = compile_count(), time.perf_counter()
            ready = pending[2] if pending is not None and pending[:2] == (k, shapes) else None
            pending = None
            if read_ahead and i + 1 < len(todo):
                nxt = todo[i + 1]
                pending = (nxt, shapes, ahead.submit(_read_frame, seq, nxt, settings, shapes))
            try:
                cap, prep = (
                    ready.result() if ready is not None else _read_frame(seq, k, settings, shapes)
                )
            except FrameError as err:
                run.skipped.append({"frame": int(k), "reason": str(err)})
                logger.warning("frame %d skipped: %s", k, err)
                on_frame(FrameEvent("skipped", k, done, len(frames), note=str(err)))
                continue
            used: list[Shapes] = []

            def on_dot(event, used=used):
                if event.stage == "compiling" and event.shapes is not None:
                    used.append(event.shapes)

            starts = _starts_from_previous(seq, out_dir, k, chain, wanted, rig)
            try:
                if isinstance(prep, DetectionError):
                    raise prep
                fitted, skipped = fit_capture(
                    cap,
                    settings,
                    on_dot=on_dot,
                    shapes=shapes,
                    starts=starts,
                    gate_mm=link.gate_mm,
                    gate_paths=link.gate_paths,
                    prepared=prep,
                )
            except DetectionError as err:
                # No dot found or matched in this frame (markers out of view, a dark
                # frame): a frame with nothing to fit, written as such, not the end of
                # the run.
                logger.warning("frame %d: %s", k, err)
                fitted, skipped = [], [{"reason": str(err)}]
            if used and used[0] != shapes:
                # A frame that needs more than the probed frames did: the later frames
                # keep the larger shapes, so this costs one compilation, not one a frame.
                logger.info("frame %d needs larger shapes (%s): the fit compiles again", k, used[0])
                shapes = used[0]
                run.shapes = shapes
            result = result_dict(cap, fitted, skipped, settings, sequence=_frame_info(seq, k))
            write_result(frame_path(out_dir, k), result)
            run.fitted.append(k)
            if c_first is None:
                c_first = compile_count()
            on_frame(
                FrameEvent(
                    "fitted",
                    k,
                    done,
                    len(frames),
                    dots=len(fitted),
                    seconds=time.perf_counter() - t_k,
                    compiled=compile_count() - c_k,
                )
            )
    finally:
        ahead.shutdown(wait=True, cancel_futures=True)
    run.compile_count = compile_count() - c0
    run.compiles_after_first = 0 if c_first is None else compile_count() - c_first
    run.seconds = time.perf_counter() - t0
    return run


# ----------------------------------------------------------------------------- linking
@dataclass
class _Dot:
    """One fitted dot of one frame, as the frame file has it (raw moment order)."""

    frame: int
    index: int  # its place in the frame file's "targets"
    D: np.ndarray  # (N, 3) mm
    D_sd: np.ndarray  # (N, 3) mm
    V: np.ndarray  # (N, 3) mm per exposure
    V_sd: np.ndarray  # (N, 3)
    t: np.ndarray  # (N,) fractions of the exposure

    @property
    def centroid(self) -> np.ndarray:
        return self.D.mean(axis=0)

    @property
    def chord(self) -> np.ndarray:
        return self.D[-1] - self.D[0]


def _array(moments: list[dict], key: str) -> np.ndarray:
    return np.array(
        [[np.nan if v is None else v for v in (m.get(key) or [None] * 3)] for m in moments],
        dtype=float,
    )


def _dots(k: int, result: dict) -> list[_Dot]:
    out = []
    for i, tg in enumerate(result["targets"]):
        ms = tg["moments"]
        out.append(
            _Dot(
                k,
                i,
                _array(ms, "D_mm"),
                _array(ms, "D_sd_mm"),
                _array(ms, "dD_dt_mm"),
                _array(ms, "dD_dt_sd_mm"),
                np.array([m["t"] for m in ms], dtype=float),
            )
        )
    return out


def _track(
    frames: list[int],
    dots: dict[int, list[_Dot]],
    period_s: float,
    exposure_s: float,
    link: LinkSettings,
):
    """Tracks as lists of dots (in frame order), by Hungarian assignment within gates."""
    from scipy.optimize import linear_sum_assignment

    tracks: list[list[_Dot]] = []
    active: list[int] = []  # indices into tracks
    events: list[dict] = []
    for k in frames:
        here = dots.get(k, [])
        live = [j for j in active if k - tracks[j][-1].frame <= link.max_missing + 1]
        for j in set(active) - set(live):
            events.append({"frame": int(k), "id": j, "event": "left"})
        active = live
        cost = np.full((len(active), len(here)), np.inf)
        for a, j in enumerate(active):
            last = tracks[j][-1]
            steps = k - last.frame  # frames since the track was last seen
            if len(tracks[j]) >= 2:
                prev = tracks[j][-2]
                vel = (last.centroid - prev.centroid) / (last.frame - prev.frame)
                preds = [last.centroid + vel * steps]
            else:
                # One frame: its chord over an exposure, carried over `steps` frame periods,
                # either way (which way is not known yet).
                hop = last.chord * (steps * period_s / exposure_s)
                preds = [last.centroid + hop, last.centroid - hop]
            gate = link.gate_mm + link.gate_paths * float(np.linalg.norm(last.chord)) * steps * (
                period_s / exposure_s
            )
            for b, d in enumerate(here):
                dist = min(float(np.linalg.norm(d.centroid - p)) for p in preds)
                if dist <= gate:
                    cost[a, b] = dist
        taken = set()
        if cost.size:
            big = 1e9
            rows, cols = linear_sum_assignment(np.where(np.isfinite(cost), cost, big))
            for a, b in zip(rows, cols, strict=True):
                if np.isfinite(cost[a, b]):
                    tracks[active[a]].append(here[b])
                    taken.add(b)
        for b, d in enumerate(here):
            if b not in taken:
                tracks.append([d])
                active.append(len(tracks) - 1)
                if k != frames[0]:
                    events.append({"frame": int(k), "id": len(tracks) - 1, "event": "appeared"})
    return tracks, events


def _ends(d: _Dot, reverse: bool, exposure_s: float):
    """(start, start velocity, end, end velocity, their variances) of a dot's path in one
    order; velocities in mm/s, times of the first and last moments as fractions."""
    D, V = d.D, d.V / exposure_s
    Vs = d.V_sd / exposure_s
    if reverse:
        D, V, Vs, sd = D[::-1], -V[::-1], Vs[::-1], d.D_sd[::-1]
    else:
        sd = d.D_sd
    return D[0], V[0], sd[0] ** 2, Vs[0] ** 2, D[-1], V[-1], sd[-1] ** 2, Vs[-1] ** 2


def _join_chi2(
    a: _Dot, ra: bool, b: _Dot, rb: bool, period_s: float, exposure_s: float, link: LinkSettings
) -> float:
    """χ² of the join from dot a (order ra) to the next frame's dot b (order rb)."""
    *_, end, v_end, var_end, vvar_end = _ends(a, ra, exposure_s)
    start, v_start, var_start, vvar_start, *_ = _ends(b, rb, exposure_s)
    # Time from a's last moment to b's first: the frame gap less the exposure between them.
    gap = (b.frame - a.frame) * period_s + (b.t[0] - a.t[-1]) * exposure_s
    miss = end + 0.5 * (v_end + v_start) * gap - start
    var = var_end + var_start + (0.5 * gap) ** 2 * (vvar_end + vvar_start) + link.join_floor_mm**2
    var = np.where(np.isfinite(var), var, link.join_floor_mm**2)
    return float(np.sum(miss**2 / var))


def _hermite(E, vE, tE, S, vS, tS, times):
    """The cubic from (E, vE) at tE to (S, vS) at tS (positions mm, velocities mm/s),
    evaluated at `times` (s)."""
    h = tS - tE
    s = ((np.asarray(times) - tE) / h)[:, None]
    return (
        (2 * s**3 - 3 * s**2 + 1) * E
        + (s**3 - 2 * s**2 + s) * (vE * h)
        + (-2 * s**3 + 3 * s**2) * S
        + (s**3 - s**2) * (vS * h)
    )


def _bridge(
    a: _Dot, ra: bool, d: _Dot, b: _Dot, rb: bool, period_s: float, exposure_s: float, link
) -> tuple[float, float]:
    """(mean distance in mm of dot d's path, in its better order, from the cubic its
    neighbours a and b predict; that distance over its standard deviation)."""
    *_, E, vE, var_E, vvar_E = _ends(a, ra, exposure_s)
    S, vS, var_S, vvar_S, *_ = _ends(b, rb, exposure_s)
    tE = a.frame * period_s + a.t[-1] * exposure_s
    tS = b.frame * period_s + b.t[0] * exposure_s
    P = _hermite(E, vE, tE, S, vS, tS, d.frame * period_s + d.t * exposure_s)
    miss = min(float(np.mean(np.linalg.norm(D - P, axis=-1))) for D in (d.D, d.D[::-1]))
    h = tS - tE
    var = (
        0.5 * np.sum(var_E + var_S)
        + (h / 8.0) ** 2 * np.sum(vvar_E + vvar_S)
        + float(np.mean(np.sum(d.D_sd**2, axis=-1)))
        + link.join_floor_mm**2
    )
    sd = float(np.sqrt(var)) if np.isfinite(var) else link.join_floor_mm
    return miss, miss / sd


def _directions(track: list[_Dot], period_s: float, exposure_s: float, link: LinkSettings):
    """Each dot's order (True: reversed) and whether it is resolved, by Viterbi over the
    two orders of each frame along the track (joins only between frames at most
    `max_missing` + 1 apart)."""
    n = len(track)
    if n == 1:
        return [False], [False], [None]
    # join[j][x][y]: χ² from dot j in order x to dot j+1 in order y.
    join = np.zeros((n - 1, 2, 2))
    for j in range(n - 1):
        for x in (0, 1):
            for y in (0, 1):
                join[j, x, y] = _join_chi2(
                    track[j], bool(x), track[j + 1], bool(y), period_s, exposure_s, link
                )
    fwd = np.zeros((n, 2))
    for j in range(1, n):
        fwd[j] = np.min(fwd[j - 1][:, None] + join[j - 1], axis=0)
    bwd = np.zeros((n, 2))
    for j in range(n - 2, -1, -1):
        bwd[j] = np.min(join[j] + bwd[j + 1][None, :], axis=1)
    total = fwd + bwd  # the best total with dot j held in each order
    order = [bool(np.argmin(total[j])) for j in range(n)]
    resolved = [bool(abs(total[j, 1] - total[j, 0]) >= link.resolve_chi2) for j in range(n)]
    # Each dot's joins (to the previous and the next dot) in the orders chosen.
    chosen = [float(join[j, int(order[j]), int(order[j + 1])]) for j in range(n - 1)]
    joins = [chosen[max(j - 1, 0) : j + 1] for j in range(n)]
    bad = [min(js) > link.discontinuous_chi2 for js in joins]
    # A track's first or last dot whose one join is bad is not to blame where its
    # neighbour's other join is bad too (that neighbour is the odd one out).
    bridges = [None] * n
    for j in range(1, n - 1):
        bridges[j] = _bridge(
            track[j - 1], order[j - 1], track[j], track[j + 1], order[j + 1], period_s,
            exposure_s, link,
        )  # fmt: skip
    off = [b is not None and b[1] > link.bridge_sigmas for b in bridges]
    odd = [
        off[j] or (bad[j] and not (j in (0, n - 1) and n > 2 and bad[1 if j == 0 else n - 2]))
        for j in range(n)
    ]
    return (
        order,
        resolved,
        [
            {"join_chi2": joins[j], "bridge_mm": None if bridges[j] is None else bridges[j][0]}
            if odd[j]
            else None
            for j in range(n)
        ],
    )


def _reversed_moments(ms: list[dict]) -> list[dict]:
    """The moments in the other order: each keeps its time t, takes the pose of moment
    N − 1 − i, and the velocity changes sign."""
    out = []
    for m, src in zip(ms, ms[::-1], strict=True):
        new = dict(src)
        new["t"] = m["t"]
        for key in ("dD_dt_mm",):
            if src.get(key) is not None:
                new[key] = [None if v is None else -v for v in src[key]]
        out.append(new)
    return out


def link_sequence(
    seq: SequenceCapture,
    out_dir: str | Path,
    link: LinkSettings | None = None,
    *,
    skipped_frames: Sequence[dict] = (),
    repaired: Sequence[dict] = (),
) -> dict:
    """Link the frame files of a fitted sequence (`fit_sequence`) into tracks: rewrite each
    frame file with track ids and the chosen moment order, and write DIR/trajectories.csv,
    DIR/skipped_frames.json and DIR/tracks.json (with `repaired`, `repair_sequence`'s
    report, where the caller fitted dots again). Returns tracks.json's content."""
    link = LinkSettings() if link is None else link
    out_dir = Path(out_dir)
    period, exposure = 1.0 / seq.spec.frame_rate_hz, seq.spec.exposure_s
    results: dict[int, dict] = {}
    skipped = {int(s["frame"]): s for s in skipped_frames}
    for k in seq.frames:
        p = frame_path(out_dir, k)
        if not p.is_file():
            skipped.setdefault(int(k), {"frame": int(k), "reason": f"{p}: no result (not fitted)"})
            continue
        results[k] = json.loads(p.read_text())
    frames = sorted(results)
    dots = {k: _dots(k, results[k]) for k in frames}
    tracks, events = _track(frames, dots, period, exposure, link)
    rows: list[dict] = []
    flagged: list[dict] = []
    summary_tracks = []
    flips = {}
    n_resolved = 0
    discontinuous = {}
    outliers: list[dict] = []
    for tid, track in enumerate(tracks):
        sds = [float(np.mean(np.linalg.norm(d.D_sd, axis=-1))) for d in track]
        typical = float(np.nanmedian(sds)) if len(track) >= 3 else np.nan
        for d, sd in zip(track, sds, strict=True):
            if sd > link.outlier_sd * typical:
                outliers.append(
                    {"frame": int(d.frame), "id": tid, "index": d.index, "sd_ratio": sd / typical}
                )
        order, resolved, joins = _directions(track, period, exposure, link)
        for d, rev, res, js in zip(track, order, resolved, joins, strict=True):
            flips[(d.frame, d.index)] = (tid, rev, res)
            if js is not None:  # a dot that does not continue its track
                discontinuous[(d.frame, d.index)] = js
        seen = [d.frame for d in track]
        summary_tracks.append(
            {
                "id": tid,
                "first_frame": int(seen[0]),
                "last_frame": int(seen[-1]),
                "frames": len(seen),
                "missing_frames": [
                    int(k) for k in seq.frames if seen[0] <= k <= seen[-1] and k not in set(seen)
                ],
                "resolved": int(sum(resolved)),
            }
        )
    for k in frames:
        res = results[k]
        for i, tg in enumerate(res["targets"]):
            tid, rev, ok = flips[(k, i)]
            if "detection" not in tg:
                tg["detection"] = tg["id"]
            tg["id"] = tid
            if rev:
                tg["moments"] = _reversed_moments(tg["moments"])
                tg["initial_moments"] = _reversed_moments(tg["initial_moments"])
            tg["direction"] = "resolved" if ok else "ambiguous"
            n_resolved += ok
            # The continuity check is the sequence's: undo an earlier link's before judging.
            tg["quality"] = tg.setdefault("frame_quality", tg["quality"])
            tg["warnings"] = [w for w in tg.get("warnings", []) if w["code"] != "discontinuous"]
            if (k, i) in discontinuous:
                why = discontinuous[(k, i)]
                chi2 = ", ".join(f"{c:.0f}" for c in why["join_chi2"])
                bridge = why["bridge_mm"]
                apart = "" if bridge is None else f", {bridge:.3g} mm from the path they predict"
                tg["warnings"].append(
                    {
                        "code": "discontinuous",
                        "message": "the path does not continue its marker's paths in the "
                        f"neighbouring frames (χ² {chi2} over the joins{apart}): another "
                        "basin of the fit, or another motion between the frames",
                    }
                )
                if tg["quality"] == "good":
                    tg["quality"] = "suspect"
                flagged.append({"frame": int(k), "id": tid, "detection": tg["detection"], **why})
            t0 = float(res["sequence"]["time_s"])
            for m_i, m in enumerate(tg["moments"]):
                v = [None if x is None else x / exposure for x in (m.get("dD_dt_mm") or [None] * 3)]
                sv = [
                    None if x is None else x / exposure
                    for x in (m.get("dD_dt_sd_mm") or [None] * 3)
                ]
                sd = m.get("D_sd_mm") or [None] * 3
                row = {
                    "id": tid,
                    "frame": k,
                    "moment": m_i + 1,
                    "time_s": t0 + float(m["t"]) * exposure,
                    "quality": tg.get("quality"),
                    "direction": tg["direction"],
                }
                row.update(zip(("x_mm", "y_mm", "z_mm"), m["D_mm"], strict=True))
                row.update(zip(("sd_x_mm", "sd_y_mm", "sd_z_mm"), sd, strict=True))
                row.update(zip(("vx_mm_s", "vy_mm_s", "vz_mm_s"), v, strict=True))
                row.update(zip(("sd_vx_mm_s", "sd_vy_mm_s", "sd_vz_mm_s"), sv, strict=True))
                rows.append(row)
        res["targets"].sort(key=lambda tg: tg["id"])
        res["sequence"]["linked"] = True
        write_result(frame_path(out_dir, k), res)
    rows.sort(key=lambda r: (r["id"], r["frame"], r["moment"]))
    write_csv(out_dir / "trajectories.csv", TRAJECTORY_COLUMNS, rows)
    skipped_list = [skipped[k] for k in sorted(skipped)]
    write_result(out_dir / "skipped_frames.json", {"skipped_frames": skipped_list})
    n_dots = sum(len(v) for v in dots.values())
    good = sum(tg.get("quality") == "good" for r in results.values() for tg in r["targets"])
    summary: dict[str, Any] = {
        "frames": len(seq.frames),
        "frames_fitted": len(frames),
        "frames_skipped": len(skipped_list),
        "dot_frames": n_dots,
        "good": int(good),
        "direction_resolved": int(n_resolved),
        "discontinuous": flagged,
        # Dots whose sd is far above their track's (`LinkSettings.outlier_sd`): worth a
        # refit from their neighbours' path, not a doubt on their own.
        "sd_outliers": [
            {k: v for k, v in o.items() if k != "index"}
            | {"detection": results[o["frame"]]["targets"][o["index"]].get("detection")}
            for o in outliers
        ],
        # `repair_sequence`'s report: the dots fitted again from their neighbours' path.
        "repaired": list(repaired),
        "tracks": summary_tracks,
        "events": events,
        "link": dataclasses.asdict(link),
    }
    write_result(out_dir / "tracks.json", summary)
    return summary


# ----------------------------------------------------------------------------- repair
def _end(tg: dict, last: bool):
    """(position mm, velocity mm per exposure, rotation, t) of a linked dot's first or
    last moment."""
    m = tg["moments"][-1 if last else 0]
    v = [0.0 if x is None else x for x in (m.get("dD_dt_mm") or [0.0] * 3)]
    return np.array(m["D_mm"]), np.array(v), np.array(m["r_rad"]), float(m["t"])


def continuity_start(
    t: np.ndarray,
    time_s: float,
    exposure_s: float,
    before: tuple[float, dict] | None,
    after: tuple[float, dict] | None,
) -> tuple[np.ndarray, np.ndarray]:
    """(r0, D0) at the moments t (fractions of an exposure starting at `time_s`) that a
    marker's neighbouring frames predict: a cubic Hermite from the end of the dot `before`
    (its exposure's start time, its linked result entry) to the start of the dot `after`,
    matching their positions and velocities; from one side only, that side's end carried
    on at its velocity. The tilt is blended likewise (held where one side only)."""
    times = time_s + np.asarray(t) * exposure_s
    if before is not None and after is not None:
        (tb, a), (ta, b) = before, after
        E, vE, rE, sE = _end(a, True)
        S, vS, rS, sS = _end(b, False)
        t0, t1 = tb + sE * exposure_s, ta + sS * exposure_s
        # The results' velocities are per exposure; the Hermite's are per second.
        D = _hermite(E, vE / exposure_s, t0, S, vS / exposure_s, t1, times)
        s = ((times - t0) / (t1 - t0))[:, None]
        return (1 - s) * rE + s * rS, D
    side, last = (before, True) if before is not None else (after, False)
    tk, tg = side
    P, v, r, sP = _end(tg, last)
    dt = (times - (tk + sP * exposure_s))[:, None]
    return np.broadcast_to(r, (len(times), 3)).copy(), P + v / exposure_s * dt


# Verdicts on a dot's crops rather than on its path: a refit from another start on the same
# crops does not test them again (`refit_dot` fits with the frame's gain only), so they stay.
_CROP_WARNINGS = ("gain_shift",)


def _carry_crop_warnings(old: dict, new: dict) -> dict:
    """`new` (a refit's target entry) with the warnings of `_CROP_WARNINGS` that `old` (the
    same dot's first fit) had, and "good" lowered to "suspect" where it had any."""
    carried = [w for w in old.get("warnings", []) if w.get("code") in _CROP_WARNINGS]
    have = {w.get("code") for w in new.get("warnings", [])}
    carried = [w for w in carried if w["code"] not in have]
    if not carried:
        return new
    out = dict(new, warnings=[*new.get("warnings", []), *carried])
    if out.get("quality") == "good":
        out["quality"] = "suspect"
    return out


def repair_sequence(
    seq: SequenceCapture,
    out_dir: str | Path,
    settings: Settings,
    flagged: Sequence[dict],
    *,
    shapes: Shapes | None = None,
    aic_tie: float = 2.0,
) -> list[dict]:
    """Fit each flagged dot (`link_sequence`'s "discontinuous": frame, track id, detection)
    again from the path its track's neighbouring frames predict (`continuity_start`), and
    keep that fit in its frame file where its AIC is lower by more than `aic_tie`: the
    neighbours only choose where the fit starts, the frame's own data decide. Returns one
    {"frame", "id", "aic_gain", "kept"} a dot; link again afterwards."""
    out_dir = Path(out_dir)
    exposure = seq.spec.exposure_s
    by_frame: dict[int, dict] = {}

    def result(k: int) -> dict:
        if k not in by_frame:
            by_frame[k] = json.loads(frame_path(out_dir, k).read_text())
        return by_frame[k]

    frames = [k for k in seq.frames if frame_path(out_dir, k).is_file()]
    report = []
    for entry in flagged:
        k, tid = int(entry["frame"]), entry["id"]

        def neighbour(ks, tid=tid):
            for j in ks:
                for tg in result(j)["targets"]:
                    if tg["id"] == tid:
                        return float(result(j)["sequence"]["time_s"]), tg
            return None

        before = neighbour([j for j in reversed(frames) if j < k])
        after = neighbour([j for j in frames if j > k])
        res = result(k)
        old = next(tg for tg in res["targets"] if tg["id"] == tid)
        t = np.array([m["t"] for m in old["moments"]])
        r0, D0 = continuity_start(t, float(res["sequence"]["time_s"]), exposure, before, after)
        own = (
            np.array([m["r_rad"] for m in old["moments"]]),
            np.array([m["D_mm"] for m in old["moments"]]),
        )
        # At least the crops the frame was fitted at (a sequence's shapes can have grown
        # since), and its own path refitted beside the new start: two AICs of one problem.
        w, h = old["crops_px"][0][2:4]
        crop = Shapes((int(w), int(h)), shapes.sizes) if shapes is not None else None
        fits = refit_dot(
            seq.frame(k),
            settings,
            old["detection"],
            [(r0, D0), own],
            gain=old.get("noise_gain"),
            shapes=crop,
        )
        new, again = (None, None) if fits is None else fits
        gain = None if new is None else float(again.result.aic) - float(new.result.aic)
        kept = gain is not None and gain > aic_tie
        report.append({"frame": k, "id": tid, "aic_gain": gain, "kept": bool(kept)})
        if kept:
            d = _carry_crop_warnings(old, target_dict(new))
            d["warnings"].append(
                {
                    "code": "continuity_start",
                    "message": "fitted again from the path its marker's neighbouring frames "
                    f"predict, which explains the crops better (AIC lower by {gain:.1f})",
                }
            )
            d["seconds"] = float(old["seconds"]) + d["seconds"]
            d["id"], d["detection"] = tid, old["detection"]
            res["targets"] = [d if tg is old else tg for tg in res["targets"]]
            write_result(frame_path(out_dir, k), res)
    return report


def finish_sequence(
    seq: SequenceCapture,
    out_dir: str | Path,
    settings: Settings | None = None,
    link: LinkSettings | None = None,
    *,
    skipped_frames: Sequence[dict] = (),
    shapes: Shapes | None = None,
) -> dict:
    """After `fit_sequence`: link the frames (`link_sequence`); where a dot does not join
    its marker's neighbours, fit it again from their path (`repair_sequence`) and link
    again. Returns tracks.json's content."""
    settings = Settings() if settings is None else settings
    summary = link_sequence(seq, out_dir, link, skipped_frames=skipped_frames)
    todo = {(d["frame"], d["id"]): d for d in summary["sd_outliers"] + summary["discontinuous"]}
    if todo:
        n = len(todo)
        logger.info(
            "%d dot(s) do not continue their marker's motion or are far less certain than its "
            "other frames: fitting them again from the path their neighbours predict",
            n,
        )
        fixed = repair_sequence(seq, out_dir, settings, list(todo.values()), shapes=shapes)
        summary = link_sequence(seq, out_dir, link, skipped_frames=skipped_frames, repaired=fixed)
        kept = sum(r["kept"] for r in fixed)
        logger.info("%d of %d kept the fit from the neighbours' path", kept, n)
    return summary
