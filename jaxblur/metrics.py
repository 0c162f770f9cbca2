"""Measures of blur and of path accuracy: the paper's Table 1 blur degree and path error.

`blur_degree` is the no-reference perceptual blur metric of Crete et al. (2007), computed
exactly as ``skimage.measure.blur_effect`` (scikit-image 0.26) but with NumPy only, so that
the library does not depend on scikit-image or SciPy. `path_error` compares an estimated
path with a true one, allowing for the reversal that a symmetric blur cannot resolve.

Both run at the edge of the library (reports, experiments), on NumPy arrays, not jitted.
"""

from __future__ import annotations

import numpy as np
from jaxtyping import ArrayLike, Bool, Float

__all__ = ["blur_degree", "blur_degree_per_axis", "path_error"]

# skimage clamps the gradient magnitudes at this value "to avoid numerical instabilities";
# it changes the result only in exactly flat regions, but equality needs it.
_EPSILON = np.spacing(np.float64(1))


def _as_float_image(image) -> np.ndarray:
    """Float64 image scaled as ``skimage.util.img_as_float`` scales it.

    Integer images are mapped to [0, 1] (unsigned) or [−1, 1] (signed); floats are kept as they
    are. The metric is a ratio of gradient sums, so the scale matters only through the ε clamp,
    but matching skimage to round-off needs the same scale. Float32 input is computed in
    float64 here (skimage stays in float32), so it agrees with skimage to ~1e-6 only.
    """
    a = np.asarray(image)
    if a.dtype == bool:
        return a.astype(np.float64)
    if a.dtype.kind == "u":
        return a.astype(np.float64) * (1.0 / np.iinfo(a.dtype).max)
    if a.dtype.kind == "i":
        return np.maximum(a.astype(np.float64) * (1.0 / np.iinfo(a.dtype).max), -1.0)
    if a.dtype.kind == "f":
        return a.astype(np.float64)
    raise TypeError(f"`image` must be a real-valued array, got dtype {a.dtype}")


def _pad_reflect(a: np.ndarray, before: int, after: int, axis: int) -> np.ndarray:
    """Pad with SciPy's ``mode='reflect'`` (d c b a | a b c d | d c b a), NumPy's 'symmetric'.

    NumPy repeats the reflection when the pad is longer than the axis, as SciPy's line
    extension does, so crops narrower than the filter are handled alike.
    """
    widths = [(0, 0)] * a.ndim
    widths[axis] = (before, after)
    return np.pad(a, widths, mode="symmetric")


def _shifted_sum(p: np.ndarray, weights, n: int, axis: int) -> np.ndarray:
    """Σ_k weights[k] · p[k : k + n] along `axis` (a correlation of a padded array)."""
    out = np.zeros(p.shape[:axis] + (n,) + p.shape[axis + 1 :])
    for k, w in enumerate(weights):
        if w != 0:
            sl = [slice(None)] * p.ndim
            sl[axis] = slice(k, k + n)
            out += w * p[tuple(sl)]
    return out


def _uniform_filter1d(a: np.ndarray, size: int, axis: int) -> np.ndarray:
    """``scipy.ndimage.uniform_filter1d(a, size, axis, mode='reflect', origin=0)``.

    SciPy centres the window on ``size // 2``: output i averages inputs
    i − size//2 … i − size//2 + size − 1 (for even sizes one more sample on the left).
    """
    n = a.shape[axis]
    before = size // 2
    after = size - 1 - before
    p = _pad_reflect(a, before, after, axis)
    return _shifted_sum(p, np.ones(size), n, axis) / size


def _sobel_abs(a: np.ndarray, axis: int) -> np.ndarray:
    """|``skimage.filters.sobel(a, axis=axis)``|: the derivative [1, 0, −1] along `axis`,
    the smoothing [1, 2, 1]/4 along every other axis, each with ``mode='reflect'``.

    skimage convolves with the full separable kernel; separable passes give the same values
    to round-off. The sign is irrelevant here (the metric takes the absolute value).
    """
    out = a
    for ax in range(a.ndim):
        n = out.shape[ax]
        p = _pad_reflect(out, 1, 1, ax)
        weights = (-1.0, 0.0, 1.0) if ax == axis else (0.25, 0.5, 0.25)
        out = _shifted_sum(p, weights, n, ax)
    return np.abs(out)


def blur_degree_per_axis(image: Float[ArrayLike, "*dims"], h_size: int = 11) -> list[float]:
    """The blur metric of Crete et al. (2007) along each axis of `image` (see `blur_degree`)."""
    img = _as_float_image(image)
    if img.ndim < 1 or min(img.shape) < 4:
        # skimage sums over [2, s − 1): fewer than 4 samples leave nothing (it returns NaN).
        raise ValueError(f"`image` needs at least 4 samples along each axis, got {img.shape}")
    if int(h_size) != h_size or h_size < 1:
        raise ValueError(f"`h_size` must be a positive integer, got {h_size}")
    h_size = int(h_size)
    # skimage sums over [2, s − 1) on every axis: the first two and the last sample are left out.
    inner = tuple(slice(2, s - 1) for s in img.shape)
    out = []
    for ax in range(img.ndim):
        reblurred = _uniform_filter1d(img, h_size, ax)
        sharp = np.maximum(_EPSILON, _sobel_abs(img, ax))
        blur = np.maximum(_EPSILON, _sobel_abs(reblurred, ax))
        # Crete's idea: re-blurring a sharp image removes a lot of its variation, re-blurring a
        # blurred one removes little; the variation lost, relative to the original, is 1 − b.
        lost = np.maximum(0.0, sharp - blur)
        m1 = np.sum(sharp[inner])
        m2 = np.sum(lost[inner])
        out.append(float(np.abs(m1 - m2) / m1))
    return out


def blur_degree(image: Float[ArrayLike, "*dims"], h_size: int = 11) -> float:
    """No-reference blur degree of Crete et al. (2007): 0 for sharp, towards 1 for blurred.

    The metric of the paper's Table 1. Per axis: re-blur the image with an `h_size` box filter
    along that axis, compare the Sobel variation of the image and of the re-blurred image, and
    report 1 − (variation lost)/(variation); the result is the maximum over the axes. Equal to
    ``skimage.measure.blur_effect(image, h_size)`` to round-off (tested to 1e-10), including its
    border handling (SciPy's ``reflect`` mode for the box and Sobel filters, sums over
    [2, s − 1) on each axis) and its scaling of integer images to [0, 1].

    Compute it on a crop around one dot: the background's flat area otherwise dilutes it.
    Its value depends on `h_size`; compare values only at the same `h_size`.
    """
    return max(blur_degree_per_axis(image, h_size))


def path_error(
    est: Float[ArrayLike, "*batch N 3"],
    true: Float[ArrayLike, "*batch N 3"],
    *,
    return_reversed: bool = False,
) -> float | np.ndarray | tuple[float | np.ndarray, bool | Bool[np.ndarray, "*batch"]]:
    """Mean Euclidean distance (mm) between the estimated and true positions of the moments.

    A symmetric blur does not show which way the dot moved, so the estimate is compared with
    the truth both in the written order and with its moments reversed, and the smaller error
    is reported. With ``return_reversed=True`` also returns whether the reversed order was the
    closer one (ties count as not reversed).

    `est` and `true` are (..., N, 3) with matching shapes; leading axes are batch axes and
    give an array of errors (a float when there are none).
    """
    est = np.asarray(est, dtype=np.float64)
    true = np.asarray(true, dtype=np.float64)
    if est.ndim < 2 or est.shape[-1] != 3:
        raise ValueError(f"`est` must have shape (..., N, 3), got {est.shape}")
    if est.shape != true.shape:
        raise ValueError(f"`est` {est.shape} and `true` {true.shape} must have the same shape")
    if est.shape[-2] == 0:
        raise ValueError("`est` and `true` must hold at least one moment")
    forward = np.mean(np.linalg.norm(est - true, axis=-1), axis=-1)
    backward = np.mean(np.linalg.norm(est[..., ::-1, :] - true, axis=-1), axis=-1)
    reversed_ = backward < forward
    err = np.where(reversed_, backward, forward)
    if err.ndim == 0:
        err, reversed_ = float(err), bool(reversed_)
    return (err, reversed_) if return_reversed else err
