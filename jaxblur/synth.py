"""Synthetic captures with known truth: the canonical scenario (docs/results.md).

A scene is a calibrated stereo rig and one or more dots, each moving along a helical arc
(with a drift in depth and a slow tilt of its normal) during the exposure. The images are
rendered with much higher fidelity than the fit's model, so that a test never fits the
renderer to its own output:

| | fit's model (`render.render_smp`) | synth |
| --- | --- | --- |
| edges | exact box coverage of a straight edge | hard edge, point samples |
| samples per pixel | 1 | 64 (8 × 8) |
| exposure | N moments × few substeps, piecewise linear | 256 times on the continuous path |

then Gaussian read noise (optionally shot noise) and quantisation to 8 or 16 bits.

`synthesize` writes a capture folder (the input contract, through `jaxblur.io`) with a
`truth.json` beside the images; `jaxblur synth` is its command line.
"""

from __future__ import annotations

import functools
import math
import os
import shutil
import uuid
from collections.abc import Callable, Sequence
from pathlib import Path

import cv2
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, UInt

from .camera import Camera, StereoRig
from .io import write_capture, write_result
from .render import make_ray_grid, moment_times
from .rotation import euler_to_matrix

__all__ = [
    "HelicalPath",
    "PathTruth",
    "canonical_rig",
    "random_path",
    "random_paths",
    "path_bbox",
    "crop_box",
    "image_extent",
    "mid_exposure_px",
    "render_path_crop",
    "render_clean",
    "add_noise",
    "render_capture",
    "synthesize",
]

# The canonical scenario (docs/results.md).
IMAGE_SIZE = (1920, 1080)  # (width, height)
BASELINE_MM = 300.0
VERGENCE_RAD = math.radians(12.0)
DEPTH_MM = 1000.0
RADIUS_MM = 5.0

# Independent random streams of one seed: changing how many numbers one part draws (say,
# the number of targets) must not change the others (the rig, the noise).
_RIG_STREAM, _SCENE_STREAM, _NOISE_STREAM = 1, 2, 3

# What `synthesize` writes into a capture folder.
CAPTURE_FILES = ("calibration.yaml", "left.png", "right.png", "capture.json", "truth.json")


# ------------------------------------------------------------------------------------ rig
def canonical_rig(seed: int | None = None) -> StereoRig:
    """The canonical stereo rig: two 1920×1080 cameras, f ≈ 2500 px, 300 mm baseline.

    The left camera is the world frame. The right camera's centre is at (+300, 0, 0) mm in
    it, and the right camera is turned by 12° about Y toward the left camera's axis (its
    optical axis is (−sin 12°, 0, cos 12°) in the left frame), so both see a point ≈ 1 m in
    front of the rig. As ``cv2.stereoCalibrate``: X_right = R X_left + T with
    R = Ry(12°), T = −R · (300, 0, 0).

    Distortion (k1, k2, p1, p2, k3) ≈ (−0.12, 0.05, 1e−4, 1e−4, 0), principal points a few
    pixels off the centre. With a `seed`, every intrinsic (fx, fy, cx, cy and the four
    distortion coefficients, each camera on its own) is scaled by a factor uniform in
    [0.99, 1.01], so that nothing downstream can depend on the exact round values.
    """
    w, h = IMAGE_SIZE
    nominal = (
        # fx, fy, cx, cy, k1, k2, p1, p2
        np.array(
            [2500.0, 2500.0, 0.5 * (w - 1) + 3.2, 0.5 * (h - 1) - 2.1, -0.12, 0.05, 1e-4, 1e-4]
        ),
        np.array(
            [2500.0, 2500.0, 0.5 * (w - 1) - 2.7, 0.5 * (h - 1) + 1.8, -0.12, 0.05, 1e-4, 1e-4]
        ),
    )
    if seed is not None:
        rng = np.random.default_rng([_RIG_STREAM, int(seed)])
        nominal = tuple(p * rng.uniform(0.99, 1.01, size=p.shape) for p in nominal)
    c, s = math.cos(VERGENCE_RAD), math.sin(VERGENCE_RAD)
    R = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])  # Ry(+12°)
    T = -R @ np.array([BASELINE_MM, 0.0, 0.0])

    def K_dist(p):
        K = np.array([[p[0], 0.0, p[2]], [0.0, p[1], p[3]], [0.0, 0.0, 1.0]])
        return K, np.array([p[4], p[5], p[6], p[7], 0.0])

    K1, D1 = K_dist(nominal[0])
    K2, D2 = K_dist(nominal[1])
    return StereoRig.from_opencv(K1, D1, K2, D2, R, T, IMAGE_SIZE)


# ------------------------------------------------------------------------------------ paths
class HelicalPath(eqx.Module):
    """A dot's continuous pose over the exposure t ∈ [0, 1]: a helical arc, a drift and a tilt.

    With τ = t − ½ and φ(τ) = phase + span · τ:

        D(t) = centre + radius · (c(φ) − c(phase)) + pitch · span · τ · axis + drift · τ,
        c(φ) = cos φ · e1 + sin φ · e2,
        r(t) = r_mid + r_rate · τ  (paper's Euler angles, R = Rz · Ry · Rx).

    So D(½) = centre and r(½) = r_mid; `pitch` is the advance along the axis per radian.
    Units mm and rad. This is the ground truth that the high-fidelity renderer samples; the
    per-moment poses are its values at t_i = (i − ½)/N (`moments`).
    """

    centre_mm: Float[Array, "3"]
    axis: Float[Array, "3"]
    e1: Float[Array, "3"]
    e2: Float[Array, "3"]
    radius_mm: Float[Array, ""]
    phase_rad: Float[Array, ""]
    span_rad: Float[Array, ""]
    pitch_mm: Float[Array, ""]
    drift_mm: Float[Array, "3"]
    r_mid_rad: Float[Array, "3"]
    r_rate_rad: Float[Array, "3"]

    def __init__(
        self,
        centre_mm,
        axis=(0.0, 0.0, 1.0),
        e1=(1.0, 0.0, 0.0),
        radius_mm=0.0,
        phase_rad=0.0,
        span_rad=0.0,
        pitch_mm=0.0,
        drift_mm=(0.0, 0.0, 0.0),
        r_mid_rad=(0.0, 0.0, 0.0),
        r_rate_rad=(0.0, 0.0, 0.0),
    ):
        f = jnp.result_type(float)
        a = np.asarray(axis, dtype=float)
        b = np.asarray(e1, dtype=float)
        if not (a.shape == (3,) and b.shape == (3,) and np.linalg.norm(a) > 0):
            raise ValueError("`HelicalPath(axis=..., e1=...)` must be non-zero 3-vectors")
        a = a / np.linalg.norm(a)
        b = b - (b @ a) * a  # e1 ⊥ axis, whatever was passed
        if not np.linalg.norm(b) > 1e-12:
            raise ValueError("`HelicalPath(e1=...)` must not be parallel to `axis`")
        b = b / np.linalg.norm(b)
        self.centre_mm = jnp.asarray(centre_mm, f)
        self.axis = jnp.asarray(a, f)
        self.e1 = jnp.asarray(b, f)
        self.e2 = jnp.asarray(np.cross(a, b), f)
        self.radius_mm = jnp.asarray(radius_mm, f)
        self.phase_rad = jnp.asarray(phase_rad, f)
        self.span_rad = jnp.asarray(span_rad, f)
        self.pitch_mm = jnp.asarray(pitch_mm, f)
        self.drift_mm = jnp.asarray(drift_mm, f)
        self.r_mid_rad = jnp.asarray(r_mid_rad, f)
        self.r_rate_rad = jnp.asarray(r_rate_rad, f)

    @classmethod
    def static(cls, D_mm: Float[ArrayLike, "3"], r_rad: Float[ArrayLike, "3"] = (0.0, 0.0, 0.0)):
        """A dot that does not move: pose (r, D) for the whole exposure."""
        return cls(D_mm, r_mid_rad=r_rad)

    def pose(
        self, t: Float[ArrayLike, "*batch"]
    ) -> tuple[Float[Array, "*batch 3"], Float[Array, "*batch 3"]]:
        """(r, D) at times t ∈ [0, 1] (any shape)."""
        return _pose(self, jnp.asarray(t, self.centre_mm.dtype))

    def moments(self, n: int) -> tuple[np.ndarray, Float[Array, "N 3"], Float[Array, "N 3"]]:
        """(t_i, r_i, D_i) at the N moments t_i = (i − ½)/N."""
        t = moment_times(n)
        r, D = self.pose(t)
        return t, r, D

    def scaled(self, s: float) -> HelicalPath:
        """The same shape with every displacement (radius, pitch, drift) multiplied by s."""
        return eqx.tree_at(
            lambda p: (p.radius_mm, p.pitch_mm, p.drift_mm),
            self,
            (self.radius_mm * s, self.pitch_mm * s, self.drift_mm * s),
        )

    def to_dict(self) -> dict:
        """The parameters as plain lists/floats (for truth.json); `from_dict` inverts it."""
        return {k: np.asarray(getattr(self, k)).tolist() for k in _PATH_FIELDS}

    @classmethod
    def from_dict(cls, d: dict) -> HelicalPath:
        """The path of `to_dict`'s output (e2 is recomputed as axis × e1)."""
        return cls(**{k: d[k] for k in _PATH_FIELDS if k != "e2"})


@jax.jit
def _pose(path: HelicalPath, t):
    # Jitted: evaluated op by op, these few lines cost more than a second of dispatch.
    tau = (t - 0.5)[..., None]
    phi = path.phase_rad + path.span_rad * tau
    circ = (jnp.cos(phi) - jnp.cos(path.phase_rad)) * path.e1 + (
        jnp.sin(phi) - jnp.sin(path.phase_rad)
    ) * path.e2
    D = (
        path.centre_mm
        + path.radius_mm * circ
        + (path.pitch_mm * path.span_rad * tau) * path.axis
        + path.drift_mm * tau
    )
    return path.r_mid_rad + path.r_rate_rad * tau, D


_PATH_FIELDS = (
    "centre_mm",
    "axis",
    "e1",
    "e2",
    "radius_mm",
    "phase_rad",
    "span_rad",
    "pitch_mm",
    "drift_mm",
    "r_mid_rad",
    "r_rate_rad",
)


class PathTruth(eqx.Module):
    """One target's truth: the continuous path and its N per-moment poses.

    blur_px is the achieved extent (largest distance between two positions) of the dot
    centre's image in the left camera over the whole exposure.
    """

    path: HelicalPath
    t: Float[Array, "N"]
    r: Float[Array, "N 3"]
    D: Float[Array, "N 3"]
    blur_px: float = eqx.field(static=True)

    @classmethod
    def of(cls, path: HelicalPath, moments: int, camera: Camera) -> PathTruth:
        t, r, D = path.moments(moments)
        return cls(path, jnp.asarray(t), r, D, image_extent(camera, path))


# Jitted once: placing a dot evaluates this dozens of times, and op-by-op dispatch of the
# projection (with its distortion) cost seconds per capture. One function for both uses
# (the centre's image for the blur, the rim's for the bounding box): one compilation.
_EXTENT_SAMPLES, _BBOX_TIMES, _RIM_SAMPLES = 257, 33, 32


@jax.jit
def _path_images(camera: Camera, path: HelicalPath, radius_mm):
    _, Dc = path.pose(jnp.linspace(0.0, 1.0, _EXTENT_SAMPLES))
    r, D = path.pose(jnp.linspace(0.0, 1.0, _BBOX_TIMES))
    a = jnp.linspace(0.0, 2.0 * jnp.pi, _RIM_SAMPLES, endpoint=False)
    rim = radius_mm * jnp.stack([jnp.cos(a), jnp.sin(a), jnp.zeros_like(a)], axis=-1)
    X = jnp.einsum("tij,kj->tki", euler_to_matrix(r), rim) + D[:, None, :]
    return camera.project(Dc), camera.project(X).reshape(-1, 2), camera.depth(X)


def image_extent(camera: Camera, path: HelicalPath) -> float:
    """Extent (px) of the dot centre's image over the exposure: the largest distance between
    two of its positions, sampled at 257 times in [0, 1]."""
    uv = np.asarray(_path_images(camera, path, 1.0)[0])
    d = uv[:, None, :] - uv[None, :, :]
    return float(np.sqrt(np.max(np.sum(d * d, axis=-1))))


def mid_exposure_px(camera: Camera, path: HelicalPath) -> list[float]:
    """[u, v] of the dot centre's image at mid-exposure, t = ½ (the capture's hint)."""
    uv = np.asarray(_path_images(camera, path, 1.0)[0])
    return uv[(_EXTENT_SAMPLES - 1) // 2].tolist()  # linspace(0, 1, 257)[128] = ½ exactly


def path_bbox(
    camera: Camera, path: HelicalPath, radius_mm: float = RADIUS_MM
) -> tuple[float, float, float, float]:
    """(u_min, v_min, u_max, v_max) of the image of the dot's rim over the exposure.

    Sampled (a 32-gon at 33 times): with the canonical sizes the dot moves ≤ 1 px between
    time samples and the 32-gon is within 0.1 px of the circle, so a few pixels of margin
    cover the true extent. An infinite box if any rim point is behind the camera.
    """
    _, uv, depth = _path_images(camera, path, float(radius_mm))
    uv = np.asarray(uv)
    if np.any(np.asarray(depth) <= 0) or not np.all(np.isfinite(uv)):
        return (-np.inf, -np.inf, np.inf, np.inf)
    return (
        float(uv[:, 0].min()),
        float(uv[:, 1].min()),
        float(uv[:, 0].max()),
        float(uv[:, 1].max()),
    )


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


# ------------------------------------------------------------------------------------ render
def _largest_divisor(n: int, at_most: int) -> int:
    return max(d for d in range(1, min(n, at_most) + 1) if n % d == 0)


@functools.partial(jax.jit, static_argnames=("width", "height", "supersample", "time_samples"))
def _hifi_coverage(camera, radius_mm, path, *, width, height, supersample, time_samples):
    # The crop is taken at (0, 0) of a camera whose principal point is shifted by the crop's
    # offset, so that the offset is traced data and one compilation serves every position.
    grid = make_ray_grid(camera, 0, 0, width, height, supersample=supersample)
    d = grid.dirs.reshape(-1, 3)
    ok = grid.ok.reshape(-1)
    t = (jnp.arange(time_samples, dtype=d.dtype) + 0.5) / time_samples  # midpoint rule
    r, D = path.pose(t)
    Rm = euler_to_matrix(r)  # (T, 3, 3)
    o = jnp.einsum("tji,tj->ti", Rm, grid.origin - D)  # camera centre in each target frame
    R2 = radius_mm * radius_mm
    chunk = _largest_divisor(time_samples, 16)

    def body(acc, x):
        Rc, oc = x  # (chunk, 3, 3), (chunk, 3)

        # The hard-edge test of render.sharp_coverage(edge="hard"), written elementwise:
        # the generic code rotates the rays with a batched matmul (dirs @ R) that XLA's
        # CPU backend does not fuse, materialising (chunk, H, W, S, 3) arrays (measured
        # 15× slower on a 64×64 crop). Ray p = o + s d meets the plane Z = 0 at
        # s = −o_z / d_z; the point is inside the dot iff s > 0 and
        # |o_xy d_z − o_z d_xy|² < R² d_z² (multiplied through by d_z², no division).
        def comp(k):
            return (
                d[None, :, 0] * Rc[:, 0, k, None]
                + d[None, :, 1] * Rc[:, 1, k, None]
                + d[None, :, 2] * Rc[:, 2, k, None]
            )

        dx, dy, dz = comp(0), comp(1), comp(2)
        qx = oc[:, 0, None] * dz - oc[:, 2, None] * dx
        qy = oc[:, 1, None] * dz - oc[:, 2, None] * dy
        inside = (qx * qx + qy * qy < R2 * dz * dz) & (-oc[:, 2, None] * dz > 0) & ok[None]
        return acc + jnp.sum(inside, axis=0, dtype=jnp.int32), None

    acc, _ = jax.lax.scan(
        body,
        jnp.zeros(d.shape[0], jnp.int32),
        (Rm.reshape(-1, chunk, 3, 3), o.reshape(-1, chunk, 3)),
    )
    n = supersample * supersample
    return jnp.sum(acc.reshape(height, width, n), axis=-1) / (time_samples * n)


def _shift_camera(camera: Camera, u0: int, v0: int) -> Camera:
    """The camera whose pixel (u − u0, v − v0) is `camera`'s pixel (u, v)."""
    return eqx.tree_at(lambda c: (c.cx, c.cy), camera, (camera.cx - u0, camera.cy - v0))


def render_path_crop(
    camera: Camera,
    path: HelicalPath,
    u0: int,
    v0: int,
    width: int,
    height: int,
    *,
    radius_mm: float = RADIUS_MM,
    time_samples: int = 256,
    supersample: int = 8,
) -> Float[Array, "height width"]:
    """High-fidelity mean coverage of the pixels u0 ≤ u < u0 + width, v0 ≤ v < v0 + height.

    The dot's hard-edged disc (render's edge="hard") is point-sampled at supersample²
    sub-pixel points (with the camera's full distortion, through `render.make_ray_grid`) and
    at `time_samples` times spread evenly over the exposure on the continuous path, and
    the inside fractions are averaged. Memory stays bounded: time is scanned in chunks.
    """
    if time_samples < 1 or supersample < 1:
        raise ValueError(
            f"`render_path_crop` needs time_samples ≥ 1 and supersample ≥ 1, got "
            f"{time_samples}, {supersample}"
        )
    return _hifi_coverage(
        _shift_camera(camera, int(u0), int(v0)),
        jnp.asarray(radius_mm, camera.fx.dtype),
        path,
        width=int(width),
        height=int(height),
        supersample=int(supersample),
        time_samples=int(time_samples),
    )


def crop_box(bbox, size, shape=None, margin: int = 4, multiple: int = 16):
    """Integer crop (u0, v0, w, h) around a bbox: a margin, sizes rounded up to `multiple`
    (few distinct shapes, so few compilations), kept inside the image."""
    u0 = math.floor(bbox[0]) - margin
    v0 = math.floor(bbox[1]) - margin
    w = math.ceil(bbox[2]) + margin + 1 - u0
    h = math.ceil(bbox[3]) + margin + 1 - v0
    if shape is None:
        shape = (-(-w // multiple) * multiple, -(-h // multiple) * multiple)
    W, H = shape
    u0 -= (W - w) // 2
    v0 -= (H - h) // 2
    u0 = min(max(u0, 0), size[0] - W)
    v0 = min(max(v0, 0), size[1] - H)
    return u0, v0, W, H


def _levels(bits: int, polarity: str, background: float, contrast: float):
    """(background, contrast, scale) in the file's gray levels.

    Levels are given in 8-bit units, as the canonical scenario states them (background 20, dot 200);
    a 16-bit capture is the same scene on the finer scale (× 257 = 65535 / 255). "dark"
    swaps the two levels (background 200, dot 20).
    """
    if bits not in (8, 16):
        raise ValueError(f"`bits={bits}` must be 8 or 16")
    if polarity not in ("bright", "dark"):
        raise ValueError(f"`polarity={polarity!r}` must be 'bright' or 'dark'")
    scale = 1.0 if bits == 8 else 257.0
    if polarity == "dark":
        background, contrast = background + contrast, -contrast
    return background * scale, contrast * scale, scale


def _as_path(p) -> HelicalPath:
    return p.path if isinstance(p, PathTruth) else p


def render_clean(
    rig: StereoRig,
    paths: Sequence[HelicalPath | PathTruth],
    *,
    radius_mm: float = RADIUS_MM,
    bits: int = 8,
    polarity: str = "bright",
    background: float = 20.0,
    contrast: float = 180.0,
    time_samples: int = 256,
    supersample: int = 8,
    psf_sigma_px: float = 0.0,
) -> tuple[Float[np.ndarray, "H W"], Float[np.ndarray, "H W"]]:
    """Noise-free (left, right) float images, in the file's gray levels (see `render_capture`).

    Background everywhere, plus contrast × coverage in a crop around each dot's path
    (bounding box of its image + 4 px, rendered by `render_path_crop`). Dots add up, so
    crops may overlap as long as the dots do not. `psf_sigma_px` > 0 blurs the dots'
    light with a Gaussian of that σ (pixels) before it is added: the optics' blur, which
    the fit estimates as each camera's PSF (`fit.FitConfig.psf`; the whole image is
    filtered, so no crop clips it).
    """
    if not psf_sigma_px >= 0:
        raise ValueError(f"`psf_sigma_px={psf_sigma_px}` must be ≥ 0")
    bg, con, _ = _levels(bits, polarity, background, contrast)
    size = rig.image_size or IMAGE_SIZE
    paths = [_as_path(p) for p in paths]
    images = []
    for cam in rig.cameras:
        boxes = [crop_box(path_bbox(cam, p, radius_mm), size) for p in paths]
        images.append((cam, boxes))
    # One crop shape for all dots and both cameras: one compilation per capture.
    shape = (
        max([b[2] for _, bs in images for b in bs], default=16),
        max([b[3] for _, bs in images for b in bs], default=16),
    )
    out = []
    for cam, _ in images:
        img = np.zeros((size[1], size[0]), dtype=np.float64)
        for p in paths:
            u0, v0, w, h = crop_box(path_bbox(cam, p, radius_mm), size, shape)
            cov = render_path_crop(
                cam,
                p,
                u0,
                v0,
                w,
                h,
                radius_mm=radius_mm,
                time_samples=time_samples,
                supersample=supersample,
            )
            img[v0 : v0 + h, u0 : u0 + w] += con * np.asarray(cov)
        if psf_sigma_px > 0:
            k = 2 * math.ceil(4.0 * psf_sigma_px) + 1
            img = cv2.GaussianBlur(img, (k, k), psf_sigma_px, borderType=cv2.BORDER_REFLECT)
        out.append(bg + img)
    return out[0], out[1]


def add_noise(
    clean: Float[np.ndarray, "H W"],
    rng: np.random.Generator,
    *,
    bits: int = 8,
    noise_sigma: float = 2.0,
    shot_noise: bool = False,
    gain: float = 0.02,
) -> UInt[np.ndarray, "H W"]:
    """Read noise, optional shot noise, then rounding and clipping to `bits` (uint8/uint16).

    `clean` is in the file's gray levels; `noise_sigma` and `gain` are in 8-bit units (× 257
    for 16 bits). Read noise is Gaussian with σ = noise_sigma; shot noise is the Gaussian
    approximation of Poisson noise, variance gain × signal (gain: gray levels per electron;
    0.02 gives σ ≈ 2 at level 200).
    """
    if bits not in (8, 16):
        raise ValueError(f"`bits={bits}` must be 8 or 16")
    if not noise_sigma >= 0 or not gain >= 0:
        raise ValueError(f"`noise_sigma={noise_sigma}` and `gain={gain}` must be ≥ 0")
    scale = 1.0 if bits == 8 else 257.0
    var = np.full(clean.shape, (noise_sigma * scale) ** 2)
    if shot_noise:
        var = var + gain * scale * np.maximum(clean, 0.0)
    noisy = clean + np.sqrt(var) * rng.standard_normal(clean.shape)
    top = 2**bits - 1
    return np.clip(np.rint(noisy), 0, top).astype(np.uint8 if bits == 8 else np.uint16)


def render_capture(
    rig: StereoRig,
    paths: Sequence[HelicalPath | PathTruth],
    *,
    seed: int,
    radius_mm: float = RADIUS_MM,
    bits: int = 8,
    polarity: str = "bright",
    background: float = 20.0,
    contrast: float = 180.0,
    noise_sigma: float = 2.0,
    shot_noise: bool = False,
    gain: float = 0.02,
    time_samples: int = 256,
    supersample: int = 8,
    psf_sigma_px: float = 0.0,
) -> tuple[UInt[np.ndarray, "H W"], UInt[np.ndarray, "H W"]]:
    """The (left, right) images of the dots on `paths`, quantised: uint8 or uint16 (H, W).

    Gray levels are in 8-bit units: bright dots are background + contrast (20 and 200
    by default) on `background`; polarity "dark" swaps the levels (dots of 20 on 200). For
    bits=16 every level and the noise are scaled by 257. The images are rendered at high
    fidelity (`render_path_crop`: hard edge, supersample² samples per pixel, `time_samples`
    times on the continuous path), optionally blurred by the optics (`psf_sigma_px`, see
    `render_clean`), then `add_noise` with a generator seeded by `seed` (independent
    noise in the two images).
    """
    left, right = render_clean(
        rig,
        paths,
        radius_mm=radius_mm,
        bits=bits,
        polarity=polarity,
        background=background,
        contrast=contrast,
        time_samples=time_samples,
        supersample=supersample,
        psf_sigma_px=psf_sigma_px,
    )
    rng = np.random.default_rng([_NOISE_STREAM, int(seed)])
    kw = dict(bits=bits, noise_sigma=noise_sigma, shot_noise=shot_noise, gain=gain)
    return add_noise(left, rng, **kw), add_noise(right, rng, **kw)


# ------------------------------------------------------------------------------------ folders
def _check_destination(out: Path) -> None:
    """Refuse, before any work, a destination that is not a folder or not ours to replace."""
    if not out.exists():
        return
    if not out.is_dir():
        raise ValueError(f"{out}: exists and is not a folder")
    extra = sorted(p.name for p in out.iterdir() if p.name not in CAPTURE_FILES)
    if extra:
        raise ValueError(
            f"{out}: exists and holds files a synthetic capture does not write "
            f"({', '.join(extra[:3])}{', …' if len(extra) > 3 else ''}); choose another folder"
        )


def _place(tmp: Path, out: Path) -> None:
    """Move a finished capture folder `tmp` to `out`.

    A new `out` appears at once (one rename). An existing one is replaced file by file,
    each atomically, truth.json removed first and written last: a truth.json present always
    belongs to the images beside it. A folder with other files is refused, never emptied.
    """
    if not out.exists():
        os.rename(tmp, out)
        return
    _check_destination(out)  # again: it may have changed while we rendered
    (out / "truth.json").unlink(missing_ok=True)
    for name in CAPTURE_FILES:
        os.replace(tmp / name, out / name)
    tmp.rmdir()


def synthesize(
    out_folder: str | os.PathLike,
    *,
    seed: int,
    blur_px: float | Sequence[float],
    moments: int = 16,
    n_targets: int = 1,
    bits: int = 8,
    polarity: str = "bright",
    noise_sigma: float = 2.0,
    shot_noise: bool = False,
    gain: float = 0.02,
    hints: bool = False,
    radius_mm: float = RADIUS_MM,
    background: float = 20.0,
    contrast: float = 180.0,
    rig: StereoRig | None = None,
    time_samples: int = 256,
    supersample: int = 8,
    psf_sigma_px: float = 0.0,
    draw_shape: Callable[[np.random.Generator], HelicalPath] | None = None,
) -> dict:
    """Write a canonical synthetic capture folder with its truth; return the truth dict.

    The folder holds calibration.yaml, left.png, right.png and capture.json (the input
    contract of docs/formats.md, written by `io.write_capture`), with per-target hints
    {"left_px", "right_px"} (the dot centre's image at mid-exposure) only if `hints`, and
    truth.json::

        {"moments": N, "seed": S, "noise_sigma": σ (file gray levels), "bits": 8, ...,
         "targets": [{"id": k, "blur_px": b, "left_px": [u, v], "right_px": [u, v],
                      "moments": [{"t": t_i, "D_mm": [x, y, z], "r_rad": [rx, ry, rz]}, ...],
                      "path": {helix parameters of `HelicalPath`}}, ...]}

    The rig is `canonical_rig(seed)` (intrinsics jittered by ±1 %) unless given;
    `psf_sigma_px` blurs the dots by the optics (`render_clean`) and `draw_shape` replaces
    the canonical helical arcs (`random_path`), both to test the fit off the canonical
    scenario. The folder
    is built in a temporary sibling and moved into place (see `_place`), so no reader ever
    sees a half-written capture or a truth.json that belongs to other images.
    """
    from . import __version__

    if moments < 1 or n_targets < 1:
        raise ValueError(f"`moments={moments}` and `n_targets={n_targets}` must be ≥ 1")
    out = Path(out_folder)
    _check_destination(out)
    rig = canonical_rig(seed) if rig is None else rig
    if rig.image_size is None:
        rig = StereoRig(rig.left, rig.right, IMAGE_SIZE)
    rng = np.random.default_rng([_SCENE_STREAM, int(seed)])
    truths = random_paths(
        rng, moments, blur_px, rig, n_targets=n_targets, radius_mm=radius_mm, draw_shape=draw_shape
    )
    left, right = render_capture(
        rig,
        truths,
        seed=seed,
        radius_mm=radius_mm,
        bits=bits,
        polarity=polarity,
        background=background,
        contrast=contrast,
        noise_sigma=noise_sigma,
        shot_noise=shot_noise,
        gain=gain,
        time_samples=time_samples,
        supersample=supersample,
        psf_sigma_px=psf_sigma_px,
    )
    bg, con, scale = _levels(bits, polarity, background, contrast)

    targets = []
    for k, tr in enumerate(truths):
        t_i, r_i, D_i = np.asarray(tr.t), np.asarray(tr.r), np.asarray(tr.D)
        targets.append(
            {
                "id": k,
                "blur_px": tr.blur_px,
                "left_px": mid_exposure_px(rig.left, tr.path),
                "right_px": mid_exposure_px(rig.right, tr.path),
                "moments": [
                    {"t": float(t), "D_mm": D.tolist(), "r_rad": r.tolist()}
                    for t, r, D in zip(t_i, r_i, D_i, strict=True)
                ],
                "path": tr.path.to_dict(),
            }
        )
    capture = {
        "target": {"kind": "dot", "radius_mm": float(radius_mm), "polarity": polarity},
        "moments": int(moments),
    }
    if hints:
        capture["targets"] = [
            {
                "left_px": [round(x, 3) for x in t["left_px"]],
                "right_px": [round(x, 3) for x in t["right_px"]],
            }
            for t in targets
        ]
    truth = {
        "jaxblur_version": __version__,
        "seed": int(seed),
        "moments": int(moments),
        "noise_sigma": float(noise_sigma * scale),
        "shot_noise": bool(shot_noise),
        "gain": float(gain * scale) if shot_noise else None,
        "bits": int(bits),
        "polarity": polarity,
        "radius_mm": float(radius_mm),
        "background": float(bg),
        "dot": float(bg + con),
        "time_samples": int(time_samples),
        "supersample": int(supersample),
        "psf_sigma_px": float(psf_sigma_px),
        "targets": targets,
    }

    out.parent.mkdir(parents=True, exist_ok=True)
    # A sibling (same filesystem, so the final rename is atomic); os.mkdir, not mkdtemp,
    # so that the folder gets the user's usual permissions rather than 0700.
    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    os.mkdir(tmp)
    try:
        write_capture(tmp, rig, left, right, capture)
        write_result(tmp / "truth.json", truth)
        _place(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return truth
