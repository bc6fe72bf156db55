"""Table I's metrics against hand computation and scipy's normal density."""

import numpy as np
import pytest
from scipy.stats import norm

from planner.metrics import gradient_weights, mnll, rmse, wrmse


def test_rmse_by_hand():
    assert rmse([1.0, 2.0, 3.0], [1.0, 0.0, 7.0]) == pytest.approx(np.sqrt((0 + 4 + 16) / 3))


def test_wrmse_weights_errors_by_the_normalised_gradient():
    grad = np.array([[0.0, 0.0], [1.0, 2.0], [2.0, 4.0]])
    # Each component normalised to [0, 1]: (0, 0), (0.5, 0.5), (1, 1); then the 2-norm.
    np.testing.assert_allclose(gradient_weights(grad), [0.0, np.sqrt(0.5), np.sqrt(2.0)])
    mu, f = np.array([5.0, 1.0, 1.0]), np.array([0.0, 0.0, 3.0])
    expected = np.sqrt((25 * 0 + 1 * np.sqrt(0.5) + 4 * np.sqrt(2.0)) / 3)
    assert wrmse(mu, f, grad) == pytest.approx(expected)
    # An error where the truth is flat costs nothing; the same error on the steepest point does.
    assert wrmse([1.0, 0.0, 3.0], f, grad) == pytest.approx(0.0)
    assert wrmse([0.0, 0.0, 4.0], f, grad) > 0


def test_mnll_is_the_gaussian_negative_log_likelihood_with_sigma_the_variance():
    rng = np.random.default_rng(0)
    mu, f = rng.normal(size=50), rng.normal(size=50)
    var = rng.uniform(0.1, 2.0, 50)
    expected = -np.mean(norm.logpdf(f, loc=mu, scale=np.sqrt(var)))
    assert mnll(mu, var, f) == pytest.approx(expected, rel=1e-12)
    assert np.isfinite(mnll(mu, np.zeros(50), mu))  # a zero variance is floored, not a crash
