"""Planning and belief costs as the readings grow: the sparse map against the exact GP.

Run: .venv/bin/python benchmarks/bench_scale.py [--sizes 400,4000,12000,100000] [--steps 8]
     [--size 10] [--beliefs exact,local,sparse]
On the 10 x 10 m two_pits terrain, n readings along a mission-like path (mission_data.py,
8 per 1 m action, 5 cm noise; at 100,000 that is 12.5 km of flight over the same area, the
densest case), fixed hyper-parameters (RBF, variance 0.25 m^2, length scale 1 m, noise
0.0025 m^2). Each belief then flies `steps` more steps as a mission does: add one action's
8 readings, plan (BO-POMDP, depth 3, 300 iterations, one BLAS thread) from the path's pose;
the median planning time is printed, with its ratio to the same belief's at n = 400 and to
the exact GP's at 400. Memory: the belief's arrays (the exact GP's n x n factor, the
sparse map's M x M statistics and its readings). Add: the median time to add a 20 Hz
second of readings (20) at that n, and its ratio to the time at 400.
Beliefs: exact (planner.gp; skipped past 4,000, where its factor alone needs n^2 doubles),
local (the exact GP planned on through its local posterior, planner.local; on this area the
tree's reach plus the screening radius covers nearly every reading, so it is the exact
GP's cost here), sparse (planner.sparse, VFE on 441 inducing points).
Targets (issue 13): planning at 12,000 at most 1.5x the time at 400, at 100,000 at most
2x; belief memory at 100,000 under 200 MB; adding a 20 Hz second at 100,000 under 2x its
cost at 400.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # as in bench_gp.py

import time  # noqa: E402

import numpy as np  # noqa: E402
from mission_data import mission_readings  # noqa: E402

from planner.actions import ActionSet  # noqa: E402
from planner.gp import GaussianProcess  # noqa: E402
from planner.kernels import RBF  # noqa: E402
from planner.local import LOCAL_TOL  # noqa: E402
from planner.planners import PlannerConfig, make_planner  # noqa: E402
from planner.sparse import SparseGP  # noqa: E402
from twin.models.terrain_gen import two_pits  # noqa: E402

KERNEL, NOISE_VAR = RBF(0.25, 1.0), 0.0025
EXACT_MAX = 4000  # the exact GP's n x n factor: 128 MB here, 1.2 GB at 12,000


def make(kind: str, bounds, capacity: int):
    if kind == "sparse":
        return SparseGP(KERNEL, bounds, NOISE_VAR)
    return GaussianProcess(KERNEL, NOISE_VAR, capacity=capacity)


def memory_mb(belief) -> float:
    if isinstance(belief, SparseGP):
        return belief.memory_bytes / 1e6
    return (belief.W.shape[0] ** 2 + 3 * belief.n) * 8 / 1e6


def measure(kind: str, n: int, steps: int, size: float) -> tuple[float, float, float]:
    """(median planning time s, memory MB, median time to add 20 readings s)."""
    terrain = two_pits(np.random.default_rng(0), size=(size, size))
    extra = steps * 8 + 30 * 20
    X, y, poses = mission_readings(terrain, n + extra, np.random.default_rng(n))
    belief = make(kind, terrain.bounds, n + extra)
    belief.add(X[:n], y[:n])
    actions = ActionSet(bounds=terrain.bounds, margin=0.8)
    config = PlannerConfig(depth=3, iterations=300,
                           local_tol=LOCAL_TOL if kind == "local" else None)
    planner = make_planner("bopomdp", config, np.random.default_rng(1), actions)
    first = n // 8
    planner.decide(belief, poses[first])  # warm-up
    times = []
    for s in range(steps):
        belief.add(X[n + 8 * s:n + 8 * s + 8], y[n + 8 * s:n + 8 * s + 8])
        times.append(planner.decide(belief, poses[first + s + 1]).planning_time_s)
    mem = memory_mb(belief)
    start, adds = n + 8 * steps, []
    for i in range(30):
        t0 = time.perf_counter()
        belief.add(X[start + 20 * i:start + 20 * i + 20], y[start + 20 * i:start + 20 * i + 20])
        adds.append(time.perf_counter() - t0)
    return float(np.median(times)), mem, float(np.median(adds))


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--sizes", default="400,4000,12000,100000")
    parser.add_argument("--steps", type=int, default=8)
    parser.add_argument("--size", type=float, default=10.0,
                        help="the square area's side, metres (the local posterior pays on "
                             "areas large against the tree's reach plus its radius)")
    parser.add_argument("--beliefs", default="exact,local,sparse")
    args = parser.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]
    print(f"{'n':>7} {'belief':<7} {'plan (ms)':>10} {'x own 400':>10} {'x exact 400':>12} "
          f"{'memory (MB)':>12} {'add 20 (ms)':>12} {'x own 400':>10}")
    base: dict[str, tuple[float, float]] = {}
    for n in sizes:
        for kind in args.beliefs.split(","):
            if kind != "sparse" and n > EXACT_MAX:
                print(f"{n:7d} {kind:<7} {'skipped: an n x n factor':>36}")
                continue
            t, mem, add = measure(kind, n, args.steps, args.size)
            base.setdefault(kind, (t, add))
            exact = base.get("exact", (t, add))[0]
            print(f"{n:7d} {kind:<7} {t * 1e3:10.1f} {t / base[kind][0]:9.2f}x "
                  f"{t / exact:11.2f}x {mem:12.1f} {add * 1e3:12.3f} "
                  f"{add / base[kind][1]:9.2f}x", flush=True)


if __name__ == "__main__":
    main()
