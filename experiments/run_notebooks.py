"""Execute the notebooks in place, so that they are stored with their outputs.

    python experiments/run_notebooks.py [--quick] [--timeout S] [NAME ...]

Each notebook of notebooks/ (or each NAME given) is run top to bottom with nbclient in a fresh
"python3" kernel (this interpreter's, as tests/test_notebooks.py checks), from a temporary
folder, and written back with its outputs, so that a reader sees the figures without running
anything. What changes from one run to the next without changing what a reader sees is left
out: execution timestamps (each cell's "execution" metadata), the kernel's `language_info`
beyond its name (versions of this machine), widget state. The notebook's metadata records
the sizes it was run on ("jaxblur": {"sizes": "full" | "quick"}); --quick runs them on small
sizes (JAXBLUR_QUICK=1), the default on their full sizes. A notebook that fails is left as it
was (the error is printed and the script exits 1).

Prints one line per notebook with its wall time; `main` returns them as (name, seconds).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

NOTEBOOKS = Path(__file__).resolve().parent.parent / "notebooks"
# Notebook metadata kept: what a reader's Jupyter needs, and the sizes it was run on.
KEEP_METADATA = ("kernelspec", "language_info", "jaxblur")


def strip_volatile(nb, *, sizes: str):
    """`nb` without what changes between runs (in place; returned): cell execution
    timestamps, widget state, language_info beyond the name; records `sizes`."""
    for cell in nb.cells:
        cell.metadata.pop("execution", None)
        if cell.cell_type == "code":
            for out in cell.get("outputs", []):
                out.get("metadata", {}).pop("execution", None)
    for key in list(nb.metadata):
        if key not in KEEP_METADATA:
            del nb.metadata[key]
    nb.metadata["language_info"] = {
        "name": nb.metadata.get("language_info", {}).get("name", "python")
    }
    nb.metadata["jaxblur"] = {"sizes": sizes}
    return nb


def execute(path: Path, *, quick: bool, timeout: int) -> float:
    """Run the notebook at `path` and write it back with its outputs; returns seconds."""
    import nbclient
    import nbformat

    nb = nbformat.read(path, as_version=4)
    env = os.environ.copy()
    t0 = time.perf_counter()
    try:
        if quick:
            os.environ["JAXBLUR_QUICK"] = "1"
        else:
            os.environ.pop("JAXBLUR_QUICK", None)
        with tempfile.TemporaryDirectory(prefix="jaxblur-notebook-") as cwd:
            client = nbclient.NotebookClient(
                nb,
                timeout=timeout,
                kernel_name="python3",
                record_timing=False,
                resources={"metadata": {"path": cwd}},
            )
            client.execute()
    finally:
        os.environ.clear()
        os.environ.update(env)
    seconds = time.perf_counter() - t0
    strip_volatile(nb, sizes="quick" if quick else "full")
    nbformat.validate(nb)
    nbformat.write(nb, path)
    return seconds


def main(argv: list[str] | None = None) -> list[tuple[str, float]]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("names", nargs="*", help="notebooks to run (default: all of notebooks/)")
    p.add_argument("--quick", action="store_true", help="small sizes (JAXBLUR_QUICK=1)")
    p.add_argument("--timeout", type=int, default=1800, help="seconds per cell (default 1800)")
    args = p.parse_args(argv)
    paths = [NOTEBOOKS / n for n in args.names] or sorted(NOTEBOOKS.glob("*.ipynb"))
    done = []
    for path in paths:
        try:
            seconds = execute(path, quick=args.quick, timeout=args.timeout)
        except Exception as e:  # the notebook is left as it was
            print(f"{path.name}: failed: {type(e).__name__}: {e}", file=sys.stderr)
            raise SystemExit(1) from e
        print(f"{path.name}: {seconds:.0f} s ({'quick' if args.quick else 'full'} sizes)")
        done.append((path.name, seconds))
    return done


if __name__ == "__main__":
    main()
