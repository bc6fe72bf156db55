"""Planning time per step: BO-POMDP (MCTS, 300 iterations) at depth 3 and 5, with the
myopic planner as the baseline in the same run, and the continuous BO-POMDP
(bopomdp-continuous, planner/bo_mcts.py) at depth 3 against the discrete one at the same
iteration count.

Run: .venv/bin/python benchmarks/bench_planner.py
For n = 50, 200 and 400 observations (a belief built from a mission-like path of 8-sample
actions over the 10 m two_pits terrain), it plans 30 steps from poses along the path and
prints the median and 95th percentile planning time of each planner, and BO-POMDP's median
as a multiple of myopic's.
Targets: BO-POMDP depth 3 at n = 400 at most 50 ms median; depth 5 at most 0.5 s;
bopomdp-continuous at depth 3, n = 400, at most 2x the discrete tree's median (the two
timed step by step in turn, so a change in the machine's load reaches both).
"""

from __future__ import annotations

import os

# One BLAS thread, as in the experiment workers (see bench_gp.py).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from planner.actions import ActionSet, Pose  # noqa: E402
from planner.gp import GaussianProcess  # noqa: E402
from planner.kernels import RBF  # noqa: E402
from planner.planners import PlannerConfig, make_planner  # noqa: E402
from twin.models.terrain_gen import two_pits  # noqa: E402

STEPS = 30


def mission_belief(n: int, rng: np.random.Generator):
    """A belief of n observations gathered along random actions, and the poses visited."""
    terrain = two_pits(rng)
    actions = ActionSet(bounds=terrain.bounds, margin=0.8)
    gp = GaussianProcess(RBF(0.25, 1.0), noise_var=1e-4)
    pose = Pose(0.0, 0.0, float(rng.uniform(-np.pi, np.pi)))
    poses = []
    while gp.n < n:
        offered = actions.actions(pose)
        a = offered[int(rng.integers(len(offered)))]
        gp.add(a.points, terrain.height(a.points) + 0.01 * rng.standard_normal(len(a.points)))
        pose = a.end
        poses.append(pose)
    return gp, actions, poses


def time_planner(name: str, cfg: PlannerConfig, gp, actions, poses) -> np.ndarray:
    planner = make_planner(name, cfg, np.random.default_rng(1), actions)
    planner.decide(gp, poses[0])  # warm-up
    return np.array([planner.decide(gp, p).planning_time_s
                     for p in poses[-STEPS:]])


def time_in_turn(names: tuple[str, ...], cfg: PlannerConfig, gp, actions, poses
                 ) -> list[np.ndarray]:
    """Planning times of several planners, each step planned by each in turn."""
    planners = [make_planner(name, cfg, np.random.default_rng(1), actions) for name in names]
    for planner in planners:
        planner.decide(gp, poses[0])  # warm-up
    times = [[planner.decide(gp, p).planning_time_s for planner in planners]
             for p in poses[-STEPS:]]
    return list(np.array(times).T)


def main() -> None:
    print(f"{'n':>4} {'planner':<18} {'median (ms)':>12} {'p95 (ms)':>10} {'x myopic':>9}")
    for n in (50, 200, 400):
        gp, actions, poses = mission_belief(n, np.random.default_rng(n))
        poses = (poses * (STEPS // len(poses) + 1))[:max(STEPS, len(poses))]
        base = time_planner("myopic", PlannerConfig(), gp, actions, poses)
        print(f"{n:4d} {'myopic':<18} {np.median(base) * 1e3:12.2f} "
              f"{np.percentile(base, 95) * 1e3:10.2f} {1.0:8.1f}x")
        # Depth 3 timed in turn with the continuous tree at the same iteration count.
        discrete, continuous = time_in_turn(("bopomdp", "bopomdp-continuous"),
                                            PlannerConfig(depth=3, iterations=300), gp,
                                            actions, poses)
        deep = time_planner("bopomdp", PlannerConfig(depth=5, iterations=300), gp, actions,
                            poses)
        for name, t in (("bopomdp depth 3", discrete), ("continuous depth 3", continuous),
                        ("bopomdp depth 5", deep)):
            print(f"{n:4d} {name:<18} {np.median(t) * 1e3:12.2f} "
                  f"{np.percentile(t, 95) * 1e3:10.2f} {np.median(t) / np.median(base):8.1f}x")
        ratio = np.median(continuous) / np.median(discrete)
        print(f"     bopomdp-continuous / bopomdp at depth 3, 300 iterations, n = {n}: "
              f"{ratio:.2f}x (target <= 2)")


if __name__ == "__main__":
    main()
