"""The notebooks run, on small sizes (JAXBLUR_QUICK=1), in this interpreter's kernel, and
are stored executed.

Each notebook in notebooks/ is executed top to bottom with nbclient in a fresh "python3"
kernel; a cell that raises fails the test with the cell's traceback. The kernel must be this
interpreter (the venv's), or the notebooks would test some other installation. The
notebooks are stored with their outputs, so that a reader sees the figures without running
them (experiments/run_notebooks.py executes them in place), and without what changes from
one run to the next (execution timestamps, versions of the machine that ran them).
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")
pytest.importorskip("matplotlib")

NOTEBOOKS = Path(__file__).resolve().parent.parent / "notebooks"
NAMES = [
    "01_fit_paths.ipynb",
    "02_sweep_relaxation.ipynb",
    "03_gradient_check.ipynb",
    "04_your_own_rig.ipynb",
    "05_sequence.ipynb",
]
# A code cell that draws: it must have stored an image.
_PLOTS = re.compile(r"show_crops\(|plot_\w+\(|display\(Image|^fig$", re.MULTILINE)
TIMEOUT_S = 240  # per cell; a quick notebook takes well under a minute end to end


def _execute(nb, cwd: Path):
    """Run `nb` in a fresh "python3" kernel (it inherits this process's environment)."""
    client = nbclient.NotebookClient(
        nb,
        timeout=TIMEOUT_S,
        kernel_name="python3",
        resources={"metadata": {"path": str(cwd)}},
    )
    return client.execute()


def _stderr(nb) -> str:
    return "".join(
        out.get("text", "")
        for cell in nb.cells
        if cell.cell_type == "code"
        for out in cell.get("outputs", [])
        if out.get("output_type") == "stream" and out.get("name") == "stderr"
    )


def test_kernel_is_this_interpreter(tmp_path):
    """The "python3" kernelspec starts this interpreter (the venv), not a system Python."""
    nb = nbformat.v4.new_notebook(
        cells=[nbformat.v4.new_code_cell("import sys; print(sys.executable)")]
    )
    out = _execute(nb, tmp_path)
    printed = out.cells[0].outputs[0]["text"].strip()
    assert Path(printed).resolve() == Path(sys.executable).resolve()


def test_every_notebook_is_tested():
    assert sorted(p.name for p in NOTEBOOKS.glob("*.ipynb")) == NAMES


@pytest.mark.parametrize("name", NAMES)
def test_stored_with_outputs(name):
    """Stored executed: every code cell ran (in order) without an error, every cell that
    draws has its image, and nothing volatile is kept (cell timestamps, the machine's
    language_info); the metadata says on which sizes it ran."""
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    nbformat.validate(nb)
    assert nb.metadata["kernelspec"]["name"] == "python3"
    assert set(nb.metadata) <= {"kernelspec", "language_info", "jaxblur"}, nb.metadata
    assert nb.metadata["language_info"] == {"name": "python"}
    assert nb.metadata["jaxblur"]["sizes"] in ("full", "quick")
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert [c.execution_count for c in code] == list(range(1, len(code) + 1)), name
    for cell in nb.cells:
        assert "execution" not in cell.metadata, f"{name}: a cell keeps its timestamps"
    for cell in code:
        kinds = [o["output_type"] for o in cell.outputs]
        assert "error" not in kinds, f"{name}: a stored cell failed:\n{cell.source}"
        if _PLOTS.search(cell.source):
            images = [o for o in cell.outputs if "image/png" in o.get("data", {})]
            assert images, f"{name}: a cell that draws has no stored image:\n{cell.source}"


@pytest.mark.parametrize("name", NAMES)
def test_notebook_runs(name, tmp_path, monkeypatch):
    monkeypatch.setenv("JAXBLUR_QUICK", "1")
    # The kernel's temporary folders (and so any result.json it writes) under this test's,
    # where tests/conftest.py checks results against their schema.
    monkeypatch.setenv("TMPDIR", str(tmp_path))
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    # The kernel loads what the suite compiled for the same sizes from the session's
    # compile cache (tests/conftest.py; `JAXBLUR_CACHE_DIR` is inherited), as the
    # `jaxblur` command would: a notebook is not the place its compilations are tested.
    nb.cells.insert(0, nbformat.v4.new_code_cell("import jaxblur\njaxblur.enable_compile_cache()"))
    out = _execute(nb, tmp_path)
    # Every code cell ran (nbclient raises CellExecutionError on the first that fails).
    for cell in out.cells:
        if cell.cell_type == "code" and cell.source.strip():
            assert cell.execution_count is not None
    # Warnings from jaxblur itself in a quick run are bugs (the suite runs with
    # filterwarnings=error; the kernel is another process, so check its stderr here).
    err = _stderr(out)
    assert "jaxblur" not in err or "Warning" not in err, err
