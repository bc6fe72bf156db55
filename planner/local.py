"""The exact local posterior a planning step needs: only the observations that can matter
at the tree's sample points enter the factor the search projects on.

Every sample point of a tree of `depth` actions of arc length L lies within depth * L of
the pose (a point on a path is no further than the path is long). An observation at
distance r from a query point x enters the posterior at x through Cov(f(x), y_far | y_near)
= k(x, far) - k(x, near) K_nn^-1 k(near, far). The first term is k(r), which for a
stationary kernel is k(0) phi(r / l); past the screening radius r_tol, where phi drops
below `tol`, it is below tol * k(0). The second term is the part of that covariance
already explained by the observations near x: where near data lie between x and the far
ones they screen them (Stein 2002, "The screening effect in kriging"), so the conditional
covariance is smaller still. Dropping the far block then moves the posterior mean by about
tol k(0) / s2 times a far residual (the weight a far reading can get, its variance given
the near data being at least the noise s2), summed over the far points that are not
themselves screened, and the variance by the square of that: a bound of this kind is not
tight, so the tolerance is measured, below.

The screening is weakest for the smoothest kernel and the least noise: measured on 3,000
readings 1/8 m apart along a random walk (tests/test_local.py), with k(0) = 1 m^2, l = 1 m,
noise variance 0.0025 m^2 (the default mission's), the query points a tree of three 1 m
actions reaches, and the full exact GP as oracle, tol = 1e-5 gives
  RBF       r_tol = 4.8 l: |mean error| <= 1.4e-2 predictive std, |var error| <= 4e-4 var
  Matern52  r_tol = 7.2 l: 5e-6 and 2e-10;  Matern32 8.2 l, exponential 11.5 l: smaller.
The stated tolerance, which the test holds, is 5 % of the predictive std sqrt(var + s2) on
the mean and 1 % on the variance. The RBF's error decays only about e-fold per 1.3 l of
extra radius and grows as the noise falls (noise variance 1e-4: 0.15 of the std at
r_tol = 5 l, 5e-3 at 11 l), so a near-noiseless RBF belief needs a smaller tol.

The local GP is an exact GP on the chosen observations with the belief's hyper-parameters
and prior mean: its factor costs O(m^3) for the m observations within depth * L + r_tol of
the pose, so planning time follows the data density near the vehicle and the area the
tree can reach, not the flight's length. (On a dense map, where that disc holds most
readings, see planner/sparse.py.)
"""

from __future__ import annotations

import numpy as np

from planner.gp import GaussianProcess
from planner.kernels import Kernel

# The default tolerance on the prior correlation of dropped data with any query point.
LOCAL_TOL = 1e-5


def screening_radius(kernel: Kernel, tol: float = LOCAL_TOL) -> float:
    """The distance, metres, past which the kernel's correlation k(r) / k(0) is below tol
    (0 < tol < 1), along the longest length scale."""
    if not 0 < tol < 1:
        raise ValueError(f"the screening tolerance must be in (0, 1), got {tol}")
    phi = lambda r: float(kernel.correlation(r)) - tol  # noqa: E731
    hi = 1.0
    while phi(hi) > 0:
        hi *= 2.0
    import scipy.optimize  # lazy: a 0.2 s import that `bopomdp --help` skips

    r_scaled = scipy.optimize.brentq(phi, 0.0, hi, xtol=1e-10)
    return float(r_scaled * np.max(np.atleast_1d(kernel.lengthscale)))


def local_indices(X: np.ndarray, centre: np.ndarray, radius: float) -> np.ndarray:
    """Indices of the rows of X (n, 2) within `radius` metres of centre (2,)."""
    d2 = np.sum((np.asarray(X) - np.asarray(centre, float)) ** 2, axis=1)
    return np.flatnonzero(d2 <= radius * radius)


def local_belief(gp: GaussianProcess, centre: np.ndarray, reach: float,
                 tol: float = LOCAL_TOL) -> GaussianProcess:
    """The exact GP on the observations within reach + screening_radius(kernel, tol) of
    centre (2,), metres: the belief for queries within `reach` of centre. `gp` itself, the
    full posterior, when at least half its observations are local: a new factor of m
    readings then costs more (m^3 / 3 + the projections on it) than projecting on the
    existing one, whose answer is exact."""
    idx = local_indices(gp.X, centre, reach + screening_radius(gp.kernel, tol))
    if 2 * len(idx) >= gp.n:
        return gp
    local = GaussianProcess(gp.kernel, gp.noise_var, gp.prior_mean, gp.jitter_max,
                            capacity=max(len(idx), 8), prior_slope=tuple(gp.prior_slope))
    local.add(gp.X[idx], gp.y[idx])
    return local
