"""The map a bounded-memory belief makes against the exact GP's, at the same readings.

Run: .venv/bin/python benchmarks/bench_belief.py [--n 4000]
On `hills` and `two_pits` (10 x 10 m), n readings along a mission-like path
(mission_data.py, 5 cm noise); the hyper-parameters are MAP-fitted once on the exact GP
(planner.hyper, the mission's priors, its 400-reading subset, the "bayes" mean) and given
to every belief, so only the approximation differs. Prints each belief's map RMSE (m) and
MNLL (nats) against ground truth on the 50 x 50 evaluation grid, their change from the
exact GP's, the belief's memory (MB) and its build time (s).
Beliefs: exact (planner.gp); sparse VFE and FITC on an inducing grid at half a length scale
(planner.sparse); tiled exact experts (planner.tiles).
Target (issue 13): RMSE and MNLL within 1 % of the exact GP's.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # as in bench_gp.py

import time  # noqa: E402

import numpy as np  # noqa: E402
from mission_data import mission_readings  # noqa: E402

from flight.mission.build import hyper_priors  # noqa: E402
from flight.mission.config import MissionConfig  # noqa: E402
from planner.gp import GaussianProcess  # noqa: E402
from planner.hyper import fit_hyperparameters  # noqa: E402
from planner.kernels import RBF  # noqa: E402
from planner.metrics import mnll, rmse  # noqa: E402
from planner.sparse import SparseGP  # noqa: E402
from twin.models.terrain_gen import make_terrain  # noqa: E402


def build(kind: str, gp: GaussianProcess, bounds, X, y):
    if kind == "exact":
        return gp
    if kind in ("vfe", "fitc"):
        b = SparseGP(gp.kernel, bounds, gp.noise_var, method=kind)
    else:
        from planner.tiles import TiledGP
        b = TiledGP(gp.kernel, bounds, gp.noise_var)
    b.set_prior_mean(gp.prior_mean, gp.prior_slope)
    b.add(X, y)
    return b


def memory_mb(belief) -> float:
    if hasattr(belief, "memory_bytes"):
        return belief.memory_bytes / 1e6
    return (belief.n**2 + 3 * belief.n) * 8 / 1e6  # the exact GP's W and data


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--n", type=int, default=4000)
    n = parser.parse_args().n
    config = MissionConfig()
    print(f"{'terrain':<9} {'belief':<6} {'RMSE (m)':>9} {'dRMSE':>7} {'MNLL':>8} {'dMNLL':>7} "
          f"{'MB':>7} {'build (s)':>9}")
    for name in ("hills", "two_pits"):
        terrain = make_terrain(name, np.random.default_rng(0))
        X, y, _ = mission_readings(terrain, n, np.random.default_rng(1))
        xg = terrain.grid(config.grid)
        f = terrain.height(xg)
        t0 = time.perf_counter()
        gp = GaussianProcess(RBF(config.kernel_variance, config.lengthscale),
                             noise_var=config.gp_noise_var, capacity=n)
        gp.add(X, y)
        fit_hyperparameters(gp, hyper_priors(config), "bayes", restarts=2,
                            rng=np.random.default_rng(2), c0=config.prior_mean)
        t_exact = time.perf_counter() - t0
        base = None
        for kind in ("exact", "vfe", "fitc", "tiled"):
            t0 = time.perf_counter()
            b = build(kind, gp, terrain.bounds, X, y)
            post = b.posterior(xg, grad=False)
            t = t_exact if kind == "exact" else time.perf_counter() - t0
            r, m = rmse(post.mean, f), mnll(post.mean, post.var, f)
            base = base or (r, m)
            print(f"{name:<9} {kind:<6} {r:9.4f} {100 * (r / base[0] - 1):+6.2f}% {m:8.3f} "
                  f"{100 * (m - base[1]) / abs(base[1]):+6.2f}% {memory_mb(b):7.1f} {t:9.2f}")
        k = gp.kernel
        print(f"{'':<9} kernel variance {k.variance:.3g} m^2, length scale "
              f"{k.lengthscale:.3g} m, noise variance {gp.noise_var:.3g} m^2")


if __name__ == "__main__":
    main()
