"""Placing paths in the rig's view: random canonical paths scaled to a blur in the image."""

from __future__ import annotations

from collections.abc import Callable, Sequence

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ..camera import Camera, StereoRig
from .scene import DEPTH_MM, IMAGE_SIZE, RADIUS_MM, HelicalPath, PathTruth, image_extent, path_bbox

__all__ = ["random_path", "random_paths"]


def _inside(bbox, size, margin) -> bool:
    return (
        bbox[0] >= margin
        and bbox[1] >= margin
        and bbox[2] <= size[0] - 1 - margin
        and bbox[3] <= size[1] - 1 - margin
    )


def _overlap(a, b, gap) -> bool:
    return not (a[2] + gap < b[0] or b[2] + gap < a[0] or a[3] + gap < b[1] or b[3] + gap < a[1])


def _random_shape(rng: np.random.Generator) -> HelicalPath:
    """A helical arc of unit radius about a random axis (centre 0), before placing and scaling."""
    axis = rng.normal(size=3)
    e1 = rng.normal(size=3)
    e1 -= (e1 @ axis) / (axis @ axis) * axis
    return HelicalPath(
        np.zeros(3),
        axis=axis,
        e1=e1,
        radius_mm=1.0,
        phase_rad=rng.uniform(0.0, 2.0 * np.pi),
        span_rad=rng.uniform(0.5, 1.5) * np.pi,
        pitch_mm=rng.uniform(-0.3, 0.3),
        drift_mm=(0.0, 0.0, rng.uniform(-1.0, 1.0)),  # the drift in depth
        # A slow tilt: the normal turns by at most ~0.07 rad during the exposure. The spin
        # rz about the normal is invisible on a circle, so it stays 0.
        r_mid_rad=(rng.uniform(-0.25, 0.25), rng.uniform(-0.25, 0.25), 0.0),
        r_rate_rad=(rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), 0.0),
    )


def _scale_to_blur(path: HelicalPath, camera: Camera, blur_px: float) -> HelicalPath:
    """Scale the path's displacements so that its image extent in `camera` is blur_px.

    The extent is proportional to the scale up to perspective, so a few fixed-point
    steps s ← s · blur / extent(s) converge to rounding.
    """
    if blur_px == 0:
        return path.scaled(0.0)
    s = 1.0
    for _ in range(6):
        e = image_extent(camera, path.scaled(s))
        if not e > 0:
            raise ValueError("the path does not move in the image; cannot scale it to a blur")
        s *= blur_px / e
        if abs(e - blur_px) < 1e-9 * blur_px:
            break
    return path.scaled(s)


def random_path(
    rng: np.random.Generator,
    moments: int,
    blur_px: float,
    rig: StereoRig,
    *,
    radius_mm: float = RADIUS_MM,
    avoid: Sequence[PathTruth] = (),
    border_px: float = 48.0,
    gap_px: float = 12.0,
    max_tries: int = 1000,
    draw_shape: Callable[[np.random.Generator], HelicalPath] | None = None,
) -> PathTruth:
    """A random helical path at ≈ 1 m whose image blur in the left camera is `blur_px`.

    The shape (axis, radius, span, pitch, depth drift, tilt) and the position (x, y, z
    with z ∈ [950, 1050] mm) are drawn from `rng`; the displacements are then scaled so
    that the dot centre's image moves over an extent of exactly `blur_px` pixels in the
    left image (3–30 px typical). Positions are redrawn until the dot's whole image over
    the exposure lies ≥ `border_px` from the borders of both images and ≥ `gap_px` from
    the images of the paths in `avoid` (several dots per capture never overlap).

    `draw_shape(rng)`, if given, draws the shape instead of the canonical helical arc: any
    equinox module centred at 0 with `pose(t) -> (r, D)`, `scaled(s)` (displacements × s)
    and `to_dict()`, e.g. a path family the canonical scenario does not draw
    (experiments/robustness.py).
    """
    if not blur_px >= 0:
        raise ValueError(f"`random_path(blur_px={blur_px})` must be ≥ 0")
    if moments < 1:
        raise ValueError(f"`random_path(moments={moments})` must be ≥ 1")
    size = rig.image_size or IMAGE_SIZE
    avoid_boxes = [
        (path_bbox(rig.left, a.path, radius_mm), path_bbox(rig.right, a.path, radius_mm))
        for a in avoid
    ]
    shape = (_random_shape if draw_shape is None else draw_shape)(rng)
    for _ in range(max_tries):
        centre = np.array(
            [
                rng.uniform(-250.0, 330.0),
                rng.uniform(-200.0, 200.0),
                DEPTH_MM + rng.uniform(-50, 50),
            ]
        )
        path = _scale_to_blur(
            eqx.tree_at(lambda p: p.centre_mm, shape, jnp.asarray(centre)), rig.left, blur_px
        )
        bl = path_bbox(rig.left, path, radius_mm)
        br = path_bbox(rig.right, path, radius_mm)
        if not (_inside(bl, size, border_px) and _inside(br, size, border_px)):
            continue
        if any(_overlap(bl, a, gap_px) or _overlap(br, b, gap_px) for a, b in avoid_boxes):
            continue
        return PathTruth.of(path, moments, rig.left)
    raise ValueError(
        f"could not place a dot with {blur_px} px of blur in both images "
        f"({len(avoid)} other dots) in {max_tries} tries"
    )


def random_paths(
    rng: np.random.Generator,
    moments: int,
    blur_px: float | Sequence[float],
    rig: StereoRig,
    *,
    n_targets: int = 1,
    radius_mm: float = RADIUS_MM,
    draw_shape: Callable[[np.random.Generator], HelicalPath] | None = None,
) -> tuple[PathTruth, ...]:
    """`n_targets` non-overlapping random paths (`blur_px` one value, or one per target;
    `draw_shape` as in `random_path`)."""
    blurs = [float(blur_px)] * n_targets if np.ndim(blur_px) == 0 else [float(b) for b in blur_px]
    if len(blurs) != n_targets:
        raise ValueError(f"`blur_px` has {len(blurs)} values for {n_targets} targets")
    out: list[PathTruth] = []
    for b in blurs:
        out.append(
            random_path(rng, moments, b, rig, radius_mm=radius_mm, avoid=out, draw_shape=draw_shape)
        )
    return tuple(out)
