"""Rotations: the paper's Euler convention and Rodrigues vectors, against cv2.Rodrigues."""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from jaxblur.rotation import (
    euler_to_matrix,
    matrix_to_euler,
    matrix_to_rodrigues,
    rodrigues_to_matrix,
)

ANGLES = [0.0, 1e-12, 1e-7, 1e-5, 1e-3, 0.5, 1.5, 2.5, 3.0, np.pi - 1e-3, np.pi - 1e-6]
ANGLES += [np.pi - 1e-9, np.pi]

# Jitted once at module level: compilation, not arithmetic, is what these tests spend.
to_matrix = jax.jit(rodrigues_to_matrix)
to_rvec = jax.jit(matrix_to_rodrigues)
to_euler = jax.jit(matrix_to_euler)
from_euler = jax.jit(euler_to_matrix)


@pytest.fixture(scope="module")
def rvecs():
    """(len(ANGLES) × 8, 3) Rodrigues vectors: every angle about 8 random axes."""
    rng = np.random.default_rng(0)
    n = rng.normal(size=(len(ANGLES), 8, 3))
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    return (np.asarray(ANGLES)[:, None, None] * n).reshape(-1, 3)


def _cv_matrix(rv):
    return np.stack([cv2.Rodrigues(r)[0] for r in rv])


def test_rodrigues_to_matrix_matches_opencv(rvecs):
    np.testing.assert_allclose(to_matrix(rvecs), _cv_matrix(rvecs), atol=1e-15, rtol=0)


def test_matrix_to_rodrigues_matches_opencv(rvecs):
    R = _cv_matrix(rvecs)
    v = np.asarray(to_rvec(R))
    cv = np.stack([cv2.Rodrigues(m)[0].ravel() for m in R])
    theta = np.linalg.norm(rvecs, axis=-1)
    # cv2.Rodrigues returns 0 for any θ < 1e-5 and loses digits near π (2e-8 at θ = π,
    # measured); compare with it where it is accurate ...
    mid = (theta >= 1e-4) & (theta <= np.pi - 1e-3)
    np.testing.assert_allclose(v[mid], cv[mid], atol=1e-12, rtol=0)
    # ... and with the known vector everywhere, up to sign at exactly π (r and −r are the
    # same rotation there).
    err = np.minimum(np.abs(v - rvecs).max(-1), np.abs(v + rvecs).max(-1))
    assert err.max() < 1e-12
    assert np.abs(v - rvecs)[theta < np.pi - 1e-10].max() < 1e-12
    # Whatever the sign, the vector is the rotation OpenCV built.
    np.testing.assert_allclose(_cv_matrix(v), R, atol=1e-14)


def test_euler_matches_product_of_opencv_elementary_rotations():
    # R(r) = Rz(rz) Ry(ry) Rx(rx), each elementary rotation built by cv2.Rodrigues.
    rng = np.random.default_rng(1)
    r = rng.uniform(-3.0, 3.0, size=(16, 3)) * np.array([1.0, 0.5, 1.0])
    ref = np.stack(
        [
            cv2.Rodrigues(np.array([0, 0, z]))[0]
            @ cv2.Rodrigues(np.array([0, y, 0]))[0]
            @ cv2.Rodrigues(np.array([x, 0, 0]))[0]
            for x, y, z in r
        ]
    )
    np.testing.assert_allclose(from_euler(r), ref, atol=1e-15, rtol=0)
    # Round trip: r back from the matrix (ry ∈ [−π/2, π/2], rx, rz ∈ (−π, π]).
    np.testing.assert_allclose(to_euler(ref), r, atol=1e-12, rtol=0)


def test_matrix_to_euler_at_gimbal_lock():
    r = np.array([[0.3, np.pi / 2, 0.0], [-0.7, -np.pi / 2, 0.0]])
    R = from_euler(r)
    e = to_euler(R)
    assert np.all(np.isfinite(e))
    np.testing.assert_allclose(from_euler(e), R, atol=1e-12)


def test_batched_over_leading_axes():
    rng = np.random.default_rng(2)
    r = rng.uniform(-1.0, 1.0, size=(2, 3, 3))  # θ < π and |ry| < π/2: unique inverses
    R = to_matrix(r)
    E = from_euler(r)
    assert R.shape == E.shape == (2, 3, 3, 3)
    np.testing.assert_allclose(R[1, 2], cv2.Rodrigues(r[1, 2])[0], atol=1e-15)
    np.testing.assert_allclose(to_rvec(R), r, atol=1e-12)
    np.testing.assert_allclose(to_euler(E), r, atol=1e-12)


@pytest.mark.parametrize(
    "f",
    [lambda r: to_rvec(to_matrix(r)), lambda r: to_euler(from_euler(r))],
    ids=["rodrigues", "euler"],
)
def test_round_trip_jacobian_is_identity_at_zero(f):
    # Value and gradient at exactly zero rotation, both modes: finite, and the identity.
    z = jnp.zeros(3)
    np.testing.assert_array_equal(f(z), z)
    for jac in (jax.jacfwd, jax.jacrev):
        np.testing.assert_allclose(jac(f)(z), np.eye(3), atol=1e-12)


@pytest.mark.parametrize(
    "f, x, order",
    [
        (to_matrix, jnp.zeros(3), 1),
        (to_matrix, jnp.array([0.3, -1.2, 0.8]), 1),
        (from_euler, jnp.zeros(3), 1),
        (to_euler, jnp.eye(3), 1),
        (to_euler, euler_to_matrix(jnp.array([0.3, -0.4, 1.1])), 1),
        (to_rvec, jnp.eye(3), 1),
        (to_rvec, rodrigues_to_matrix(jnp.array([0.3, -1.2, 0.8])), 1),
        (to_rvec, rodrigues_to_matrix(jnp.array([0.0, 0.0, 3.0])), 1),
    ],
)
def test_gradients(f, x, order):
    # Finite in both modes at the degenerate points, and equal to finite differences.
    assert np.all(np.isfinite(jax.jacrev(f)(x))) and np.all(np.isfinite(jax.jacfwd(f)(x)))
    check_grads(f, (x,), order=order, modes=("fwd", "rev"))
