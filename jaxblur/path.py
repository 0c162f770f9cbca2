"""Path models: the per-moment poses (r_i, D_i) of the SMP model as functions of few parameters.

Every model here is *linear* in its parameters: D = B_D · C_D and (rx, ry) = B_r · C_r with
fixed basis matrices over the N moments, and rz (the spin of the circle about its own
normal, which no image of a circular dot shows) held fixed. Linearity gives a
least-squares initialisation from any initial path and exact covariance propagation from
the parameters to the moments.

- "poly": Legendre polynomials of τ = 2t − 1 (well conditioned), degree `degree` for the
  position and `tilt_degree` for the tilt. The default (3 and 1) follows a helical arc over
  one exposure to well under the noise.
- "spline": cubic B-splines with `knots` interior knots (uniform in t).
- "free": one pose per moment (B = I). Free per-moment poses are not identifiable alone
  (any order of the moments blurs alike): the fit adds a smoothness prior on second
  differences (`smoothness_mm`, see `fit.FitConfig`).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .render import moment_times

__all__ = ["PathModel", "make_path_model"]


def _legendre(t: np.ndarray, degree: int) -> np.ndarray:
    tau = 2.0 * t - 1.0
    cols = [np.ones_like(tau)]
    if degree >= 1:
        cols.append(tau)
    for n in range(1, degree):
        cols.append(((2 * n + 1) * tau * cols[n] - n * cols[n - 1]) / (n + 1))
    return np.stack(cols[: degree + 1], axis=-1)


def _bspline(t: np.ndarray, knots: int) -> np.ndarray:
    """Cubic B-spline basis (uniform, clamped) on [0, 1] with `knots` interior knots."""
    k = 3
    inner = np.linspace(0.0, 1.0, knots + 2)
    tk = np.concatenate([np.zeros(k), inner, np.ones(k)])
    nb = len(tk) - k - 1
    x = np.clip(t, 0.0, 1.0 - 1e-12)
    B = np.zeros((len(x), len(tk) - 1))
    for i in range(len(tk) - 1):
        B[:, i] = (tk[i] <= x) & (x < tk[i + 1])
    for d in range(1, k + 1):
        Bn = np.zeros((len(x), len(tk) - 1 - d))
        for i in range(len(tk) - 1 - d):
            a = tk[i + d] - tk[i]
            b = tk[i + d + 1] - tk[i + 1]
            left = (x - tk[i]) / a * B[:, i] if a > 0 else 0.0
            right = (tk[i + d + 1] - x) / b * B[:, i + 1] if b > 0 else 0.0
            Bn[:, i] = left + right
        B = Bn
    return B[:, :nb]


class PathModel(eqx.Module):
    """A linear path model over N moments (see the module docstring).

    basis_D (N, K) maps the position coefficients (K, 3) to D (N, 3) in mm; basis_r
    (N, Kr) maps the tilt coefficients (Kr, 2) to (rx, ry) (N, 2) in radians; rz (N,) is
    fixed.
    """

    basis_D: Float[Array, "N K"]
    basis_r: Float[Array, "N Kr"]
    rz: Float[Array, "N"]
    kind: str = eqx.field(static=True)

    @property
    def moments(self) -> int:
        return self.basis_D.shape[0]

    @property
    def n_params(self) -> int:
        return 3 * self.basis_D.shape[1] + 2 * self.basis_r.shape[1]

    def poses(self, cD: Float[Array, "K 3"], cr: Float[Array, "Kr 2"]):
        """(r (N, 3), D (N, 3)) from the coefficients."""
        D = self.basis_D @ cD
        rxy = self.basis_r @ cr
        return jnp.concatenate([rxy, self.rz[:, None]], axis=-1), D

    def fit_coefficients(self, r: Float[Array, "N 3"], D: Float[Array, "N 3"]):
        """Least-squares coefficients that best reproduce a given per-moment path."""
        cD = jnp.linalg.lstsq(self.basis_D, jnp.asarray(D))[0]
        cr = jnp.linalg.lstsq(self.basis_r, jnp.asarray(r)[:, :2])[0]
        return cD, cr


def make_path_model(
    kind: str,
    moments: int,
    *,
    degree: int = 3,
    tilt_degree: int = 1,
    knots: int = 2,
    rz: float | np.ndarray = 0.0,
) -> PathModel:
    """Build a `PathModel` of the given kind ("poly", "spline" or "free") over N moments."""
    n = int(moments)
    if n < 1:
        raise ValueError(f"`moments={moments}` must be a positive integer")
    t = moment_times(n)
    if kind == "poly":
        if degree < 0 or tilt_degree < 0:
            raise ValueError(f"`degree={degree}`, `tilt_degree={tilt_degree}` must be ≥ 0")
        BD = _legendre(t, min(degree, n - 1))
        Br = _legendre(t, min(tilt_degree, n - 1))
    elif kind == "spline":
        if knots < 0:
            raise ValueError(f"`knots={knots}` must be ≥ 0")
        BD = _bspline(t, knots)
        Br = _legendre(t, min(tilt_degree, n - 1))
    elif kind == "free":
        BD = np.eye(n)
        Br = np.eye(n)
    else:
        raise ValueError(f"`path={kind!r}` must be 'poly', 'spline' or 'free'")
    rz_arr = np.broadcast_to(np.asarray(rz, dtype=float), (n,)).copy()
    f = jnp.result_type(float)
    return PathModel(jnp.asarray(BD, f), jnp.asarray(Br, f), jnp.asarray(rz_arr, f), kind)
