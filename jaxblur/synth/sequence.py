"""Synthetic sequences: several markers on one moving part, over many frames of a stereo video.

A motion is the continuous pose of K markers as a function of time in seconds: each
marker's centre D(time) (mm, world frame), its attitude r(time) (the paper's Euler angles,
R = Rz · Ry · Rx, with rz = 0: the spin of a circle about its normal is invisible, so only
the normal is given, `rotation.normal_to_euler`) and the analytic velocity dD/dtime (mm/s).
The markers are printed on the part, so their normals follow it.

| motion | markers | normal |
| --- | --- | --- |
| `RotatingDisc` | at several radii on a disc spinning at a constant rate | the disc's, tilted |
| `VibratingBeam` | along a cantilever vibrating in its first bending mode | twisting |

Frame k of a sequence is exposed from time (k − first) / frame_rate to that + exposure;
`ExposurePath` is one marker's motion over one exposure as a path of the exposure fraction
t ∈ [0, 1] (`pose(t) -> (r, D)`), what the high-fidelity renderer (`render_path_crop`) and
the image geometry (`path_bbox`, `image_extent`) take. `sequence_motion` draws a motion,
scales it to a blur and checks it in every frame; `synthesize_sequence` writes it as a
capture folder with its truth.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import uuid
from collections.abc import Sequence
from pathlib import Path

import cv2
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from ..camera import StereoRig
from ..formats import TRUTH_TRAJECTORY_COLUMNS
from ..io import save_calibration, write_csv, write_result
from ..render import moment_times
from ..rotation import normal_to_euler
from .hifi import add_noise, crop_box, gray_levels, render_path_crop
from .placement import bbox_inside, streak_gap_px
from .scene import (
    DEPTH_MM,
    IMAGE_SIZE,
    NOISE_STREAM,
    RADIUS_MM,
    SCENE_STREAM,
    canonical_rig,
    image_extent,
    path_bbox,
)

__all__ = [
    "RotatingDisc",
    "VibratingBeam",
    "ExposurePath",
    "MOTIONS",
    "SEQUENCE_FILES",
    "TRUTH_TRAJECTORY_COLUMNS",
    "draw_disc",
    "draw_beam",
    "exposure_paths",
    "mode_shape",
    "motion_from_truth",
    "sequence_motion",
    "synthesize_sequence",
]

MOTIONS = ("disc", "beam")
# What `synthesize_sequence` writes beside the image folders cam0/ and cam1/.
SEQUENCE_FILES = ("calibration.yaml", "capture.json", "truth.json", "truth_trajectories.csv")
LEFT_PATTERN, RIGHT_PATTERN = "cam0/frame_%06d.png", "cam1/frame_%06d.png"

# Where the canonical cameras' views overlap best at the canonical depth: the right camera
# (300 mm to the right, verged 12°) looks at x ≈ 300 − 1000 tan 12° ≈ 87 mm there.
_VIEW_CENTRE_MM = (45.0, 0.0, DEPTH_MM)


def _f(x) -> Array:
    return jnp.asarray(x, jnp.result_type(float))


def _unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, float)
    n = np.linalg.norm(v)
    if not (v.shape == (3,) and n > 0):
        raise ValueError(f"{v} must be a non-zero 3-vector")
    return v / n


def _facing(n: np.ndarray) -> np.ndarray:
    # A circle looks the same with its normal flipped: the sign with n_z > 0 gives r ≈ 0
    # for a marker facing the cameras (`normal_to_euler`).
    return n if n[2] >= 0 else -n


# ------------------------------------------------------------------------------- the disc
class RotatingDisc(eqx.Module):
    """Markers on a disc spinning at a constant rate about its own normal.

    With e1, e2 the disc's in-plane axes (e1 × e2 = normal) and ω = `rate_rad_s`, marker m is

        D_m(time) = centre + ρ_m (cos φ_m(time) e1 + sin φ_m(time) e2),  φ_m = phase_m + ω time,
        dD_m/dtime = ρ_m ω (−sin φ_m e1 + cos φ_m e2),
        r_m = normal_to_euler(normal)  (constant: the spin about the normal is invisible).

    ρ_m = `orbit_mm` (mm from the disc's centre), phase_m = `phase_rad`; time in seconds.
    """

    centre_mm: Float[Array, "3"]
    e1: Float[Array, "3"]
    e2: Float[Array, "3"]
    normal: Float[Array, "3"]
    orbit_mm: Float[Array, "K"]
    phase_rad: Float[Array, "K"]
    rate_rad_s: Float[Array, ""]

    def __init__(self, centre_mm, normal, orbit_mm, phase_rad, rate_rad_s, e1=(1.0, 0.0, 0.0)):
        n = _facing(_unit(normal))
        b = np.asarray(e1, float) - (np.asarray(e1, float) @ n) * n  # e1 ⊥ normal
        if not np.linalg.norm(b) > 1e-9:
            raise ValueError("`RotatingDisc(e1=...)` must not be along the normal")
        b = b / np.linalg.norm(b)
        orbit, phase = np.atleast_1d(orbit_mm), np.atleast_1d(phase_rad)
        if orbit.shape != phase.shape or orbit.ndim != 1:
            raise ValueError("`RotatingDisc` needs one orbit_mm and one phase_rad per marker")
        self.centre_mm = _f(centre_mm)
        self.e1, self.e2, self.normal = _f(b), _f(np.cross(n, b)), _f(n)
        self.orbit_mm, self.phase_rad = _f(orbit), _f(phase)
        self.rate_rad_s = _f(rate_rad_s)

    @property
    def n_markers(self) -> int:
        return int(self.orbit_mm.shape[0])

    def pose(
        self, time_s: Float[ArrayLike, "*batch"]
    ) -> tuple[Float[Array, "*batch K 3"], Float[Array, "*batch K 3"]]:
        """(r, D) of every marker at times `time_s` (seconds, any shape)."""
        return _disc_pose(self, _f(time_s))

    def velocity(self, time_s: Float[ArrayLike, "*batch"]) -> Float[Array, "*batch K 3"]:
        """dD/dtime (mm/s) of every marker at times `time_s`."""
        return _disc_velocity(self, _f(time_s))

    def scaled(self, s: float) -> RotatingDisc:
        """The same disc spinning s times as fast (every marker's speed × s)."""
        return eqx.tree_at(lambda d: d.rate_rad_s, self, self.rate_rad_s * s)

    def markers(self) -> list[dict]:
        """Each marker's parameters (for truth.json), with the disc's: `motion_from_truth`
        rebuilds the motion from them."""
        part = {
            "centre_mm": self.centre_mm,
            "e1": self.e1,
            "e2": self.e2,
            "normal": self.normal,
            "rate_rad_s": self.rate_rad_s,
        }
        part = {k: np.asarray(v).tolist() for k, v in part.items()}
        return [
            {"id": m, "orbit_mm": float(self.orbit_mm[m]), "phase_rad": float(self.phase_rad[m])}
            | part
            for m in range(self.n_markers)
        ]

    @classmethod
    def from_markers(cls, markers: Sequence[dict]) -> RotatingDisc:
        """The disc of `markers()`'s output."""
        p = markers[0]
        return cls(
            p["centre_mm"],
            p["normal"],
            [m["orbit_mm"] for m in markers],
            [m["phase_rad"] for m in markers],
            p["rate_rad_s"],
            e1=p["e1"],
        )


def _disc_angle(disc, time_s):
    return disc.phase_rad + disc.rate_rad_s * time_s[..., None]  # (*batch, K)


@jax.jit
def _disc_pose(disc: RotatingDisc, time_s):
    # Jitted, as the other paths' poses: op by op, the dispatch costs more than the maths.
    phi = _disc_angle(disc, time_s)[..., None]
    rho = disc.orbit_mm[:, None]
    D = disc.centre_mm + rho * (jnp.cos(phi) * disc.e1 + jnp.sin(phi) * disc.e2)
    r = jnp.broadcast_to(normal_to_euler(disc.normal), D.shape)
    return r, D


@jax.jit
def _disc_velocity(disc: RotatingDisc, time_s):
    phi = _disc_angle(disc, time_s)[..., None]
    rho = disc.orbit_mm[:, None]
    return rho * disc.rate_rad_s * (-jnp.sin(phi) * disc.e1 + jnp.cos(phi) * disc.e2)


def draw_disc(
    rng: np.random.Generator, n_markers: int, *, radius_mm: float = RADIUS_MM
) -> RotatingDisc:
    """A disc of 110 mm (its outermost marker) centred near the canonical view's centre
    (≈ 1000 mm deep, where both cameras see it), tilted 10–30° from the left camera's axis
    about a random in-plane direction, so that the markers' depths differ by up to ≈ 110
    mm; spinning at 1 rad/s either way (`sequence_motion` scales the rate to a blur).

    The markers' orbits are spread over 55–100 % of the radius and their phases evenly
    around, jittered; they are ≥ 4 dot radii apart (redrawn until they are).
    """
    if n_markers < 1:
        raise ValueError(f"`n_markers={n_markers}` must be ≥ 1")
    outer = 110.0
    for _ in range(100):
        tilt = math.radians(rng.uniform(10.0, 30.0))
        a = rng.uniform(0.0, 2.0 * np.pi)
        normal = np.array(
            [math.sin(tilt) * math.cos(a), math.sin(tilt) * math.sin(a), math.cos(tilt)]
        )
        centre = np.asarray(_VIEW_CENTRE_MM) + rng.uniform(-20.0, 20.0, size=3)
        k = np.arange(n_markers)
        orbit = outer * (1.0 - 0.45 * k / max(n_markers - 1, 1))
        orbit[1:] *= rng.uniform(0.95, 1.0, size=n_markers - 1)
        step = 2.0 * np.pi / n_markers
        phase = rng.uniform(0.0, 2.0 * np.pi) + step * (k + rng.uniform(-0.2, 0.2, n_markers))
        xy = orbit[:, None] * np.stack([np.cos(phase), np.sin(phase)], axis=-1)
        if _min_spacing(xy) >= 4.0 * radius_mm:
            sign = rng.choice([-1.0, 1.0])
            return RotatingDisc(centre, normal, orbit, phase, sign * 1.0)
    raise ValueError(f"could not place {n_markers} markers ≥ 4 dot radii apart on the disc")


def _min_spacing(points: np.ndarray) -> float:
    if len(points) < 2:
        return math.inf
    d = np.linalg.norm(points[:, None, :] - points[None, :, :], axis=-1)
    return float(np.min(d[~np.eye(len(points), dtype=bool)]))


# ------------------------------------------------------------------------------- the beam
# The first bending mode of a clamped–free beam: β L and the constant of its shape.
_BETA_L = 1.8751040687119611
_SIGMA = (math.cosh(_BETA_L) + math.cos(_BETA_L)) / (math.sinh(_BETA_L) + math.sin(_BETA_L))


def mode_shape(xi: Float[ArrayLike, "*batch"]) -> Float[np.ndarray, "*batch"]:
    """The cantilever's first bending mode at ξ = distance from the clamp / length, scaled to
    1 at the free end (ξ = 1): 0 at the clamp, growing as ≈ ξ² · (3 − ξ) / 2."""
    x = _BETA_L * np.asarray(xi, float)
    phi = np.cosh(x) - np.cos(x) - _SIGMA * (np.sinh(x) - np.sin(x))
    return phi / 2.0  # the mode is 2 at the free end


class VibratingBeam(eqx.Module):
    """Markers along a cantilever vibrating in its first bending mode, with a twist.

    The beam leaves its clamp `base_mm` along `axis`; marker m is `along_mm` s_m from the
    clamp, where the mode's shape is φ_m = `mode_shape`(s_m / length) (1 at the free end).
    With θ(time) = 2π f time + phase, A = `amplitude_mm` (the free end's), f = `frequency_hz`:

        D_m(time) = base + s_m axis + A φ_m sin θ · deflection,
        dD_m/dtime = A φ_m 2π f cos θ · deflection,
        n_m(time) = cos α_m n0 + sin α_m (axis × n0),  α_m = twist · (s_m / length) · sin θ,
        r_m = normal_to_euler(n_m),

    the markers' normal at rest n0 (`normal_rest`, ⊥ axis and deflection, toward the
    cameras) twisting about the beam's axis in phase with the bending, by `twist_rad` at
    the free end. Near the turning points (cos θ = 0) the markers almost stop.
    """

    base_mm: Float[Array, "3"]
    axis: Float[Array, "3"]
    deflection: Float[Array, "3"]
    normal_rest: Float[Array, "3"]
    length_mm: Float[Array, ""]
    along_mm: Float[Array, "K"]
    shape: Float[Array, "K"]
    amplitude_mm: Float[Array, ""]
    frequency_hz: Float[Array, ""]
    phase_rad: Float[Array, ""]
    twist_rad: Float[Array, ""]

    def __init__(
        self,
        base_mm,
        axis,
        deflection,
        length_mm,
        along_mm,
        amplitude_mm,
        frequency_hz,
        phase_rad=0.0,
        twist_rad=0.0,
    ):
        a = _unit(axis)
        d = np.asarray(deflection, float) - (np.asarray(deflection, float) @ a) * a
        d = _unit(d)  # ⊥ axis, whatever was passed
        along = np.atleast_1d(np.asarray(along_mm, float))
        if along.ndim != 1 or not (np.all(along >= 0) and np.all(along <= length_mm)):
            raise ValueError("`VibratingBeam(along_mm=...)` must lie within [0, length_mm]")
        self.base_mm, self.axis, self.deflection = _f(base_mm), _f(a), _f(d)
        self.normal_rest = _f(_facing(np.cross(a, d)))
        self.length_mm, self.along_mm = _f(length_mm), _f(along)
        self.shape = _f(mode_shape(along / float(length_mm)))
        self.amplitude_mm, self.frequency_hz = _f(amplitude_mm), _f(frequency_hz)
        self.phase_rad, self.twist_rad = _f(phase_rad), _f(twist_rad)

    @property
    def n_markers(self) -> int:
        return int(self.along_mm.shape[0])

    def pose(
        self, time_s: Float[ArrayLike, "*batch"]
    ) -> tuple[Float[Array, "*batch K 3"], Float[Array, "*batch K 3"]]:
        """(r, D) of every marker at times `time_s` (seconds, any shape)."""
        return _beam_pose(self, _f(time_s))

    def velocity(self, time_s: Float[ArrayLike, "*batch"]) -> Float[Array, "*batch K 3"]:
        """dD/dtime (mm/s) of every marker at times `time_s`."""
        return _beam_velocity(self, _f(time_s))

    def scaled(self, s: float) -> VibratingBeam:
        """The same vibration with s times the amplitude (the twist kept)."""
        return eqx.tree_at(lambda b: b.amplitude_mm, self, self.amplitude_mm * s)

    def markers(self) -> list[dict]:
        """Each marker's parameters (for truth.json), with the beam's: `motion_from_truth`
        rebuilds the motion from them."""
        part = {
            "base_mm": self.base_mm,
            "axis": self.axis,
            "deflection": self.deflection,
            "normal_rest": self.normal_rest,
            "length_mm": self.length_mm,
            "amplitude_mm": self.amplitude_mm,
            "frequency_hz": self.frequency_hz,
            "phase_rad": self.phase_rad,
            "twist_rad": self.twist_rad,
        }
        part = {k: np.asarray(v).tolist() for k, v in part.items()}
        return [
            {"id": m, "along_mm": float(self.along_mm[m]), "mode_shape": float(self.shape[m])}
            | part
            for m in range(self.n_markers)
        ]

    @classmethod
    def from_markers(cls, markers: Sequence[dict]) -> VibratingBeam:
        """The beam of `markers()`'s output."""
        p = markers[0]
        return cls(
            p["base_mm"],
            p["axis"],
            p["deflection"],
            p["length_mm"],
            [m["along_mm"] for m in markers],
            p["amplitude_mm"],
            p["frequency_hz"],
            p["phase_rad"],
            p["twist_rad"],
        )


def _beam_angle(beam, time_s):
    return 2.0 * jnp.pi * beam.frequency_hz * time_s[..., None] + beam.phase_rad  # (*batch, 1)


@jax.jit
def _beam_pose(beam: VibratingBeam, time_s):
    theta = _beam_angle(beam, time_s)
    w = (beam.amplitude_mm * beam.shape * jnp.sin(theta))[..., None]  # (*batch, K, 1)
    D = beam.base_mm + beam.along_mm[:, None] * beam.axis + w * beam.deflection
    alpha = (beam.twist_rad * beam.along_mm / beam.length_mm * jnp.sin(theta))[..., None]
    side = jnp.cross(beam.axis, beam.normal_rest)
    n = jnp.cos(alpha) * beam.normal_rest + jnp.sin(alpha) * side
    return normal_to_euler(n), D


@jax.jit
def _beam_velocity(beam: VibratingBeam, time_s):
    theta = _beam_angle(beam, time_s)
    omega = 2.0 * jnp.pi * beam.frequency_hz
    return (beam.amplitude_mm * beam.shape * omega * jnp.cos(theta))[..., None] * beam.deflection


def draw_beam(
    rng: np.random.Generator,
    n_markers: int,
    *,
    duration_s: float,
    exposure_s: float,
    radius_mm: float = RADIUS_MM,
) -> VibratingBeam:
    """A 360 mm cantilever across the canonical view (≈ 1000 mm deep, turned 10–25° in
    depth so that its markers' depths differ by up to ≈ 150 mm), vibrating mostly up and
    down in the image (the deflection turned ±20° out of the image plane), with a free-end
    amplitude of 1 mm (`sequence_motion` scales it to a blur) and a twist of 0.03–0.08 rad.

    The frequency gives 1.5–2.5 cycles over `duration_s`, at most a quarter cycle per
    `exposure_s` (so one exposure never spans a whole turn back and forth). The markers
    are spread evenly over the outer half of the beam (where the mode moves them), ≥ 4 dot
    radii apart: at most 10 of the canonical dots.
    """
    if n_markers < 1:
        raise ValueError(f"`n_markers={n_markers}` must be ≥ 1")
    if not (duration_s > 0 and exposure_s > 0):
        raise ValueError(f"`duration_s={duration_s}` and `exposure_s={exposure_s}` must be > 0")
    length = 360.0
    along = length * (np.linspace(0.5, 1.0, n_markers) if n_markers > 1 else np.ones(1))
    if n_markers > 1 and along[1] - along[0] < 4.0 * radius_mm:
        raise ValueError(
            f"{n_markers} markers do not fit on the beam's outer half ≥ 4 dot radii "
            f"({4 * radius_mm:g} mm) apart"
        )
    turn = math.radians(rng.uniform(10.0, 25.0)) * rng.choice([-1.0, 1.0])
    lift = math.radians(rng.uniform(-5.0, 5.0))
    axis = np.array(
        [math.cos(turn) * math.cos(lift), math.sin(lift), math.sin(turn) * math.cos(lift)]
    )
    if rng.uniform() < 0.5:
        axis = -axis  # clamped on the right
    # Up and down in the image, turned about the beam's axis out of the image plane.
    up = np.array([0.0, 1.0, 0.0]) - axis[1] * axis
    up /= np.linalg.norm(up)
    g = math.radians(rng.uniform(-20.0, 20.0))
    deflection = math.cos(g) * up + math.sin(g) * np.cross(axis, up)
    middle = np.asarray(_VIEW_CENTRE_MM) + rng.uniform(-20.0, 20.0, size=3)
    base = middle - 0.5 * length * axis
    cycles = rng.uniform(1.5, 2.5)
    frequency = min(cycles / duration_s, 0.25 / exposure_s)
    return VibratingBeam(
        base,
        axis,
        deflection,
        length,
        along,
        amplitude_mm=1.0,
        frequency_hz=frequency,
        phase_rad=rng.uniform(0.0, 2.0 * np.pi),
        twist_rad=rng.uniform(0.03, 0.08) * rng.choice([-1.0, 1.0]),
    )


def motion_from_truth(truth: dict) -> RotatingDisc | VibratingBeam:
    """The motion of a sequence's truth.json (its "motion" and "markers")."""
    kinds = {"disc": RotatingDisc, "beam": VibratingBeam}
    if truth.get("motion") not in kinds:
        raise ValueError(f"truth.json's motion {truth.get('motion')!r} is not one of {MOTIONS}")
    return kinds[truth["motion"]].from_markers(truth["markers"])


# ------------------------------------------------------------------------------- exposures
class ExposurePath(eqx.Module):
    """One marker's motion during one exposure, as a path of the exposure fraction t ∈ [0, 1]:
    pose(t) = the motion's pose of marker `marker` at time start_s + t · exposure_s.

    The interface of the single-pair paths (`HelicalPath`), so that the high-fidelity
    renderer and the image geometry (`render_path_crop`, `path_bbox`, `image_extent`)
    take it as they are. The marker and the times are arrays (traced, not static), so one
    compilation serves every marker and frame.
    """

    motion: eqx.Module
    marker: Int[Array, ""]
    start_s: Float[Array, ""]
    exposure_s: Float[Array, ""]

    def __init__(self, motion: eqx.Module, marker: int, start_s: float, exposure_s: float):
        self.motion = motion
        self.marker = jnp.asarray(marker, jnp.int32)
        self.start_s, self.exposure_s = _f(start_s), _f(exposure_s)

    def time_s(self, t: Float[ArrayLike, "*batch"]) -> Float[Array, "*batch"]:
        """The time (s) of exposure fraction t."""
        return self.start_s + _f(t) * self.exposure_s

    def pose(
        self, t: Float[ArrayLike, "*batch"]
    ) -> tuple[Float[Array, "*batch 3"], Float[Array, "*batch 3"]]:
        """(r, D) at exposure fractions t ∈ [0, 1] (any shape)."""
        r, D = self.motion.pose(self.time_s(t))
        return jnp.take(r, self.marker, axis=-2), jnp.take(D, self.marker, axis=-2)

    def velocity(self, t: Float[ArrayLike, "*batch"]) -> Float[Array, "*batch 3"]:
        """dD/dtime (mm/s, per second, not per exposure) at exposure fractions t."""
        return jnp.take(self.motion.velocity(self.time_s(t)), self.marker, axis=-2)


def _frame_starts(frames: int, frame_rate_hz: float) -> np.ndarray:
    return np.arange(frames) / float(frame_rate_hz)


def exposure_paths(
    motion: eqx.Module, *, frames: int, frame_rate_hz: float, exposure_s: float
) -> list[list[ExposurePath]]:
    """paths[j][m]: marker m during the j-th frame's exposure, from j / frame_rate_hz on."""
    return [
        [ExposurePath(motion, m, start, exposure_s) for m in range(motion.n_markers)]
        for start in _frame_starts(frames, frame_rate_hz)
    ]


def _check_timing(frames: int, frame_rate_hz: float, exposure_s: float) -> None:
    if frames < 1:
        raise ValueError(f"`frames={frames}` must be ≥ 1")
    if not (math.isfinite(frame_rate_hz) and frame_rate_hz > 0):
        raise ValueError(f"`frame_rate_hz={frame_rate_hz}` must be > 0")
    if not (math.isfinite(exposure_s) and exposure_s > 0):
        raise ValueError(f"`exposure_s={exposure_s}` must be > 0")
    period = 1.0 / frame_rate_hz
    if exposure_s > period * (1.0 + 1e-9):  # a shutter of 360°, given as 1/rate, is fine
        raise ValueError(
            f"`exposure_s={exposure_s:g}` is longer than the frame period "
            f"1 / frame_rate_hz = {period:g} s: an exposure cannot outlast its frame"
        )


def _peak_blur(rig: StereoRig, paths: list[list[ExposurePath]]) -> float:
    return max(image_extent(rig.left, p) for frame in paths for p in frame)


def _problem(
    rig: StereoRig,
    paths: list[list[ExposurePath]],
    *,
    radius_mm: float,
    border_px: float,
    gap_px: float,
) -> str | None:
    """Why this sequence cannot be used (a marker near a border, two streaks closer than
    `gap_px`, in any frame and camera), or None."""
    size = rig.image_size or IMAGE_SIZE
    for j, frame in enumerate(paths):
        for cam, name in zip(rig.cameras, ("left", "right"), strict=True):
            for m, p in enumerate(frame):
                if not bbox_inside(path_bbox(cam, p, radius_mm), size, border_px):
                    return f"marker {m} comes within {border_px:g} px of the {name} border"
            for a in range(len(frame)):
                for b in range(a + 1, len(frame)):
                    gap = streak_gap_px(cam, frame[a], frame[b], radius_mm)
                    if gap < gap_px:
                        return (
                            f"markers {a} and {b} are {gap:.1f} px apart in the {name} "
                            f"image of frame {j} (< {gap_px:g})"
                        )
    return None


def sequence_motion(
    rng: np.random.Generator,
    motion: str,
    rig: StereoRig,
    *,
    blur_px: float,
    frames: int,
    frame_rate_hz: float,
    exposure_s: float,
    n_markers: int = 3,
    radius_mm: float = RADIUS_MM,
    border_px: float = 10.0,
    gap_px: float = 12.0,
    max_tries: int = 20,
) -> RotatingDisc | VibratingBeam:
    """A random `motion` ("disc": `draw_disc`, "beam": `draw_beam`) of `n_markers` markers,
    scaled so that the largest blur (the extent of a marker centre's image in the left
    camera during one exposure) over the sequence's frames and markers is `blur_px`.

    The disc's spin rate is scaled, so its outermost marker blurs by about `blur_px` in
    every frame (exactly where the tilted disc brings it nearest the cameras) and the inner
    ones by less, in proportion to their orbits; the beam's amplitude,
    so its free-end marker blurs by `blur_px` at the fastest frame, the others (and every
    marker near the turning points) by less. Motions are redrawn until, in every frame,
    each marker's image lies ≥ `border_px` inside both images and the markers' streaks
    are ≥ `gap_px` apart (`streak_gap_px`) in both.
    """
    if motion not in MOTIONS:
        raise ValueError(f"`motion={motion!r}` must be one of {MOTIONS}")
    if not (math.isfinite(blur_px) and blur_px >= 0):
        raise ValueError(f"`blur_px={blur_px}` must be ≥ 0")
    _check_timing(frames, frame_rate_hz, exposure_s)
    timing = dict(frames=frames, frame_rate_hz=frame_rate_hz, exposure_s=exposure_s)
    why = ""
    for _ in range(max_tries):
        if motion == "disc":
            m = draw_disc(rng, n_markers, radius_mm=radius_mm)
        else:
            duration = frames / frame_rate_hz
            m = draw_beam(
                rng, n_markers, duration_s=duration, exposure_s=exposure_s, radius_mm=radius_mm
            )
        m = _scale_to_blur(m, rig, blur_px, timing)
        why = _problem(
            rig,
            exposure_paths(m, **timing),
            radius_mm=radius_mm,
            border_px=border_px,
            gap_px=gap_px,
        )
        if why is None:
            return m
    raise ValueError(
        f"could not draw a {motion} motion of {n_markers} markers with {blur_px:g} px of blur "
        f"over {frames} frames in {max_tries} tries (the last: {why})"
    )


def _scale_to_blur(motion, rig: StereoRig, blur_px: float, timing: dict):
    """The motion scaled so that its peak blur is `blur_px`: the blur is proportional to the
    speed up to perspective and the curvature within one exposure, so a few fixed-point
    steps s ← s · blur / peak(s) converge."""
    if blur_px == 0:
        return motion.scaled(0.0)
    s = 1.0
    for _ in range(6):
        peak = _peak_blur(rig, exposure_paths(motion.scaled(s), **timing))
        if not peak > 0:
            raise ValueError("the motion does not move in the image; cannot scale it to a blur")
        s *= blur_px / peak
        if abs(peak - blur_px) < 1e-6 * blur_px:
            break
    return motion.scaled(s)


# ------------------------------------------------------------------------------- the writer
def _check_empty_destination(out: Path) -> None:
    """Refuse, before any work, a destination that is a file or a folder with anything in it
    (a sequence is many files in subfolders: it never replaces one, nor merges into one)."""
    if not out.exists():
        return
    if not out.is_dir():
        raise ValueError(f"{out}: exists and is not a folder")
    inside = sorted(p.name for p in out.iterdir())
    if inside:
        raise ValueError(
            f"{out}: exists and is not empty ({', '.join(inside[:3])}"
            f"{', …' if len(inside) > 3 else ''}); choose another folder"
        )


def _place_folder(tmp: Path, out: Path) -> None:
    """Move the finished folder `tmp` to `out` (one rename; an empty `out` is replaced)."""
    _check_empty_destination(out)  # again: it may have changed while we rendered
    if out.exists():
        out.rmdir()
    os.rename(tmp, out)


def synthesize_sequence(
    out_folder: str | os.PathLike,
    *,
    seed: int,
    blur_px: float,
    frames: int,
    frame_rate_hz: float,
    exposure_s: float,
    motion: str = "disc",
    n_markers: int = 3,
    moments: int = 16,
    first: int = 0,
    bits: int = 8,
    polarity: str = "bright",
    noise_sigma: float = 2.0,
    radius_mm: float = RADIUS_MM,
    background: float = 20.0,
    contrast: float = 180.0,
    rig: StereoRig | None = None,
    time_samples: int = 256,
    supersample: int = 8,
    psf_sigma_px: float = 0.0,
) -> dict:
    """Write a synthetic stereo sequence of `frames` frames with its truth; return the truth.

    `n_markers` markers on one part move as `motion` says ("disc": `RotatingDisc`, "beam":
    `VibratingBeam`; drawn and scaled to `blur_px` by `sequence_motion`). Frame k, for
    k = first … first + frames − 1, is exposed from (k − first) / frame_rate_hz for
    `exposure_s` (≤ the frame period); each marker's blur over that window is rendered at
    high fidelity (`render_path_crop`, into a crop around its streak: `supersample`² samples
    a pixel, `time_samples` times on the continuous motion), then noise and quantisation as
    `render_capture` (independent noise in every image). The folder holds::

        calibration.yaml                the rig (`canonical_rig(seed)` unless given)
        cam0/frame_000000.png …         left images, frame number k in the name
        cam1/frame_000000.png …         right images (uint8 for 8 bits, uint16 for 12, 16)
        capture.json                    {"target": ..., "moments": N, "sequence": {"left":
                                         "cam0/frame_%06d.png", "right": ..., "first": first,
                                         "count": frames, "frame_rate_hz": R, "exposure_s": E}}
        truth.json                      {"kind": "sequence", "motion": ..., "markers": [...],
                                         "frames": [{"frame": k, "targets": [{"id": m,
                                         "left_px", "right_px", "blur_px", "moments": [{"t",
                                         "time_s", "D_mm", "r_rad", "V_mm_s"}, ...]}]}], ...}
        truth_trajectories.csv          id, frame, moment, time_s, x_mm, …, vz_mm_s

    docs/formats.md ("Synthetic sequences") gives every key. left_px / right_px are the
    marker centre's image at mid-exposure, blur_px its extent in the left image over the
    exposure. The folder is built in a temporary sibling and moved into place in one rename;
    an existing destination must be an empty folder.
    """
    from .. import __version__

    if moments < 1 or n_markers < 1 or first < 0:
        raise ValueError(
            f"`moments={moments}` and `n_markers={n_markers}` must be ≥ 1, `first={first}` ≥ 0"
        )
    _check_timing(frames, frame_rate_hz, exposure_s)
    if not (psf_sigma_px >= 0 and noise_sigma >= 0):
        raise ValueError(
            f"`psf_sigma_px={psf_sigma_px}` and `noise_sigma={noise_sigma}` must be ≥ 0"
        )
    if time_samples < 1 or supersample < 1:
        raise ValueError(
            f"`time_samples={time_samples}` and `supersample={supersample}` must be ≥ 1"
        )
    bg, con, scale = gray_levels(bits, polarity, background, contrast)  # refuse bad levels
    out = Path(out_folder)
    _check_empty_destination(out)
    rig = canonical_rig(seed) if rig is None else rig
    if rig.image_size is None:
        rig = StereoRig(rig.left, rig.right, IMAGE_SIZE)
    size = tuple(int(x) for x in rig.image_size)
    rng = np.random.default_rng([SCENE_STREAM, int(seed)])
    timing = dict(frames=frames, frame_rate_hz=frame_rate_hz, exposure_s=exposure_s)
    mot = sequence_motion(
        rng, motion, rig, blur_px=blur_px, n_markers=n_markers, radius_mm=radius_mm, **timing
    )
    paths = exposure_paths(mot, **timing)
    truth = {
        "jaxblur_version": __version__,
        "kind": "sequence",
        "motion": motion,
        "seed": int(seed),
        "moments": int(moments),
        "frame_rate_hz": float(frame_rate_hz),
        "exposure_s": float(exposure_s),
        "first": int(first),
        "count": int(frames),
        "noise_sigma": float(noise_sigma * scale),
        "bits": int(bits),
        "polarity": polarity,
        "radius_mm": float(radius_mm),
        "background": float(bg),
        "dot": float(bg + con),
        "blur_px": float(blur_px),
        "time_samples": int(time_samples),
        "supersample": int(supersample),
        "psf_sigma_px": float(psf_sigma_px),
        "markers": mot.markers(),
        "frames": [_frame_truth(rig, first + j, frame, moments) for j, frame in enumerate(paths)],
    }
    capture = {
        "target": {"kind": "dot", "radius_mm": float(radius_mm), "polarity": polarity},
        "moments": int(moments),
        "sequence": {
            "left": LEFT_PATTERN,
            "right": RIGHT_PATTERN,
            "first": int(first),
            "count": int(frames),
            "frame_rate_hz": float(frame_rate_hz),
            "exposure_s": float(exposure_s),
        },
    }
    if bits == 12:  # the files' maximum (65535) is not where the data clip
        capture["saturation"] = truth["saturation"] = 2**bits - 1

    out.parent.mkdir(parents=True, exist_ok=True)
    # A sibling (same filesystem, so the final rename is atomic); os.mkdir, not mkdtemp,
    # so that the folder gets the user's usual permissions rather than 0700.
    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    os.mkdir(tmp)
    try:
        save_calibration(tmp / "calibration.yaml", rig)
        for pattern in (LEFT_PATTERN, RIGHT_PATTERN):
            (tmp / pattern).parent.mkdir()
        shape = _crop_shape(rig, paths, radius_mm, size)
        render = dict(
            radius_mm=radius_mm, time_samples=time_samples, supersample=supersample, shape=shape
        )
        noise = dict(bits=bits, noise_sigma=noise_sigma)
        for j, frame in enumerate(paths):
            k = first + j
            # Every image its own noise, the same whatever else the sequence holds.
            frame_rng = np.random.default_rng([NOISE_STREAM, int(seed), k])
            for cam, pattern in zip(rig.cameras, (LEFT_PATTERN, RIGHT_PATTERN), strict=True):
                light = _light(cam, frame, size, psf_sigma_px=psf_sigma_px, **render)
                img = add_noise(bg + con * light, frame_rng, **noise)
                if not cv2.imwrite(str(tmp / (pattern % k)), img):
                    raise OSError(f"{tmp / (pattern % k)}: OpenCV could not write it")
        (tmp / "capture.json").write_text(json.dumps(capture, indent=2) + "\n")
        write_csv(tmp / "truth_trajectories.csv", TRUTH_TRAJECTORY_COLUMNS, _trajectory_rows(truth))
        write_result(tmp / "truth.json", truth)
        _place_folder(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return truth


def _crop_shape(rig, paths, radius_mm, size) -> tuple[int, int]:
    # One crop shape for every marker, frame and camera: one compilation per sequence.
    boxes = [
        crop_box(path_bbox(cam, p, radius_mm), size)
        for cam in rig.cameras
        for frame in paths
        for p in frame
    ]
    return max(b[2] for b in boxes), max(b[3] for b in boxes)


def _light(
    cam, frame, size, *, radius_mm, time_samples, supersample, shape, psf_sigma_px
) -> np.ndarray:
    """The markers' mean coverage over one exposure in one camera's whole image (H, W)."""
    light = np.zeros((size[1], size[0]))
    for p in frame:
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
        # Added, not maximised: the streaks are checked ≥ gap_px apart, so no pixel sees two.
        light[v0 : v0 + h, u0 : u0 + w] += np.asarray(cov)
    if psf_sigma_px > 0:
        k = 2 * math.ceil(4.0 * psf_sigma_px) + 1
        light = cv2.GaussianBlur(light, (k, k), psf_sigma_px, borderType=cv2.BORDER_REFLECT)
    return light


def _frame_truth(rig: StereoRig, k: int, frame: list[ExposurePath], moments: int) -> dict:
    t = moment_times(moments)
    targets = []
    for m, p in enumerate(frame):
        r, D = (np.asarray(x) for x in p.pose(t))
        V = np.asarray(p.velocity(t))
        times = np.asarray(p.time_s(t))
        _, mid = p.pose(0.5)
        targets.append(
            {
                "id": m,
                "left_px": np.asarray(rig.left.project(mid)).tolist(),
                "right_px": np.asarray(rig.right.project(mid)).tolist(),
                "blur_px": image_extent(rig.left, p),
                "moments": [
                    {
                        "t": float(t[i]),
                        "time_s": float(times[i]),
                        "D_mm": D[i].tolist(),
                        "r_rad": r[i].tolist(),
                        "V_mm_s": V[i].tolist(),
                    }
                    for i in range(moments)
                ],
            }
        )
    return {"frame": int(k), "targets": targets}


def _trajectory_rows(truth: dict) -> list[dict]:
    rows = []
    for frame in truth["frames"]:
        for target in frame["targets"]:
            for i, mo in enumerate(target["moments"]):
                x, y, z = mo["D_mm"]
                vx, vy, vz = mo["V_mm_s"]
                rows.append(
                    {
                        "id": target["id"],
                        "frame": frame["frame"],
                        "moment": i + 1,
                        "time_s": mo["time_s"],
                        "x_mm": x,
                        "y_mm": y,
                        "z_mm": z,
                        "vx_mm_s": vx,
                        "vy_mm_s": vy,
                        "vz_mm_s": vz,
                    }
                )
    return rows
