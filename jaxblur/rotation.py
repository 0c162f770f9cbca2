"""Rotations in the paper's convention, and Rodrigues vectors for OpenCV.

The paper (section 3.2) writes a target's attitude as three angles r = (rx, ry, rz) "of
rotation around axes X(w), Y(w) and Z(w) in turn": first about the world X axis, then Y,
then Z, all fixed (extrinsic) axes, so R(r) = Rz(rz) · Ry(ry) · Rx(rx). OpenCV uses
Rodrigues vectors (axis × angle); both conversions are here, batched over leading axes
and free of NaN in value and gradient at zero rotation (the degenerate case every path
starts near).
"""

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

__all__ = [
    "euler_to_matrix",
    "matrix_to_euler",
    "rodrigues_to_matrix",
    "matrix_to_rodrigues",
    "skew",
]


def skew(v: Float[ArrayLike, "*batch 3"]) -> Float[Array, "*batch 3 3"]:
    """The cross-product matrix [v]×, so that skew(v) @ w == cross(v, w)."""
    v = jnp.asarray(v)
    z = jnp.zeros_like(v[..., 0])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return jnp.stack(
        [
            jnp.stack([z, -w, y], axis=-1),
            jnp.stack([w, z, -x], axis=-1),
            jnp.stack([-y, x, z], axis=-1),
        ],
        axis=-2,
    )


def euler_to_matrix(r: Float[ArrayLike, "*batch 3"]) -> Float[Array, "*batch 3 3"]:
    """R(r) = Rz(rz) · Ry(ry) · Rx(rx): the attitude matrix R_i of the paper's eq. 16.

    A point of the target maps to the world as X_world = R(r) · X_target + D.
    """
    r = jnp.asarray(r)
    cx, sx = jnp.cos(r[..., 0]), jnp.sin(r[..., 0])
    cy, sy = jnp.cos(r[..., 1]), jnp.sin(r[..., 1])
    cz, sz = jnp.cos(r[..., 2]), jnp.sin(r[..., 2])
    # Product written out so batching costs nothing and the gradient is exact.
    row0 = jnp.stack([cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx], axis=-1)
    row1 = jnp.stack([sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx], axis=-1)
    row2 = jnp.stack([-sy, cy * sx, cy * cx], axis=-1)
    return jnp.stack([row0, row1, row2], axis=-2)


def matrix_to_euler(R: Float[ArrayLike, "*batch 3 3"]) -> Float[Array, "*batch 3"]:
    """Inverse of `euler_to_matrix`, with ry in [-π/2, π/2] and rx, rz in (-π, π].

    At gimbal lock (|ry| = π/2) only rx − rz (or rx + rz) is defined; rz is then set to 0.
    """
    R = jnp.asarray(R)
    cy = jnp.hypot(R[..., 2, 1], R[..., 2, 2])
    ry = jnp.arctan2(-R[..., 2, 0], cy)
    locked = cy < 1e-12
    # Away from the lock: rx from the last row, rz from the first column.
    rx_free = jnp.arctan2(R[..., 2, 1], jnp.where(locked, 1.0, R[..., 2, 2]))
    rz_free = jnp.arctan2(R[..., 1, 0], jnp.where(locked, 1.0, R[..., 0, 0]))
    # At the lock with rz = 0: R = Ry(±π/2) Rx(rx), so R[0,1] = ±sin rx · ..., R[1,1] = cos rx.
    rx_lock = jnp.arctan2(-R[..., 1, 2], R[..., 1, 1])
    rx = jnp.where(locked, rx_lock, rx_free)
    rz = jnp.where(locked, 0.0, rz_free)
    return jnp.stack([rx, ry, rz], axis=-1)


def _theta_terms(theta2):
    """sin θ/θ, (1 − cos θ)/θ² from θ², with Taylor series near 0 (NaN-safe shim)."""
    small = theta2 < 1e-8
    t2 = jnp.where(small, 1.0, theta2)
    t = jnp.sqrt(t2)
    a = jnp.where(small, 1.0 - theta2 / 6.0, jnp.sin(t) / t)
    b = jnp.where(small, 0.5 - theta2 / 24.0, (1.0 - jnp.cos(t)) / t2)
    return a, b


def rodrigues_to_matrix(rvec: Float[ArrayLike, "*batch 3"]) -> Float[Array, "*batch 3 3"]:
    """Rotation matrix of a Rodrigues (axis·angle) vector, as `cv2.Rodrigues`."""
    rvec = jnp.asarray(rvec)
    a, b = _theta_terms(jnp.sum(rvec * rvec, axis=-1))
    K = skew(rvec)
    eye = jnp.eye(3, dtype=K.dtype)
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


def matrix_to_rodrigues(R: Float[ArrayLike, "*batch 3 3"]) -> Float[Array, "*batch 3"]:
    """Rodrigues vector of a rotation matrix (the log map), as `cv2.Rodrigues`.

    Three regimes, chosen per element: near 0 a series (NaN-free gradient), generic
    θ/(2 sin θ)·vee(R − Rᵀ), and near π the axis from the symmetric part.
    """
    R = jnp.asarray(R)
    s = 0.5 * jnp.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]],
        axis=-1,
    )  # sin θ · n
    c = 0.5 * (jnp.trace(R, axis1=-2, axis2=-1) - 1.0)  # cos θ
    s2 = jnp.sum(s * s, axis=-1)
    small_s = s2 < 1e-12
    sn = jnp.sqrt(jnp.where(small_s, 1.0, s2))
    theta = jnp.arctan2(jnp.where(small_s, 0.0, sn), c)
    # generic: θ / sin θ; near zero: 1 + θ²/6 with θ² ≈ s2
    factor = jnp.where(small_s, 1.0 + s2 / 6.0, theta / sn)
    v_generic = factor[..., None] * s
    # near π: R + Rᵀ − 2c·I ... (1 − c) n nᵀ = (R + Rᵀ)/2 − c I
    B = 0.5 * (R + jnp.swapaxes(R, -1, -2)) - c[..., None, None] * jnp.eye(3, dtype=R.dtype)
    diag = jnp.diagonal(B, axis1=-2, axis2=-1)
    k = jnp.argmax(diag, axis=-1)
    col = jnp.take_along_axis(B, k[..., None, None], axis=-1)[..., 0]
    dk = jnp.take_along_axis(diag, k[..., None], axis=-1)[..., 0]
    n = col / jnp.sqrt(jnp.where(dk > 0, dk, 1.0) * jnp.where(1 - c > 0, 1 - c, 1.0))[..., None]
    # choose the sign of n so that it agrees with sin θ · n where that is measurable
    sign = jnp.where(jnp.sum(n * s, axis=-1) < 0, -1.0, 1.0)
    theta_pi = jnp.arctan2(sn, c)
    v_pi = (sign * theta_pi)[..., None] * n
    near_pi = (c < -0.99) & (s2 < 1e-6)
    return jnp.where(near_pi[..., None], v_pi, v_generic)
