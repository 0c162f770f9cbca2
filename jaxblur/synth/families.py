"""Path families off the canonical scenario, to score the fit on captures it was not tuned on.

Each family is a `draw_*(rng, ...) -> shape` function whose shape `random_path(draw_shape=)`
and `synthesize(draw_shape=)` take in place of the canonical helical arc (`draw_helical`):
an equinox module centred at 0 (D(½) = centre_mm, which `random_path` sets), with
`pose(t) -> (r, D)` at times t ∈ [0, 1] (the paper's Euler angles r, R = Rz · Ry · Rx, the
dot's normal R(r) e_z; D in mm), `scaled(s)` (every displacement × s, for the blur) and
`to_dict()` (its parameters for truth.json, with a "family" key). Bind a family's keywords
with a lambda or `functools.partial`: ``draw_shape=lambda rng: draw_oblique(rng, theta_deg=50)``.

| shape (drawn by) | path | normal |
| --- | --- | --- |
| `OffPath` (`draw_off_path`) | arc, varying angular speed, quadratic term | tumbling |
| `ObliquePath` (`draw_oblique`) | canonical arc | θ from the line of sight, slow turn |
| `AcceleratingLine` (`draw_accelerating_line`) | straight, speed × 3 | canonical slow tilt |
| `BezierPath` (`draw_bezier`) | random cubic Bézier curve | turning 0.3–0.6 rad |
| `SightlinePath` (`draw_sightline`) | along the left camera's sight, 10 % lateral | slow tilt |

`RigidOffset` is a second dot on the same part as another (`placement.random_pair`).

The spin rz about the normal is invisible on a circle: the families other than `OffPath`
give rz = 0 and only the normal (`normal_to_euler`).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ..rotation import euler_to_matrix, matrix_to_euler, normal_to_euler, rodrigues_to_matrix
from .scene import BASELINE_MM, HelicalPath, draw_helical

__all__ = [
    "OffPath",
    "draw_off_path",
    "ObliquePath",
    "draw_oblique",
    "AcceleratingLine",
    "draw_accelerating_line",
    "BezierPath",
    "draw_bezier",
    "SightlinePath",
    "draw_sightline",
    "RigidOffset",
    "RIG_EYE_MM",
    "SIGHTLINE_LATERAL",
]

# The midpoint of the canonical rig's camera centres (also `wide_rig`'s): the eye from which
# `ObliquePath` measures its angle.
RIG_EYE_MM = (0.5 * BASELINE_MM, 0.0, 0.0)
# `SightlinePath`'s lateral speed against its speed along the line of sight.
SIGHTLINE_LATERAL = 0.1


def _f(x) -> Array:
    return jnp.asarray(x, jnp.result_type(float))


def _unit(v):
    return v / jnp.linalg.norm(v, axis=-1, keepdims=True)


def _sight_frame(v):
    """Two unit vectors completing the unit vector v (not along e_y) to a right-handed frame:
    a = e_y × v / |e_y × v| (horizontal), b = v × a."""
    a = _unit(jnp.cross(jnp.array([0.0, 1.0, 0.0], v.dtype), v))
    return a, jnp.cross(v, a)


def _turning(n_mid, rotvec, tau):
    """The normal n_mid turned by the rotation vector rotvec · τ at each τ (…, 1)."""
    return jnp.einsum("...ij,j->...i", rodrigues_to_matrix(rotvec * tau), n_mid)


def _tau(path, t):
    return (jnp.asarray(t, path.centre_mm.dtype) - 0.5)[..., None]


# ------------------------------------------------------------------------------- OffPath
class OffPath(eqx.Module):
    """A helical arc whose speed varies, with a quadratic term and a tumbling normal.

    With τ = t − ½ and φ(τ) = phase + span · (τ + bend · τ²) (the angular speed varies by
    1 ± bend over the exposure: an impact or a braking rotor):

        D(t) = centre + radius · (c(φ) − c(phase)) + pitch · (φ − phase) · axis
               + drift · τ + accel · τ²,
        R(t) = R(r_mid) · exp(τ [ω]×)  (a tumble about a fixed axis, not linear in the angles).

    `draw_off_path` draws it; `random_path(draw_shape=...)` places and scales it like a
    canonical arc. `to_dict` has no "family" key: its fields name it.
    """

    centre_mm: Float[Array, "3"]
    axis: Float[Array, "3"]
    e1: Float[Array, "3"]
    e2: Float[Array, "3"]
    radius_mm: Float[Array, ""]
    phase_rad: Float[Array, ""]
    span_rad: Float[Array, ""]
    bend: Float[Array, ""]
    pitch_mm: Float[Array, ""]
    drift_mm: Float[Array, "3"]
    accel_mm: Float[Array, "3"]
    r_mid_rad: Float[Array, "3"]
    omega_rad: Float[Array, "3"]

    def pose(self, t):
        """(r, D) at times t ∈ [0, 1] (any shape)."""
        tau = _tau(self, t)
        dphi = self.span_rad * (tau + self.bend * tau * tau)
        phi = self.phase_rad + dphi
        circ = (jnp.cos(phi) - jnp.cos(self.phase_rad)) * self.e1 + (
            jnp.sin(phi) - jnp.sin(self.phase_rad)
        ) * self.e2
        D = (
            self.centre_mm
            + self.radius_mm * circ
            + self.pitch_mm * dphi * self.axis
            + self.drift_mm * tau
            + self.accel_mm * tau * tau
        )
        R = euler_to_matrix(self.r_mid_rad) @ rodrigues_to_matrix(self.omega_rad * tau)
        return matrix_to_euler(R), D

    def scaled(self, s: float) -> OffPath:
        """Radius, pitch, drift and the quadratic term × s."""
        return eqx.tree_at(
            lambda p: (p.radius_mm, p.pitch_mm, p.drift_mm, p.accel_mm),
            self,
            (self.radius_mm * s, self.pitch_mm * s, self.drift_mm * s, self.accel_mm * s),
        )

    def to_dict(self) -> dict:
        """The fields as plain lists/floats (for truth.json)."""
        return {k: np.asarray(v).tolist() for k, v in vars(self).items()}


def draw_off_path(
    rng: np.random.Generator,
    *,
    span: tuple[float, float] = (0.5, 1.5),
    bend: float = 0.0,
    accel: float = 0.0,
    tumble: bool = False,
) -> OffPath:
    """A unit-radius `OffPath` at 0; the defaults draw the canonical helical arcs' family.

    span: the arc's range in units of π; bend: |bend| (its sign drawn); accel: the size of
    a random quadratic term against the arc's unit radius; tumble: the normal tilted up to
    ±0.6 rad and turning by 0.2–0.4 rad about a random axis (canonical: ±0.25, ≤ 0.07).
    """
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    e1 = rng.normal(size=3)
    e1 -= (e1 @ axis) * axis
    e1 /= np.linalg.norm(e1)
    if tumble:
        w = rng.normal(size=3)
        r_mid = (*rng.uniform(-0.6, 0.6, size=2), 0.0)
        omega = w / np.linalg.norm(w) * rng.uniform(0.2, 0.4)
    else:
        r_mid = (*rng.uniform(-0.25, 0.25, size=2), 0.0)
        omega = (*rng.uniform(-0.05, 0.05, size=2), 0.0)
    return OffPath(
        centre_mm=_f(np.zeros(3)),
        axis=_f(axis),
        e1=_f(e1),
        e2=_f(np.cross(axis, e1)),
        radius_mm=_f(1.0),
        phase_rad=_f(rng.uniform(0.0, 2.0 * np.pi)),
        span_rad=_f(rng.uniform(*span) * np.pi),
        bend=_f(bend * rng.choice([-1.0, 1.0])),
        pitch_mm=_f(rng.uniform(-0.3, 0.3)),
        drift_mm=_f((0.0, 0.0, rng.uniform(-1.0, 1.0))),
        accel_mm=_f(accel * rng.normal(size=3) / np.sqrt(3.0)),
        r_mid_rad=_f(r_mid),
        omega_rad=_f(omega),
    )


# ------------------------------------------------------------------------------- oblique
class ObliquePath(eqx.Module):
    """A canonical arc whose normal is θ from the rig's line of sight at mid-exposure.

    D(t) = centre + arc's displacement (a `HelicalPath` centred at 0; its own tilt unused).
    The normal at mid-exposure is

        n(½) = cos θ · v + sin θ · (cos ψ · a + sin ψ · b),  v = (centre − eye) / |centre − eye|,

    with (a, b) = `_sight_frame(v)` and ψ the azimuth, so the angle between R(r(½)) e_z and v
    is θ exactly, wherever `random_path` puts the centre (v is computed from it in `pose`).
    v points from the eye (the midpoint of the two camera centres) to the dot: the sign of
    `detect.initial_path`'s start, for which a dot squarely facing the rig has r ≈ 0. A disc
    looks the same with its normal flipped: the line of the normal is θ from the line of
    sight either way. Over the exposure the normal turns by the rotation vector turn · τ
    (|turn| ≤ 0.07 rad: the canonical slow tilt), rz = 0.
    """

    centre_mm: Float[Array, "3"]
    eye_mm: Float[Array, "3"]
    arc: HelicalPath
    theta_rad: Float[Array, ""]
    azimuth_rad: Float[Array, ""]
    turn_rad: Float[Array, "3"]

    def normal_mid(self) -> Float[Array, "3"]:
        """The unit normal at mid-exposure, n(½)."""
        v = _unit(self.centre_mm - self.eye_mm)
        a, b = _sight_frame(v)
        side = jnp.cos(self.azimuth_rad) * a + jnp.sin(self.azimuth_rad) * b
        return jnp.cos(self.theta_rad) * v + jnp.sin(self.theta_rad) * side

    def pose(self, t):
        """(r, D) at times t ∈ [0, 1] (any shape)."""
        tau = _tau(self, t)
        _, dD = self.arc.pose(t)
        n = _turning(self.normal_mid(), self.turn_rad, tau)
        return normal_to_euler(n), self.centre_mm + dD

    def scaled(self, s: float) -> ObliquePath:
        """The arc's displacements × s (the tilt does not change)."""
        return eqx.tree_at(lambda p: p.arc, self, self.arc.scaled(s))

    def to_dict(self) -> dict:
        """The parameters as plain lists/floats (for truth.json)."""
        out = {"family": "oblique"}
        for k in ("centre_mm", "eye_mm", "theta_rad", "azimuth_rad", "turn_rad"):
            out[k] = np.asarray(getattr(self, k)).tolist()
        out["arc"] = self.arc.to_dict()
        return out


def draw_oblique(
    rng: np.random.Generator,
    *,
    theta_deg: float,
    eye_mm: Float[ArrayLike, "3"] = RIG_EYE_MM,
) -> ObliquePath:
    """An `ObliquePath` at 0: a canonical arc (`draw_helical`'s), the normal `theta_deg`
    from the line of sight from `eye_mm` (default the canonical rig's mean camera centre,
    `RIG_EYE_MM`; for another rig, the mean of `rig.left.center` and `rig.right.center`) at
    an azimuth uniform in [0, 2π), turning by a rotation vector with x and y components
    uniform in ±0.05 rad (≤ 0.07 rad, as the canonical tilt)."""
    if not 0.0 <= theta_deg < 90.0:
        raise ValueError(f"`draw_oblique(theta_deg={theta_deg})` must be in [0, 90)")
    h = draw_helical(rng)
    arc = HelicalPath(
        np.zeros(3),
        axis=np.asarray(h.axis),
        e1=np.asarray(h.e1),
        radius_mm=h.radius_mm,
        phase_rad=h.phase_rad,
        span_rad=h.span_rad,
        pitch_mm=h.pitch_mm,
        drift_mm=h.drift_mm,
    )
    return ObliquePath(
        centre_mm=_f(np.zeros(3)),
        eye_mm=_f(eye_mm),
        arc=arc,
        theta_rad=_f(np.radians(theta_deg)),
        azimuth_rad=_f(rng.uniform(0.0, 2.0 * np.pi)),
        turn_rad=_f((*rng.uniform(-0.05, 0.05, size=2), 0.0)),
    )


# ------------------------------------------------------------------------------- lines
def _slow_tilt(rng: np.random.Generator):
    """The canonical tilt: r_mid (±0.25 rad in rx, ry), r_rate (±0.05 rad), rz = 0."""
    r_mid = (*rng.uniform(-0.25, 0.25, size=2), 0.0)
    r_rate = (*rng.uniform(-0.05, 0.05, size=2), 0.0)
    return _f(r_mid), _f(r_rate)


class AcceleratingLine(eqx.Module):
    """A straight path whose speed grows linearly by `ratio` over the exposure.

    Speed ∝ 1 + (ratio − 1) t, so with u(t) = (t + (ratio − 1) t² / 2) / ((1 + ratio) / 2)
    (u(0) = 0, u(1) = 1):

        D(t) = centre + length · (u(t) − u(½)) · direction,   |D'(1)| = ratio · |D'(0)|,
        r(t) = r_mid + r_rate · (t − ½)  (the canonical slow tilt).
    """

    centre_mm: Float[Array, "3"]
    direction: Float[Array, "3"]
    length_mm: Float[Array, ""]
    ratio: Float[Array, ""]
    r_mid_rad: Float[Array, "3"]
    r_rate_rad: Float[Array, "3"]

    def _u(self, t):
        k = self.ratio - 1.0
        return (t + 0.5 * k * t * t) / (1.0 + 0.5 * k)

    def pose(self, t):
        """(r, D) at times t ∈ [0, 1] (any shape)."""
        t = jnp.asarray(t, self.centre_mm.dtype)[..., None]
        du = self._u(t) - self._u(0.5)
        D = self.centre_mm + self.length_mm * du * self.direction
        return self.r_mid_rad + self.r_rate_rad * (t - 0.5), D

    def speed(self, t: Float[ArrayLike, "*batch"]) -> Float[Array, "*batch"]:
        """|D'(t)| in mm per exposure."""
        t = jnp.asarray(t, self.centre_mm.dtype)
        return jnp.abs(self.length_mm) * (1.0 + (self.ratio - 1.0) * t) / (0.5 * (1.0 + self.ratio))

    def scaled(self, s: float) -> AcceleratingLine:
        """The length × s."""
        return eqx.tree_at(lambda p: p.length_mm, self, self.length_mm * s)

    def to_dict(self) -> dict:
        """The parameters as plain lists/floats (for truth.json)."""
        return {"family": "accelerating_line"} | {
            k: np.asarray(v).tolist() for k, v in vars(self).items()
        }


def draw_accelerating_line(rng: np.random.Generator, *, ratio: float = 3.0) -> AcceleratingLine:
    """An `AcceleratingLine` at 0 of unit length, in a random direction (uniform on the
    sphere), its speed × `ratio` from start to end, with the canonical slow tilt."""
    if not ratio > 0:
        raise ValueError(f"`draw_accelerating_line(ratio={ratio})` must be > 0")
    d = rng.normal(size=3)
    r_mid, r_rate = _slow_tilt(rng)
    return AcceleratingLine(
        centre_mm=_f(np.zeros(3)),
        direction=_f(d / np.linalg.norm(d)),
        length_mm=_f(1.0),
        ratio=_f(ratio),
        r_mid_rad=r_mid,
        r_rate_rad=r_rate,
    )


class SightlinePath(eqx.Module):
    """A straight path along the line of sight from `camera_mm` (the left camera's centre),
    with a small lateral part.

    With v = (centre − camera) / |centre − camera|, w = cos ψ · a + sin ψ · b ⊥ v
    ((a, b) = `_sight_frame(v)`), τ = t − ½:

        D(t) = centre + length · τ · (v + lateral · w),
        r(t) = r_mid + r_rate · τ  (the canonical slow tilt).

    Motion along v moves the dot's image in that camera only through its size, so
    `random_path`'s blur (the centre's image extent) comes from the lateral part alone, and
    the travel along the line of sight is 1 / lateral times the sideways one: with the
    default lateral = 0.1, 10 px of blur at 1 m and f = 2500 px is 4 mm sideways and
    ≈ 40 mm in depth (the dot's image radius changing by ≈ 4 %). The right camera, 300 mm
    away, sees the depth travel across its image: a streak 2–4× longer there.
    """

    centre_mm: Float[Array, "3"]
    camera_mm: Float[Array, "3"]
    length_mm: Float[Array, ""]
    lateral: Float[Array, ""]
    azimuth_rad: Float[Array, ""]
    r_mid_rad: Float[Array, "3"]
    r_rate_rad: Float[Array, "3"]

    def velocity(self) -> Float[Array, "3"]:
        """D'(t), constant (mm per exposure)."""
        v = _unit(self.centre_mm - self.camera_mm)
        a, b = _sight_frame(v)
        w = jnp.cos(self.azimuth_rad) * a + jnp.sin(self.azimuth_rad) * b
        return self.length_mm * (v + self.lateral * w)

    def pose(self, t):
        """(r, D) at times t ∈ [0, 1] (any shape)."""
        tau = _tau(self, t)
        return self.r_mid_rad + self.r_rate_rad * tau, self.centre_mm + tau * self.velocity()

    def scaled(self, s: float) -> SightlinePath:
        """The length × s."""
        return eqx.tree_at(lambda p: p.length_mm, self, self.length_mm * s)

    def to_dict(self) -> dict:
        """The parameters as plain lists/floats (for truth.json)."""
        return {"family": "sightline"} | {k: np.asarray(v).tolist() for k, v in vars(self).items()}


def draw_sightline(
    rng: np.random.Generator,
    *,
    lateral: float = SIGHTLINE_LATERAL,
    camera_mm: Float[ArrayLike, "3"] = (0.0, 0.0, 0.0),
) -> SightlinePath:
    """A `SightlinePath` at 0 of unit length along the line of sight from `camera_mm`
    (default the canonical left camera, the world origin), toward or away from it (the sign
    drawn), the lateral part `lateral` × that speed at a uniform azimuth, with the canonical
    slow tilt."""
    if not lateral > 0:
        raise ValueError(
            f"`draw_sightline(lateral={lateral})` must be > 0: without a lateral part the "
            "dot's centre does not move in the camera's image"
        )
    sign = rng.choice([-1.0, 1.0])
    azimuth = rng.uniform(0.0, 2.0 * np.pi)
    r_mid, r_rate = _slow_tilt(rng)
    return SightlinePath(
        centre_mm=_f(np.zeros(3)),
        camera_mm=_f(camera_mm),
        length_mm=_f(sign),
        lateral=_f(lateral),
        azimuth_rad=_f(azimuth),
        r_mid_rad=r_mid,
        r_rate_rad=r_rate,
    )


# ------------------------------------------------------------------------------- Bézier
class BezierPath(eqx.Module):
    """A cubic Bézier curve with a turning normal.

    D(t) = centre + Σ_k C(3, k) (1 − t)^(3−k) t^k P_k, the control points P_k centred so
    that D(½) = centre. The normal n(t) = exp(τ · turn · [axis]×) n_mid (τ = t − ½) turns at a
    constant rate about an axis ⊥ n_mid, by `turn` radians over the exposure (the angle
    between n(0) and n(1)); r = `normal_to_euler(n)`, not linear in the Euler angles.
    """

    centre_mm: Float[Array, "3"]
    control_mm: Float[Array, "4 3"]
    normal_mid: Float[Array, "3"]
    turn_axis: Float[Array, "3"]
    turn_rad: Float[Array, ""]

    def pose(self, t):
        """(r, D) at times t ∈ [0, 1] (any shape)."""
        tau = _tau(self, t)
        s = tau + 0.5
        w = jnp.concatenate(
            [(1 - s) ** 3, 3 * (1 - s) ** 2 * s, 3 * (1 - s) * s * s, s**3], axis=-1
        )
        D = self.centre_mm + w @ self.control_mm
        n = _turning(self.normal_mid, self.turn_rad * self.turn_axis, tau)
        return normal_to_euler(n), D

    def scaled(self, s: float) -> BezierPath:
        """The control points × s."""
        return eqx.tree_at(lambda p: p.control_mm, self, self.control_mm * s)

    def to_dict(self) -> dict:
        """The parameters as plain lists/floats (for truth.json)."""
        return {"family": "bezier"} | {k: np.asarray(v).tolist() for k, v in vars(self).items()}


def draw_bezier(rng: np.random.Generator, *, turn: tuple[float, float] = (0.3, 0.6)) -> BezierPath:
    """A `BezierPath` at 0: four control points from a standard normal (shifted so that
    D(½) = 0), the mid-exposure normal tilted as the canonical (±0.25 rad in rx and ry),
    turning by an angle uniform in `turn` (rad) about a random axis ⊥ it."""
    P = rng.normal(size=(4, 3))
    P -= np.array([1.0, 3.0, 3.0, 1.0]) @ P / 8.0  # D(½) = (P0 + 3 P1 + 3 P2 + P3) / 8
    r_mid = np.array([*rng.uniform(-0.25, 0.25, size=2), 0.0])
    n = np.asarray(euler_to_matrix(_f(r_mid)))[:, 2]
    a = rng.normal(size=3)
    a -= (a @ n) * n
    return BezierPath(
        centre_mm=_f(np.zeros(3)),
        control_mm=_f(P),
        normal_mid=_f(n),
        turn_axis=_f(a / np.linalg.norm(a)),
        turn_rad=_f(rng.uniform(*turn)),
    )


# ------------------------------------------------------------------------------- pairs
class RigidOffset(eqx.Module):
    """A second dot on the same rigid part as `path`'s: offset by `offset_mm` in that dot's
    own frame (offset_z = 0: in its plane), so that it shares its motion and its attitude.

        r'(t) = r(t),   D'(t) = D(t) + R(r(t)) · offset.
    """

    path: eqx.Module
    offset_mm: Float[Array, "3"]

    def pose(self, t):
        """(r, D) at times t ∈ [0, 1] (any shape)."""
        r, D = self.path.pose(t)
        return r, D + jnp.einsum("...ij,j->...i", euler_to_matrix(r), self.offset_mm)

    def scaled(self, s: float) -> RigidOffset:
        """The first dot's path scaled (`path.scaled`); the offset, the part's geometry,
        kept."""
        return RigidOffset(self.path.scaled(s), self.offset_mm)

    def to_dict(self) -> dict:
        """The offset and the first dot's path (for truth.json)."""
        return {
            "family": "rigid_offset",
            "offset_mm": np.asarray(self.offset_mm).tolist(),
            "path": self.path.to_dict(),
        }
