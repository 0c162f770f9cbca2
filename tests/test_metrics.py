import numpy as np
import pytest
from skimage.measure import blur_effect

from jaxblur.metrics import blur_degree, blur_degree_per_axis, path_error


def _streak(shape, a, b, radius, bg=20.0, fg=200.0, ss=4):
    """A disk of `radius` px swept from a to b ((u, v) px), exposure-integrated analytically in
    time and supersampled ss × ss in space."""
    H, W = shape
    v, u = np.mgrid[0 : H * ss, 0 : W * ss]
    p = np.stack([(u + 0.5) / ss - 0.5, (v + 0.5) / ss - 0.5], -1)
    a, b = np.asarray(a, float), np.asarray(b, float)
    ab = b - a
    q = p - a
    A = ab @ ab
    B = -2 * q @ ab
    C = np.sum(q * q, -1) - radius**2
    if A == 0:
        cov = (C <= 0).astype(float)
    else:
        disc = np.maximum(B * B - 4 * A * C, 0)
        t1 = (-B - np.sqrt(disc)) / (2 * A)
        t2 = (-B + np.sqrt(disc)) / (2 * A)
        cov = np.where(B * B - 4 * A * C > 0, np.clip(t2, 0, 1) - np.clip(t1, 0, 1), 0.0)
    cov = cov.reshape(H, ss, W, ss).mean(axis=(1, 3))
    return bg + (fg - bg) * cov


def _crops():
    rng = np.random.default_rng(1)
    sharp = _streak((48, 52), (25, 24), (25, 24), 8.0)
    blurred = _streak((48, 64), (18, 20), (44, 28), 8.0)
    noise = rng.normal(100, 20, size=(33, 41))
    return {"sharp": sharp, "blurred": blurred, "noise": noise}


@pytest.mark.parametrize("name", ["sharp", "blurred", "noise"])
@pytest.mark.parametrize("h_size", [11, 4, 25])
def test_blur_degree_equals_skimage(name, h_size):
    img = _crops()[name]
    expected = blur_effect(img, h_size=h_size)
    assert blur_degree(img, h_size=h_size) == pytest.approx(expected, abs=1e-12, rel=1e-10)
    per_axis = blur_effect(img, h_size=h_size, reduce_func=None)
    np.testing.assert_allclose(blur_degree_per_axis(img, h_size), per_axis, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("shape", [(4, 4), (5, 9), (7, 3 + 1), (12, 6)])
def test_blur_degree_edges_of_tiny_crops(shape):
    # Crops narrower than the filter: SciPy's reflect mode reflects repeatedly.
    img = np.random.default_rng(2).normal(size=shape) * 30 + 100
    expected = blur_effect(img, reduce_func=None)
    np.testing.assert_allclose(blur_degree_per_axis(img), expected, rtol=1e-10, atol=1e-12)


def test_blur_degree_edge_mode_matters():
    # A ramp touching the border: a wrong edge mode (e.g. zero padding) changes the value.
    img = np.add.outer(np.arange(20.0), np.arange(30.0) ** 1.5)
    assert blur_degree(img) == pytest.approx(blur_effect(img), rel=1e-10)


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.int16, np.float32])
def test_blur_degree_dtypes(dtype):
    img = _crops()["blurred"]
    img = np.clip(np.round(img), 0, 255).astype(dtype)
    tol = 1e-6 if dtype == np.float32 else 1e-10  # skimage stays in float32
    assert blur_degree(img) == pytest.approx(blur_effect(img), rel=tol)


def test_blur_degree_nd():
    img = np.random.default_rng(3).normal(size=(6, 9, 8))
    np.testing.assert_allclose(
        blur_degree_per_axis(img), blur_effect(img, reduce_func=None), rtol=1e-10
    )


def test_blur_degree_grows_with_blur():
    values = [
        blur_degree(_streak((48, 80), (40 - L / 2, 24), (40 + L / 2, 24), 8.0))
        for L in (0, 5, 15, 30)
    ]
    assert all(np.diff(values) > 0), values
    assert 0 <= values[0] < values[-1] <= 1


def test_blur_degree_rejects_tiny_images():
    with pytest.raises(ValueError, match="at least 4 samples"):
        blur_degree(np.ones((3, 10)))
    with pytest.raises(ValueError, match="h_size"):
        blur_degree(np.ones((10, 10)), h_size=0)


def _path(n=16):
    t = (np.arange(1, n + 1) - 0.5) / n
    return np.stack([10 * t, 5 * np.sin(3 * t), 1000 + 20 * t], -1)


def test_path_error_values():
    true = _path()
    assert path_error(true, true) == 0.0
    shifted = true + np.array([3.0, 4.0, 0.0])
    assert path_error(shifted, true) == pytest.approx(5.0)
    err, rev = path_error(shifted, true, return_reversed=True)
    assert err == pytest.approx(5.0) and rev is False


def test_path_error_reversed_order():
    true = _path()
    est = true[::-1] + 0.1
    err, rev = path_error(est, true, return_reversed=True)
    assert rev is True
    assert err == pytest.approx(0.1 * np.sqrt(3))
    forward = np.mean(np.linalg.norm(est - true, axis=-1))
    assert forward > 1.0  # so the reversal mattered


def test_path_error_batched():
    true = np.stack([_path(), _path() + 1.0])
    est = np.stack([true[0] + [0, 0, 2.0], true[1, ::-1]])
    err, rev = path_error(est, true, return_reversed=True)
    assert err.shape == (2,) and rev.shape == (2,)
    np.testing.assert_allclose(err, [2.0, 0.0], atol=1e-12)
    np.testing.assert_array_equal(rev, [False, True])


def test_path_error_shapes():
    with pytest.raises(ValueError, match="same shape"):
        path_error(np.zeros((4, 3)), np.zeros((5, 3)))
    with pytest.raises(ValueError, match=r"\(\.\.\., N, 3\)"):
        path_error(np.zeros((4, 2)), np.zeros((4, 2)))
