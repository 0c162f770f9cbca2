"""The paper's Table 1 on the canonical scenario: blur degree, initial and optimised path error.

For each blur level (≈ the paper's exposure levels) and seed, `jaxblur.synth.synthesize`
writes a one-dot canonical capture (high-fidelity render, σ = 2 noise, 8 bits) with its
truth, `jaxblur.pipeline.fit_capture` detects and fits it, and the row records:

- blur_degree: `jaxblur.metrics.blur_degree` (Crete et al., the paper's [16]) of the left
  detector crop around the dot (the streak plus a few pixels: a larger crop adds flat,
  noisy background, which lowers the value), averaged over dots;
- eps_initial_mm (ε_i) and eps_optimized_mm (ε_j): `jaxblur.metrics.path_error` of the
  initial (triangulated streak ends) and fitted paths against truth.json, mean over dots
  (eps_optimized_max_mm: the largest);
- crlb_mm: the error the Cramér–Rao bound predicts (`FitResult.crlb_mm`), mean over dots;
- seconds_per_target: the median wall time of one dot's fit after compilation
  (`FittedTarget.seconds`; a capture whose fit compiled anything, as each new crop size,
  substep count or window does, is fitted once more to time it warm: its row's
  first_seconds has the time with compilation, compile_count how many compilations);
- smp_rms, pmp_rms: RMS (gray levels) of observed − model over both crops, for the SMP
  renderer and for the traditional PMP model (homography warps of one sharp image, eqs.
  12–15) at the *same* fitted path and photometry (`jaxblur.plot.fit_images`): how much
  worse PMP explains the data. PMP is not re-fitted, so this is the cost of swapping the
  model under a fixed path, not a PMP fit's own optimum. noise_sigma: the read noise.

    python experiments/table1.py --out out/table1              # 4 levels × 10 seeds
    python experiments/table1.py --quick --out /tmp/t1          # 2 levels × 1 seed

`--out DIR` writes DIR/table1.csv, DIR/table1.md (beside the paper's own numbers) and
DIR/table1.png at the end, and DIR/rows.json (one entry per capture) after every capture.
Progress lines go to stderr; `main` returns the rows.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from jaxblur.fit import FitConfig
from jaxblur.io import load_capture
from jaxblur.metrics import blur_degree, path_error
from jaxblur.pipeline import Settings, fit_capture
from jaxblur.synth import synthesize

COLUMNS = (
    "blur_px",
    "blur_degree",
    "eps_initial_mm",
    "eps_optimized_mm",
    "crlb_mm",
    "seconds_per_target",
    "pmp_rms",
    "smp_rms",
    "eps_optimized_max_mm",
    "noise_sigma",
    "converged",
    "n_dots",
)

# The paper's Table 1 (section 4), as printed: blur degree, ε_i and ε_j (mm) at five
# exposure times, and its summary (0.042 mm mean, ≤ 0.05 mm, ≈ 3 min a run).
PAPER_ROWS = (
    (0.15, 0.524, 0.038),
    (0.21, 0.649, 0.049),
    (0.34, 0.513, 0.035),
    (0.41, 0.571, 0.051),
    (0.46, 0.552, 0.043),
)
PAPER_SUMMARY = {"eps_initial_mm": 0.5, "eps_optimized_mm": 0.042, "eps_max_mm": 0.05, "s": 180}


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


@contextlib.contextmanager
def _counting_compilations():
    """A list that gets one entry (its seconds) per XLA compilation run inside the block."""
    from jax import monitoring

    seen: list[float] = []

    def listen(event, duration, **_):
        if event == "/jax/core/compile/backend_compile_duration":
            seen.append(duration)

    monitoring.register_event_duration_secs_listener(listen)
    try:
        yield seen
    finally:
        monitoring.unregister_event_duration_listener(listen)


def run_one(folder: Path, seed: int, blur: float, config: FitConfig, pmp: bool = True) -> dict:
    """Synthesise, load and fit one one-dot capture; compare with its truth."""
    from jaxblur.plot import fit_images

    truth = synthesize(folder, seed=seed, blur_px=blur, n_targets=1)
    capture = load_capture(folder)
    with _counting_compilations() as compiles:
        fitted, skipped = fit_capture(capture, Settings(fit=config))
    if not fitted:
        return {"seed": seed, "blur_px": blur, "fitted": False, "skipped": skipped}
    f = fitted[0]
    first_seconds = warm_seconds = float(f.seconds)
    if compiles:
        # Compiled: time the same fit again, warm (deterministic: the same result).
        (again,), _ = fit_capture(capture, Settings(fit=config))
        if not np.array_equal(np.asarray(again.result.D), np.asarray(f.result.D)):
            raise RuntimeError(f"seed {seed}, {blur:g} px: a second fit differs from the first")
        warm_seconds = float(again.seconds)
    crop = f.target.crop_left  # the detector's crop: the streak and a few pixels around it
    Dt = np.array([m["D_mm"] for m in truth["targets"][0]["moments"]])
    row = {
        "seed": seed,
        "blur_px": blur,
        "fitted": True,
        "blur_degree": blur_degree(capture.left[crop.slices]),
        "eps_initial_mm": float(path_error(np.asarray(f.result.D0), Dt)),
        "eps_optimized_mm": float(path_error(np.asarray(f.result.D), Dt)),
        "crlb_mm": float(f.result.crlb_mm),
        "seconds": warm_seconds,
        "first_seconds": first_seconds,
        "compile_count": len(compiles),
        "converged": bool(f.result.converged),
        "steps": int(f.result.steps),
        "noise_sigma": float(f.result.noise_sigma),
        "smp_rms": float("nan"),
        "pmp_rms": float("nan"),
    }
    if pmp:
        row["smp_rms"] = fit_images(capture, f, model="smp").rms()
        row["pmp_rms"] = fit_images(capture, f, model="pmp").rms()
    return row


def summarise(rows: list[dict], levels: list[float]) -> list[dict]:
    """One Table 1 row per blur level: means over the fitted dots (see the module doc)."""
    out = []
    for blur in levels:
        rs = [r for r in rows if r["blur_px"] == blur and r["fitted"]]
        n_all = sum(r["blur_px"] == blur for r in rows)
        if not rs:
            out.append({c: float("nan") for c in COLUMNS} | {"blur_px": blur, "n_dots": 0})
            continue

        def mean(key, rs=rs):
            return float(np.mean([r[key] for r in rs]))

        out.append(
            {
                "blur_px": blur,
                "blur_degree": mean("blur_degree"),
                "eps_initial_mm": mean("eps_initial_mm"),
                "eps_optimized_mm": mean("eps_optimized_mm"),
                "crlb_mm": mean("crlb_mm"),
                "seconds_per_target": float(np.median([r["seconds"] for r in rs])),
                "pmp_rms": mean("pmp_rms"),
                "smp_rms": mean("smp_rms"),
                "eps_optimized_max_mm": float(np.max([r["eps_optimized_mm"] for r in rs])),
                "noise_sigma": mean("noise_sigma"),
                "converged": mean("converged"),
                "n_dots": f"{len(rs)}/{n_all}",
            }
        )
    return out


def _default_mode() -> int:
    """0o666 less the process umask: the mode a plain open() would give a new file."""
    um = os.umask(0)
    os.umask(um)
    return 0o666 & ~um


def _atomic_text(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as fh:
            fh.write(text)
        os.chmod(tmp, _default_mode())  # mkstemp makes 0600; give the usual permissions
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _csv_text(table: list[dict]) -> str:
    import io

    buf = io.StringIO()
    wr = csv.DictWriter(buf, fieldnames=COLUMNS, lineterminator="\n")
    wr.writeheader()
    for row in table:
        wr.writerow({c: row[c] for c in COLUMNS})
    return buf.getvalue()


def _fmt(x, nd: int = 3) -> str:
    if isinstance(x, str):
        return x
    return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{nd}f}"


def markdown(table: list[dict], seeds: int) -> str:
    """Our Table 1 beside the paper's, as markdown."""
    lines = [
        "# Table 1 on the canonical scenario",
        "",
        f"One dot per capture, {seeds} seed(s) per blur level; σ = 2 gray levels on 8 bits. "
        "ε in mm (`metrics.path_error` against truth.json, mean over dots), blur degree "
        "of the left crop (`metrics.blur_degree`), time = median seconds per dot's fit "
        "after compilation.",
        "",
        "| blur (px) | blur degree | ε_i (mm) | ε_j (mm) | max ε_j | CRLB (mm) | s / dot "
        "| SMP rms | PMP rms | converged | dots |",
        "| ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in table:
        lines.append(
            f"| {r['blur_px']:g} | {_fmt(r['blur_degree'], 2)} | {_fmt(r['eps_initial_mm'])} "
            f"| {_fmt(r['eps_optimized_mm'], 4)} | {_fmt(r['eps_optimized_max_mm'], 4)} "
            f"| {_fmt(r['crlb_mm'], 4)} | {_fmt(r['seconds_per_target'], 1)} "
            f"| {_fmt(r['smp_rms'], 2)} | {_fmt(r['pmp_rms'], 2)} "
            f"| {_fmt(r['converged'], 2)} | {r['n_dots']} |"
        )
    ok = [r for r in table if isinstance(r["eps_optimized_mm"], float)]
    ok = [r for r in ok if not math.isnan(r["eps_optimized_mm"])]
    if ok:
        eps = np.mean([r["eps_optimized_mm"] for r in ok])
        mx = np.max([r["eps_optimized_max_mm"] for r in ok])
        e0 = np.mean([r["eps_initial_mm"] for r in ok])
        sec = np.median([r["seconds_per_target"] for r in ok])
        lines += [
            "",
            "| | ε_i (mm) | ε_j mean (mm) | ε_j max (mm) | time per run |",
            "| --- | ---: | ---: | ---: | ---: |",
            f"| paper (Table 1, text) | ≈ {PAPER_SUMMARY['eps_initial_mm']} "
            f"| {PAPER_SUMMARY['eps_optimized_mm']} | {PAPER_SUMMARY['eps_max_mm']} "
            "| ≈ 3 min |",
            f"| jaxblur (this run) | {e0:.3f} | {eps:.4f} | {mx:.4f} | {sec:.1f} s per dot |",
        ]
    lines += [
        "",
        "The paper's own rows (blur degree, ε_i, ε_j in mm; its exposure column is garbled "
        "in the source text and left out):",
        "",
        "| blur degree | ε_i (mm) | ε_j (mm) |",
        "| ---: | ---: | ---: |",
    ]
    lines += [f"| {b:.2f} | {ei:.3f} | {ej:.3f} |" for b, ei, ej in PAPER_ROWS]
    lines += [
        "",
        "SMP / PMP rms: residual RMS (gray levels) of the SMP renderer and of the PMP model "
        "at the same fitted path and photometry; the noise floor is σ ≈ 2.",
        "",
    ]
    return "\n".join(lines)


def figure(table: list[dict], rows: list[dict]):
    """ε_i, ε_j and the CRLB against blur (log scale), and SMP vs PMP residual RMS."""
    from jaxblur.plot import new_figure

    fig = new_figure(figsize=(9.0, 3.4))
    ax1, ax2 = fig.subplots(1, 2)
    b = np.array([r["blur_px"] for r in table], float)
    for key, lab, st in (
        ("eps_initial_mm", "ε_i initial", "s--"),
        ("eps_optimized_mm", "ε_j optimised", "o-"),
        ("crlb_mm", "CRLB prediction", "^:"),
    ):
        ax1.plot(b, [r[key] for r in table], st, label=lab)
    pts = [r for r in rows if r["fitted"]]
    ax1.plot(
        [r["blur_px"] for r in pts],
        [r["eps_optimized_mm"] for r in pts],
        ".",
        color="tab:orange",
        alpha=0.5,
        label="ε_j per dot",
    )
    ax1.axhline(PAPER_SUMMARY["eps_optimized_mm"], color="0.5", lw=0.8, label="paper ε_j 0.042")
    ax1.set_yscale("log")
    ax1.set_xlabel("blur (px)")
    ax1.set_ylabel("path error (mm)")
    ax1.grid(alpha=0.3, which="both")
    ax1.legend(fontsize=7)
    ax2.plot(b, [r["smp_rms"] for r in table], "o-", label="SMP (fit's model)")
    ax2.plot(b, [r["pmp_rms"] for r in table], "s--", label="PMP (same path)")
    ax2.plot(b, [r["noise_sigma"] for r in table], ":", color="0.4", label="noise σ")
    ax2.set_xlabel("blur (px)")
    ax2.set_ylabel("residual rms (gray levels)")
    ax2.grid(alpha=0.3)
    ax2.legend(fontsize=7)
    return fig


def write_outputs(out: Path, table: list[dict], rows: list[dict], seeds: int) -> None:
    """DIR/table1.csv, table1.md, table1.png and rows.json (each written atomically)."""
    from jaxblur.plot import save_figure

    out.mkdir(parents=True, exist_ok=True)
    _atomic_text(out / "table1.csv", _csv_text(table))
    _atomic_text(out / "table1.md", markdown(table, seeds))
    _atomic_text(out / "rows.json", json.dumps(rows, indent=1))
    save_figure(figure(table, rows), out / "table1.png")


def main(argv: list[str] | None = None) -> list[dict]:
    """Run the Table 1 experiment; return one summary row per blur level."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--blur", type=float, nargs="+", default=None, help="blur levels (px)")
    p.add_argument("--seeds", type=int, default=None, help="dots (seeds) per level")
    p.add_argument("--path", default="poly", choices=["poly", "spline", "free", "arc"])
    p.add_argument("--no-pmp", action="store_true", help="skip the PMP comparison")
    p.add_argument("--quick", action="store_true", help="2 levels (10, 30 px), 1 seed each")
    p.add_argument("--out", type=Path, default=None, help="write table1.{csv,md,png} here")
    args = p.parse_args(argv)
    levels = args.blur or ([10.0, 30.0] if args.quick else [3.0, 10.0, 20.0, 30.0])
    seeds = args.seeds if args.seeds is not None else (1 if args.quick else 10)
    if seeds < 1:
        p.error("--seeds must be ≥ 1")
    config = FitConfig(path=args.path)
    rows: list[dict] = []
    t0 = time.perf_counter()
    total = len(levels) * seeds
    with tempfile.TemporaryDirectory() as tmp:
        for blur in levels:
            for seed in range(seeds):
                row = run_one(Path(tmp) / f"b{blur:g}_s{seed}", seed, blur, config, not args.no_pmp)
                rows.append(row)
                if args.out is not None:
                    # Kept as it grows: a run stopped or failing later keeps every row so far.
                    args.out.mkdir(parents=True, exist_ok=True)
                    _atomic_text(args.out / "rows.json", json.dumps(rows, indent=1))
                el = time.perf_counter() - t0
                if row["fitted"]:
                    note = (
                        f"ε_i {row['eps_initial_mm']:.3f}  ε_j {row['eps_optimized_mm']:.4f} mm  "
                        f"CRLB {row['crlb_mm']:.4f}  blur degree {row['blur_degree']:.2f}  "
                        f"{row['steps']} steps{'' if row['converged'] else ' NOT converged'}  "
                        f"fit {row['seconds']:.1f}s (first {row['first_seconds']:.1f}s)  "
                        f"rms SMP {row['smp_rms']:.2f} "
                        f"PMP {row['pmp_rms']:.2f}"
                    )
                else:
                    note = f"not fitted: {row['skipped']}"
                _log(f"[{len(rows)}/{total} {el:6.0f}s] blur {blur:g} px seed {seed}: {note}")
    table = summarise(rows, levels)
    print(_csv_text(table), end="")
    if args.out is not None:
        write_outputs(args.out, table, rows, seeds)
        _log(f"wrote {args.out}/table1.csv, table1.md, table1.png")
    return table


if __name__ == "__main__":
    main()
