"""Deblurring a crop once its path is known: the blur is linear in the sharp image (eq. 19–20).

Given the per-moment poses, every pixel of the blurred crop is the average, over the exposure
sub-samples k (and the pixel's supersamples), of the sharp image at the point that pixel sees
at moment k. With the sharp image discretised (a texture on the target plane, bilinearly
interpolated), that is B = R x with a sparse R, which :func:`jaxblur.relax.sirt` (eq. 11)
inverts with a relaxation factor ω.

Two operators, both :class:`BlurOperator`:

- :func:`smp_operator` — the paper's SMP model: x is a texture on the target plane (mm grid),
  sampled through each pixel's exact (distorted) ray at each sub-sample pose
  (``jaxblur.render.intersect_plane``).
- :func:`pmp_operator` — the traditional PMP model (eqs. 12–15): x is the sharp image at the
  reference moment on the crop's own pixel grid, and B is the average of its homography warps
  (lens distortion ignored), as ``jaxblur.render.pmp_image`` renders it.

R is stored as padded sparse rows ("ELL": each output pixel lists its input indices and
weights) together with its transpose in the same form, so that both R x and Rᵀ r are gathers:
``jax.linear_transpose`` of a gather is a scatter-add, which XLA runs serially on CPU. The
column sums Σ_s r_si² of eq. (11) are computed exactly from the merged entries. Operators are
built eagerly (the sparsity pattern sets array sizes); the solve jits and vmaps, over factors
and, after :func:`stack_operators`, over crops.

Many relaxation factors: pass them to :func:`sirt_deblur` as a 1-D ``omega``. The F iterates
are then one (texels, F) array, factor axis last, and each stored entry of R is one gather of
a contiguous row of F values (the F factors ride in SIMD lanes) instead of F scalar gathers,
which is what ``jax.vmap`` over ``omega`` gives (it puts the batch axis first): ≈ 10× faster
(``experiments/relaxation_sweep.py``, docs/results.md). R stores its per-moment bilinear
weights merged per pixel (≈ 29 gathers a pixel instead of 64).
"""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from . import relax
from .camera import Camera
from .render import RayGrid, intersect_plane, pmp_coordinates

__all__ = [
    "BlurOperator",
    "TextureGrid",
    "smp_operator",
    "pmp_operator",
    "stack_operators",
    "sirt_deblur",
]


def _ell_apply(
    idx: Int[Array, "M P"], wgt: Float[Array, "M P"], x: Float[Array, "N C"]
) -> Float[Array, "M C"]:
    """Σ_p wgt[:, p] · x[idx[:, p]] for a padded sparse matrix and C columns, x row-major.

    One gather per slot p, each of whole rows of x (C contiguous values), accumulated slot by
    slot: XLA fuses the slots into one loop over the output rows. The same sum as one gather
    of (M, P, C) followed by a reduction, without materialising M·P·C values (30 MB for the
    64×64 deblur at C = 32, 6× slower measured).
    """
    acc = wgt[:, :1] * x[idx[:, 0]]
    for p in range(1, idx.shape[1]):
        acc = acc + wgt[:, p : p + 1] * x[idx[:, p]]
    return acc


class BlurOperator(eqx.Module):
    """A sparse linear map x (in_shape) → B (out_shape), with its transpose, as padded rows.

    ``B.ravel()[s] = Σ_p wgt[s, p] · x.ravel()[idx[s, p]]``; ``idx_t``/``wgt_t`` hold Rᵀ the
    same way; ``col_sq`` is Σ_s r_si² (eq. 11's weights), shaped like x. Padding entries have
    index 0 and weight 0. Leading batch axes (from :func:`stack_operators`) are for ``vmap``.

    Both ``op(x)`` and ``op.transpose(r)`` also take trailing axes, which ride along (R acts on
    each trailing column): x of shape (*in_shape, *cols) → (*out_shape, *cols). With a
    trailing axis of F factors each entry costs one gather of F contiguous values.
    """

    idx: Int[Array, "*batch M P"]
    wgt: Float[Array, "*batch M P"]
    idx_t: Int[Array, "*batch N Q"]
    wgt_t: Float[Array, "*batch N Q"]
    col_sq: Float[Array, "..."]
    in_shape: tuple[int, ...] = eqx.field(static=True)
    out_shape: tuple[int, ...] = eqx.field(static=True)

    def __call__(self, x: Float[Array, "*in_cols"]) -> Float[Array, "*out_cols"]:
        return self._apply(self.idx, self.wgt, x, self.in_shape, self.out_shape)

    def transpose(self, r: Float[Array, "*out_cols"]) -> Float[Array, "*in_cols"]:
        return self._apply(self.idx_t, self.wgt_t, r, self.out_shape, self.in_shape)

    @staticmethod
    def _apply(idx, wgt, x, from_shape, to_shape):
        cols = x.shape[len(from_shape) :]
        if not cols:
            # One vector (also each one under jax.vmap, which batches it in front): one gather
            # and a reduction. The slot-by-slot form, vmapped, lets XLA fuse the producer
            # of x into every slot's gather (measured 10× slower).
            return jnp.sum(x.reshape(-1)[idx] * wgt, axis=-1).reshape(to_shape)
        n = int(np.prod(from_shape))
        out = _ell_apply(idx, wgt, x.reshape(n, -1))
        return out.reshape(to_shape + cols)

    def as_matrix(self) -> Float[Array, "M N"]:
        """Dense R (for tests and small problems)."""
        m, n = int(np.prod(self.out_shape)), int(np.prod(self.in_shape))
        rows = jnp.broadcast_to(jnp.arange(m)[:, None], self.idx.shape)
        return jnp.zeros((m, n), self.wgt.dtype).at[rows, self.idx].add(self.wgt)


def _ell(keys_major, keys_minor, vals, n_major):
    """Padded rows from (major, minor, value) triples already merged and sorted by major."""
    counts = np.bincount(keys_major, minlength=n_major)
    width = max(int(counts.max(initial=0)), 1)
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    pos = np.arange(len(keys_major)) - start[keys_major]
    idx = np.zeros((n_major, width), np.int32)
    wgt = np.zeros((n_major, width))
    idx[keys_major, pos] = keys_minor
    wgt[keys_major, pos] = vals
    return idx, wgt


def _from_entries(rows, cols, vals, out_shape, in_shape) -> BlurOperator:
    """Build a BlurOperator from COO entries (duplicates summed, zeros dropped)."""
    m, n = int(np.prod(out_shape)), int(np.prod(in_shape))
    rows, cols, vals = (np.asarray(a).ravel() for a in (rows, cols, vals))
    keep = vals != 0
    key = rows[keep].astype(np.int64) * n + cols[keep]
    uniq, inv = np.unique(key, return_inverse=True)  # sorted by row, then column
    merged = np.bincount(inv.ravel(), weights=vals[keep])
    r_u, c_u = uniq // n, uniq % n
    idx, wgt = _ell(r_u, c_u, merged, m)
    order = np.lexsort((r_u, c_u))
    idx_t, wgt_t = _ell(c_u[order], r_u[order], merged[order], n)
    col_sq = np.bincount(c_u, weights=merged**2, minlength=n).reshape(in_shape)
    return BlurOperator(
        jnp.asarray(idx),
        jnp.asarray(wgt),
        jnp.asarray(idx_t),
        jnp.asarray(wgt_t),
        jnp.asarray(col_sq),
        tuple(in_shape),
        tuple(out_shape),
    )


def _bilinear_entries(coords, valid, grid_shape, weight):
    """COO entries of bilinear sampling: coords (..., 2) = (col, row) in grid units for each
    output row (leading axis of ``coords`` after reshaping to (M, K, 2))."""
    gh, gw = grid_shape
    c, r = coords[..., 0], coords[..., 1]
    c0, r0 = np.floor(c), np.floor(r)
    a, b = c - c0, r - r0
    rows_out, cols_out, vals_out = [], [], []
    m = coords.shape[0]
    out_row = np.broadcast_to(np.arange(m).reshape((m,) + (1,) * (coords.ndim - 2)), c.shape)
    for dc, dr, w in (
        (0, 0, (1 - a) * (1 - b)),
        (1, 0, a * (1 - b)),
        (0, 1, (1 - a) * b),
        (1, 1, a * b),
    ):
        cc, rr = (c0 + dc).astype(np.int64), (r0 + dr).astype(np.int64)
        inside = valid & (cc >= 0) & (cc < gw) & (rr >= 0) & (rr < gh)
        rows_out.append(out_row)
        cols_out.append(np.where(inside, rr * gw + cc, 0))
        vals_out.append(np.where(inside, w * weight, 0.0))
    return np.stack(rows_out), np.stack(cols_out), np.stack(vals_out)


class TextureGrid(eqx.Module):
    """A texture on the target plane: shape (rows, cols) texels of ``texel_mm``, texel (0, 0)
    centred at ``origin_mm`` = (X, Y), rows along +Y. Outside the grid the texture is 0, so
    subtract the background from the image first, or make the grid cover all that is seen."""

    origin_mm: tuple[float, float] = eqx.field(static=True)
    texel_mm: float = eqx.field(static=True)
    shape: tuple[int, int] = eqx.field(static=True)

    @classmethod
    def centred(cls, half_width_mm: float, texels: int) -> "TextureGrid":
        """A square grid of texels × texels over [−half_width_mm, half_width_mm]²."""
        step = 2 * half_width_mm / texels
        o = -half_width_mm + step / 2
        return cls((o, o), step, (int(texels), int(texels)))


def smp_operator(
    crop: RayGrid,
    r_sub: Float[ArrayLike, "K 3"],
    D_sub: Float[ArrayLike, "K 3"],
    grid: TextureGrid,
) -> BlurOperator:
    """The SMP blur (eqs. 16–20) as a linear map: texture on the target plane → blurred crop.

    Pixel (h, w) of the result is the mean, over the K sub-sample poses (``r_sub``, ``D_sub``,
    e.g. from ``jaxblur.render.substep_poses``) and the crop's supersamples, of the texture
    bilinearly interpolated at the plane point the ray meets (``intersect_plane``); rays that
    miss the plane contribute 0.
    """
    r_sub, D_sub = jnp.asarray(r_sub), jnp.asarray(D_sub)
    p, _, _, valid = jax.vmap(lambda r, D: intersect_plane(crop, r, D))(r_sub, D_sub)
    p, valid = np.asarray(p), np.asarray(valid) & np.asarray(crop.ok)[None]  # (K, H, W, S, ·)
    k, h, w, s = valid.shape
    coords = (p - np.asarray(grid.origin_mm)) / grid.texel_mm  # (col, row) in texel units
    coords = np.moveaxis(coords, 0, 2).reshape(h * w, k * s, 2)
    valid = np.moveaxis(valid, 0, 2).reshape(h * w, k * s)
    rows, cols, vals = _bilinear_entries(coords, valid, grid.shape, 1.0 / (k * s))
    return _from_entries(rows, cols, vals, (h, w), grid.shape)


def pmp_operator(
    crop: RayGrid,
    camera: Camera,
    r: Float[ArrayLike, "N 3"],
    D: Float[ArrayLike, "N 3"],
    *,
    reference: int | None = None,
) -> BlurOperator:
    """The PMP blur (eqs. 12–15) as a linear map: reference-moment image → blurred crop.

    B(u) = 1/N Σ_i I₀(H_i u) with H_i = H_ref · H_i⁻¹ the plane homographies between moment i
    and the reference moment (default the middle one), applied to pixel coordinates as the
    PMP model does (no lens distortion); I₀ is bilinearly interpolated, 0 outside the crop.
    The same warps as ``jaxblur.render.pmp_image`` (``jaxblur.render.pmp_coordinates``).
    """
    _, local = pmp_coordinates(crop, camera, r, D, reference=reference)
    local = np.asarray(local)  # (N, H, W, 2)
    n = local.shape[0]
    h, w = crop.shape
    coords = np.moveaxis(local, 0, 2).reshape(h * w, n, 2)
    rows, cols, vals = _bilinear_entries(coords, np.ones(coords.shape[:2], bool), (h, w), 1 / n)
    return _from_entries(rows, cols, vals, (h, w), (h, w))


def stack_operators(ops: list[BlurOperator]) -> BlurOperator:
    """Pad operators of equal shapes to a common row width and stack them, for ``jax.vmap``."""
    if len({(o.in_shape, o.out_shape) for o in ops}) != 1:
        raise ValueError("`stack_operators(ops)` needs operators of equal in/out shapes.")
    p = max(o.idx.shape[-1] for o in ops)
    q = max(o.idx_t.shape[-1] for o in ops)

    def pad(a, width):
        return jnp.pad(a, [(0, 0)] * (a.ndim - 1) + [(0, width - a.shape[-1])])

    return BlurOperator(
        jnp.stack([pad(o.idx, p) for o in ops]),
        jnp.stack([pad(o.wgt, p) for o in ops]),
        jnp.stack([pad(o.idx_t, q) for o in ops]),
        jnp.stack([pad(o.wgt_t, q) for o in ops]),
        jnp.stack([o.col_sq for o in ops]),
        ops[0].in_shape,
        ops[0].out_shape,
    )


def sirt_deblur(
    op: BlurOperator,
    blurred: Float[ArrayLike, "*out"],
    *,
    omega: float | Float[ArrayLike, ""] | Float[ArrayLike, " F"],
    max_steps: int,
    x0: Float[ArrayLike, "*in"] | None = None,
    rtol: float = 0.0,
    atol: float = 0.0,
    record_residuals: bool = True,
    throw: bool = False,
) -> relax.RelaxSolution:
    """Recover the sharp image x with B = R x by SIRT (eq. 11) with relaxation factor ω:
    x_i ← x_i + ω / Σ_s r_si² · Σ_s r_si (B_s − R_s x), with the exact column sums ``op.col_sq``.

    Returns :func:`jaxblur.relax.sirt`'s solution: ``.value`` the sharp image (``op.in_shape``),
    ``.stats["residual_norms"]`` the history of ||B − R x_k||. Texels no pixel sees keep their
    initial value (0 by default).

    ``omega`` a 1-D array of F factors runs all F solves together, factor axis last
    (:func:`jaxblur.relax.sirt_factors`): the outputs gain a leading axis of F, equal to
    ``jax.vmap`` over scalar factors but ≈ 10× faster on CPU (see the module docstring).
    A scalar ``omega`` can be vmapped over (and over crops with :func:`stack_operators`).
    """
    dtype = jnp.result_type(op.wgt.dtype, float)
    if x0 is None:
        x0 = jnp.zeros(op.in_shape, dtype)
    stop = dict(
        max_steps=max_steps, rtol=rtol, atol=atol, record_residuals=record_residuals, throw=throw
    )
    if jnp.ndim(omega) == 1:
        # Flat texels and pixels: with a (texels, F) carry rather than (rows, cols, F), XLA's
        # CPU backend fuses each sweep's gathers into one loop (measured 4× faster).
        n = int(np.prod(op.in_shape))
        flat = dataclasses.replace(
            op,
            col_sq=op.col_sq.reshape(n),
            in_shape=(n,),
            out_shape=(int(np.prod(op.out_shape)),),
        )
        sol = relax.sirt_factors(
            flat,
            jnp.ravel(jnp.asarray(blurred)),
            omegas=omega,
            x_like=jax.ShapeDtypeStruct((n,), dtype),
            x0=jnp.ravel(jnp.asarray(x0)),
            col_sq_norms=flat.col_sq,
            RT=flat.transpose,
            **stop,
        )
        return dataclasses.replace(sol, value=sol.value.reshape((-1,) + op.in_shape))
    return relax.sirt(
        op,
        blurred,
        omega=omega,
        x0=x0,
        col_sq_norms=op.col_sq,
        RT=op.transpose,
        **stop,
    )
