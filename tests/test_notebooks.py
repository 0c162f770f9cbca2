"""The notebooks run, on small sizes (JAXBLUR_QUICK=1), in this interpreter's kernel.

Each notebook in notebooks/ is executed top to bottom with nbclient in a fresh "python3"
kernel; a cell that raises fails the test with the cell's traceback. The notebooks are
stored without outputs (they are source, not results), and the kernel must be this
interpreter (the venv's), or the notebooks would test some other installation.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")
pytest.importorskip("matplotlib")

NOTEBOOKS = Path(__file__).resolve().parent.parent / "notebooks"
NAMES = ["01_fit_paths.ipynb", "02_sweep_relaxation.ipynb", "03_gradient_check.ipynb"]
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


@pytest.mark.parametrize("name", NAMES)
def test_stored_without_outputs(name):
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    nbformat.validate(nb)
    assert nb.metadata["kernelspec"]["name"] == "python3"
    for cell in nb.cells:
        if cell.cell_type == "code":
            assert cell.outputs == [], f"{name}: a code cell has stored outputs"
            assert cell.execution_count is None, f"{name}: a code cell has an execution count"


@pytest.mark.parametrize("name", NAMES)
def test_notebook_runs(name, tmp_path, monkeypatch):
    monkeypatch.setenv("JAXBLUR_QUICK", "1")
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    out = _execute(nb, tmp_path)
    # Every code cell ran (nbclient raises CellExecutionError on the first that fails).
    for cell in out.cells:
        if cell.cell_type == "code" and cell.source.strip():
            assert cell.execution_count is not None
    # Warnings from jaxblur itself in a quick run are bugs (the suite runs with
    # filterwarnings=error; the kernel is another process, so check its stderr here).
    err = _stderr(out)
    assert "jaxblur" not in err or "Warning" not in err, err
