"""What a refit of the sparse map costs as the readings grow, and what its bounds cost the map.

Run: .venv/bin/python benchmarks/bench_refit.py [--sizes 400,4000,12800,100000]
     [--full-n 2000] [--parts 1,2,3,4]
On `hills` (10 x 10 m), n readings along a mission-like path (mission_data.py, 5 cm noise),
the mission's priors and default mean model (planner.hyper, flight.mission.build.hyper_priors).

1. Cost. The sparse map (VFE) is built with the configured kernel and fitted once, its
   statistics summed again (a mission's first fits, which move the kernel most, come while
   n is small, where the map sums them); then one more action's 8 readings arrive and it
   refits, warm-started (the mission's steady state, every `refit_every` steps). Printed:
   that refit's wall time
   (the optimiser on its 400-reading subset plus adopting the kernel) with the map's bounded
   adoption (planner.sparse: summed again up to REFIT_RESUM readings, projected beyond) and
   with every reading summed again (refit_resum = n, the old rule), their ratios to n = 400,
   how the bounded map adopted it, and its map RMSE against the always-summed map's.
2. The fit's subset. At n = --full-n the exact GP's MAP fit on its 400-reading subset (the
   mission's) against the fit on every reading: the fitted values and the exact map's RMSE.
3. The projection's error, against the shrink of the grid. A map summed at length scale
   1 m, projected to another length scale, against the same map summed again there (n =
   4,000): the largest mean difference in predictive stds, the largest relative variance
   difference, and both maps' RMSE.
4. Projections in a row: 40 refits at n = 12,800, each projected, the kernel moving by a
   few per cent each time, against the map summed again at the same kernel.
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
from planner.gp import GaussianProcess, GPNumericalError  # noqa: E402
from planner.hyper import fit_hyperparameters  # noqa: E402
from planner.kernels import RBF  # noqa: E402
from planner.metrics import mnll, rmse  # noqa: E402
from planner.sparse import REFIT_RESUM, SparseGP  # noqa: E402
from twin.models.terrain_gen import make_terrain  # noqa: E402

CONFIG = MissionConfig()
PRIORS = hyper_priors(CONFIG)


def fit(belief, max_points: int = 400):
    return fit_hyperparameters(belief, PRIORS, CONFIG.mean_model, max_points, c0=CONFIG.prior_mean)


def refit_cost(terrain, sizes: list[int]) -> None:
    xg = terrain.grid(CONFIG.grid)
    print(f"{'n':>7} {'bounded (s)':>12} {'x 400':>7} {'summed (s)':>11} {'x 400':>7} "
          f"{'adopted':>10} {'RMSE bounded':>13} {'RMSE summed':>12} {'length scale':>13}")
    base = None
    for n in sizes:
        X, y, _ = mission_readings(terrain, n + 8, np.random.default_rng(1))
        times, maps = {}, {}
        for rule in ("bounded", "summed"):
            b = SparseGP(RBF(CONFIG.kernel_variance, CONFIG.lengthscale), terrain.bounds,
                         CONFIG.gp_noise_var, CONFIG.prior_mean, refit_resum=n + 8)
            b.add(X[:n], y[:n])
            fit(b)  # summed: a mission's large early changes come while n is small
            if rule == "bounded":
                b.refit_resum = REFIT_RESUM
            b.add(X[n:], y[n:])
            t0 = time.perf_counter()
            result = fit(b)
            times[rule] = time.perf_counter() - t0
            maps[rule] = (b.posterior(xg, grad=False).mean, b.last_refit, result.kernel)
        base = base or times
        f = terrain.height(xg)
        print(f"{n:7d} {times['bounded']:12.3f} {times['bounded'] / base['bounded']:6.2f}x "
              f"{times['summed']:11.3f} {times['summed'] / base['summed']:6.2f}x "
              f"{maps['bounded'][1]:>10} {rmse(maps['bounded'][0], f):13.4f} "
              f"{rmse(maps['summed'][0], f):12.4f} "
              f"{float(np.min(maps['bounded'][2].lengthscale)):12.3f}m", flush=True)


def subset_against_full(terrain, n: int) -> None:
    X, y, _ = mission_readings(terrain, n, np.random.default_rng(1))
    xg = terrain.grid(CONFIG.grid)
    f = terrain.height(xg)
    print(f"{'fitted on':>10} {'variance':>9} {'length scale':>13} {'noise var':>10} "
          f"{'RMSE (m)':>9} {'fit (s)':>8}")
    for points in (400, n):
        gp = GaussianProcess(RBF(CONFIG.kernel_variance, CONFIG.lengthscale),
                             CONFIG.gp_noise_var, CONFIG.prior_mean, capacity=n)
        gp.add(X, y)
        t0 = time.perf_counter()
        r = fit(gp, points)
        t = time.perf_counter() - t0
        post = gp.posterior(xg, grad=False)
        print(f"{r.points:10d} {r.kernel.variance:9.4f} "
              f"{float(np.min(r.kernel.lengthscale)):12.3f}m {r.noise_var:10.5f} "
              f"{rmse(post.mean, f):9.4f} {t:8.1f}", flush=True)


def projection_error(terrain, n: int = 4000) -> None:
    X, y, _ = mission_readings(terrain, n, np.random.default_rng(1))
    xg = terrain.grid(CONFIG.grid)
    f = terrain.height(xg)
    print(f"{'1 m ->':>7} {'max |dmean| / std':>18} {'max |dvar| / var':>17} "
          f"{'RMSE projected':>15} {'RMSE summed':>12}")
    for ls in (1.5, 1.2, 0.95, 0.9, 0.8, 0.7):
        k2, s2 = RBF(0.2, ls), 0.003
        b = SparseGP(RBF(0.25, 1.0), terrain.bounds, 0.0025, refit_resum=0)
        b.add(X, y)
        b.set_hyperparameters(k2, s2)
        if b.last_refit != "projected":  # the rule would sum it again: project anyway
            b = SparseGP(RBF(0.25, 1.0), terrain.bounds, 0.0025)
            b.add(X, y)
            Z, Lu_inv = b.Z, b._Lu_inv
            b._lay_grid(k2, s2)
            b._project(Z, Lu_inv, 0.0025)
        fresh = SparseGP(k2, terrain.bounds, s2)
        fresh.add(X, y)
        q = fresh.posterior(xg, grad=False)
        try:
            p = b.posterior(xg, grad=False)
        except GPNumericalError as exc:
            print(f"{ls:6.2f}m projected map fails: {exc}")
            continue
        dm = np.max(np.abs(p.mean - q.mean) / np.sqrt(q.var + s2))
        dv = np.max(np.abs(p.var - q.var) / q.var)
        print(f"{ls:6.2f}m {dm:18.3g} {dv:17.3g} {rmse(p.mean, f):15.4f} "
              f"{rmse(q.mean, f):12.4f}", flush=True)


def repeated_projections(terrain, n: int = 12800, refits: int = 40) -> None:
    """Refits in a row, each projected (refit_resum = 0), the kernel and noise moving by 3 %
    (log sd) each time around a fitted value, against the map summed again at that kernel:
    does the projection's error add up?"""
    X, y, _ = mission_readings(terrain, n, np.random.default_rng(1))
    xg = terrain.grid(CONFIG.grid)
    f = terrain.height(xg)
    b = SparseGP(RBF(0.18, 1.6), terrain.bounds, 0.0025, refit_resum=0)
    b.add(X, y)
    rng = np.random.default_rng(3)
    print(f"{'refits':>7} {'adopted':>10} {'RMSE bounded':>13} {'RMSE summed':>12} "
          f"{'MNLL bounded':>13} {'MNLL summed':>12}")
    for i in range(1, refits + 1):
        k = RBF(0.18 * np.exp(rng.normal(0, 0.03)), 1.6 * np.exp(rng.normal(0, 0.03)))
        s2 = 0.0025 * np.exp(rng.normal(0, 0.03))
        b.set_hyperparameters(k, s2)
        if i % 10 == 0:
            fresh = SparseGP(k, terrain.bounds, s2)
            fresh.add(X, y)
            p, q = b.posterior(xg, grad=False), fresh.posterior(xg, grad=False)
            print(f"{i:7d} {b.last_refit:>10} {rmse(p.mean, f):13.4f} {rmse(q.mean, f):12.4f} "
                  f"{mnll(p.mean, p.var, f):13.3f} {mnll(q.mean, q.var, f):12.3f}", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--sizes", default="400,4000,12800,100000")
    parser.add_argument("--full-n", type=int, default=2000)
    parser.add_argument("--parts", default="1,2,3,4")
    args = parser.parse_args()
    parts = args.parts.split(",")
    terrain = make_terrain("hills", np.random.default_rng(0))
    if "1" in parts:
        print("1. a warm-started refit of the sparse map")
        refit_cost(terrain, [int(s) for s in args.sizes.split(",")])
    if "2" in parts:
        print(f"\n2. the exact GP's fit on 400 readings against all {args.full_n}")
        subset_against_full(terrain, args.full_n)
    if "3" in parts:
        print("\n3. projected from the 1 m grid against summed again")
        projection_error(terrain)
    if "4" in parts:
        print("\n4. projected refits in a row (n = 12,800)")
        repeated_projections(terrain)


if __name__ == "__main__":
    main()
