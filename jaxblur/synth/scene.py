"""The canonical scene: the stereo rig, the helical paths and their images.

The canonical scenario is stated in docs/results.md. Everything here is geometry: where a
dot is during the exposure and where its image lies, with no rendering.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ..camera import Camera, StereoRig
from ..render import moment_times
from ..rotation import euler_to_matrix

__all__ = [
    "HelicalPath",
    "PathTruth",
    "canonical_rig",
    "wide_rig",
    "WIDE_FOCAL_PX",
    "WIDE_DIST",
    "draw_helical",
    "path_bbox",
    "image_extent",
    "mid_exposure_px",
]

# The canonical scenario (docs/results.md).
IMAGE_SIZE = (1920, 1080)  # (width, height)
BASELINE_MM = 300.0
VERGENCE_RAD = math.radians(12.0)
DEPTH_MM = 1000.0
RADIUS_MM = 5.0

# Independent random streams of one seed: changing how many numbers one part draws (say,
# the number of targets) must not change the others (the rig, the noise). The rig's jitter
# draws from RIG_STREAM, the paths from SCENE_STREAM, the noise from NOISE_STREAM.
RIG_STREAM, SCENE_STREAM, NOISE_STREAM = 1, 2, 3


# ------------------------------------------------------------------------------------ rig
def canonical_rig(
    seed: int | None = None,
    *,
    focal_px: float = 2500.0,
    dist: Sequence[float] = (-0.12, 0.05, 1e-4, 1e-4),
) -> StereoRig:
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

    `focal_px` (fx = fy) and `dist` (k1, k2, p1, p2 in OpenCV's order; k3 = 0) replace the
    canonical lens in both cameras, the rest of the rig unchanged (see `wide_rig`).
    """
    dist = tuple(float(d) for d in dist)
    if len(dist) != 4:
        raise ValueError(f"`canonical_rig(dist={dist})` must be (k1, k2, p1, p2)")
    if not focal_px > 0:
        raise ValueError(f"`canonical_rig(focal_px={focal_px})` must be > 0")
    f = float(focal_px)
    w, h = IMAGE_SIZE
    nominal = (
        # fx, fy, cx, cy, k1, k2, p1, p2
        np.array([f, f, 0.5 * (w - 1) + 3.2, 0.5 * (h - 1) - 2.1, *dist]),
        np.array([f, f, 0.5 * (w - 1) - 2.7, 0.5 * (h - 1) + 1.8, *dist]),
    )
    if seed is not None:
        rng = np.random.default_rng([RIG_STREAM, int(seed)])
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


# A wide, strongly distorting lens on the canonical rig (docs/results.md, robustness).
WIDE_FOCAL_PX = 1400.0
WIDE_DIST = (-0.3, 0.1, 1e-4, 1e-4)


def wide_rig(seed: int | None = None) -> StereoRig:
    """The canonical rig with a wide lens in both cameras: f = 1400 px, (k1, k2, p1, p2) =
    (−0.3, 0.1, 1e−4, 1e−4), 1920×1080 (jittered by ±1 % with a `seed`, as
    `canonical_rig`).

    At the image corners (radius ≈ 0.79 in normalised coordinates) the radial factor
    1 + k1 r² + k2 r⁴ is ≈ 0.85: ≈ 100 px of distortion, against ≈ 40 px for the canonical
    lens. A 5 mm dot at 1 m is ≈ 7 px in radius. Place dots off the image centre
    (`placement.place_off_centre`) for the distortion to matter.
    """
    return canonical_rig(seed, focal_px=WIDE_FOCAL_PX, dist=WIDE_DIST)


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


def draw_helical(rng: np.random.Generator) -> HelicalPath:
    """The canonical family: a helical arc of unit radius about a random axis, centred at 0
    (`placement.random_path` places it and scales it to a blur).

    Axis and e1 random, phase uniform, span 90–270°, pitch ±0.3, a drift in depth ±1 (all
    against the unit radius); the normal tilted by ±0.25 rad in rx and ry, turning by
    ±0.05 rad in each over the exposure.
    """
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


class PathTruth(eqx.Module):
    """One target's truth: the continuous path and its N per-moment poses.

    blur_px is the achieved extent (largest distance between two positions) of the dot
    centre's image in the left camera over the whole exposure.
    """

    path: eqx.Module  # a HelicalPath, or another shape (`placement.random_path`'s draw_shape)
    t: Float[Array, "N"]
    r: Float[Array, "N 3"]
    D: Float[Array, "N 3"]
    blur_px: float = eqx.field(static=True)

    @classmethod
    def of(cls, path: eqx.Module, moments: int, camera: Camera) -> PathTruth:
        """The truth of `path` (anything with `pose(t) -> (r, D)`) at N = `moments`."""
        t = moment_times(moments)
        r, D = path.pose(t)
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
