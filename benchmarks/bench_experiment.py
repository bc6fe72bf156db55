"""Experiment throughput: trials per second on the local process pool and on a local Ray,
each with 1 and with 2 workers, in one run.

Run: .venv/bin/python benchmarks/bench_experiment.py [--trials 16] [--steps 25]
     [--iterations 150] [--repeat 2]
Each run is one BO-POMDP trial on two_pits (MCTS depth 3; ~1 s a trial with the defaults,
so per-task overheads do not dominate). For each executor and worker count it prints the
best wall time of `--repeat` runs (the least disturbed by other load on the machine; the
1-minute load average is printed too), trials per second, the CPU seconds the workers
spent (from /proc/PID/stat) and the cores they got (CPU / wall: 2.0 means two whole cores,
less means something else on the machine took them), and the 2-worker / 1-worker speed-up.
Target (issue 7): 2 workers at least 1.7x one worker.

Start-up is excluded from the timed part: Ray is started once (ray.init(num_cpus=2),
several seconds) before any timing, and every executor is warmed up first (its worker
processes started, the experiment code imported and the terrain built by a one-step
trial), so the timings are the trials plus the scheduling and result transfer of each
executor. The four runs must give identical
results (checked).
"""

from __future__ import annotations

import argparse
import logging
import os
import time
from pathlib import Path

for _k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_k, "1")  # one BLAS thread, as in every worker

from flight.executors import THREAD_ENV, LocalExecutor, RayExecutor, RunOptions  # noqa: E402
from flight.experiment import ExperimentConfig  # noqa: E402
from flight.mission import MissionConfig  # noqa: E402
from flight.sweep import RunPlan, execute  # noqa: E402


def cpu_seconds(pids: list[int]) -> float:
    """User + system CPU time of the processes `pids`, seconds (Linux /proc)."""
    total = 0
    for pid in pids:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        total += int(fields[11]) + int(fields[12])  # utime, stime (stat fields 14, 15)
    return total / os.sysconf("SC_CLK_TCK")


def timed(plan: RunPlan, executor, pids: list[int]) -> tuple[float, float, dict]:
    """(wall s, worker CPU s, records) of every job of `plan` on an entered, warmed-up
    executor whose workers are `pids`."""
    c0, t0 = cpu_seconds(pids), time.perf_counter()
    records, _ = execute(plan, RunOptions(retries=0), None, progress=False, executor=executor)
    return time.perf_counter() - t0, cpu_seconds(pids) - c0, records


def deterministic(records: dict) -> dict:
    return {k: {f: v for f, v in r.items() if f != "planning_time_s"}
            for k, r in records.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=16)
    ap.add_argument("--steps", type=int, default=25)
    ap.add_argument("--iterations", type=int, default=150)
    ap.add_argument("--repeat", type=int, default=2)
    args = ap.parse_args()
    config = ExperimentConfig(
        mission=MissionConfig(terrain="two_pits", steps=args.steps, kappa=5.0,
                              iterations=args.iterations, seed=0),
        planners=("bopomdp",), trials=args.trials)
    plan = RunPlan.single(config)
    print(f"{args.trials} BO-POMDP trials of {args.steps} steps, {args.iterations} MCTS "
          f"iterations, two_pits; os.cpu_count() = {os.cpu_count()}, best of {args.repeat}; "
          f"load average {os.getloadavg()[0]:.2f}")

    import ray

    ray.init(num_cpus=2, include_dashboard=False, logging_level=logging.WARNING,
             log_to_driver=False, runtime_env={"env_vars": dict(THREAD_ENV)})
    rates: dict[str, dict[int, float]] = {}
    reference = None
    try:
        for name, make in (("local pool", LocalExecutor), ("local Ray", RayExecutor)):
            rates[name] = {}
            for workers in (1, 2):
                executor = make(workers=workers)
                runs = []
                with executor:
                    pids = executor.warm_up(config)  # start-up excluded from the timing
                    assert len(pids) == workers, f"{name}: warmed {len(pids)} workers"
                    for _ in range(args.repeat):
                        wall, cpu, records = timed(plan, executor, pids)
                        runs.append((wall, cpu))
                        if reference is None:
                            reference = deterministic(records)
                        assert deterministic(records) == reference, f"{name}: other results"
                wall, cpu = min(runs)
                rates[name][workers] = args.trials / wall
                print(f"{name:>10}, {workers} worker{'s' if workers > 1 else ' '}: "
                      f"{wall:6.2f} s, {rates[name][workers]:5.2f} trials/s, worker CPU "
                      f"{cpu:6.2f} s, {cpu / wall:4.2f} cores")
    finally:
        ray.shutdown()
    for name, r in rates.items():
        ratio = r[2] / r[1]
        print(f"{name:>10}: 2 workers / 1 worker = {ratio:.2f}x "
              f"({'meets' if ratio >= 1.7 else 'misses'} the 1.7x target)")
    both = rates["local Ray"][2] / rates["local pool"][2]
    print(f"local Ray / local pool at 2 workers: {both:.2f}; load average "
          f"{os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
