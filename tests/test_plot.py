"""Figures a user can read (`jaxblur.plot`), on made-up paths: axis labels with units and
the mean each axis is relative to, the uncertainty ellipses' stated scale, time as colour,
the 3-D view, the overview, and where `jaxblur fit --plot` puts its figures. Cheap (Agg,
no fit); tests/test_cli.py writes the figures of a real fit, one per dot.
"""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from jaxblur import plot  # noqa: E402


def _path(n: int = 8):
    """An arc of a few mm at (−31, 64, 1005) mm with a depth-elongated covariance."""
    t = (np.arange(n) + 0.5) / n
    D = np.stack(
        [-31.0 + 2.0 * np.cos(3 * t), 64.0 + 1.5 * np.sin(3 * t), 1005.0 + 0.8 * t], axis=-1
    )
    cov = np.zeros((n, 3, 3))
    cov[:] = np.diag([1e-4, 2e-4, 2.5e-3])
    cov[:, 0, 2] = cov[:, 2, 0] = 2e-4
    return D, cov


def _labels(ax) -> list[str]:
    out = [ax.get_xlabel(), ax.get_ylabel()]
    if hasattr(ax, "get_zlabel"):
        out.append(ax.get_zlabel())
    return out


def _colorbar_labels(fig) -> list[str]:
    return [ax.get_ylabel() for ax in fig.axes if ax.get_label() == "<colorbar>"]


def test_path_figure_labels_units_ellipses_and_time():
    D, cov = _path()
    fig = plot.plot_path(D, D_cov=cov, D0=D + 0.3, truth=D[::-1], planes=("xy", "xz", "yz"))
    axes = [ax for ax in fig.axes if ax.get_label() != "<colorbar>"]
    assert len(axes) == 3
    for ax in axes:
        for label in _labels(ax):
            assert "(mm" in label and "$" in label, label  # units, and x − x̄ in mathtext
            assert "- -" not in label and "− -" not in label and " -" not in label[-12:], label
    mean = [f"{v:.1f}".replace("-", "−") for v in D.mean(axis=0)]
    assert mean[0].startswith("−")  # a true minus sign, not "x − -31.0"
    assert axes[0].get_xlabel() == rf"$x - \bar{{x}}$ (mm),  $\bar{{x}}$ = {mean[0]} mm"
    assert axes[0].get_ylabel().startswith(r"$y - \bar{y}$ (mm, down)")
    assert axes[1].get_ylabel().endswith(rf"$\bar{{z}}$ = {mean[2]} mm")
    legend = [t.get_text() for t in axes[0].get_legend().get_texts()]
    scale = plot.ellipse_scale(D, cov)
    assert plot.scale_text(2.0, scale) in legend and "initial" in legend and "truth" in legend
    assert _colorbar_labels(fig) == [plot.T_LABEL] == ["t (fraction of the exposure)"]
    assert len(axes[0].patches) == len(D)  # one ellipse a moment
    assert axes[0].yaxis_inverted() and not axes[1].yaxis_inverted()  # y points down


def test_ellipse_scale_is_stated_and_round():
    D, cov = _path()
    scale = plot.ellipse_scale(D, cov, sigma=2.0)
    mant = scale / 10 ** np.floor(np.log10(scale))
    assert scale > 1 and round(mant, 9) in (1.0, 2.0, 5.0)
    # Ellipses already large against the path: drawn as they are.
    assert plot.ellipse_scale(D, cov * 1e4) == 1.0
    assert plot.ellipse_scale(D, np.full_like(cov, np.nan)) == 1.0  # no bound: none drawn
    assert plot.scale_text(2.0, 1.0) == "ellipses: 2σ"
    assert plot.scale_text(2.0, 10.0) == "ellipses: 2σ × 10"


def test_3d_view_labels_and_title():
    D, cov = _path()
    fig = plot.plot_path_3d(D, cov, D0=D + 0.3)
    (ax,) = fig.axes
    labels = _labels(ax)
    assert labels == [
        r"$x - \bar{x}$ (mm)",
        r"$z - \bar{z}$ (mm, depth)",
        r"$y - \bar{y}$ (mm, down)",
    ]
    title = ax.get_title()
    mean = ", ".join(f"{v:.1f}".replace("-", "−") for v in D.mean(axis=0))
    assert f"= ({mean}) mm" in title
    assert plot.scale_text(2.0, plot.ellipse_scale(D, cov)) in title


def test_overview_shows_where_the_dots_are(tmp_path):
    """The overview of a capture: the left image with each dot's crop and id, coloured by
    its verdict, a cross where a dot was skipped, and a table of the dots."""
    D, cov = _path()
    res = SimpleNamespace(
        steps=14, converged=True, crlb_mm=0.021, residual_rms=2.1, noise_sigma=2.0
    )
    dots = [
        SimpleNamespace(
            id=k,
            boxes=((10 + 30 * k, 8, 16, 16),) * 2,
            quality=q,
            warnings=w,
            model="arc",
            result=res,
        )
        for k, (q, w) in enumerate([("good", []), ("suspect", [{"code": "misfit"}])])
    ]
    capture = SimpleNamespace(
        left=np.zeros((48, 96)), image_paths=(Path("cam0/f.tiff"),), polarity="bright"
    )
    skipped = [{"id": 2, "reason": "touches_border", "left_px": [90.0, 3.0]}]
    out = tmp_path / "result_overview.png"
    fig = plot.plot_overview(capture, dots, out, skipped=skipped)
    image, table = fig.axes[:2]
    assert image.get_xlabel() == "u (px, column)" and image.get_ylabel() == "v (px, row)"
    assert len(image.patches) == 2
    assert [t.get_text() for t in image.texts] == ["0", "1"]
    assert "2 dot(s) fitted, 1 skipped" in image.get_title()
    cells = {c.get_text().get_text() for c in table.tables[0].get_celld().values()}
    assert {"CRLB (mm)", "suspect", "misfit", "1.05"} <= cells
    assert out.stat().st_size > 0


def test_figure_paths_beside_the_result():
    paths = plot.figure_paths(Path("out/fit.json"), [0, "A/3", "A 3", 2.5])
    assert [p.name for p in paths] == [
        "fit_overview.png",
        "fit_dot_0.png",
        "fit_dot_A_3.png",
        "fit_dot_A_3_2.png",
        "fit_dot_2.5.png",
    ]
    assert all(p.parent == Path("out") for p in paths)


def test_save_figure_is_atomic_with_the_usual_mode(tmp_path):
    D, cov = _path()
    out = tmp_path / "sub" / "path.png"
    plot.save_figure(plot.plot_path(D, D_cov=cov), out)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [p.name for p in out.parent.iterdir()] == ["path.png"]
