"""Tiled local experts: the area cut into square tiles, each an exact GP (planner/gp.py)
on the readings inside it or within `overlap` of its edge; a query is answered by the tile
it falls in. With the exact local posterior's screening radius as the overlap
(planner/local.py) a tile's answer is the full GP's to that tolerance, but on a 10 m area
(4.8 length scales for the RBF) every tile then holds nearly every reading; the default,
one length scale, is the classical local-experts compromise, its error at tile edges.

A comparison for the sparse map (benchmarks/bench_belief.py), not a mission belief: the
map is as good as the exact GP's, but each tile keeps its readings' dense n_t^2 factor,
so memory still grows with the density (the square of the readings per tile), which the
inducing-point map (planner/sparse.py) bounds.
"""

from __future__ import annotations

import math

import numpy as np

from planner.gp import GaussianProcess, Posterior, check_finite
from planner.kernels import Kernel


class TiledGP:
    """Exact GP experts on tiles of `tile` metres over bounds (x0, x1, y0, y1).

    kernel, noise_var, prior_mean: as GaussianProcess (shared by every tile).
    overlap: metres of readings beyond a tile's edge it also holds (None: one length scale;
        screening_radius(kernel) for the full GP's answer to planner/local.py's tolerance).
    """

    def __init__(self, kernel: Kernel, bounds: tuple[float, float, float, float],
                 noise_var: float = 1e-4, prior_mean: float = 0.0, tile: float = 2.5,
                 overlap: float | None = None) -> None:
        self.bounds = tuple(float(v) for v in bounds)
        x0, x1, y0, y1 = self.bounds
        self.tile = float(tile)
        self.overlap = (float(np.max(np.atleast_1d(kernel.lengthscale))) if overlap is None
                        else float(overlap))
        self.shape = (max(1, math.ceil((x1 - x0) / tile)), max(1, math.ceil((y1 - y0) / tile)))
        self.kernel, self.noise_var = kernel, float(noise_var)
        self.experts = [GaussianProcess(kernel, noise_var, prior_mean)
                        for _ in range(self.shape[0] * self.shape[1])]

    def _cell(self, X: np.ndarray) -> np.ndarray:
        x0, _, y0, _ = self.bounds
        i = np.clip(((X[:, 0] - x0) // self.tile).astype(int), 0, self.shape[0] - 1)
        j = np.clip(((X[:, 1] - y0) // self.tile).astype(int), 0, self.shape[1] - 1)
        return i * self.shape[1] + j

    def _near(self, X: np.ndarray, k: int) -> np.ndarray:
        """Which rows of X lie in tile k or within the overlap of it."""
        x0, _, y0, _ = self.bounds
        i, j = divmod(k, self.shape[1])
        lo = np.array([x0 + i * self.tile, y0 + j * self.tile])
        gap = np.maximum(np.maximum(lo - X, X - (lo + self.tile)), 0.0)
        return np.sum(gap * gap, axis=1) <= self.overlap**2

    @property
    def n(self) -> int:
        return sum(e.n for e in self.experts)  # readings in overlaps count once per tile

    @property
    def memory_bytes(self) -> int:
        return sum((e.n**2 + 3 * e.n) * 8 for e in self.experts)

    def set_prior_mean(self, constant: float, slope=(0.0, 0.0)) -> None:
        for e in self.experts:
            e.set_prior_mean(constant, slope)

    def add(self, X: np.ndarray, y: np.ndarray) -> None:
        X, y = np.atleast_2d(np.asarray(X, float)), np.atleast_1d(np.asarray(y, float))
        check_finite("X", X)
        for k, e in enumerate(self.experts):
            near = self._near(X, k)
            if np.any(near):
                e.add(X[near], y[near])

    def posterior(self, Xs: np.ndarray, grad: bool = True) -> Posterior:
        Xs = np.atleast_2d(np.asarray(Xs, float))
        mean, var = np.zeros(len(Xs)), np.zeros(len(Xs))
        grad_mean = np.full_like(Xs, np.nan)
        cell = self._cell(Xs)
        for k in np.unique(cell):
            rows = cell == k
            p = self.experts[k].posterior(Xs[rows], grad)
            mean[rows], var[rows], grad_mean[rows] = p.mean, p.var, p.grad_mean
        return Posterior(mean, var, grad_mean)
