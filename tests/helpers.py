"""Shared test problems: the canonical rig (docs/results.md) and random cameras.

Import from any test module as ``from helpers import canonical_rig`` (pytest puts tests/ on
sys.path). Everything is deterministic: the same call gives the same numbers.
"""

from __future__ import annotations

import cv2
import numpy as np

from jaxblur.camera import Camera, StereoRig

IMAGE_SIZE = (1920, 1080)  # (w, h)
BASELINE_MM = 300.0
VERGENCE_RAD = np.deg2rad(12.0)
WORKING_DISTANCE_MM = 1000.0


def canonical_opencv() -> dict[str, np.ndarray | tuple[int, int]]:
    """The canonical rig as ``cv2.stereoCalibrate`` would return it (K1, D1, K2, D2, R, T).

    Two 1920×1080 cameras, f ≈ 2500 px, principal points near the centre, k1 ≈ −0.12,
    k2 ≈ 0.05, p1, p2 ≈ 1e−4. The right camera's centre is 300 mm right of the left's
    (+X of the left frame) and its optical axis is turned 12° towards the left camera's
    (a rotation about Y), so the axes cross at 300 / tan 12° ≈ 1411 mm.
    """
    K1 = np.array([[2500.0, 0.0, 959.5], [0.0, 2498.0, 539.5], [0.0, 0.0, 1.0]])
    D1 = np.array([-0.12, 0.05, 1.0e-4, -1.0e-4, 0.0])
    K2 = np.array([[2510.0, 0.0, 964.0], [0.0, 2507.0, 536.0], [0.0, 0.0, 1.0]])
    D2 = np.array([-0.115, 0.048, -1.2e-4, 0.9e-4, 0.0])
    # X_right = R X_left + T. The right camera's axis in the left frame is
    # (−sin 12°, 0, cos 12°) = Rᵀ e_z, so R = Ry(+12°); its centre C = (300, 0, 0), T = −R C.
    R, _ = cv2.Rodrigues(np.array([0.0, VERGENCE_RAD, 0.0]))
    T = -R @ np.array([BASELINE_MM, 0.0, 0.0])
    return {"K1": K1, "D1": D1, "K2": K2, "D2": D2, "R": R, "T": T, "image_size": IMAGE_SIZE}


def canonical_rig() -> StereoRig:
    """The canonical stereo rig (docs/results.md) as a `StereoRig` (world = left camera frame)."""
    c = canonical_opencv()
    return StereoRig.from_opencv(
        c["K1"], c["D1"], c["K2"], c["D2"], c["R"], c["T"], c["image_size"]
    )


def canonical_points(n: int = 16, seed: int = 0) -> np.ndarray:
    """(n, 3) world points (mm) near the working distance, seen inside both canonical images."""
    rng = np.random.default_rng(seed)
    X = np.empty((n, 3))
    X[:, 0] = rng.uniform(-150.0, 350.0, n)  # the overlap of the two views leans to +X
    X[:, 1] = rng.uniform(-150.0, 150.0, n)
    X[:, 2] = rng.uniform(850.0, 1200.0, n)
    return X


def random_camera_opencv(rng: np.random.Generator, *, skew: float = 0.0):
    """(K, dist(5), rvec, tvec) of a random camera looking at points near the world origin.

    Intrinsics around the canonical ones, all five distortion coefficients non-zero.
    """
    f = rng.uniform(1500.0, 3500.0)
    K = np.array(
        [
            [f * rng.uniform(0.98, 1.02), skew, rng.uniform(900.0, 1020.0)],
            [0.0, f * rng.uniform(0.98, 1.02), rng.uniform(500.0, 580.0)],
            [0.0, 0.0, 1.0],
        ]
    )
    dist = np.array(
        [
            rng.uniform(-0.25, 0.1),
            rng.uniform(-0.05, 0.1),
            rng.uniform(-1e-3, 1e-3),
            rng.uniform(-1e-3, 1e-3),
            rng.uniform(-0.02, 0.02),
        ]
    )
    rvec = rng.normal(size=3) * 0.4
    # Keep the world origin ~1 m in front of the camera (rotation about the optical centre).
    tvec = np.array([0.0, 0.0, rng.uniform(800.0, 1500.0)]) + rng.normal(size=3) * 30.0
    return K, dist, rvec, tvec


def random_points(rng: np.random.Generator, n: int, spread: float = 200.0) -> np.ndarray:
    """(n, 3) world points near the origin (within the view of `random_camera_opencv`)."""
    return rng.uniform(-spread, spread, size=(n, 3))


def camera_from(K, dist, rvec, tvec) -> Camera:
    return Camera.from_opencv(K, dist, rvec, tvec)
