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

from . import _config  # noqa: F401  (float64 before any array is made)

__all__ = [
    "euler_to_matrix",
    "matrix_to_euler",
    "normal_to_euler",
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
    cy2 = R[..., 2, 1] ** 2 + R[..., 2, 2] ** 2
    # hypot's gradient is NaN at (0, 0), i.e. at gimbal lock; keep sqrt off 0.
    cy = jnp.where(cy2 > 0, jnp.sqrt(jnp.where(cy2 > 0, cy2, 1.0)), 0.0)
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


def normal_to_euler(n: Float[ArrayLike, "*batch 3"]) -> Float[Array, "*batch 3"]:
    """Euler angles r = (rx, ry, 0) whose normal R(r) e_z is along n (any length).

    R(rx, ry, 0) e_z = (sin ry cos rx, −sin rx, cos ry cos rx), so rx = atan2(−n_y,
    hypot(n_x, n_z)) and ry = atan2(n_x, n_z); undefined for n = ±e_y only. A circle looks
    the same with its normal flipped; the sign of n chosen gives r ≈ 0 for n ≈ +e_z.
    """
    n = jnp.asarray(n)
    rx = jnp.arctan2(-n[..., 1], jnp.hypot(n[..., 0], n[..., 2]))
    ry = jnp.arctan2(n[..., 0], n[..., 2])
    return jnp.stack([rx, ry, jnp.zeros_like(rx)], axis=-1)


def _theta_terms(theta2):
    """sin θ/θ and (1 − cos θ)/θ² from θ², with Taylor series near 0 (NaN-safe shim).

    The second is written 2 sin²(θ/2)/θ²: 1 − cos θ cancels catastrophically for small θ
    (relative error 1e-8 at θ = 1e-4), which would also spoil its derivative.
    """
    small = theta2 < 1e-8
    t2 = jnp.where(small, 1.0, theta2)
    t = jnp.sqrt(t2)
    half = jnp.sin(0.5 * t) / (0.5 * t)
    a = jnp.where(small, 1.0 - theta2 / 6.0, jnp.sin(t) / t)
    b = jnp.where(small, 0.5 - theta2 / 24.0, 0.5 * half * half)
    return a, b


def rodrigues_to_matrix(rvec: Float[ArrayLike, "*batch 3"]) -> Float[Array, "*batch 3 3"]:
    """Rotation matrix of a Rodrigues (axis·angle) vector, as `cv2.Rodrigues`."""
    rvec = jnp.asarray(rvec)
    a, b = _theta_terms(jnp.sum(rvec * rvec, axis=-1))
    K = skew(rvec)
    eye = jnp.eye(3, dtype=K.dtype)
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


def matrix_to_rodrigues(R: Float[ArrayLike, "*batch 3 3"]) -> Float[Array, "*batch 3"]:
    """Rodrigues vector of a rotation matrix (the log map), as `cv2.Rodrigues`, θ in [0, π].

    Two regimes, chosen per element. With sin θ · n = vee(R − Rᵀ)/2 and cos θ = (tr R − 1)/2:
    for cos θ > −0.9, r = θ / sin θ · vee(R − Rᵀ)/2 (a series near θ = 0, NaN-free in value
    and gradient); nearer π, where sin θ → 0 makes that division lose the axis, the axis
    comes from the symmetric part (R + Rᵀ)/2 − cos θ · I = (1 − cos θ) n nᵀ. At exactly π
    both r and −r are the same rotation; the sign is then that of the largest axis component.

    Unlike `cv2.Rodrigues`, which returns 0 for any θ below 1e-5, small angles are exact.
    """
    R = jnp.asarray(R)
    s = 0.5 * jnp.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]],
        axis=-1,
    )  # sin θ · n
    c = 0.5 * (jnp.trace(R, axis1=-2, axis2=-1) - 1.0)  # cos θ
    s2 = jnp.sum(s * s, axis=-1)
    small_s = s2 < 1e-12
    sn_safe = jnp.sqrt(jnp.where(small_s, 1.0, s2))
    # |sin θ| for θ itself: exact down to 0 (near π, sin θ = 1e-9 must still count), with
    # sqrt kept off exactly 0 so that its gradient stays finite there.
    pos = s2 > 0
    sn = jnp.where(pos, jnp.sqrt(jnp.where(pos, s2, 1.0)), 0.0)
    theta = jnp.arctan2(sn, c)
    near_pi = c < -0.9
    # generic: θ / sin θ. Near zero, the series of atan2(|s|, c) / |s| = atan(q) / (q c) with
    # q = |s| / c: (1 − q²/3) / c. It keeps the dependence on c, so that derivatives off the
    # rotation manifold (as finite differences and second-order checks take) agree with the
    # generic branch; on it, c = √(1 − s2) and this is 1 + θ²/6. Near π the value is unused
    # but must stay finite (a NaN in an unused jnp.where branch still poisons the gradient).
    generic_ok = (~small_s) & (~near_pi)
    c_safe = jnp.where(c > 0.5, c, 1.0)
    series = (1.0 - s2 / (3.0 * c_safe * c_safe)) / c_safe
    factor = jnp.where(generic_ok, theta / jnp.where(generic_ok, sn_safe, 1.0), series)
    v_generic = factor[..., None] * s
    # near π: B = (R + Rᵀ)/2 − c I = (1 − c) n nᵀ; its largest diagonal entry gives a
    # well-conditioned column (1 − c) n_k n.
    # Elsewhere it runs on a stand-in, diag(1, −1, −1) (π about X), so it stays finite.
    stand_in = jnp.diag(jnp.array([1.0, -1.0, -1.0], dtype=R.dtype))
    Rc = jnp.where(near_pi[..., None, None], R, stand_in)
    cc = jnp.where(near_pi, c, -1.0)
    B = 0.5 * (Rc + jnp.swapaxes(Rc, -1, -2)) - cc[..., None, None] * jnp.eye(3, dtype=R.dtype)
    diag = jnp.diagonal(B, axis1=-2, axis2=-1)
    k = jnp.argmax(diag, axis=-1)
    col = jnp.take_along_axis(B, k[..., None, None], axis=-1)[..., 0]
    dk = jnp.take_along_axis(diag, k[..., None], axis=-1)[..., 0]
    n = col / jnp.sqrt(jnp.maximum(dk, 1e-300) * (1.0 - cc))[..., None]
    # n has the sign of its k-th component; flip it to agree with sin θ · n where that is
    # measurable (it is the direction of rotation for θ < π).
    ss = jnp.where(near_pi[..., None], s, 0.0)
    sign = jnp.where(jnp.sum(n * ss, axis=-1) < 0, -1.0, 1.0)
    v_pi = (sign * theta)[..., None] * n
    return jnp.where(near_pi[..., None], v_pi, v_generic)
