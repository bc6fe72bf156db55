"""Paired comparison of one planner in one `bopomdp experiment` run against another planner
in another run: for planners given different settings (the continuous BO-POMDP at fewer
MCTS iterations than the discrete one, for equal planning time per step).

Run: .venv/bin/python benchmarks/paired_runs.py RUN_A PLANNER_A RUN_B PLANNER_B
Trials pair by index: trial i starts every planner of every run with the same seed from
the same pose (flight/mission/streams.py), which this checks on the recorded paths. Prints
the median planning time per step of each and the summary.json `paired` entry of A minus
B (flight.experiments.stats.paired_comparison: accumulated reward, RMSE, WRMSE, MNLL
differences with 95 % intervals, sign and Wilcoxon p-values) as JSON.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from flight.experiments.results import RESULTS_FILE, ResultsLog, from_record
from flight.experiments.stats import paired_comparison

# Settings that must agree for trials to pair (iterations may differ: that is the point).
SHARED = ("seed", "terrain", "terrain_size", "terrain_scale", "steps", "kappa", "depth",
          "hyper", "sigma", "reward_units")


def load(run: Path, planner: str):
    if not (run / RESULTS_FILE).is_file():  # ResultsLog would create it: read only
        raise SystemExit(f"paired_runs: error: {run} holds no experiment results")
    log = ResultsLog(run / RESULTS_FILE)
    log.close()
    results = [from_record(rec) for (_, name, _), rec in sorted(log.finished.items())
               if name == planner and "error" not in rec]
    if not results:
        raise SystemExit(f"paired_runs: error: no finished {planner} trials in {run}")
    mission = json.loads((run / "config.json").read_text())["experiment"]["mission"]
    return results, mission


def _settings(mission: dict) -> str:
    """The settings that may differ between paired runs (earlier runs flew 60 degrees)."""
    seeds = mission.get("discrete_turn_deg")
    k = mission.get("widen_k", 0.5)  # absent in earlier runs, which widened at 0.5
    q = mission.get("widen_batch", 1)  # absent in earlier runs, one proposal at a time
    return (f"{mission.get('iterations')} iterations, widest turn "
            f"{mission.get('max_turn_deg', 60.0):g} degrees"
            + ("" if seeds is None else f", discrete set to {seeds:g}")
            + ("" if k == 0.5 else f", widen_k {k:g}")
            + ("" if q == 1 else f", widen_batch {q}"))


def main(argv: list[str]) -> None:
    if len(argv) != 4:
        raise SystemExit("usage: paired_runs.py RUN_A PLANNER_A RUN_B PLANNER_B")
    (a, ma), (b, mb) = load(Path(argv[0]), argv[1]), load(Path(argv[2]), argv[3])
    differ = [k for k in SHARED if ma.get(k) != mb.get(k)]
    if differ:
        raise SystemExit(f"paired_runs: error: the runs differ in {', '.join(differ)}")
    starts = {r.trial: r.path[0] for r in b}
    for r in a:
        if r.trial in starts and not np.array_equal(r.path[0], starts[r.trial]):
            raise SystemExit(f"paired_runs: error: trial {r.trial} starts differently")
    out = {"a": f"{argv[1]} ({_settings(ma)})", "b": f"{argv[3]} ({_settings(mb)})",
           "median_planning_time_s": {
               "a": float(np.median(np.concatenate([r.planning_time_s for r in a]))),
               "b": float(np.median(np.concatenate([r.planning_time_s for r in b])))},
           "paired": paired_comparison(a, b)}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main(sys.argv[1:])
