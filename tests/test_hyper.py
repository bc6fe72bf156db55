"""The belief's prior mean and hyper-parameter learning against dense algebra,
scikit-learn and finite differences."""

import numpy as np
import pytest
from scipy.spatial.distance import pdist
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF as SkRBF
from sklearn.gaussian_process.kernels import ConstantKernel, WhiteKernel

from planner.gp import GaussianProcess
from planner.hyper import (
    MEAN_MODELS,
    HyperLearner,
    HyperPriors,
    LearningConfig,
    LogNormalPrior,
    fit_hyperparameters,
    fit_subset,
    neg_log_posterior,
    spans_at_least,
)
from planner.kernels import RBF, Matern52

NOISE = 1e-2


def field(rng, n, kernel, noise, offset=0.0, slope=(0.0, 0.0), half=4.0):
    """n readings of one draw of a GP with `kernel` plus a plane offset + slope . x."""
    X = rng.uniform(-half, half, (n, 2))
    K = kernel(X) + noise * np.eye(n)
    return X, offset + X @ np.asarray(slope) + np.linalg.cholesky(K) @ rng.standard_normal(n)


def broad_priors(kernel, noise):
    """Priors so wide (log sd 1e3) that the MAP fit is the maximum-likelihood fit."""
    return HyperPriors(LogNormalPrior(kernel.variance, 1e3, (1e-4, 1e3)),
                       LogNormalPrior(float(np.min(kernel.lengthscale)), 1e3, (1e-2, 1e2)),
                       LogNormalPrior(noise, 1e3, (1e-6, 1e1)))


def dense_gls(X, y, kernel, noise, trend):
    """GLS coefficients from the dense covariance: (H^T K^-1 H)^-1 H^T K^-1 y."""
    H = np.column_stack([np.ones(len(X)), X]) if trend else np.ones((len(X), 1))
    K = kernel(X) + noise * np.eye(len(X))
    KiH, Kiy = np.linalg.solve(K, H), np.linalg.solve(K, y)
    return np.linalg.solve(H.T @ KiH, H.T @ Kiy)


@pytest.mark.parametrize("trend", [False, True])
def test_gls_mean_from_the_incremental_factor_equals_the_dense_formula(trend):
    rng = np.random.default_rng(3)
    kernel = Matern52(0.5, 1.1)
    X, y = field(rng, 90, kernel, NOISE, offset=2.5, slope=(0.3, -0.1))
    gp = GaussianProcess(kernel, noise_var=NOISE, capacity=8)
    for i in range(0, 90, 8):  # in blocks, growing the storage
        gp.add(X[i:i + 8], y[i:i + 8])
    c, s = gp.gls_mean(trend=trend, slope_std=1e8)  # a negligible ridge
    b = dense_gls(X, y, kernel, NOISE, trend)
    # Both solve the same well-conditioned 1x1 or 3x3 system: rounding only.
    assert c == pytest.approx(b[0], abs=1e-9)
    np.testing.assert_allclose(s, b[1:] if trend else [0.0, 0.0], atol=1e-9)


def test_a_planar_prior_mean_gives_sklearn_on_the_residuals_plus_the_plane():
    rng = np.random.default_rng(4)
    kernel = RBF(0.8, 0.9)
    X, y = field(rng, 60, kernel, NOISE, offset=1.2, slope=(0.2, 0.1))
    Xs = rng.uniform(-4, 4, (50, 2))
    c, s = 1.1, np.array([0.25, 0.05])
    gp = GaussianProcess(kernel, noise_var=NOISE)
    gp.add(X, y)
    gp.set_prior_mean(c, s)  # after the data: O(n), no refactorisation
    epoch = gp.epoch
    post = gp.posterior(Xs)
    sk = GaussianProcessRegressor(ConstantKernel(0.8) * SkRBF(0.9), alpha=NOISE,
                                  optimizer=None).fit(X, y - c - X @ s)
    mean, std = sk.predict(Xs, return_std=True)
    # Exact algebra both ways, as in test_gp.py: 1e-8.
    np.testing.assert_allclose(post.mean, mean + c + Xs @ s, atol=1e-8)
    np.testing.assert_allclose(post.std, std, atol=1e-8)
    assert gp.epoch == epoch  # the factor was kept
    # The mean's gradient includes the plane's slope: central differences of the mean.
    h = 1e-6
    for d in range(2):
        e = np.zeros(2)
        e[d] = h
        fd = (gp.posterior(Xs + e).mean - gp.posterior(Xs - e).mean) / (2 * h)
        np.testing.assert_allclose(post.grad_mean[:, d], fd, atol=1e-6)


def test_same_hyperparameters_keep_the_factor_new_ones_rebuild_it():
    rng = np.random.default_rng(5)
    X, y = field(rng, 40, RBF(1.0, 1.0), NOISE)
    gp = GaussianProcess(RBF(1.0, 1.0), noise_var=NOISE)
    gp.add(X, y)
    assert not gp.set_hyperparameters(RBF(1.0, 1.0), NOISE) and gp.epoch == 0
    assert gp.set_hyperparameters(RBF(0.5, 2.0), 0.1) and gp.epoch == 1
    ref = GaussianProcess(RBF(0.5, 2.0), noise_var=0.1)
    ref.add(X, y)
    np.testing.assert_allclose(gp.posterior(X).mean, ref.posterior(X).mean, atol=1e-10)
    assert gp.log_marginal_likelihood() == pytest.approx(ref.log_marginal_likelihood(),
                                                         abs=1e-9)


def test_the_objective_is_sklearns_log_marginal_likelihood_with_negligible_priors():
    rng = np.random.default_rng(6)
    kernel, noise = RBF(1.3, 0.7), 0.02
    X, y = field(rng, 50, kernel, noise)
    theta = np.log([1.3, 0.7, 0.02])
    f, grad = neg_log_posterior(theta, X, y, kernel, broad_priors(kernel, noise), "fixed")
    sk = GaussianProcessRegressor(ConstantKernel(1.0) * SkRBF(1.0) + WhiteKernel(1.0),
                                  optimizer=None).fit(X, y)
    lml, sk_grad = sk.log_marginal_likelihood(theta, eval_gradient=True)
    # The priors' log sd of 1e3 adds at most ~1e-5 to the value and ~1e-6 to the gradient.
    assert -f == pytest.approx(lml, abs=1e-4)
    np.testing.assert_allclose(-grad, sk_grad, atol=1e-5)


@pytest.mark.parametrize("mean", MEAN_MODELS)
def test_objective_gradient_matches_finite_differences(mean):
    rng = np.random.default_rng(7)
    kernel = Matern52(0.6, (0.9, 1.3))
    X, y = field(rng, 40, kernel, NOISE, offset=0.7, slope=(0.2, -0.3))
    priors = HyperPriors(LogNormalPrior(0.5, 1.0, (1e-3, 10.0)),
                         LogNormalPrior(1.0, 0.7, (0.1, 10.0)),
                         LogNormalPrior(0.01, 1.0, (1e-5, 1.0)))
    params = np.log([0.8, 1.1, 0.7, 0.03])
    fixed = (float(np.median(y)), np.zeros(2))
    f0, grad = neg_log_posterior(params, X, y, kernel, priors, mean, fixed)
    h = 1e-6
    for p in range(len(params)):
        e = np.zeros_like(params)
        e[p] = h
        fd = (neg_log_posterior(params + e, X, y, kernel, priors, mean, fixed)[0]
              - neg_log_posterior(params - e, X, y, kernel, priors, mean, fixed)[0]) / (2 * h)
        # Central differences of a smooth function at h = 1e-6: ~1e-8 absolute error.
        assert grad[p] == pytest.approx(fd, rel=1e-5, abs=1e-6)


def test_a_fit_recovers_the_generating_hyperparameters_and_mean():
    rng = np.random.default_rng(8)
    true, noise, offset = RBF(variance=1.5, lengthscale=0.8), 0.01, 3.0
    X, y = field(rng, 300, true, noise, offset=offset)
    gp = GaussianProcess(RBF(variance=0.3, lengthscale=2.5), noise_var=0.1)
    gp.add(X, y)
    priors = HyperPriors(LogNormalPrior(1.0, 2.0, (1e-3, 1e2)),
                         LogNormalPrior(1.0, 1.0, (0.05, 20.0)),
                         LogNormalPrior(0.0025, 2.0, (1e-6, 1.0)))
    fit = fit_hyperparameters(gp, priors, "gls", restarts=2, rng=np.random.default_rng(0))
    # From 300 points of one draw: the length scale is pinned to ~10 %, the signal variance
    # and with it the constant only loosely (few independent "hills" in an 8 m square:
    # sd of the constant ~ sqrt(1.5 / ~25) = 0.25).
    assert fit.kernel.lengthscale == pytest.approx(0.8, rel=0.15)
    assert fit.kernel.variance == pytest.approx(1.5, rel=0.5)
    assert fit.noise_var == pytest.approx(noise, rel=0.3)
    assert fit.mean[0] == pytest.approx(offset, abs=0.75)
    assert fit.refactored and fit.points == 300
    # The belief is now the exact GP with the fitted parameters and the GLS mean.
    ref = GaussianProcess(fit.kernel, noise_var=fit.noise_var, prior_mean=fit.mean[0])
    ref.add(X, y)
    np.testing.assert_allclose(gp.posterior(X).mean, ref.posterior(X).mean, atol=1e-9)
    assert gp.prior_mean == pytest.approx(dense_gls(X, y, fit.kernel, fit.noise_var,
                                                    False)[0], abs=1e-9)
    # A second fit from there finds the same optimum and keeps the factor.
    again = fit_hyperparameters(gp, priors, "gls")
    assert again.log_posterior == pytest.approx(fit.log_posterior, abs=1e-6)


def test_priors_keep_the_length_scale_inside_its_bounds_on_sixteen_readings():
    """Two actions' worth of readings along a gentle straight slope: maximum likelihood
    (scikit-learn's own optimiser, bounds 1e-5..1e5) explains them with an enormous length
    scale; the MAP fit stays inside the bounds and near its prior median."""
    x = np.linspace(-1.0, 1.0, 16)
    X = np.column_stack([x, np.zeros(16)])
    y = 0.2 * x + 0.01 * np.random.default_rng(9).standard_normal(16)
    sk = GaussianProcessRegressor(ConstantKernel(1.0, (1e-5, 1e5)) * SkRBF(1.0, (1e-5, 1e5))
                                  + WhiteKernel(1e-4, (1e-8, 1.0)),
                                  n_restarts_optimizer=3, random_state=0).fit(X, y)
    sk_lengthscale = sk.kernel_.k1.k2.length_scale
    bounds = (0.2, 5.0)
    priors = HyperPriors(LogNormalPrior(0.25, 1.5, (1e-4, 1e2)),
                         LogNormalPrior(1.0, 0.5, bounds),
                         LogNormalPrior(1e-4, 1.0, (1e-6, 1e-1)))
    gp = GaussianProcess(RBF(0.25, 1.0), noise_var=1e-4)
    gp.add(X, y)
    fit = fit_hyperparameters(gp, priors, "gls", restarts=2, rng=np.random.default_rng(0))
    assert not bounds[0] <= sk_lengthscale <= bounds[1]  # the unregularised fit runs away
    assert bounds[0] <= fit.kernel.lengthscale <= bounds[1]
    assert 0.3 < fit.kernel.lengthscale < 3.0  # within ~2.2 prior sd of the 1 m median


def test_the_fit_subset_is_bounded_and_spans_the_flight():
    idx = fit_subset(10_000, 400)
    assert len(idx) == 400 and idx[0] == 0 and idx[-1] == 9_999
    assert np.all(np.diff(idx) > 0)
    np.testing.assert_array_equal(fit_subset(50, 400), np.arange(50))


def test_the_learner_fits_on_schedule_and_tracks_the_mean_in_between():
    rng = np.random.default_rng(10)
    X, y = field(rng, 80, RBF(0.5, 1.0), NOISE, offset=2.0)
    priors = HyperPriors(LogNormalPrior(1.0, 1.0, (1e-3, 10.0)),
                         LogNormalPrior(1.0, 0.7, (0.2, 5.0)),
                         LogNormalPrior(NOISE, 1.0, (1e-5, 1.0)))
    learner = HyperLearner(LearningConfig(priors, "gls", refit_every=3, min_points=16),
                           np.random.default_rng(0))
    gp = GaussianProcess(RBF(1.0, 1.0), noise_var=NOISE)
    fitted = []
    for step in range(1, 11):
        gp.add(X[8 * (step - 1):8 * step], y[8 * (step - 1):8 * step])
        out = learner.after_step(gp, step)
        fitted.append(out.fit is not None)
        assert out.time_s >= 0
        # Between fits the constant follows the data: the GLS value for the current kernel.
        assert gp.prior_mean == pytest.approx(gp.gls_mean()[0], abs=1e-12)
    # First fit at step 2 (16 readings), then at every third step.
    assert fitted == [False, True, True, False, False, True, False, False, True, False]


def test_bad_priors_and_schedules_are_refused():
    with pytest.raises(ValueError, match="outside its bounds"):
        LogNormalPrior(10.0, 1.0, (0.1, 5.0))
    with pytest.raises(ValueError, match="0 < low < high"):
        LogNormalPrior(1.0, 1.0, (0.0, 5.0))
    with pytest.raises(ValueError, match="log_sd"):
        LogNormalPrior(1.0, 0.0, (0.1, 5.0))
    priors = broad_priors(RBF(), NOISE)
    with pytest.raises(ValueError, match="unknown mean model"):
        LearningConfig(priors, mean="mode")
    with pytest.raises(ValueError, match="refit_every"):
        LearningConfig(priors, refit_every=0)


def test_the_first_fit_waits_until_the_readings_span_first_fit_span():
    priors = HyperPriors(LogNormalPrior(1.0, 1.0, (1e-3, 10.0)),
                         LogNormalPrior(1.0, 0.7, (0.2, 5.0)),
                         LogNormalPrior(NOISE, 1.0, (1e-5, 1.0)))
    learner = HyperLearner(LearningConfig(priors, "gls", refit_every=1, min_points=16,
                                          first_fit_span=3.0), np.random.default_rng(0))
    gp = GaussianProcess(RBF(1.0, 1.0), noise_var=NOISE)
    rng = np.random.default_rng(3)
    # Steps 1-3: 20 readings each along the diagonal x = y within a 2 m segment (2.83 m
    # of track: the bounding box's side is 2 m and its diagonal 2.83 m < 3).
    for step in range(1, 4):
        t = rng.uniform(0.0, 2.0, 20)
        gp.add(np.column_stack([t, t]), np.sin(t))
        assert learner.after_step(gp, step).fit is None and learner.fits == 0
        # Until the first fit the configured kernel stands and the mean follows the data.
        assert gp.kernel.lengthscale == 1.0
        assert gp.prior_mean == pytest.approx(gp.gls_mean()[0], abs=1e-12)
    # Step 4: readings 1 m off the line; the widest pair is now >= 3 m apart.
    gp.add(np.array([[3.0, 1.0], [2.5, 0.5]]), np.array([0.1, 0.2]))
    assert learner.after_step(gp, 4).fit is not None and learner.fits == 1


def test_spans_at_least_is_the_largest_pairwise_distance():
    rng = np.random.default_rng(5)
    for n in (1, 2, 7, 300):
        X = rng.normal(size=(n, 2)) @ np.array([[2.0, 0.7], [0.0, 0.3]])
        # Oracle: every pair's distance, by scipy.
        diameter = float(pdist(X).max()) if n > 1 else 0.0
        # Just below and above it: 1e-9 relative, far above the rounding of a squared
        # distance against a rooted one (~1e-16) and far below the spans compared.
        for span in (0.0, 0.5 * diameter, diameter * (1 - 1e-9), diameter * (1 + 1e-9), 10.0):
            assert spans_at_least(X, span) == (diameter >= span)


def test_bad_first_fit_spans_are_refused():
    priors = broad_priors(RBF(), NOISE)
    for bad in (-1.0, float("nan"), float("inf"), True, "3"):
        with pytest.raises(ValueError, match="first_fit_span must be a finite number"):
            LearningConfig(priors, first_fit_span=bad)
