"""Tests of jaxblur.relax against pyamg (one sweep to 1e-12) and against theory (Poisson spectra,
Ostrowski–Reich, least squares), plus statuses, bad input, vmap, autodiff and lineax/optimistix.

Sizes are small on purpose: compile time dominates on CPU.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
import pytest
import scipy.sparse as sp
from jax.test_util import check_grads
from pyamg.gallery import poisson
from pyamg.relaxation import relaxation as amg

from jaxblur import relax

RNG = np.random.default_rng(1234)


def _dominant(n, rng):
    """A random nonsymmetric, strictly diagonally dominant matrix (GS/SOR/Jacobi converge)."""
    A = rng.normal(size=(n, n))
    return A + np.diag(np.abs(A).sum(axis=1) + 1.0)


def _spd(n, rng):
    B = rng.normal(size=(n, n))
    return B @ B.T + np.eye(n)


@pytest.fixture(scope="module")
def systems():
    rng = np.random.default_rng(0)
    return {
        "dominant": _dominant(12, rng),
        "poisson2d": poisson((4, 4), format="csr").toarray(),
    }


# ---------------------------------------------------------------------------------------------
# agreement with pyamg: one (and three) sweeps from a random start


def _pyamg(fn, A, x0, b, **kw):
    x = x0.copy()
    fn(sp.csr_array(A), x, b, **kw)
    return x


CASES = {
    "sor-forward": (
        lambda A, b, x0, k: relax.sor(A, b, omega=1.3, x0=x0, max_steps=k, sweep="forward"),
        lambda A, b, x0, k: _pyamg(amg.sor, A, x0, b, omega=1.3, iterations=k, sweep="forward"),
    ),
    "sor-backward": (
        lambda A, b, x0, k: relax.sor(A, b, omega=0.8, x0=x0, max_steps=k, sweep="backward"),
        lambda A, b, x0, k: _pyamg(amg.sor, A, x0, b, omega=0.8, iterations=k, sweep="backward"),
    ),
    # pyamg's symmetric SOR ignores omega, so the reference is its forward then backward sweep.
    "ssor": (
        lambda A, b, x0, k: relax.ssor(A, b, omega=1.3, x0=x0, max_steps=k),
        lambda A, b, x0, k: _pyamg_ssor(A, x0, b, 1.3, k),
    ),
    "gs-forward": (
        lambda A, b, x0, k: relax.gauss_seidel(A, b, x0=x0, max_steps=k),
        lambda A, b, x0, k: _pyamg(amg.gauss_seidel, A, x0, b, iterations=k, sweep="forward"),
    ),
    "gs-backward": (
        lambda A, b, x0, k: relax.gauss_seidel(A, b, x0=x0, max_steps=k, sweep="backward"),
        lambda A, b, x0, k: _pyamg(amg.gauss_seidel, A, x0, b, iterations=k, sweep="backward"),
    ),
    "gs-symmetric": (
        lambda A, b, x0, k: relax.gauss_seidel(A, b, x0=x0, max_steps=k, sweep="symmetric"),
        lambda A, b, x0, k: _pyamg(amg.gauss_seidel, A, x0, b, iterations=k, sweep="symmetric"),
    ),
    "jacobi": (
        lambda A, b, x0, k: relax.jacobi(A, b, omega=0.7, x0=x0, max_steps=k),
        lambda A, b, x0, k: _pyamg(amg.jacobi, A, x0, b, omega=0.7, iterations=k),
    ),
    # Kaczmarz is Gauss–Seidel on A Aᵀ z = b, x = Aᵀz: pyamg's gauss_seidel_ne.
    "kaczmarz-forward": (
        lambda A, b, x0, k: relax.kaczmarz(A, b, omega=1.2, x0=x0, max_steps=k),
        lambda A, b, x0, k: _pyamg(amg.gauss_seidel_ne, A, x0, b, omega=1.2, iterations=k),
    ),
    "kaczmarz-symmetric": (
        lambda A, b, x0, k: relax.kaczmarz(A, b, omega=0.9, x0=x0, max_steps=k, sweep="symmetric"),
        lambda A, b, x0, k: _pyamg(
            amg.gauss_seidel_ne, A, x0, b, omega=0.9, iterations=k, sweep="symmetric"
        ),
    ),
    # SIRT (eq. 11) is Jacobi on the normal equations RᵀR x = Rᵀy (eqs. 5–6).
    "sirt": (
        lambda A, b, x0, k: relax.sirt(A, b, omega=0.9, x0=x0, max_steps=k),
        lambda A, b, x0, k: _pyamg(amg.jacobi, A.T @ A, x0, A.T @ b, omega=0.9, iterations=k),
    ),
}


def _pyamg_ssor(A, x0, b, omega, k):
    x = x0.copy()
    for _ in range(k):
        amg.sor(sp.csr_array(A), x, b, omega=omega, sweep="forward")
        amg.sor(sp.csr_array(A), x, b, omega=omega, sweep="backward")
    return x


@pytest.mark.parametrize("case", sorted(CASES))
@pytest.mark.parametrize("system", ["dominant", "poisson2d"])
def test_sweeps_match_pyamg(systems, case, system):
    ours, theirs = CASES[case]
    A = systems[system]
    rng = np.random.default_rng(7)
    b, x0 = rng.normal(size=len(A)), rng.normal(size=len(A))
    for k in (1, 3):
        expect = theirs(A, b, x0, k)
        got = np.asarray(ours(A, b, x0, k).value)
        np.testing.assert_allclose(got, expect, rtol=1e-12, atol=1e-12 * np.abs(expect).max())


def test_pyamg_symmetric_sor_ignores_omega(systems):
    """Why the SSOR case above does not call pyamg's sweep="symmetric": it drops omega."""
    A = systems["dominant"]
    b, x0 = np.ones(len(A)), np.zeros(len(A))
    pyamg_sym = _pyamg(amg.sor, A, x0, b, omega=1.3, sweep="symmetric")
    np.testing.assert_allclose(pyamg_sym, relax.ssor(A, b, omega=1.0, max_steps=1).value)
    assert np.abs(pyamg_sym - relax.ssor(A, b, omega=1.3, max_steps=1).value).max() > 1e-3


# ---------------------------------------------------------------------------------------------
# theory: the 2D Poisson model problem and Ostrowski–Reich

M = 10  # interior grid points per side, h = 1/(M + 1)
H = 1.0 / (M + 1)
RHO_J = np.cos(np.pi * H)
W_OPT = 2 / (1 + np.sin(np.pi * H))


def _rho_sor_theory(w, mu=RHO_J):
    """Young's formula for consistently ordered matrices with Jacobi radius mu."""
    if w >= 2 / (1 + np.sqrt(1 - mu**2)):
        return w - 1
    return ((w * mu + np.sqrt(w**2 * mu**2 - 4 * (w - 1))) / 2) ** 2


def _factor(history, k1, k2):
    h = np.asarray(history)
    return (h[k2 - 1] / h[k1 - 1]) ** (1 / (k2 - k1))


@pytest.fixture(scope="module")
def poisson_runs():
    """Residual histories for A x = 0 from a random x0 (so the error is x itself and decays
    geometrically down to underflow instead of stalling at round-off): long windows make
    the Jordan-block bias of SOR at w_opt (error ~ k·rho^k) small."""
    A = jnp.asarray(poisson((M, M), format="csr").toarray())
    x0 = jnp.asarray(np.random.default_rng(3).normal(size=M * M))
    b = jnp.zeros(M * M)
    steps = 600
    ws = jnp.asarray([1.0, 1.3, W_OPT, 1.8, 1.95])
    sor_hist = jax.jit(
        jax.vmap(
            lambda w: relax.sor(A, b, omega=w, x0=x0, max_steps=steps, record_residuals=True).stats[
                "residual_norms"
            ]
        )
    )(ws)
    jac = relax.jacobi(A, b, x0=x0, max_steps=steps, record_residuals=True)
    return {"ws": np.asarray(ws), "sor": np.asarray(sor_hist), "jacobi": jac}


def test_poisson_jacobi_radius(poisson_runs):
    measured = _factor(poisson_runs["jacobi"].stats["residual_norms"], 300, 600)
    # Compare rates (-log rho), which is what a percentage means for rho close to 1.
    assert -np.log(measured) == pytest.approx(-np.log(RHO_J), rel=0.02)


@pytest.mark.parametrize("i", range(5))
def test_poisson_sor_radius(poisson_runs, i):
    w = poisson_runs["ws"][i]
    measured = _factor(poisson_runs["sor"][i], 300, 600)
    theory = _rho_sor_theory(w)
    # At and above w_opt the iteration matrix is defective / all eigenvalues share |w - 1|,
    # so the measured factor converges slowly from above: allow 2 % on the rate.
    assert -np.log(measured) == pytest.approx(-np.log(theory), rel=0.02), (w, measured, theory)


def test_poisson_optimum_is_best(poisson_runs):
    rates = [_factor(h, 300, 600) for h in poisson_runs["sor"]]
    assert int(np.argmin(rates)) == 2  # the W_OPT entry
    assert rates[2] == pytest.approx(W_OPT - 1, rel=0.02)
    assert rates[0] == pytest.approx(RHO_J**2, rel=0.01)  # Gauss–Seidel: rho_J²


@pytest.fixture(scope="module")
def spd_sweep():
    rng = np.random.default_rng(5)
    A = _spd(8, rng)
    x0 = rng.normal(size=8)
    ws = np.array([-0.2, 0.3, 0.9, 1.4, 1.9, 2.2])
    run = jax.jit(
        jax.vmap(
            lambda w: relax.sor(
                A, np.zeros(8), omega=w, x0=x0, max_steps=600, record_residuals=True
            )
        )
    )
    return A, ws, run(jnp.asarray(ws))


def test_ostrowski_reich(spd_sweep):
    """SOR on an SPD matrix converges for every w in (0, 2) and diverges outside (Kahan)."""
    A, ws, out = spd_sweep
    D, L, U = np.diag(np.diag(A)), np.tril(A, -1), np.triu(A, 1)
    for i, w in enumerate(ws):
        G = np.linalg.solve(D + w * L, (1 - w) * D - w * U)
        rho = np.abs(np.linalg.eigvals(G)).max()
        hist = out.stats["residual_norms"][i]
        if 0 < w < 2:
            assert rho < 1
            assert (out.result == relax.RESULTS.successful)[i]
            assert hist[-1] < 1e-6 * hist[0]
            if rho > 0.3:  # fast ones hit the window's end too soon to measure
                assert _factor(hist, 100, 300) == pytest.approx(rho, rel=0.03)
        else:
            assert rho >= abs(w - 1) - 1e-12
            assert hist[-1] > 1e3 * hist[0]
            assert (out.result == relax.RESULTS.diverged)[i]


# ---------------------------------------------------------------------------------------------
# SIRT and Kaczmarz against least squares / exact solutions


@pytest.fixture(scope="module")
def lsq():
    rng = np.random.default_rng(11)
    R = rng.normal(size=(20, 6))
    y = rng.normal(size=20)
    return R, y, np.linalg.lstsq(R, y, rcond=None)[0]


def test_sirt_converges_to_least_squares_at_predicted_rate(lsq):
    R, y, x_ls = lsq
    d = (R**2).sum(axis=0)
    mu = np.linalg.eigvalsh((R / np.sqrt(d)).T @ (R / np.sqrt(d)))  # spectrum of D⁻¹RᵀR
    w = 1.0
    assert w < 2 / mu.max()
    sol = relax.sirt(R, y, omega=w, max_steps=4000, rtol=1e-12, record_residuals=True)
    assert sol.result == relax.RESULTS.successful
    np.testing.assert_allclose(sol.value, x_ls, rtol=1e-9, atol=1e-11)
    rho = np.abs(1 - w * mu).max()
    hist = sol.stats["normal_residual_norms"]
    assert _factor(hist, 20, 80) == pytest.approx(rho, rel=0.03)
    # the data residual ends at the least-squares residual, not at zero
    assert sol.stats["residual_norm"] == pytest.approx(np.linalg.norm(y - R @ x_ls), rel=1e-9)


def test_sirt_function_operator_and_column_norms():
    rng = np.random.default_rng(2)
    K1 = jnp.asarray(rng.normal(size=(3, 5)))
    K2 = jnp.asarray(rng.normal(size=(2, 4)))

    def R(img):  # a linear map of a (5, 4) image to a (3, 2) one: a separable 'blur'
        return K1 @ img @ K2.T

    x_like = jax.ShapeDtypeStruct((5, 4), jnp.float64)
    Rmat = jax.jacfwd(R)(jnp.zeros((5, 4))).reshape(-1, 20)
    d = relax.column_sq_norms(R, x_like, batch_size=7)
    np.testing.assert_allclose(d, (Rmat**2).sum(0).reshape(5, 4), rtol=1e-13)
    y = jnp.asarray(rng.normal(size=(3, 2)))
    x0 = jnp.asarray(rng.normal(size=(5, 4)))
    by_fn = relax.sirt(R, y, omega=0.8, x0=x0, max_steps=4)
    by_mat = relax.sirt(Rmat, y.ravel(), omega=0.8, x0=x0.ravel(), max_steps=4)
    np.testing.assert_allclose(by_fn.value.ravel(), by_mat.value, rtol=1e-12)
    given = relax.sirt(R, y, omega=0.8, x0=x0, col_sq_norms=d, max_steps=4)
    np.testing.assert_allclose(given.value, by_fn.value, rtol=1e-12)


def test_kaczmarz_consistent_overdetermined():
    rng = np.random.default_rng(4)
    R = rng.normal(size=(15, 5))
    x_true = rng.normal(size=5)
    sol = relax.kaczmarz(R, R @ x_true, omega=1.0, max_steps=500, rtol=1e-13)
    assert sol.result == relax.RESULTS.successful
    assert sol.stats["num_steps"] < 500
    np.testing.assert_allclose(sol.value, x_true, rtol=1e-10)


# ---------------------------------------------------------------------------------------------
# stopping rules and statuses


def test_exact_step_count_and_tolerance(systems):
    A = systems["poisson2d"]
    b = np.ones(len(A))
    fixed = relax.sor(A, b, omega=1.2, max_steps=17, record_residuals=True)
    assert int(fixed.stats["num_steps"]) == 17
    assert np.all(np.isfinite(fixed.stats["residual_norms"]))
    assert fixed.result == relax.RESULTS.successful

    tol = 1e-9 * np.linalg.norm(b)
    stop = relax.sor(A, b, omega=1.2, max_steps=200, rtol=1e-9, record_residuals=True)
    k = int(stop.stats["num_steps"])
    hist = np.asarray(stop.stats["residual_norms"])
    assert stop.result == relax.RESULTS.successful
    assert 1 < k < 200
    assert hist[k - 1] <= tol < hist[k - 2]
    assert np.all(np.isnan(hist[k:]))
    np.testing.assert_allclose(stop.value, np.linalg.solve(A, b), rtol=1e-7)

    short = relax.sor(A, b, omega=1.2, max_steps=3, rtol=1e-9)
    assert short.result == relax.RESULTS.max_steps_reached
    with pytest.raises(Exception, match="did not reach"):
        relax.sor(A, b, omega=1.2, max_steps=3, rtol=1e-9, throw=True).value.block_until_ready()


def test_nonfinite_and_traced_omega_statuses(systems):
    A = systems["dominant"]
    b = np.ones(len(A))
    bad = b.copy()
    bad[3] = np.nan
    assert relax.sor(A, bad, omega=1.1, max_steps=4).result == relax.RESULTS.nonfinite
    assert relax.sirt(A, bad, omega=1.1, max_steps=4).result == relax.RESULTS.nonfinite
    out = jax.jit(lambda w: relax.sor(A, b, omega=w, max_steps=4).result)(2.5)
    assert out == relax.RESULTS.diverged
    # Jacobi with w in (0, 2) but beyond 2/lambda_max(D⁻¹A) diverges by growth, caught too.
    P = systems["poisson2d"]
    grow = relax.jacobi(P, np.ones(len(P)), omega=1.9, max_steps=400)
    assert grow.result == relax.RESULTS.diverged


def test_bad_input_messages(systems):
    A = systems["dominant"]
    b = np.ones(len(A))
    with pytest.raises(ValueError, match=r"`sor\(omega=2.5\)` must lie in \(0, 2\)"):
        relax.sor(A, b, omega=2.5, max_steps=3)
    with pytest.raises(ValueError, match=r"`jacobi\(omega=0.0\)` must lie in \(0, 2\)"):
        relax.jacobi(A, b, omega=0.0, max_steps=3)
    with pytest.raises(ValueError, match=r"`sirt\(omega=-1\)`"):
        relax.sirt(A, b, omega=-1, max_steps=3)
    with pytest.raises(ValueError, match=r"`SOR\(omega=2.0\)` must lie in \(0, 2\)"):
        relax.SOR(omega=2.0, max_steps=3)
    with pytest.raises(ValueError, match=r"`sor\(A\)` must be a square matrix"):
        relax.sor(A[:, :5], b, omega=1.0, max_steps=3)
    with pytest.raises(ValueError, match=r"`sor\(b\)` must have shape \(12,\)"):
        relax.sor(A, b[:5], omega=1.0, max_steps=3)
    with pytest.raises(ValueError, match=r"`jacobi\(x0\)` must have shape"):
        relax.jacobi(A, b, x0=b[:5], max_steps=3)
    with pytest.raises(ValueError, match=r"`kaczmarz\(y\)` must have shape"):
        relax.kaczmarz(A, b[:5], max_steps=3)
    with pytest.raises(ValueError, match=r"`sor\(max_steps=0\)`"):
        relax.sor(A, b, omega=1.0, max_steps=0)
    with pytest.raises(ValueError, match=r"`sor\(sweep='sideways'\)`"):
        relax.sor(A, b, omega=1.0, max_steps=1, sweep="sideways")
    with pytest.raises(ValueError, match=r"`sirt\(R=<function>\)` needs `x0`"):
        relax.sirt(lambda x: x, b, omega=1.0, max_steps=1)
    Z = A.copy()
    Z[4, 4] = 0.0
    with pytest.raises(ValueError, match=r"`gauss_seidel\(A\)` has a zero on its diagonal.*row 4"):
        relax.gauss_seidel(Z, b, max_steps=1)
    # a traced diagonal cannot be inspected at trace time: a runtime error via eqx.error_if
    with pytest.raises(Exception, match="zero on its diagonal"):
        jax.jit(lambda M: relax.jacobi(M, b, max_steps=1).value)(Z).block_until_ready()


# ---------------------------------------------------------------------------------------------
# vmap and autodiff


def test_vmap_over_omega_and_rhs(systems):
    A = systems["poisson2d"]
    rng = np.random.default_rng(9)
    B = jnp.asarray(rng.normal(size=(5, len(A))))
    ws = jnp.linspace(0.1, 1.9, 64)
    run = jax.jit(
        jax.vmap(
            jax.vmap(lambda w, b: relax.ssor(A, b, omega=w, max_steps=30).value, (None, 0)),
            (0, None),
        )
    )
    X = run(ws, B)
    assert X.shape == (64, 5, len(A))
    for i, j in [(0, 0), (37, 4), (63, 2)]:
        one = relax.ssor(A, B[j], omega=float(ws[i]), max_steps=30).value
        np.testing.assert_allclose(X[i, j], one, rtol=1e-12, atol=1e-14)
    # the best of them has converged to the exact solutions
    np.testing.assert_allclose(X[40], np.linalg.solve(A, B.T).T, rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize(
    "method",
    [
        lambda A, b, w: relax.jacobi(A, b, omega=w, max_steps=4),
        lambda A, b, w: relax.sor(A, b, omega=w, max_steps=4),
        lambda A, b, w: relax.sor(A, b, omega=w, max_steps=3, sweep="symmetric"),
        lambda A, b, w: relax.sirt(A, b, omega=w, max_steps=4),
        lambda A, b, w: relax.kaczmarz(A, b, omega=w, max_steps=2),
    ],
    ids=["jacobi", "sor", "ssor", "sirt", "kaczmarz"],
)
def test_gradients_match_finite_differences(systems, method):
    A = jnp.asarray(systems["dominant"][:6, :6])
    b = jnp.asarray(np.random.default_rng(8).normal(size=6))

    def loss(A, b, w):
        return jnp.sum(jnp.sin(method(A, b, w).value))

    check_grads(jax.jit(loss), (A, b, jnp.asarray(1.1)), order=1, modes=("fwd", "rev"))


def test_gradient_of_converged_solve_is_the_inverse(systems):
    """Through the tolerance (while-loop) path: d(sum x)/db = A⁻ᵀ 1 once converged."""
    A = systems["poisson2d"]
    b = jnp.ones(len(A))
    grad = jax.grad(lambda b: jnp.sum(relax.sor(A, b, omega=1.3, max_steps=300, rtol=1e-14).value))
    np.testing.assert_allclose(grad(b), np.linalg.solve(A.T, np.ones(len(A))), rtol=1e-9)


# ---------------------------------------------------------------------------------------------
# lineax and optimistix


def test_lineax_square_solvers(systems):
    A = jnp.asarray(systems["dominant"])
    b = jnp.asarray(np.random.default_rng(6).normal(size=len(A)))
    x = np.linalg.solve(A, b)
    op = lx.MatrixLinearOperator(A)
    tol = dict(rtol=1e-13, atol=1e-13)
    solvers = [
        relax.Jacobi(omega=0.6, max_steps=3000, **tol),
        relax.GaussSeidel(max_steps=3000, **tol),
        relax.SSOR(omega=1.2, max_steps=3000, **tol),
    ]
    for solver in solvers:
        np.testing.assert_allclose(lx.linear_solve(op, b, solver).value, x, rtol=1e-10)
    # reverse mode goes through solver.transpose (a solve with Aᵀ)
    sor = relax.SOR(omega=1.4, max_steps=3000, **tol)
    g = jax.grad(lambda b: jnp.sum(lx.linear_solve(op, b, sor).value ** 2))(b)
    np.testing.assert_allclose(g, np.linalg.solve(A.T, 2 * x), rtol=1e-8)


def test_lineax_sirt_kaczmarz_and_status(lsq):
    R, y, x_ls = lsq
    op = lx.MatrixLinearOperator(jnp.asarray(R))
    sol = lx.linear_solve(op, jnp.asarray(y), relax.SIRT(omega=1.0, max_steps=4000, rtol=1e-12))
    np.testing.assert_allclose(sol.value, x_ls, rtol=1e-9, atol=1e-11)
    y_c = R @ x_ls  # consistent right-hand side
    sol = lx.linear_solve(op, jnp.asarray(y_c), relax.Kaczmarz(max_steps=2000, rtol=1e-13))
    np.testing.assert_allclose(sol.value, x_ls, rtol=1e-9)
    with pytest.raises(ValueError, match=r"`SOR\(\)` may only be used with square"):
        lx.linear_solve(op, jnp.asarray(y), relax.SOR(omega=1.0, max_steps=5))
    short = lx.linear_solve(
        op, jnp.asarray(y), relax.SIRT(omega=1.0, max_steps=2, rtol=1e-12), throw=False
    )
    assert short.result == lx.RESULTS.max_steps_reached


def test_levenberg_marquardt_with_relaxation_normal_equations():
    """A 6-parameter nonlinear fit whose damped Gauss–Newton steps are solved by SSOR on the
    normal equations (J^T J + lambda I, SPD) agrees with optimistix's default QR solve."""
    t = jnp.linspace(0.0, 3.0, 40)

    def model(p):
        return p[0] * jnp.exp(-p[1] * t) + p[2] * jnp.sin(p[3] * t + p[4]) + p[5]

    truth = jnp.array([2.0, 1.3, 0.5, 2.5, 0.3, 0.1])
    y = model(truth) + 0.01 * jnp.asarray(np.random.default_rng(0).normal(size=t.shape))
    p0 = jnp.array([1.5, 1.0, 0.4, 2.3, 0.2, 0.0])

    def residual(p, args):
        return model(p) - y

    ref = optx.least_squares(residual, optx.LevenbergMarquardt(rtol=1e-10, atol=1e-10), p0)
    inner = relax.SSOR(omega=1.0, max_steps=5000, rtol=1e-14, atol=1e-14)
    lm = optx.LevenbergMarquardt(rtol=1e-10, atol=1e-10, linear_solver=lx.Normal(inner))
    ours = optx.least_squares(residual, lm, p0)
    assert ours.result == optx.RESULTS.successful
    np.testing.assert_allclose(ours.value, ref.value, rtol=1e-8, atol=1e-10)
    assert np.abs(ours.value - truth).max() < 0.1  # noise limits the fit itself


def test_solution_is_a_pytree_under_eqx_filter_jit(systems):
    A = systems["dominant"]
    sol = eqx.filter_jit(lambda b: relax.sor(A, b, omega=1.0, max_steps=2))(jnp.ones(len(A)))
    assert isinstance(sol, relax.RelaxSolution) and sol.value.shape == (len(A),)
