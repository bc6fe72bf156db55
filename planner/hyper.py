"""Learning the belief's hyper-parameters as the readings arrive.

The belief's kernel variance, length scale(s) and noise variance are fitted by maximising
the log marginal likelihood plus bounded log-normal log-priors (a MAP estimate, so that a
handful of readings cannot collapse a length scale to the sample spacing or stretch it to
infinity), with L-BFGS-B in log space, warm-started from the last fit. The prior mean is
one of MEAN_MODELS:

  fixed   the configured constant, never changed (the paper's setting);
  gls     the constant that maximises the marginal likelihood, i.e. the generalised
          least-squares estimate (R&W section 2.7) from the factor the GP keeps; inside the
          fit it is profiled out (for each kernel, the best constant);
  bayes   a constant with a N(c0, sigma_f^2) prior, c0 the configured prior mean and
          sigma_f^2 the kernel variance (the ground level is believed within the relief's
          scale of the take-off height): its posterior mean, which shrinks the GLS value
          towards c0 while the readings are few or clustered (1^T K^-1 1 small); inside the
          fit the constant is integrated out (the covariance gains sigma_f^2 1 1^T,
          R&W Eq. 2.41);
  median  the median of the readings (a robust level, held fixed during the fit);
  trend   a plane c + s . x by GLS, the slope with a weak N(0, 1) ridge (profiled likewise).

`fit_hyperparameters` does one fit; `HyperLearner` runs them on the mission's schedule.
Pure numpy/scipy: no I/O.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from planner import numerics
from planner.gp import GaussianProcess
from planner.kernels import Kernel

MEAN_MODELS = ("fixed", "gls", "bayes", "median", "trend")
_LOG_2PI = math.log(2.0 * math.pi)
# The trend's slope prior: N(0, 1^2) per axis, in height units per metre (a 45 degree
# slope at 1 sd): wide for any terrain, but it keeps the slope across a straight line of
# readings, which the data do not identify, at 0.
TREND_SLOPE_STD = 1.0


@dataclass(frozen=True)
class LogNormalPrior:
    """A log-normal prior on a positive hyper-parameter, truncated to `bounds`.

    median: the prior's median (and mode of log value), in the parameter's units.
    log_sd: standard deviation of the natural log of the parameter (> 0): 1 means a factor
        e either way at one standard deviation.
    bounds: (low, high), 0 < low <= median <= high.
    """

    median: float
    log_sd: float
    bounds: tuple[float, float]

    def __post_init__(self) -> None:
        lo, hi = (float(v) for v in self.bounds)
        if not (math.isfinite(self.log_sd) and self.log_sd > 0):
            raise ValueError(f"prior log_sd must be positive, got {self.log_sd}")
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo < hi):
            raise ValueError(f"prior bounds must satisfy 0 < low < high, got {self.bounds}")
        if not lo <= self.median <= hi:
            raise ValueError(f"prior median {self.median} lies outside its bounds "
                             f"{self.bounds}")
        object.__setattr__(self, "bounds", (lo, hi))
        object.__setattr__(self, "median", float(self.median))

    @property
    def log_bounds(self) -> tuple[float, float]:
        return math.log(self.bounds[0]), math.log(self.bounds[1])

    def log_density(self, log_value: np.ndarray) -> tuple[float, np.ndarray]:
        """log p(log value) up to a constant, and its derivative: a normal in log space."""
        z = (np.asarray(log_value, float) - math.log(self.median)) / self.log_sd
        return float(-0.5 * np.sum(z * z)), -z / self.log_sd


@dataclass(frozen=True)
class HyperPriors:
    """Priors on the kernel variance (squared height units), the length scale (metres,
    shared by every ARD dimension) and the observation-noise variance (squared height
    units)."""

    variance: LogNormalPrior
    lengthscale: LogNormalPrior
    noise_var: LogNormalPrior


@dataclass(frozen=True)
class FitResult:
    """One fit: the chosen kernel and noise variance, the prior mean adopted (constant and
    slope), the log posterior reached (log marginal likelihood plus log priors, on the
    points fitted), the points fitted, the optimiser's iterations and whether the GP's
    factor was rebuilt (it is not when the fit returns the same parameters)."""

    kernel: Kernel
    noise_var: float
    mean: tuple[float, tuple[float, float]]
    log_posterior: float
    points: int
    iterations: int
    refactored: bool


def _unpack(params: np.ndarray, template: Kernel) -> tuple[Kernel, float]:
    return template.with_theta(params[:-1]), float(np.exp(params[-1]))


def neg_log_posterior(params: np.ndarray, X: np.ndarray, y: np.ndarray, template: Kernel,
                      priors: HyperPriors, mean: str = "gls",
                      fixed_mean: tuple[float, np.ndarray] = (0.0, np.zeros(2)),
                      ) -> tuple[float, np.ndarray]:
    """-(log marginal likelihood + log priors) and its gradient in the log parameters
    params = log([variance, *lengthscales, noise_var]).

    The gradient of the log marginal likelihood is R&W Eq. 5.9,
    1/2 tr((alpha alpha^T - Ky^-1) dKy/dtheta). For the gls and trend means the mean is
    profiled out (its GLS value for this kernel); by the envelope theorem the gradient is
    then the same formula at that mean. For "bayes" the constant, N(c0, variance), is
    integrated out: the covariance is Ky + variance 1 1^T and the mean c0. fixed_mean:
    (c, s) for "fixed", "median" and (c0) "bayes".
    X (n, 2), y (n,)."""
    import scipy.linalg.lapack  # lazy: a 0.2 s import that `bopomdp --help` skips

    kernel, noise = _unpack(params, template)
    n = len(y)
    K, dK = kernel.grad_theta(X)
    Ky = K + noise * np.eye(n)
    L, info = scipy.linalg.lapack.dpotrf(Ky, lower=1, clean=1)
    if info != 0:
        return 1e25, np.zeros_like(params)
    # Ky^-1 from the factor (LAPACK potri: a third of the work of two triangular solves).
    Kinv, _ = scipy.linalg.lapack.dpotri(L, lower=1)
    Kinv = np.tril(Kinv) + np.tril(Kinv, -1).T
    penalty = 0.0
    if mean == "bayes":
        # The constant integrated out: y ~ N(c0, K + noise I + variance 1 1^T).
        Ky = Ky + kernel.variance
        dK = dK.copy()
        dK[0] = dK[0] + kernel.variance
        L, info = scipy.linalg.lapack.dpotrf(Ky, lower=1, clean=1)
        if info != 0:
            return 1e25, np.zeros_like(params)
        Kinv, _ = scipy.linalg.lapack.dpotri(L, lower=1)
        Kinv = np.tril(Kinv) + np.tril(Kinv, -1).T
    if mean in ("gls", "trend"):
        H = np.ones((n, 1)) if mean == "gls" else np.column_stack([np.ones(n), X])
        KiH = Kinv @ H
        ridge = np.zeros((H.shape[1], H.shape[1]))
        ridge[1:, 1:] = np.eye(H.shape[1] - 1) / TREND_SLOPE_STD**2
        b = np.linalg.solve(H.T @ KiH + ridge, KiH.T @ y)
        r = y - H @ b
        penalty = 0.5 * float(b @ ridge @ b)
    else:
        r = y - fixed_mean[0] - X @ np.asarray(fixed_mean[1], float)
    alpha = Kinv @ r
    lml = -0.5 * r @ alpha - np.sum(np.log(np.diag(L))) - 0.5 * n * _LOG_2PI - penalty
    # 1/2 tr((alpha alpha^T - Ky^-1) dK) = 1/2 (alpha^T dK alpha - sum(Ky^-1 * dK)).
    grad = np.array([0.5 * (alpha @ dk @ alpha - np.einsum("ij,ij->", Kinv, dk)) for dk in dK]
                    + [0.5 * (alpha @ alpha - np.trace(Kinv)) * noise])
    lp_v, g_v = priors.variance.log_density(params[:1])
    lp_l, g_l = priors.lengthscale.log_density(params[1:-1])
    lp_n, g_n = priors.noise_var.log_density(params[-1:])
    return -(lml + lp_v + lp_l + lp_n), -(grad + np.concatenate([g_v, g_l, g_n]))


def fit_subset(n: int, max_points: int) -> np.ndarray:
    """Indices of at most max_points of n readings, evenly strided through the flight, so a
    fit's cost stays bounded while it still sees the whole path (consecutive readings
    along a spline are far closer than any length scale the priors allow)."""
    if n <= max_points:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, max_points).round().astype(int))


def _log_bounds(priors: HyperPriors, n_ls: int) -> tuple[np.ndarray, np.ndarray]:
    pairs = [priors.variance.log_bounds] + [priors.lengthscale.log_bounds] * n_ls \
        + [priors.noise_var.log_bounds]
    lo, hi = np.array(pairs).T
    return lo, hi


def prior_mean_of(gp: GaussianProcess, mean: str) -> tuple[float, np.ndarray]:
    """The prior mean (c, s) the model `mean` gives for the GP's current data and kernel."""
    if mean == "gls":
        return gp.gls_mean()
    if mean == "trend":
        return gp.gls_mean(trend=True, slope_std=TREND_SLOPE_STD)
    if mean == "median":
        return (float(np.median(gp.y)) if gp.n else gp.prior_mean), np.zeros(2)
    return gp.prior_mean, gp.prior_slope.copy()


def bayes_mean(gp: GaussianProcess, c0: float) -> tuple[float, np.ndarray]:
    """The "bayes" model's constant: N(c0, kernel variance) prior, posterior mean."""
    return gp.gls_mean(constant_prior=(c0, gp.kernel.variance))


def fit_hyperparameters(gp: GaussianProcess, priors: HyperPriors, mean: str = "gls",
                        max_points: int = 400, restarts: int = 0,
                        rng: np.random.Generator | None = None, c0: float = 0.0) -> FitResult:
    """MAP-fit the GP's kernel variance, length scale(s) and noise variance on at most
    `max_points` of its readings (`fit_subset`), from the current values and `restarts`
    further starts drawn uniformly (in log space) within the priors' bounds; adopt the best
    (the factor is rebuilt only if it changed) and set the prior mean by `mean` (c0: the
    "bayes" model's prior centre)."""
    if mean not in MEAN_MODELS:
        raise ValueError(f"unknown mean model {mean!r}: use one of {', '.join(MEAN_MODELS)}")
    if gp.n < 2:
        raise ValueError("fitting hyper-parameters needs at least 2 observations")
    if restarts and rng is None:
        raise ValueError("random restarts need a seeded numpy Generator")
    idx = fit_subset(gp.n, max_points)
    X, y = np.array(gp.X[idx]), np.array(gp.y[idx])
    fixed = prior_mean_of(gp, mean) if mean in ("fixed", "median") else (0.0, np.zeros(2))
    if mean == "bayes":
        fixed = (c0, np.zeros(2))
    n_ls = len(np.atleast_1d(gp.kernel.lengthscale))
    lo, hi = _log_bounds(priors, n_ls)
    start = np.clip(np.concatenate([gp.kernel.theta, [math.log(max(gp.noise_var, 1e-300))]]),
                    lo, hi)
    starts = [start] + [rng.uniform(lo, hi) for _ in range(restarts)]
    import scipy.optimize  # lazy: a 0.2 s import that `bopomdp --help` skips

    best, iterations = None, 0
    for x0 in starts:
        res = scipy.optimize.minimize(neg_log_posterior, x0, jac=True, method="L-BFGS-B",
                                      args=(X, y, gp.kernel, priors, mean, fixed),
                                      bounds=list(zip(lo, hi, strict=True)))
        iterations += int(res.nit)
        if best is None or res.fun < best.fun:
            best = res
    kernel, noise = _unpack(best.x, gp.kernel)
    refactored = gp.set_hyperparameters(kernel, noise)
    c, s = bayes_mean(gp, c0) if mean == "bayes" else prior_mean_of(gp, mean)
    gp.set_prior_mean(c, s)
    return FitResult(kernel, noise, (float(c), (float(s[0]), float(s[1]))), -float(best.fun),
                     len(idx), iterations, refactored)


def spans_at_least(X: np.ndarray, span: float) -> bool:
    """Whether the points X (n, 2) have two at least `span` apart: their largest pairwise
    distance (the extent a length scale is compared with, the same whichever way the
    track runs; a bounding box's side would see a diagonal line as 1/sqrt 2 as long).
    The box brackets it (its larger side <= the distance <= its diagonal), so the O(n^2)
    search, in blocks of about a million pairs, runs only between the two."""
    X = np.asarray(X, float)
    if len(X) < 2:
        return span <= 0
    sides = X.max(axis=0) - X.min(axis=0)
    if sides.max() >= span:
        return True
    if math.hypot(*sides) < span:
        return False
    block = max(1, 2**20 // len(X))
    for i in range(0, len(X), block):
        d2 = ((X[i:i + block, None, :] - X[None, :, :]) ** 2).sum(axis=-1)
        if d2.max() >= span * span:
            return True
    return False


@dataclass(frozen=True)
class LearningConfig:
    """When and how the mission refits its belief.

    priors: the MAP priors and bounds. mean: one of MEAN_MODELS.
    refit_every: refit the kernel every this many steps (> 0); the mean (gls, median,
        trend) is re-estimated after every step, at O(n) cost.
    min_points: the first fit waits for this many readings (>= 2).
    first_fit_span: the first fit also waits until the readings span this many metres
        (`readings_span`, their largest pairwise distance; >= 0, 0: no wait, the
        default). Until then the configured kernel and the mean model's level apply: a fit
        on readings along a metre of track can learn a length scale well beyond them.
    max_points: a fit uses at most this many readings (`fit_subset`), so its cost does not
        grow with the flight.
    restarts: random restarts of the first fit (later fits warm-start from the last).
    """

    priors: HyperPriors
    mean: str = "gls"
    refit_every: int = 1
    min_points: int = 16
    max_points: int = 400
    restarts: int = 2
    first_fit_span: float = 0.0

    def __post_init__(self) -> None:
        span = self.first_fit_span
        if (isinstance(span, bool) or not isinstance(span, (int, float))
                or not math.isfinite(span) or span < 0):
            raise ValueError(f"first_fit_span must be a finite number of metres >= 0, "
                             f"got {span!r}")
        if self.mean not in MEAN_MODELS:
            raise ValueError(f"unknown mean model {self.mean!r}: use one of "
                             f"{', '.join(MEAN_MODELS)}")
        for name, low in (("refit_every", 1), ("min_points", 2), ("max_points", 2),
                          ("restarts", 0)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")


@dataclass(frozen=True)
class LearningStep:
    """What learning did after one step: the fit (None when none was due) and the wall
    time spent on the fit and the mean, seconds."""

    fit: FitResult | None
    time_s: float


class HyperLearner:
    """Runs `LearningConfig`'s schedule on a mission's belief; rng draws the first fit's
    random restarts (and nothing else)."""

    def __init__(self, config: LearningConfig, rng: np.random.Generator,
                 c0: float = 0.0) -> None:
        numerics.load()  # now, not in the first refit's time
        self.config = config
        self.rng = rng
        self.c0 = float(c0)  # the "bayes" mean's prior centre (the configured prior mean)
        self.fits = 0

    def after_step(self, gp: GaussianProcess, step: int) -> LearningStep:
        """Call after the step's readings are in the belief (step counts from 1)."""
        c = self.config
        t0 = time.perf_counter()
        fit = None
        due = ((self.fits == 0 and gp.n >= c.min_points
                and (c.first_fit_span == 0 or spans_at_least(gp.X, c.first_fit_span)))
               or (self.fits > 0 and step % c.refit_every == 0))
        if due:
            fit = fit_hyperparameters(gp, c.priors, c.mean, c.max_points,
                                      c.restarts if self.fits == 0 else 0, self.rng, self.c0)
            self.fits += 1
        elif c.mean == "bayes" and gp.n:
            gp.set_prior_mean(*bayes_mean(gp, self.c0))
        elif c.mean != "fixed" and gp.n:
            gp.set_prior_mean(*prior_mean_of(gp, c.mean))
        return LearningStep(fit, time.perf_counter() - t0)
