"""Smoke tests of experiments/table1.py and experiments/gradcheck.py on their quick sizes.

The scripts are run through their `main(argv)` as a user would run them, on the smallest
sizes that still exercise every part (one fit for Table 1; the renderer checks of the
gradient script). Each test also checks what the script claims: the table's columns and
sanity (the fit improves on the initial path, errors are finite), the files it writes,
and that every gradient group passes.
"""

from __future__ import annotations

import csv
import importlib.util
import math
import sys
from pathlib import Path

import pytest

EXPERIMENTS = Path(__file__).resolve().parent.parent / "experiments"


def _load(name: str):
    """Import experiments/<name>.py as a module (experiments/ is not a package)."""
    spec = importlib.util.spec_from_file_location(f"_exp_{name}", EXPERIMENTS / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def test_table1_quick(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    table1 = _load("table1")
    # --quick with one level: one synthetic capture, one fit (≈ 30–60 s on 2 cores).
    rows = table1.main(["--quick", "--blur", "8", "--out", str(tmp_path)])
    assert len(rows) == 1
    row = rows[0]
    assert row["n_dots"] == "1/1"
    for key in table1.COLUMNS[:8]:
        assert isinstance(row[key], float) and math.isfinite(row[key]), (key, row[key])
    # Issue 6's bar for --quick rows: ε_j ≤ 1.3 × the Cramér–Rao figure and ≤ ε_i / 5.
    # Measured for this row (seed 0, 8 px): ε_j 0.0159 mm, CRLB 0.0222 mm, ε_i 0.723 mm.
    assert row["eps_optimized_mm"] <= row["eps_initial_mm"] / 5.0, row
    assert row["eps_optimized_mm"] <= 1.3 * row["crlb_mm"], row
    assert 0.0 < row["blur_degree"] < 1.0
    # SMP, the fit's own model, explains the data at the noise level; PMP not better.
    assert row["smp_rms"] < 1.3 * row["noise_sigma"], row
    assert row["pmp_rms"] >= row["smp_rms"] - 1e-9, row
    with open(tmp_path / "table1.csv", newline="") as fh:
        got = list(csv.DictReader(fh))
    assert list(got[0]) == list(table1.COLUMNS)
    assert float(got[0]["blur_px"]) == 8.0
    md = (tmp_path / "table1.md").read_text()
    assert "0.042" in md and "3 min" in md and "| 8 |" in md
    assert (tmp_path / "table1.png").stat().st_size > 10_000
    out = capsys.readouterr()
    assert out.out.startswith("blur_px,blur_degree,")  # the CSV on stdout
    assert "[1/1" in out.err  # a progress line on stderr
    assert "(first " in out.err  # the time with compilation beside the warm one


def test_table1_rejects_bad_seeds():
    table1 = _load("table1")
    with pytest.raises(SystemExit):
        table1.main(["--seeds", "-1"])


def test_gradcheck_quick_renderer(tmp_path, capsys):
    gradcheck = _load("gradcheck")
    res = gradcheck.main(["--quick", "--no-fit", "--out", str(tmp_path)])
    groups = res["renderer"]
    assert {"rotations r", "positions D", "radius", "photometry b a"} <= set(groups)
    assert any("intrinsics" in g for g in groups) and any("distortion" in g for g in groups)
    for name, r in groups.items():
        assert r["check_grads"], (name, r["message"])
        # A correct derivative drives the finite-difference error to rounding level; a
        # wrong one leaves a floor near 1.
        assert r["best_rel_err"] < 1e-5, (name, r["rel_err"])
    assert res["ok"]
    assert (tmp_path / "gradcheck.json").exists()
    assert "relative error of jvp" in capsys.readouterr().out


def test_robustness_tumbling_dot_is_fitted_from_its_reversed_tilt():
    """experiments/robustness.py's "tumble" seed 1 (a path family the synth does not draw,
    `OffPath`: the normal tilted 0.5 rad and turning 0.3 rad about a tilted axis): the
    fit without the tilt reversal (`SearchSettings.tilt_reversal_rad`) went 0.36 mm off
    (8.8× its bound) in the basin of the reversed tilt; with it, 0.041 mm, 1.6× the
    bound, as the fit from the truth."""
    rob = _load("robustness")
    (row,) = rob.run_variant("tumble", [1], 10.0)
    assert row["converged"] and row["error_mm"] < 2.5 * row["crlb_mm"], row
    assert row["quality"] == "good" and row["warnings"] == [], row


@pytest.mark.parametrize("blur, seed", [(10.0, 2), (3.0, 3)])
def test_robustness_full_turn_is_fitted_from_a_loop_start(blur, seed):
    """experiments/robustness.py's "fullturn" captures (arcs of 290–360°) that the fit
    from the straight starts left in a back-and-forth path at degree 6: at 10 px seed 2
    (305°, seen nearly edge-on: a flat ring 10 × 3 px) 1.69 mm off, 22× its bound, its
    streak misfit 3.1 (`diagnostics.streak`); at 3 px seed 3, 0.53 mm, 6×, misfit
    1.07. Raced from the loop starts (`SearchSettings.loop_misfit`): 0.011 and 0.045 mm,
    the arc, as the fits from the truth."""
    rob = _load("robustness")
    (row,) = rob.run_variant("fullturn", [seed], blur)
    assert row["converged"] and row["model"] == "arc", row
    assert row["error_mm"] < 2.0 * row["crlb_mm"], row
    assert row["quality"] == "good" and row["warnings"] == [], row
