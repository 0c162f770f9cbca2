"""Path models: the per-moment poses (r_i, D_i) of the SMP model as functions of few parameters.

The tilt is always linear in its parameters, (rx, ry) = B_r · C_r with a fixed basis over
the N moments, and rz (the spin of the circle about its own normal, which no image of a
circular dot shows) held fixed. The position models "poly", "spline" and "free" are linear
too, D = B_D · C_D, which gives a least-squares initialisation from any initial path and
exact covariance propagation from the parameters to the moments; "arc" is not.

- "poly": Legendre polynomials of τ = 2t − 1 (well conditioned), degree `degree` for the
  position and `tilt_degree` for the tilt. The default (3 and 1) follows a helical arc over
  one exposure to well under the noise.
- "spline": cubic B-splines with `knots` interior knots (uniform in t).
- "free": one pose per moment (B = I). Free per-moment poses are not identifiable alone
  (any order of the moments blurs alike): the fit adds a smoothness prior on second
  differences (`smoothness_mm`, see `fit.FitConfig`).
- "arc": an elliptic arc plus a linear drift, D(τ) = c + v·x + a·f1(s, x) + b·f2(s, x),
  x = 2t − 1, with f1, f2 the cosine and sine of the swept angle s·x/2 (`arc_shapes`):
  13 parameters for any single-frequency motion — a rotation about a fixed axis seen at
  any angle, a helix (the canonical scenario's paths, exactly), a vibration with drift.
  A polynomial needs degree 5–6 to follow a 270° arc to 0.005 mm (21 parameters at
  degree 6), and each extra order costs precision (docs/design/search.md has the bounds).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from .render import moment_times, sample_matrix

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


ARC_ROWS = 5  # the arc's coefficient rows: c, v, a, b, (s, 0, 0)
_ARC_SPANS = np.linspace(0.05, 2.0 * np.pi, 126)  # the starting grid of `fit_coefficients`


def arc_shapes(x: Float[Array, "N"], s, at: Float[Array, "M"] | None = None):
    """The arc's shape functions (f1, f2) for a span s (rad), evaluated at times `at`
    (default: the moments x = 2t − 1 themselves).

    cos and sin of the swept angle s·x/2, less their least-squares constant and linear
    parts over the moments (those are the path's mean and velocity, c and v), scaled to
    unit RMS over the moments: their coefficients a, b are in mm of the path's actual
    bend, and stay finite as s → 0, where f1, f2 tend to the quadratic and the cubic. s is
    floored smoothly at 0.01 rad (√(s² + 10⁻⁴)): the path is even in s, and cos − 1 is
    written as −2 sin²(·/2), so nothing cancels catastrophically near 0.
    """
    at = x if at is None else at
    s = jnp.sqrt(s * s + 1e-4)

    def raw(u):
        half = 0.25 * s * u
        return -2.0 * jnp.sin(half) ** 2, jnp.sin(2.0 * half)

    # The least-squares line a + b·x through g over the moments, from the 2 × 2 normal
    # equations written out (a general solve's LU is most of the arc's compiled code).
    n, sx, sxx = x.shape[-1], jnp.sum(x), jnp.sum(x * x)
    det = n * sxx - sx * sx
    out = []
    for g, h in zip(raw(x), raw(at), strict=True):
        sg, sxg = jnp.sum(g), jnp.sum(x * g)
        a, b = (sxx * sg - sx * sxg) / det, (n * sxg - sx * sg) / det
        rms = jnp.sqrt(jnp.mean((g - a - b * x) ** 2))
        out.append((h - a - b * at) / rms)
    return out[0], out[1]


class PathModel(eqx.Module):
    """A path model over N moments (see the module docstring).

    basis_D (N, K) maps the position coefficients (K, 3) to D (N, 3) in mm; basis_r
    (N, Kr) maps the tilt coefficients (Kr, 2) to (rx, ry) (N, 2) in radians; rz (N,) is
    fixed. The sub_ fields are the same at the M = N·S sub-sample times of the exposure
    integration (`sub_poses`). The arc (`make_path_model("arc")`) is kind "poly" with
    `arc` true: the first rows of its position coefficients are the arc's (c, v, a, b,
    (s, 0, 0)) and the rest unused, so that an arc and a polynomial over the same K share
    one parameter layout (`fit` compares and stacks their results); basis_D is the
    Legendre basis, whose first two columns are the arc's 1 and x. `arc` is an array, not
    a static field: the search's polynomial and arc stages run one compiled fit.
    """

    basis_D: Float[Array, "N K"]
    basis_r: Float[Array, "N Kr"]
    rz: Float[Array, "N"]
    sub_basis_D: Float[Array, "M K"]
    sub_basis_r: Float[Array, "M Kr"]
    sub_rz: Float[Array, "M"]
    # d(basis_D)/dt at the moments: the velocity of the linear models (`velocities`).
    dbasis_D: Float[Array, "N K"]
    # True: the elliptic arc on the Legendre layout (kind "poly"); batched or not.
    arc: Bool[Array, ""]
    # The basis: "poly" (Legendre, the arc's too), "spline" or "free".
    kind: str = eqx.field(static=True)

    def __check_init__(self):
        if self.kind not in ("poly", "spline", "free"):
            raise ValueError(
                f"`PathModel(kind={self.kind!r})` must be 'poly', 'spline' or 'free' (the arc is "
                "kind 'poly' with `arc` true: `make_path_model('arc', …)`)"
            )

    @property
    def moments(self) -> int:
        return self.basis_D.shape[0]

    @property
    def n_params(self) -> int:
        return 3 * self.basis_D.shape[1] + 2 * self.basis_r.shape[1]

    def _evaluate(self, cD, cr, BD, Br, rz):
        """(r, D) on the bases BD, Br (the moments' or the sub-samples'), spin rz."""
        arc = self.is_arc()
        if arc is None:
            # Traced (the fit's program): both evaluated and one kept, a few operations
            # against a render.
            D = jnp.where(self.arc, self._arc_at(cD, BD[:, 1]), BD @ cD)
        else:
            D = self._arc_at(cD, BD[:, 1]) if arc else BD @ cD
        return jnp.concatenate([Br @ cr, rz[:, None]], axis=-1), D

    def is_arc(self) -> bool | None:
        """Whether this is the arc; None where that is only known at run time (traced)."""
        if self.kind != "poly" or self.basis_D.shape[-1] < ARC_ROWS:
            return False  # no room for the arc's rows
        if isinstance(self.arc, jax.core.Tracer):
            return None
        return bool(np.all(np.asarray(self.arc)))

    def _arc_at(self, cD, xs):
        # The shapes are normalised over the moments (basis_D), evaluated at times xs.
        f1, f2 = arc_shapes(self.basis_D[:, 1], cD[4, 0], xs)
        return cD[0] + xs[:, None] * cD[1] + f1[:, None] * cD[2] + f2[:, None] * cD[3]

    def poses(self, cD: Float[Array, "K 3"], cr: Float[Array, "Kr 2"]):
        """(r (N, 3), D (N, 3)) from the coefficients."""
        return self._evaluate(cD, cr, self.basis_D, self.basis_r, self.rz)

    def sub_poses(self, cD: Float[Array, "K 3"], cr: Float[Array, "Kr 2"]):
        """(r (M, 3), D (M, 3)) at the exposure's sub-sample times.

        The continuous models are evaluated there, on the path itself: a chord between
        moments cuts the corners of a curved path (on a 30 px, 270° arc by ≈ 0.05 px on
        average, ≈ 0.02 mm, as large as the path's error bound), a bias the fit would
        absorb into the moments. "free" poses are interpolated linearly between moments
        (`render.sample_matrix`), as the renderer does from per-moment poses.
        """
        return self._evaluate(cD, cr, self.sub_basis_D, self.sub_basis_r, self.sub_rz)

    def velocities(self, cD: Float[Array, "K 3"], cr: Float[Array, "Kr 2"]) -> Float[Array, "N 3"]:
        """dD/dt (mm per unit of t, the exposure) at the moments: the path model's own
        derivative ("free": the slope of the piecewise-linear path the renderer draws
        between moments, central where a moment has both neighbours)."""
        arc = self.is_arc()
        if arc is False:
            return self.dbasis_D @ cD
        x = self.basis_D[:, 1]
        # x = 2t − 1: dD/dt = 2 dD/dx.
        V_arc = 2.0 * jax.jvp(lambda xs: self._arc_at(cD, xs), (x,), (jnp.ones_like(x),))[1]
        return V_arc if arc else jnp.where(self.arc, V_arc, self.dbasis_D @ cD)

    def fit_coefficients(self, r: Float[Array, "N 3"], D: Float[Array, "N 3"]):
        """Least-squares coefficients that best reproduce a given per-moment path.

        For "arc": for each span s the arc is linear in c, v, a, b (a variable
        projection), so s is the best of a grid over (0, 2π], refined by golden-section
        search between the grid's neighbours.
        """
        D = jnp.asarray(D)
        cr = jnp.linalg.lstsq(self.basis_r, jnp.asarray(r)[:, :2])[0]
        arc = self.is_arc()
        if arc is None:
            cD = jnp.linalg.lstsq(self.basis_D, D)[0]
            return jnp.where(self.arc, _fit_arc(self.basis_D, D), cD), cr
        return (_fit_arc(self.basis_D, D) if arc else jnp.linalg.lstsq(self.basis_D, D)[0]), cr


@jax.jit
def _fit_arc(basis_D: Float[Array, "N K"], D: Float[Array, "N 3"]) -> Float[Array, "K 3"]:
    """The arc's coefficients (the `PathModel` layout) closest to the moments D.

    Jitted: eagerly, the grid and the golden-section loop cost ~0.6 s a call (the fit
    builds an arc start for every dot).
    """
    one, x = basis_D[:, 0], basis_D[:, 1]

    def for_span(s):
        f1, f2 = arc_shapes(x, s)
        A = jnp.stack([one, x, f1, f2], axis=-1)
        coef = jnp.linalg.lstsq(A, D)[0]
        return coef, jnp.sum((A @ coef - D) ** 2)

    spans = jnp.asarray(_ARC_SPANS, D.dtype)
    j = jnp.argmin(jax.vmap(for_span)(spans)[1])
    lo, hi = spans[jnp.maximum(j - 1, 0)], spans[jnp.minimum(j + 1, spans.size - 1)]
    g = (np.sqrt(5.0) - 1.0) / 2.0

    def golden(_, ab):
        a, b = ab
        c, d = b - g * (b - a), a + g * (b - a)
        left = for_span(c)[1] < for_span(d)[1]
        return jnp.where(left, a, c), jnp.where(left, d, b)

    lo, hi = jax.lax.fori_loop(0, 40, golden, (lo, hi))
    s_best = 0.5 * (lo + hi)
    cD = jnp.zeros((basis_D.shape[1], 3), D.dtype)
    return cD.at[:4].set(for_span(s_best)[0]).at[4, 0].set(s_best)


def make_path_model(
    kind: str,
    moments: int,
    *,
    degree: int = 3,
    tilt_degree: int = 1,
    knots: int = 2,
    rz: float | np.ndarray = 0.0,
    substeps: int = 1,
) -> PathModel:
    """Build a `PathModel` of the given kind ("poly", "spline", "free", "arc") over N
    moments, with `substeps` sub-samples per moment for the exposure integration (their
    times as in `render.sample_matrix`: evenly spread in each moment's interval)."""
    n = int(moments)
    if n < 1:
        raise ValueError(f"`moments={moments}` must be a positive integer")
    if int(substeps) < 1:
        raise ValueError(f"`substeps={substeps}` must be a positive integer")
    t = moment_times(n)
    ts = moment_times(n * int(substeps))  # the sub-times, (i + (j + ½)/S) / N
    W = sample_matrix(n, int(substeps))
    if kind == "poly":
        if degree < 0 or tilt_degree < 0:
            raise ValueError(f"`degree={degree}`, `tilt_degree={tilt_degree}` must be ≥ 0")
        basis_D = lambda u: _legendre(u, min(degree, n - 1))  # noqa: E731
    elif kind == "spline":
        if knots < 0:
            raise ValueError(f"`knots={knots}` must be ≥ 0")
        basis_D = lambda u: _bspline(u, knots)  # noqa: E731
    elif kind == "free":
        basis_D = None
    elif kind == "arc":
        if n < ARC_ROWS:
            raise ValueError(f"`path='arc'` needs ≥ {ARC_ROWS} moments, got {moments}")
        # K = the polynomial's rows at `degree`, at least the arc's: one layout for both.
        basis_D = lambda u: _legendre(u, max(ARC_ROWS - 1, min(degree, n - 1)))  # noqa: E731
        if degree < 0 or tilt_degree < 0:
            raise ValueError(f"`degree={degree}`, `tilt_degree={tilt_degree}` must be ≥ 0")
    else:
        raise ValueError(f"`path={kind!r}` must be 'poly', 'spline', 'free' or 'arc'")
    if basis_D is None:
        BD, Br, BDs, Brs = np.eye(n), np.eye(n), W, W
        dBD = np.gradient(np.eye(n), 1.0 / n, axis=0) if n > 1 else np.zeros((1, 1))
    else:
        BD, BDs = basis_D(t), basis_D(ts)
        Br, Brs = _legendre(t, min(tilt_degree, n - 1)), _legendre(ts, min(tilt_degree, n - 1))
        # A central difference: exact to ~1e-9 relative for these smooth bases.
        h = 1e-5
        dBD = (basis_D(t + h) - basis_D(t - h)) / (2.0 * h)
    rz_arr = np.broadcast_to(np.asarray(rz, dtype=float), (n,)).copy()
    f = jnp.result_type(float)
    return PathModel(
        *(jnp.asarray(x, f) for x in (BD, Br, rz_arr, BDs, Brs, W @ rz_arr, dBD)),
        arc=jnp.asarray(kind == "arc"),
        kind="poly" if kind == "arc" else kind,
    )
