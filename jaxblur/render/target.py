"""The dot target and the photometry that turns its coverage into gray levels.

`DotTarget` is the dot of eq. 17 (C(X, Y, 0), its signed distance); `Photometry` the
per-camera background, contrast and optics' point spread function (`psf_kernel`,
`psf_blur`) applied to the averaged coverage.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

__all__ = ["DotTarget", "Photometry", "PSF_RADIUS", "psf_kernel", "psf_blur"]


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

    psf_var_px2 is the variance (px², per image axis) of the optics' point spread function
    (`psf_kernel`), applied to the averaged coverage (it is linear, so the order does not
    matter) when a `psf_radius` is given: 0 is a perfectly sharp lens (the pixel's box
    alone); a Gaussian PSF of σ px has variance σ².
    """

    background: Float[Array, ""]
    contrast: Float[Array, ""]
    psf_var_px2: Float[Array, ""]

    def __init__(self, background, contrast, psf_var_px2=0.0):
        f = jnp.result_type(float)
        self.background = jnp.asarray(background, f)
        self.contrast = jnp.asarray(contrast, f)
        self.psf_var_px2 = jnp.asarray(psf_var_px2, f)

    def apply(self, coverage: Float[Array, "H W"], psf_radius: int = 0) -> Float[Array, "H W"]:
        if psf_radius > 0:
            coverage = psf_blur(coverage, self.psf_var_px2, psf_radius)
        return self.background + self.contrast * coverage


# The fit's PSF kernel reaches this many pixels either side: variances up to 3 px² (a
# Gaussian's σ ≤ 1.7 px) keep it non-negative (`psf_kernel`).
PSF_RADIUS = 3


def psf_kernel(var: Float[ArrayLike, ""], radius: int) -> Float[Array, "2*radius+1"]:
    """A near-Gaussian 1-D kernel of variance `var` (px²) on 2·radius + 1 taps.

    The radius-fold convolution of [u/4, 1 − u/2, u/4] with u = 2·var/radius: unit sum,
    variance exactly `var`, Gaussian in the limit of many taps (the central limit; on 7
    taps at var = 1 within 0.009 of the sampled Gaussian). It is a polynomial in var, so
    a fit can estimate the PSF from 0: a sampled Gaussian exp(−x²/2σ²) has every
    derivative 0 at σ = 0, where LM would never move it. Non-negative for 0 ≤ var ≤
    radius; a small negative var (a pixel sharper than its box) is defined too, so that
    the estimate of a sharp lens scatters about 0 without a bound.
    """
    u = 2.0 * jnp.asarray(var) / radius
    g = jnp.stack([0.25 * u, 1.0 - 0.5 * u, 0.25 * u])
    k = g
    for _ in range(radius - 1):
        k = jnp.convolve(k, g)
    return k


def psf_blur(
    img: Float[Array, "H W"], var: Float[ArrayLike, ""], radius: int
) -> Float[Array, "H W"]:
    """`img` convolved with the separable PSF `psf_kernel(var, radius)` along both axes,
    with zero padding (coverage is 0 outside the grid by design)."""
    w = psf_kernel(var, radius).astype(img.dtype)
    img = jax.vmap(lambda row: jnp.convolve(row, w, mode="same"))(img)
    return jax.vmap(lambda col: jnp.convolve(col, w, mode="same"), in_axes=1, out_axes=1)(img)
