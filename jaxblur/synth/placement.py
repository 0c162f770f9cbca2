"""Placing paths in the rig's view: random shapes placed and scaled to a blur in the image.

`random_path` draws a shape (the canonical helical arc, or a family's: `families`), puts its
mid-exposure position where a `place_*` function says (the canonical box ≈ 1 m in front
of the rig, or off the image centre) and scales its displacements to a blur; `random_pair`
adds a second dot on the same part whose streak touches the first's.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Float

from ..camera import Camera, StereoRig
from ..rotation import euler_to_matrix
from .families import RigidOffset
from .scene import (
    DEPTH_MM,
    IMAGE_SIZE,
    RADIUS_MM,
    PathTruth,
    draw_helical,
    image_extent,
    path_bbox,
)

__all__ = [
    "bbox_inside",
    "place_canonical",
    "place_off_centre",
    "random_path",
    "random_paths",
    "random_pair",
    "streak_gap_px",
]

# A shape's drawing and placing functions (see `random_path`).
DrawShape = Callable[[np.random.Generator], eqx.Module]
Place = Callable[[np.random.Generator, StereoRig], Float[ArrayLike, "3"]]


def bbox_inside(bbox, size, margin) -> bool:
    """Whether a box (u0, v0, u1, v1) lies `margin` px or more inside an image of `size`."""
    return (
        bbox[0] >= margin
        and bbox[1] >= margin
        and bbox[2] <= size[0] - 1 - margin
        and bbox[3] <= size[1] - 1 - margin
    )


def _overlap(a, b, gap) -> bool:
    return not (a[2] + gap < b[0] or b[2] + gap < a[0] or a[3] + gap < b[1] or b[3] + gap < a[1])


def _scale_to_blur(path, camera: Camera, blur_px: float):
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


def place_canonical(rng: np.random.Generator, rig: StereoRig) -> np.ndarray:
    """The canonical position of a dot at mid-exposure (mm, world frame): x uniform in
    [−250, 330], y in [−200, 200], z in 1000 ± 50 (in view of both canonical cameras)."""
    return np.array(
        [
            rng.uniform(-250.0, 330.0),
            rng.uniform(-200.0, 200.0),
            DEPTH_MM + rng.uniform(-50, 50),
        ]
    )


@jax.jit
def _pixel_ray(camera: Camera, uv):
    # Jitted: the undistortion's Newton loop costs ~0.1 s a call dispatched op by op.
    return camera.pixel_rays(uv)


def place_off_centre(
    rng: np.random.Generator,
    rig: StereoRig,
    *,
    offset_px: float = 600.0,
    depth_mm: float = DEPTH_MM,
) -> np.ndarray:
    """A position whose image in the left camera is `offset_px` from its principal point (in
    the distorted image, where the pixels are), at a uniform angle, at a depth (the left
    camera's Z) uniform in `depth_mm` ± 50: where a lens's radial distortion matters
    (`wide_rig`). Angles that put the dot too near a border are redrawn by `random_path`
    (a 1080-px-high image has room for 600 px only within ≈ ±50° of the horizontal).
    Bind the keywords with a lambda to pass it as `place=`.
    """
    cam = rig.left
    a = rng.uniform(0.0, 2.0 * np.pi)
    z = depth_mm + rng.uniform(-50.0, 50.0)
    uv = jnp.array([float(cam.cx), float(cam.cy)]) + offset_px * jnp.array(
        [math.cos(a), math.sin(a)]
    )
    C, d, ok = _pixel_ray(cam, uv)
    if not bool(ok):
        return np.full(3, np.nan)  # beyond the distortion's range: redrawn by the caller
    return np.asarray(C) + z * np.asarray(d)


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
    draw_shape: DrawShape | None = None,
    place: Place | None = None,
) -> PathTruth:
    """A random path at ≈ 1 m whose image blur in the left camera is `blur_px`.

    The shape (by default the canonical helical arc: axis, radius, span, pitch, depth drift,
    tilt) and the position (by default x, y, z with z ∈ [950, 1050] mm) are drawn from
    `rng`; the displacements are then scaled so that the dot centre's image moves over an
    extent of exactly `blur_px` pixels in the left image (3–30 px typical). Positions are
    redrawn until the dot's whole image over the exposure lies ≥ `border_px` from the
    borders of both images and ≥ `gap_px` from the images of the paths in `avoid` (several
    dots per capture never overlap).

    `draw_shape(rng)`, if given, draws the shape instead of the canonical helical arc
    (`draw_helical`): any equinox module centred at 0 (its field `centre_mm`, the position
    at mid-exposure, is set here) with `pose(t) -> (r, D)`, `scaled(s)` (displacements × s)
    and `to_dict()`, e.g. one of the path families the canonical scenario does not draw
    (`jaxblur.synth.families`). `place(rng, rig)`, if given, draws the position instead of
    `place_canonical`, e.g. `place_off_centre`; a non-finite one is redrawn.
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
    shape = (draw_helical if draw_shape is None else draw_shape)(rng)
    place = place_canonical if place is None else place
    for _ in range(max_tries):
        centre = np.asarray(place(rng, rig), float)
        if not (centre.shape == (3,) and np.all(np.isfinite(centre))):
            continue
        path = _scale_to_blur(
            eqx.tree_at(lambda p: p.centre_mm, shape, jnp.asarray(centre)), rig.left, blur_px
        )
        bl = path_bbox(rig.left, path, radius_mm)
        br = path_bbox(rig.right, path, radius_mm)
        if not (bbox_inside(bl, size, border_px) and bbox_inside(br, size, border_px)):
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
    draw_shape: DrawShape | None = None,
    place: Place | None = None,
    pair_mm: float | None = None,
) -> tuple[PathTruth, ...]:
    """`n_targets` non-overlapping random paths (`blur_px` one value, or one per target;
    `draw_shape` and `place` as in `random_path`). With `pair_mm`, each target is a
    touching pair of dots that far apart on one part (`random_pair`): 2 · n_targets paths,
    each pair's two in a row."""
    blurs = [float(blur_px)] * n_targets if np.ndim(blur_px) == 0 else [float(b) for b in blur_px]
    if len(blurs) != n_targets:
        raise ValueError(f"`blur_px` has {len(blurs)} values for {n_targets} targets")
    kw = dict(radius_mm=radius_mm, draw_shape=draw_shape, place=place)
    out: list[PathTruth] = []
    for b in blurs:
        if pair_mm is None:
            out.append(random_path(rng, moments, b, rig, avoid=out, **kw))
        else:
            out.extend(random_pair(rng, moments, b, rig, pair_mm=pair_mm, avoid=out, **kw))
    return tuple(out)


# ------------------------------------------------------------------------------ touching pairs
_GAP_TIMES, _GAP_RIM = 65, 64


@jax.jit
def _streak_points(camera: Camera, path, radius_mm):
    r, D = path.pose(jnp.linspace(0.0, 1.0, _GAP_TIMES))
    a = jnp.linspace(0.0, 2.0 * jnp.pi, _GAP_RIM, endpoint=False)
    rim = radius_mm * jnp.stack([jnp.cos(a), jnp.sin(a), jnp.zeros_like(a)], axis=-1)
    X = jnp.einsum("tij,kj->tki", euler_to_matrix(r), rim) + D[:, None, :]
    return camera.project(D), camera.project(X)


def streak_gap_px(camera: Camera, a, b, radius_mm: float = RADIUS_MM) -> float:
    """The gap (px) between the streaks of two dots' paths `a` and `b` in `camera`'s image;
    ≤ 0 where they overlap.

    Each streak is the union over the exposure of the dot's image (a near-circular ellipse);
    at 65 times each, the images of the two dots are compared along the line through their
    centres' images, their rims (64-gons) giving the extents: the separation
    min over the two times of |c_b − c_a| − h_a(u) − h_b(−u), u = (c_b − c_a) / |c_b − c_a|,
    h the extent of a rim from its centre along u. For circles that is their distance; for
    the canonical dots' ellipses (axis ratio ≥ 0.94) it is within ≈ 0.1 px of it.
    """
    ca, pa = (np.asarray(x) for x in _streak_points(camera, a, float(radius_mm)))
    cb, pb = (np.asarray(x) for x in _streak_points(camera, b, float(radius_mm)))
    d = cb[None, :, :] - ca[:, None, :]  # (Ta, Tb, 2)
    dist = np.linalg.norm(d, axis=-1)
    u = d / np.maximum(dist, 1e-12)[..., None]
    ha = np.max(np.einsum("akx,abx->abk", pa - ca[:, None, :], u), axis=-1)
    hb = np.max(np.einsum("bkx,abx->abk", pb - cb[:, None, :], -u), axis=-1)
    return float(np.min(dist - ha - hb))


def random_pair(
    rng: np.random.Generator,
    moments: int,
    blur_px: float,
    rig: StereoRig,
    *,
    pair_mm: float,
    radius_mm: float = RADIUS_MM,
    avoid: Sequence[PathTruth] = (),
    border_px: float = 48.0,
    gap_px: float = 12.0,
    touch_px: float = 1.0,
    max_tries: int = 200,
    directions: int = 8,
    draw_shape: DrawShape | None = None,
    place: Place | None = None,
) -> tuple[PathTruth, PathTruth]:
    """Two dots on one rigid part, `pair_mm` apart, whose streaks touch or overlap.

    The first is `random_path`'s (with `blur_px`, `draw_shape`, `place`, `avoid`); the
    second is on the same part (`families.RigidOffset`): the same motion and attitude,
    offset by `pair_mm` in the dots' plane in a direction uniform in [0, 2π). Directions
    (`directions` a placement) and placements (`max_tries`) are redrawn until the second
    dot lies ≥ `border_px` inside both images, ≥ `gap_px` from the paths in `avoid`, and
    the two streaks are at most `touch_px` apart (`streak_gap_px`) in at least one camera.
    The markers must not overlap on the part (`pair_mm` ≥ 2 · `radius_mm`); the streaks
    touch only where the motion along the offset exceeds the gap between the markers,
    `pair_mm` − 2 · `radius_mm` (a few px at the canonical sizes: 12 mm apart, 10 px of
    blur touch in most directions).
    """
    if not pair_mm >= 2.0 * radius_mm:
        raise ValueError(
            f"`pair_mm={pair_mm}` must be ≥ 2 · radius_mm = {2 * radius_mm:g}: the two dots "
            "are separate markers on the part"
        )
    size = rig.image_size or IMAGE_SIZE
    avoid_boxes = [
        (path_bbox(rig.left, a.path, radius_mm), path_bbox(rig.right, a.path, radius_mm))
        for a in avoid
    ]
    kw = dict(border_px=border_px, gap_px=gap_px, draw_shape=draw_shape, place=place)
    for _ in range(max_tries):
        first = random_path(rng, moments, blur_px, rig, radius_mm=radius_mm, avoid=avoid, **kw)
        for _ in range(directions):
            a = rng.uniform(0.0, 2.0 * np.pi)
            second = RigidOffset(
                first.path, jnp.asarray(pair_mm * np.array([math.cos(a), math.sin(a), 0.0]))
            )
            bl = path_bbox(rig.left, second, radius_mm)
            br = path_bbox(rig.right, second, radius_mm)
            if not (bbox_inside(bl, size, border_px) and bbox_inside(br, size, border_px)):
                continue
            if any(_overlap(bl, p, gap_px) or _overlap(br, q, gap_px) for p, q in avoid_boxes):
                continue
            gaps = [streak_gap_px(c, first.path, second, radius_mm) for c in rig.cameras]
            if min(gaps) <= touch_px:
                return first, PathTruth.of(second, moments, rig.left)
    raise ValueError(
        f"could not place a touching pair {pair_mm} mm apart with {blur_px} px of blur in "
        f"{max_tries} placements × {directions} directions"
    )
