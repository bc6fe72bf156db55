"""Stationary covariance kernels: RBF, Matern 3/2, Matern 5/2 and exponential (Matern 1/2).

Every kernel is k(x, y) = variance * phi(r) with the scaled distance
r^2 = sum_d (x_d - y_d)^2 / lengthscale_d^2 (Rasmussen & Williams, Eqs. 4.9, 4.14, 4.17).
One length scale, or one per input dimension (ARD).

All derivatives come from one scalar function g(r) = -phi'(r) / r:
  dk/dx_d           = -variance * g(r) * (x_d - y_d) / l_d^2
  dk/dlog(l_d)      =  variance * g(r) * (x_d - y_d)^2 / l_d^2
  dk/dlog(variance) =  k
so each kernel only states phi and g.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

_SQRT3 = np.sqrt(3.0)
_SQRT5 = np.sqrt(5.0)


@dataclass(frozen=True)
class Kernel:
    """A stationary kernel.

    variance: signal variance sigma_f^2 (> 0), in squared output units.
    lengthscale: length scale in input units (metres here): a float, or one per dimension.
    """

    variance: float = 1.0
    lengthscale: float | tuple[float, ...] = 1.0

    def __post_init__(self) -> None:
        ls = np.atleast_1d(np.asarray(self.lengthscale, dtype=float))
        if not (np.isfinite(self.variance) and self.variance > 0):
            raise ValueError(f"kernel variance must be positive and finite, got {self.variance}")
        if ls.ndim != 1 or not np.all(np.isfinite(ls) & (ls > 0)):
            raise ValueError(f"kernel length scale must be positive and finite, got "
                             f"{self.lengthscale}")
        object.__setattr__(self, "variance", float(self.variance))
        object.__setattr__(self, "lengthscale",
                           float(ls[0]) if ls.size == 1 and np.ndim(self.lengthscale) == 0
                           else tuple(float(v) for v in ls))

    # Each subclass: phi(r) with phi(0) = 1, and g(r) = -phi'(r) / r.
    def _phi(self, r: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _g(self, r: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def correlation(self, r: np.ndarray) -> np.ndarray:
        """phi(r) = k / variance at the scaled distance r (no unit)."""
        return self._phi(np.asarray(r, dtype=float))

    @property
    def name(self) -> str:
        return type(self).__name__

    @property
    def _ls(self) -> np.ndarray:
        return np.atleast_1d(np.asarray(self.lengthscale, dtype=float))

    def _diff(self, X: np.ndarray, Y: np.ndarray) -> np.ndarray:
        """Scaled differences (x - y) / l: shape (n, m, d)."""
        return (X[:, None, :] - Y[None, :, :]) / self._ls

    def _r(self, X: np.ndarray, Y: np.ndarray) -> np.ndarray:
        """Scaled distance, shape (n, m). Summed per dimension from direct differences: the
        expansion |x|^2 + |y|^2 - 2 x.y loses ~1e-8 to cancellation near r = 0, where the
        exponential kernel's phi(r) = exp(-r) is steepest."""
        ls = self._ls
        if ls.size == 1:
            ls = np.full(X.shape[1], ls[0])
        r2 = np.zeros((X.shape[0], Y.shape[0]))
        for d in range(X.shape[1]):
            diff = np.subtract.outer(X[:, d], Y[:, d]) / ls[d]
            r2 += diff * diff
        return np.sqrt(r2)

    def __call__(self, X: np.ndarray, Y: np.ndarray | None = None) -> np.ndarray:
        """Covariance matrix k(X, Y): X (n, d), Y (m, d) -> (n, m)."""
        X = np.atleast_2d(X)
        Y = X if Y is None else np.atleast_2d(Y)
        return self.variance * self._phi(self._r(X, Y))

    def diag(self, X: np.ndarray) -> np.ndarray:
        """k(x, x) for each row of X: (n,)."""
        return np.full(np.atleast_2d(X).shape[0], self.variance)

    def grad_x(self, X: np.ndarray, Y: np.ndarray) -> np.ndarray:
        """Gradient of k(x_i, y_j) with respect to x_i: X (n, d), Y (m, d) -> (n, m, d)."""
        X, Y = np.atleast_2d(X), np.atleast_2d(Y)
        g = self.variance * self._g(self._r(X, Y))
        ls2 = np.broadcast_to(self._ls, (X.shape[1],)) ** 2
        return np.stack([-g * np.subtract.outer(X[:, d], Y[:, d]) / ls2[d]
                         for d in range(X.shape[1])], axis=-1)

    def cov_and_grad_dot(self, X: np.ndarray, Y: np.ndarray,
                         w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """k(X, Y) (n, m) and sum_j dk(x_i, y_j)/dx_i w_j (n, d) from one distance matrix:
        sum_j -g_ij (x_id - y_jd) w_j / l_d^2 = -(x_id (g w)_i - (g (w * y_d))_i) / l_d^2.
        This is the posterior mean gradient when w = alpha."""
        X, Y = np.atleast_2d(X), np.atleast_2d(Y)
        r = self._r(X, Y)
        g = self.variance * self._g(r)
        ls2 = np.broadcast_to(self._ls, (X.shape[1],)) ** 2
        gw = g @ w
        gwy = g @ (w[:, None] * Y)
        grad = -(X * gw[:, None] - gwy) / ls2
        return self.variance * self._phi(r), grad

    def grad_theta(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """K(X, X) and its derivatives with respect to log(variance) and each log(length
        scale): (K (n, n), dK (p, n, n)) with p = 1 + number of length scales."""
        ls = np.broadcast_to(self._ls, (X.shape[1],))
        sq = [np.subtract.outer(X[:, d], X[:, d]) ** 2 / ls[d] ** 2 for d in range(X.shape[1])]
        r2 = np.sum(sq, axis=0)
        r = np.sqrt(r2)
        K = self.variance * self._phi(r)
        g = self.variance * self._g(r)
        dls = [g * r2] if len(self._ls) == 1 else [g * s for s in sq]
        return K, np.stack([K, *dls])

    # --- log-parameter vector for optimisers --------------------------------------------
    @property
    def theta(self) -> np.ndarray:
        """log([variance, *lengthscales])."""
        return np.log(np.concatenate([[self.variance], self._ls]))

    def with_theta(self, theta: np.ndarray) -> Kernel:
        p = np.exp(np.asarray(theta, dtype=float))
        ls = float(p[1]) if len(p) == 2 and np.ndim(self.lengthscale) == 0 else tuple(p[1:])
        return replace(self, variance=float(p[0]), lengthscale=ls)


class RBF(Kernel):
    """Squared exponential: phi = exp(-r^2 / 2) (R&W Eq. 4.9)."""

    def _phi(self, r):
        return np.exp(-0.5 * r**2)

    def _g(self, r):
        return np.exp(-0.5 * r**2)


class Matern32(Kernel):
    """Matern nu = 3/2: phi = (1 + sqrt3 r) exp(-sqrt3 r) (R&W Eq. 4.17)."""

    def _phi(self, r):
        return (1.0 + _SQRT3 * r) * np.exp(-_SQRT3 * r)

    def _g(self, r):
        return 3.0 * np.exp(-_SQRT3 * r)


class Matern52(Kernel):
    """Matern nu = 5/2: phi = (1 + sqrt5 r + 5 r^2 / 3) exp(-sqrt5 r) (R&W Eq. 4.17)."""

    def _phi(self, r):
        return (1.0 + _SQRT5 * r + 5.0 / 3.0 * r**2) * np.exp(-_SQRT5 * r)

    def _g(self, r):
        return 5.0 / 3.0 * (1.0 + _SQRT5 * r) * np.exp(-_SQRT5 * r)


class Exponential(Kernel):
    """Exponential, Matern nu = 1/2: phi = exp(-r) (R&W Eq. 4.14). Not differentiable at
    r = 0; its gradient there is taken as 0 (the mean of the one-sided slopes)."""

    def _phi(self, r):
        return np.exp(-r)

    def _g(self, r):
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(r > 0, np.exp(-r) / np.where(r > 0, r, 1.0), 0.0)


KERNELS: dict[str, type[Kernel]] = {
    "rbf": RBF,
    "matern32": Matern32,
    "matern52": Matern52,
    "exponential": Exponential,
}


def make_kernel(name: str, variance: float = 1.0,
                lengthscale: float | tuple[float, ...] = 1.0) -> Kernel:
    """A kernel by name (rbf, matern32, matern52, exponential); ValueError if unknown."""
    try:
        cls = KERNELS[name.lower()]
    except KeyError:
        raise ValueError(f"unknown kernel {name!r}: use one of {', '.join(KERNELS)}") from None
    return cls(variance=variance, lengthscale=lengthscale)
