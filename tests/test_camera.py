"""Camera, distortion, stereo: checked against OpenCV (the reference), not against itself."""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import canonical_opencv, canonical_points, canonical_rig, random_camera_opencv
from jax.test_util import check_grads

from jaxblur.camera import Camera, StereoRig, distort, undistort
from jaxblur.rotation import rodrigues_to_matrix

CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-16)
N_CAMERAS = 6
N_POINTS = 40

# One compiled function each, reused by every camera (a Camera is a pytree of arrays).
_project = jax.jit(lambda cam, X: cam.project(X))
_undistort_px = jax.jit(lambda cam, uv: cam.undistort_pixels(uv))
_undistort = jax.jit(undistort)
_triangulate = jax.jit(lambda rig, ul, ur: rig.triangulate(ul, ur))


@pytest.fixture(scope="module")
def cameras():
    """(opencv params, Camera, world points) for random cameras at skew 0."""
    rng = np.random.default_rng(1234)
    out = []
    for _ in range(N_CAMERAS):
        params = random_camera_opencv(rng)
        X = rng.uniform(-200.0, 200.0, size=(N_POINTS, 3))
        out.append((params, Camera.from_opencv(*params), X))
    return out


def test_project_matches_opencv(cameras):
    worst = 0.0
    for (K, dist, rvec, tvec), cam, X in cameras:
        ref, _ = cv2.projectPoints(X, rvec, tvec, K, dist)
        uv = np.asarray(_project(cam, X))
        worst = max(worst, np.abs(uv - ref.reshape(-1, 2)).max())
    assert worst <= 1e-6, worst


def test_project_skew_is_the_K_matrix_formula():
    # OpenCV's projectPoints ignores K[0, 1]; the reference is OpenCV's distorted normalised
    # point (identity K) pushed through the full K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]].
    rng = np.random.default_rng(7)
    K, dist, rvec, tvec = random_camera_opencv(rng, skew=3.5)
    X = rng.uniform(-200.0, 200.0, size=(N_POINTS, 3))
    xd, _ = cv2.projectPoints(X, rvec, tvec, np.eye(3), dist)
    xd1 = np.concatenate([xd.reshape(-1, 2), np.ones((N_POINTS, 1))], axis=1)
    ref = (xd1 @ K.T)[:, :2]
    uv = np.asarray(_project(Camera.from_opencv(K, dist, rvec, tvec), X))
    assert np.abs(uv - ref).max() <= 1e-6
    # ... and pixel → normalised inverts it, skew included.
    cam = Camera.from_opencv(K, dist, rvec, tvec)
    np.testing.assert_allclose(cam.pixel_to_normalized_distorted(uv), xd.reshape(-1, 2), atol=1e-12)


def test_undistort_matches_opencv(cameras):
    worst = 0.0
    for (K, dist, _, _), cam, _ in cameras:
        # A grid over the whole 1920×1080 image: inside the convergence region.
        u, v = np.meshgrid(np.linspace(0, 1919, 9), np.linspace(0, 1079, 6))
        uv = np.stack([u.ravel(), v.ravel()], axis=-1)
        ref = cv2.undistortPoints(uv.reshape(-1, 1, 2), K, dist, criteria=CRITERIA).reshape(-1, 2)
        xn, ok = _undistort_px(cam, uv)
        assert bool(np.all(ok))
        worst = max(worst, np.abs(np.asarray(xn) - ref).max())
    assert worst <= 1e-9, worst


def test_undistort_inverts_distort(cameras):
    rng = np.random.default_rng(3)
    xn = rng.uniform(-0.4, 0.4, size=(50, 2))
    for (_, dist, _, _), _, _ in cameras:
        x, ok = _undistort(dist, distort(dist, xn))
        assert bool(np.all(ok))
        np.testing.assert_allclose(x, xn, atol=1e-13)


def test_undistort_flags_points_beyond_the_fold():
    # k1 = −0.5: r_d = r (1 − r²/2) rises to its maximum sqrt(2/3)·(2/3) ≈ 0.5443 at
    # r = sqrt(2/3), then folds back. Beyond r_d_max no ray reaches the point.
    dist = np.array([-0.5, 0.0, 0.0, 0.0, 0.0])
    r_fold = np.sqrt(2.0 / 3.0)
    rd_max = r_fold * (1.0 - r_fold**2 / 2.0)
    # 50 points, as in the test above, so the compiled solver is reused.
    rd = np.concatenate([np.linspace(0.0, rd_max - 0.01, 25), np.linspace(rd_max + 1e-3, 3.0, 24)])
    ang = np.linspace(0.0, 2.0 * np.pi, rd.size)
    xd = np.stack([rd * np.cos(ang), rd * np.sin(ang)], axis=-1)
    # (2, 2) has a spurious preimage (−1.52, −1.52) with a negative radial factor.
    xd = np.concatenate([xd, [[2.0, 2.0]]])
    x, ok = _undistort(dist, xd)
    ok = np.asarray(ok)
    assert ok[:25].all(), "points inside the fold must converge"
    assert not ok[25:].any(), "points beyond the fold must be flagged"
    np.testing.assert_allclose(distort(dist, x[:25]), xd[:25], atol=1e-13)
    assert np.all(np.linalg.norm(x[:25], axis=-1) < r_fold)


def test_triangulate_matches_opencv_and_recovers_points():
    c = canonical_opencv()
    rig = canonical_rig()
    X = canonical_points(24, seed=5)
    ul, _ = cv2.projectPoints(X, np.zeros(3), np.zeros(3), c["K1"], c["D1"])
    ur, _ = cv2.projectPoints(X, cv2.Rodrigues(c["R"])[0], c["T"], c["K2"], c["D2"])
    ul, ur = ul.reshape(-1, 2), ur.reshape(-1, 2)
    Xj = np.asarray(_triangulate(rig, ul, ur))
    # Reference: OpenCV's linear triangulation of OpenCV-undistorted points.
    xl = cv2.undistortPoints(ul.reshape(-1, 1, 2), c["K1"], c["D1"], criteria=CRITERIA)
    xr = cv2.undistortPoints(ur.reshape(-1, 1, 2), c["K2"], c["D2"], criteria=CRITERIA)
    P1 = np.hstack([np.eye(3), np.zeros((3, 1))])
    P2 = np.hstack([c["R"], c["T"].reshape(3, 1)])
    H = cv2.triangulatePoints(P1, P2, xl.reshape(-1, 2).T, xr.reshape(-1, 2).T)
    Xcv = (H[:3] / H[3]).T
    assert np.abs(Xj - Xcv).max() < 1e-6
    assert np.abs(Xj - X).max() < 1e-8  # exact recovery of noise-free points (mm)


def test_triangulate_nan_when_ray_cannot_be_recovered():
    strong = np.array([-0.5, 0.0, 0.0, 0.0, 0.0])
    K = np.array([[1000.0, 0.0, 500.0], [0.0, 1000.0, 500.0], [0.0, 0.0, 1.0]])
    R, _ = cv2.Rodrigues(np.array([0.0, 0.1, 0.0]))
    rig = StereoRig.from_opencv(K, strong, K, strong, R, [-100.0, 0.0, 0.0], (1920, 1080))
    # As many points as the test above, so the compiled triangulation is reused.
    ul = np.tile([[500.0, 500.0]], (24, 1))
    ul[1, 0] += 1000.0 * 0.7  # r_d = 0.7 > 0.544: beyond the fold
    X = np.asarray(_triangulate(rig, ul, np.tile([[520.0, 500.0]], (24, 1))))
    assert np.all(np.isfinite(X[0])) and np.all(np.isnan(X[1]))


def test_relative_pose_is_the_stereo_calibration_pair():
    """`StereoRig.relative_pose` gives back `from_opencv`'s (R, T), also once the rig's world
    frame is moved off the left camera (X_w' = Q X_w + s)."""
    c = canonical_opencv()
    rig = canonical_rig()
    R, T = rig.relative_pose()
    np.testing.assert_allclose(R, c["R"], atol=1e-12)
    np.testing.assert_allclose(T, c["T"], atol=1e-9)
    Q, _ = cv2.Rodrigues(np.array([0.3, -0.2, 0.5]))
    s = np.array([40.0, -25.0, 700.0])

    def moved(cam):  # X_c = R_c X_w + t_c = (R_c Qᵀ) X_w' + (t_c − R_c Qᵀ s)
        K, dist, rvec, tvec = cam.to_opencv()
        Rc = rodrigues_to_matrix(rvec) @ Q.T
        return Camera.from_opencv(K, dist, cv2.Rodrigues(np.asarray(Rc))[0], tvec - Rc @ s)

    R2, T2 = StereoRig(moved(rig.left), moved(rig.right)).relative_pose()
    np.testing.assert_allclose(R2, c["R"], atol=1e-12)
    np.testing.assert_allclose(T2, c["T"], atol=1e-9)


def test_pixel_rays_pass_through_the_points():
    c = canonical_opencv()
    rig = canonical_rig()
    X = canonical_points(10, seed=2)
    ur, _ = cv2.projectPoints(X, cv2.Rodrigues(c["R"])[0], c["T"], c["K2"], c["D2"])
    C, d, ok = jax.jit(lambda cam, uv: cam.pixel_rays(uv))(rig.right, ur.reshape(-1, 2))
    assert bool(np.all(ok))
    np.testing.assert_allclose(C, -c["R"].T @ c["T"], atol=1e-12)
    v = X - np.asarray(C)
    sin = np.linalg.norm(np.cross(np.asarray(d), v), axis=-1) / (
        np.linalg.norm(d, axis=-1) * np.linalg.norm(v, axis=-1)
    )
    assert sin.max() < 1e-12


def _apply(H, p):
    q = np.concatenate([p, np.ones((len(p), 1))], axis=1) @ H.T
    return q[:, :2] / q[:, 2:]


def _plane():
    R_plane = np.asarray(rodrigues_to_matrix(jnp.array([0.3, -0.2, 0.1])))
    t_plane = np.array([60.0, -20.0, 1000.0])
    g = np.linspace(-40.0, 40.0, 5)
    xy = np.stack(np.meshgrid(g, g), axis=-1).reshape(-1, 2)
    Xw = np.concatenate([xy, np.zeros((len(xy), 1))], axis=1) @ R_plane.T + t_plane
    return R_plane, t_plane, xy, Xw


def test_plane_homography_matches_findhomography():
    # Paper eq. 22 against cv2.findHomography on the (undistorted) pixels of plane points.
    c = canonical_opencv()
    rig = canonical_rig()
    R_plane, t_plane, xy, Xw = _plane()
    ul, _ = cv2.projectPoints(Xw, np.zeros(3), np.zeros(3), c["K1"], None)  # undistorted
    ul = ul.reshape(-1, 2)
    Href, _ = cv2.findHomography(xy, ul, 0)
    H = np.asarray(rig.left.plane_homography(R_plane, t_plane))
    assert np.abs(_apply(H, xy) - ul).max() < 1e-9  # exact, against projectPoints
    # findHomography's own fit is good to ~3e-5 px only (measured), so compare mappings at
    # that level, on points of the plane other than the fitted ones.
    xy_new = np.random.default_rng(0).uniform(-60.0, 60.0, size=(30, 2))
    assert np.abs(_apply(H, xy_new) - _apply(Href, xy_new)).max() < 2e-4


def test_plane_homography_lr_maps_left_to_right():
    # Paper eq. 23: H_lr = H_r H_l⁻¹ on undistorted pixels, referenced to OpenCV's
    # undistortPoints (P = K) of distorted projections.
    c = canonical_opencv()
    rig = canonical_rig()
    R_plane, t_plane, _, Xw = _plane()
    ul, _ = cv2.projectPoints(Xw, np.zeros(3), np.zeros(3), c["K1"], c["D1"])
    ur, _ = cv2.projectPoints(Xw, cv2.Rodrigues(c["R"])[0], c["T"], c["K2"], c["D2"])
    ul = cv2.undistortPoints(ul, c["K1"], c["D1"], P=c["K1"], criteria=CRITERIA).reshape(-1, 2)
    ur = cv2.undistortPoints(ur, c["K2"], c["D2"], P=c["K2"], criteria=CRITERIA).reshape(-1, 2)
    H = np.asarray(rig.plane_homography_lr(R_plane, t_plane))
    assert np.abs(_apply(H, ul) - ur).max() < 1e-8
    Href, _ = cv2.findHomography(ul, ur, 0)
    assert np.abs(_apply(Href, ul) - _apply(H, ul)).max() < 2e-4


# ---------------------------------------------------------------------------- gradients
# Each input group separately, float64, forward and reverse mode, against finite differences.
_K, _DIST, _RVEC, _TVEC = random_camera_opencv(np.random.default_rng(11))
_X = np.random.default_rng(12).uniform(-150.0, 150.0, size=(3, 3))


def _proj(X=_X, intr=None, dist=_DIST, rvec=_RVEC, tvec=_TVEC):
    fx, fy, cx, cy, s = intr if intr is not None else (_K[0, 0], _K[1, 1], _K[0, 2], _K[1, 2], 0.5)
    cam = Camera(fx, fy, cx, cy, s, dist, rodrigues_to_matrix(rvec), tvec)
    return cam.project(X)


@pytest.mark.parametrize(
    "group, f, arg",
    [
        ("points", lambda X: _proj(X=X), _X),
        ("intrinsics", lambda p: _proj(intr=p), jnp.array([2500.0, 2490.0, 960.0, 540.0, 0.5])),
        ("distortion", lambda d: _proj(dist=d), jnp.asarray(_DIST)),
        ("rotation", lambda r: _proj(rvec=r), jnp.asarray(_RVEC)),
        ("translation", lambda t: _proj(tvec=t), jnp.asarray(_TVEC)),
    ],
)
def test_project_gradients(group, f, arg):
    check_grads(jax.jit(f), (jnp.asarray(arg),), order=1, modes=("fwd", "rev"))


def test_project_gradient_at_zero_rotation():
    check_grads(jax.jit(lambda r: _proj(rvec=r)), (jnp.zeros(3),), order=1, modes=("fwd", "rev"))


_XD = jnp.array([[0.31, 0.12], [-0.2, 0.25], [0.05, -0.33]])


@pytest.mark.parametrize(
    "group, f, arg",
    [
        ("points", lambda xd: undistort(_DIST, xd)[0], _XD),
        ("distortion", lambda d: undistort(d, _XD)[0], jnp.asarray(_DIST)),
        (
            "intrinsics",
            lambda p: Camera(*p, dist=_DIST).undistort_pixels(jnp.array([[1700.0, 900.0]]))[0],
            jnp.array([2500.0, 2490.0, 960.0, 540.0, 0.5]),
        ),
    ],
)
def test_undistort_gradients(group, f, arg):
    # The implicit derivative (no differentiation through the Newton loop).
    check_grads(jax.jit(f), (arg,), order=1, modes=("fwd", "rev"))


def test_undistort_second_derivatives():
    # The implicit rule is itself differentiable, so Hessians (and reverse-over-forward)
    # work although the solution comes from a while_loop, which reverse mode cannot cross.
    f = jax.jit(lambda d, xd: undistort(d, xd)[0])
    check_grads(f, (jnp.asarray(_DIST), _XD[:1]), order=2, modes=("fwd", "rev"))


# ---------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    "call, name",
    [
        (lambda cam: cam.project(np.zeros((4, 2))), "`X`"),
        (lambda cam: cam.world_to_camera(np.zeros(4)), "`X`"),
        (lambda cam: cam.undistort_pixels(np.zeros((4, 3))), "`uv`"),
        (lambda cam: cam.pixel_rays(np.zeros(3)), "`uv`"),
        (lambda cam: undistort(cam.dist, np.zeros((2, 3))), "`xd`"),
        (lambda cam: undistort(np.zeros(3), np.zeros((2, 2))), "`dist`"),
        (lambda cam: Camera.from_opencv(np.eye(2)), "`K`"),
        (lambda cam: Camera.from_opencv(np.eye(3), np.zeros(6)), "`dist`"),
        (lambda cam: Camera.from_opencv(np.eye(3), None, np.zeros(4)), "`rvec`"),
        (lambda cam: Camera(1.0, 1.0, 0.0, 0.0, t=np.zeros(2)), "`t`"),
    ],
)
def test_bad_shapes_raise_naming_the_argument(call, name):
    cam = Camera(1000.0, 1000.0, 500.0, 500.0)
    with pytest.raises(ValueError, match=name):
        call(cam)


def test_triangulate_bad_shapes():
    rig = canonical_rig()
    with pytest.raises(ValueError, match="`uv_left`"):
        rig.triangulate(np.zeros((3, 3)), np.zeros((3, 2)))
    with pytest.raises(ValueError, match="must match"):
        rig.triangulate(np.zeros((3, 2)), np.zeros((4, 2)))
