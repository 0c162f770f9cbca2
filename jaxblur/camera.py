"""Pinhole cameras with OpenCV's Brown distortion, stereo rigs and triangulation.

The projection is the paper's ``proj(A, k1, k2, p1, p2, R, t, ·)`` of eq. 16 (and eq. 21):
world point → camera frame (X_c = R X_w + t) → normalised (x, y) = (X_c/Z_c, Y_c/Z_c) →
Brown distortion in OpenCV's order (k1, k2, p1, p2, k3) → pixels through
K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]]. Pixel (u, v) = (column, row) with integer
coordinates at pixel centres, exactly as OpenCV.

Everything is a pure function of `eqx.Module` data, batched over leading axes, and
differentiable in every parameter (points, intrinsics, distortion, pose).
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

from .rotation import matrix_to_rodrigues, rodrigues_to_matrix

__all__ = [
    "Camera",
    "StereoRig",
    "distort",
    "undistort",
    "distortion_jacobian",
]


def _check_last(x, n: int, name: str):
    x = jnp.asarray(x)
    if x.ndim < 1 or x.shape[-1] != n:
        raise ValueError(f"`{name}` must have shape (..., {n}), got {tuple(x.shape)}")
    return x


def _as_dist5(dist) -> Array:
    d = jnp.asarray(dist, dtype=jnp.result_type(float)).reshape(-1)
    if d.shape[0] == 4:
        d = jnp.concatenate([d, jnp.zeros((1,), d.dtype)])
    if d.shape[0] != 5:
        raise ValueError(
            f"`dist` must hold 4 or 5 coefficients (k1, k2, p1, p2[, k3]), got {d.shape[0]}"
        )
    return d


def distort(
    dist: Float[ArrayLike, "5"], xn: Float[ArrayLike, "*batch 2"]
) -> Float[Array, "*batch 2"]:
    """Brown distortion of normalised coordinates, OpenCV's model and coefficient order.

    x' = x(1 + k1 r² + k2 r⁴ + k3 r⁶) + 2 p1 x y + p2 (r² + 2x²), and y' likewise with
    p1 (r² + 2y²) + 2 p2 x y (OpenCV, ``cv::projectPoints``).
    """
    k1, k2, p1, p2, k3 = _as_dist5(dist)
    xn = jnp.asarray(xn)
    x, y = xn[..., 0], xn[..., 1]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return jnp.stack([xd, yd], axis=-1)


def distortion_jacobian(
    dist: Float[ArrayLike, "5"], xn: Float[ArrayLike, "*batch 2"]
) -> Float[Array, "*batch 2 2"]:
    """∂ distort(x) / ∂ x, written out (used by Newton and by the implicit derivative)."""
    k1, k2, p1, p2, k3 = _as_dist5(dist)
    xn = jnp.asarray(xn)
    x, y = xn[..., 0], xn[..., 1]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    drad = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)  # d radial / d r2
    dxx = radial + 2.0 * x * x * drad + 2.0 * p1 * y + 6.0 * p2 * x
    dxy = 2.0 * x * y * drad + 2.0 * p1 * x + 2.0 * p2 * y
    dyx = 2.0 * x * y * drad + 2.0 * p1 * x + 2.0 * p2 * y
    dyy = radial + 2.0 * y * y * drad + 6.0 * p1 * y + 2.0 * p2 * x
    return jnp.stack([jnp.stack([dxx, dxy], -1), jnp.stack([dyx, dyy], -1)], -2)


def _solve2(J, r):
    """Solve the 2×2 systems J x = r batched (Cramer; J is well away from singular here)."""
    a, b, c, d = J[..., 0, 0], J[..., 0, 1], J[..., 1, 0], J[..., 1, 1]
    det = a * d - b * c
    det = jnp.where(det == 0, 1.0, det)
    return jnp.stack(
        [(d * r[..., 0] - b * r[..., 1]) / det, (a * r[..., 1] - c * r[..., 0]) / det], -1
    )


def _undistort_newton(dist, xd, max_steps: int, tol: float):
    x0 = xd

    def residual(x):
        return distort(dist, x) - xd

    def cond(state):
        k, x, err = state
        return (k < max_steps) & jnp.any(err > tol)

    def body(state):
        k, x, _ = state
        r = residual(x)
        step = _solve2(distortion_jacobian(dist, x), r)
        # A point that has already converged keeps its value: later steps would only add noise.
        done = jnp.max(jnp.abs(r), axis=-1, keepdims=True) <= tol
        x = jnp.where(done, x, x - step)
        err = jnp.max(jnp.abs(residual(x)), axis=-1)
        err = jnp.where(jnp.isfinite(err), err, 0.0)  # diverged points stop the loop; flagged below
        return k + 1, x, err

    err0 = jnp.max(jnp.abs(residual(x0)), axis=-1)
    _, x, _ = jax.lax.while_loop(cond, body, (0, x0, err0))
    r = jnp.max(jnp.abs(residual(x)), axis=-1)
    det = jnp.linalg.det(distortion_jacobian(dist, x))
    k1, k2, _, _, k3 = dist
    r2 = jnp.sum(x * x, axis=-1)
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    # Converged: the residual met the tolerance, and the solution lies on the side of the
    # fold that the camera actually images (radial factor > 0 and a positive Jacobian
    # determinant). Past the fold the polynomial has spurious preimages, e.g. k1 = −0.5
    # maps (−1.52, −1.52) onto (2, 2), a point that no real ray reaches.
    ok = jnp.isfinite(r) & (r <= tol) & (det > 0) & (radial > 0) & jnp.all(jnp.isfinite(x), axis=-1)
    return x, ok


# max_steps and tol are static configuration, not differentiable inputs.
@functools.partial(jax.custom_jvp, nondiff_argnums=(2, 3))
def _undistort(dist, xd, max_steps, tol):
    return _undistort_newton(dist, xd, max_steps, tol)


@_undistort.defjvp
def _undistort_jvp(max_steps, tol, primals, tangents):
    # Implicit function theorem on distort(dist, x) = xd:
    #   J_x dx + J_dist d(dist) = d(xd)  ⇒  dx = J_x⁻¹ (d(xd) − J_dist d(dist)).
    # Exact for the converged solution; no derivative through the Newton iterations. The
    # solution is taken from `_undistort` itself (not the Newton loop) so that second
    # derivatives go through this rule again: reverse mode cannot cross a while_loop.
    dist, xd = primals
    ddist, dxd = tangents
    x, ok = _undistort(dist, xd, max_steps, tol)
    _, jd = jax.jvp(lambda d: distort(d, x), (dist,), (ddist,))
    dx = _solve2(distortion_jacobian(dist, x), dxd - jd)
    return (x, ok), (dx, np.zeros(ok.shape, dtype=jax.dtypes.float0))


def undistort(
    dist: Float[ArrayLike, "5"],
    xd: Float[ArrayLike, "*batch 2"],
    *,
    max_steps: int = 50,
    tol: float | None = None,
) -> tuple[Float[Array, "*batch 2"], Bool[Array, "*batch"]]:
    """Invert `distort`: normalised undistorted coordinates of distorted ones.

    Newton's method from x = x_d, stopping when every point's residual
    |distort(x) − x_d|∞ ≤ tol (default: 1e-14 in float64, 1e-6 in float32). Returns the
    solution and, per point, whether it converged to a point where the distortion is
    locally invertible. Differentiated implicitly (exact at the solution). A point that
    did not converge is flagged, never passed off: its value is whatever Newton reached.
    """
    dist = _as_dist5(dist)
    xd = _check_last(xd, 2, "xd").astype(dist.dtype)
    if tol is None:
        tol = 1e-14 if xd.dtype == jnp.float64 else 1e-6
    shape = xd.shape
    x, ok = _undistort(dist, xd.reshape(-1, 2), int(max_steps), float(tol))
    return x.reshape(shape), ok.reshape(shape[:-1])


class Camera(eqx.Module):
    """A calibrated camera: intrinsics, distortion and world → camera pose.

    X_cam = R · X_world + t (OpenCV's rvec/tvec convention). Units: pixels for the
    intrinsics, mm for t.
    """

    fx: Float[Array, ""]
    fy: Float[Array, ""]
    cx: Float[Array, ""]
    cy: Float[Array, ""]
    skew: Float[Array, ""]
    dist: Float[Array, "5"]
    R: Float[Array, "3 3"]
    t: Float[Array, "3"]

    def __init__(self, fx, fy, cx, cy, skew=0.0, dist=None, R=None, t=None):
        f = jnp.result_type(float)
        self.fx = jnp.asarray(fx, f)
        self.fy = jnp.asarray(fy, f)
        self.cx = jnp.asarray(cx, f)
        self.cy = jnp.asarray(cy, f)
        self.skew = jnp.asarray(skew, f)
        self.dist = jnp.zeros(5, f) if dist is None else _as_dist5(dist)
        self.R = jnp.eye(3, dtype=f) if R is None else jnp.asarray(R, f)
        self.t = jnp.zeros(3, f) if t is None else jnp.asarray(t, f).reshape(-1)
        if self.t.shape != (3,):
            raise ValueError(f"`t` must have 3 entries, got shape {jnp.shape(t)}")
        if self.R.shape != (3, 3):
            raise ValueError(f"`R` must be a 3×3 rotation matrix, got shape {self.R.shape}")

    # ------------------------------------------------------------------ OpenCV interop
    @classmethod
    def from_opencv(cls, K, dist=None, rvec=None, tvec=None) -> Camera:
        """From OpenCV's K (3×3), distortion (4 or 5 coefficients) and optional rvec/tvec.

        rvec may be a Rodrigues vector (3,) or a rotation matrix (3, 3).
        """
        K = np.asarray(K, dtype=float)
        if K.shape != (3, 3):
            raise ValueError(f"`K` must be 3×3, got shape {K.shape}")
        if not np.all(np.isfinite(K)):
            raise ValueError("`K` has a non-finite entry")
        if dist is None:
            dist = np.zeros(5)
        dist = np.asarray(dist, dtype=float).reshape(-1)
        if dist.shape[0] not in (4, 5):
            raise ValueError(
                f"`dist` must hold 4 or 5 coefficients (k1, k2, p1, p2[, k3]), got {dist.shape[0]}"
            )
        R = None
        if rvec is not None:
            rv = np.asarray(rvec, dtype=float)
            if rv.shape == (3, 3):
                R = rv
            elif rv.size == 3:
                R = rodrigues_to_matrix(jnp.asarray(rv.reshape(3)))
            else:
                raise ValueError(
                    f"`rvec` must be a Rodrigues vector (3,) or a 3×3 matrix, got {rv.shape}"
                )
        if tvec is not None:
            tvec = np.asarray(tvec, dtype=float)
            if tvec.size != 3:
                raise ValueError(f"`tvec` must have 3 entries, got shape {tvec.shape}")
        return cls(K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1], dist, R, tvec)

    @property
    def K(self) -> Float[Array, "3 3"]:
        z, o = jnp.zeros_like(self.fx), jnp.ones_like(self.fx)
        return jnp.stack(
            [
                jnp.stack([self.fx, self.skew, self.cx]),
                jnp.stack([z, self.fy, self.cy]),
                jnp.stack([z, z, o]),
            ]
        )

    @property
    def rvec(self) -> Float[Array, "3"]:
        return matrix_to_rodrigues(self.R)

    @property
    def center(self) -> Float[Array, "3"]:
        """The optical centre in the world frame, C = −Rᵀ t."""
        return -self.R.T @ self.t

    def to_opencv(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(K, dist(5), rvec(3), tvec(3)) as NumPy float64 arrays for OpenCV calls."""
        return (
            np.asarray(self.K, float),
            np.asarray(self.dist, float),
            np.asarray(self.rvec, float),
            np.asarray(self.t, float),
        )

    # ------------------------------------------------------------------ geometry
    def world_to_camera(self, X: Float[ArrayLike, "*batch 3"]) -> Float[Array, "*batch 3"]:
        X = _check_last(X, 3, "X")
        return X @ self.R.T + self.t

    def normalized_to_pixel(self, xd: Float[ArrayLike, "*batch 2"]) -> Float[Array, "*batch 2"]:
        """Distorted normalised coordinates → pixels through K."""
        xd = jnp.asarray(xd)
        u = self.fx * xd[..., 0] + self.skew * xd[..., 1] + self.cx
        v = self.fy * xd[..., 1] + self.cy
        return jnp.stack([u, v], axis=-1)

    def pixel_to_normalized_distorted(
        self, uv: Float[ArrayLike, "*batch 2"]
    ) -> Float[Array, "*batch 2"]:
        """Pixels → distorted normalised coordinates through K⁻¹."""
        uv = _check_last(uv, 2, "uv")
        y = (uv[..., 1] - self.cy) / self.fy
        x = (uv[..., 0] - self.cx - self.skew * y) / self.fx
        return jnp.stack([x, y], axis=-1)

    def project(self, X: Float[ArrayLike, "*batch 3"]) -> Float[Array, "*batch 2"]:
        """World points (mm) → distorted pixels: the paper's proj(·) of eqs. 16 and 21.

        Equal to ``cv2.projectPoints(X, rvec, tvec, K, dist)``. Points at or behind the
        camera plane (Z_c ≤ 0) give non-finite or meaningless pixels, as in OpenCV; use
        `depth` to mask them.
        """
        Xc = self.world_to_camera(X)
        xn = Xc[..., :2] / Xc[..., 2:3]
        return self.normalized_to_pixel(distort(self.dist, xn))

    def depth(self, X: Float[ArrayLike, "*batch 3"]) -> Float[Array, "*batch"]:
        """Z in the camera frame (mm): positive in front of the camera."""
        return self.world_to_camera(X)[..., 2]

    def dot_radius_px(
        self, radius_mm: float | Float[ArrayLike, ""], X: Float[ArrayLike, "*batch 3"]
    ) -> Float[Array, "*batch"]:
        """The image radius (px) of a dot of `radius_mm` at X facing this camera:
        f · radius / depth, with f = √(fx · fy) (a dot seen θ from face on shrinks by cos θ
        across its tilt axis only)."""
        return jnp.sqrt(self.fx * self.fy) * radius_mm / self.depth(X)

    def undistort_pixels(
        self, uv: Float[ArrayLike, "*batch 2"], **kwargs
    ) -> tuple[Float[Array, "*batch 2"], Bool[Array, "*batch"]]:
        """Distorted pixels → undistorted normalised coordinates, with convergence flags.

        The equivalent of ``cv2.undistortPoints(uv, K, dist)`` (iterated to tolerance).
        """
        return undistort(self.dist, self.pixel_to_normalized_distorted(uv), **kwargs)

    def pixel_rays(
        self, uv: Float[ArrayLike, "*batch 2"], **kwargs
    ) -> tuple[Float[Array, "3"], Float[Array, "*batch 3"], Bool[Array, "*batch"]]:
        """Each pixel's viewing ray in the world frame: (origin C, direction, converged).

        The direction is Rᵀ (x, y, 1) with (x, y) the undistorted normalised coordinates,
        not normalised to unit length (its camera-frame z component is 1). Rays do not
        depend on the target's pose: compute them once per crop, outside any fit loop.
        """
        xn, ok = self.undistort_pixels(uv, **kwargs)
        d_cam = jnp.concatenate([xn, jnp.ones_like(xn[..., :1])], axis=-1)
        return self.center, d_cam @ self.R, ok

    def plane_homography(
        self, R_plane: Float[ArrayLike, "3 3"], t_plane: Float[ArrayLike, "3"]
    ) -> Float[Array, "3 3"]:
        """H mapping plane points (X, Y, 1) to *undistorted* pixels (paper eq. 22).

        The plane is Z = 0 of a frame placed in the world by X_w = R_plane · X_p + t_plane.
        H = K [r1 r2 t'] with [r1 r2 r3] = R · R_plane, t' = R · t_plane + t.
        """
        Rp = jnp.asarray(R_plane)
        tp = jnp.asarray(t_plane)
        M = self.R @ Rp
        tt = self.R @ tp + self.t
        return self.K @ jnp.stack([M[:, 0], M[:, 1], tt], axis=-1)


class StereoRig(eqx.Module):
    """Two cameras in one world frame (by default the left camera's frame).

    As ``cv2.stereoCalibrate`` returns it: X_right = R · X_left + T.
    """

    left: Camera
    right: Camera
    image_size: tuple[int, int] | None = eqx.field(static=True, default=None)

    @classmethod
    def from_opencv(cls, K1, D1, K2, D2, R, T, image_size=None) -> StereoRig:
        """The rig of ``cv2.stereoCalibrate``'s outputs; the world frame is the left camera's.

        R may be a 3×3 matrix or a Rodrigues vector; image_size is (width, height).
        """
        R = np.asarray(R, dtype=float)
        T = np.asarray(T, dtype=float).reshape(-1)
        if T.shape != (3,):
            raise ValueError(f"`T` must have 3 entries, got {T.shape[0]}")
        left = Camera.from_opencv(K1, D1)
        right = Camera.from_opencv(K2, D2, rvec=R, tvec=T)
        size = None if image_size is None else (int(image_size[0]), int(image_size[1]))
        return cls(left, right, size)

    @property
    def cameras(self) -> tuple[Camera, Camera]:
        return (self.left, self.right)

    def relative_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """(R, T) with X_right_cam = R · X_left_cam + T, as NumPy float64 arrays: the
        ``cv2.stereoCalibrate`` pair of `from_opencv`, whatever the rig's world frame."""
        Rl, tl = np.asarray(self.left.R, float), np.asarray(self.left.t, float)
        Rr, tr = np.asarray(self.right.R, float), np.asarray(self.right.t, float)
        R = Rr @ Rl.T
        return R, tr - R @ tl

    def project(
        self, X: Float[ArrayLike, "*batch 3"]
    ) -> tuple[Float[Array, "*batch 2"], Float[Array, "*batch 2"]]:
        return self.left.project(X), self.right.project(X)

    def plane_homography_lr(
        self, R_plane: Float[ArrayLike, "3 3"], t_plane: Float[ArrayLike, "3"]
    ) -> Float[Array, "3 3"]:
        """H_lr = H_r · H_l⁻¹ (paper eq. 23): undistorted left pixels → undistorted right
        pixels through the plane X_w = R_plane X_p + t_plane, Z_p = 0."""
        Hl = self.left.plane_homography(R_plane, t_plane)
        Hr = self.right.plane_homography(R_plane, t_plane)
        return Hr @ jnp.linalg.inv(Hl)

    def triangulate(
        self,
        uv_left: Float[ArrayLike, "*batch 2"],
        uv_right: Float[ArrayLike, "*batch 2"],
        *,
        refine_steps: int = 5,
    ) -> Float[Array, "*batch 3"]:
        """World points (mm) from distorted pixel pairs.

        Linear (DLT) triangulation on the undistorted rays, as ``cv2.triangulatePoints`` on
        undistorted points, then Gauss–Newton steps on the reprojection error in both
        images (through the full distortion model). Exact for noise-free points. A pair
        in which either pixel cannot be undistorted (see `undistort`) gives NaN.
        """
        uv_left = _check_last(uv_left, 2, "uv_left")
        uv_right = _check_last(uv_right, 2, "uv_right")
        if uv_left.shape != uv_right.shape:
            raise ValueError(
                f"`uv_left` {tuple(uv_left.shape)} and `uv_right` {tuple(uv_right.shape)} "
                "must match"
            )
        shape = uv_left.shape[:-1]
        ul = uv_left.reshape(-1, 2)
        ur = uv_right.reshape(-1, 2)
        xl, ok_l = self.left.undistort_pixels(ul)
        xr, ok_r = self.right.undistort_pixels(ur)
        P1 = jnp.concatenate([self.left.R, self.left.t[:, None]], axis=1)
        P2 = jnp.concatenate([self.right.R, self.right.t[:, None]], axis=1)

        def dlt(a, b):
            A = jnp.stack(
                [
                    a[0] * P1[2] - P1[0],
                    a[1] * P1[2] - P1[1],
                    b[0] * P2[2] - P2[0],
                    b[1] * P2[2] - P2[1],
                ]
            )
            # Scale rows to unit norm: the smallest right singular vector is then the
            # algebraic least-squares point with all four equations weighted alike.
            A = A / jnp.linalg.norm(A, axis=1, keepdims=True)
            _, _, Vt = jnp.linalg.svd(A)
            h = Vt[-1]
            return h[:3] / h[3]

        X = jax.vmap(dlt)(xl, xr)

        def reproj(Xi, a, b):
            return jnp.concatenate([self.left.project(Xi) - a, self.right.project(Xi) - b])

        def gn(Xi, a, b):
            def step(X_, _):
                r = reproj(X_, a, b)
                J = jax.jacfwd(reproj)(X_, a, b)
                dx = jnp.linalg.solve(J.T @ J, J.T @ r)
                return X_ - dx, None

            Xo, _ = jax.lax.scan(step, Xi, None, length=refine_steps)
            return Xo

        X = jax.vmap(gn)(X, ul, ur)
        # A pixel whose ray could not be recovered (beyond the distortion fold) has no
        # meaningful point: NaN, never a plausible-looking number.
        X = jnp.where((ok_l & ok_r)[:, None], X, jnp.nan)
        return X.reshape(*shape, 3)
