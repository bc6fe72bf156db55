"""Where the sparse map's inducing points go: a lattice over the area, of which only the
points near some reading are used (planner/sparse.py).

A point farther than the kernel's cover radius from every reading (its correlation with
each below COVER_TOL, planner.local.screening_radius) moves no reading's prediction and is
moved by none, so the map needs inducing points only where it has readings. On a large
area, or at a short length scale, that keeps the grid at its spacing (half a length scale)
where a grid over the whole area would need more than the memory allows; a flight that
reaches new ground adds the points there as it goes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# The correlation, relative to k(0), past which a reading does not call for an inducing
# point: 3.7 length scales for the RBF. A point added later, once a reading comes within
# this radius, is taken as uncorrelated with the readings before it (SparseGP._extend),
# an error of this order in their covariances with it.
COVER_TOL = 1e-3


@dataclass(frozen=True)
class Lattice:
    """A regular lattice of shape (nx, ny) over bounds (x0, x1, y0, y1), metres, edges
    included; point (i, j) is (x0 + i hx, y0 + j hy)."""

    bounds: tuple[float, float, float, float]
    shape: tuple[int, int]

    @classmethod
    def at(cls, bounds: tuple[float, float, float, float], step: float) -> Lattice:
        """The lattice whose steps are at most `step` metres."""
        x0, x1, y0, y1 = bounds
        return cls(bounds, (math.ceil((x1 - x0) / step) + 1, math.ceil((y1 - y0) / step) + 1))

    @property
    def steps(self) -> tuple[float, float]:
        x0, x1, y0, y1 = self.bounds
        return (x1 - x0) / (self.shape[0] - 1), (y1 - y0) / (self.shape[1] - 1)

    @property
    def step(self) -> float:
        """The larger of the two steps, metres."""
        return max(self.steps)

    def points(self, mask: np.ndarray) -> np.ndarray:
        """The points where mask (nx, ny) is set, (k, 2), in row-major order of (i, j)."""
        i, j = np.nonzero(mask)
        hx, hy = self.steps
        return np.column_stack([self.bounds[0] + i * hx, self.bounds[2] + j * hy])

    def _cells(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        hx, hy = self.steps
        i = np.clip(np.rint((X[:, 0] - self.bounds[0]) / hx), 0, self.shape[0] - 1)
        j = np.clip(np.rint((X[:, 1] - self.bounds[2]) / hy), 0, self.shape[1] - 1)
        return i.astype(int), j.astype(int)

    def cover(self, X: np.ndarray, radius: float) -> np.ndarray:
        """(nx, ny) mask of the points within `radius` metres of some row of X (n, 2), to
        half a cell (each reading counts at its nearest point): that point's neighbourhood
        dilated by the ellipse of radius/hx, radius/hy cells, over the readings' window."""
        mask = np.zeros(self.shape, dtype=bool)
        X = np.atleast_2d(X)
        if len(X) == 0:
            return mask
        hx, hy = self.steps
        rx, ry = int(math.ceil(radius / hx)), int(math.ceil(radius / hy))
        i, j = self._cells(X)
        i0, i1 = max(i.min() - rx, 0), min(i.max() + rx + 1, self.shape[0])
        j0, j1 = max(j.min() - ry, 0), min(j.max() + ry + 1, self.shape[1])
        occupied = np.zeros((i1 - i0, j1 - j0), dtype=bool)
        occupied[i - i0, j - j0] = True
        di, dj = np.meshgrid(np.arange(-rx, rx + 1) * hx, np.arange(-ry, ry + 1) * hy,
                             indexing="ij")
        disc = di**2 + dj**2 <= radius**2
        import scipy.ndimage  # lazy: a 0.2 s import that `bopomdp --help` skips

        mask[i0:i1, j0:j1] = scipy.ndimage.binary_dilation(occupied, structure=disc)
        return mask

    def resample(self, mask: np.ndarray, other: Lattice) -> np.ndarray:
        """The points of this lattice whose nearest point of `other` is set in `mask`, the
        other lattice's (nx', ny') mask: an area carried to a new lattice."""
        i, j = np.meshgrid(np.arange(self.shape[0]), np.arange(self.shape[1]), indexing="ij")
        hx, hy = self.steps
        pts = np.column_stack([self.bounds[0] + i.ravel() * hx, self.bounds[2] + j.ravel() * hy])
        oi, oj = other._cells(pts)
        return mask[oi, oj].reshape(self.shape)
