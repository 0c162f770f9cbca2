"""The SMP motion-blur renderer (paper eqs. 16–20): the mean of the sub-samples' images.

The blurred image is the average of sharp images (`coverage.sharp_coverage`, g of eq. 18)
over the exposure (eq. 19–20). The exposure is integrated between moments: each moment
stands for the interval [t_i − 1/2N, t_i + 1/2N], sampled at `substeps` sub-times on the
piecewise-linear path through the moments' poses (`exposure.substep_poses`), so a
continuous exposure is modelled without the ghosting of N discrete images. (The fit passes
its path model evaluated at the same sub-times instead, `path.PathModel.sub_poses`: chords
between moments cut the corners of a curved path.)

The per-moment structure (each sub-sample's image depends on its own pose only) is exposed
twice: `sample_jacobian` gives the 6-column blocks, and `mean_coverage` carries a
`jax.custom_jvp` that uses them, so that `jax.jacfwd` / `jax.linearize` of anything built
on it costs one block Jacobian per sub-sample (in closed form,
`coverage.coverage_kernel_jac`, evaluated only on the sample's ring of partly covered
pixels, `RayGrid.ring`) and one scatter of the rings, instead of one render per parameter;
`mean_coverage_jacobian` gives the dense image Jacobian along given pose tangents directly
(the fit's LM uses it).

Accuracy (tests/test_render.py, experiments/bench_render.py). Against a truth of hard
edges, 8 × 8 supersampling and 32 sub-samples per moment, on the canonical 64 × 64 crops
(f ≈ 2500 px, k1 ≈ −0.12, k2 ≈ 0.05, 5 mm dot at ≈ 1000 mm, background 20, contrast 180,
16 moments), the defaults — edge="box", supersample=1, substeps=4 — stay within 0.5 % of
the contrast for 3–30 px of blur (docs/design/rendering.md has the figures). Known limit:
a dot seen within ~2° of edge-on is a sliver narrower than a pixel, whose two edges share
pixels; the one-edge pixel model over-covers it (up to ~2× the light at 89°; 1 % at 85°).

Speed. The per-pixel work is scalar arithmetic on component planes, fused by XLA into a
few loops; with `RayGrid.patch` (see `patch_for`) each sub-sample is evaluated only in a
patch around its projected centre, which equals the full evaluation exactly when the
patch holds the dot (coverage is exactly 0 beyond one pixel outside the edge). On the
canonical two 64 × 64 crops, 16 moments × 4 sub-samples, float64, 2 CPU cores:
render ≈ 2 ms, full 96-column Jacobian ≈ 27 ms, 16× faster than plain `jax.jacfwd`
(`python experiments/bench_render.py`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ..autodiff import all_zero, instantiate, is_zero
from .coverage import check_edge, coverage_kernel, coverage_kernel_jac, ray_planes, sharp_coverage
from .exposure import substep_poses
from .rays import RayGrid, patch_shape, ring_size
from .target import DotTarget, Photometry

__all__ = [
    "mean_coverage",
    "sample_jacobian",
    "mean_coverage_jacobian",
    "coverage_samples",
    "sharp_image",
    "blurred_image",
    "render_smp",
]


def _patch_starts(grid: RayGrid, D_sub, hp: int, wp: int):
    """Top-left (row, col) of each sub-sample's patch, centred on the dot's projection.

    The projection uses the grid's own rays: with distortion undone, a pixel's coordinate
    is linear in its ray direction (u = a · d for a pinhole), so a least-squares fit of
    (u, v, 1) on the pixel-centre rays gives P with (u z, v z, z) ≈ P (X − C) across the
    crop, to a fraction of a pixel. Integer positions: no derivative flows through them.
    """
    h, w = grid.shape
    if (hp, wp) == (h, w):
        z = jnp.zeros(D_sub.shape[0], jnp.int32)
        return z, z
    d = jax.lax.stop_gradient(jnp.mean(grid.dirs, axis=2)).reshape(-1, 3)
    rows, cols = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    rhs = np.stack([cols.ravel(), rows.ravel(), np.ones(h * w)], axis=-1).astype(d.dtype)
    # Normal equations, columns scaled to unit norm for conditioning (3 × 3, well posed:
    # the rays span a cone, not a plane through the origin).
    sc = 1.0 / jnp.sqrt(jnp.sum(d * d, axis=0))
    ds = d * sc
    P = (jnp.linalg.solve(ds.T @ ds, ds.T @ jnp.asarray(rhs)) * sc[:, None]).T  # (3, 3)
    q = (jax.lax.stop_gradient(D_sub) - jax.lax.stop_gradient(grid.origin)) @ P.T
    zq = q[:, 2]
    front = jnp.isfinite(zq) & (zq > 1e-9)
    zq = jnp.where(front, zq, 1.0)
    uc = jnp.where(front, q[:, 0] / zq, 0.5 * (w - 1))
    vc = jnp.where(front, q[:, 1] / zq, 0.5 * (h - 1))
    big = 4.0 * (h + w)  # keep the float → int conversion in range
    i0 = jnp.round(jnp.clip(vc, -big, big) - 0.5 * (hp - 1))
    j0 = jnp.round(jnp.clip(uc, -big, big) - 0.5 * (wp - 1))
    i0 = jnp.clip(i0, 0, h - hp).astype(jnp.int32)
    j0 = jnp.clip(j0, 0, w - wp).astype(jnp.int32)
    return i0, j0


def _chunk_size(m: int, most: int) -> int:
    """The largest divisor of m that is ≤ most: sub-samples evaluated together."""
    return next(c for c in range(min(m, most), 0, -1) if m % c == 0)


def _ring_indices(mask, size: int):
    """The positions of the first `size` True entries of a flat mask (padded with 0) and
    how many there are: a cumulative sum and one scatter (`jnp.nonzero(size=)` does the
    same ~1.4× slower here)."""
    pos = jnp.cumsum(mask) - 1
    slot = jnp.where(mask & (pos < size), pos, size)  # the rest → a spare slot, dropped
    idx = jnp.zeros(size + 1, jnp.int32).at[slot].set(jnp.arange(mask.shape[0], dtype=jnp.int32))
    return idx[:size], pos[-1] + 1


def _scan_samples(
    grid: RayGrid, target: DotTarget, r_sub, D_sub, edge: str, *, jac=False, each=False
):
    """Evaluate every sub-sample in its patch and place the results in the crop.

    Returns (Σ_k cov_k (H, W), Jacobian or None, cov (M, H, W) or None): the sum over
    sub-samples; with jac=True each sample's pose Jacobian at the pixels where it is not
    zero, (N (M, 5, K), pixel (M, K), T5 (M, 5, 6)): ∂cov_k[pixel[k, j]]/∂(r_k, D_k) =
    Σ_q N[k, q, j] T5[k, q] (the natural form of `coverage_kernel_jac`; unused slots
    have N = 0; pixel is the flat index into the crop); with each=True each sample's
    coverage. A `lax.scan` over chunks of a few sub-samples keeps every intermediate of
    the kernel in cache and places patches in place (dynamic_update_slice): the
    gather/scatter forms of the same thing are several times slower on CPU.

    The Jacobian is evaluated only on each sample's ring of partly covered pixels
    (`ring_size`), found from its coverage: about 5 % of a patch's pixels (≤ 100 of
    44 × 44 at 15 px of blur), where the closed-form kernel is ~20 array operations
    a pixel.
    """
    h, w = grid.shape
    hp, wp = patch_shape(grid)
    planes, ok = ray_planes(grid)
    m = r_sub.shape[0]
    i0, j0 = _patch_starts(grid, D_sub, hp, wp)
    # Measured on 2 CPU cores, 64 sub-samples of a 36 × 36 patch: one sample a step is
    # fastest for the image; the Jacobian's gathers and kernel want more (8).
    c = _chunk_size(m, 8 if jac else 1)
    n = m // c
    dtype = planes.dtype
    z = jnp.zeros((), jnp.int32)
    origin, radius = grid.origin, target.radius_mm
    K = ring_size(grid)

    def patch(i, j):
        pp = jax.lax.dynamic_slice(planes, (z, z, i, j), planes.shape[:2] + (hp, wp))
        okp = jax.lax.dynamic_slice(ok, (z, i, j), ok.shape[:1] + (hp, wp))
        return pp, okp

    flat_planes = planes.reshape(-1, h * w)  # (9 S, H W): gathered from by crop pixel
    flat_ok = ok.reshape(-1, h * w)

    def ring_jacobian(cov, ii, jj, rr, DD):
        # The partly covered pixels of each patch, as crop pixels; their planes
        # (9, S, 1, K) straight from the grid (3× faster than from the patch slices).
        flat = (cov > 0.0) & (cov < 1.0)
        idx, count = jax.vmap(lambda f: _ring_indices(f, K))(flat.reshape(c, -1))
        pixel = (ii[:, None] + idx // wp) * w + jj[:, None] + idx % wp
        pg = jnp.moveaxis(flat_planes[:, pixel], 1, 0).reshape((c,) + planes.shape[:2] + (1, K))
        okg = jnp.moveaxis(flat_ok[:, pixel], 1, 0).reshape((c,) + ok.shape[:1] + (1, K))
        kern = lambda p, k, r, D: coverage_kernel_jac(p, k, origin, radius, r, D)  # noqa: E731
        blk, T5 = jax.vmap(kern)(pg, okg, rr, DD)
        used = jnp.arange(K)[None, :] < count[:, None]
        return jnp.where(used[:, None], blk[:, :, 0], 0.0), pixel, T5

    def body(carry, x):
        acc, C = carry
        rr, DD, ii, jj, kk = x
        pp, okp = jax.vmap(patch)(ii, jj)
        kern = lambda p, k, r, D: coverage_kernel(p, k, origin, radius, r, D, edge)  # noqa: E731
        cov = jax.vmap(kern)(pp, okp, rr, DD)
        for q in range(c):
            at = (ii[q], jj[q])
            acc = jax.lax.dynamic_update_slice(
                acc, jax.lax.dynamic_slice(acc, at, (hp, wp)) + cov[q], at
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
    from `_scan_samples`'s ring Jacobian (a scatter-add of each sample's ring)."""
    N, pixel, T5 = jac
    m = N.shape[0]
    # Each sample's tangents in natural coordinates (M, 5, P), then per ring pixel.
    G = jnp.einsum("mqj,mjp->mqp", T5, dpose)
    vals = jnp.einsum("mqk,mqp->mkp", N, G).reshape(-1, dpose.shape[-1])
    return jnp.zeros((size, dpose.shape[-1]), N.dtype).at[pixel.reshape(-1)].add(vals) / m


def coverage_samples(
    grid: RayGrid,
    target: DotTarget,
    r_sub: Float[Array, "M 3"],
    D_sub: Float[Array, "M 3"],
    edge: str,
) -> Float[Array, "M H W"]:
    """Every sub-sample's coverage over the whole crop (M, H, W), each evaluated in its
    patch as `mean_coverage` evaluates them before it averages."""
    return _scan_samples(grid, target, r_sub, D_sub, edge, each=True)[2]


def sample_jacobian(
    grid: RayGrid, target: DotTarget, r_sub: Float[Array, "M 3"], D_sub: Float[Array, "M 3"]
) -> tuple[Float[Array, "M H W"], Float[Array, "M H W 6"]]:
    """Each sub-sample's coverage and its 6-column Jacobian block ∂cov/∂(r, D).

    Sub-sample k's image depends on its own pose only, so the Jacobian of the mean image
    is these blocks side by side (divided by M). Each block is computed in closed form
    (`coverage_kernel_jac`: the chain rule written out per pixel, equal to forward-mode
    AD to rounding) instead of one render per parameter. With `grid.patch` set, only
    each sample's patch is evaluated; the rest of the blocks is exactly zero.
    """
    r_sub = jnp.asarray(r_sub)
    D_sub = jnp.asarray(D_sub)
    _, (N, pixel, T5), C = _scan_samples(grid, target, r_sub, D_sub, "box", jac=True, each=True)
    m, (h, w) = r_sub.shape[0], grid.shape
    rows = jnp.broadcast_to(jnp.arange(m)[:, None], pixel.shape)
    blocks = (
        jnp.zeros((m, h * w, 6), N.dtype).at[rows, pixel].add(jnp.einsum("mqk,mqj->mkj", N, T5))
    )
    return C, blocks.reshape(m, h, w, 6)


def mean_coverage_jacobian(
    grid: RayGrid,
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
    acc, jac, _ = _scan_samples(grid, target, r_sub, D_sub, "box", jac=True)
    h, w = grid.shape
    J = _pose_tangents(jac, jnp.asarray(dpose), h * w)
    return acc / r_sub.shape[0], J.reshape(h, w, -1)


def _mean_coverage_primal(grid, target, r_sub, D_sub, edge):
    return _scan_samples(grid, target, r_sub, D_sub, edge)[0] / r_sub.shape[0]


@jax.custom_jvp
def _mean_coverage_fast(grid, target, r_sub, D_sub):
    return _mean_coverage_primal(grid, target, r_sub, D_sub, "box")


def _mean_coverage_fast_jvp(primals, tangents):
    grid, target, r_sub, D_sub = primals
    dgrid, dtarget, dr, dD = tangents
    if is_zero(dr) and is_zero(dD):
        out = _mean_coverage_primal(grid, target, r_sub, D_sub, "box")
        tangent = jnp.zeros_like(out)
    else:
        dr = jnp.zeros_like(r_sub) if is_zero(dr) else dr
        dD = jnp.zeros_like(D_sub) if is_zero(dD) else dD
        dpose = jnp.concatenate([dr, dD], axis=-1)[..., None]  # (M, 6, 1)
        # Under jacfwd / vmap of this rule the kernel's planes are primal-only, computed
        # once; only the tangent products and the ring scatter carry the batch.
        out, tangent = mean_coverage_jacobian(grid, target, r_sub, D_sub, dpose)
        tangent = tangent[..., 0]
    # The camera and target enter through the plain forward-mode rule; with
    # symbolic_zeros their (usual) zero tangents cost nothing.
    if not all_zero((dgrid, dtarget)):
        _, t2 = jax.jvp(
            lambda c, tg: _mean_coverage_primal(c, tg, r_sub, D_sub, "box"),
            (grid, target),
            instantiate((dgrid, dtarget), (grid, target)),
        )
        tangent = tangent + t2
    return out, tangent


_mean_coverage_fast.defjvp(_mean_coverage_fast_jvp, symbolic_zeros=True)


def mean_coverage(
    grid: RayGrid,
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
    forward/reverse-mode AD to rounding. With `grid.patch` set, each sample is evaluated
    only in its patch (equal to the full evaluation when the patch holds the dot).
    jacobian="generic" skips both: a plain average of `sharp_coverage` over the whole crop,
    differentiated by ordinary AD (the baseline the block structure is measured against).
    """
    check_edge(edge)
    if jacobian not in ("block", "generic"):
        raise ValueError(f"`jacobian={jacobian!r}` must be 'block' or 'generic'")
    r_sub = jnp.asarray(r_sub)
    D_sub = jnp.asarray(D_sub)
    if jacobian == "generic":
        return jnp.mean(
            jax.vmap(lambda r, D: sharp_coverage(grid, target, r, D, edge=edge))(r_sub, D_sub),
            axis=0,
        )
    if edge == "box":
        return _mean_coverage_fast(grid, target, r_sub, D_sub)
    return _mean_coverage_primal(grid, target, r_sub, D_sub, edge)


def sharp_image(
    grid: RayGrid,
    target: DotTarget,
    photometry: Photometry,
    r: Float[ArrayLike, "3"],
    D: Float[ArrayLike, "3"],
    *,
    psf_radius: int = 0,
) -> Float[Array, "H W"]:
    """I_i = g(A, k1, k2, p1, p2, R, t, r_i, D_i), eq. 18, in gray levels."""
    return photometry.apply(sharp_coverage(grid, target, r, D), psf_radius)


def blurred_image(
    grid: RayGrid,
    target: DotTarget,
    photometry: Photometry,
    r_sub: Float[ArrayLike, "M 3"],
    D_sub: Float[ArrayLike, "M 3"],
    *,
    psf_radius: int = 0,
    edge: str = "box",
) -> Float[Array, "H W"]:
    """B = 1/M Σ_k g(…, r_k, D_k) over given (sub-sample) poses: eqs. 19–20."""
    return photometry.apply(mean_coverage(grid, target, r_sub, D_sub, edge=edge), psf_radius)


def render_smp(
    grid: RayGrid,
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
    return blurred_image(grid, target, photometry, r_sub, D_sub, psf_radius=psf_radius, edge=edge)
