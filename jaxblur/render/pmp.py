"""The traditional PMP blur model (paper eqs. 12–15), the baseline SMP is compared with.

One sharp image at a reference moment, warped by the plane-induced homographies of the
other moments and averaged: it ignores lens distortion, which is where it differs from
the SMP renderer (`smp`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ..camera import Camera
from ..rotation import euler_to_matrix
from .coverage import sharp_coverage
from .rays import RayGrid
from .target import DotTarget, Photometry

__all__ = ["pmp_coordinates", "pmp_image"]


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


def pmp_coordinates(
    grid: RayGrid,
    camera: Camera,
    r: Float[ArrayLike, "N 3"],
    D: Float[ArrayLike, "N 3"],
    *,
    reference: int | None = None,
) -> tuple[int, Float[Array, "N H W 2"]]:
    """Where the PMP model (eqs. 12–15) reads the reference image for each moment and pixel.

    Returns the reference moment (default the middle one) and, for moment i, the crop's
    pixel centres mapped by H_ref · H_i⁻¹, the plane-induced homographies (eq. 22–23)
    between moment i's image and the reference image, applied directly to the (distorted)
    pixel coordinates as the PMP model does; as (column, row) from the crop's corner.
    """
    r = jnp.asarray(r)
    D = jnp.asarray(D)
    n = r.shape[0]
    ref = n // 2 if reference is None else int(reference)
    H_ref = camera.plane_homography(euler_to_matrix(r[ref]), D[ref])
    uv = grid.pixel_centres()
    uvh = jnp.concatenate([uv, jnp.ones_like(uv[..., :1])], axis=-1)

    def warp(ri, Di):
        Hi = camera.plane_homography(euler_to_matrix(ri), Di)
        H = H_ref @ jnp.linalg.inv(Hi)  # moment i's pixels → reference pixels
        x = uvh @ H.T
        x = x[..., :2] / x[..., 2:3]
        return x - jnp.array([grid.u0, grid.v0], dtype=x.dtype)

    return ref, jax.vmap(warp)(r, D)


def pmp_image(
    grid: RayGrid,
    camera: Camera,
    target: DotTarget,
    photometry: Photometry,
    r: Float[ArrayLike, "N 3"],
    D: Float[ArrayLike, "N 3"],
    *,
    reference: int | None = None,
    psf_radius: int = 0,
) -> Float[Array, "H W"]:
    """The traditional PMP model (eqs. 12–15): B(x) = 1/N Σ_i I_0(H_i x).

    I_0 is the sharp image at the reference moment (default the middle one), rendered by
    the same g; H_i is the plane-induced homography (eq. 22–23) from moment i's image to
    the reference image, applied directly to the (distorted) pixel coordinates, as the
    PMP model does (`pmp_coordinates`): it ignores lens distortion, which is where it
    differs from SMP.
    """
    r = jnp.asarray(r)
    D = jnp.asarray(D)
    ref, local = pmp_coordinates(grid, camera, r, D, reference=reference)
    cov0 = sharp_coverage(grid, target, r[ref], D[ref])
    cov = jnp.mean(jax.vmap(lambda x: _bilinear(cov0, x))(local), axis=0)
    return photometry.apply(cov, psf_radius)
