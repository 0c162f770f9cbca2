"""Finding blurred dots in full stereo images, matching them left ↔ right, crops, path₀.

This is the edge of the library that meets real images (OpenCV + NumPy, not jitted):

1. `detect_blobs`: per image, a robust background level (median) and noise σ (MAD of
   neighbouring-pixel differences), a hysteresis threshold, connected components, and for each
   blob the intensity-weighted moments: centroid, principal axis, variances along and across it,
   hence the streak's length and end points.
2. `match_blobs`: left ↔ right pairs by the symmetric epipolar distance on undistorted
   coordinates, one-to-one (greedy by distance), checked for positive depth and, when the dot's
   radius is known, for an apparent size consistent with the triangulated depth.
3. `crop_window`: the crop of each image that the fit renders.
4. `initial_path`: a straight constant-speed path between the triangulated streak ends, the
   starting point of the fit.
5. `find_targets`: all of the above for a capture, with the reasons for what was skipped.

The streak model behind the moments: a uniform disk of radius ρ px swept at constant speed
along a segment of length L px has, about its centroid, variance L²/12 + ρ²/4 along the segment
and ρ²/4 across it (pixel integration adds 1/12 px² to both). So L = √(12 (var_major − var_minor))
and the ends are centroid ∓ L/2 · axis, whatever ρ is.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal, NamedTuple

import cv2
import numpy as np
from jaxtyping import ArrayLike, Float

from ._exported import persistent_jit
from .camera import StereoRig
from .render import moment_times
from .rotation import normal_to_euler, skew

__all__ = [
    "Blob",
    "Crop",
    "DetectionError",
    "Skipped",
    "Target",
    "TargetSearch",
    "crop_window",
    "detect_blobs",
    "epipolar_distance",
    "essential_matrix",
    "find_targets",
    "image_statistics",
    "initial_path",
    "match_blobs",
]

Polarity = Literal["bright", "dark"]


class DetectionError(ValueError):
    """No usable dot: none found in an image, or none matched between the two images."""


# ----------------------------------------------------------------------------- data


class Crop(NamedTuple):
    """A window of an image: columns u0 … u0 + width − 1, rows v0 … v0 + height − 1.

    Pixel (u, v) of the full image is pixel (u − u0, v − v0) of the crop (integer coordinates
    at pixel centres, as everywhere in jaxblur). `clipped` says the window was cut by the
    image border, i.e. the requested margin is not all there.
    """

    u0: int
    v0: int
    width: int
    height: int
    clipped: bool = False

    @property
    def offset(self) -> tuple[int, int]:
        """(u0, v0): add it to crop pixel coordinates to get full-image ones."""
        return (self.u0, self.v0)

    @property
    def slices(self) -> tuple[slice, slice]:
        """(rows, columns), so that ``image[crop.slices]`` is the crop."""
        return (slice(self.v0, self.v0 + self.height), slice(self.u0, self.u0 + self.width))


@dataclass(frozen=True)
class Blob:
    """One blurred dot in one image, from intensity-weighted moments. Pixels, (u, v) order.

    Attributes:
        centroid: (2,) weighted centroid.
        axis: (2,) unit principal (major) axis, oriented with u ≥ 0 (v > 0 when vertical).
        var_major, var_minor: weighted variances (px²) along and across `axis`.
        length: streak length L = √(12 max(var_major − var_minor, 0)).
        ends: (2, 2) the streak's end points centroid − L/2·axis and centroid + L/2·axis:
            estimates of the dot centre's image at the start and end of the exposure (which
            is which is not known from one blurred image).
        radius_px: apparent dot radius 2 √(var_minor − 1/12) (the 1/12 is pixel integration).
        bbox: (u0, v0, width, height) of the pixels used for the moments.
        area: pixels of the blob above the low (hysteresis) threshold.
        mass: Σ weights (gray levels × px).
        peak: extreme raw gray level in the blob (max for bright, min for dark dots).
        contrast: |peak − background|.
        background: local background level (median of the ring around the blob).
        noise_sigma: the image's robust noise σ.
        touches_border: the blob reaches (within the dilation) the image border, so part of it
            may be outside the image: moments, ends and any fit are biased.
        saturated: some pixel of the blob is clipped at the end of the range the dot drives it
            to (≥ the saturation level, 2^bit_depth − 1 by default, for bright dots, ≤ 0 for
            dark ones).
        polarity: "bright" or "dark".
    """

    centroid: np.ndarray
    axis: np.ndarray
    var_major: float
    var_minor: float
    length: float
    ends: np.ndarray
    radius_px: float
    bbox: tuple[int, int, int, int]
    area: int
    mass: float
    peak: float
    contrast: float
    background: float
    noise_sigma: float
    touches_border: bool
    saturated: bool
    polarity: str


@dataclass(frozen=True)
class Target:
    """A dot matched between the two images, with the crops the fit should use."""

    id: int
    left: Blob
    right: Blob
    crop_left: Crop
    crop_right: Crop
    epipolar_px: float  # symmetric epipolar distance of the two centroids
    ambiguous: bool  # another admissible left↔right pairing existed (False with a hint)
    size_ratio: float  # apparent radius / (f · radius_mm / depth), mean of both images
    hint: int | None = None  # index of the hint that selected it

    @property
    def touches_border(self) -> bool:
        return self.left.touches_border or self.right.touches_border

    @property
    def saturated(self) -> bool:
        return self.left.saturated or self.right.saturated

    @property
    def flags(self) -> tuple[str, ...]:
        """Reasons to distrust this target, for a warning; empty when there are none."""
        out = []
        if self.touches_border:
            out.append("touches_border")
        if self.saturated:
            out.append("saturated")
        if self.crop_left.clipped or self.crop_right.clipped:
            out.append("crop_clipped")
        if self.ambiguous:
            out.append("ambiguous")
        return tuple(out)


@dataclass(frozen=True)
class Skipped:
    """A dot or hint that did not give a target, and why (a sentence for a warning)."""

    reason: str
    left: Blob | None = None
    right: Blob | None = None
    hint: int | None = None


@dataclass(frozen=True)
class TargetSearch:
    """What `find_targets` found: matched targets, skipped dots and hints, all blobs."""

    targets: list[Target]
    skipped: list[Skipped]
    left_blobs: list[Blob] = field(default_factory=list)
    right_blobs: list[Blob] = field(default_factory=list)


# ----------------------------------------------------------------------------- detection


def _gray(image, name: str) -> np.ndarray:
    a = np.asarray(image)
    if a.ndim != 2:
        raise ValueError(f"{name}: expected a grayscale (H, W) image, got shape {a.shape}")
    if a.dtype.kind not in "uif":
        raise ValueError(f"{name}: expected a numeric image, got dtype {a.dtype}")
    return a


def _max_level(a: np.ndarray, bit_depth: int | None) -> float:
    """The top of the gray range. Inferred from an integer dtype; for floats (images read by
    `io` are float arrays of the captured gray levels) 255 unless values exceed it, then 65535."""
    if bit_depth is not None:
        if not 1 <= int(bit_depth) <= 32:
            raise ValueError(f"`bit_depth` must lie in [1, 32], got {bit_depth}")
        return float(2 ** int(bit_depth) - 1)
    if a.dtype.kind in "ui":
        return float(np.iinfo(a.dtype).max)
    return 255.0 if float(np.max(a)) <= 255.0 else 65535.0


def image_statistics(image: Float[ArrayLike, "H W"]) -> tuple[float, float]:
    """(background, noise σ) of an image, robust to the dots in it.

    The background is the median gray level (dots cover a small part of the image). σ is
    1.4826 · MAD of horizontal neighbour differences / √2: differences cancel slow shading
    that would inflate a MAD of the gray levels themselves, and the MAD ignores dot edges.
    """
    f = np.asarray(image, dtype=np.float64)
    exact = _integer_statistics(f) if f.size else None
    if exact is None:
        background = float(np.median(f))
        d = np.diff(f, axis=1).ravel()
        mad = float(np.median(np.abs(d - np.median(d)))) if d.size else None
    else:
        background, mad = exact
    return background, 0.0 if mad is None else 1.4826 * mad / math.sqrt(2.0)


def _histogram_median(counts: np.ndarray, n: int) -> int:
    """Twice the median of n integers 0, 1, … given their counts: the sum of the two
    middle order statistics (one twice for odd n), as `np.median` averages them."""
    cum = np.cumsum(counts)
    return int(np.searchsorted(cum, (n - 1) // 2, side="right")) + int(
        np.searchsorted(cum, n // 2, side="right")
    )


def _integer_statistics(f: np.ndarray) -> tuple[float, float | None] | None:
    """`image_statistics`' median and MAD by histograms where every gray level is an
    integer (what a camera writes): the same numbers as `np.median`'s sorts, a third of
    the time on a full frame (≈ 25 ms against 70 ms at 1920 × 1080). None otherwise; the
    MAD None where the image has one column."""
    lo, hi = float(f.min()), float(f.max())
    # Small integers throughout (NaN and ±inf fail too): every sum below is exact.
    if not (-(2.0**31) <= lo and hi <= 2.0**31 and hi - lo < 2**20):
        return None
    if not np.array_equal(f, np.rint(f)):
        return None
    i = (f - lo).astype(np.int32)
    background = _histogram_median(np.bincount(i.ravel()), i.size) / 2 + lo
    d = np.diff(i, axis=1)
    if d.size == 0:
        return background, None
    low = int(d.min())
    twice = _histogram_median(np.bincount((d - low).ravel()), d.size) + 2 * low
    # 2 |d − median(d)| is an integer: the MAD is a quarter of its histogram's sum.
    spread = np.abs(2 * d - twice)
    return background, _histogram_median(np.bincount(spread.ravel()), d.size) / 4


def _disk(radius: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))


def _moments(u: np.ndarray, v: np.ndarray, w: np.ndarray):
    m = float(np.sum(w))
    cu = float(np.sum(w * u)) / m
    cv = float(np.sum(w * v)) / m
    du, dv = u - cu, v - cv
    cov = (
        np.array(
            [[np.sum(w * du * du), np.sum(w * du * dv)], [np.sum(w * du * dv), np.sum(w * dv * dv)]]
        )
        / m
    )
    evals, evecs = np.linalg.eigh(cov)  # ascending
    axis = evecs[:, 1]
    # A deterministic sign: the blob does not say which way the dot moved.
    if axis[0] < 0 or (axis[0] == 0 and axis[1] < 0):
        axis = -axis
    return m, np.array([cu, cv]), axis, float(evals[1]), float(evals[0])


def detect_blobs(
    image: Float[ArrayLike, "H W"],
    polarity: Polarity = "bright",
    *,
    bit_depth: int | None = None,
    saturation: float | None = None,
    k_sigma: float = 5.0,
    contrast_fraction: float = 0.2,
    low_fraction: float = 0.02,
    min_area: int = 12,
    dilate_px: int = 2,
) -> list[Blob]:
    """Blurred dots in a full grayscale image, sorted by decreasing mass (empty if none).

    Hysteresis thresholds on the contrast c = I − background (bright) or background − I (dark):
    a blob is a connected component (8-connected) of c > low that holds at least `min_area`
    pixels of c > high, with

        high = max(k_sigma · σ, contrast_fraction · peak),  low = max(3σ, low_fraction · peak),

    σ from `image_statistics` and peak the largest contrast after a 3×3 median (hot pixels do
    not set it). The low threshold keeps the faint ends of a streak, where the dot covered a
    pixel for a short part of the exposure; the component is then dilated by `dilate_px` so the
    anti-aliased rim is in too. Moments use weights max(c_local, 0) over that support, with
    c_local against the median of a ring just outside it (the local background).

    Dots fainter than `contrast_fraction` of the brightest one are not found, and two streaks
    that touch form one blob (its length is then meaningless): raise the fraction or split the
    image. `saturation` is the level at and above which a pixel is clipped (a 12-bit camera
    in 16-bit files: 4095); by default 2^bit_depth − 1, with `bit_depth` (default: from the
    dtype, 8 for float images with values ≤ 255, else 16).
    """
    a = _gray(image, "image")
    if polarity not in ("bright", "dark"):
        raise ValueError(f'`polarity` must be "bright" or "dark", got {polarity!r}')
    if saturation is None:
        top = _max_level(a, bit_depth)
    elif not (math.isfinite(saturation) and saturation > 0):
        raise ValueError(f"`saturation` must be a finite level > 0, got {saturation}")
    else:
        top = float(saturation)
    f = a.astype(np.float64)
    H, W = f.shape
    background, sigma = image_statistics(f)
    sign = 1.0 if polarity == "bright" else -1.0
    c = sign * (f - background)
    peak = float(np.max(cv2.medianBlur(c.astype(np.float32), 3)))
    if not peak > 0:
        return []
    high = max(k_sigma * sigma, contrast_fraction * peak)
    low = min(max(3.0 * sigma, low_fraction * peak), high)
    low_mask = (c > low).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(low_mask, connectivity=8)
    high_count = np.bincount(labels[c > high], minlength=n)
    kernel = _disk(dilate_px)
    any_dilated = cv2.dilate(low_mask, kernel)
    ring_px = 4
    pad = dilate_px + ring_px
    blobs = []
    for lab in range(1, n):
        if high_count[lab] < min_area:
            continue  # noise, hot pixels, or a dot too small to measure
        x, y, w, h, area = (int(s) for s in stats[lab])
        u0, v0 = max(x - pad, 0), max(y - pad, 0)
        u1, v1 = min(x + w + pad, W), min(y + h + pad, H)
        sub = labels[v0:v1, u0:u1]
        own = (sub == lab).astype(np.uint8)
        # Dilate this blob only, and never into another blob's pixels.
        support = (cv2.dilate(own, kernel) > 0) & ((sub == 0) | (sub == lab))
        ring = any_dilated[v0:v1, u0:u1] == 0
        fw = f[v0:v1, u0:u1]
        bg_local = float(np.median(fw[ring])) if np.count_nonzero(ring) >= 20 else background
        wts = np.where(support, np.maximum(sign * (fw - bg_local), 0.0), 0.0)
        if not np.sum(wts) > 0:
            continue
        vv, uu = np.mgrid[v0:v1, u0:u1]
        mass, centroid, axis, var_major, var_minor = _moments(
            uu.astype(np.float64), vv.astype(np.float64), wts
        )
        length = math.sqrt(12.0 * max(var_major - var_minor, 0.0))
        ends = np.stack([centroid - 0.5 * length * axis, centroid + 0.5 * length * axis])
        rows, cols = np.nonzero(support)
        bbox = (
            u0 + int(cols.min()),
            v0 + int(rows.min()),
            int(cols.max() - cols.min()) + 1,
            int(rows.max() - rows.min()) + 1,
        )
        touches = x - dilate_px <= 0 or y - dilate_px <= 0
        touches = touches or x + w - 1 + dilate_px >= W - 1 or y + h - 1 + dilate_px >= H - 1
        vals = fw[support]
        if polarity == "bright":
            pk = float(np.max(vals))
            saturated = bool(np.any(vals >= top))
        else:
            pk = float(np.min(vals))
            saturated = bool(np.any(vals <= 0))
        blobs.append(
            Blob(
                centroid=centroid,
                axis=axis,
                var_major=var_major,
                var_minor=var_minor,
                length=length,
                ends=ends,
                radius_px=2.0 * math.sqrt(max(var_minor - 1.0 / 12.0, 0.0)),
                bbox=bbox,
                area=area,
                mass=mass,
                peak=pk,
                contrast=abs(pk - bg_local),
                background=bg_local,
                noise_sigma=sigma,
                touches_border=bool(touches),
                saturated=saturated,
                polarity=polarity,
            )
        )
    blobs.sort(key=lambda b: -b.mass)
    return blobs


def crop_window(blob: Blob, image_shape: tuple[int, int], margin_px: int = 6) -> Crop:
    """The crop that holds the streak of `blob` with `margin_px` of background around it.

    The streak's extent is the union of the blob's support and its ends ± radius (which also
    covers the faint rim a threshold misses); the margin gives the fit background to see the
    edges against. Clipped to the image (H, W), with `clipped` set when that cut the margin.
    """
    H, W = int(image_shape[0]), int(image_shape[1])
    bu, bv, bw, bh = blob.bbox
    r = blob.radius_px
    lo_u = min(bu, float(np.min(blob.ends[:, 0])) - r) - margin_px
    hi_u = max(bu + bw - 1, float(np.max(blob.ends[:, 0])) + r) + margin_px
    lo_v = min(bv, float(np.min(blob.ends[:, 1])) - r) - margin_px
    hi_v = max(bv + bh - 1, float(np.max(blob.ends[:, 1])) + r) + margin_px
    u0, v0 = math.floor(lo_u), math.floor(lo_v)
    u1, v1 = math.ceil(hi_u), math.ceil(hi_v)  # inclusive
    cu0, cv0, cu1, cv1 = max(u0, 0), max(v0, 0), min(u1, W - 1), min(v1, H - 1)
    clipped = (cu0, cv0, cu1, cv1) != (u0, v0, u1, v1)
    return Crop(cu0, cv0, cu1 - cu0 + 1, cv1 - cv0 + 1, clipped)


# ----------------------------------------------------------------------------- stereo


def essential_matrix(rig: StereoRig) -> Float[np.ndarray, "3 3"]:
    """E = [T]× R for X_right = R X_left + T (cv2.stereoCalibrate's E): x_rᵀ E x_l = 0 for the
    undistorted normalised homogeneous coordinates of one point in both cameras."""
    R, T = rig.relative_pose()
    return np.asarray(skew(T), float) @ R


# The camera's Newton undistortion and Gauss–Newton triangulation are loops (while_loop, scan):
# called eagerly, JAX traces and compiles them again on every call (seconds each). Jitted here,
# with the point count padded to a power of two, they compile once per size class.
@persistent_jit
def _undistort_jit(cam, uv):
    return cam.undistort_pixels(uv)


@persistent_jit
def _triangulate_jit(rig, uv_left, uv_right):
    return rig.triangulate(uv_left, uv_right)


def _padded(uv: np.ndarray) -> tuple[np.ndarray, int]:
    n = uv.shape[0]
    size = max(8, 1 << max(n - 1, 0).bit_length())
    fill = np.broadcast_to(uv[:1] if n else np.zeros((1, uv.shape[1])), (size - n, uv.shape[1]))
    return np.concatenate([uv, fill], axis=0), n


def _undistorted_h(cam, uv) -> tuple[np.ndarray, np.ndarray]:
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    padded, n = _padded(uv)
    xn, ok = _undistort_jit(cam, padded)
    xn = np.asarray(xn, float)[:n]
    return np.concatenate([xn, np.ones((n, 1))], axis=1), np.asarray(ok, bool)[:n]


def epipolar_distance(
    rig: StereoRig, uv_left: Float[ArrayLike, "n 2"], uv_right: Float[ArrayLike, "m 2"]
) -> Float[np.ndarray, "n m"]:
    """Symmetric epipolar distance (px) of every left point against every right point.

    On undistorted normalised coordinates: d_r = |x_rᵀ E x_l| / ‖(E x_l)₁,₂‖ is the distance of
    x_r from the epipolar line of x_l, d_l likewise in the left image; each is scaled to pixels
    by its camera's √(fx fy) (exact at the principal point, within the distortion's local
    scale elsewhere). Returns √((d_l² + d_r²)/2), ∞ where undistortion did not converge.
    """
    E = essential_matrix(rig)
    xl, okl = _undistorted_h(rig.left, uv_left)
    xr, okr = _undistorted_h(rig.right, uv_right)
    lines_r = xl @ E.T  # (n, 3): epipolar lines in the right image
    lines_l = xr @ E  # (m, 3): in the left image
    alg = np.abs(lines_r @ xr.T)  # (n, m) = |x_rᵀ E x_l|
    fl = math.sqrt(float(rig.left.fx) * float(rig.left.fy))
    fr = math.sqrt(float(rig.right.fx) * float(rig.right.fy))
    with np.errstate(divide="ignore", invalid="ignore"):
        d_r = fr * alg / np.hypot(lines_r[:, 0], lines_r[:, 1])[:, None]
        d_l = fl * alg / np.hypot(lines_l[:, 0], lines_l[:, 1])[None, :]
    d = np.sqrt(0.5 * (d_l**2 + d_r**2))
    d[~okl, :] = np.inf
    d[:, ~okr] = np.inf
    return np.where(np.isfinite(d), d, np.inf)


def triangulate_np(rig: StereoRig, uv_left, uv_right) -> np.ndarray:
    """`StereoRig.triangulate` of pixel pairs (n, 2) as NumPy (n, 3) mm, compiled once per
    size class (the points padded to a power of two)."""
    ul, n = _padded(np.asarray(uv_left, float).reshape(-1, 2))
    ur, _ = _padded(np.asarray(uv_right, float).reshape(-1, 2))
    return np.asarray(_triangulate_jit(rig, ul, ur), float)[:n]


def depths(rig: StereoRig, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The depths (mm) of world points X in the left and in the right camera."""
    X = np.asarray(X, dtype=np.float64)
    padded, n = _padded(X.reshape(-1, 3))
    zl, zr = _depths_jit(rig, padded)
    return tuple(np.asarray(z, float)[:n].reshape(X.shape[:-1]) for z in (zl, zr))


@persistent_jit
def _depths_jit(rig, X):
    # Eagerly, a dozen one-operation programs for each new number of points.
    return rig.left.depth(X), rig.right.depth(X)


def _size_ratios(rig: StereoRig, bl: Blob, br: Blob, X, radius_mm: float) -> tuple[float, float]:
    """Measured / expected apparent radius in each image (1 for a dot facing the camera;
    cos θ for one seen θ from face on, whose image shrinks across its tilt axis).
    Expected: `Camera.dot_radius_px`."""
    expected = [float(cam.dot_radius_px(radius_mm, X)) for cam in rig.cameras]
    return float(bl.radius_px / expected[0]), float(br.radius_px / expected[1])


def _size_ratio(rig: StereoRig, bl: Blob, br: Blob, X, radius_mm: float | None) -> float:
    """`_size_ratios` averaged over both images (NaN without a radius)."""
    if radius_mm is None:
        return float("nan")
    return float(np.mean(_size_ratios(rig, bl, br, X, radius_mm)))


def _candidates(rig, left, right, max_epipolar_px, radius_mm, max_size_ratio, min_size_ratio):
    """Admissible (i, j) pairs: within the epipolar threshold, in front of both cameras, and
    (with radius_mm) of an apparent size consistent with the triangulated depth: at most
    `max_size_ratio` times the expected on average, at least `min_size_ratio` times it in
    the less foreshortened image."""
    if not left or not right:
        return np.zeros((len(left), len(right))), []
    D = epipolar_distance(
        rig, np.stack([b.centroid for b in left]), np.stack([b.centroid for b in right])
    )
    ii, jj = np.nonzero(D <= max_epipolar_px)
    if ii.size == 0:
        return D, []
    X = triangulate_np(
        rig, np.stack([left[i].centroid for i in ii]), np.stack([right[j].centroid for j in jj])
    )
    zl, zr = depths(rig, X)
    out = []
    for k, (i, j) in enumerate(zip(ii, jj, strict=True)):
        if not (zl[k] > 0 and zr[k] > 0):
            continue
        ratio = _size_ratio(rig, left[i], right[j], X[k], radius_mm)
        if max_size_ratio is not None and radius_mm is not None:
            widest = max(_size_ratios(rig, left[i], right[j], X[k], radius_mm))
            if not (widest >= min_size_ratio and ratio <= max_size_ratio):
                continue
        out.append((float(D[i, j]), int(i), int(j), ratio))
    return D, out


def match_blobs(
    rig: StereoRig,
    left: Sequence[Blob],
    right: Sequence[Blob],
    *,
    max_epipolar_px: float = 4.0,
    radius_mm: float | None = None,
    max_size_ratio: float | None = 2.5,
    min_size_ratio: float = 0.2,
) -> list[tuple[int, int, float, bool]]:
    """One-to-one left ↔ right pairs (i, j, epipolar distance px, ambiguous), nearest first.

    Greedy on the symmetric epipolar distance of the centroids (`epipolar_distance`) among
    admissible pairs: distance ≤ `max_epipolar_px`, triangulated point in front of both cameras,
    and, when `radius_mm` is given, an apparent radius (`Blob.radius_px`) at most
    `max_size_ratio` times f · radius_mm / depth on average over the two images, and at
    least `min_size_ratio` times it in the wider one (a wrong pair triangulates to a wrong
    depth; the wide factors allow for distortion and for tilt: a dot seen θ from face on
    measures cos θ across its tilt axis, 0.2 at 78°). A pair is `ambiguous` when one of its
    blobs had another admissible partner: dots on one epipolar line can be told apart only
    by depth and size.

    The centroid of a streak is the image of the dot's mean position only to first order
    (perspective), which the threshold absorbs.
    """
    _, cands = _candidates(
        rig, list(left), list(right), max_epipolar_px, radius_mm, max_size_ratio, min_size_ratio
    )
    n_left = np.bincount([c[1] for c in cands], minlength=len(left)) if cands else []
    n_right = np.bincount([c[2] for c in cands], minlength=len(right)) if cands else []
    used_l, used_r, out = set(), set(), []
    for d, i, j, _ in sorted(cands):
        if i in used_l or j in used_r:
            continue
        used_l.add(i)
        used_r.add(j)
        out.append((i, j, d, bool(n_left[i] > 1 or n_right[j] > 1)))
    return out


# ----------------------------------------------------------------------------- initial path


# A pairing of the streak's ends is plausible only if both ends lie within this factor of
# the triangulated blob centres' depth (in both cameras): far more depth change than any
# dot makes within one exposure. A curved streak (a helical arc of 270°, 30 px) has ends
# ~8 px off each other's epipolar lines in either pairing, and its rays then cross behind a
# camera or near infinity (docs/design/search.md).
PAIRING_DEPTH_FACTOR = 2.0


def _pairing(rig: StereoRig, bl: Blob, br: Blob, pairing_tol_px: float):
    """The triangulated start and end (2, 3) of a streak seen as `bl` and `br`.

    The left ends A, B pair with the right ends either as (A, A'), (B, B') or crossed; the pairing
    with the smaller epipolar error wins. When both errors are within `pairing_tol_px` of each
    other (the streak runs nearly along the epipolar lines, so the epipolar constraint cannot
    tell), the pairing whose ends differ less in depth wins: the crossed one of such a streak
    adds ± its length to the disparity, a spurious depth change. A pairing whose ends do not
    both lie in front of both cameras, within `PAIRING_DEPTH_FACTOR` of the blob centres'
    depth, is not taken; if neither is, the left streak's ends at the centres' depth
    (`_constant_depth_ends`).
    """
    Dm = epipolar_distance(rig, bl.ends, br.ends)  # (2, 2)
    err = np.array([Dm[0, 0] + Dm[1, 1], Dm[0, 1] + Dm[1, 0]])
    right_ends = [br.ends, br.ends[::-1]]
    X = [triangulate_np(rig, bl.ends, re) for re in right_ends]
    Z = [np.stack(depths(rig, x)) for x in X]  # each pairing's (camera, end) depths
    zc = np.concatenate(depths(rig, triangulate_np(rig, bl.centroid, br.centroid)))
    if not np.all(zc > 0):
        raise DetectionError("the blob centres triangulate behind a camera")
    ratio = [z / zc[:, None] for z in Z]
    plausible = [
        bool(np.all((q > 1.0 / PAIRING_DEPTH_FACTOR) & (q < PAIRING_DEPTH_FACTOR))) for q in ratio
    ]
    order = [int(np.argmin(err)), int(np.argmax(err))] if err[0] != err[1] else [0, 1]
    if abs(err[0] - err[1]) <= pairing_tol_px:
        dz = [abs(float(z[0, 1] - z[0, 0])) for z in Z]
        order = [0, 1] if dz[0] <= dz[1] else [1, 0]
    for k in order:
        if plausible[k]:
            return X[k]
    return _constant_depth_ends(rig, bl, float(zc[0]))


def _constant_depth_ends(rig: StereoRig, bl: Blob, depth: float) -> np.ndarray:
    """The left streak's ends (2, 3) on their viewing rays at the left-camera depth `depth`."""
    xh, ok = _undistorted_h(rig.left, bl.ends)
    if not np.all(ok):
        raise DetectionError("the streak's ends could not be undistorted in the left camera")
    return np.asarray(rig.left.center, float) + depth * (xh @ np.asarray(rig.left.R, float))


def initial_path(
    rig: StereoRig,
    blob_left: Blob,
    blob_right: Blob,
    moments: int,
    *,
    pairing_tol_px: float = 1.0,
) -> tuple[Float[np.ndarray, "N 3"], Float[np.ndarray, "N 3"]]:
    """A straight, constant-speed starting path: (r (N, 3) rad, D (N, 3) mm).

    The streak's ends (`Blob.ends`) in the two images are paired (see `_pairing`) and
    triangulated (`StereoRig.triangulate`) to the positions at t = 0 and t = 1; the moments
    t_i = (i − ½)/N lie on the segment between them, D_i = P₀ + t_i (P₁ − P₀). Which end is
    t = 0 is arbitrary: a symmetric blur does not show the direction of motion.

    Orientation, constant over the exposure: rz = 0 (the spin of a circle about its normal is
    invisible) and rx, ry such that the dot's normal R(r) e_z, R(r) = Rz(rz) Ry(ry) Rx(rx),
    points along the mean viewing direction from the two camera centres to the middle of the
    path, i.e. the dot squarely faces the rig. A disk looks the same with its normal flipped;
    this sign gives r ≈ 0 for a dot straight ahead of a camera (R(0) e_z is the optical axis).
    The blob's shape is not used for the tilt: the ellipse of a blurred, tilted disk mixes with
    the streak and would make the start worse more often than better.
    """
    if int(moments) != moments or moments < 1:
        raise ValueError(f"`moments` must be a positive integer, got {moments}")
    P = _pairing(rig, blob_left, blob_right, pairing_tol_px)
    t = moment_times(int(moments))
    D = P[0] + t[:, None] * (P[1] - P[0])
    mid = 0.5 * (P[0] + P[1])
    views = [mid - np.asarray(cam.center, float) for cam in rig.cameras]
    n = sum(v / np.linalg.norm(v) for v in views)
    r = np.tile(normal_to_euler(n), (int(moments), 1))
    return r, D


# ----------------------------------------------------------------------------- everything


def _hint_pair(h, k: int) -> tuple[np.ndarray, np.ndarray]:
    try:
        hl = np.asarray(h["left_px"] if isinstance(h, Mapping) else h[0], float).reshape(2)
        hr = np.asarray(h["right_px"] if isinstance(h, Mapping) else h[1], float).reshape(2)
    except (KeyError, IndexError, TypeError, ValueError) as e:
        raise ValueError(
            f'hint {k}: expected {{"left_px": [u, v], "right_px": [u, v]}}, got {h!r}'
        ) from e
    return hl, hr


def _hint_distance(blob: Blob, p: np.ndarray) -> float:
    """Distance (px) from a hint to the blob: to its streak segment, less its radius, ≥ 0 (a hint
    anywhere on the blurred dot, at either end of the streak, is distance 0)."""
    a, b = blob.ends
    ab = b - a
    s = 0.0 if not ab @ ab > 0 else float(np.clip((p - a) @ ab / (ab @ ab), 0.0, 1.0))
    return max(float(np.linalg.norm(p - (a + s * ab))) - blob.radius_px, 0.0)


def find_targets(
    rig: StereoRig,
    left: Float[ArrayLike, "H W"],
    right: Float[ArrayLike, "H W"],
    radius_mm: float,
    polarity: Polarity = "bright",
    hints: Sequence[Mapping | Sequence] | None = None,
    bit_depth: int | None = None,
    *,
    saturation: float | None = None,
    names: tuple[str, str] = ("left image", "right image"),
    max_epipolar_px: float = 4.0,
    max_size_ratio: float | None = 2.5,
    hint_tol_px: float = 20.0,
    margin_px: int = 6,
    **detect_kwargs,
) -> TargetSearch:
    """Find, match and crop the blurred dots of a stereo pair.

    Without `hints`, every dot visible in both images is matched (`match_blobs`); blobs left
    without a partner are reported in `skipped`. With hints (capture.json's
    ``[{"left_px": [u, v], "right_px": [u, v]}, ...]``, approximate centres), each hint takes the
    blob nearest to it in each image (within `hint_tol_px` of the streak), and only hinted
    targets are returned, in the hints' order; a hint that finds no blob, or whose two blobs
    fail the epipolar or depth check, is skipped with the reason.

    Targets whose blob touches the image border, is saturated or whose crop was clipped are
    returned with those `Target.flags`: the caller decides whether to skip them (with a
    warning); `saturation` (default 2^bit_depth − 1) is the level at and above which a pixel
    is clipped (`detect_blobs`). `names` are used in messages, e.g. ``("left.png",
    "right.png")``.

    Raises:
        DetectionError: no dot in one of the images, or no target at all (the message says
            what was seen: counts, the nearest epipolar distance, skipped hints).
    """
    nl, nr = names
    L = _gray(left, nl)
    Rt = _gray(right, nr)
    if not radius_mm > 0:
        raise ValueError(f"`radius_mm` must be positive, got {radius_mm}")
    if rig.image_size is not None:
        for a, nm in ((L, nl), (Rt, nr)):
            if (a.shape[1], a.shape[0]) != tuple(rig.image_size):
                raise ValueError(
                    f"{nm} is {a.shape[1]}×{a.shape[0]} px but the calibration's image_size is "
                    f"{rig.image_size[0]}×{rig.image_size[1]}"
                )
    found = []
    for a, nm in ((L, nl), (Rt, nr)):
        blobs = detect_blobs(
            a, polarity, bit_depth=bit_depth, saturation=saturation, **detect_kwargs
        )
        if not blobs:
            bg, sigma = image_statistics(a)
            raise DetectionError(
                f"no {polarity} dot found in {nm} (background {bg:.1f}, noise σ {sigma:.2f}); "
                f'is the polarity right ("bright" dots on dark, "dark" on bright)?'
            )
        found.append(blobs)
    bl, br = found
    targets: list[Target] = []
    skipped: list[Skipped] = []

    def make(i: int, j: int, d: float, ambiguous: bool, hint: int | None) -> Target:
        X = triangulate_np(rig, bl[i].centroid[None], br[j].centroid[None])[0]
        return Target(
            id=len(targets),
            left=bl[i],
            right=br[j],
            crop_left=crop_window(bl[i], L.shape, margin_px),
            crop_right=crop_window(br[j], Rt.shape, margin_px),
            epipolar_px=d,
            ambiguous=ambiguous,
            size_ratio=_size_ratio(rig, bl[i], br[j], X, radius_mm),
            hint=hint,
        )

    if hints is None:
        pairs = match_blobs(
            rig,
            bl,
            br,
            max_epipolar_px=max_epipolar_px,
            radius_mm=radius_mm,
            max_size_ratio=max_size_ratio,
        )
        for i, j, d, amb in sorted(pairs):
            targets.append(make(i, j, d, amb, None))
        ml = {p[0] for p in pairs}
        mr = {p[1] for p in pairs}
        for side, blobs, matched, nm in (("left", bl, ml, nl), ("right", br, mr, nr)):
            for k, b in enumerate(blobs):
                if k not in matched:
                    u, v = b.centroid
                    skipped.append(
                        Skipped(
                            f"dot at ({u:.1f}, {v:.1f}) in {nm} has no match in the other image",
                            **{side: b},
                        )
                    )
        if not targets:
            D = epipolar_distance(
                rig, np.stack([b.centroid for b in bl]), np.stack([b.centroid for b in br])
            )
            raise DetectionError(
                f"no dot of {nl} ({len(bl)} found) matches one of {nr} ({len(br)} found): the "
                f"smallest symmetric epipolar distance is {float(np.min(D)):.1f} px > "
                f"{max_epipolar_px} px, or the pairs triangulate behind the cameras or to a "
                f"size inconsistent with radius_mm = {radius_mm}; is the calibration for these "
                f"images?"
            )
        return TargetSearch(targets, skipped, bl, br)

    used_l: dict[int, int] = {}
    used_r: dict[int, int] = {}
    for k, h in enumerate(hints):
        hl, hr = _hint_pair(h, k)
        dl = [_hint_distance(b, hl) for b in bl]
        dr = [_hint_distance(b, hr) for b in br]
        i, j = int(np.argmin(dl)), int(np.argmin(dr))
        reason = None
        if dl[i] > hint_tol_px:
            reason = f"hint {k}: no dot within {hint_tol_px} px of left_px {hl.tolist()} in {nl}"
        elif dr[j] > hint_tol_px:
            reason = f"hint {k}: no dot within {hint_tol_px} px of right_px {hr.tolist()} in {nr}"
        elif i in used_l or j in used_r:
            other = used_l.get(i, used_r.get(j))
            reason = f"hint {k}: selects the same dot as hint {other}"
        if reason is not None:
            skipped.append(Skipped(reason, hint=k))
            continue
        d = float(epipolar_distance(rig, bl[i].centroid[None], br[j].centroid[None])[0, 0])
        X = triangulate_np(rig, bl[i].centroid[None], br[j].centroid[None])[0]
        zl, zr = depths(rig, X)
        if not d <= max_epipolar_px:
            reason = (
                f"hint {k}: the dots near the hint are {d:.1f} px from each other's epipolar "
                f"lines (> {max_epipolar_px} px)"
            )
        elif not (zl > 0 and zr > 0):
            reason = f"hint {k}: the dots near the hint triangulate behind a camera"
        if reason is not None:
            skipped.append(Skipped(reason, left=bl[i], right=br[j], hint=k))
            continue
        used_l[i] = k
        used_r[j] = k
        targets.append(make(i, j, d, False, k))
    if not targets:
        raise DetectionError("no hinted target was found: " + "; ".join(s.reason for s in skipped))
    return TargetSearch(targets, skipped, bl, br)
