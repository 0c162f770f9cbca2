"""The search's geometry: the two attitudes a circle's image allows (`mirrored_tilt`),
checked against OpenCV's ellipse fit of the projected rim."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from jaxblur import synth
from jaxblur.rotation import euler_to_matrix, normal_to_euler
from jaxblur.search import mirrored_tilt

RADIUS_MM = 5.0


def _ellipse(camera, r, D) -> tuple[np.ndarray, np.ndarray, float]:
    """OpenCV's ellipse through the projected rim of a 5 mm circle at pose (r, D):
    centre (px), sorted axes (px) and the major axis' angle (degrees, mod 180)."""
    phi = np.linspace(0.0, 2.0 * np.pi, 720, endpoint=False)
    rim = RADIUS_MM * np.stack([np.cos(phi), np.sin(phi), np.zeros_like(phi)], axis=1)
    X = np.asarray(D) + rim @ np.asarray(euler_to_matrix(r)).T
    uv = np.asarray(camera.project(X), dtype=np.float32)
    (cu, cv_), (a, b), angle = cv2.fitEllipse(uv)
    if a < b:  # OpenCV's first axis need not be the major one
        a, b, angle = b, a, angle + 90.0
    return np.array([cu, cv_]), np.array([a, b]), angle % 180.0


@pytest.mark.parametrize("theta_deg", [30.0, 55.0, 70.0])
def test_the_mirrored_tilt_draws_the_same_ellipse(theta_deg):
    """A circle seen θ from face-on and its tilt mirrored about the line of sight image as
    the same ellipse (OpenCV's fit of the projected rim: centre, axes and orientation
    within 0.05 px and 0.2°; weak perspective is exact to ~ρ/z ≈ 0.5 %), and
    `mirrored_tilt` reports θ; the same normal turned 90° about the line of sight draws
    another ellipse (so the comparison can fail)."""
    camera = synth.canonical_rig(0).left
    D = np.array([60.0, -40.0, 1000.0])
    v = (D - np.asarray(camera.center)) / np.linalg.norm(D - np.asarray(camera.center))
    a = np.cross(v, [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(v, a)
    t = np.radians(theta_deg)

    def tilt(psi):
        n = np.cos(t) * v + np.sin(t) * (np.cos(psi) * a + np.sin(psi) * b)
        return np.asarray(normal_to_euler(n))

    r = tilt(0.7)
    mirrored, angle = mirrored_tilt(np.tile(r, (8, 1)), np.tile(D, (8, 1)), camera.center)
    assert angle == pytest.approx(theta_deg, abs=1e-9)
    n0 = np.asarray(euler_to_matrix(r))[:, 2]
    n1 = np.asarray(euler_to_matrix(mirrored[4]))[:, 2]
    # Another plane (the normals 2θ apart as lines), at the same angle to the sight.
    assert abs(n0 @ n1) == pytest.approx(abs(np.cos(2.0 * t)), abs=1e-12)
    assert abs(n1 @ v) == pytest.approx(np.cos(t), abs=1e-12)
    c0, ax0, ang0 = _ellipse(camera, r, D)
    c1, ax1, ang1 = _ellipse(camera, mirrored[4], D)
    np.testing.assert_allclose(c1, c0, atol=0.05)
    np.testing.assert_allclose(ax1, ax0, atol=0.05)
    assert min(abs(ang1 - ang0), 180.0 - abs(ang1 - ang0)) < 0.2
    _, ax2, ang2 = _ellipse(camera, tilt(0.7 + np.pi / 2), D)
    assert min(abs(ang2 - ang0), 180.0 - abs(ang2 - ang0)) > 20.0
