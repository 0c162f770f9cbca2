"""Ray grids: the viewing rays of a crop's pixels, computed once, and their static sizes.

`make_ray_grid` undistorts every (sub-)pixel's ray through the camera's iterative inverse
distortion, with its exact derivatives in the pixel coordinates (the pixel's footprint on
the target plane), outside any optimisation loop: the rays do not depend on the poses.
`patch_for` and `ring_for` size a grid's evaluation patch and Jacobian ring for a dot's
positions; `patch_shape` and `ring_size` are the sizes the renderer then uses.
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

from .._exported import persistent_jit
from ..camera import Camera
from .target import DotTarget

__all__ = ["RayGrid", "make_ray_grid", "patch_for", "ring_for", "patch_shape", "ring_size"]


class RayGrid(eqx.Module):
    """The viewing rays of a rectangle of pixels of one camera, computed once.

    dirs[h, w, s] is the world-frame direction of sub-sample s of pixel (u0 + w, v0 + h);
    du, dv its derivatives with respect to the pixel coordinates u and v (they give the
    footprint of a pixel on the target plane, for exact anti-aliasing); origin the camera
    centre. ok is False where the camera's undistortion did not converge: those pixels
    render as background.

    patch (static): if set, each sub-sample's sharp image is evaluated only in a
    patch × patch block of pixels around the dot's projected centre (the rest of the
    crop is exactly 0 coverage there). It must hold the whole sharp dot plus its
    anti-aliasing footprint: use `patch_for`. None evaluates every pixel.

    ring (static): how many pixels per sub-sample the pose Jacobian is evaluated at (its
    ring of partly covered pixels; see `ring_for`). None: a bound from the patch, or
    without one from the crop's perimeter (`ring_size`).
    """

    origin: Float[Array, "3"]
    dirs: Float[Array, "H W S 3"]
    du: Float[Array, "H W S 3"]
    dv: Float[Array, "H W S 3"]
    ok: Bool[Array, "H W S"]
    u0: int = eqx.field(static=True)
    v0: int = eqx.field(static=True)
    supersample: int = eqx.field(static=True)
    patch: int | None = eqx.field(static=True, default=None)
    ring: int | None = eqx.field(static=True, default=None)

    def __check_init__(self):
        if self.patch is not None and not int(self.patch) >= 1:
            raise ValueError(f"`RayGrid(patch={self.patch})` must be a positive int or None")
        if self.ring is not None and not int(self.ring) >= 1:
            raise ValueError(f"`RayGrid(ring={self.ring})` must be a positive int or None")

    @property
    def shape(self) -> tuple[int, int]:
        return self.dirs.shape[0], self.dirs.shape[1]

    def with_patch(self, patch: int | None) -> RayGrid:
        """The same rays with another evaluation patch (see the class docstring)."""
        return dataclasses.replace(self, patch=None if patch is None else int(patch))

    def with_ring(self, ring: int | None) -> RayGrid:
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


def make_ray_grid(
    camera: Camera,
    u0: int,
    v0: int,
    width: int,
    height: int,
    *,
    supersample: int = 1,
    patch: int | None = None,
    ring: int | None = None,
) -> RayGrid:
    """Rays of the pixels u0 ≤ u < u0 + width, v0 ≤ v < v0 + height of `camera`.

    With `supersample` = s, each pixel is sampled on an s × s grid of sub-pixel points
    (centred on the pixel), each with a footprint of 1/s pixel. `patch`, `ring`: see
    `RayGrid` (`patch_for`, `ring_for` give safe sizes).
    """
    width, height, supersample = int(width), int(height), int(supersample)
    if width <= 0 or height <= 0:
        raise ValueError(
            f"`make_ray_grid` needs a crop of positive size, got width={width}, height={height}"
        )
    if supersample < 1:
        raise ValueError(f"`make_ray_grid(supersample={supersample})` must be ≥ 1")
    # The position as arrays (traced: one compilation a crop size), the sizes static.
    origin, d, du, dv, ok = _grid_rays(
        camera, jnp.asarray(int(u0)), jnp.asarray(int(v0)), width, height, supersample
    )
    return RayGrid(
        origin=origin,
        dirs=d,
        du=du,
        dv=dv,
        ok=ok,
        u0=int(u0),
        v0=int(v0),
        supersample=supersample,
        patch=None if patch is None else int(patch),
        ring=None if ring is None else int(ring),
    )


# Compiled once per crop size (the position is an argument): run eagerly, the
# undistortion's Newton loop dispatches op by op and a 64 × 64 crop takes seconds.
@persistent_jit
def _grid_rays(camera: Camera, u0, v0, width: int, height: int, supersample: int):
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
    uv_c = project_points(camera, D)
    uv_e = project_points(camera, pts)
    r_px = float(np.nanmax(np.linalg.norm(uv_e - uv_c[:, None, :], axis=-1)))
    if not np.isfinite(r_px):
        raise ValueError("a position projects to no finite pixel (behind the camera?)")
    return r_px


def patch_for(
    camera: Camera,
    target: DotTarget,
    D: Float[ArrayLike, "*N 3"],
    *,
    margin_px: float = 3.0,
    multiple: int = 4,
) -> int:
    """A safe `RayGrid.patch` for a dot of `target` at the positions D (concrete values).

    The largest projected radius of the dot over the positions (through the full camera
    model, any tilt: a sphere of the dot's radius bounds it), plus the anti-aliasing
    footprint and `margin_px` for the approximate centre, rounded up to a multiple of
    `multiple` (few distinct sizes, few recompilations). Called outside jit.
    """
    try:
        r_px = _radius_px(camera, target, D)
    except ValueError as err:
        raise ValueError(f"`patch_for`: {err}") from None
    # The patch is centred on the rounded centre: ±(size − 1)/2 − ½ must hold the radius,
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
    """A safe `RayGrid.ring` for a dot of `target` at the positions D (concrete values): the
    partly covered pixels of one sharp image, at most, with a margin (`_ring_pixels`).
    On the canonical captures (3–30 px of blur): 192, where the rings held ≤ 106.
    Called outside jit."""
    try:
        r_px = _radius_px(camera, target, D)
    except ValueError as err:
        raise ValueError(f"`ring_for`: {err}") from None
    return _ring_pixels(2.0 * math.pi * r_px, supersample)


@persistent_jit
def _project(camera: Camera, X):
    return camera.project(X)


def project_points(camera: Camera, X: Float[ArrayLike, "*N 3"]) -> np.ndarray:
    """`camera.project` of concrete points, jitted (eagerly, a dozen one-operation
    programs), as a NumPy array. For the sizes chosen outside the fit."""
    return np.asarray(_project(camera, jnp.asarray(np.asarray(X, dtype=float))))


def patch_shape(grid: RayGrid) -> tuple[int, int]:
    """(rows, columns) of each sub-sample's evaluation patch: `grid.patch` clipped to
    the crop, or the whole crop without one."""
    h, w = grid.shape
    if grid.patch is None:
        return h, w
    return min(int(grid.patch), h), min(int(grid.patch), w)


def ring_size(grid: RayGrid) -> int:
    """How many pixels of a patch the pose Jacobian is evaluated at, per sub-sample:
    `grid.ring`, or without it a bound on the dot's edge in the patch. A patch holds
    the whole dot (`patch_for`): its image radius is below (patch − 1)/2 − 1.2 px.
    Without a patch, a dot of any size: a convex edge inside the crop is no longer than
    the crop's perimeter."""
    hp, wp = patch_shape(grid)
    if grid.ring is not None:
        return min(hp * wp, int(grid.ring))
    if grid.patch is not None:
        edge = 2.0 * math.pi * max(0.5 * (min(hp, wp) - 1) - 1.2, 1.0)
    else:
        edge = 2.0 * (hp + wp)
    return min(hp * wp, _ring_pixels(edge, grid.supersample))
