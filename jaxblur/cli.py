"""The `jaxblur` command line: `jaxblur synth`, `jaxblur fit`, `jaxblur export`, `jaxblur demo`.

Every subcommand's arguments, the progress display and the demo's table live here; the
work itself is the library's (`synth.synthesize`, `pipeline.fit_capture`, `io`, `result`).
Errors in the input are reported as one line naming the culprit, not as a traceback;
warnings and the "jaxblur" logger's notes as one line each.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import threading
import time
import warnings
from pathlib import Path

# The parser needs no JAX: these are plain data (`formats`), and the two tuples below are
# `fit.PATH_MODELS` and the keys of `search.STARTS` (tests/test_cli.py checks that they agree).
from .formats import CHANNELS, CSV_COLUMNS

PATH_MODELS = ("poly", "spline", "free", "arc")
STARTS = ("views", "ends", "all")

# Exit status of every subcommand (argparse itself exits 2 on a usage error).
EXIT_OK, EXIT_NOT_ALL_GOOD, EXIT_USAGE, EXIT_BAD_INPUT, EXIT_INTERNAL = 0, 1, 2, 3, 4
EXIT_CODES = """exit status:
  0  every dot fitted and judged good (the other commands: done)
  1  results written, but some dot is suspect or failed, or did not converge, or none
     could be fitted (a line names each and its warning codes or skip reasons)
  2  usage error (a flag or value that makes no sense)
  3  bad input: a file or key of the capture, no dot found or matched, an output path
     that cannot be written (one line names it; outputs are checked before any fitting)
  4  internal error (one line; --debug shows the traceback)"""
logger = logging.getLogger("jaxblur")


class _Formatter(argparse.RawDescriptionHelpFormatter):
    """Help as written: the epilog's lines kept, each flag's help with its default."""

    def __init__(self, prog: str) -> None:
        super().__init__(prog, max_help_position=32)


def _number(text: str, *, integer: bool, low: float, strict: bool, what: str):
    try:
        value = int(text) if integer else float(text)
    except ValueError:
        value = None
    if value is None or not math.isfinite(value) or value < low or (strict and value == low):
        raise argparse.ArgumentTypeError(f"{text!r} is not {what}")
    return value


def _positive_int(text: str) -> int:
    return _number(text, integer=True, low=1, strict=False, what="a positive integer")


def _count(text: str) -> int:
    return _number(text, integer=True, low=0, strict=False, what="an integer ≥ 0")


def _positive_float(text: str) -> float:
    return _number(text, integer=False, low=0.0, strict=True, what="a positive number")


def _non_negative(text: str) -> float:
    return _number(text, integer=False, low=0.0, strict=False, what="a number ≥ 0")


def _gain(text: str) -> float | str | None:
    if text in ("auto", "none"):
        return None if text == "none" else text
    try:
        return _non_negative(text)
    except argparse.ArgumentTypeError:
        why = f"{text!r} is not 'auto', 'none' or a number ≥ 0"
        raise argparse.ArgumentTypeError(why) from None


# ----------------------------------------------------------------------------- progress
class Progress:
    """`fit_capture`'s `DotEvent`s as a progress display on `stream` (stderr).

    On a terminal: a tqdm bar, which shows the compile phase ("compiling the fit for
    64×64 crops …") with its clock running, then one step per dot. Into a file or a pipe
    (tqdm's ``disable=None``): one plain line per event and no carriage return.
    """

    def __init__(self, label: str, enabled: bool = True, stream=None):
        self.label, self.enabled = label, enabled
        self.stream = sys.stderr if stream is None else stream
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.t0 = time.perf_counter()
        self.bar = None
        self._ticker: threading.Event | None = None

    def _line(self, text: str) -> None:
        if self.enabled:
            print(f"{self.label}: {text}", file=self.stream, flush=True)

    def _open(self, total: int, status: str) -> None:
        from tqdm import tqdm

        self.close()
        self.bar = tqdm(
            total=total, desc=self.label, unit="dot", file=self.stream, disable=None, leave=True
        )
        self.bar.set_postfix_str(status)
        # tqdm redraws on updates only: keep its clock running through a long compilation.
        stop = self._ticker = threading.Event()
        bar = self.bar

        def tick() -> None:
            while not stop.wait(0.5):
                bar.refresh()

        threading.Thread(target=tick, daemon=True).start()

    def __call__(self, event) -> None:
        if not self.enabled:
            return
        if event.stage == "compiling":
            size = getattr(event, "crop_px", None)  # a DotEvent has it; a caller's may not
            crops = f" for {size[0]}×{size[1]} crops" if size else ""
            status = f"compiling the fit{crops} (the first dot; the others reuse it) …"
            if self.tty:
                self._open(event.total, status)
            else:
                self._line(f"0/{event.total} dots, {status}")
        elif event.stage == "refit":
            self.close()  # the note itself goes through the "jaxblur" logger
        else:
            f = event.fitted
            r = f.result
            note = (
                f"dot {f.id}: {f.model}, {int(r.steps)} steps"
                f"{'' if bool(r.converged) else ', NOT converged'}"
            )
            if self.tty:
                if self.bar is None:
                    self._open(event.total, "")
                self.bar.set_postfix_str(note, refresh=False)
                self.bar.update(event.done - self.bar.n)
                if event.done >= event.total:
                    self.close()
            else:
                el = time.perf_counter() - self.t0
                self._line(f"{event.done}/{event.total} dots, {el:.1f} s, {note}")

    def close(self) -> None:
        if self._ticker is not None:
            self._ticker.set()
            self._ticker = None
        if self.bar is not None:
            self.bar.close()
            self.bar = None


# ----------------------------------------------------------------------------- fit
def _add_fit_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--moments",
        type=_positive_int,
        default=None,
        metavar="N",
        help="moments N of each path (default: capture.json's, else 16)",
    )
    p.add_argument(
        "--path",
        default="poly",
        choices=PATH_MODELS,
        help="path model (default: poly, the degree chosen per dot by AIC, then the arc, kept "
        "unless a polynomial's AIC is lower by more than --arc-margin)",
    )
    p.add_argument(
        "--solver",
        default="optimistix",
        choices=("optimistix", "jaxopt"),
        help="the Levenberg–Marquardt solver (default: %(default)s)",
    )
    p.add_argument(
        "--max-steps",
        type=_positive_int,
        default=100,
        metavar="N",
        help="LM step limit per stage (default: %(default)s)",
    )
    p.add_argument(
        "--psf",
        default="auto",
        choices=("auto", "fit", "none"),
        help="the optics' blur (PSF variance per camera): auto, fitted where the AIC says it "
        "is there; fit, always; none, a lens known sharp (default: %(default)s)",
    )
    p.add_argument(
        "--starts",
        default="views",
        choices=STARTS,
        help="starts per dot: views, each view's path and the stereo starts only where both "
        "fit badly; all, the four starts always; ends, the streak ends alone, fastest "
        "(default: %(default)s)",
    )
    p.add_argument(
        "--gain",
        type=_gain,
        default="auto",
        metavar="auto|none|G",
        help="camera gain, gray levels per electron, to weight pixels by shot noise too; "
        "auto: estimated from the residuals, used where they show it; none: every pixel at "
        "the background's noise (default: %(default)s)",
    )
    p.add_argument(
        "--arc-margin",
        type=_non_negative,
        default=10.0,
        metavar="A",
        help="keep the arc unless a polynomial's AIC is lower by more than this "
        "(default: %(default)g)",
    )
    p.add_argument(
        "--misfit-rms",
        type=_positive_float,
        default=1.1,
        metavar="K",
        help="a dot whose residual RMS exceeds K × the noise σ is suspect (default: %(default)g)",
    )
    p.add_argument(
        "--batch",
        action="store_true",
        help="fit all dots at once, vmapped and sharded over the devices (default: one by one)",
    )
    p.add_argument(
        "--workers",
        type=_positive_int,
        default=None,
        metavar="N",
        help="threads for a dot's starts (default: the usable CPU cores, at most 4)",
    )
    talk = p.add_mutually_exclusive_group()
    talk.add_argument(
        "-q",
        "--quiet",
        action="store_true",
        help="no progress display: warnings and errors only (default: progress on stderr)",
    )
    talk.add_argument(
        "-v", "--verbose", action="store_true", help="debug messages too (default: off)"
    )


def _settings(args):
    from .fit import FitConfig
    from .pipeline import Settings
    from .search import SearchSettings

    return Settings(
        fit=FitConfig(path=args.path, solver=args.solver, max_steps=args.max_steps, psf=args.psf),
        search=SearchSettings(
            starts=args.starts, arc_aic_margin=args.arc_margin, workers=args.workers
        ),
        moments=args.moments,
        gain=args.gain,
        batch=args.batch,
        misfit_rms=args.misfit_rms,
    )


def _fit(capture, settings, args, out=None):
    """`fit_capture` with the progress display; if it fails after some dots were fitted,
    those are written to `out` (marked incomplete) before the error goes on."""
    from .pipeline import fit_capture

    progress = Progress("fitting dots", enabled=not args.quiet)
    done = {}

    def on_dot(event):
        if event.fitted is not None:
            done[event.fitted.id] = event.fitted
        progress(event)

    try:
        return fit_capture(capture, settings, on_dot=on_dot)
    except BaseException:
        if out is not None and done:
            from .io import write_result
            from .result import result_dict

            fitted = list(done.values())  # in the order they were fitted
            write_result(out, result_dict(capture, fitted, [], settings, complete=False))
            logger.error("the fit failed: the %d dots fitted so far are in %s", len(done), out)
        raise
    finally:
        progress.close()


def _need_matplotlib() -> None:
    import importlib.util

    if importlib.util.find_spec("matplotlib") is None:
        from .io import CaptureError

        raise CaptureError(
            "--plot draws with matplotlib, which is not installed: "
            "pip install matplotlib (or jaxblur[plot])"
        )


def _frame_progress(enabled: bool, total: int):
    """A per-frame progress display for `fit_sequence` (tqdm on a terminal, plain lines
    into a file)."""
    from tqdm import tqdm

    bar = tqdm(total=total, desc="fitting frames", unit="frame", disable=None or not enabled)
    tty = not bar.disable
    t0 = time.perf_counter()

    def on_frame(event) -> None:
        note = (
            f"frame {event.frame}: {event.stage}"
            + (f", {event.dots} dots, {event.seconds:.1f} s" if event.stage == "fitted" else "")
            + (f", {event.compiled} compilations" if event.compiled else "")
        )
        if tty:
            bar.set_postfix_str(note, refresh=False)
            bar.update(1)
        elif enabled:
            el = time.perf_counter() - t0
            print(f"fitting frames: {event.done}/{total}, {el:.1f} s, {note}", file=sys.stderr)

    return on_frame, bar


def _distributed(args) -> tuple[int, int]:
    """(this process's index, the process count), after `jax.distributed.initialize` where
    --processes > 1."""
    if args.processes <= 1:
        return 0, 1
    if args.process_id >= args.processes:
        from .io import CaptureError

        raise CaptureError(
            f"--process-id {args.process_id} must be below --processes {args.processes}"
        )
    import jax

    jax.distributed.initialize(
        coordinator_address=args.coordinator,
        num_processes=args.processes,
        process_id=args.process_id,
    )
    return jax.process_index(), jax.process_count()


# A process waits this long for the others to finish their frames (a day: a long
# sequence's share can take hours).
_PEERS_TIMEOUT_MS = 24 * 3600 * 1000


def _gather_skipped(skipped: list[dict], index: int, count: int) -> list[dict]:
    """Every process's skipped frames, on process 0, once all have finished (through the
    jax.distributed coordinator's key-value store and barrier: no collective, so a process
    may wait for hours while the others fit)."""
    if count == 1:
        return skipped
    import json

    # JAX's own multi-host checkpointing waits on this client the same way.
    from jax._src import distributed

    client = distributed.global_state.client
    client.key_value_set(f"jaxblur/skipped/{index}", json.dumps(skipped))
    client.wait_at_barrier("jaxblur/frames-fitted", timeout_in_ms=_PEERS_TIMEOUT_MS)
    if index != 0:
        return []
    out = []
    for i in range(count):
        out += json.loads(client.blocking_key_value_get(f"jaxblur/skipped/{i}", 60_000))
    return out


def _run_fit_sequence(args) -> int:
    from .io import CaptureError, check_output_path, load_sequence
    from .sequence import finish_sequence, fit_sequence, process_frames

    flags = (("--left", args.left), ("--right", args.right), ("--csv", args.csv))
    for flag, value in flags + (("--plot", args.plot or None),):
        if value is not None:
            raise CaptureError(
                f"{flag}: {args.capture} is a sequence (capture.json's `sequence` names the "
                "frames; its table is DIR/trajectories.csv, and notebooks/05_sequence.ipynb "
                "plots it)"
            )
    out_dir = args.out or (args.capture / "results")
    if out_dir.exists() and not out_dir.is_dir():
        raise CaptureError(f"{out_dir}: --out of a sequence is a folder, and this is a file")
    # Checked before any fitting, as for a single pair.
    check_output_path(out_dir / "trajectories.csv", "--out")
    # Before anything touches JAX: jax.distributed must start before its backend does.
    index, count = _distributed(args)
    seq = load_sequence(
        args.capture,
        calibration=args.calibration,
        channel=args.channel,
        saturation=args.saturation,
    )
    mine = process_frames(seq.frames, index, count, args.chain)
    settings = _settings(args)
    on_frame, bar = _frame_progress(not args.quiet, len(mine))
    try:
        run = fit_sequence(
            seq,
            out_dir,
            settings,
            frames=mine,
            resume=not args.no_resume,
            on_frame=on_frame,
            chain=args.chain,
        )
    finally:
        bar.close()
    msg = (
        f"fitted {len(run.fitted)} frames, kept {len(run.resumed)} already fitted, "
        f"{len(run.skipped)} skipped, {run.seconds:.1f} s, {run.compile_count} compilations"
    )
    print(msg if count == 1 else f"process {index}/{count}: {msg}")
    # Every process writes the frames it was given; the first links them all.
    skipped = _gather_skipped(list(run.skipped), index, count)
    if index != 0:
        return EXIT_OK
    summary = finish_sequence(seq, out_dir, settings, skipped_frames=skipped, shapes=run.shapes)
    n_dots, good = summary["dot_frames"], summary["good"]
    print(
        f"wrote {out_dir}/: {summary['frames_fitted']} frame files, trajectories.csv of "
        f"{len(summary['tracks'])} markers ({n_dots} dot-frames, {good} good, "
        f"{summary['direction_resolved']} with their direction resolved), "
        f"{summary['frames_skipped']} frames skipped (skipped_frames.json)"
    )
    if summary["frames_skipped"]:
        logger.warning(
            "%d frames skipped: see %s", summary["frames_skipped"], out_dir / "skipped_frames.json"
        )
    return (
        EXIT_OK
        if (good == n_dots and not summary["frames_skipped"] and n_dots)
        else EXIT_NOT_ALL_GOOD
    )


def _run_fit(args) -> int:
    from .io import check_output_path, is_sequence, load_capture, write_csv, write_result
    from .result import csv_rows, result_dict

    if is_sequence(args.capture):
        return _run_fit_sequence(args)

    # Every output is checked before any fitting: a late failure must not lose the fit.
    out = check_output_path(args.out or (args.capture / "result.json"), "--out")
    csv_out = None if args.csv is None else check_output_path(args.csv, "--csv")
    if args.plot:
        _need_matplotlib()
        from .plot import figure_paths

        check_output_path(figure_paths(out, [])[0], "--plot")
    capture = load_capture(
        args.capture,
        left=args.left,
        right=args.right,
        calibration=args.calibration,
        channel=args.channel,
        saturation=args.saturation,
    )
    settings = _settings(args)
    fitted, skipped = _fit(capture, settings, args, out)
    result = result_dict(capture, fitted, skipped, settings)
    write_result(out, result)
    ok = sum(bool(f.result.converged) for f in fitted)
    good = sum(f.quality == "good" for f in fitted)
    print(
        f"wrote {out}: {len(fitted)} dots fitted ({ok} converged, {good} good), "
        f"{len(skipped)} skipped"
    )
    if csv_out is not None:
        write_csv(csv_out, CSV_COLUMNS, csv_rows(result))
        print(f"wrote {csv_out}")
    if fitted and fitted[0].gain is not None:
        how = "estimated from the residuals" if args.gain == "auto" else "given"
        print(f"pixels weighted by shot noise too: gain {fitted[0].gain:.4g} ({how})")
    if args.plot:
        from .plot import write_figures

        paths = write_figures(capture, fitted, out, skipped=skipped)
        print(f"wrote {paths[0]} and {len(paths) - 1} figure(s) of single dots beside it")
    for f in fitted:
        if f.quality != "good":
            codes = ", ".join(w["code"] for w in f.warnings)
            logger.warning("dot %s is %s (%s): see its warnings in %s", f.id, f.quality, codes, out)
    if not fitted:
        # Nothing measured (every dot skipped, e.g. touching pairs): the result lists why.
        reasons = ", ".join(sorted({str(s["reason"]) for s in skipped}))
        logger.warning("no dot was fitted (skipped: %s): see %s", reasons, out)
        return EXIT_NOT_ALL_GOOD
    return EXIT_OK if good == len(fitted) else EXIT_NOT_ALL_GOOD


# ----------------------------------------------------------------------------- export
def _run_export(args) -> int:
    import json

    from .formats import problem
    from .io import CaptureError, check_output_path, write_csv
    from .result import csv_rows

    out = check_output_path(args.csv, "--csv")
    try:
        result = json.loads(Path(args.result).read_text())
    except FileNotFoundError as e:
        raise CaptureError(f"{args.result}: not found") from e
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CaptureError(f"{args.result}: not valid JSON ({e})") from e
    why = problem(result, "result")
    if why is not None:
        raise CaptureError(f"{args.result}: not a jaxblur result.json: {why}")
    rows = csv_rows(result)
    write_csv(out, CSV_COLUMNS, rows)
    print(f"wrote {out}: {len(rows)} rows ({len(result['targets'])} dots)")
    return EXIT_OK


# ----------------------------------------------------------------------------- demo
def _run_demo(args) -> int:
    import tempfile

    import numpy as np

    from .io import load_capture, write_result
    from .metrics import path_error
    from .result import result_dict
    from .synth import synthesize

    with tempfile.TemporaryDirectory() as tmp:
        folder = args.keep or Path(tmp) / "capture"
        print(f"synthesising the canonical capture ({args.targets} dots, {args.blur} px blur) ...")
        # The truth at the moments the fit reports (path_error compares moment by moment).
        truth = synthesize(
            folder,
            seed=args.seed,
            blur_px=args.blur,
            n_targets=args.targets,
            moments=args.moments or 16,
        )
        capture = load_capture(folder)
        settings = _settings(args)
        fitted, skipped = _fit(capture, settings, args)
        write_result(folder / "result.json", result_dict(capture, fitted, skipped, settings))
        true_paths = [np.array([m["D_mm"] for m in tt["moments"]]) for tt in truth["targets"]]
        head = ("dot", "initial mm", "fitted mm", "CRLB mm", "model", "steps", "conv", "s")
        widths = (3, 10, 10, 8, 6, 5, 5, 6)
        print(" ".join(f"{h:>{w}}" for h, w in zip(head, widths, strict=True)))
        for f in fitted:
            # The truth dot nearest to this fit (detection order need not be synthesis order).
            D = np.asarray(f.result.D)
            errs = [path_error(D, tp) for tp in true_paths]
            j = int(np.argmin(errs))
            e0 = path_error(np.asarray(f.result.D0), true_paths[j])
            print(
                f"{f.id:>3} {e0:>10.4f} {errs[j]:>10.4f} {float(f.result.crlb_mm):>8.4f} "
                f"{f.model:>6} {int(f.result.steps):>5} {str(bool(f.result.converged)):>5} "
                f"{f.seconds:>6.2f}"
            )
        if skipped:
            print(f"skipped: {skipped}")
        if args.keep:
            print(f"capture and result.json kept in {folder}")
    return 0


# ----------------------------------------------------------------------------- synth
def _run_synth(args) -> int:
    if args.frames is not None or _sequence_flags(args):
        return _run_synth_sequence(args)
    from .synth import CAPTURE_FILES, synthesize

    truth = synthesize(
        args.out,
        seed=args.seed,
        blur_px=args.blur,
        moments=args.moments,
        n_targets=1 if args.targets is None else args.targets,
        bits=args.bits,
        polarity=args.polarity,
        noise_sigma=args.noise,
        hints=args.hints,
        psf_sigma_px=args.psf,
    )
    blurs = ", ".join(f"{t['blur_px']:.1f}" for t in truth["targets"])
    print(f"wrote {args.out}/ ({', '.join(CAPTURE_FILES)})")
    print(
        f"{len(truth['targets'])} {truth['polarity']} dot(s), blur {blurs} px, "
        f"{truth['moments']} moments, {truth['bits']}-bit, noise σ {truth['noise_sigma']:g} "
        f"gray levels, seed {truth['seed']}{', hints' if args.hints else ''}"
    )
    return 0


# The flags that describe a sequence; each needs --frames.
_SEQUENCE_FLAGS = {
    "frame_rate": "--frame-rate",
    "exposure": "--exposure",
    "motion": "--motion",
    "first": "--first",
}


def _sequence_flags(args) -> list[str]:
    return [flag for key, flag in _SEQUENCE_FLAGS.items() if getattr(args, key) is not None]


def _check_sequence_arguments(args) -> None:
    """The usage errors argparse cannot see flag by flag (exit 2, as argparse's own)."""
    error = args.synth_parser.error
    if args.frames is None:
        error(f"{', '.join(_sequence_flags(args))}: only with --frames (a sequence)")
    needed = {"--frame-rate": args.frame_rate, "--exposure": args.exposure}
    missing = [flag for flag, value in needed.items() if value is None]
    if missing:
        error(f"--frames needs {' and '.join(missing)}")
    if args.hints:
        error("--hints: not with --frames (a sequence's capture.json has no hints)")
    period = 1.0 / args.frame_rate
    if args.exposure > period * (1.0 + 1e-9):
        error(
            f"--exposure {args.exposure:g} s is longer than the frame period "
            f"1/--frame-rate = {period:g} s"
        )


def _run_synth_sequence(args) -> int:
    _check_sequence_arguments(args)
    from .synth import SEQUENCE_FILES, synthesize_sequence

    truth = synthesize_sequence(
        args.out,
        seed=args.seed,
        blur_px=args.blur,
        frames=args.frames,
        frame_rate_hz=args.frame_rate,
        exposure_s=args.exposure,
        motion=args.motion or "disc",
        n_markers=3 if args.targets is None else args.targets,
        moments=args.moments,
        first=args.first or 0,
        bits=args.bits,
        polarity=args.polarity,
        noise_sigma=args.noise,
        psf_sigma_px=args.psf,
    )
    first, count = truth["first"], truth["count"]
    print(
        f"wrote {args.out}/ ({', '.join(SEQUENCE_FILES)}, cam0/ and cam1/: frames "
        f"{first:06d}–{first + count - 1:06d})"
    )
    blurs = [t["blur_px"] for f in truth["frames"] for t in f["targets"]]
    print(
        f"{len(truth['markers'])} {truth['polarity']} markers on a {truth['motion']}, "
        f"{count} frames at {truth['frame_rate_hz']:g} Hz, exposure {truth['exposure_s']:g} s, "
        f"blur {min(blurs):.1f}–{max(blurs):.1f} px, {truth['moments']} moments, "
        f"{truth['bits']}-bit, noise σ {truth['noise_sigma']:g} gray levels, seed {truth['seed']}"
    )
    return 0


def _add_synth_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("out", metavar="OUT", help="capture folder to write (created)")
    p.add_argument(
        "--seed",
        type=_count,
        required=True,
        help="random seed, an integer ≥ 0: rig jitter, paths, noise (required)",
    )
    p.add_argument(
        "--blur",
        type=_non_negative,
        required=True,
        metavar="PX",
        help="image blur of each dot in the left image, px; 0 for a still dot (required)",
    )
    p.add_argument(
        "--moments",
        type=_positive_int,
        default=16,
        metavar="N",
        help="moments N (default: %(default)s)",
    )
    p.add_argument(
        "--targets",
        type=_positive_int,
        default=None,
        metavar="K",
        help="number of dots (default: 1; with --frames, markers on the part, default: 3)",
    )
    p.add_argument(
        "--bits", type=int, choices=(8, 16), default=8, help="bit depth (default: %(default)s)"
    )
    p.add_argument(
        "--polarity",
        choices=("bright", "dark"),
        default="bright",
        help="dots brighter or darker than the background (default: %(default)s)",
    )
    p.add_argument(
        "--noise",
        type=_non_negative,
        default=2.0,
        metavar="SIGMA",
        help="read noise σ in 8-bit gray levels (default: %(default)g)",
    )
    p.add_argument(
        "--psf",
        type=_non_negative,
        default=0.0,
        metavar="SIGMA_PX",
        help="σ (px) of a Gaussian optical blur of the dots (default: 0, none)",
    )
    p.add_argument(
        "--hints",
        action="store_true",
        help="write per-dot hints in capture.json (default: none, every dot is found)",
    )
    seq = p.add_argument_group(
        "sequence",
        "with --frames, a stereo video of markers on one moving part (cam0/, cam1/, "
        "truth_trajectories.csv); --frame-rate and --exposure are then required",
    )
    seq.add_argument(
        "--frames",
        type=_positive_int,
        default=None,
        metavar="N",
        help="write a sequence of N frames (default: a single pair)",
    )
    seq.add_argument(
        "--frame-rate",
        type=_positive_float,
        default=None,
        metavar="HZ",
        help="frames per second (required with --frames)",
    )
    seq.add_argument(
        "--exposure",
        type=_positive_float,
        default=None,
        metavar="S",
        help="exposure of each frame, seconds, at most 1/--frame-rate (required with --frames)",
    )
    seq.add_argument(
        "--motion",
        choices=("disc", "beam"),
        default=None,
        help="a spinning disc or a vibrating cantilever (default: disc)",
    )
    seq.add_argument(
        "--first",
        type=_count,
        default=None,
        metavar="K",
        help="number of the first frame, in its files' names (default: 0)",
    )
    p.set_defaults(func=_run_synth, synth_parser=p)


# ----------------------------------------------------------------------------- parser
def build_parser() -> argparse.ArgumentParser:
    """The parser of every subcommand. It imports nothing that computes (no JAX, no
    OpenCV), so ``jaxblur --help`` and usage errors answer at once."""
    from . import __version__

    p = argparse.ArgumentParser(
        prog="jaxblur",
        description="3D intra-frame paths of motion-blurred dots from calibrated stereo pairs.",
        epilog=(
            "Compiled functions are kept in $JAXBLUR_CACHE_DIR (default ~/.cache/jaxblur/xla;\n"
            "set it empty for no cache): a second run on crops of the same size skips most\n"
            "of the compilation.\n\n" + EXIT_CODES
        ),
        formatter_class=_Formatter,
    )
    p.add_argument("--version", action="version", version=f"jaxblur {__version__}")
    p.add_argument(
        "--debug",
        action="store_true",
        help="show the traceback of an internal error (default: one line)",
    )
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    synth = sub.add_parser(
        "synth",
        help="write a synthetic canonical capture folder with truth.json",
        description="Write a synthetic canonical capture folder (docs/results.md) with its "
        "truth.json.",
        epilog=EXIT_CODES,
        formatter_class=_Formatter,
    )
    _add_synth_arguments(synth)
    synth.set_defaults(quiet=False, verbose=False)
    fit = sub.add_parser(
        "fit",
        help="fit the paths of a capture folder",
        description="Fit the path of every dot of a capture folder (docs/formats.md) and "
        "write result.json.",
        epilog=EXIT_CODES,
        formatter_class=_Formatter,
    )
    fit.add_argument(
        "capture",
        type=Path,
        metavar="CAPTURE",
        help="capture folder: capture.json, the calibration and the two images",
    )
    fit.add_argument(
        "--out",
        type=Path,
        default=None,
        metavar="FILE",
        help="the result.json to write (default: CAPTURE/result.json); for a sequence, the "
        "folder of its frame files and trajectories.csv (default: CAPTURE/results)",
    )
    fit.add_argument(
        "--plot",
        action="store_true",
        help="also write figures beside result.json: RESULT_overview.png (every dot) and "
        "RESULT_dot_ID.png (one per dot: crops, path with uncertainty ellipses, 3-D view; "
        "needs matplotlib) (default: none)",
    )
    fit.add_argument(
        "--csv",
        type=Path,
        default=None,
        metavar="CSV",
        help="also write the paths as a CSV table, as `jaxblur export` does (default: none)",
    )
    fit.add_argument(
        "--left",
        type=Path,
        default=None,
        metavar="IMG",
        help="the left image (default: capture.json's images.left, else CAPTURE/left.png)",
    )
    fit.add_argument(
        "--right",
        type=Path,
        default=None,
        metavar="IMG",
        help="the right image (default: capture.json's images.right, else CAPTURE/right.png)",
    )
    fit.add_argument(
        "--calibration",
        type=Path,
        nargs="+",
        default=None,
        metavar="FILE",
        help="calibration file(s), read together (default: capture.json's calibration, "
        "else CAPTURE/calibration.yaml)",
    )
    fit.add_argument(
        "--channel",
        choices=CHANNELS,
        default=None,
        help="the channel of colour images; gray: the luminance (default: capture.json's)",
    )
    fit.add_argument(
        "--saturation",
        type=_positive_float,
        default=None,
        metavar="LEVEL",
        help="level (file units) at and above which pixels are masked (default: "
        "capture.json's, else the file's maximum, 255 or 65535)",
    )
    seq = fit.add_argument_group(
        "sequences", "for a capture.json with a `sequence` (--out is then a folder)"
    )
    seq.add_argument(
        "--no-resume",
        action="store_true",
        help="fit every frame again (default: keep the frame files of an earlier run with "
        "the same settings)",
    )
    seq.add_argument(
        "--chain",
        type=_positive_int,
        default=8,
        metavar="K",
        help="frames in a run: each frame after a run's first is fitted first from the "
        "paths its previous frame predicts, and searched from the single pair's starts "
        "only where that fit is bad; 1: every frame searched alone (default: %(default)s)",
    )
    seq.add_argument(
        "--processes",
        type=_positive_int,
        default=1,
        metavar="P",
        help="processes sharing the frames, started alike on each host with its own "
        "--process-id (jax.distributed; default: %(default)s)",
    )
    seq.add_argument(
        "--process-id",
        type=_count,
        default=0,
        metavar="I",
        help="this process's index, 0 … P − 1 (default: %(default)s)",
    )
    seq.add_argument(
        "--coordinator",
        default="127.0.0.1:12355",
        metavar="HOST:PORT",
        help="the address of process 0, where the processes meet (default: %(default)s)",
    )
    _add_fit_options(fit)
    fit.set_defaults(func=_run_fit)
    export = sub.add_parser(
        "export",
        help="a result.json as a CSV table, one row per dot and moment",
        description="Write a result.json as a CSV table, one row per dot and moment.",
        epilog="columns: " + ", ".join(CSV_COLUMNS) + "\n\n" + EXIT_CODES,
        formatter_class=_Formatter,
    )
    export.add_argument("result", type=Path, metavar="RESULT", help="a result.json of jaxblur fit")
    export.add_argument(
        "--csv", type=Path, required=True, metavar="CSV", help="the CSV file to write (required)"
    )
    export.set_defaults(func=_run_export, quiet=False, verbose=False)
    demo = sub.add_parser(
        "demo",
        help="synthesise the canonical capture and fit it",
        description="Synthesise the canonical capture in a temporary folder, fit it and "
        "print each dot's errors against the truth.",
        epilog=EXIT_CODES,
        formatter_class=_Formatter,
    )
    demo.add_argument(
        "--seed", type=_count, default=0, help="random seed, ≥ 0 (default: %(default)s)"
    )
    demo.add_argument(
        "--blur",
        type=_positive_float,
        default=15.0,
        metavar="PX",
        help="blur in pixels, 3–30 typical (default: %(default)g)",
    )
    demo.add_argument(
        "--targets",
        type=_positive_int,
        default=3,
        metavar="K",
        help="dots in the capture (default: %(default)s)",
    )
    demo.add_argument(
        "--keep",
        type=Path,
        default=None,
        metavar="DIR",
        help="keep the capture folder and its result.json here (default: a temporary folder)",
    )
    _add_fit_options(demo)
    demo.set_defaults(func=_run_demo)
    return p


# The commands that compute with JAX (and so load its compiled-function cache).
_JAX_COMMANDS = ("synth", "fit", "demo")


def _one_line(message, category, filename, lineno, line=None) -> str:
    """A warning as a measurement tool prints it: one line, no source echo."""
    return f"jaxblur: warning: {message}\n"


class _LineHandler(logging.StreamHandler):
    """The "jaxblur" logger's lines on stderr, written past any progress bar (tqdm.write)."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            from tqdm import tqdm

            tqdm.write(self.format(record), file=self.stream)
        except Exception:  # pragma: no cover - as logging.StreamHandler does
            self.handleError(record)


def _show_past_bar(message, category, filename, lineno, file=None, line=None) -> None:
    """On a terminal, a warning written past any progress bar, which is drawn again below."""
    from tqdm import tqdm

    tqdm.write(_one_line(message, category, filename, lineno).rstrip("\n"), file=sys.stderr)


def _logging(args) -> logging.Handler:
    handler = _LineHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("jaxblur: %(message)s"))
    level = logging.DEBUG if args.verbose else logging.WARNING if args.quiet else logging.INFO
    logger.addHandler(handler)
    logger.setLevel(level)
    return handler


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from .io import CaptureError

    handler = _logging(args)
    formatwarning, warnings.formatwarning = warnings.formatwarning, _one_line
    showwarning = warnings.showwarning
    if getattr(sys.stderr, "isatty", lambda: False)():
        warnings.showwarning = _show_past_bar
    try:
        if args.command in _JAX_COMMANDS:
            from ._config import enable_compile_cache

            # Each command is a new process that would compile its fit again: keep the
            # compiled functions on disk (JAXBLUR_CACHE_DIR; empty for none).
            enable_compile_cache()
        return int(args.func(args) or 0)
    except (CaptureError, FileNotFoundError, ValueError) as e:
        print(f"jaxblur {args.command}: error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print(f"jaxblur {args.command}: interrupted", file=sys.stderr)
        return EXIT_INTERNAL
    except Exception as e:
        if args.debug:
            raise
        print(
            f"jaxblur {args.command}: internal error: {type(e).__name__}: {e} (--debug for "
            "the traceback)",
            file=sys.stderr,
        )
        return EXIT_INTERNAL
    finally:
        warnings.formatwarning = formatwarning
        warnings.showwarning = showwarning
        logger.removeHandler(handler)


if __name__ == "__main__":
    sys.exit(main())
