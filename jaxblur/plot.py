"""Figures of fits: observed, rendered and residual crops, and fitted paths with uncertainty.

This is an edge module (like `io` and `cli`): it reads fit results and draws them; the
physics stays in `render` and `fit`. matplotlib is not a dependency of jaxblur: it is
imported when a figure is drawn, with a clear message if it is missing. Figures are built
as `matplotlib.figure.Figure` objects without pyplot, so nothing here changes pyplot's
global state or backend: a figure returned to a notebook shows inline, and one saved from a
script (or a machine without a display) is drawn by the Agg canvas.

- `fit_images`: per camera, the observed crop and the model image at the fitted path
  (the SMP renderer, or the PMP baseline); no matplotlib needed.
- `write_figures`: the figures of ``jaxblur fit --plot``, beside result.json: an overview
  (`plot_overview`) and one figure per dot (`plot_dot`: crops, the path in three planes
  and in 3-D, its uncertainty as ellipses magnified by a factor the legend states, time as
  colour). `plot_fit`: every dot in one figure, one row each.
- `show_crops`, `plot_path`, `plot_path_3d`, `save_figure`: the pieces, also used by the
  notebooks. Coordinates are drawn relative to the path's mean, and the labels say so
  ("x − x̄ (mm), x̄ = −31.0 mm").
"""

from __future__ import annotations

import math
import os
import re
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .prepare import moment_step_px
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
    from .result import FittedTarget

__all__ = [
    "T_LABEL",
    "FitImages",
    "ellipse_scale",
    "figure_paths",
    "fit_images",
    "new_figure",
    "plot_dot",
    "plot_fit",
    "plot_overview",
    "plot_path",
    "plot_path_3d",
    "relative_label",
    "save_figure",
    "scale_text",
    "show_crops",
    "time_colorbar",
    "write_figures",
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
    boxes[c] = (u0, v0, w, h), the crop in the full image.
    """

    observed: tuple[np.ndarray, np.ndarray]
    model: tuple[np.ndarray, np.ndarray]
    boxes: tuple[tuple[int, int, int, int], tuple[int, int, int, int]]

    @property
    def residual(self) -> tuple[np.ndarray, np.ndarray]:
        return tuple(o - m for o, m in zip(self.observed, self.model, strict=True))

    def rms(self) -> float:
        """RMS of the residual over both crops (gray levels)."""
        r = np.concatenate([x.ravel() for x in self.residual])
        return float(np.sqrt(np.mean(r * r)))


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
    S = int(substeps or substeps_for(moment_step_px(capture.rig, np.asarray(D))))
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
        u0, v0, w, h = fitted.boxes[c]
        crop = make_ray_grid(cam, u0, v0, w, h)
        ph = Photometry(*phot[c])  # background, contrast, PSF variance
        if model == "smp":
            m = blurred_image(crop, target, ph, r_sub, D_sub, psf_radius=PSF_RADIUS)
        else:
            m = pmp_image(crop, cam, target, ph, r_sub, D_sub, psf_radius=PSF_RADIUS)
        obs.append(np.asarray(img[v0 : v0 + h, u0 : u0 + w], dtype=float))
        mod.append(np.asarray(m, dtype=float))
    return FitImages(tuple(obs), tuple(mod), tuple(tuple(map(int, w)) for w in fitted.boxes))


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
_AXIS_NOTE = ("", ", down", ", depth")  # the world (left camera) frame: x right, y down, z forward
T_LABEL = "t (fraction of the exposure)"
_T_CMAP = "viridis"
_QUALITY_COLOURS = {"good": "tab:green", "suspect": "tab:orange", "failed": "tab:red"}


def _num(v: float, digits: int = 1) -> str:
    """A number as a label writes it, with a true minus sign (−31.0, not -31.0)."""
    return f"{v:.{digits}f}".replace("-", "\u2212")


def relative_label(axis: int, centre: float) -> str:
    """The label of a coordinate drawn relative to its mean: "x − x̄ (mm), x̄ = −31.0 mm"."""
    n = "xyz"[axis]
    return rf"${n} - \bar{{{n}}}$ (mm{_AXIS_NOTE[axis]}),  $\bar{{{n}}}$ = {_num(centre)} mm"


def _covariances(D: np.ndarray, D_sd: Any | None, D_cov: Any | None) -> np.ndarray | None:
    """(N, 3, 3) covariances of the positions: D_cov, else diag(D_sd²), else None."""
    if D_cov is not None:
        cov = np.asarray(D_cov, dtype=float)
        if cov.shape != (D.shape[0], 3, 3):
            raise ValueError(f"`D_cov` must be ({D.shape[0]}, 3, 3), got {cov.shape}")
        return cov
    if D_sd is not None:
        sd = np.asarray(D_sd, dtype=float)
        if sd.shape != D.shape:
            raise ValueError(f"`D_sd` must be {D.shape}, got {sd.shape}")
        return np.einsum("ni,ij->nij", sd**2, np.eye(3))
    return None


def ellipse_scale(D: Any, cov: Any, sigma: float = 2.0, fill: float = 1 / 12) -> float:
    """The factor (1, 2 or 5 × 10^k, at least 1) that makes the `sigma`-σ ellipses of
    `cov` (N, 3, 3) visible beside the path D (N, 3): their median largest semi-axis
    about `fill` of the path's extent. 1 where they are visible as they are."""
    D = np.asarray(D, dtype=float)
    cov = np.asarray(cov, dtype=float)
    ok = np.all(np.isfinite(cov), axis=(1, 2))
    if not ok.any():
        return 1.0
    semi = sigma * np.sqrt(np.maximum(np.linalg.eigvalsh(cov[ok])[:, -1], 0.0))
    size = float(np.median(semi))
    extent = float(np.max(np.ptp(D, axis=0))) if D.shape[0] > 1 else 0.0
    if not (size > 0 and extent > 0) or size >= fill * extent:
        return 1.0
    want = fill * extent / size
    exp = math.floor(math.log10(want))
    mant = max(m for m in (1, 2, 5) if m <= want / 10**exp)
    return float(mant * 10**exp)


def scale_text(sigma: float, scale: float) -> str:
    """What the ellipses show, as the legend says it: "ellipses: 2σ × 10"."""
    k = f"{sigma:g}σ"
    return f"ellipses: {k}" if scale == 1 else f"ellipses: {k} × {scale:g}"


def _time_norm():
    from matplotlib.colors import Normalize

    return Normalize(0.0, 1.0)


def _path_colours(n: int) -> tuple[np.ndarray, Any]:
    from matplotlib import colormaps

    t = (np.arange(n) + 0.5) / n  # the moment times, t_k = (k − ½)/N
    return t, colormaps[_T_CMAP]


def time_colorbar(fig: Figure, axes, **kwargs):
    """A colour bar of the moment times beside `axes`, labelled "t (fraction of the exposure)"."""
    from matplotlib import colormaps
    from matplotlib.cm import ScalarMappable

    sm = ScalarMappable(norm=_time_norm(), cmap=colormaps[_T_CMAP])
    return fig.colorbar(sm, ax=axes, label=T_LABEL, **kwargs)


def plot_path(
    D: Any,
    D_sd: Any | None = None,
    *,
    D_cov: Any | None = None,
    D0: Any | None = None,
    truth: Any | None = None,
    planes: Sequence[str] = ("xy", "xz"),
    axes: Sequence[Axes] | None = None,
    label: str = "fitted",
    sigma: float = 2.0,
    scale: float | None = None,
    colorbar: bool = True,
) -> Figure:
    """Projections of a path D (N, 3) in mm, with its uncertainty, time as colour.

    Each moment's position is a point coloured by its time t (a colour bar says so), the
    moments joined in order; around each, the ellipse of its covariance projected on the
    plane (D_cov (N, 3, 3); or the axis-aligned one of D_sd (N, 3)) at `sigma` σ,
    magnified by `scale` (None: `ellipse_scale`, so that they are visible at all) as the
    legend states ("ellipses: 2σ × 10"). The initial path (D0, dashed) and the truth (a
    thin black line), if given, are drawn beside it. planes: any of "xy", "xz", "yz"
    (world = left camera frame: x right, y down, z forward, so "xz" shows the depth).
    Coordinates are relative to the fitted path's mean, which each axis label states,
    so that sub-millimetre motion is visible at 1 m. Returns the Figure (of `axes`, if
    given).
    """
    from matplotlib.collections import LineCollection
    from matplotlib.lines import Line2D
    from matplotlib.patches import Ellipse

    D = np.asarray(D, dtype=float)
    if D.ndim != 2 or D.shape[1] != 3:
        raise ValueError(f"`D` must be (N, 3), got {D.shape}")
    for p in planes:
        if p not in _PLANES:
            raise ValueError(f"plane {p!r} must be one of {sorted(_PLANES)}")
    if axes is None:
        fig = new_figure(figsize=(3.6 * len(planes) + (0.8 if colorbar else 0), 3.6))
        axes = np.atleast_1d(fig.subplots(1, len(planes), squeeze=False)).ravel()
    fig = axes[0].figure
    cov = _covariances(D, D_sd, D_cov)
    if cov is not None and scale is None:
        scale = ellipse_scale(D, cov, sigma)
    t, cmap = _path_colours(D.shape[0])
    o = D.mean(axis=0)
    P = D - o
    for ax, p in zip(axes, planes, strict=True):
        i, j = _PLANES[p]
        if truth is not None:
            T = np.asarray(truth, dtype=float) - o
            ax.plot(T[:, i], T[:, j], "-", color="0.1", lw=0.7, zorder=6)  # over the fit
        if D0 is not None:
            P0 = np.asarray(D0, dtype=float) - o
            ax.plot(P0[:, i], P0[:, j], "--", color="0.55", lw=1, marker=".", ms=3, zorder=1)
        if cov is not None:
            for k in range(D.shape[0]):
                c2 = cov[k][np.ix_((i, j), (i, j))]
                if not np.all(np.isfinite(c2)):
                    continue
                vals, vecs = np.linalg.eigh(c2)
                half = sigma * scale * np.sqrt(np.maximum(vals, 0.0))
                angle = math.degrees(math.atan2(vecs[1, 1], vecs[0, 1]))
                ax.add_patch(
                    Ellipse(
                        (P[k, i], P[k, j]),
                        2 * half[1],
                        2 * half[0],
                        angle=angle,
                        facecolor=(*cmap(t[k])[:3], 0.12),
                        edgecolor=cmap(t[k]),
                        lw=0.8,
                        zorder=2,
                    )
                )
        seg = np.stack([P[:-1][:, (i, j)], P[1:][:, (i, j)]], axis=1)
        lc = LineCollection(seg, cmap=cmap, norm=_time_norm(), lw=1.4, zorder=4)
        lc.set_array(0.5 * (t[:-1] + t[1:]))
        ax.add_collection(lc)
        ax.scatter(P[:, i], P[:, j], c=t, cmap=cmap, norm=_time_norm(), s=12, zorder=5)
        ax.set_xlabel(relative_label(i, o[i]), fontsize=8)
        ax.set_ylabel(relative_label(j, o[j]), fontsize=8)
        ax.ticklabel_format(useOffset=False, style="plain")
        ax.tick_params(labelsize=7)
        ax.set_aspect("equal", adjustable="datalim")
        ax.autoscale_view()
        ax.grid(alpha=0.3)
        if j == 1:
            ax.invert_yaxis()  # y points down in the camera frame
    handles = [Line2D([], [], color=cmap(0.5), marker="o", ms=3, lw=1.4, label=label)]
    if cov is not None:
        handles.append(
            Ellipse(
                (0, 0), 1, 1, facecolor="none", edgecolor=cmap(0.5), label=scale_text(sigma, scale)
            )
        )
    if D0 is not None:
        handles.append(Line2D([], [], color="0.55", ls="--", marker=".", ms=3, label="initial"))
    if truth is not None:
        handles.append(Line2D([], [], color="0.1", lw=0.8, label="truth"))
    axes[0].legend(handles=handles, fontsize=7, loc="best")
    if colorbar:
        time_colorbar(fig, list(axes), shrink=0.9)
    return fig


def plot_path_3d(
    D: Any,
    D_cov: Any | None = None,
    *,
    D0: Any | None = None,
    truth: Any | None = None,
    ax: Axes | None = None,
    sigma: float = 2.0,
    scale: float | None = None,
) -> Figure:
    """A 3-D view of a path D (N, 3) in mm, relative to its mean, time as colour.

    Each moment's `sigma`-σ ellipsoid (D_cov (N, 3, 3)) is drawn by its three principal
    axes, magnified by `scale` (None: `ellipse_scale`) as the title states. The plot's
    vertical axis is the camera's y, pointing down as in the images; its depth axis the
    camera's z. Returns the Figure (of `ax`, if given: a 3-D Axes).
    """
    from matplotlib.ticker import MaxNLocator

    D = np.asarray(D, dtype=float)
    if D.ndim != 2 or D.shape[1] != 3:
        raise ValueError(f"`D` must be (N, 3), got {D.shape}")
    if ax is None:
        fig = new_figure(figsize=(4.6, 4.2))
        ax = fig.add_subplot(projection="3d")
    fig = ax.figure
    cov = _covariances(D, None, D_cov)
    if cov is not None and scale is None:
        scale = ellipse_scale(D, cov, sigma)
    t, cmap = _path_colours(D.shape[0])
    o = D.mean(axis=0)
    P = D - o
    order = (0, 2, 1)  # plot axes: x, z (depth), y (down)

    def xyz(A):
        return [A[:, c] for c in order]

    if truth is not None:
        ax.plot(*xyz(np.asarray(truth, dtype=float) - o), "-", color="0.1", lw=0.8)
    if D0 is not None:
        ax.plot(*xyz(np.asarray(D0, dtype=float) - o), "--", color="0.55", lw=1)
    if cov is not None:
        for k in range(D.shape[0]):
            if not np.all(np.isfinite(cov[k])):
                continue
            vals, vecs = np.linalg.eigh(cov[k])
            for a in range(3):
                h = sigma * scale * math.sqrt(max(vals[a], 0.0)) * vecs[:, a]
                seg = np.stack([P[k] - h, P[k] + h])
                ax.plot(*xyz(seg), "-", color=cmap(t[k]), lw=0.7, alpha=0.6)
    for k in range(D.shape[0] - 1):
        ax.plot(*xyz(P[k : k + 2]), "-", color=cmap(0.5 * (t[k] + t[k + 1])), lw=1.4)
    ax.scatter(*xyz(P), c=t, cmap=cmap, norm=_time_norm(), s=10, depthshade=False)
    # A cube around the path, so that the three axes share one scale.
    half = 0.5 * max(float(np.max(np.ptp(P, axis=0))), 1e-6) * 1.1
    mid = 0.5 * (P.max(axis=0) + P.min(axis=0))
    for setter, c in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), order, strict=True):
        setter(mid[c] - half, mid[c] + half)
    ax.invert_zaxis()  # y points down
    for setter, c in zip((ax.set_xlabel, ax.set_ylabel, ax.set_zlabel), order, strict=True):
        n = "xyz"[c]
        setter(rf"${n} - \bar{{{n}}}$ (mm{_AXIS_NOTE[c]})", fontsize=7, labelpad=2)
    for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
        axis.set_major_locator(MaxNLocator(4))
    ax.tick_params(labelsize=6, pad=0)
    means = ", ".join(_num(v) for v in o)
    title = rf"3-D view, $(\bar{{x}}, \bar{{y}}, \bar{{z}})$ = ({means}) mm"
    if cov is not None:
        title += f"\n{scale_text(sigma, scale)}, drawn by their principal axes"
    ax.set_title(title, fontsize=8)
    return fig


# ----------------------------------------------------------------------------- the fit figures
def _crops_row(axes, capture: Capture, f: FittedTarget) -> None:
    """Observed, rendered and residual crops of both cameras on six axes."""
    imgs = fit_images(capture, f)
    lim = max(float(np.max(np.abs(x))) for x in imgs.residual)
    for c in range(2):
        u0, v0, _, _ = imgs.boxes[c]
        vmax = max(float(imgs.observed[c].max()), float(imgs.model[c].max()))
        head = f"dot {f.id} {_CAMERAS[c]} @({u0},{v0})"
        _draw_image(axes[3 * c], imgs.observed[c], f"{head}\nobserved", False, vmax)
        _draw_image(axes[3 * c + 1], imgs.model[c], "rendered (SMP fit)", False, vmax)
        rms = float(np.sqrt(np.mean(imgs.residual[c] ** 2)))
        _draw_image(axes[3 * c + 2], imgs.residual[c], f"residual, rms {rms:.2f}", True, lim)


def _verdict(f: FittedTarget) -> str:
    res = f.result
    codes = ", ".join(w["code"] for w in f.warnings)
    conv = "converged" if bool(res.converged) else "NOT converged"
    return (
        f"dot {f.id}: {f.quality}{f' ({codes})' if codes else ''}; {f.model}, "
        f"{int(res.steps)} steps, {conv}; CRLB {float(res.crlb_mm):.3f} mm; residual rms "
        f"{float(res.residual_rms):.2f} (noise σ {float(res.noise_sigma):.2f})"
    )


def plot_fit(
    capture: Capture,
    fitted: Sequence[FittedTarget],
    path: str | os.PathLike | None = None,
    *,
    truths: Sequence[Any] | None = None,
    dpi: int = 110,
    sigma: float = 2.0,
) -> Figure:
    """All fitted targets in one figure, one row each.

    Per row: the observed, rendered (SMP at the fit) and residual crops of the left and
    right cameras, then the fitted path in x–y and x–z (`plot_path`: time as colour, the
    covariance ellipses at `sigma` σ, magnified as the legend states) beside the initial
    path. truths: optional true paths (N, 3), one per target. The residual maps share one
    colour scale per row. Saved atomically to `path` if given (see `save_figure`);
    returns the Figure. `plot_dot` draws one target larger, with a 3-D view.
    """
    fitted = list(fitted)
    if not fitted:
        raise ValueError("`plot_fit` needs at least one fitted target")
    if truths is not None and len(truths) != len(fitted):
        raise ValueError(f"{len(truths)} truths for {len(fitted)} fitted targets")
    ncol = 8
    fig = new_figure(figsize=(2.4 * ncol + 1, 2.8 * len(fitted)))
    grid = np.atleast_2d(fig.subplots(len(fitted), ncol, squeeze=False))
    for row, f in enumerate(fitted):
        _crops_row(grid[row, :6], capture, f)
        res = f.result
        plot_path(
            np.asarray(res.D),
            D_cov=np.asarray(res.D_cov),
            D0=np.asarray(res.D0),
            truth=None if truths is None else truths[row],
            axes=grid[row, 6:8],
            sigma=sigma,
            colorbar=False,
        )
        grid[row, 6].set_title(
            f"{f.quality}, {f.model}, CRLB {float(res.crlb_mm):.3f} mm", fontsize=8
        )
    time_colorbar(fig, list(grid[:, 6:8].ravel()), shrink=0.6)
    if path is not None:
        save_figure(fig, path, dpi=dpi)
    return fig


def plot_dot(
    capture: Capture,
    fitted: FittedTarget,
    path: str | os.PathLike | None = None,
    *,
    truth: Any | None = None,
    dpi: int = 110,
    sigma: float = 2.0,
) -> Figure:
    """One fitted target's figure: its verdict as the title; the observed, rendered and
    residual crops of both cameras; its path in x–y, x–z and y–z and in a 3-D view, with
    time as colour and each moment's covariance ellipse at `sigma` σ, magnified by one
    factor for all four panels as the legend states; the initial path and, if given, the
    truth (N, 3). Saved atomically to `path` if given; returns the Figure."""
    res = fitted.result
    D, cov = np.asarray(res.D), np.asarray(res.D_cov)
    scale = ellipse_scale(D, cov, sigma)
    fig = new_figure(figsize=(15, 8.2))
    fig.suptitle(_verdict(fitted), fontsize=10)
    top, bottom = fig.subfigures(2, 1, height_ratios=(1.0, 1.45))
    _crops_row(top.subplots(1, 6), capture, fitted)
    flat = [bottom.add_subplot(1, 4, k + 1) for k in range(3)]
    plot_path(
        D,
        D_cov=cov,
        D0=np.asarray(res.D0),
        truth=truth,
        planes=("xy", "xz", "yz"),
        axes=flat,
        sigma=sigma,
        scale=scale,
        colorbar=False,
    )
    ax3 = bottom.add_subplot(1, 4, 4, projection="3d")
    plot_path_3d(D, cov, D0=np.asarray(res.D0), truth=truth, ax=ax3, sigma=sigma, scale=scale)
    time_colorbar(bottom, [*flat, ax3], shrink=0.8)
    if path is not None:
        save_figure(fig, path, dpi=dpi)
    return fig


def plot_overview(
    capture: Capture,
    fitted: Sequence[FittedTarget],
    path: str | os.PathLike | None = None,
    *,
    skipped: Sequence[dict] = (),
    dpi: int = 110,
) -> Figure:
    """Where a capture's dots are and what came of them: the left image with each fitted
    dot's crop, its id and its verdict's colour (a skipped dot as a cross), and a table
    of the dots (quality and warnings, path model, steps, CRLB, residual RMS against
    the noise). Saved atomically to `path` if given; returns the Figure."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Rectangle

    fitted = list(fitted)
    n = len(fitted)
    fig = new_figure(figsize=(10, 6.2 + 0.22 * n))
    ax, tab = fig.subplots(2, 1, height_ratios=(5.0, 0.5 + 0.22 * n))
    img = np.asarray(capture.left, dtype=float)
    h, w = img.shape
    # A screen's worth of pixels, each the mean of a block (a dot stays visible, the noise
    # averages down).
    step = max(1, math.ceil(w / 640))
    hb, wb = h // step, w // step
    small = img[: hb * step, : wb * step].reshape(hb, step, wb, step).mean(axis=(1, 3))
    # The background's noise as one flat level, so that the dots stand out.
    med = float(np.median(small))
    noise = 1.4826 * float(np.median(np.abs(small - med)))
    if capture.polarity == "dark":
        vmin, vmax = float(small.min()), med - 3 * noise
    else:
        vmin, vmax = med + 3 * noise, float(small.max())
    ax.imshow(
        small,
        cmap="gray",
        vmin=vmin,
        vmax=max(vmax, vmin + 1e-9),
        extent=(-0.5, wb * step - 0.5, hb * step - 0.5, -0.5),
        interpolation="antialiased",
    )
    for f in fitted:
        u0, v0, bw, bh = f.boxes[0]
        colour = _QUALITY_COLOURS.get(f.quality, "tab:gray")
        ax.add_patch(Rectangle((u0 - 0.5, v0 - 0.5), bw, bh, fill=False, ec=colour, lw=1.2))
        ax.annotate(
            str(f.id),
            (u0 + bw, v0),
            color=colour,
            fontsize=9,
            xytext=(2, 2),
            textcoords="offset points",
        )
    for sk in skipped:
        if sk.get("left_px") is not None:
            u, v = sk["left_px"]
            ax.plot([u], [v], "x", color="tab:purple", ms=8, mew=1.5)
    ax.set_xlabel("u (px, column)")
    ax.set_ylabel("v (px, row)")
    ax.set_title(
        f"{capture.image_paths[0].name}: {len(fitted)} dot(s) fitted, {len(skipped)} skipped",
        fontsize=9,
    )
    handles = [Line2D([], [], color=c, lw=2, label=q) for q, c in _QUALITY_COLOURS.items()] + [
        Line2D([], [], color="tab:purple", marker="x", ls="", label="skipped")
    ]
    ax.legend(handles=handles, fontsize=7, loc="upper right")
    tab.set_axis_off()
    head = ["id", "quality", "warnings", "model", "steps", "CRLB (mm)", "rms / σ"]
    rows = []
    for f in fitted:
        res = f.result
        rows.append(
            [
                str(f.id),
                f.quality,
                ", ".join(w["code"] for w in f.warnings) or "–",
                f.model,
                str(int(res.steps)) + ("" if bool(res.converged) else " (not conv.)"),
                f"{float(res.crlb_mm):.3f}",
                f"{float(res.residual_rms) / float(res.noise_sigma):.2f}",
            ]
        )
    if rows:
        table = tab.table(cellText=rows, colLabels=head, loc="center", cellLoc="left")
        table.auto_set_font_size(False)
        table.set_fontsize(8)
        table.auto_set_column_width(list(range(len(head))))
        for k, f in enumerate(fitted):
            table[k + 1, 1].get_text().set_color(_QUALITY_COLOURS.get(f.quality, "0.3"))
    tab.set_title("the fitted dots (each has a figure of its own beside this one)", fontsize=9)
    if path is not None:
        save_figure(fig, path, dpi=dpi)
    return fig


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("._") or "_"


def figure_paths(result_path: str | os.PathLike, ids: Sequence[Any]) -> list[Path]:
    """Where `write_figures` puts the figures of a result.json: beside it, the overview
    RESULT_overview.png first, then RESULT_dot_ID.png for each of `ids` (an id's
    characters other than letters, digits, "_", "." and "-" become "_"; two ids that
    would then share a name are told apart by their place, "_2", "_3", ...)."""
    result_path = Path(result_path)
    stem = result_path.stem
    out = [result_path.with_name(f"{stem}_overview.png")]
    seen: dict[str, int] = {}
    for i in ids:
        name = _safe(str(i))
        seen[name] = seen.get(name, 0) + 1
        if seen[name] > 1:
            name = f"{name}_{seen[name]}"
        out.append(result_path.with_name(f"{stem}_dot_{name}.png"))
    return out


def write_figures(
    capture: Capture,
    fitted: Sequence[FittedTarget],
    result_path: str | os.PathLike,
    *,
    skipped: Sequence[dict] = (),
    truths: Sequence[Any] | None = None,
    dpi: int = 110,
) -> list[Path]:
    """The figures of ``jaxblur fit --plot``, beside `result_path` (`figure_paths`): the
    overview (`plot_overview`) and one figure per fitted dot (`plot_dot`). Each is
    written atomically and its memory freed before the next is drawn. Returns the paths,
    the overview first."""
    fitted = list(fitted)
    if truths is not None and len(truths) != len(fitted):
        raise ValueError(f"{len(truths)} truths for {len(fitted)} fitted targets")
    paths = figure_paths(result_path, [f.id for f in fitted])
    plot_overview(capture, fitted, paths[0], skipped=skipped, dpi=dpi)
    for k, (f, p) in enumerate(zip(fitted, paths[1:], strict=True)):
        plot_dot(capture, f, p, truth=None if truths is None else truths[k], dpi=dpi)
    return paths
