"""The experiment's wall time with the belief's hyper-parameters learned against fixed, in
one run on the same warm worker pool.

Run: .venv/bin/python benchmarks/bench_learning.py [--trials 10] [--steps 50] [--rounds 2]
Each round runs the default experiment's planners for `trials` trials with hyper
"fixed" and then "learned" (alternating the order between rounds, as this VM's speed drifts),
and prints each wall time, the ratio learned / fixed, and both extrapolated to the default
50 trials. Start-up (worker processes, imports, the terrain) is excluded by a warm-up.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

for _k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_k, "1")  # one BLAS thread, as in every worker

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from flight.experiments.config import EXPERIMENT_DEFAULTS, ExperimentConfig  # noqa: E402
from flight.experiments.executors import LocalExecutor, RunOptions  # noqa: E402
from flight.experiments.plan import RunPlan  # noqa: E402
from flight.experiments.run import execute  # noqa: E402
from flight.mission.config import MissionConfig  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args()
    base = MissionConfig(**{**EXPERIMENT_DEFAULTS, "steps": args.steps})
    configs = {h: ExperimentConfig(mission=replace(base, hyper=h), trials=args.trials)
               for h in ("fixed", "learned")}
    print(f"the default experiment ({', '.join(configs['fixed'].planners)}), {args.trials} "
          f"trials of {args.steps} steps, 2 workers; load average {os.getloadavg()[0]:.2f}")
    walls: dict[str, list[float]] = {"fixed": [], "learned": []}
    executor = LocalExecutor(workers=2)
    with executor:
        executor.warm_up(configs["learned"])
        for r in range(args.rounds):
            for hyper in (("fixed", "learned") if r % 2 == 0 else ("learned", "fixed")):
                t0 = time.perf_counter()
                execute(RunPlan.single(configs[hyper]), RunOptions(retries=0), None,
                        progress=False, executor=executor)
                walls[hyper].append(time.perf_counter() - t0)
                print(f"round {r + 1}: hyper {hyper:7s} {walls[hyper][-1]:7.1f} s")
    fixed, learned = (statistics.median(walls[h]) for h in ("fixed", "learned"))
    scale = 50 / args.trials
    print(f"median wall: fixed {fixed:.1f} s, learned {learned:.1f} s, ratio learned / "
          f"fixed {learned / fixed:.2f}; at 50 trials about {fixed * scale:.0f} s and "
          f"{learned * scale:.0f} s")


if __name__ == "__main__":
    main()
