"""The Gaussian-process belief b(f) over the terrain (paper, section "Solving continuous
non-myopic planning": "the update rule of b(f) simply consists in adding a data point").

The factor kept is W = L^-1, the inverse of the Cholesky factor of K + noise_var I, grown
one block at a time (never refactored). With L = [[L11, 0], [L21, L22]]:
  A    = W11 K12                     (= L21^T)
  L22  = chol(K22 + s2 I - A^T A)
  W21  = -L22^-1 A^T W11,  W22 = L22^-1
so adding m points to n costs O(n^2 m) in matrix products (no triangular solve, whose
SciPy wrapper would copy the whole factor each time). beta = W (y - m0) grows the same way,
and alpha = W^T beta = (K + s2 I)^-1 (y - m0) (R&W Alg. 2.1, line 3).

The prior mean is a plane m(x) = c + s . x (a constant when the slope s is 0, the
default). The factor also keeps W y and W H, H = [1, x, y] the mean's basis at the data, so
beta = W y - W H b for any coefficients b = (c, s): changing the prior mean, or estimating it
by generalised least squares (R&W section 2.7, b = (H^T K^-1 H)^-1 H^T K^-1 y, read off the
whitened basis as a least-squares problem), costs O(n), never a refactorisation.

Storage is preallocated and doubles when full, so a fantasy is `add` followed by
`truncate(n)`: dropping it is O(1).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from planner.kernels import Kernel

_LOG_2PI = np.log(2.0 * np.pi)


class GPNumericalError(ValueError):
    """The covariance could not be factorised even with the largest allowed jitter."""


@dataclass(frozen=True)
class Posterior:
    """The belief at m query points.

    mean: posterior mean of f, output units, shape (m,).
    var: posterior variance of f (no observation noise), shape (m,).
    grad_mean: gradient of the mean with respect to the query point, shape (m, 2).
    """

    mean: np.ndarray
    var: np.ndarray
    grad_mean: np.ndarray

    @property
    def std(self) -> np.ndarray:
        """Posterior standard deviation of f, shape (m,)."""
        return np.sqrt(self.var)


@dataclass(frozen=True)
class Factor:
    """What the tree search projects its sample points on (planner/lookahead.py): a belief
    whose posterior at any P, Q is
      mean(P) = m(P) + k(P, Z) alpha,   cov(P, Q) = k(P, Q) - (W k(Z, P))^T (W k(Z, Q)).
    For the exact GP, Z are the observations, W = L^-1 and alpha = (K + s2 I)^-1 (y - m);
    a sparse belief gives its inducing points and their factor (planner/sparse.py).

    basis: Z, metres, (p, 2). W: (q, p). alpha: (p,).
    """

    basis: np.ndarray
    W: np.ndarray
    alpha: np.ndarray


def jittered_cholesky(S: np.ndarray, scale: float, jitter_max: float,
                      what: str = "") -> np.ndarray:
    """Lower Cholesky factor of S, adding diagonal jitter from 1e-12 up to jitter_max times
    `scale` (the kernel variance) when it fails; GPNumericalError beyond that."""
    try:
        return np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        pass
    jitter = 1e-12 * scale
    while jitter <= jitter_max * scale * (1 + 1e-9):
        try:
            return np.linalg.cholesky(S + jitter * np.eye(len(S)))
        except np.linalg.LinAlgError:
            jitter *= 10.0
    raise GPNumericalError(
        f"covariance not positive definite even with jitter {jitter_max:g} x variance"
        f"{what}; raise noise_var or remove duplicate inputs")


def check_finite(name: str, a: np.ndarray) -> None:
    """ValueError naming the first NaN or infinite entry of `a`."""
    bad = ~np.isfinite(a)
    if np.any(bad):
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ValueError(f"{name}{list(idx)} is {a[idx]}, must be finite")


class StoredReadings:
    """The readings a belief keeps, as read-only views: the first `_n` rows of its
    preallocated `_X` (capacity, 2), metres, and `_y` (capacity,) (GaussianProcess here,
    planner.sparse.SparseGP)."""

    _X: np.ndarray
    _y: np.ndarray
    _n: int

    @property
    def n(self) -> int:
        """Number of observations held."""
        return self._n

    @property
    def X(self) -> np.ndarray:
        """Observation inputs, metres, shape (n, 2) (a read-only view)."""
        v = self._X[: self._n]
        v.flags.writeable = False
        return v

    @property
    def y(self) -> np.ndarray:
        """Observed values, shape (n,) (a read-only view)."""
        v = self._y[: self._n]
        v.flags.writeable = False
        return v


class GaussianProcess(StoredReadings):
    """A GP over 2-D inputs with Gaussian observation noise and a planar prior mean.

    kernel: the covariance function.
    noise_var: observation noise variance sigma_n^2 (>= 0), squared output units.
    prior_mean: the prior mean's constant c, output units.
    prior_slope: the prior mean's slope s (ds/dx, ds/dy), output units per metre; the
        prior mean at x is c + s . x.
    jitter_max: largest diagonal jitter, relative to the kernel variance, tried when a
        Cholesky fails (duplicate points with noise_var = 0) before GPNumericalError.
    capacity: initial preallocated number of observations (grows by doubling).
    """

    def __init__(self, kernel: Kernel, noise_var: float = 1e-4, prior_mean: float = 0.0,
                 jitter_max: float = 1e-4, capacity: int = 256,
                 prior_slope: tuple[float, float] = (0.0, 0.0)) -> None:
        if not (np.isfinite(noise_var) and noise_var >= 0):
            raise ValueError(f"noise_var must be finite and >= 0, got {noise_var}")
        self.kernel = kernel
        self.noise_var = float(noise_var)
        self._check_mean(prior_mean, prior_slope)
        self.prior_mean = float(prior_mean)
        self.prior_slope = np.array(prior_slope, dtype=float)
        self.jitter_max = float(jitter_max)
        self._n = 0
        self._alloc(max(int(capacity), 8))
        self._alpha: np.ndarray | None = None
        # Bumped whenever stored rows change rather than grow (truncate, fit), so caches
        # built on the factor's leading rows know to start again.
        self.epoch = 0

    # --- storage ------------------------------------------------------------------------
    def _alloc(self, capacity: int) -> None:
        W = np.zeros((capacity, capacity))
        X = np.zeros((capacity, 2))
        y = np.zeros(capacity)
        beta = np.zeros(capacity)
        wy = np.zeros(capacity)
        wh = np.zeros((capacity, 3))
        n = self._n
        if n:
            W[:n, :n] = self._W[:n, :n]
            X[:n], y[:n], beta[:n] = self._X[:n], self._y[:n], self._beta[:n]
            wy[:n], wh[:n] = self._wy[:n], self._wh[:n]
        self._W, self._X, self._y, self._beta = W, X, y, beta
        self._wy, self._wh = wy, wh
        self._logdiag = np.zeros(capacity) if n == 0 else np.concatenate(
            [self._logdiag[:n], np.zeros(capacity - n)])

    @property
    def W(self) -> np.ndarray:
        """L^-1, the inverse Cholesky factor of K + noise_var I, shape (n, n) (a view)."""
        return self._W[: self._n, : self._n]

    @property
    def beta(self) -> np.ndarray:
        """L^-1 (y - m(X)), m the prior mean, shape (n,)."""
        return self._beta[: self._n]

    @property
    def alpha(self) -> np.ndarray:
        """(K + noise_var I)^-1 (y - m(X)), shape (n,); cached until the data change."""
        if self._alpha is None:
            self._alpha = self.W.T @ self.beta
        return self._alpha

    @property
    def memory_bytes(self) -> int:
        """Bytes held by the factor and the stored observations (their capacity)."""
        return int(sum(a.nbytes for a in (self._W, self._X, self._y, self._beta, self._wy,
                                           self._wh, self._logdiag)))

    def factor(self) -> Factor:
        """The observations, W = L^-1 and alpha: the exact posterior as a `Factor`."""
        return Factor(self.X, self.W, self.alpha)

    # --- updates ------------------------------------------------------------------------
    def cholesky(self, S: np.ndarray) -> np.ndarray:
        """Lower Cholesky factor of S with growing jitter, or GPNumericalError."""
        return jittered_cholesky(S, self.kernel.variance, self.jitter_max, f" (n = {self._n})")

    def add(self, X: np.ndarray, y: np.ndarray) -> None:
        """Condition on observations y (m,) at X (m, 2) by a block Cholesky update."""
        X = np.atleast_2d(np.asarray(X, dtype=float))
        y = np.atleast_1d(np.asarray(y, dtype=float))
        if X.ndim != 2 or X.shape[1] != 2:
            raise ValueError(f"X must have shape (m, 2), got {X.shape}")
        if y.shape != (X.shape[0],):
            raise ValueError(f"y must have shape ({X.shape[0]},), got {y.shape}")
        check_finite("X", X)
        check_finite("y", y)
        m = X.shape[0]
        if m == 0:
            return
        import scipy.linalg  # lazy: a 0.2 s import that `bopomdp --help` skips

        n = self._n
        if n + m > self._W.shape[0]:
            self._alloc(max(2 * self._W.shape[0], n + m))
        K22 = self.kernel(X) + self.noise_var * np.eye(m)
        # The whitened vectors W v of y, the mean's basis H = [1, x, y] and the residual
        # y - m(X) grow by one rule: (W v)_new = W22 (v_new - A^T (W v)_old).
        v = np.column_stack([y, np.ones(m), X, y - self.prior_mean - X @ self.prior_slope])
        if n == 0:
            L22 = self.cholesky(K22)
            W22 = scipy.linalg.solve_triangular(L22, np.eye(m), lower=True)
            self._W[:m, :m] = W22
            wv = W22 @ v
        else:
            W11 = self._W[:n, :n]
            A = W11 @ self.kernel(self._X[:n], X)  # (n, m) = L21^T
            L22 = self.cholesky(K22 - A.T @ A)
            W22 = scipy.linalg.solve_triangular(L22, np.eye(m), lower=True)
            self._W[n:n + m, :n] = -W22 @ (A.T @ W11)
            self._W[n:n + m, n:n + m] = W22
            old = np.column_stack([self._wy[:n], self._wh[:n], self._beta[:n]])
            wv = W22 @ (v - A.T @ old)
        self._wy[n:n + m], self._wh[n:n + m], self._beta[n:n + m] = wv[:, 0], wv[:, 1:4], wv[:, 4]
        self._logdiag[n:n + m] = np.log(np.diag(L22))
        self._X[n:n + m] = X
        self._y[n:n + m] = y
        self._n = n + m
        self._alpha = None

    def truncate(self, n: int) -> None:
        """Forget every observation after the first n (drops fantasies in O(1))."""
        if not 0 <= n <= self._n:
            raise ValueError(f"cannot truncate {self._n} observations to {n}")
        if n != self._n:
            # The leading block of W, beta are exactly those of the first n points.
            self._W[n:self._n, :self._n] = 0.0
            self._n = n
            self._alpha = None
            self.epoch += 1

    def copy(self) -> GaussianProcess:
        """An independent copy holding the same observations (no refactorisation)."""
        other = GaussianProcess.__new__(GaussianProcess)
        other.__dict__.update(self.__dict__)
        other._n = 0
        other._alloc(self._W.shape[0])
        other._n = self._n
        n = self._n
        other._W[:n, :n] = self._W[:n, :n]
        other._X[:n], other._y[:n] = self._X[:n], self._y[:n]
        other._beta[:n], other._logdiag[:n] = self._beta[:n], self._logdiag[:n]
        other._wy[:n], other._wh[:n] = self._wy[:n], self._wh[:n]
        other.prior_slope = self.prior_slope.copy()
        other._alpha = None
        return other

    # --- the prior mean -----------------------------------------------------------------
    @staticmethod
    def _check_mean(constant: float, slope) -> None:
        if not (np.isfinite(constant) and np.all(np.isfinite(np.asarray(slope, float)))
                and np.shape(slope) == (2,)):
            raise ValueError(f"prior mean must be finite with a 2-D slope, got {constant}, "
                             f"{slope}")

    def mean_function(self, X: np.ndarray) -> np.ndarray:
        """The prior mean c + s . x at X (m, 2): (m,)."""
        return self.prior_mean + np.atleast_2d(X) @ self.prior_slope

    def set_prior_mean(self, constant: float, slope=(0.0, 0.0)) -> None:
        """Make c + s . x the prior mean; O(n): beta = W y - W H (c, s)."""
        self._check_mean(constant, slope)
        self.prior_mean = float(constant)
        self.prior_slope = np.array(slope, dtype=float)
        n = self._n
        self._beta[:n] = self._wy[:n] - self._wh[:n] @ np.concatenate([[constant], slope])
        self._alpha = None

    def gls_mean(self, trend: bool = False, slope_std: float = 1.0,
                 constant_prior: tuple[float, float] | None = None
                 ) -> tuple[float, np.ndarray]:
        """The generalised-least-squares prior mean given the kernel (R&W section 2.7,
        Eq. 2.42's beta-bar): b = argmin |W y - W H b|^2, H = [1] (a constant) or [1, x, y]
        (a plane). With constant_prior = (c0, tau^2) the constant has a N(c0, tau^2) prior
        instead of a flat one: c = (1^T K^-1 y + c0 / tau^2) / (1^T K^-1 1 + 1 / tau^2), the
        posterior mean of the constant, which gives the exact predictive mean of that model
        (R&W Eq. 2.41). The plane's slope gets a N(0, slope_std^2) prior (a ridge), so data
        along one line, where the slope across it is not identified, give 0 across it.
        Returns (c, s); the current mean when there are no data."""
        n = self._n
        if n == 0:
            return self.prior_mean, self.prior_slope.copy()
        wh, wy = self._wh[:n], self._wy[:n]
        if not trend:
            u = wh[:, 0]
            if constant_prior is not None:
                c0, tau2 = constant_prior
                return float((u @ wy + c0 / tau2) / (u @ u + 1.0 / tau2)), np.zeros(2)
            return float(u @ wy / (u @ u)), np.zeros(2)
        ridge = np.diag([0.0, 1.0 / slope_std**2, 1.0 / slope_std**2])
        b = np.linalg.solve(wh.T @ wh + ridge, wh.T @ wy)
        return float(b[0]), b[1:].copy()

    def set_hyperparameters(self, kernel: Kernel, noise_var: float) -> bool:
        """Adopt a new kernel and noise variance: the factor is rebuilt (once, O(n^3)) only if
        they differ from the current ones. Returns whether it was rebuilt."""
        if kernel == self.kernel and float(noise_var) == self.noise_var:
            return False
        if not (np.isfinite(noise_var) and noise_var >= 0):
            raise ValueError(f"noise_var must be finite and >= 0, got {noise_var}")
        X, y = self._X[: self._n].copy(), self._y[: self._n].copy()
        self.kernel, self.noise_var = kernel, float(noise_var)
        self._n = 0
        self.epoch += 1
        self.add(X, y)
        return True

    # --- queries ------------------------------------------------------------------------
    def posterior(self, Xs: np.ndarray, grad: bool = True) -> Posterior:
        """Mean, variance and mean gradient at Xs (m, 2) (R&W Eqs. 2.25-2.26):
        mean = m(x*) + k*^T alpha, var = k** - |W k*|^2, grad mean = s + (dk*/dx*)^T alpha."""
        Xs = np.atleast_2d(np.asarray(Xs, dtype=float))
        check_finite("Xs", Xs)
        prior_var = self.kernel.diag(Xs)
        if self._n == 0:
            grad = np.broadcast_to(self.prior_slope, Xs.shape).copy()
            return Posterior(self.mean_function(Xs), prior_var, grad)
        Xn = self._X[: self._n]
        if grad:
            Ksx, grad_mean = self.kernel.cov_and_grad_dot(Xs, Xn, self.alpha)  # (m, n)
            grad_mean = grad_mean + self.prior_slope
            Ks = Ksx.T
        else:
            Ks = self.kernel(Xn, Xs)  # (n, m)
            grad_mean = np.full_like(Xs, np.nan)
        V = self._times_W(Ks)
        mean = self.mean_function(Xs) + Ks.T @ self.alpha
        var = np.maximum(prior_var - np.einsum("ij,ij->j", V, V), 0.0)
        return Posterior(mean, var, grad_mean)

    def _times_W(self, B: np.ndarray) -> np.ndarray:
        """W @ B for B (n, q). For many columns BLAS's triangular product (trmm) skips W's
        zero upper half, 1.5x faster than a dense product even after copying W out of its
        preallocated storage; a C-ordered W is the Fortran-ordered upper factor W^T."""
        if B.shape[1] < 64:
            return self.W @ B
        import scipy.linalg.blas  # lazy: a 0.2 s import that `bopomdp --help` skips

        Wt = np.ascontiguousarray(self.W).T
        return scipy.linalg.blas.dtrmm(1.0, Wt, np.asfortranarray(B), lower=0, trans_a=1)

    def covariance(self, A: np.ndarray, B: np.ndarray) -> np.ndarray:
        """Posterior covariance of f between A (p, 2) and B (q, 2): (p, q)."""
        A, B = np.atleast_2d(A), np.atleast_2d(B)
        if self._n == 0:
            return self.kernel(A, B)
        Xn = self._X[: self._n]
        return self.kernel(A, B) - (self.W @ self.kernel(Xn, A)).T @ (self.W @ self.kernel(Xn, B))

    def log_marginal_likelihood(self) -> float:
        """log p(y | X) = -1/2 |beta|^2 - sum log diag L - n/2 log 2 pi (R&W Alg. 2.1)."""
        n = self._n
        return float(-0.5 * self.beta @ self.beta - np.sum(self._logdiag[:n]) - 0.5 * n * _LOG_2PI)

    # --- fantasies ----------------------------------------------------------------------
    @contextlib.contextmanager
    def fantasy(self, X: np.ndarray, y: np.ndarray | None = None,
                rng: np.random.Generator | None = None) -> Iterator[np.ndarray]:
        """Condition on hypothetical observations at X for the duration of a `with` block,
        then drop them. y given: those values; else with rng: a draw from the joint
        predictive N(mean, cov + noise_var I); else: the posterior mean (which leaves the
        mean unchanged and shrinks only the variance). Yields the fantasised y."""
        X = np.atleast_2d(np.asarray(X, dtype=float))
        if y is None:
            post = self.posterior(X, grad=False)
            if rng is None:
                y = post.mean
            else:
                cov = self.covariance(X, X) + self.noise_var * np.eye(len(X))
                y = post.mean + self.cholesky(0.5 * (cov + cov.T)) @ rng.standard_normal(len(X))
        n0 = self._n
        self.add(X, y)
        try:
            yield np.asarray(y)
        finally:
            self.truncate(n0)


class PosteriorCache:
    """The posterior mean and variance at fixed points P (a map grid), kept current as the
    GP grows. Since V = W k(X, P) only gains rows when observations are added (the leading
    block of W never changes), each new block of m costs O(m n |P|) instead of a fresh
    O(n^2 |P|) query: mean = m(P) + V^T beta, var = k(P, P) - colsum(V^2).

    points: (q, 2) metres. Truncating or refitting the GP (its `epoch` changes) restarts
    the cache from scratch.
    """

    def __init__(self, gp: GaussianProcess, points: np.ndarray) -> None:
        self.gp = gp
        self.points = np.atleast_2d(np.asarray(points, dtype=float))
        check_finite("points", self.points)
        self._reset()

    def _reset(self) -> None:
        self._epoch = self.gp.epoch
        self._n = 0
        self._K = np.zeros((0, len(self.points)))  # k(X, P): rows filled as data arrive
        self._V = np.zeros((0, len(self.points)))  # W k(X, P), the same rows
        self._sumsq = np.zeros(len(self.points))

    def _grow(self, n: int) -> None:
        """Room for n rows, doubling, so a mission's steps cost no repeated copies."""
        if n > len(self._K):
            cap = max(n, 2 * len(self._K), 64)
            K, V = np.zeros((cap, len(self.points))), np.zeros((cap, len(self.points)))
            K[: self._n], V[: self._n] = self._K[: self._n], self._V[: self._n]
            self._K, self._V = K, V

    @property
    def memory_bytes(self) -> int:
        """Bytes held by the cached rows k(X, P) and W k(X, P) (their capacity)."""
        return int(self._K.nbytes + self._V.nbytes + self._sumsq.nbytes)

    def posterior(self) -> Posterior:
        """Mean and variance at the points (grad_mean is NaN: not tracked)."""
        gp = self.gp
        if gp.epoch != self._epoch or gp.n < self._n:
            self._reset()
        n0, n = self._n, gp.n
        if n > n0:
            self._grow(n)
            self._K[n0:n] = gp.kernel(gp._X[n0:n], self.points)
            V_new = gp._W[n0:n, :n] @ self._K[:n]  # the new rows of W k(X, P)
            self._V[n0:n] = V_new
            self._sumsq += np.einsum("ij,ij->j", V_new, V_new)
            self._n = n
        mean = gp.mean_function(self.points) + self._V[:n].T @ gp.beta
        var = np.maximum(gp.kernel.diag(self.points) - self._sumsq, 0.0)
        return Posterior(mean, var, np.full_like(self.points, np.nan))
