"""Figures of fits: observed, rendered and residual crops, and fitted paths with uncertainty.

This is an edge module (like `io` and `cli`): it reads fit results and draws them; the
physics stays in `render` and `fit`. matplotlib is not a dependency of jaxblur: it is
imported when a figure is drawn, with a clear message if it is missing. Figures are built
as `matplotlib.figure.Figure` objects without pyplot, so nothing here changes pyplot's
global state or backend: a figure returned to a notebook shows inline, and one saved from a
script (or a machine without a display) is drawn by the Agg canvas.

- `fit_images`: per camera, the observed crop and the model image at the fitted path
  (the SMP renderer, or the PMP baseline); no matplotlib needed.
- `plot_fit`: the figure of ``jaxblur fit --plot fit.png``.
- `show_crops`, `plot_path`, `save_figure`: the small pieces, also used by the notebooks.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import jax.numpy as jnp
import numpy as np

from .render import (
    PSF_RADIUS,
    DotTarget,
    Photometry,
    blurred_image,
    make_ray_grid,
    pmp_image,
    substep_poses,
    substeps_for,
)

if TYPE_CHECKING:  # pragma: no cover
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

    from .io import Capture
    from .pipeline import FittedTarget

__all__ = [
    "FitImages",
    "fit_images",
    "new_figure",
    "plot_fit",
    "plot_path",
    "save_figure",
    "show_crops",
]

_CAMERAS = ("left", "right")


def _matplotlib():
    """Import matplotlib (lazily: it is an optional dependency) and its Figure class."""
    try:
        import matplotlib
    except ImportError as e:  # pragma: no cover - exercised only without matplotlib
        raise ImportError(
            "jaxblur.plot draws with matplotlib, which is not installed: pip install matplotlib"
        ) from e
    from matplotlib.figure import Figure

    return matplotlib, Figure


def new_figure(**kwargs) -> Figure:
    """A pyplot-free, constrained-layout Figure (no global backend, no open-figure registry
    to leak): it shows inline in a notebook and saves with `save_figure` anywhere."""
    _, Figure = _matplotlib()
    return Figure(layout="constrained", **kwargs)


def _default_mode() -> int:
    """0o666 less the process umask: the mode a plain open() would give a new file."""
    um = os.umask(0)
    os.umask(um)
    return 0o666 & ~um


def save_figure(fig: Figure, path: str | os.PathLike, *, dpi: int = 110) -> Path:
    """Write `fig` to `path` atomically: a temporary sibling file, then `os.replace`.

    The format is the file's suffix (png, pdf, svg, ...). A reader never sees a half-written
    image, and a failed draw leaves any earlier file in place. Drawn with the Agg canvas,
    whatever pyplot's backend is (so it works without a display).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    path = Path(path)
    fmt = path.suffix.lstrip(".").lower() or "png"
    path.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)  # attaches itself to fig; savefig then needs no display
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fig.savefig(fh, format=fmt, dpi=dpi)
        os.chmod(tmp, _default_mode())  # mkstemp makes 0600; give the usual permissions
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


# ----------------------------------------------------------------------------- model images
@dataclass(frozen=True)
class FitImages:
    """One target's crops in both cameras (gray levels, (H, W) NumPy arrays).

    observed[c], model[c] for camera c = 0 (left), 1 (right); residual = observed − model;
    windows[c] = (u0, v0, w, h) in the full image.
    """

    observed: tuple[np.ndarray, np.ndarray]
    model: tuple[np.ndarray, np.ndarray]
    windows: tuple[tuple[int, int, int, int], tuple[int, int, int, int]]

    @property
    def residual(self) -> tuple[np.ndarray, np.ndarray]:
        return tuple(o - m for o, m in zip(self.observed, self.model, strict=True))

    def rms(self) -> float:
        """RMS of the residual over both crops (gray levels)."""
        r = np.concatenate([x.ravel() for x in self.residual])
        return float(np.sqrt(np.mean(r * r)))


def _substeps(capture: Capture, D: np.ndarray) -> int:
    """Sub-samples per moment for rendering at a path: ≤ 0.5 px between samples (the
    rule the fit uses, `render.substeps_for`, applied to this path in both cameras)."""
    step = 0.0
    for cam in capture.rig.cameras:
        uv = np.asarray(cam.project(jnp.asarray(D)))
        step = max(step, float(np.max(np.linalg.norm(np.diff(uv, axis=0), axis=-1), initial=0)))
    return substeps_for(step)


def fit_images(
    capture: Capture,
    fitted: FittedTarget,
    *,
    model: str = "smp",
    path: str = "fitted",
    substeps: int | None = None,
) -> FitImages:
    """The observed crops of one fitted target and the model images at its path.

    model: "smp" (the fit's own renderer, `render.blurred_image`, over the exposure's
    sub-samples) or "pmp" (the traditional homography-warp baseline, `render.pmp_image`,
    fed the same sub-sample poses so that only the model differs, not the time sampling).
    path: "fitted" (the fit's own sub-sample poses, `FitResult.r_sub`, `D_sub`: its path
    at the sub-times) or "initial" (r0, D0, interpolated between moments as
    `render.render_smp` does). Photometry is the fitted [background, contrast, PSF
    variance] of each camera in both cases. substeps: default as the fit picks them
    (≤ 0.5 px of motion between sub-samples); given, the fitted moments are interpolated
    too.
    """
    if model not in ("smp", "pmp"):
        raise ValueError(f"`model={model!r}` must be 'smp' or 'pmp'")
    if path not in ("fitted", "initial"):
        raise ValueError(f"`path={path!r}` must be 'fitted' or 'initial'")
    res = fitted.result
    r, D = (res.r, res.D) if path == "fitted" else (res.r0, res.D0)
    S = int(substeps or _substeps(capture, np.asarray(D)))
    if path == "fitted" and substeps is None:
        # The fit's own exposure integration: its path at its sub-sample times.
        r_sub, D_sub = res.r_sub, res.D_sub
    else:
        r_sub, D_sub = substep_poses(r, D, S)
    target = DotTarget(capture.radius_mm, capture.polarity)
    phot = np.asarray(res.photometry)
    obs, mod = [], []
    images = (capture.left, capture.right)
    for c, (cam, img) in enumerate(zip(capture.rig.cameras, images, strict=True)):
        u0, v0, w, h = fitted.windows[c]
        crop = make_ray_grid(cam, u0, v0, w, h)
        ph = Photometry(*phot[c])  # background, contrast, PSF variance
        if model == "smp":
            m = blurred_image(crop, target, ph, r_sub, D_sub, psf_radius=PSF_RADIUS)
        else:
            m = pmp_image(crop, cam, target, ph, r_sub, D_sub, psf_radius=PSF_RADIUS)
        obs.append(np.asarray(img[v0 : v0 + h, u0 : u0 + w], dtype=float))
        mod.append(np.asarray(m, dtype=float))
    return FitImages(tuple(obs), tuple(mod), tuple(tuple(map(int, w)) for w in fitted.windows))


# ----------------------------------------------------------------------------- pieces
def show_crops(
    images: Sequence[Any],
    titles: Sequence[str] | None = None,
    *,
    residual: Sequence[bool] | None = None,
    ncols: int | None = None,
    size: float = 2.4,
    fig: Figure | None = None,
) -> Figure:
    """Show crops side by side (gray levels; residuals on a symmetric diverging map).

    residual[k] marks image k as a residual (colour map centred on 0); by default an image
    whose title contains "resid" is one. Returns the Figure (displayed inline in a notebook).
    """
    images = [np.asarray(a, dtype=float) for a in images]
    n = len(images)
    titles = list(titles) if titles is not None else [""] * n
    if len(titles) != n:
        raise ValueError(f"{len(titles)} titles for {n} images")
    if residual is None:
        residual = ["resid" in t.lower() for t in titles]
    ncols = ncols or n
    nrows = -(-n // ncols)
    fig = fig or new_figure(figsize=(size * ncols, size * nrows))
    axes = np.atleast_1d(fig.subplots(nrows, ncols, squeeze=False)).ravel()
    for ax, img, title, res in zip(axes, images, titles, residual, strict=False):
        _draw_image(ax, img, title, res)
    for ax in axes[n:]:
        ax.set_axis_off()
    return fig


def _draw_image(ax: Axes, img: np.ndarray, title: str, residual: bool, vmax: float | None = None):
    if residual:
        lim = vmax if vmax is not None else max(float(np.max(np.abs(img))), 1e-12)
        im = ax.imshow(img, cmap="RdBu_r", vmin=-lim, vmax=lim, interpolation="nearest")
    else:
        im = ax.imshow(img, cmap="gray", interpolation="nearest", vmax=vmax)
    ax.set_title(title, fontsize=8)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.figure.colorbar(im, ax=ax, shrink=0.8)


_PLANES = {"xy": (0, 1), "xz": (0, 2), "yz": (1, 2)}


def plot_path(
    D: Any,
    D_sd: Any | None = None,
    *,
    D0: Any | None = None,
    truth: Any | None = None,
    planes: Sequence[str] = ("xy", "xz"),
    axes: Sequence[Axes] | None = None,
    label: str = "fitted",
) -> Figure:
    """Projections of a path D (N, 3) in mm, with its 1-σ uncertainty D_sd (N, 3).

    Each moment's position is drawn with error bars of ±D_sd along the two plotted axes;
    the initial path (D0) and the truth, if given, are drawn beside it. planes: any of
    "xy", "xz", "yz" (world = left camera frame: x right, y down, z forward, so "xz" shows
    the depth). Positions are relative to the fitted path's mean, so sub-millimetre motion
    is visible at 1 m. Returns the Figure (of `axes`, if given).
    """
    D = np.asarray(D, dtype=float)
    if D.ndim != 2 or D.shape[1] != 3:
        raise ValueError(f"`D` must be (N, 3), got {D.shape}")
    for p in planes:
        if p not in _PLANES:
            raise ValueError(f"plane {p!r} must be one of {sorted(_PLANES)}")
    if axes is None:
        fig = new_figure(figsize=(3.4 * len(planes), 3.2))
        axes = np.atleast_1d(fig.subplots(1, len(planes), squeeze=False)).ravel()
    fig = axes[0].figure
    o = D.mean(axis=0)
    names = "xyz"
    for ax, p in zip(axes, planes, strict=True):
        i, j = _PLANES[p]
        if truth is not None:
            T = np.asarray(truth, dtype=float) - o
            ax.plot(T[:, i], T[:, j], "-", color="0.2", lw=1.0, label="truth")
        if D0 is not None:
            P0 = np.asarray(D0, dtype=float) - o
            ax.plot(
                P0[:, i],
                P0[:, j],
                "--",
                marker=".",
                color="tab:orange",
                lw=1,
                ms=3,
                label="initial",
            )
        P = D - o
        if D_sd is not None:
            sd = np.asarray(D_sd, dtype=float)
            ax.errorbar(
                P[:, i],
                P[:, j],
                xerr=sd[:, i],
                yerr=sd[:, j],
                fmt="o-",
                ms=2.5,
                lw=1,
                elinewidth=0.8,
                capsize=1.5,
                color="tab:blue",
                label=f"{label} ±1σ",
            )
        else:
            ax.plot(P[:, i], P[:, j], "o-", ms=2.5, lw=1, color="tab:blue", label=label)
        ax.plot(P[:1, i], P[:1, j], "s", color="tab:green", ms=5, label="t = first")
        ax.set_xlabel(f"{names[i]} − {o[i]:.1f} (mm)")
        ax.set_ylabel(f"{names[j]} − {o[j]:.1f} (mm)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
        if "y" in p:
            ax.invert_yaxis()  # y points down in the camera frame
    axes[0].legend(fontsize=7, loc="best")
    return fig


# ----------------------------------------------------------------------------- the fit figure
def plot_fit(
    capture: Capture,
    fitted: Sequence[FittedTarget],
    path: str | os.PathLike | None = None,
    *,
    truths: Sequence[Any] | None = None,
    dpi: int = 110,
) -> Figure:
    """The figure of ``jaxblur fit --plot``: one row per fitted target.

    Per row: the observed, rendered (SMP at the fit) and residual crops of the left and
    right cameras, then the fitted path in x–y and x–z with its 1-σ uncertainty (D_sd)
    and the initial path. truths: optional true paths (N, 3), one per target. The
    residual maps share one colour scale per row. Saved atomically to `path` if given
    (see `save_figure`); returns the Figure.
    """
    fitted = list(fitted)
    if not fitted:
        raise ValueError("`plot_fit` needs at least one fitted target")
    if truths is not None and len(truths) != len(fitted):
        raise ValueError(f"{len(truths)} truths for {len(fitted)} fitted targets")
    ncol = 8
    fig = new_figure(figsize=(2.3 * ncol, 2.5 * len(fitted)))
    grid = np.atleast_2d(fig.subplots(len(fitted), ncol, squeeze=False))
    for row, f in enumerate(fitted):
        imgs = fit_images(capture, f)
        res = f.result
        lim = max(float(np.max(np.abs(x))) for x in imgs.residual)
        for c in range(2):
            u0, v0, _, _ = imgs.windows[c]
            vmax = max(float(imgs.observed[c].max()), float(imgs.model[c].max()))
            head = f"dot {f.id} {_CAMERAS[c]} @({u0},{v0})"
            _draw_image(grid[row, 3 * c], imgs.observed[c], f"{head}\nobserved", False, vmax)
            _draw_image(grid[row, 3 * c + 1], imgs.model[c], "rendered (SMP fit)", False, vmax)
            rms = float(np.sqrt(np.mean(imgs.residual[c] ** 2)))
            _draw_image(
                grid[row, 3 * c + 2], imgs.residual[c], f"residual, rms {rms:.2f}", True, lim
            )
        plot_path(
            np.asarray(res.D),
            np.asarray(res.D_sd),
            D0=np.asarray(res.D0),
            truth=None if truths is None else truths[row],
            axes=grid[row, 6:8],
        )
        conv = "converged" if bool(res.converged) else "NOT converged"
        grid[row, 6].set_title(
            f"{conv}, {int(res.steps)} steps\nCRLB {float(res.crlb_mm):.3f} mm", fontsize=8
        )
    if path is not None:
        save_figure(fig, path, dpi=dpi)
    return fig
