"""The `jaxblur` command line: `jaxblur synth`, `jaxblur fit`, `jaxblur demo`.

Each subcommand's work lives in the library (synth, fit, io); this file only parses
arguments and reports errors as one clear line instead of a traceback.
"""

from __future__ import annotations

import argparse
import sys


def _build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="jaxblur",
        description="3D intra-frame paths of motion-blurred dots from calibrated stereo pairs.",
        epilog=(
            "Compiled functions are kept in $JAXBLUR_CACHE_DIR (default "
            "~/.cache/jaxblur/xla; set it empty for no cache): a second run on crops of "
            "the same size skips most of the compilation."
        ),
    )
    sub = p.add_subparsers(dest="command", required=True)

    from . import synth

    synth.add_cli_arguments(
        sub.add_parser("synth", help="write a synthetic canonical capture folder with truth.json")
    )

    try:
        from . import pipeline
    except ImportError:  # the fit pipeline is not installed in this build
        pipeline = None
    if pipeline is not None:
        pipeline.add_fit_arguments(sub.add_parser("fit", help="fit the paths of a capture folder"))
        pipeline.add_demo_arguments(
            sub.add_parser("demo", help="synthesise the canonical capture and fit it")
        )
    return p


def main(argv: list[str] | None = None) -> int:
    parser = _build_parser()
    args = parser.parse_args(argv)
    from ._config import enable_compile_cache
    from .io import CaptureError

    # Each command is a new process that would compile its fit again: keep the compiled
    # functions on disk (JAXBLUR_CACHE_DIR; empty for none).
    enable_compile_cache()

    try:
        return int(args.func(args) or 0)
    except (CaptureError, FileNotFoundError, ValueError) as e:
        print(f"jaxblur {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
