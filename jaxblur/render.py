"""The SMP motion-blur renderer (paper eqs. 16–20) and the PMP baseline (eqs. 12–15).

One sharp image of the dot at moment i is the paper's g(A, k1, k2, p1, p2, R, t, r_i, D_i)
(eq. 18): every pixel's viewing ray (computed once per crop by `make_crop`, through the
camera's iterative undistortion) meets the target plane, and the pixel's value comes from
the signed distance of the hit point to the dot's edge (eq. 17, C(X, Y, 0)), converted to
pixel units with the exact local footprint of the pixel on the plane. The coverage of a
square pixel by a straight edge at that distance and orientation is computed in closed
form (the CDF of a trapezoid), so the image is anti-aliased by the pixel's true footprint
and is smooth in the pose — no fixed blur.

The blurred image is the average of those images (eq. 19–20). The exposure is integrated
between moments: each moment stands for the interval [t_i − 1/2N, t_i + 1/2N], sampled at
`substeps` sub-times on the piecewise-linear path through the moments' poses, so a
continuous exposure is modelled without the ghosting of N discrete images.

The per-moment structure (each sub-sample's image depends on its own pose only) is exposed
twice: `sample_jacobian` gives the 6-column blocks, and `mean_coverage` carries a
`jax.custom_jvp` that uses them, so that `jax.jacfwd` of anything built on it (the fit's
residuals) costs one vmapped block Jacobian instead of one render per parameter.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

from .camera import Camera
from .rotation import euler_to_matrix

__all__ = [
    "DotTarget",
    "Photometry",
    "Crop",
    "make_crop",
    "moment_times",
    "sample_matrix",
    "substep_poses",
    "intersect_plane",
    "sharp_coverage",
    "mean_coverage",
    "sample_jacobian",
    "sharp_image",
    "blurred_image",
    "render_smp",
    "pmp_image",
    "pixel_coverage",
]


class DotTarget(eqx.Module):
    """A circular dot of radius `radius_mm` in its own plane Z = 0, centred at the origin.

    polarity "bright": the dot is brighter than the background (contrast > 0 in
    `Photometry`); "dark": darker. The renderer itself only computes the coverage; the
    polarity tells `Photometry.default` which sign the contrast takes.
    """

    radius_mm: Float[Array, ""]
    polarity: str = eqx.field(static=True, default="bright")

    def __init__(self, radius_mm, polarity: str = "bright"):
        if polarity not in ("bright", "dark"):
            raise ValueError(f"`DotTarget(polarity={polarity!r})` must be 'bright' or 'dark'")
        if isinstance(radius_mm, (int, float)) and not radius_mm > 0:
            raise ValueError(f"`DotTarget(radius_mm={radius_mm})` must be positive")
        self.radius_mm = jnp.asarray(radius_mm, dtype=jnp.result_type(float))
        self.polarity = polarity

    def signed_distance(self, xy: Float[Array, "*batch 2"]) -> Float[Array, "*batch"]:
        """Distance (mm) from the dot's edge, negative inside: C(X, Y, 0) of eq. 17."""
        rho2 = jnp.sum(xy * xy, axis=-1)
        # NaN-safe shim: the gradient of sqrt at the dot's centre is never needed.
        safe = jnp.where(rho2 > 0, rho2, 1.0)
        return jnp.where(rho2 > 0, jnp.sqrt(safe), 0.0) - self.radius_mm


class Photometry(eqx.Module):
    """Per-camera gray levels: image = background + contrast · (PSF ⊛ coverage).

    psf_sigma_px is the standard deviation (pixels) of an optional Gaussian optical blur,
    applied to the averaged coverage (it is linear, so the order does not matter).
    """

    background: Float[Array, ""]
    contrast: Float[Array, ""]
    psf_sigma_px: Float[Array, ""]

    def __init__(self, background, contrast, psf_sigma_px=0.0):
        f = jnp.result_type(float)
        self.background = jnp.asarray(background, f)
        self.contrast = jnp.asarray(contrast, f)
        self.psf_sigma_px = jnp.asarray(psf_sigma_px, f)

    def apply(self, coverage: Float[Array, "H W"], psf_radius: int = 0) -> Float[Array, "H W"]:
        if psf_radius > 0:
            coverage = _gaussian_blur(coverage, self.psf_sigma_px, psf_radius)
        return self.background + self.contrast * coverage


def _gaussian_blur(img, sigma, radius: int):
    """Separable Gaussian with zero padding (coverage is 0 outside the crop by design)."""
    x = jnp.arange(-radius, radius + 1, dtype=img.dtype)
    # sigma = 0 gives the identity (a Kronecker delta), without dividing by zero.
    w = jnp.exp(-(x * x) / (2.0 * sigma * sigma + 1e-12))
    w = w / jnp.sum(w)
    img = jax.vmap(lambda row: jnp.convolve(row, w, mode="same"))(img)
    return jax.vmap(lambda col: jnp.convolve(col, w, mode="same"), in_axes=1, out_axes=1)(img)


class Crop(eqx.Module):
    """The viewing rays of a rectangle of pixels of one camera, computed once.

    dirs[h, w, s] is the world-frame direction of sub-sample s of pixel (u0 + w, v0 + h);
    du, dv its derivatives with respect to the pixel coordinates u and v (they give the
    footprint of a pixel on the target plane, for exact anti-aliasing); origin the camera
    centre. ok is False where the camera's undistortion did not converge: those pixels
    render as background.
    """

    origin: Float[Array, "3"]
    dirs: Float[Array, "H W S 3"]
    du: Float[Array, "H W S 3"]
    dv: Float[Array, "H W S 3"]
    ok: Bool[Array, "H W S"]
    u0: int = eqx.field(static=True)
    v0: int = eqx.field(static=True)
    supersample: int = eqx.field(static=True)

    @property
    def shape(self) -> tuple[int, int]:
        return self.dirs.shape[0], self.dirs.shape[1]

    def pixel_centres(self) -> Float[Array, "H W 2"]:
        h, w = self.shape
        vv, uu = jnp.meshgrid(
            jnp.arange(h, dtype=self.dirs.dtype),
            jnp.arange(w, dtype=self.dirs.dtype),
            indexing="ij",
        )
        return jnp.stack([uu + self.u0, vv + self.v0], axis=-1)


def make_crop(
    camera: Camera, u0: int, v0: int, width: int, height: int, *, supersample: int = 1
) -> Crop:
    """Rays of the pixels u0 ≤ u < u0 + width, v0 ≤ v < v0 + height of `camera`.

    With `supersample` = s, each pixel is sampled on an s × s grid of sub-pixel points
    (centred on the pixel), each with a footprint of 1/s pixel.
    """
    width, height, supersample = int(width), int(height), int(supersample)
    if width <= 0 or height <= 0:
        raise ValueError(
            f"`make_crop` needs a crop of positive size, got width={width}, height={height}"
        )
    if supersample < 1:
        raise ValueError(f"`make_crop(supersample={supersample})` must be ≥ 1")
    dtype = camera.fx.dtype
    offs = (jnp.arange(supersample, dtype=dtype) + 0.5) / supersample - 0.5
    ou, ov = jnp.meshgrid(offs, offs, indexing="xy")
    sub = jnp.stack([ou.ravel(), ov.ravel()], axis=-1)  # (S, 2)
    vv, uu = jnp.meshgrid(
        jnp.arange(height, dtype=dtype) + v0, jnp.arange(width, dtype=dtype) + u0, indexing="ij"
    )
    uv = jnp.stack([uu, vv], axis=-1)[:, :, None, :] + sub  # (H, W, S, 2)

    def ray(uv_):
        _, d, ok = camera.pixel_rays(uv_)
        return d, ok

    flat = uv.reshape(-1, 2)
    d, ok = ray(flat)
    # Exact derivatives of the ray with respect to the pixel coordinates (forward mode
    # through the implicit undistortion): they set each pixel's footprint on the plane.
    scale = 1.0 / supersample
    du = jax.jvp(
        lambda x: ray(x)[0],
        (flat,),
        (jnp.tile(jnp.array([scale, 0.0], dtype), (flat.shape[0], 1)),),
    )[1]
    dv = jax.jvp(
        lambda x: ray(x)[0],
        (flat,),
        (jnp.tile(jnp.array([0.0, scale], dtype), (flat.shape[0], 1)),),
    )[1]
    shp = (height, width, supersample * supersample)
    return Crop(
        origin=camera.center,
        dirs=d.reshape(*shp, 3),
        du=du.reshape(*shp, 3),
        dv=dv.reshape(*shp, 3),
        ok=ok.reshape(shp),
        u0=int(u0),
        v0=int(v0),
        supersample=supersample,
    )


def moment_times(moments: int) -> np.ndarray:
    """t_i = (i − ½)/N, i = 1..N: the moments as fractions of the exposure."""
    return (np.arange(moments) + 0.5) / moments


def sample_matrix(moments: int, substeps: int) -> np.ndarray:
    """W (N·S, N): sub-sample poses = W @ moment poses (exposure integration).

    Moment i stands for [t_i − 1/2N, t_i + 1/2N]; its S sub-times are spread evenly in
    it, and the pose at a sub-time is linear between the two nearest moments
    (extrapolated linearly beyond the first and last).
    """
    n, s = int(moments), int(substeps)
    if n < 1 or s < 1:
        raise ValueError(f"`sample_matrix` needs moments ≥ 1 and substeps ≥ 1, got {n}, {s}")
    W = np.zeros((n * s, n))
    for i in range(n):
        for j in range(s):
            x = i + (j + 0.5) / s - 0.5  # fractional moment index
            if n == 1:
                W[i * s + j, 0] = 1.0
                continue
            k = int(np.clip(np.floor(x), 0, n - 2))
            a = x - k
            W[i * s + j, k] += 1.0 - a
            W[i * s + j, k + 1] += a
    return W


def substep_poses(
    r: Float[ArrayLike, "N 3"], D: Float[ArrayLike, "N 3"], substeps: int
) -> tuple[Float[Array, "M 3"], Float[Array, "M 3"]]:
    """The N·S sub-sample poses of the exposure integration (see `sample_matrix`)."""
    r = jnp.asarray(r)
    D = jnp.asarray(D)
    W = jnp.asarray(sample_matrix(r.shape[0], substeps), dtype=r.dtype)
    return W @ r, W @ D


def intersect_plane(crop: Crop, r: Float[ArrayLike, "3"], D: Float[ArrayLike, "3"]):
    """Where each ray of `crop` meets the target plane at pose (r, D), in target mm.

    Returns (p, p_u, p_v, valid): the hit point (X, Y) on the plane (…, 2), its
    derivatives with respect to the pixel coordinates, and whether the ray meets the
    plane in front of the camera (rays parallel to the plane or hitting it behind the
    camera are invalid, with finite placeholder values so gradients stay finite).
    """
    Rm = euler_to_matrix(jnp.asarray(r))
    o = Rm.T @ (crop.origin - jnp.asarray(D))  # camera centre in the target frame
    d = crop.dirs @ Rm  # Rᵀ d for every ray
    du = crop.du @ Rm
    dv = crop.dv @ Rm
    dz = d[..., 2]
    good_dz = jnp.abs(dz) > 1e-9
    dz_safe = jnp.where(good_dz, dz, 1.0)
    s = -o[2] / dz_safe
    valid = good_dz & (s > 0) & crop.ok
    s = jnp.where(valid, s, 0.0)
    p = o[:2] + s[..., None] * d[..., :2]
    # p(d) = o − o_z d / d_z  ⇒  dp = s (dd − d · dd_z / d_z)
    p_u = s[..., None] * (du[..., :2] - d[..., :2] * (du[..., 2] / dz_safe)[..., None])
    p_v = s[..., None] * (dv[..., :2] - d[..., :2] * (dv[..., 2] / dz_safe)[..., None])
    return p, p_u, p_v, valid


def pixel_coverage(dist_px, a, b):
    """Fraction of a unit square pixel inside a straight edge.

    dist_px: signed distance (pixels) from the pixel centre to the edge, negative inside;
    (a, b): |components| of the edge normal in pixel axes (a² + b² = 1). The covered
    fraction is P(a·U1 + b·U2 < −dist_px) for U1, U2 ~ U(−½, ½): the CDF of a trapezoid,
    piecewise quadratic, exact for a straight edge.
    """
    hi = jnp.maximum(a, b)
    lo = jnp.maximum(jnp.minimum(a, b), 1e-3)  # → the linear ramp of an axis-aligned edge
    x = -dist_px
    h1 = 0.5 * (hi + lo)
    h2 = 0.5 * (hi - lo)

    def q(z):
        z = jnp.maximum(z, 0.0)
        return 0.5 * z * z

    f = (q(x + h1) - q(x + h2) - q(x - h2) + q(x - h1)) / (hi * lo)
    return jnp.clip(f, 0.0, 1.0)


def sharp_coverage(
    crop: Crop,
    target: DotTarget,
    r: Float[ArrayLike, "3"],
    D: Float[ArrayLike, "3"],
    *,
    edge: str = "box",
) -> Float[Array, "H W"]:
    """Coverage of each pixel by the dot at one pose: g of eq. 18 before photometry.

    edge="box": exact area coverage of each (sub-)pixel by the locally straight edge
    (smooth in the pose; the default). edge="hard": 1 inside, 0 outside at each sample
    point (for high-fidelity ground truth with many supersamples).
    """
    p, p_u, p_v, valid = intersect_plane(crop, r, D)
    sd = target.signed_distance(p)
    if edge == "hard":
        cov = jnp.where(valid & (sd < 0), 1.0, 0.0)
    elif edge == "box":
        rho2 = jnp.sum(p * p, axis=-1)
        rho = jnp.sqrt(jnp.where(rho2 > 0, rho2, 1.0))
        n = p / rho[..., None]
        gu = jnp.sum(n * p_u, axis=-1)  # ∂ sd / ∂ u (mm per pixel)
        gv = jnp.sum(n * p_v, axis=-1)
        g2 = gu * gu + gv * gv
        g = jnp.sqrt(jnp.where(g2 > 0, g2, 1.0))
        dist_px = sd / g
        cov = pixel_coverage(dist_px, jnp.abs(gu) / g, jnp.abs(gv) / g)
        cov = jnp.where(valid & (g2 > 0), cov, 0.0)
    else:
        raise ValueError(f"`edge={edge!r}` must be 'box' or 'hard'")
    return jnp.mean(cov, axis=-1)


def _coverage_samples(crop, target, r_sub, D_sub, edge):
    return jax.vmap(lambda r, D: sharp_coverage(crop, target, r, D, edge=edge))(r_sub, D_sub)


def sample_jacobian(
    crop: Crop, target: DotTarget, r_sub: Float[Array, "M 3"], D_sub: Float[Array, "M 3"]
) -> tuple[Float[Array, "M H W"], Float[Array, "M H W 6"]]:
    """Each sub-sample's coverage and its 6-column Jacobian block ∂cov/∂(r, D).

    Sub-sample k's image depends on its own pose only, so the Jacobian of the mean image
    is these blocks side by side (divided by M): 6 forward-mode tangents per pose, vmapped,
    instead of one render per parameter.
    """

    def one(r, D):
        f = lambda x: sharp_coverage(crop, target, x[:3], x[3:])  # noqa: E731
        x = jnp.concatenate([r, D])
        cov, jvp = jax.vmap(lambda v: jax.jvp(f, (x,), (v,)), out_axes=(None, -1))(
            jnp.eye(6, dtype=x.dtype)
        )
        return cov, jvp

    return jax.vmap(one)(r_sub, D_sub)


@jax.custom_jvp
def _mean_coverage_fast(crop, target, r_sub, D_sub):
    return jnp.mean(_coverage_samples(crop, target, r_sub, D_sub, "box"), axis=0)


def _mean_coverage_fast_jvp(primals, tangents):
    crop, target, r_sub, D_sub = primals
    dcrop, dtarget, dr, dD = tangents
    cov, blocks = sample_jacobian(crop, target, r_sub, D_sub)
    m = r_sub.shape[0]
    dpose = jnp.concatenate([dr, dD], axis=-1)  # (M, 6)
    out = jnp.mean(cov, axis=0)
    tangent = jnp.einsum("mhwk,mk->hw", blocks, dpose) / m
    # The camera and target enter through the plain forward-mode rule; with
    # symbolic_zeros their (usual) zero tangents cost nothing.
    if not all(
        isinstance(t, jax.custom_derivatives.SymbolicZero)
        for t in jax.tree.leaves(
            (dcrop, dtarget), is_leaf=lambda x: isinstance(x, jax.custom_derivatives.SymbolicZero)
        )
    ):
        inst = lambda t, p: (
            jnp.zeros_like(p) if isinstance(t, jax.custom_derivatives.SymbolicZero) else t
        )  # noqa: E731
        leaf = lambda x: isinstance(x, jax.custom_derivatives.SymbolicZero)  # noqa: E731
        dcrop_i = jax.tree.map(inst, dcrop, crop, is_leaf=leaf)
        dtarget_i = jax.tree.map(inst, dtarget, target, is_leaf=leaf)
        _, t2 = jax.jvp(
            lambda c, tg: jnp.mean(_coverage_samples(c, tg, r_sub, D_sub, "box"), axis=0),
            (crop, target),
            (dcrop_i, dtarget_i),
        )
        tangent = tangent + t2
    return out, tangent


_mean_coverage_fast.defjvp(_mean_coverage_fast_jvp, symbolic_zeros=True)


def mean_coverage(
    crop: Crop,
    target: DotTarget,
    r_sub: Float[ArrayLike, "M 3"],
    D_sub: Float[ArrayLike, "M 3"],
    *,
    edge: str = "box",
) -> Float[Array, "H W"]:
    """Mean coverage over the sub-sample poses: eq. 19 before photometry.

    With edge="box" the derivative with respect to the poses is assembled from the
    per-sample blocks of `sample_jacobian` (a `jax.custom_jvp`); it equals plain
    forward/reverse-mode AD to rounding.
    """
    r_sub = jnp.asarray(r_sub)
    D_sub = jnp.asarray(D_sub)
    if edge == "box":
        return _mean_coverage_fast(crop, target, r_sub, D_sub)
    return jnp.mean(_coverage_samples(crop, target, r_sub, D_sub, edge), axis=0)


def sharp_image(
    crop: Crop,
    target: DotTarget,
    photometry: Photometry,
    r: Float[ArrayLike, "3"],
    D: Float[ArrayLike, "3"],
    *,
    psf_radius: int = 0,
) -> Float[Array, "H W"]:
    """I_i = g(A, k1, k2, p1, p2, R, t, r_i, D_i), eq. 18, in gray levels."""
    return photometry.apply(sharp_coverage(crop, target, r, D), psf_radius)


def blurred_image(
    crop: Crop,
    target: DotTarget,
    photometry: Photometry,
    r_sub: Float[ArrayLike, "M 3"],
    D_sub: Float[ArrayLike, "M 3"],
    *,
    psf_radius: int = 0,
    edge: str = "box",
) -> Float[Array, "H W"]:
    """B = 1/M Σ_k g(…, r_k, D_k) over given (sub-sample) poses: eqs. 19–20."""
    return photometry.apply(mean_coverage(crop, target, r_sub, D_sub, edge=edge), psf_radius)


def render_smp(
    crop: Crop,
    target: DotTarget,
    photometry: Photometry,
    r: Float[ArrayLike, "N 3"],
    D: Float[ArrayLike, "N 3"],
    *,
    substeps: int = 4,
    psf_radius: int = 0,
    edge: str = "box",
) -> Float[Array, "H W"]:
    """The SMP blurred image of eq. 20 from the N moments' poses, with the exposure
    integrated between moments (`substeps` sub-samples per moment)."""
    r_sub, D_sub = substep_poses(r, D, substeps)
    return blurred_image(crop, target, photometry, r_sub, D_sub, psf_radius=psf_radius, edge=edge)


def substeps_for(blur_px_per_moment: float, max_step_px: float = 0.5) -> int:
    """Sub-samples per moment so that the dot moves ≤ `max_step_px` between samples,
    rounded up to a power of two (few distinct values, so few recompilations)."""
    need = max(1.0, float(blur_px_per_moment) / max_step_px)
    return int(2 ** math.ceil(math.log2(need)))


def _bilinear(img, uv):
    """Sample img (H, W) at fractional (u, v) = (column, row); 0 outside."""
    h, w = img.shape
    u, v = uv[..., 0], uv[..., 1]
    u0 = jnp.floor(u)
    v0 = jnp.floor(v)
    a = u - u0
    b = v - v0
    out = 0.0
    for du_, dv_, wgt in (
        (0, 0, (1 - a) * (1 - b)),
        (1, 0, a * (1 - b)),
        (0, 1, (1 - a) * b),
        (1, 1, a * b),
    ):
        uu = (u0 + du_).astype(int)
        vv = (v0 + dv_).astype(int)
        inside = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
        val = img[jnp.clip(vv, 0, h - 1), jnp.clip(uu, 0, w - 1)]
        out = out + jnp.where(inside, val, 0.0) * wgt
    return out


def pmp_image(
    crop: Crop,
    camera: Camera,
    target: DotTarget,
    photometry: Photometry,
    r: Float[ArrayLike, "N 3"],
    D: Float[ArrayLike, "N 3"],
    *,
    reference: int | None = None,
) -> Float[Array, "H W"]:
    """The traditional PMP model (eqs. 12–15): B(x) = 1/N Σ_i I_0(H_i x).

    I_0 is the sharp image at the reference moment (default the middle one), rendered by
    the same g; H_i is the plane-induced homography (eq. 22–23) from moment i's image to
    the reference image, applied directly to the (distorted) pixel coordinates, as the
    PMP model does: it ignores lens distortion, which is where it differs from SMP.
    """
    r = jnp.asarray(r)
    D = jnp.asarray(D)
    n = r.shape[0]
    ref = n // 2 if reference is None else int(reference)
    cov0 = sharp_coverage(crop, target, r[ref], D[ref])
    H_ref = camera.plane_homography(euler_to_matrix(r[ref]), D[ref])
    uv = crop.pixel_centres()
    uvh = jnp.concatenate([uv, jnp.ones_like(uv[..., :1])], axis=-1)

    def warp(ri, Di):
        Hi = camera.plane_homography(euler_to_matrix(ri), Di)
        H = H_ref @ jnp.linalg.inv(Hi)  # moment i's pixels → reference pixels
        x = uvh @ H.T
        x = x[..., :2] / x[..., 2:3]
        local = x - jnp.array([crop.u0, crop.v0], dtype=x.dtype)
        return _bilinear(cov0, local)

    cov = jnp.mean(jax.vmap(warp)(r, D), axis=0)
    return photometry.apply(cov)
