"""A map bounded in memory: a sparse GP on a grid of inducing points where the readings are.

With inducing values u = f(Z) on M points Z, the data enter only through M x M sufficient
statistics, so memory is O(M^2 + n) (the readings are kept, three floats each, to refit)
and adding m readings costs O(m M^2) at any n. With Kuu = Lu Lu^T, Phi = Lu^-1 K(Z, X)
(M, n) and a diagonal Lambda:
  VFE  (Titsias 2009; the DTC predictive)  Lambda_i = s2
  FITC (Snelson & Ghahramani 2006)         Lambda_i = s2 + k(x_i, x_i) - |Phi_i|^2
  B = I + Phi Lambda^-1 Phi^T,   c = Phi Lambda^-1 (y - m(X))
  mean(x) = m(x) + a^T B^-1 c,   var(x) = k(x, x) - a^T (I - B^-1) a,   a = Lu^-1 k(Z, x)
(Quinonero-Candela & Rasmussen 2005, Eqs. 20-21 and 24, in the whitened form of GPflow's
SGPR). Both statistics are sums over readings, Lambda_i depending on reading i alone, so
`add` accumulates them; with H = [1, x1, x2] the prior mean's basis at the readings,
Phi Lambda^-1 [y, H] and [y, H]^T Lambda^-1 [y, H] are kept too, so a change of the prior
mean (and its GLS estimate) costs O(M^2), as in planner/gp.py.

The tree search (planner/lookahead.py) sees this belief as a `Factor`: basis Z,
alpha = Lu^-T B^-1 c, and W = R^T Lu^-1 with R R^T = I - B^-1, so the root covariance is
k(P, Q) - (W k(Z, P))^T (W k(Z, Q)) exactly, and fantasies on top of it stay exact Gaussian
conditioning, as on the exact GP.

The inducing points are those of a lattice at `spacing` length scales (the shortest one)
that lie within the kernel's cover radius of some reading (planner/inducing.py), added as
readings reach new ground (`_extend`, O(M^2) per point), so a short length scale or a large
area keeps the spacing over the ground flown; if that needs more than `max_inducing`
points the lattice is laid again 5 % wider (and the statistics projected onto it). Half
a length scale suits the RBF kernel (the default), whose spectrum decays fast: the map is
the exact GP's to 0.02 % in RMSE and MNLL (benchmarks/bench_belief.py); a rougher Matern
kernel leaves ~10 % of the variance at a quarter length scale (tests/test_sparse.py) and
wants a finer grid. VFE and FITC make the
same map there; VFE is the mission's (flight/mission/build.py), a bound on the exact marginal
likelihood that does not, as FITC can, read data as input-dependent noise (Bauer et al.
2016). A new kernel (a refit) lays a new grid; the statistics are summed again over the
readings while there are at most REFIT_RESUM of them, and past that carried over from the
old grid through its inducing values in O(M^3) (`SparseGP._project`), so a refit's cost
does not grow with n, unless the length scale falls below what the readings' grid resolved.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator

import numpy as np

from planner.gp import (
    Factor,
    GPNumericalError,
    Posterior,
    StoredReadings,
    check_finite,
    jittered_cholesky,
)
from planner.inducing import COVER_TOL, Lattice
from planner.kernels import Kernel
from planner.local import screening_radius

SPARSE_METHODS = ("vfe", "fitc")
# Diagonal jitter on Kuu relative to the kernel variance: a grid at half a length scale
# makes the RBF's Kuu numerically singular; 1e-6 adds at most 1e-6 k(0) to Q's error.
KUU_JITTER = 1e-6
_CHUNK = 4096  # readings per block of the sums, so K(Z, X) stays M x 4096
# A refit sums the statistics again over at most this many readings (O(2,000 M^2), 0.3 s
# at M = 441); past them it projects them from the old grid (SparseGP._project).
REFIT_RESUM = 2000
# The shortest new grid step, relative to the coarsest the readings' information passed
# through, that a projection may carry it to (a 10 % shorter length scale: benchmarks/
# bench_refit.py measures the error); a finer one is summed again.
PROJECT_SHRINK = 0.9


def inducing_grid(bounds: tuple[float, float, float, float], lengthscale: float,
                  spacing: float, max_inducing: int) -> np.ndarray:
    """A regular grid over the whole of bounds (x0, x1, y0, y1), metres, at `spacing`
    length scales (or 5 % steps wider, to stay within max_inducing points), edges included:
    (M, 2). The map itself uses only the points near its readings (SparseGP)."""
    h = spacing * lengthscale
    while math.prod((lattice := Lattice.at(bounds, h)).shape) > max_inducing:
        h *= 1.05
    return lattice.points(np.ones(lattice.shape, dtype=bool))


class SparseGP(StoredReadings):
    """A sparse GP belief (VFE or FITC) over 2-D inputs with the exact GP's interface
    (posterior, add, fantasy, factor, the prior mean and refits; planner/gp.py).

    kernel, noise_var, prior_mean, prior_slope, jitter_max: as GaussianProcess.
    bounds: (x0, x1, y0, y1), metres: the area the inducing lattice covers.
    method: "vfe" or "fitc". spacing: lattice spacing in length scales (> 0).
    max_inducing: the most inducing points (the memory bound: ~4 M^2 doubles).
    refit_resum: a new kernel sums the statistics again over at most this many readings,
        and projects them beyond (set_hyperparameters).
    """

    def __init__(self, kernel: Kernel, bounds: tuple[float, float, float, float],
                 noise_var: float = 1e-4, prior_mean: float = 0.0, method: str = "vfe",
                 spacing: float = 0.5, max_inducing: int = 1600, jitter_max: float = 1e-4,
                 prior_slope: tuple[float, float] = (0.0, 0.0),
                 refit_resum: int = REFIT_RESUM) -> None:
        if method not in SPARSE_METHODS:
            raise ValueError(f"sparse method must be one of {', '.join(SPARSE_METHODS)}, "
                             f"got {method!r}")
        if not (np.isfinite(noise_var) and noise_var > 0):
            raise ValueError(f"a sparse GP needs noise_var > 0, got {noise_var}")
        x0, x1, y0, y1 = (float(v) for v in bounds)
        if not (x1 > x0 and y1 > y0):
            raise ValueError(f"bounds must be (x0, x1, y0, y1) with x1 > x0, y1 > y0, got "
                             f"{bounds}")
        if not spacing > 0 or int(max_inducing) < 4:
            raise ValueError("spacing must be > 0 and max_inducing >= 4")
        self.bounds = (x0, x1, y0, y1)
        self.method, self.spacing, self.max_inducing = method, float(spacing), int(max_inducing)
        self.jitter_max = float(jitter_max)
        self.prior_mean = float(prior_mean)
        self.prior_slope = np.array(prior_slope, dtype=float)
        self._X, self._y = np.zeros((256, 2)), np.zeros(256)
        self._n = 0
        self.epoch = 0
        self.refit_resum = int(refit_resum)
        self.last_refit = ""  # how the last new kernel was adopted: "summed" or "projected"
        self._lay_grid(kernel, float(noise_var))
        self._resum()

    # --- statistics ---------------------------------------------------------------------
    def _lay_grid(self, kernel: Kernel, noise_var: float, keep: Lattice | None = None,
                  kept: np.ndarray | None = None, step: float | None = None) -> None:
        """The kernel's lattice (`spacing` length scales, or `step` metres) and its points
        within the cover radius of the readings (planner.inducing), plus those of the
        lattice `keep` set in `kept`, carried over; steps 5 % wider until at most
        max_inducing points are needed. Lu^-1 with them; the statistics are the caller's."""
        self.kernel, self.noise_var = kernel, noise_var
        ls = float(np.min(np.atleast_1d(kernel.lengthscale)))
        self.cover_radius = screening_radius(kernel, COVER_TOL)
        h = self.spacing * ls if step is None else step
        while True:
            lattice = Lattice.at(self.bounds, h)
            mask = lattice.cover(self.X, self.cover_radius)
            if keep is not None:
                mask |= lattice.resample(kept, keep)
            if np.count_nonzero(mask) <= self.max_inducing:
                break
            h *= 1.05
        self.lattice, self._mask, self._lattice_h = lattice, mask, h
        self.grid_step = lattice.step
        self.Z = lattice.points(mask)
        M = len(self.Z)
        Kuu = kernel(self.Z) + KUU_JITTER * kernel.variance * np.eye(M)
        Lu = jittered_cholesky(Kuu, kernel.variance, self.jitter_max, f" (Kuu, M = {M})")
        import scipy.linalg  # lazy: a 0.2 s import that `bopomdp --help` skips

        self._Lu_inv = scipy.linalg.solve_triangular(Lu, np.eye(M), lower=True)
        self._derived = None

    def _grow(self, X: np.ndarray) -> None:
        """Inducing points for new readings X (already stored): the lattice points within
        the cover radius of X not yet used are appended (`_extend`); past max_inducing the
        lattice is laid again, wider, over every reading and every point used so far, and
        the statistics projected onto it (a coarser grid: `_project` is accurate there)."""
        new = self.lattice.cover(X, self.cover_radius) & ~self._mask
        count = int(np.count_nonzero(new))
        if count == 0:
            return
        if len(self.Z) + count <= self.max_inducing:
            if self.method == "vfe":
                self._extend(self.lattice.points(new))
                self._mask = self._mask | new
            else:  # FITC's Lambda_i moves with every new point: sum again
                self._lay_grid(self.kernel, self.noise_var, self.lattice, self._mask,
                               step=self._lattice_h)
                self._resum(upto=self._n - len(X))
            return
        self.epoch += 1  # the grid is replaced, not grown: copies start again
        Z_old, Lu_inv_old = self.Z, self._Lu_inv
        self._lay_grid(self.kernel, self.noise_var, self.lattice, self._mask | new,
                       step=1.05 * self._lattice_h)
        if self.method == "vfe":
            self._project(Z_old, Lu_inv_old, self.noise_var)
        else:
            self._resum(upto=self._n - len(X))

    def _extend(self, Zn: np.ndarray) -> None:
        """Append inducing points Zn (m, 2), farther than the cover radius from every
        reading so far, in O(M^2 m): Lu grows by a block, [[Lu, 0], [L21, L22]] (L21 =
        K(Zn, Z) Lu^-T, L22 L22^T = K(Zn) - L21 L21^T), and a reading x so far gets the new
        Phi rows L22^-1 Cov(f(Zn), f(x) | f(Z)): taken as 0 (G' = [[G, 0], [0, 0]],
        P' = [P; 0]), as x is uncorrelated with Zn to COVER_TOL and the points between
        screen it further (planner/local.py; tests/test_sparse.py measures the error)."""
        k, m, M = self.kernel, len(Zn), len(self.Z)
        L21 = (self._Lu_inv @ k(self.Z, Zn)).T
        K22 = k(Zn) + KUU_JITTER * k.variance * np.eye(m)
        L22 = jittered_cholesky(K22 - L21 @ L21.T, k.variance, self.jitter_max,
                                f" (Kuu, M = {M + m})")
        import scipy.linalg  # lazy: a 0.2 s import that `bopomdp --help` skips

        L22_inv = scipy.linalg.solve_triangular(L22, np.eye(m), lower=True)
        self._Lu_inv = np.block([[self._Lu_inv, np.zeros((M, m))],
                                 [-L22_inv @ L21 @ self._Lu_inv, L22_inv]])
        G = np.zeros((M + m, M + m))
        G[:M, :M] = self._G
        self._G = G
        self._P = np.vstack([self._P, np.zeros((m, 4))])
        self.Z = np.vstack([self.Z, Zn])
        self._derived = None

    def _resum(self, upto: int | None = None) -> None:
        """The statistics summed over the first `upto` readings (all by default) under the
        current grid: O(n M^2)."""
        M = len(self.Z)
        self._G = np.zeros((M, M))  # Phi Lambda^-1 Phi^T
        self._P = np.zeros((M, 4))  # Phi Lambda^-1 [y, H], H = [1, x1, x2]
        self._T = np.zeros((4, 4))  # [y, H]^T Lambda^-1 [y, H]
        self._derived = None
        # The coarsest grid the readings' information has passed through (see _project).
        self._summary_step = self.grid_step
        n = self._n if upto is None else upto
        for i in range(0, n, _CHUNK):
            self._accumulate(self._X[i:min(i + _CHUNK, n)], self._y[i:min(i + _CHUNK, n)])

    def _project(self, Z_old: np.ndarray, Lu_inv_old: np.ndarray, noise_old: float) -> None:
        """Carry the statistics to the current grid through the old inducing values
        a = f(Z_old), in O(M^3) at any n. Under VFE the readings enter the old model only
        through their likelihood on a, exp(-1/2 v^T G v + v^T c), v = Lu_old^-1 a; the new
        model gives a = K'(Z_old, Z') K'uu^-1 u' (its own projection, Bui et al. 2017,
        "Streaming sparse GP approximations", with the old data's likelihood kept as is), so
        with C = Lu'^-1 K'(Z', Z_old) Lu_old^-T:  G' = r C G C^T, P' = r C P, T' = r T, the
        noise change r = s2_old / s2_new exact (Lambda = s2 I). It is the re-summed map's
        while the old grid resolves the new kernel (its step no coarser than the new one):
        a new length scale 10 % shorter moves the map's mean by under 0.02 predictive std,
        30 % shorter by 0.24 (benchmarks/bench_refit.py), so set_hyperparameters projects
        only within PROJECT_SHRINK of the coarsest grid the readings have passed through."""
        C = self._Lu_inv @ self.kernel(self.Z, Z_old) @ Lu_inv_old.T
        r = noise_old / self.noise_var
        G = r * (C @ self._G @ C.T)
        self._G = 0.5 * (G + G.T)
        self._P = r * (C @ self._P)
        self._T = r * self._T
        self._summary_step = max(self._summary_step, self.grid_step)
        self._derived = None

    def _accumulate(self, X: np.ndarray, y: np.ndarray) -> None:
        Phi = self._Lu_inv @ self.kernel(self.Z, X)  # (M, m)
        lam = np.full(len(y), self.noise_var)
        if self.method == "fitc":
            lam = lam + np.maximum(self.kernel.diag(X) - np.einsum("ij,ij->j", Phi, Phi), 0.0)
        D = np.column_stack([y, np.ones(len(y)), X])  # [y, H]
        Dw = D / lam[:, None]
        self._G += (Phi / lam) @ Phi.T
        self._P += Phi @ Dw
        self._T += D.T @ Dw
        self._derived = None

    def _solve(self) -> tuple[np.ndarray, np.ndarray]:
        """(B^-1, W), computed once per change of the data or kernel: O(M^3), by LAPACK's
        potrf/potri (B^-1 from its factor, a third of two triangular solves' work) and
        BLAS's trmm for the triangular product R^T Lu^-1."""
        if self._derived is None and len(self.Z) == 0:  # no readings, no points: the prior
            self._derived = (np.zeros((0, 0)), np.zeros((0, 0)))
        if self._derived is None:
            import scipy.linalg.blas  # lazy: a 0.2 s import that `bopomdp --help` skips
            import scipy.linalg.lapack

            M = len(self.Z)
            LB, info = scipy.linalg.lapack.dpotrf(np.eye(M) + self._G, lower=1, clean=1)
            if info != 0:
                raise GPNumericalError(f"I + Phi Lambda^-1 Phi^T not positive definite "
                                       f"(n = {self._n}, M = {M})")
            Binv, _ = scipy.linalg.lapack.dpotri(LB, lower=1)
            Binv = np.tril(Binv) + np.tril(Binv, -1).T
            # I - B^-1 is positive semi-definite (B >= I); rounding can leave it -1e-16.
            R = jittered_cholesky(np.eye(M) - Binv, 1.0, 1e-8)
            W = scipy.linalg.blas.dtrmm(1.0, R, self._Lu_inv, lower=1, trans_a=1)
            self._derived = (Binv, W)
        return self._derived

    @property
    def _b(self) -> np.ndarray:
        return np.concatenate([[self.prior_mean], self.prior_slope])

    def _alpha(self) -> np.ndarray:
        Binv, _ = self._solve()
        c = self._P[:, 0] - self._P[:, 1:] @ self._b  # Phi Lambda^-1 (y - m(X))
        return self._Lu_inv.T @ (Binv @ c)

    # --- the exact GP's interface -------------------------------------------------------
    @property
    def memory_bytes(self) -> int:
        """Bytes held by the statistics, the derived factor and the stored readings."""
        arrays = [self._G, self._P, self._T, self._Lu_inv, self.Z, self._X, self._y,
                  self._mask]
        if self._derived is not None:
            arrays += list(self._derived)
        return int(sum(a.nbytes for a in arrays))

    def statistics_copy(self) -> SparseGP:
        """A copy holding this map's statistics and none of its readings (n = 0): the rerun
        viewer's copy (flight.output.recorder), which follows the map by `add` and draws its
        posterior in O(M^2) memory. Its mean model and refits would see no readings, so it
        is not a belief to fly."""
        other = SparseGP.__new__(SparseGP)
        other.__dict__.update(self.__dict__)
        other._X, other._y, other._n = np.zeros((256, 2)), np.zeros(256), 0
        other._G, other._P, other._T = self._G.copy(), self._P.copy(), self._T.copy()
        other.prior_slope = self.prior_slope.copy()
        other._mask = self._mask.copy()
        other._derived = None  # O(M^3) to rebuild: not worth its 2 M^2 doubles in a pipe
        return other

    def cholesky(self, S: np.ndarray) -> np.ndarray:
        return jittered_cholesky(S, self.kernel.variance, self.jitter_max, f" (n = {self._n})")

    def mean_function(self, X: np.ndarray) -> np.ndarray:
        return self.prior_mean + np.atleast_2d(X) @ self.prior_slope

    def add(self, X: np.ndarray, y: np.ndarray) -> None:
        """Condition on readings y (m,) at X (m, 2): O(m M^2)."""
        X = np.atleast_2d(np.asarray(X, dtype=float))
        y = np.atleast_1d(np.asarray(y, dtype=float))
        if X.ndim != 2 or X.shape[1] != 2 or y.shape != (X.shape[0],):
            raise ValueError(f"X must be (m, 2) and y (m,), got {X.shape} and {y.shape}")
        check_finite("X", X)
        check_finite("y", y)
        m, n = len(y), self._n
        if m == 0:
            return
        if n + m > len(self._y):
            cap = max(2 * len(self._y), n + m)
            Xs, ys = np.zeros((cap, 2)), np.zeros(cap)
            Xs[:n], ys[:n] = self._X[:n], self._y[:n]
            self._X, self._y = Xs, ys
        self._X[n:n + m], self._y[n:n + m] = X, y
        self._n = n + m
        self._grow(X)
        for i in range(0, m, _CHUNK):  # bounded temporaries: K(Z, X) is M x chunk
            self._accumulate(X[i:i + _CHUNK], y[i:i + _CHUNK])

    def factor(self) -> Factor:
        return Factor(self.Z, self._solve()[1], self._alpha())

    def posterior(self, Xs: np.ndarray, grad: bool = True) -> Posterior:
        """Mean, variance and mean gradient at Xs (m, 2) (the equations above)."""
        Xs = np.atleast_2d(np.asarray(Xs, dtype=float))
        check_finite("Xs", Xs)
        f = self.factor()
        if grad:
            Ksu, grad_mean = self.kernel.cov_and_grad_dot(Xs, self.Z, f.alpha)
            grad_mean = grad_mean + self.prior_slope
        else:
            Ksu = self.kernel(Xs, self.Z)
            grad_mean = np.full_like(Xs, np.nan)
        V = f.W @ Ksu.T
        var = np.maximum(self.kernel.diag(Xs) - np.einsum("ij,ij->j", V, V), 0.0)
        return Posterior(self.mean_function(Xs) + Ksu @ f.alpha, var, grad_mean)

    def covariance(self, A: np.ndarray, B: np.ndarray) -> np.ndarray:
        """Posterior covariance of f between A (p, 2) and B (q, 2): (p, q)."""
        A, B = np.atleast_2d(A), np.atleast_2d(B)
        W = self._solve()[1]
        return self.kernel(A, B) - (W @ self.kernel(self.Z, A)).T @ (W @ self.kernel(self.Z, B))

    def set_prior_mean(self, constant: float, slope=(0.0, 0.0)) -> None:
        """Make c + s . x the prior mean: O(M^2)."""
        slope = np.array(slope, dtype=float)
        if not (np.isfinite(constant) and slope.shape == (2,) and np.all(np.isfinite(slope))):
            raise ValueError(f"prior mean must be finite with a 2-D slope, got {constant}, "
                             f"{slope}")
        self.prior_mean, self.prior_slope = float(constant), slope

    def gls_mean(self, trend: bool = False, slope_std: float = 1.0,
                 constant_prior: tuple[float, float] | None = None
                 ) -> tuple[float, np.ndarray]:
        """GaussianProcess.gls_mean under the sparse model's covariance Sigma = Phi^T Phi +
        Lambda, whose inverse is Lambda^-1 - Lambda^-1 Phi^T B^-1 Phi Lambda^-1 (Woodbury):
        [y, H]^T Sigma^-1 [y, H] = T - P^T B^-1 P."""
        if self._n == 0:
            return self.prior_mean, self.prior_slope.copy()
        Binv, _ = self._solve()
        Q = self._T - self._P.T @ Binv @ self._P
        HH, Hy = Q[1:, 1:], Q[1:, 0]
        if not trend:
            if constant_prior is not None:
                c0, tau2 = constant_prior
                return float((Hy[0] + c0 / tau2) / (HH[0, 0] + 1.0 / tau2)), np.zeros(2)
            return float(Hy[0] / HH[0, 0]), np.zeros(2)
        b = np.linalg.solve(HH + np.diag([0.0, 1.0, 1.0]) / slope_std**2, Hy)
        return float(b[0]), b[1:].copy()

    def set_hyperparameters(self, kernel: Kernel, noise_var: float) -> bool:
        """Adopt a new kernel and noise variance, if they differ (returns whether they did):
        a new grid, and the statistics summed again over every reading while there are at
        most `refit_resum` of them (a bounded O(refit_resum M^2)), else projected from the
        old grid in O(M^3) (`_project`; VFE only: FITC's Lambda depends on the kernel at each
        reading), unless the new grid is finer than PROJECT_SHRINK of the coarsest the
        readings passed through, which only a re-sum can resolve. `last_refit` says which."""
        if kernel == self.kernel and float(noise_var) == self.noise_var:
            return False
        if not (np.isfinite(noise_var) and noise_var > 0):
            raise ValueError(f"a sparse GP needs noise_var > 0, got {noise_var}")
        self.epoch += 1
        Z_old, Lu_inv_old, noise_old = self.Z, self._Lu_inv, self.noise_var
        self._lay_grid(kernel, float(noise_var))
        if (self.method == "vfe" and self._n > self.refit_resum
                and self.grid_step >= PROJECT_SHRINK * self._summary_step):
            self._project(Z_old, Lu_inv_old, noise_old)
            self.last_refit = "projected"
        else:
            self._resum()
            self.last_refit = "summed"
        return True

    @contextlib.contextmanager
    def fantasy(self, X: np.ndarray, y: np.ndarray | None = None,
                rng: np.random.Generator | None = None) -> Iterator[np.ndarray]:
        """GaussianProcess.fantasy: condition on hypothetical readings for a `with` block
        (y given, drawn with rng, or the posterior mean), then restore the statistics."""
        X = np.atleast_2d(np.asarray(X, dtype=float))
        if y is None:
            post = self.posterior(X, grad=False)
            y = post.mean
            if rng is not None:
                cov = self.covariance(X, X) + self.noise_var * np.eye(len(X))
                y = y + self.cholesky(0.5 * (cov + cov.T)) @ rng.standard_normal(len(X))
        saved = (self._n, self._G.copy(), self._P.copy(), self._T.copy(), self._derived,
                 self.Z, self._Lu_inv, self.lattice, self._mask, self.grid_step,
                 self._summary_step, self._lattice_h)
        self.add(X, y)
        try:
            yield np.asarray(y)
        finally:
            (self._n, self._G, self._P, self._T, self._derived, self.Z, self._Lu_inv,
             self.lattice, self._mask, self.grid_step, self._summary_step,
             self._lattice_h) = saved
            self.epoch += 1
