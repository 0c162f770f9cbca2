"""The per-pixel coverage of the dot at one pose: g of eq. 18 before photometry.

Every pixel's viewing ray (a `RayGrid`) meets the target plane, and the pixel's value comes
from the signed distance of the hit point to the dot's edge (eq. 17, C(X, Y, 0)), converted
to pixel units with the exact local footprint of the pixel on the plane. The coverage of a
square pixel by a straight edge at that distance and orientation is computed in closed form
(the CDF of a trapezoid), with a first-order correction for the edge's curvature, so the
image is anti-aliased by the pixel's true footprint and is smooth in the pose — no fixed
blur. `coverage_kernel_jac` is its pose Jacobian, written out in closed form.

The per-pixel work is written as scalar-coefficient arithmetic on separate component
planes (9, S, H, W) — no small matmuls, no trailing axis of 3 — so that XLA fuses the
whole ray–plane intersection and coverage into one elementwise loop over pixels, with
the image width as the vectorised (minor) axis.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float

from ..rotation import euler_to_matrix
from .rays import RayGrid
from .target import DotTarget

# The kernels (`ray_planes`, `coverage_kernel`, `coverage_kernel_jac`, `check_edge`) are
# public for the sub-sample loop of `smp`; the package exports these.
__all__ = ["intersect_plane", "pixel_coverage", "sharp_coverage"]


def ray_planes(grid: RayGrid) -> tuple[Float[Array, "9 S H W"], Bool[Array, "S H W"]]:
    """The grid's rays as the kernels' component planes: (d, d_u, d_v) × 3 and `ok`, with
    the sub-pixel samples before the pixel axes."""
    planes = jnp.concatenate([grid.dirs, grid.du, grid.dv], axis=-1)  # (H, W, S, 9)
    return jnp.transpose(planes, (3, 2, 0, 1)), jnp.transpose(grid.ok, (2, 0, 1))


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


def coverage_kernel_jac(planes, ok, origin, radius, r, D):
    """The box-edge coverage's pose Jacobian in natural coordinates: (S, h, w) planes →
    N (5, h, w), T5 (5, 6), with ∂cov/∂(r, D) = Σ_q N_q T5[q] (the coverage itself is
    `coverage_kernel`'s, which the sub-sample loop of `smp` computes first to find the
    ring).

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
    xd = (radius - rho) * rho * ig - kap * E * ig * inv_rho  # see `coverage_kernel`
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


def coverage_kernel(planes, ok, origin, radius, r, D, edge: str):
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


def check_edge(edge: str):
    """Refuse an unknown `edge` model by name."""
    if edge not in ("box", "hard"):
        raise ValueError(f"`edge={edge!r}` must be 'box' or 'hard'")


def intersect_plane(grid: RayGrid, r: Float[ArrayLike, "3"], D: Float[ArrayLike, "3"]):
    """Where each ray of `grid` meets the target plane at pose (r, D), in target mm.

    Returns (p, p_u, p_v, valid): the hit point (X, Y) on the plane (H, W, S, 2), its
    derivatives with respect to the pixel coordinates, and whether the ray meets the
    plane in front of the camera (rays parallel to the plane or hitting it behind the
    camera are invalid, with finite placeholder values so gradients stay finite).
    """
    planes, ok = ray_planes(grid)
    Rm, o = _pose_frame(grid.origin, jnp.asarray(r), jnp.asarray(D))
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
    grid: RayGrid,
    target: DotTarget,
    r: Float[ArrayLike, "3"],
    D: Float[ArrayLike, "3"],
    *,
    edge: str = "box",
) -> Float[Array, "H W"]:
    """Coverage of each pixel by the dot at one pose: g of eq. 18 before photometry.

    Evaluated at every pixel of the crop (`grid.patch` is for `mean_coverage`).
    edge="box": exact area coverage of each (sub-)pixel by the locally straight edge
    (smooth in the pose; the default). edge="hard": 1 inside, 0 outside at each sample
    point (for high-fidelity ground truth with many supersamples).
    """
    check_edge(edge)
    planes, ok = ray_planes(grid)
    r = jnp.asarray(r)
    D = jnp.asarray(D)
    return coverage_kernel(planes, ok, grid.origin, target.radius_mm, r, D, edge)
