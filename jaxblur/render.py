"""The SMP motion-blur renderer (paper eqs. 16–20) and the PMP baseline (eqs. 12–15).

One sharp image of the dot at moment i is the paper's g(A, k1, k2, p1, p2, R, t, r_i, D_i)
(eq. 18): every pixel's viewing ray (computed once per crop by `make_crop`, through the
camera's iterative undistortion) meets the target plane, and the pixel's value comes from
the signed distance of the hit point to the dot's edge (eq. 17, C(X, Y, 0)), converted to
pixel units with the exact local footprint of the pixel on the plane. The coverage of a
square pixel by a straight edge at that distance and orientation is computed in closed
form (the CDF of a trapezoid), with a first-order correction for the edge's curvature, so
the image is anti-aliased by the pixel's true footprint and is smooth in the pose — no
fixed blur.

The blurred image is the average of those images (eq. 19–20). The exposure is integrated
between moments: each moment stands for the interval [t_i − 1/2N, t_i + 1/2N], sampled at
`substeps` sub-times on the piecewise-linear path through the moments' poses, so a
continuous exposure is modelled without the ghosting of N discrete images. (The fit passes
its path model evaluated at the same sub-times instead, `path.PathModel.sub_poses`: chords
between moments cut the corners of a curved path.)

The per-moment structure (each sub-sample's image depends on its own pose only) is exposed
twice: `sample_jacobian` gives the 6-column blocks, and `mean_coverage` carries a
`jax.custom_jvp` that uses them, so that `jax.jacfwd` / `jax.linearize` of anything built
on it costs one block Jacobian per sub-sample (in closed form, `_coverage_kernel_jac`,
evaluated only on the sample's ring of partly covered pixels, `Crop.ring`) and one
scatter of the rings, instead of one render per parameter; `mean_coverage_jacobian` gives
the dense image Jacobian along given pose tangents directly (the fit's LM uses it).

Accuracy (tests/test_render.py, experiments/bench_render.py). Against a truth of hard
edges, 8 × 8 supersampling and 32 sub-samples per moment, on the canonical 64 × 64 crops
(f ≈ 2500 px, k1 ≈ −0.12, k2 ≈ 0.05, 5 mm dot at ≈ 1000 mm, background 20, contrast 180,
16 moments), the defaults — edge="box", supersample=1, substeps=4 — stay within 0.5 % of
the contrast for 3–30 px of blur: measured 0.74 / 0.24 / 0.18 gray levels (0.41 / 0.13 /
0.10 %) at 3 / 18 / 30 px, most of it the truth's own 8 × 8 sampling error (against a
16 × 16 truth: 0.28 / 0.09 / 0.17). Without the curvature correction the 3 px case is
0.94 gray levels (0.52 %); with substeps=1 the 30 px streak ghosts (> 0.5 %). Known limit:
a dot seen within ~2° of edge-on is a sliver narrower than a pixel, whose two edges share
pixels; the one-edge pixel model over-covers it (up to ~2× the light at 89°; 1 % at 85°).

Speed. The per-pixel work is scalar arithmetic on component planes, fused by XLA into a
few loops; with `Crop.window` (see `window_for`) each sub-sample is evaluated only in a
window around its projected centre, which equals the full evaluation exactly when the
window holds the dot (coverage is exactly 0 beyond one pixel outside the edge). On the
canonical two 64 × 64 crops, 16 moments × 4 sub-samples, float64, 2 CPU cores:
render ≈ 2 ms, full 96-column Jacobian ≈ 27 ms, 16× faster than plain `jax.jacfwd`
(`python experiments/bench_render.py`).
"""

from __future__ import annotations

import dataclasses
import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

from .autodiff import all_zero, instantiate, is_zero
from .camera import Camera
from .rotation import euler_to_matrix

__all__ = [
    "DotTarget",
    "Photometry",
    "PSF_RADIUS",
    "psf_kernel",
    "psf_blur",
    "Crop",
    "make_crop",
    "window_for",
    "ring_for",
    "moment_times",
    "sample_matrix",
    "substep_poses",
    "intersect_plane",
    "sharp_coverage",
    "mean_coverage",
    "sample_jacobian",
    "mean_coverage_jacobian",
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
    with zero padding (coverage is 0 outside the crop by design)."""
    w = psf_kernel(var, radius).astype(img.dtype)
    img = jax.vmap(lambda row: jnp.convolve(row, w, mode="same"))(img)
    return jax.vmap(lambda col: jnp.convolve(col, w, mode="same"), in_axes=1, out_axes=1)(img)


class Crop(eqx.Module):
    """The viewing rays of a rectangle of pixels of one camera, computed once.

    dirs[h, w, s] is the world-frame direction of sub-sample s of pixel (u0 + w, v0 + h);
    du, dv its derivatives with respect to the pixel coordinates u and v (they give the
    footprint of a pixel on the target plane, for exact anti-aliasing); origin the camera
    centre. ok is False where the camera's undistortion did not converge: those pixels
    render as background.

    window (static): if set, each sub-sample's sharp image is evaluated only in a
    window × window block of pixels around the dot's projected centre (the rest of the
    crop is exactly 0 coverage there). It must hold the whole sharp dot plus its
    anti-aliasing footprint: use `window_for`. None evaluates every pixel.

    ring (static): how many pixels per sub-sample the pose Jacobian is evaluated at (its
    ring of partly covered pixels; see `ring_for`). None: a bound from the window, or
    without one from the crop's perimeter (`_ring_size`).
    """

    origin: Float[Array, "3"]
    dirs: Float[Array, "H W S 3"]
    du: Float[Array, "H W S 3"]
    dv: Float[Array, "H W S 3"]
    ok: Bool[Array, "H W S"]
    u0: int = eqx.field(static=True)
    v0: int = eqx.field(static=True)
    supersample: int = eqx.field(static=True)
    window: int | None = eqx.field(static=True, default=None)
    ring: int | None = eqx.field(static=True, default=None)

    def __check_init__(self):
        if self.window is not None and not int(self.window) >= 1:
            raise ValueError(f"`Crop(window={self.window})` must be a positive int or None")
        if self.ring is not None and not int(self.ring) >= 1:
            raise ValueError(f"`Crop(ring={self.ring})` must be a positive int or None")

    @property
    def shape(self) -> tuple[int, int]:
        return self.dirs.shape[0], self.dirs.shape[1]

    def with_window(self, window: int | None) -> Crop:
        """The same rays with another evaluation window (see the class docstring)."""
        return dataclasses.replace(self, window=None if window is None else int(window))

    def with_ring(self, ring: int | None) -> Crop:
        """The same rays with another Jacobian ring size (see the class docstring)."""
        return dataclasses.replace(self, ring=None if ring is None else int(ring))

    def pixel_centres(self) -> Float[Array, "H W 2"]:
        h, w = self.shape
        vv, uu = jnp.meshgrid(
            jnp.arange(h, dtype=self.dirs.dtype),
            jnp.arange(w, dtype=self.dirs.dtype),
            indexing="ij",
        )
        return jnp.stack([uu + self.u0, vv + self.v0], axis=-1)


def make_crop(
    camera: Camera,
    u0: int,
    v0: int,
    width: int,
    height: int,
    *,
    supersample: int = 1,
    window: int | None = None,
    ring: int | None = None,
) -> Crop:
    """Rays of the pixels u0 ≤ u < u0 + width, v0 ≤ v < v0 + height of `camera`.

    With `supersample` = s, each pixel is sampled on an s × s grid of sub-pixel points
    (centred on the pixel), each with a footprint of 1/s pixel. `window`, `ring`: see
    `Crop` (`window_for`, `ring_for` give safe sizes).
    """
    width, height, supersample = int(width), int(height), int(supersample)
    if width <= 0 or height <= 0:
        raise ValueError(
            f"`make_crop` needs a crop of positive size, got width={width}, height={height}"
        )
    if supersample < 1:
        raise ValueError(f"`make_crop(supersample={supersample})` must be ≥ 1")
    origin, d, du, dv, ok = _crop_rays(camera, int(u0), int(v0), width, height, supersample)
    return Crop(
        origin=origin,
        dirs=d,
        du=du,
        dv=dv,
        ok=ok,
        u0=int(u0),
        v0=int(v0),
        supersample=supersample,
        window=None if window is None else int(window),
        ring=None if ring is None else int(ring),
    )


# Compiled once per crop size (the position is an argument): run eagerly, the
# undistortion's Newton loop dispatches op by op and a 64 × 64 crop takes seconds.
@functools.partial(jax.jit, static_argnums=(3, 4, 5))
def _crop_rays(camera: Camera, u0, v0, width: int, height: int, supersample: int):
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
    return (
        camera.center,
        d.reshape(*shp, 3),
        du.reshape(*shp, 3),
        dv.reshape(*shp, 3),
        ok.reshape(shp),
    )


def _radius_px(camera: Camera, target: DotTarget, D) -> float:
    """The largest projected radius (px) of the dot over the positions D, any tilt (a
    sphere of the dot's radius bounds it), through the full camera model."""
    D = np.asarray(D, dtype=float).reshape(-1, 3)
    g = np.linspace(-1.0, 1.0, 5)
    e = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    e = e[np.linalg.norm(e, axis=-1) > 0]
    e = e / np.linalg.norm(e, axis=-1, keepdims=True)
    rad = float(target.radius_mm)
    pts = D[:, None, :] + rad * e[None]
    uv_c = np.asarray(_project(camera, jnp.asarray(D)))
    uv_e = np.asarray(_project(camera, jnp.asarray(pts)))
    r_px = float(np.nanmax(np.linalg.norm(uv_e - uv_c[:, None, :], axis=-1)))
    if not np.isfinite(r_px):
        raise ValueError("a position projects to no finite pixel (behind the camera?)")
    return r_px


def window_for(
    camera: Camera,
    target: DotTarget,
    D: Float[ArrayLike, "*N 3"],
    *,
    margin_px: float = 3.0,
    multiple: int = 4,
) -> int:
    """A safe `Crop.window` for a dot of `target` at the positions D (concrete values).

    The largest projected radius of the dot over the positions (through the full camera
    model, any tilt: a sphere of the dot's radius bounds it), plus the anti-aliasing
    footprint and `margin_px` for the approximate centre, rounded up to a multiple of
    `multiple` (few distinct sizes, few recompilations). Called outside jit.
    """
    try:
        r_px = _radius_px(camera, target, D)
    except ValueError as err:
        raise ValueError(f"`window_for`: {err}") from None
    # The window is centred on the rounded centre: ±(size − 1)/2 − ½ must hold the radius,
    # the half-diagonal footprint (√2/2 px) and the margin.
    need = 2.0 * (r_px + 0.5 * math.sqrt(2.0) + margin_px + 0.5) + 1.0
    m = max(1, int(multiple))
    return int(m * math.ceil(need / m))


def _ring_pixels(edge_px: float, supersample: int) -> int:
    # A pixel's coverage changes with the pose only within the trapezoid's support of the
    # edge, ≤ √2/2 px either side across its footprint (s × s sub-pixel points spread
    # that by up to (1 − 1/s) × as much again): a ring of ≤ √2 L pixels for an image edge
    # of length L = `edge_px` (4/π L on average over a circle's edge directions).
    # 1.25× that, plus 32 for the pixel grid's rounding.
    width = math.sqrt(2.0) * (2.0 - 1.0 / supersample)
    return int(32 * math.ceil((1.25 * width * edge_px + 32) / 32))


def ring_for(
    camera: Camera, target: DotTarget, D: Float[ArrayLike, "*N 3"], *, supersample: int = 1
) -> int:
    """A safe `Crop.ring` for a dot of `target` at the positions D (concrete values): the
    partly covered pixels of one sharp image, at most, with a margin (`_ring_pixels`).
    On the canonical captures (3–30 px of blur): 192, where the rings held ≤ 106.
    Called outside jit."""
    try:
        r_px = _radius_px(camera, target, D)
    except ValueError as err:
        raise ValueError(f"`ring_for`: {err}") from None
    return _ring_pixels(2.0 * math.pi * r_px, supersample)


@jax.jit
def _project(camera: Camera, X):
    return camera.project(X)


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


# ----------------------------------------------------------------------------- kernel
# The per-pixel work is written as scalar-coefficient arithmetic on separate component
# planes (9, S, H, W) — no small matmuls, no trailing axis of 3 — so that XLA fuses the
# whole ray–plane intersection and coverage into one elementwise loop over pixels, with
# the image width as the vectorised (minor) axis.


def _ray_planes(crop: Crop) -> tuple[Float[Array, "9 S H W"], Bool[Array, "S H W"]]:
    planes = jnp.concatenate([crop.dirs, crop.du, crop.dv], axis=-1)  # (H, W, S, 9)
    return jnp.transpose(planes, (3, 2, 0, 1)), jnp.transpose(crop.ok, (2, 0, 1))


def _pose_frame(origin, r, D):
    """R(r) and the camera centre in the target frame, o = Rᵀ (C − D)."""
    Rm = euler_to_matrix(r)
    c = origin - D
    o = [Rm[0, j] * c[0] + Rm[1, j] * c[1] + Rm[2, j] * c[2] for j in range(3)]
    return Rm, o


def _intersect_parts(planes, ok, Rm, o):
    """The ray–plane intersection in the target frame, in the pieces the Jacobian reuses.

    Returns e = Rᵀ d (3 components), k = 1/e_z, the ray parameter s (0 on invalid rays),
    valid, and μ_u, μ_v (2 components each) with p = o + s e and p_u = s μ_u, p_v = s μ_v.
    """

    def rt(x, y, z, j):  # (Rᵀ v)_j
        return Rm[0, j] * x + Rm[1, j] * y + Rm[2, j] * z

    dx, dy, dz, ux, uy, uz, vx, vy, vz = planes
    e0, e1, e2 = (rt(dx, dy, dz, j) for j in range(3))
    good = jnp.abs(e2) > 1e-9
    k = 1.0 / jnp.where(good, e2, 1.0)
    s = -o[2] * k
    valid = good & (s > 0) & ok
    # Invalid rays keep finite placeholder values (s = 0), so gradients stay finite.
    s = jnp.where(valid, s, 0.0)
    # p(d) = o − o_z d / d_z  ⇒  dp = s (dd − d · dd_z / d_z), for dd = ∂d/∂u and ∂d/∂v.
    wu = rt(ux, uy, uz, 2) * k
    wv = rt(vx, vy, vz, 2) * k
    mu = (rt(ux, uy, uz, 0) - e0 * wu, rt(ux, uy, uz, 1) - e1 * wu)
    mv = (rt(vx, vy, vz, 0) - e0 * wv, rt(vx, vy, vz, 1) - e1 * wv)
    return (e0, e1, e2), k, s, valid, mu, mv


def _intersect(planes, ok, Rm, o):
    """Component form of `intersect_plane`: (px, py, pux, puy, pvx, pvy, valid)."""
    (e0, e1, _), _, s, valid, (mux, muy), (mvx, mvy) = _intersect_parts(planes, ok, Rm, o)
    return o[0] + s * e0, o[1] + s * e1, s * mux, s * muy, s * mvx, s * mvy, valid


def _trapezoid_parts(x, a, b):
    """Shared part of the trapezoid CDF: g(−|x|), z1, z2, hi, lo, 1/(2 hi lo)."""
    a_hi = a >= b
    hi = jnp.where(a_hi, a, b)
    mn = jnp.where(a_hi, b, a)
    lo = jnp.maximum(mn, 1e-3)  # → the linear ramp of an axis-aligned edge
    # By symmetry, F(x) = 1 − F(−x): evaluate the lower half only, where two of the four
    # quadratic pieces vanish and nothing cancels (the four-term form loses ~1e-11 to
    # cancellation deep inside the dot when lo is small).
    y = -jnp.abs(x)
    z1 = jnp.maximum(y + 0.5 * (hi + lo), 0.0)
    z2 = jnp.maximum(y + 0.5 * (hi - lo), 0.0)
    inv = 1.0 / (2.0 * hi * lo)
    return (z1 * z1 - z2 * z2) * inv, z1, z2, hi, lo, mn, a_hi, inv


def _trapezoid_cdf(x, a, b):
    """P(a·U1 + b·U2 < x), U1, U2 ~ U(−½, ½), a, b ≥ 0, a² + b² = 1 (see `pixel_coverage`).

    The CDF of the sum is a trapezoid's integral: quadratic on the ramps of width lo at
    both ends, linear between.
    """
    g = _trapezoid_parts(x, a, b)[0]
    return jnp.clip(jnp.where(x > 0, 1.0 - g, g), 0.0, 1.0)


def _trapezoid_cdf_grad(x, a, b):
    """`_trapezoid_cdf` and its partial derivatives ∂/∂x, ∂/∂a, ∂/∂b, written out."""
    g, z1, z2, hi, lo, mn, a_hi, inv = _trapezoid_parts(x, a, b)
    upper = x > 0
    f = jnp.where(upper, 1.0 - g, g)
    # g(y) = (z1² − z2²) / (2 hi lo), z1 = y + (hi + lo)/2, z2 = y + (hi − lo)/2 (≥ 0 parts)
    f_x = 2.0 * (z1 - z2) * inv  # the same for both halves: d/dx [1 − g(−x)] = g′(−x)
    g_hi = (z1 - z2) * inv - g / hi
    g_lo = jnp.where(mn < 1e-3, 0.0, (z1 + z2) * inv - g / lo)
    sgn = jnp.where(upper, -1.0, 1.0)
    inside = (f > 0.0) & (f < 1.0)  # the clip: flat beyond [0, 1]
    f_x = jnp.where(inside, f_x, 0.0)
    f_hi = jnp.where(inside, sgn * g_hi, 0.0)
    f_lo = jnp.where(inside, sgn * g_lo, 0.0)
    return (
        jnp.clip(f, 0.0, 1.0),
        f_x,
        jnp.where(a_hi, f_hi, f_lo),
        jnp.where(a_hi, f_lo, f_hi),
    )


def _pose_natural(origin, r, D):
    """R(r), o = Rᵀ (C − D), and T (6 × 6) = ∂(o, ω)/∂(r, D).

    ω is the rotation increment in the target frame, Rᵀ δR = [ω]×: it turns every ray
    direction e = Rᵀ d into e + e × ω, so its derivatives are permutations of e's
    components — no trigonometry per pixel.
    """
    x = jnp.concatenate([r, D])

    def f(x):
        Rm = euler_to_matrix(x[:3])
        c = origin - x[3:]
        return Rm, Rm.T @ c

    Rm, o = f(x)
    dR, do = jax.jacfwd(f)(x)  # (3, 3, 6), (3, 6)
    Om = jnp.einsum("ij,ikl->jkl", Rm, dR)  # Rᵀ ∂R, skew-symmetric
    w = jnp.stack([Om[2, 1], Om[0, 2], Om[1, 0]])
    return Rm, [o[0], o[1], o[2]], jnp.concatenate([do, w], axis=0)


def _coverage_kernel_jac(planes, ok, origin, radius, r, D):
    """The box-edge coverage's pose Jacobian in natural coordinates: (S, h, w) planes →
    N (5, h, w), T5 (5, 6), with ∂cov/∂(r, D) = Σ_q N_q T5[q] (the coverage itself is
    `_coverage_kernel`'s, which `_sweep` computes first to find the ring).

    Forward-mode by hand: the derivative of the coverage with respect to the plane
    quantities (p, p_u, p_v) once per pixel, then along five natural directions: δo (3)
    and the rotation ω about the target's x and y axes. The spin about the normal is not
    a sixth plane: turning e and o together leaves a circle unchanged, so it is minus the
    effect of turning o, o × ẑ, i.e. o_x N_1 − o_y N_0, folded into T5 with the rest of
    the per-sample map to (r, D). Mapping per pixel instead (six planes, each a sum of
    six) made this kernel 1.7× slower (7.1 against 4.2 ms, 48 samples of 44 × 44, float64).
    """
    Rm, o, T = _pose_natural(origin, r, D)
    (e0, e1, e2), k, s, valid, (mux, muy), (mvx, mvy) = _intersect_parts(planes, ok, Rm, o)
    px = o[0] + s * e0
    py = o[1] + s * e1
    pux, puy, pvx, pvy = s * mux, s * muy, s * mvx, s * mvy
    rho2 = px * px + py * py
    pos = rho2 > 0
    rho = jnp.where(pos, jnp.sqrt(jnp.where(pos, rho2, 1.0)), 0.0)
    inv_rho = jnp.where(pos, 1.0 / jnp.where(pos, rho, 1.0), 0.0)
    A = px * pux + py * puy
    B = px * pvx + py * pvy
    G2 = A * A + B * B
    ok_g = G2 > 0
    ig = 1.0 / jnp.sqrt(jnp.where(ok_g, G2, 1.0))
    Cu = px * puy - py * pux  # ρ · (tangent · p_u), the edge's along-direction footprint
    Cv = px * pvy - py * pvx
    E = Cu * Cu + Cv * Cv
    kap = 1.0 / (24.0 * radius)
    xd = (radius - rho) * rho * ig - kap * E * ig * inv_rho  # see `_coverage_kernel`
    _, f_x, f_a, f_b = _trapezoid_cdf_grad(xd, jnp.abs(A) * ig, jnp.abs(B) * ig)
    live = valid & ok_g
    # Back to (ρ, A, B, Cu, Cv), then to (p, p_u, p_v).
    ig2 = ig * ig
    Q = (f_a * jnp.sign(A) * B - f_b * jnp.sign(B) * A) * ig2 * ig
    c_rho = f_x * ((radius - 2.0 * rho) * ig + kap * E * ig * inv_rho * inv_rho)
    c_A = -f_x * xd * ig2 * A + Q * B
    c_B = -f_x * xd * ig2 * B - Q * A
    c_Cu = -2.0 * f_x * kap * Cu * ig * inv_rho
    c_Cv = -2.0 * f_x * kap * Cv * ig * inv_rho
    g_px = c_rho * px * inv_rho + c_A * pux + c_B * pvx + c_Cu * puy + c_Cv * pvy
    g_py = c_rho * py * inv_rho + c_A * puy + c_B * pvy - c_Cu * pux - c_Cv * pvx
    g_pux = c_A * px - c_Cu * py
    g_puy = c_A * py + c_Cu * px
    g_pvx = c_B * px - c_Cv * py
    g_pvy = c_B * py + c_Cv * px
    U = g_pux * e0 + g_puy * e1
    V = g_pvx * e0 + g_pvy * e1
    sig = g_px * e0 + g_py * e1 + g_pux * mux + g_puy * muy + g_pvx * mvx + g_pvy * mvy
    sk = s * k
    se2 = s * e2
    nat = (
        g_px,  # δo_x
        g_py,  # δo_y
        -k * sig,  # δo_z: ds = −k
        sk * (e1 * sig + muy * U + mvy * V) + se2 * g_py,  # ω_x: δe = (0, e2, −e1)
        -sk * (e0 * sig + mux * U + mvx * V) - se2 * g_px,  # ω_y: δe = (−e2, 0, e0)
    )
    # Five planes (5, S, h, w): the pixel axis stays the minor, vectorised one.
    blk = jnp.stack([jnp.where(live, n, 0.0) for n in nat])
    # ω_z's plane o_x N_1 − o_y N_0 (see above) goes into the rows of δo_x and δo_y.
    T5 = jnp.stack([T[0] - o[1] * T[5], T[1] + o[0] * T[5], T[2], T[3], T[4]])
    return jnp.mean(blk, axis=1), T5


def _coverage_kernel(planes, ok, origin, radius, r, D, edge: str):
    """Mean coverage over the S sub-pixel samples, (S, h, w) planes → (h, w)."""
    Rm, o = _pose_frame(origin, r, D)
    px, py, pux, puy, pvx, pvy, valid = _intersect(planes, ok, Rm, o)
    rho2 = px * px + py * py
    if edge == "hard":
        cov = jnp.where(valid & (rho2 < radius * radius), 1.0, 0.0).astype(px.dtype)
    else:
        # NaN-safe shims: the gradient of sqrt at the dot's centre is never needed, and
        # a zero footprint gradient only occurs on invalid rays.
        rho = jnp.where(rho2 > 0, jnp.sqrt(jnp.where(rho2 > 0, rho2, 1.0)), 0.0)
        # ∇_uv sd = (p · p_u, p · p_v) / ρ; (A, B) is that times ρ, which cancels below.
        A = px * pux + py * puy
        B = px * pvx + py * pvy
        G2 = A * A + B * B
        ok_g = G2 > 0
        inv_g = 1.0 / jnp.sqrt(jnp.where(ok_g, G2, 1.0))
        # Distance inside the edge in pixels: −sd / |∇_uv sd| = (R − ρ) ρ / |(A, B)|, less
        # the edge's curvature correction: across the pixel footprint P = [p_u p_v] the
        # circle bends away from its tangent by (tᵀ P U)² / 2R (U the offset in the
        # pixel), on average |Pᵀ t|² / 24R, which moves the straight edge inwards by that
        # over |∇ sd| pixels. It removes the chord-versus-arc error (~1/(24 R_px) of a
        # pixel, ≈ 0.5 % of the contrast for a 12 px dot); with ρ |Pᵀ t| = Cu, Cv below.
        Cu = px * puy - py * pux
        Cv = px * pvy - py * pvx
        inv_rho = jnp.where(rho2 > 0, 1.0 / jnp.where(rho2 > 0, rho, 1.0), 0.0)
        x = (radius - rho) * rho * inv_g - (Cu * Cu + Cv * Cv) * inv_g * inv_rho / (24.0 * radius)
        cov = _trapezoid_cdf(x, jnp.abs(A) * inv_g, jnp.abs(B) * inv_g)
        cov = jnp.where(valid & ok_g, cov, 0.0)
    return jnp.mean(cov, axis=0)


def _check_edge(edge: str):
    if edge not in ("box", "hard"):
        raise ValueError(f"`edge={edge!r}` must be 'box' or 'hard'")


def intersect_plane(crop: Crop, r: Float[ArrayLike, "3"], D: Float[ArrayLike, "3"]):
    """Where each ray of `crop` meets the target plane at pose (r, D), in target mm.

    Returns (p, p_u, p_v, valid): the hit point (X, Y) on the plane (H, W, S, 2), its
    derivatives with respect to the pixel coordinates, and whether the ray meets the
    plane in front of the camera (rays parallel to the plane or hitting it behind the
    camera are invalid, with finite placeholder values so gradients stay finite).
    """
    planes, ok = _ray_planes(crop)
    Rm, o = _pose_frame(crop.origin, jnp.asarray(r), jnp.asarray(D))
    px, py, pux, puy, pvx, pvy, valid = _intersect(planes, ok, Rm, o)

    def back(x, y):  # (S, H, W) pair → (H, W, S, 2)
        return jnp.transpose(jnp.stack([x, y], axis=-1), (1, 2, 0, 3))

    return back(px, py), back(pux, puy), back(pvx, pvy), jnp.transpose(valid, (1, 2, 0))


def pixel_coverage(dist_px, a, b):
    """Fraction of a unit square pixel inside a straight edge.

    dist_px: signed distance (pixels) from the pixel centre to the edge, negative inside;
    (a, b): |components| of the edge normal in pixel axes (a² + b² = 1). The covered
    fraction is P(a·U1 + b·U2 < −dist_px) for U1, U2 ~ U(−½, ½): the CDF of a trapezoid,
    piecewise quadratic, exact for a straight edge.
    """
    return _trapezoid_cdf(-dist_px, a, b)


def sharp_coverage(
    crop: Crop,
    target: DotTarget,
    r: Float[ArrayLike, "3"],
    D: Float[ArrayLike, "3"],
    *,
    edge: str = "box",
) -> Float[Array, "H W"]:
    """Coverage of each pixel by the dot at one pose: g of eq. 18 before photometry.

    Evaluated at every pixel of the crop (`crop.window` is for `mean_coverage`).
    edge="box": exact area coverage of each (sub-)pixel by the locally straight edge
    (smooth in the pose; the default). edge="hard": 1 inside, 0 outside at each sample
    point (for high-fidelity ground truth with many supersamples).
    """
    _check_edge(edge)
    planes, ok = _ray_planes(crop)
    r = jnp.asarray(r)
    D = jnp.asarray(D)
    return _coverage_kernel(planes, ok, crop.origin, target.radius_mm, r, D, edge)


# ----------------------------------------------------------------------------- windows
def _window_shape(crop: Crop) -> tuple[int, int]:
    h, w = crop.shape
    if crop.window is None:
        return h, w
    return min(int(crop.window), h), min(int(crop.window), w)


def _window_starts(crop: Crop, D_sub, wh: int, ww: int):
    """Top-left (row, col) of each sub-sample's window, centred on the dot's projection.

    The projection uses the crop's own rays: with distortion undone, a pixel's coordinate
    is linear in its ray direction (u = a · d for a pinhole), so a least-squares fit of
    (u, v, 1) on the pixel-centre rays gives P with (u z, v z, z) ≈ P (X − C) across the
    crop, to a fraction of a pixel. Integer positions: no derivative flows through them.
    """
    h, w = crop.shape
    if (wh, ww) == (h, w):
        z = jnp.zeros(D_sub.shape[0], jnp.int32)
        return z, z
    d = jax.lax.stop_gradient(jnp.mean(crop.dirs, axis=2)).reshape(-1, 3)
    rows, cols = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    rhs = np.stack([cols.ravel(), rows.ravel(), np.ones(h * w)], axis=-1).astype(d.dtype)
    # Normal equations, columns scaled to unit norm for conditioning (3 × 3, well posed:
    # the rays span a cone, not a plane through the origin).
    sc = 1.0 / jnp.sqrt(jnp.sum(d * d, axis=0))
    ds = d * sc
    P = (jnp.linalg.solve(ds.T @ ds, ds.T @ jnp.asarray(rhs)) * sc[:, None]).T  # (3, 3)
    q = (jax.lax.stop_gradient(D_sub) - jax.lax.stop_gradient(crop.origin)) @ P.T
    zq = q[:, 2]
    front = jnp.isfinite(zq) & (zq > 1e-9)
    zq = jnp.where(front, zq, 1.0)
    uc = jnp.where(front, q[:, 0] / zq, 0.5 * (w - 1))
    vc = jnp.where(front, q[:, 1] / zq, 0.5 * (h - 1))
    big = 4.0 * (h + w)  # keep the float → int conversion in range
    i0 = jnp.round(jnp.clip(vc, -big, big) - 0.5 * (wh - 1))
    j0 = jnp.round(jnp.clip(uc, -big, big) - 0.5 * (ww - 1))
    i0 = jnp.clip(i0, 0, h - wh).astype(jnp.int32)
    j0 = jnp.clip(j0, 0, w - ww).astype(jnp.int32)
    return i0, j0


def _chunk_size(m: int, most: int) -> int:
    """The largest divisor of m that is ≤ most: sub-samples evaluated together."""
    return next(c for c in range(min(m, most), 0, -1) if m % c == 0)


def _ring_size(crop: Crop) -> int:
    """How many pixels of a window the pose Jacobian is evaluated at, per sub-sample:
    `crop.ring`, or without it a bound on the dot's edge in the window. A window holds
    the whole dot (`window_for`): its image radius is below (window − 1)/2 − 1.2 px.
    Without a window, a dot of any size: a convex edge inside the crop is no longer than
    the crop's perimeter."""
    wh, ww = _window_shape(crop)
    if crop.ring is not None:
        return min(wh * ww, int(crop.ring))
    if crop.window is not None:
        edge = 2.0 * math.pi * max(0.5 * (min(wh, ww) - 1) - 1.2, 1.0)
    else:
        edge = 2.0 * (wh + ww)
    return min(wh * ww, _ring_pixels(edge, crop.supersample))


def _ring_indices(mask, size: int):
    """The positions of the first `size` True entries of a flat mask (padded with 0) and
    how many there are: a cumulative sum and one scatter (`jnp.nonzero(size=)` does the
    same ~1.4× slower here)."""
    pos = jnp.cumsum(mask) - 1
    slot = jnp.where(mask & (pos < size), pos, size)  # the rest → a spare slot, dropped
    idx = jnp.zeros(size + 1, jnp.int32).at[slot].set(jnp.arange(mask.shape[0], dtype=jnp.int32))
    return idx[:size], pos[-1] + 1


def _sweep(crop: Crop, target: DotTarget, r_sub, D_sub, edge: str, *, jac=False, each=False):
    """Evaluate every sub-sample in its window and place the results in the crop.

    Returns (Σ_k cov_k (H, W), Jacobian or None, cov (M, H, W) or None): the sum over
    sub-samples; with jac=True each sample's pose Jacobian at the pixels where it is not
    zero, (N (M, 5, K), pixel (M, K), T5 (M, 5, 6)): ∂cov_k[pixel[k, j]]/∂(r_k, D_k) =
    Σ_q N[k, q, j] T5[k, q] (the natural form of `_coverage_kernel_jac`; unused slots
    have N = 0; pixel is the flat index into the crop); with each=True each sample's
    coverage. A `lax.scan` over chunks of a few sub-samples keeps every intermediate of
    the kernel in cache and places windows in place (dynamic_update_slice): the
    gather/scatter forms of the same thing are several times slower on CPU.

    The Jacobian is evaluated only on each sample's ring of partly covered pixels
    (`_ring_size`), found from its coverage: about 5 % of a window's pixels (≤ 100 of
    44 × 44 at 15 px of blur), where the closed-form kernel is ~20 array operations
    a pixel.
    """
    h, w = crop.shape
    wh, ww = _window_shape(crop)
    planes, ok = _ray_planes(crop)
    m = r_sub.shape[0]
    i0, j0 = _window_starts(crop, D_sub, wh, ww)
    # Measured on 2 CPU cores, 64 sub-samples of a 36 × 36 window: one sample a step is
    # fastest for the image; the Jacobian's gathers and kernel want more (8).
    c = _chunk_size(m, 8 if jac else 1)
    n = m // c
    dtype = planes.dtype
    z = jnp.zeros((), jnp.int32)
    origin, radius = crop.origin, target.radius_mm
    K = _ring_size(crop)

    def window(i, j):
        pw = jax.lax.dynamic_slice(planes, (z, z, i, j), planes.shape[:2] + (wh, ww))
        okw = jax.lax.dynamic_slice(ok, (z, i, j), ok.shape[:1] + (wh, ww))
        return pw, okw

    flat_planes = planes.reshape(-1, h * w)  # (9 S, H W): gathered from by crop pixel
    flat_ok = ok.reshape(-1, h * w)

    def ring_jacobian(cov, ii, jj, rr, DD):
        # The partly covered pixels of each window, as crop pixels; their planes
        # (9, S, 1, K) straight from the crop (3× faster than from the window slices).
        flat = (cov > 0.0) & (cov < 1.0)
        idx, count = jax.vmap(lambda f: _ring_indices(f, K))(flat.reshape(c, -1))
        pixel = (ii[:, None] + idx // ww) * w + jj[:, None] + idx % ww
        pg = jnp.moveaxis(flat_planes[:, pixel], 1, 0).reshape((c,) + planes.shape[:2] + (1, K))
        okg = jnp.moveaxis(flat_ok[:, pixel], 1, 0).reshape((c,) + ok.shape[:1] + (1, K))
        kern = lambda p, k, r, D: _coverage_kernel_jac(p, k, origin, radius, r, D)  # noqa: E731
        blk, T5 = jax.vmap(kern)(pg, okg, rr, DD)
        used = jnp.arange(K)[None, :] < count[:, None]
        return jnp.where(used[:, None], blk[:, :, 0], 0.0), pixel, T5

    def body(carry, x):
        acc, C = carry
        rr, DD, ii, jj, kk = x
        pw, okw = jax.vmap(window)(ii, jj)
        kern = lambda p, k, r, D: _coverage_kernel(p, k, origin, radius, r, D, edge)  # noqa: E731
        cov = jax.vmap(kern)(pw, okw, rr, DD)
        for q in range(c):
            at = (ii[q], jj[q])
            acc = jax.lax.dynamic_update_slice(
                acc, jax.lax.dynamic_slice(acc, at, (wh, ww)) + cov[q], at
            )
            if each:
                C = jax.lax.dynamic_update_slice(C, cov[q][None], (kk[q],) + at)
        if not jac:
            return (acc, C), None
        return (acc, C), ring_jacobian(cov, ii, jj, rr, DD)

    xs = (
        r_sub.reshape(n, c, 3),
        D_sub.reshape(n, c, 3),
        i0.reshape(n, c),
        j0.reshape(n, c),
        jnp.arange(m, dtype=jnp.int32).reshape(n, c),
    )
    init = (jnp.zeros((h, w), dtype), jnp.zeros((m, h, w), dtype) if each else None)
    (acc, C), ys = jax.lax.scan(body, init, xs)
    if not jac:
        return acc, None, C
    N, pixel, T5 = ys
    return acc, (N.reshape(m, 5, K), pixel.reshape(m, K), T5.reshape(m, 5, 6)), C


def _pose_tangents(jac, dpose, size: int):
    """The mean coverage's derivative along P pose tangents dpose (M, 6, P) → (size, P),
    from `_sweep`'s ring Jacobian (a scatter-add of each sample's ring)."""
    N, pixel, T5 = jac
    m = N.shape[0]
    # Each sample's tangents in natural coordinates (M, 5, P), then per ring pixel.
    G = jnp.einsum("mqj,mjp->mqp", T5, dpose)
    vals = jnp.einsum("mqk,mqp->mkp", N, G).reshape(-1, dpose.shape[-1])
    return jnp.zeros((size, dpose.shape[-1]), N.dtype).at[pixel.reshape(-1)].add(vals) / m


def _coverage_samples(crop, target, r_sub, D_sub, edge):
    """Every sub-sample's full-crop coverage (M, H, W)."""
    return _sweep(crop, target, r_sub, D_sub, edge, each=True)[2]


def sample_jacobian(
    crop: Crop, target: DotTarget, r_sub: Float[Array, "M 3"], D_sub: Float[Array, "M 3"]
) -> tuple[Float[Array, "M H W"], Float[Array, "M H W 6"]]:
    """Each sub-sample's coverage and its 6-column Jacobian block ∂cov/∂(r, D).

    Sub-sample k's image depends on its own pose only, so the Jacobian of the mean image
    is these blocks side by side (divided by M). Each block is computed in closed form
    (`_coverage_kernel_jac`: the chain rule written out per pixel, equal to forward-mode
    AD to rounding) instead of one render per parameter. With `crop.window` set, only
    each sample's window is evaluated; the rest of the blocks is exactly zero.
    """
    r_sub = jnp.asarray(r_sub)
    D_sub = jnp.asarray(D_sub)
    _, (N, pixel, T5), C = _sweep(crop, target, r_sub, D_sub, "box", jac=True, each=True)
    m, (h, w) = r_sub.shape[0], crop.shape
    rows = jnp.broadcast_to(jnp.arange(m)[:, None], pixel.shape)
    blocks = (
        jnp.zeros((m, h * w, 6), N.dtype).at[rows, pixel].add(jnp.einsum("mqk,mqj->mkj", N, T5))
    )
    return C, blocks.reshape(m, h, w, 6)


def mean_coverage_jacobian(
    crop: Crop,
    target: DotTarget,
    r_sub: Float[Array, "M 3"],
    D_sub: Float[Array, "M 3"],
    dpose: Float[Array, "M 6 P"],
) -> tuple[Float[Array, "H W"], Float[Array, "H W P"]]:
    """The mean coverage (edge="box") and its derivatives along P pose tangents.

    dpose[k, :, p] is tangent p of sub-sample k's pose (r_k, D_k), e.g. the derivative of
    a path model's sub-poses with respect to its P parameters: the result is then the
    dense Jacobian of the image with respect to them, ∂cov/∂θ_p = 1/M Σ_k ∂cov_k/∂(r_k,
    D_k) dpose[k, :, p] (eq. 19's average, block by block), computed from the per-sample
    Jacobians on their rings of partly covered pixels (`sample_jacobian` has them in full).
    """
    r_sub = jnp.asarray(r_sub)
    D_sub = jnp.asarray(D_sub)
    acc, jac, _ = _sweep(crop, target, r_sub, D_sub, "box", jac=True)
    h, w = crop.shape
    J = _pose_tangents(jac, jnp.asarray(dpose), h * w)
    return acc / r_sub.shape[0], J.reshape(h, w, -1)


def _mean_coverage_primal(crop, target, r_sub, D_sub, edge):
    return _sweep(crop, target, r_sub, D_sub, edge)[0] / r_sub.shape[0]


@jax.custom_jvp
def _mean_coverage_fast(crop, target, r_sub, D_sub):
    return _mean_coverage_primal(crop, target, r_sub, D_sub, "box")


def _mean_coverage_fast_jvp(primals, tangents):
    crop, target, r_sub, D_sub = primals
    dcrop, dtarget, dr, dD = tangents
    if is_zero(dr) and is_zero(dD):
        out = _mean_coverage_primal(crop, target, r_sub, D_sub, "box")
        tangent = jnp.zeros_like(out)
    else:
        dr = jnp.zeros_like(r_sub) if is_zero(dr) else dr
        dD = jnp.zeros_like(D_sub) if is_zero(dD) else dD
        dpose = jnp.concatenate([dr, dD], axis=-1)[..., None]  # (M, 6, 1)
        # Under jacfwd / vmap of this rule the kernel's planes are primal-only, computed
        # once; only the tangent products and the ring scatter carry the batch.
        out, tangent = mean_coverage_jacobian(crop, target, r_sub, D_sub, dpose)
        tangent = tangent[..., 0]
    # The camera and target enter through the plain forward-mode rule; with
    # symbolic_zeros their (usual) zero tangents cost nothing.
    if not all_zero((dcrop, dtarget)):
        _, t2 = jax.jvp(
            lambda c, tg: _mean_coverage_primal(c, tg, r_sub, D_sub, "box"),
            (crop, target),
            instantiate((dcrop, dtarget), (crop, target)),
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
    jacobian: str = "block",
) -> Float[Array, "H W"]:
    """Mean coverage over the sub-sample poses: eq. 19 before photometry.

    With edge="box" the derivative with respect to the poses is assembled from the
    per-sample blocks of `sample_jacobian` (a `jax.custom_jvp`); it equals plain
    forward/reverse-mode AD to rounding. With `crop.window` set, each sample is evaluated
    only in its window (equal to the full evaluation when the window holds the dot).
    jacobian="generic" skips both: a plain average of `sharp_coverage` over the whole crop,
    differentiated by ordinary AD (the baseline the block structure is measured against).
    """
    _check_edge(edge)
    if jacobian not in ("block", "generic"):
        raise ValueError(f"`jacobian={jacobian!r}` must be 'block' or 'generic'")
    r_sub = jnp.asarray(r_sub)
    D_sub = jnp.asarray(D_sub)
    if jacobian == "generic":
        return jnp.mean(
            jax.vmap(lambda r, D: sharp_coverage(crop, target, r, D, edge=edge))(r_sub, D_sub),
            axis=0,
        )
    if edge == "box":
        return _mean_coverage_fast(crop, target, r_sub, D_sub)
    return _mean_coverage_primal(crop, target, r_sub, D_sub, edge)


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
    rounded up to 2^k or 3·2^k (few distinct values, so few recompilations; powers of two
    alone oversample by up to 2×, and each sub-sample is a share of every LM step)."""
    need = max(1.0, float(blur_px_per_moment) / max_step_px)
    k = 2 ** math.floor(math.log2(need))
    # The smallest of 1, 2, 3, 4, 6, 8, 12, … ≥ need (3k // 2 is 1 for k = 1: skipped).
    return next(s for s in (k, 3 * k // 2, 2 * k) if s >= need)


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
    psf_radius: int = 0,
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
    return photometry.apply(cov, psf_radius)
