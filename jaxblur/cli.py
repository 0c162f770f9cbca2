"""The `jaxblur` command line: `jaxblur synth`, `jaxblur fit`, `jaxblur export`, `jaxblur demo`.

Every subcommand's arguments, the progress display and the demo's table live here; the
work itself is the library's (`synth.synthesize`, `pipeline.fit_capture`, `io`, `result`).
Errors in the input are reported as one line naming the culprit, not as a traceback;
warnings and the "jaxblur" logger's notes as one line each.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
import warnings
from pathlib import Path

from .fit import PATH_MODELS
from .result import CSV_COLUMNS
from .search import STARTS

# Exit status of every subcommand (argparse itself exits 2 on a usage error).
EXIT_OK, EXIT_NOT_ALL_GOOD, EXIT_USAGE, EXIT_BAD_INPUT, EXIT_INTERNAL = 0, 1, 2, 3, 4
EXIT_CODES = (
    "Exit status: 0 every dot fitted and judged good; 1 results written, but some dot is "
    "suspect or failed (its warnings say why); 2 usage error; 3 bad input (the file or key "
    "is named); 4 internal error (one line; the traceback with --debug)."
)
logger = logging.getLogger("jaxblur")


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r} is not a positive integer")
    return value


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not value > 0.0:
        raise argparse.ArgumentTypeError(f"{text!r} is not a positive number")
    return value


def _gain(text: str) -> float | str | None:
    if text in ("auto", "none"):
        return None if text == "none" else text
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not value >= 0.0:
        raise argparse.ArgumentTypeError(f"{text!r} is not 'auto', 'none' or a number ≥ 0")
    return value


# ----------------------------------------------------------------------------- progress
class Progress:
    """A one-line progress display on stderr, fed by `fit_capture`'s `DotEvent`s. On a
    terminal it redraws its line; into a file or pipe it writes whole lines only."""

    def __init__(self, label: str, enabled: bool = True, stream=None):
        self.label, self.enabled = label, enabled
        self.stream = sys.stderr if stream is None else stream
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.t0 = time.perf_counter()
        self.open = False

    def _line(self, text: str, final: bool) -> None:
        if not self.enabled:
            return
        if self.tty:
            end = "\n" if final else ""
            print(f"\r\033[K{text}", end=end, file=self.stream, flush=True)
            self.open = not final
        elif final:
            print(text, file=self.stream, flush=True)

    def __call__(self, event) -> None:
        el = time.perf_counter() - self.t0
        if event.stage == "compiling":
            text = f"{self.label}: 0/{event.total} (the first dot's fit compiles) {el:6.1f}s"
            self._line(text, False)
        elif event.stage == "refit":
            self.close()  # the note itself goes through the "jaxblur" logger
        else:
            f = event.fitted
            r = f.result
            note = (
                f"dot {f.id}: {f.model}, {int(r.steps)} steps"
                f"{'' if bool(r.converged) else ', NOT converged'}"
            )
            width = 24
            done = int(width * event.done / max(event.total, 1))
            bar = "#" * done + "." * (width - done)
            text = f"{self.label} [{bar}] {event.done}/{event.total} {el:6.1f}s {note}"
            self._line(text, event.done == event.total or not self.tty)

    def close(self) -> None:
        if self.enabled and self.tty and self.open:
            print(file=self.stream)
            self.open = False


# ----------------------------------------------------------------------------- fit
def _add_fit_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--moments", type=_positive_int, default=None, help="moments N (default: capture.json's)"
    )
    p.add_argument(
        "--path",
        default="poly",
        choices=PATH_MODELS,
        help="path model (default poly: the degree chosen per dot by AIC, then the arc, kept "
        "unless a polynomial's AIC is lower by more than --arc-margin)",
    )
    p.add_argument(
        "--solver", default="optimistix", choices=("optimistix", "jaxopt"), help="LM solver"
    )
    p.add_argument(
        "--max-steps", type=_positive_int, default=100, help="LM step limit (default 100)"
    )
    p.add_argument(
        "--psf",
        default="auto",
        choices=("auto", "fit", "none"),
        help="the optics' blur (PSF variance per camera): auto (default: fitted where the "
        "AIC says it is there), fit (always), none (a lens known sharp)",
    )
    p.add_argument(
        "--starts",
        default="views",
        choices=list(STARTS),
        help="starts per dot: views (default: each view's path, the stereo starts only where "
        "both fit badly), all (the four starts always), ends (the streak ends alone, fastest)",
    )
    p.add_argument(
        "--gain",
        type=_gain,
        default="auto",
        help="camera gain, gray levels per electron, to weight pixels by shot noise too; "
        "'auto' (default): estimated from the residuals, used where they show it; "
        "'none': every pixel at the background's noise",
    )
    p.add_argument(
        "--arc-margin",
        type=float,
        default=10.0,
        help="keep the arc unless a polynomial's AIC is lower by more than this (default 10)",
    )
    p.add_argument(
        "--misfit-rms",
        type=_positive_float,
        default=1.1,
        help="warn where a fit's residual RMS exceeds this multiple of the noise (default 1.1)",
    )
    p.add_argument(
        "--batch", action="store_true", help="fit all dots at once (vmapped, sharded over devices)"
    )
    p.add_argument(
        "--workers",
        type=_positive_int,
        default=None,
        help="threads for a dot's starts (default: the usable CPU cores, at most 4)",
    )
    p.add_argument(
        "-q", "--quiet", action="store_true", help="no progress display, warnings and errors only"
    )
    p.add_argument("-v", "--verbose", action="store_true", help="also debug messages")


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

            fitted = [done[k] for k in sorted(done)]
            write_result(out, result_dict(capture, fitted, [], settings, complete=False))
            logger.error("the fit failed: the %d dots fitted so far are in %s", len(done), out)
        raise
    finally:
        progress.close()


def _run_fit(args) -> int:
    from .io import check_output_path, load_capture, write_csv, write_result
    from .result import csv_rows, result_dict

    # Every output is checked before any fitting: a late failure must not lose the fit.
    out = check_output_path(args.out or (args.capture / "result.json"), "--out")
    csv_out = None if args.csv is None else check_output_path(args.csv, "--csv")
    plot_out = None if args.plot is None else check_output_path(args.plot, "--plot")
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
    if not fitted:
        raise ValueError(f"{args.capture}: no dot could be fitted ({len(skipped)} skipped)")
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
    if fitted[0].gain is not None:
        how = "estimated from the residuals" if args.gain == "auto" else "given"
        print(f"pixels weighted by shot noise too: gain {fitted[0].gain:.4g} ({how})")
    if plot_out is not None:
        from .plot import plot_fit

        plot_fit(capture, fitted, plot_out)
        print(f"wrote {plot_out}")
    for f in fitted:
        if f.quality != "good":
            codes = ", ".join(w["code"] for w in f.warnings)
            logger.warning("dot %s is %s (%s): see its warnings in %s", f.id, f.quality, codes, out)
    return EXIT_OK if good == len(fitted) else EXIT_NOT_ALL_GOOD


# ----------------------------------------------------------------------------- export
def _run_export(args) -> int:
    import json

    from .io import CaptureError, check_output_path, write_csv
    from .result import csv_rows

    out = check_output_path(args.csv, "--csv")
    try:
        result = json.loads(Path(args.result).read_text())
    except FileNotFoundError as e:
        raise CaptureError(f"{args.result}: not found") from e
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CaptureError(f"{args.result}: not valid JSON ({e})") from e
    try:
        rows = csv_rows(result)
    except (KeyError, TypeError, ValueError) as e:
        raise CaptureError(f"{args.result}: not a jaxblur result.json ({e!r} missing)") from e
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
    from .synth import CAPTURE_FILES, synthesize

    truth = synthesize(
        args.out,
        seed=args.seed,
        blur_px=args.blur,
        moments=args.moments,
        n_targets=args.targets,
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


def _add_synth_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("out", metavar="OUT", help="capture folder to write (created)")
    p.add_argument("--seed", type=int, required=True, help="random seed (rig jitter, paths, noise)")
    p.add_argument(
        "--blur", type=float, required=True, help="image blur of each dot in the left image (px)"
    )
    p.add_argument("--moments", type=_positive_int, default=16, help="moments N (default 16)")
    p.add_argument("--targets", type=_positive_int, default=1, help="number of dots (default 1)")
    p.add_argument("--bits", type=int, choices=(8, 16), default=8, help="bit depth (default 8)")
    p.add_argument(
        "--polarity", choices=("bright", "dark"), default="bright", help="default bright"
    )
    p.add_argument(
        "--noise", type=float, default=2.0, help="read noise σ in 8-bit gray levels (default 2)"
    )
    p.add_argument(
        "--psf",
        type=float,
        default=0.0,
        help="σ (px) of a Gaussian optical blur of the dots (default 0: none)",
    )
    p.add_argument("--hints", action="store_true", help="write per-dot hints in capture.json")
    p.set_defaults(func=_run_synth)


# ----------------------------------------------------------------------------- parser
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="jaxblur",
        description="3D intra-frame paths of motion-blurred dots from calibrated stereo pairs.",
        epilog=(
            "Compiled functions are kept in $JAXBLUR_CACHE_DIR (default "
            "~/.cache/jaxblur/xla; set it empty for no cache): a second run on crops of "
            "the same size skips most of the compilation. " + EXIT_CODES
        ),
    )
    from . import __version__

    p.add_argument("--version", action="version", version=f"jaxblur {__version__}")
    p.add_argument("--debug", action="store_true", help="show the traceback of an internal error")
    sub = p.add_subparsers(dest="command", required=True)
    synth = sub.add_parser(
        "synth", help="write a synthetic canonical capture folder with truth.json"
    )
    _add_synth_arguments(synth)
    synth.set_defaults(quiet=False, verbose=False)
    fit = sub.add_parser("fit", help="fit the paths of a capture folder")
    fit.add_argument(
        "capture", type=Path, help="capture folder (calibration.yaml, left/right.png, capture.json)"
    )
    fit.add_argument(
        "--out", type=Path, default=None, help="result.json path (default CAPTURE/result.json)"
    )
    fit.add_argument(
        "--plot", type=Path, default=None, help="write a PNG of observed/rendered/residual crops"
    )
    fit.add_argument(
        "--csv", type=Path, default=None, help="also write the paths as a CSV table (see export)"
    )
    fit.add_argument(
        "--left", type=Path, default=None, help="the left image (default: capture.json's, left.png)"
    )
    fit.add_argument(
        "--right", type=Path, default=None, help="the right image (default: capture.json's)"
    )
    fit.add_argument(
        "--calibration",
        type=Path,
        nargs="+",
        default=None,
        help="calibration file(s), read together (default: capture.json's, calibration.yaml)",
    )
    fit.add_argument(
        "--channel",
        choices=("gray", "red", "green", "blue"),
        default=None,
        help="the channel of colour images (gray: luminance; default: capture.json's)",
    )
    fit.add_argument(
        "--saturation",
        type=_positive_float,
        default=None,
        help="level (file units) at and above which pixels are masked (default: capture.json's, "
        "else the file's maximum, 255 or 65535)",
    )
    _add_fit_options(fit)
    fit.set_defaults(func=_run_fit)
    export = sub.add_parser(
        "export",
        help="a result.json as a CSV table, one row per dot and moment",
        epilog="Columns: " + ", ".join(CSV_COLUMNS) + ".",
    )
    export.add_argument("result", type=Path, help="a result.json written by jaxblur fit")
    export.add_argument("--csv", type=Path, required=True, help="the CSV file to write")
    export.set_defaults(func=_run_export, quiet=False, verbose=False)
    demo = sub.add_parser("demo", help="synthesise the canonical capture and fit it")
    demo.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    demo.add_argument(
        "--blur", type=float, default=15.0, help="blur in pixels (3–30 typical; default 15)"
    )
    demo.add_argument(
        "--targets", type=_positive_int, default=3, help="dots in the capture (default 3)"
    )
    demo.add_argument("--keep", type=Path, default=None, help="keep the capture folder here")
    _add_fit_options(demo)
    demo.set_defaults(func=_run_demo)
    return p


def _one_line(message, category, filename, lineno, line=None) -> str:
    """A warning as a measurement tool prints it: one line, no source echo."""
    return f"jaxblur: warning: {message}\n"


def _logging(args) -> logging.Handler:
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("jaxblur: %(message)s"))
    level = logging.DEBUG if args.verbose else logging.WARNING if args.quiet else logging.INFO
    logger.addHandler(handler)
    logger.setLevel(level)
    return handler


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from ._config import enable_compile_cache
    from .io import CaptureError

    handler = _logging(args)
    formatwarning, warnings.formatwarning = warnings.formatwarning, _one_line
    try:
        # Each command is a new process that would compile its fit again: keep the compiled
        # functions on disk (JAXBLUR_CACHE_DIR; empty for none).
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
        logger.removeHandler(handler)


if __name__ == "__main__":
    sys.exit(main())
