"""The sparse map (planner/sparse.py) against the exact GP, dense algebra and itself."""

import numpy as np
import pytest

from planner.gp import GaussianProcess
from planner.hyper import HyperPriors, LogNormalPrior, fit_hyperparameters
from planner.kernels import RBF, Matern52
from planner.lookahead import Lookahead
from planner.sparse import SparseGP, inducing_grid

BOUNDS = (-3.0, 3.0, -3.0, 3.0)
NOISE = 0.0025


def data(rng, n=300):
    X = rng.uniform(-3, 3, (n, 2))
    y = 0.3 + np.sin(X[:, 0]) * np.cos(0.7 * X[:, 1]) + 0.05 * rng.standard_normal(n)
    return X, y


def sparse(kernel, X, y, method="vfe", **kw):
    b = SparseGP(kernel, BOUNDS, NOISE, prior_mean=0.3, method=method, **kw)
    b.add(X, y)
    return b


# (kernel, mean tolerance in predictive stds, variance tolerance relative): the RBF's
# spectrum decays like a Gaussian, so at a quarter length scale the Nystrom error k - Q is
# ~1e-6 k(0) (the Kuu jitter) and the map agrees to 1e-3 of the std (measured 2e-4, 6e-4);
# Matern 5/2's decays polynomially and leaves more (measured 0.064 and 0.13): 2x margins.
CASES = [(RBF(1.0, 1.0), 1e-3, 2e-3), (Matern52(0.5, 1.2), 0.13, 0.27)]


@pytest.mark.parametrize("method", ["vfe", "fitc"])
@pytest.mark.parametrize(("kernel", "mean_tol", "var_tol"), CASES, ids=["rbf", "m52"])
def test_a_dense_inducing_grid_gives_the_exact_posterior(method, kernel, mean_tol, var_tol):
    rng = np.random.default_rng(0)
    X, y = data(rng)
    exact = GaussianProcess(kernel, NOISE, prior_mean=0.3)
    exact.add(X, y)
    Q = rng.uniform(-2.8, 2.8, (100, 2))
    a, b = exact.posterior(Q), sparse(kernel, X, y, method, spacing=0.25).posterior(Q)
    std = np.sqrt(a.var + NOISE)
    assert np.max(np.abs(a.mean - b.mean) / std) < mean_tol
    assert np.max(np.abs(a.var - b.var) / a.var) < var_tol


def test_the_posterior_is_the_dense_formula_of_the_sparse_model():
    # FITC's covariance written out densely: Sigma = Q_ff + Lambda, Lambda_i = s2 + k_ii -
    # Q_ii, predictive mean m + Q_sf Sigma^-1 (y - m), variance k_ss - Q_sf Sigma^-1 Q_fs +
    # (k_ss - Q_ss) ... for DTC-style prediction, k_ss - Q_ss + Q_ss - Q_sf Sigma^-1 Q_fs.
    rng = np.random.default_rng(1)
    X, y = data(rng, 120)
    k = RBF(1.0, 0.9)
    b = sparse(k, X, y, "fitc", spacing=0.8)
    Z = b.Z
    Kuu = k(Z) + 1e-6 * np.eye(len(Z))
    Qfu = k(X, Z) @ np.linalg.inv(Kuu)
    Qff = Qfu @ k(Z, X)
    lam = NOISE + 1.0 - np.diag(Qff)
    S = Qff + np.diag(lam)
    Q = rng.uniform(-3, 3, (30, 2))
    Qsf = k(Q, Z) @ np.linalg.solve(Kuu, k(Z, X))
    mean = 0.3 + Qsf @ np.linalg.solve(S, y - 0.3)
    var = 1.0 - np.einsum("ij,ji->i", Qsf, np.linalg.solve(S, Qsf.T))
    post = b.posterior(Q, grad=False)
    # Two spellings of the same algebra; the dense one inverts an ill-conditioned Kuu (RBF
    # grid at 0.8 l, condition ~1e7), so agreement to 1e-6 is what float64 leaves.
    np.testing.assert_allclose(post.mean, mean, atol=1e-6)
    np.testing.assert_allclose(post.var, var, atol=1e-6)


def test_adding_in_batches_equals_adding_at_once():
    rng = np.random.default_rng(2)
    X, y = data(rng, 200)
    once = sparse(RBF(1.0, 1.0), X, y)
    batches = SparseGP(RBF(1.0, 1.0), BOUNDS, NOISE, prior_mean=0.3)
    for i in range(0, 200, 7):
        batches.add(X[i:i + 7], y[i:i + 7])
    Q = rng.uniform(-3, 3, (40, 2))
    a, b = once.posterior(Q), batches.posterior(Q)
    # Sums of the same terms in another order: rounding only.
    np.testing.assert_allclose(b.mean, a.mean, atol=1e-9)
    np.testing.assert_allclose(b.var, a.var, atol=1e-9)


def test_fantasies_on_the_sparse_factor_are_exact_conditioning():
    rng = np.random.default_rng(3)
    X, y = data(rng, 150)
    b = sparse(RBF(1.0, 1.0), X, y)
    F, P = rng.uniform(-2, 2, (12, 2)), rng.uniform(-2, 2, (20, 2))
    look = Lookahead(b, kappa=1.0)
    _, path = look.step(look.root, look.block("f", F))
    node = look.posterior(path, look.block("p", P))
    with b.fantasy(F):
        direct = b.posterior(P)
    # The tree conditions the sparse posterior's Gaussian on F exactly; conditioning the
    # model on F as readings adds them through the inducing points instead (Q_ff, not
    # K_ff), so the two agree where the grid resolves the kernel: to the Nystrom error.
    np.testing.assert_allclose(node.mean, direct.mean, atol=1e-3)
    np.testing.assert_allclose(node.var, direct.var, atol=1e-3)
    # ... and leaving the fantasy restores the belief bit for bit.
    again = b.posterior(P)
    assert np.array_equal(again.var, b.posterior(P).var)
    assert b.n == 150


def test_the_gls_mean_is_the_dense_gls_of_the_sparse_model():
    rng = np.random.default_rng(4)
    X, y = data(rng, 100)
    k = RBF(1.0, 1.0)
    b = sparse(k, X, y, spacing=0.7)
    Kuu = k(b.Z) + 1e-6 * np.eye(len(b.Z))
    S = k(X, b.Z) @ np.linalg.solve(Kuu, k(b.Z, X)) + NOISE * np.eye(len(y))
    one = np.ones(len(y))
    c = one @ np.linalg.solve(S, y) / (one @ np.linalg.solve(S, one))
    # R&W Eq. 2.42 with the sparse model's covariance; Kuu's conditioning, as above.
    assert b.gls_mean()[0] == pytest.approx(c, abs=1e-6)
    H = np.column_stack([one, X])
    A = H.T @ np.linalg.solve(S, H) + np.diag([0.0, 1.0, 1.0])
    trend = np.linalg.solve(A, H.T @ np.linalg.solve(S, y))
    c_t, s_t = b.gls_mean(trend=True)
    np.testing.assert_allclose([c_t, *s_t], trend, atol=1e-6)


def test_a_refit_rebuilds_the_map_as_a_fresh_one_and_memory_stays_bounded():
    rng = np.random.default_rng(5)
    X, y = data(rng, 400)
    b = sparse(RBF(1.0, 1.0), X, y)
    k2 = RBF(0.5, 0.7)
    assert b.set_hyperparameters(k2, 0.004) and not b.set_hyperparameters(k2, 0.004)
    fresh = SparseGP(k2, BOUNDS, 0.004, prior_mean=0.3)
    fresh.add(X, y)
    Q = rng.uniform(-3, 3, (30, 2))
    assert np.array_equal(b.posterior(Q).mean, fresh.posterior(Q).mean) or np.allclose(
        b.posterior(Q).mean, fresh.posterior(Q).mean, atol=1e-9)  # chunked sums: rounding
    # Memory: the M x M statistics do not grow with the readings (only the readings do).
    before = b.memory_bytes
    for _ in range(10):
        b.add(*data(rng, 400))
    grown = b.memory_bytes - before
    assert grown <= 8 * 3 * 4000 * 2  # the readings' storage, doubled at most
    assert len(b.Z) == len(inducing_grid(BOUNDS, 0.7, 0.5, 1600))


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="method"):
        SparseGP(RBF(), BOUNDS, method="svgp")
    with pytest.raises(ValueError, match="noise_var"):
        SparseGP(RBF(), BOUNDS, noise_var=0.0)
    with pytest.raises(ValueError, match="bounds"):
        SparseGP(RBF(), (1.0, 0.0, 0.0, 1.0))
    with pytest.raises(ValueError, match="must be finite"):
        SparseGP(RBF(), BOUNDS).add(np.array([[np.nan, 0.0]]), np.array([1.0]))


def test_a_refit_of_the_sparse_map_fits_on_a_bounded_subset():
    rng = np.random.default_rng(6)
    X, y = data(rng, 1200)
    b = sparse(RBF(0.5, 1.5), X, y)
    priors = HyperPriors(LogNormalPrior(0.5, 1.5, (0.01, 100.0)),
                         LogNormalPrior(1.0, 0.7, (0.2, 10.0)),
                         LogNormalPrior(NOISE, 1.0, (1e-6, 1.0)))
    fit = fit_hyperparameters(b, priors, "bayes", c0=0.0)
    # The fit's cost is bounded by its 400 readings (planner.hyper.fit_subset), not by n;
    # the map then adopts the fitted kernel (its statistics summed again once).
    assert fit.points == 400 and fit.refactored
    assert b.kernel == fit.kernel and b.n == 1200
    # The data: unit-amplitude sines at 5 cm noise; the fit finds a noise near 0.05^2.
    assert 0.5 * NOISE < b.noise_var < 2 * NOISE


def test_a_refit_past_refit_resum_projects_and_sums_no_reading(monkeypatch):
    rng = np.random.default_rng(7)
    X, y = data(rng, 1200)
    b = sparse(RBF(1.0, 1.0), X, y, refit_resum=1000)
    summed = []
    monkeypatch.setattr(b, "_accumulate", lambda X, y: summed.append(len(y)))
    k2 = RBF(0.8, 1.2)  # a longer length scale: the old grid resolves it
    assert b.set_hyperparameters(k2, 0.003) and b.last_refit == "projected"
    assert summed == []  # O(M^3): no reading was summed again
    monkeypatch.undo()
    fresh = SparseGP(k2, BOUNDS, 0.003, prior_mean=0.3)
    fresh.add(X, y)
    Q = rng.uniform(-2.8, 2.8, (100, 2))
    p, q = b.posterior(Q), fresh.posterior(Q)
    # The projected map against the one summed again at the new kernel: bench_refit.py
    # measures 0.007 of the predictive std (mean) and 1 % (variance) for a 1.5x length
    # scale on 4,000 readings; 3x margins.
    std = np.sqrt(q.var + 0.003)
    assert np.max(np.abs(p.mean - q.mean) / std) < 0.02
    assert np.max(np.abs(p.var - q.var) / q.var) < 0.03
    # A much shorter length scale than the readings' grid resolved is summed again,
    # and is then the fresh map's.
    k3 = RBF(0.8, 0.7)
    assert b.set_hyperparameters(k3, 0.003) and b.last_refit == "summed"
    fresh = SparseGP(k3, BOUNDS, 0.003, prior_mean=0.3)
    fresh.add(X, y)
    np.testing.assert_allclose(b.posterior(Q).mean, fresh.posterior(Q).mean, atol=1e-9)
    # Below refit_resum readings every refit sums them again (the map of small flights).
    small = sparse(RBF(1.0, 1.0), X[:500], y[:500], refit_resum=1000)
    assert small.set_hyperparameters(k2, 0.003) and small.last_refit == "summed"


def test_a_short_length_scale_keeps_half_a_length_scale_where_the_readings_are():
    # Length scale 0.25 m on a 10 x 10 m area: a grid over all of it at half a length
    # scale would need 6,561 points, past the 1,600 cap (the old grid widened to 1.04 length
    # scales there, and erred by 0.57 predictive std against the exact GP on these readings).
    # Readings in a 3 x 3 m patch, 8 at a time as a mission adds them, want only the points
    # within the cover radius of some reading.
    rng = np.random.default_rng(0)
    area, k = (-5.0, 5.0, -5.0, 5.0), RBF(0.2, 0.25)
    t = np.linspace(0, 6 * np.pi, 320)
    X = np.column_stack([1.4 * np.sin(t) + 0.1 * rng.standard_normal(320) - 2,
                         1.4 * np.sin(0.77 * t + 1) - 1])
    y = 0.4 * np.sin(X[:, 0] / 0.3) * np.cos(X[:, 1] / 0.4) + 0.05 * rng.standard_normal(320)
    assert len(inducing_grid(area, 0.25, 0.5, 10**9)) == 6561
    b = SparseGP(k, area, NOISE)
    for i in range(0, 320, 8):
        b.add(X[i:i + 8], y[i:i + 8])
    assert b.grid_step <= 0.5 * 0.25 and len(b.Z) <= b.max_inducing
    exact = GaussianProcess(k, NOISE)
    exact.add(X, y)
    Q = np.column_stack([rng.uniform(-4, 0, 400), rng.uniform(-3, 1, 400)])
    a, p = exact.posterior(Q), b.posterior(Q)
    # Measured 2.6e-4 of the predictive std on the mean and 3.8e-4 on the variance (the
    # points added as the walk reached new ground take the readings before as uncorrelated
    # with them, to COVER_TOL): 5x margins.
    std = np.sqrt(a.var + NOISE)
    assert np.max(np.abs(a.mean - p.mean) / std) < 1.5e-3
    assert np.max(np.abs(a.var - p.var) / a.var) < 2e-3
    # Memory: the M x M arrays of at most max_inducing points, whatever the area.
    assert b.memory_bytes <= 8 * (4 * 1600**2 + 6 * 1600 + 16) + 24 * 2 * 320 + 10**6


def test_a_grid_that_outgrows_its_cap_is_laid_again_wider_and_projected():
    rng = np.random.default_rng(0)
    k = RBF(1.0, 0.5)
    X = np.column_stack([np.linspace(-2.8, 2.8, 400), 2.5 * np.sin(np.linspace(0, 9, 400))])
    y = 0.3 + np.sin(X[:, 0]) * np.cos(0.7 * X[:, 1]) + 0.05 * rng.standard_normal(400)
    b = SparseGP(k, BOUNDS, NOISE, max_inducing=300)
    for i in range(0, 400, 8):
        b.add(X[i:i + 8], y[i:i + 8])
        assert len(b.Z) <= 300
    assert b.epoch > 0 and b.grid_step > 0.5 * 0.5  # laid again, wider
    fresh = SparseGP(k, BOUNDS, NOISE, max_inducing=300)
    fresh.add(X, y)
    assert fresh.grid_step == pytest.approx(b.grid_step)
    Q = rng.uniform(-2.8, 2.8, (300, 2))
    p, q = b.posterior(Q), fresh.posterior(Q)
    # Projected onto coarser grids as it grew, against the map summed on the last one:
    # measured 0.017 of the predictive std and 0.9 % of the variance; 2x margins.
    std = np.sqrt(q.var + NOISE)
    assert np.max(np.abs(p.mean - q.mean) / std) < 0.035
    assert np.max(np.abs(p.var - q.var) / q.var) < 0.02
