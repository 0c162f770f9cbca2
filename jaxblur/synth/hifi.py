"""The high-fidelity renderer of synthetic captures, the gray levels and the noise.

See the package's docstring for how it differs from the fit's model (`render.render_smp`).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import cv2
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, UInt

from ..camera import Camera, StereoRig
from ..render import make_ray_grid
from ..rotation import euler_to_matrix
from .scene import IMAGE_SIZE, NOISE_STREAM, RADIUS_MM, HelicalPath, PathTruth, path_bbox

__all__ = [
    "render_path_crop",
    "crop_box",
    "gray_levels",
    "render_clean",
    "add_noise",
    "render_capture",
]


def _largest_divisor(n: int, at_most: int) -> int:
    return max(d for d in range(1, min(n, at_most) + 1) if n % d == 0)


@functools.partial(jax.jit, static_argnames=("width", "height", "supersample", "time_samples"))
def _hifi_coverage(camera, radius_mm, path, *, width, height, supersample, time_samples):
    # The crop is taken at (0, 0) of a camera whose principal point is shifted by the crop's
    # offset, so that the offset is traced data and one compilation serves every position.
    grid = make_ray_grid(camera, 0, 0, width, height, supersample=supersample)
    d = grid.dirs.reshape(-1, 3)
    ok = grid.ok.reshape(-1)
    t = (jnp.arange(time_samples, dtype=d.dtype) + 0.5) / time_samples  # midpoint rule
    r, D = path.pose(t)
    Rm = euler_to_matrix(r)  # (T, 3, 3)
    o = jnp.einsum("tji,tj->ti", Rm, grid.origin - D)  # camera centre in each target frame
    R2 = radius_mm * radius_mm
    chunk = _largest_divisor(time_samples, 16)

    def body(acc, x):
        Rc, oc = x  # (chunk, 3, 3), (chunk, 3)

        # The hard-edge test of render.sharp_coverage(edge="hard"), written elementwise:
        # the generic code rotates the rays with a batched matmul (dirs @ R) that XLA's
        # CPU backend does not fuse, materialising (chunk, H, W, S, 3) arrays (measured
        # 15× slower on a 64×64 crop). Ray p = o + s d meets the plane Z = 0 at
        # s = −o_z / d_z; the point is inside the dot iff s > 0 and
        # |o_xy d_z − o_z d_xy|² < R² d_z² (multiplied through by d_z², no division).
        def comp(k):
            return (
                d[None, :, 0] * Rc[:, 0, k, None]
                + d[None, :, 1] * Rc[:, 1, k, None]
                + d[None, :, 2] * Rc[:, 2, k, None]
            )

        dx, dy, dz = comp(0), comp(1), comp(2)
        qx = oc[:, 0, None] * dz - oc[:, 2, None] * dx
        qy = oc[:, 1, None] * dz - oc[:, 2, None] * dy
        inside = (qx * qx + qy * qy < R2 * dz * dz) & (-oc[:, 2, None] * dz > 0) & ok[None]
        return acc + jnp.sum(inside, axis=0, dtype=jnp.int32), None

    acc, _ = jax.lax.scan(
        body,
        jnp.zeros(d.shape[0], jnp.int32),
        (Rm.reshape(-1, chunk, 3, 3), o.reshape(-1, chunk, 3)),
    )
    n = supersample * supersample
    return jnp.sum(acc.reshape(height, width, n), axis=-1) / (time_samples * n)


def _shift_camera(camera: Camera, u0: int, v0: int) -> Camera:
    """The camera whose pixel (u − u0, v − v0) is `camera`'s pixel (u, v)."""
    return eqx.tree_at(lambda c: (c.cx, c.cy), camera, (camera.cx - u0, camera.cy - v0))


def render_path_crop(
    camera: Camera,
    path: HelicalPath,
    u0: int,
    v0: int,
    width: int,
    height: int,
    *,
    radius_mm: float = RADIUS_MM,
    time_samples: int = 256,
    supersample: int = 8,
) -> Float[Array, "height width"]:
    """High-fidelity mean coverage of the pixels u0 ≤ u < u0 + width, v0 ≤ v < v0 + height.

    The dot's hard-edged disc (render's edge="hard") is point-sampled at supersample²
    sub-pixel points (with the camera's full distortion, through `render.make_ray_grid`) and
    at `time_samples` times spread evenly over the exposure on the continuous path, and
    the inside fractions are averaged. Memory stays bounded: time is scanned in chunks.
    """
    if time_samples < 1 or supersample < 1:
        raise ValueError(
            f"`render_path_crop` needs time_samples ≥ 1 and supersample ≥ 1, got "
            f"{time_samples}, {supersample}"
        )
    return _hifi_coverage(
        _shift_camera(camera, int(u0), int(v0)),
        jnp.asarray(radius_mm, camera.fx.dtype),
        path,
        width=int(width),
        height=int(height),
        supersample=int(supersample),
        time_samples=int(time_samples),
    )


def crop_box(bbox, size, shape=None, margin: int = 4, multiple: int = 16):
    """Integer crop (u0, v0, w, h) around a bbox: a margin, sizes rounded up to `multiple`
    (few distinct shapes, so few compilations), kept inside the image."""
    u0 = math.floor(bbox[0]) - margin
    v0 = math.floor(bbox[1]) - margin
    w = math.ceil(bbox[2]) + margin + 1 - u0
    h = math.ceil(bbox[3]) + margin + 1 - v0
    if shape is None:
        shape = (-(-w // multiple) * multiple, -(-h // multiple) * multiple)
    W, H = shape
    u0 -= (W - w) // 2
    v0 -= (H - h) // 2
    u0 = min(max(u0, 0), size[0] - W)
    v0 = min(max(v0, 0), size[1] - H)
    return u0, v0, W, H


# The sensor depths rendered, and the scale from 8-bit units to each one's levels:
# (2^bits − 1) / 255. 12-bit data is written in 16-bit files (levels 0–4095).
_SCALES = {8: 1.0, 12: 4095.0 / 255.0, 16: 257.0}


def _check_bits(bits: int) -> float:
    if bits not in _SCALES:
        raise ValueError(f"`bits={bits}` must be 8, 12 or 16")
    return _SCALES[bits]


def gray_levels(bits: int, polarity: str, background: float, contrast: float):
    """(background, contrast, scale) in the file's gray levels.

    Levels are given in 8-bit units, as the canonical scenario states them (background 20, dot 200);
    a 16-bit capture is the same scene on the finer scale (× 257 = 65535 / 255), a 12-bit
    one on × 4095 / 255 ≈ 16.06 (levels up to 4095, in 16-bit files). "dark" swaps the two
    levels (background 200, dot 20).
    """
    scale = _check_bits(bits)
    if polarity not in ("bright", "dark"):
        raise ValueError(f"`polarity={polarity!r}` must be 'bright' or 'dark'")
    if polarity == "dark":
        background, contrast = background + contrast, -contrast
    return background * scale, contrast * scale, scale


def _as_path(p) -> HelicalPath:
    return p.path if isinstance(p, PathTruth) else p


def render_clean(
    rig: StereoRig,
    paths: Sequence[HelicalPath | PathTruth],
    *,
    radius_mm: float = RADIUS_MM,
    bits: int = 8,
    polarity: str = "bright",
    background: float = 20.0,
    contrast: float = 180.0,
    time_samples: int = 256,
    supersample: int = 8,
    psf_sigma_px: float = 0.0,
) -> tuple[Float[np.ndarray, "H W"], Float[np.ndarray, "H W"]]:
    """Noise-free (left, right) float images, in the file's gray levels (see `render_capture`).

    Background everywhere, plus contrast × coverage in a crop around each dot's path
    (bounding box of its image + 4 px, rendered by `render_path_crop`). The dots' coverages
    add up: exact wherever no ray meets two dots at one instant, as for separate markers on
    one part (disjoint discs in one plane: `placement.random_pair`), whose streaks may
    overlap in the image while at each instant a pixel's sample sees one marker at most.
    Dots whose images overlap at one instant (one hiding another) would be counted twice.
    `psf_sigma_px` > 0 blurs the dots' light with a Gaussian of that σ (pixels) before it
    is added: the optics' blur, which the fit estimates as each camera's PSF
    (`fit.FitConfig.psf`; the whole image is filtered, so no crop clips it).
    """
    if not psf_sigma_px >= 0:
        raise ValueError(f"`psf_sigma_px={psf_sigma_px}` must be ≥ 0")
    bg, con, _ = gray_levels(bits, polarity, background, contrast)
    size = rig.image_size or IMAGE_SIZE
    paths = [_as_path(p) for p in paths]
    images = []
    for cam in rig.cameras:
        boxes = [crop_box(path_bbox(cam, p, radius_mm), size) for p in paths]
        images.append((cam, boxes))
    # One crop shape for all dots and both cameras: one compilation per capture.
    shape = (
        max([b[2] for _, bs in images for b in bs], default=16),
        max([b[3] for _, bs in images for b in bs], default=16),
    )
    out = []
    for cam, _ in images:
        img = np.zeros((size[1], size[0]), dtype=np.float64)
        for p in paths:
            u0, v0, w, h = crop_box(path_bbox(cam, p, radius_mm), size, shape)
            cov = render_path_crop(
                cam,
                p,
                u0,
                v0,
                w,
                h,
                radius_mm=radius_mm,
                time_samples=time_samples,
                supersample=supersample,
            )
            img[v0 : v0 + h, u0 : u0 + w] += con * np.asarray(cov)
        if psf_sigma_px > 0:
            k = 2 * math.ceil(4.0 * psf_sigma_px) + 1
            img = cv2.GaussianBlur(img, (k, k), psf_sigma_px, borderType=cv2.BORDER_REFLECT)
        out.append(bg + img)
    return out[0], out[1]


def add_noise(
    clean: Float[np.ndarray, "H W"],
    rng: np.random.Generator,
    *,
    bits: int = 8,
    noise_sigma: float = 2.0,
    shot_noise: bool = False,
    gain: float = 0.02,
) -> UInt[np.ndarray, "H W"]:
    """Read noise, optional shot noise, then rounding and clipping to `bits`: uint8 for 8,
    uint16 for 12 (levels 0–4095, a 12-bit sensor's clip) and 16.

    `clean` is in the file's gray levels; `noise_sigma` and `gain` are in 8-bit units (× 257
    for 16 bits, × 4095 / 255 for 12). Read noise is Gaussian with σ = noise_sigma; shot
    noise is the Gaussian approximation of Poisson noise, variance gain × signal (gain: gray
    levels per electron; 0.02 gives σ ≈ 2 at level 200).
    """
    scale = _check_bits(bits)
    if not noise_sigma >= 0 or not gain >= 0:
        raise ValueError(f"`noise_sigma={noise_sigma}` and `gain={gain}` must be ≥ 0")
    var = np.full(clean.shape, (noise_sigma * scale) ** 2)
    if shot_noise:
        var = var + gain * scale * np.maximum(clean, 0.0)
    noisy = clean + np.sqrt(var) * rng.standard_normal(clean.shape)
    top = 2**bits - 1
    return np.clip(np.rint(noisy), 0, top).astype(np.uint8 if bits == 8 else np.uint16)


def render_capture(
    rig: StereoRig,
    paths: Sequence[HelicalPath | PathTruth],
    *,
    seed: int,
    radius_mm: float = RADIUS_MM,
    bits: int = 8,
    polarity: str = "bright",
    background: float = 20.0,
    contrast: float = 180.0,
    noise_sigma: float = 2.0,
    shot_noise: bool = False,
    gain: float = 0.02,
    time_samples: int = 256,
    supersample: int = 8,
    psf_sigma_px: float = 0.0,
) -> tuple[UInt[np.ndarray, "H W"], UInt[np.ndarray, "H W"]]:
    """The (left, right) images of the dots on `paths`, quantised: uint8 or uint16 (H, W).

    Gray levels are in 8-bit units: bright dots are background + contrast (20 and 200
    by default) on `background`; polarity "dark" swaps the levels (dots of 20 on 200). For
    bits=16 every level and the noise are scaled by 257, for bits=12 by 4095 / 255 (and
    clipped at 4095: a contrast above 255 − background, 235 with the default background,
    saturates the dot's fully covered core). The images are rendered at high
    fidelity (`render_path_crop`: hard edge, supersample² samples per pixel, `time_samples`
    times on the continuous path), optionally blurred by the optics (`psf_sigma_px`, see
    `render_clean`), then `add_noise` with a generator seeded by `seed` (independent
    noise in the two images).
    """
    left, right = render_clean(
        rig,
        paths,
        radius_mm=radius_mm,
        bits=bits,
        polarity=polarity,
        background=background,
        contrast=contrast,
        time_samples=time_samples,
        supersample=supersample,
        psf_sigma_px=psf_sigma_px,
    )
    rng = np.random.default_rng([NOISE_STREAM, int(seed)])
    kw = dict(bits=bits, noise_sigma=noise_sigma, shot_noise=shot_noise, gain=gain)
    return add_noise(left, rng, **kw), add_noise(right, rng, **kw)
