"""`bopomdp compare`: one planner of one experiment run against a planner of the same run or
of another, trial by trial.

Trial i of every run with the same seed starts every planner from the same pose
(flight/mission/streams.py), so two runs' trials pair by index even when the planners were
given other settings (the continuous tree at fewer iterations than the discrete one, for
equal planning time; another kappa; the learned belief against the fixed one). Pairs are
what make a small difference visible: the spread between start poses cancels.

What must agree, else the comparison is refused in one line naming the keys: the flights
the trials make (terrain and its file's SHA-256, area, amplitude, steps, seed, start,
altitude, action length, the sensor, the evaluation grid, the link) and the start poses,
checked on the recorded paths. What may differ is listed with both values. Where the
reward's own definition differs (kappa, the sigma reading, the units, the reward points),
accumulated rewards measure different things: that row is left out and says why.

A run folder is an experiment's, or one cell of a sweep (`SWEEP/CELL`: the cell's folder
in the sweep's). The folders are only read: a run still writing its results can be
compared, over the trials it has finished.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from flight.config import ConfigError
from flight.experiments.config import ExperimentConfig
from flight.experiments.plan import CONFIG_FILE, RunPlan
from flight.experiments.results import RESULTS_FILE, from_record, read_results
from flight.experiments.stats import paired_comparison
from flight.experiments.trial import TrialResult

# Mission keys that make the trials' flights (the ground, the sensor, the scoring grid):
# runs that differ in one fly other trials, which do not pair.
FLIGHT_KEYS = ("terrain", "terrain_size", "terrain_scale", "steps", "seed", "start",
               "altitude", "action_length", "samples_per_action", "range_rate_hz",
               "noise_std", "speed", "margin", "grid")
# Mission keys that define Eq. traj_val_belief's units: rewards under different ones are
# not comparable (the maps still are).
REWARD_KEYS = ("kappa", "sigma", "reward_units", "reward_points")
# Rows of the table: summary.json's paired keys, their labels and units.
ROWS = (("accumulated_reward", "accumulated reward", ""), ("rmse", "RMSE", "m"),
        ("wrmse", "WRMSE", "m"), ("mnll", "MNLL", "nats"))


@dataclass(frozen=True)
class Side:
    """One planner of one run: where, its experiment and its finished trials."""

    folder: Path
    planner: str
    config: ExperimentConfig
    terrain_files: dict[str, str]
    results: list[TrialResult]

    def settings(self) -> dict[str, Any]:
        """Every setting that made its trials, planner's included, as config.json holds them."""
        return {**self.config.record()["mission"], "link": self.config.link}


def _read_config(folder: Path) -> dict[str, Any]:
    try:
        doc = json.loads((folder / CONFIG_FILE).read_text())
    except FileNotFoundError:
        raise ConfigError(f"{folder} is not an experiment's run folder (no {CONFIG_FILE})") \
            from None
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{folder / CONFIG_FILE} is unreadable: "
                          f"{getattr(exc, 'strerror', None) or exc}") from None
    return doc  # RunPlan.from_record checks that it is one


def _experiment(folder: Path) -> tuple[Path, str, ExperimentConfig, dict[str, str]]:
    """(the folder holding the results log, the cell's name, its experiment, the terrain
    files' digests) of an experiment's folder or a sweep cell's."""
    if not folder.is_dir():
        raise ConfigError(f"{folder} is not a folder")
    if (folder / CONFIG_FILE).is_file():
        doc = _read_config(folder)
        plan = RunPlan.from_record(doc, str(folder / CONFIG_FILE))
        if plan.sweep is not None:
            raise ConfigError(f"{folder} is a sweep: name one of its cells, e.g. "
                              f"{folder / plan.cells[0].name}")
        root, cell = folder, ""
    elif (folder.parent / CONFIG_FILE).is_file():  # a sweep's cell?
        root, cell = folder.parent, folder.name
        doc = _read_config(root)
        plan = RunPlan.from_record(doc, str(root / CONFIG_FILE))
        if not any(c.name == cell for c in plan.cells):
            raise ConfigError(f"{folder} is not an experiment's run folder nor a cell of "
                              f"the run in {root}")
    else:
        raise ConfigError(f"{folder} is not an experiment's run folder (no {CONFIG_FILE})")
    config = next(c.config for c in plan.cells if c.name == cell)
    files = doc.get("terrain_files")
    return root, cell, config, files if isinstance(files, dict) else {}


def load_side(folder: str | Path, planner: str) -> Side:
    """`planner`'s finished trials in the run (or sweep cell) at `folder`; ConfigError in
    one line when there are none."""
    folder = Path(folder)
    root, cell, config, files = _experiment(folder)
    if planner not in config.planners:
        raise ConfigError(f"{folder} has no planner {planner!r}: it ran "
                          f"{', '.join(config.planners)}")
    log = root / RESULTS_FILE
    finished = read_results(log) if log.is_file() else {}
    results = sorted((from_record(rec) for (c, name, _), rec in finished.items()
                      if c == cell and name == planner and "error" not in rec),
                     key=lambda r: r.trial)
    if not results:
        raise ConfigError(f"{folder} has no finished {planner} trial yet")
    return Side(folder, planner, config, files, results)


def _differing(a: dict[str, Any], b: dict[str, Any], keys) -> dict[str, list]:
    return {k: [a.get(k), b.get(k)] for k in keys if a.get(k) != b.get(k)}


def compare(a: Side, b: Side) -> dict[str, Any]:
    """The comparison of `a` minus `b` (module docstring); ConfigError when they do not
    pair."""
    sa, sb = a.settings(), b.settings()
    refused = _differing(sa, sb, (*FLIGHT_KEYS, "link"))
    if refused:
        raise ConfigError("the runs fly other trials, which do not pair: "
                          + "; ".join(f"{k} {x!r} against {y!r}"
                                      for k, (x, y) in refused.items()))
    terrain = sa["terrain"]
    if a.terrain_files.get(terrain) != b.terrain_files.get(terrain):
        raise ConfigError(f"the runs fly other trials, which do not pair: the terrain file "
                          f"{terrain} changed between them (its SHA-256 differs)")
    starts = {r.trial: r.path[0] for r in b.results}
    for r in a.results:
        if r.trial in starts and not np.array_equal(r.path[0], starts[r.trial]):
            raise ConfigError(f"the runs fly other trials, which do not pair: trial "
                              f"{r.trial} starts at another pose")
    shared = sorted(set(starts) & {r.trial for r in a.results})
    if not shared:
        raise ConfigError("the runs have no finished trial in common")
    paired = paired_comparison(a.results, b.results)
    reward_differs = _differing(sa, sb, REWARD_KEYS)
    if reward_differs:
        paired["accumulated_reward_diff"] = None
    planner_keys = sorted(k for k in set(sa) | set(sb)
                          if k not in (*FLIGHT_KEYS, *REWARD_KEYS, "planner"))
    return {
        "a": {"run": str(a.folder), "planner": a.planner, "trials": len(a.results)},
        "b": {"run": str(b.folder), "planner": b.planner, "trials": len(b.results)},
        "differ": {**_differing(sa, sb, planner_keys), **reward_differs},
        "reward_not_comparable": sorted(reward_differs),
        "median_planning_time_s": {
            "a": float(np.median(np.concatenate([r.planning_time_s for r in a.results]))),
            "b": float(np.median(np.concatenate([r.planning_time_s for r in b.results])))},
        "paired": paired,
    }


def _number(x: float | None, digits: str) -> str:
    return "-" if x is None or not math.isfinite(x) else format(x, digits)


def format_table(doc: dict[str, Any]) -> str:
    """The comparison as lines for a terminal: the sides, what differs, one aligned row a
    metric (metres to 0.1 mm, nats to 0.001, rewards to 4 significant digits)."""
    a, b, paired = doc["a"], doc["b"], doc["paired"]
    lines = [f"A: {a['planner']} in {a['run']} ({a['trials']} trials)",
             f"B: {b['planner']} in {b['run']} ({b['trials']} trials)"]
    lines += [f"   {key}: {x!r} in A, {y!r} in B" for key, (x, y) in doc["differ"].items()]
    if not doc["differ"]:
        lines.append("   the same settings")
    t = doc["median_planning_time_s"]
    lines.append(f"{paired['n']} paired trials; median planning time per step "
                 f"{t['a']:.3g} s (A) and {t['b']:.3g} s (B)")
    table = [("A minus B", "mean", "95 % interval", "Wilcoxon p", "higher / lower")]
    for key, label, unit in ROWS:
        name = f"{label}, {unit}" if unit else label
        entry = paired.get(f"{key}_diff")
        if entry is None:
            table.append((name, "not comparable: "
                          + ", ".join(doc["reward_not_comparable"]) + " differ", "", "", ""))
            continue
        digits = {"m": "+.4f", "nats": "+.3f"}.get(unit, "+.4g")
        lo, hi = entry["ci95"]
        table.append((name, _number(entry["mean"], digits),
                      f"[{_number(lo, digits)}, {_number(hi, digits)}]",
                      _number(entry["wilcoxon_p"], ".3g"),
                      f"{entry['positive']} / {entry['negative']}"))
    widths = [max(len(row[c]) for row in table if row[2] or c == 0) for c in range(5)]
    for row in table:
        if not row[2] and row is not table[0]:  # the not-comparable row: one long cell
            lines.append(f"  {row[0]:<{widths[0]}}  {row[1]}")
            continue
        lines.append("  " + "  ".join(cell.ljust(w) if c == 0 else cell.rjust(w)
                                      for c, (cell, w) in enumerate(zip(row, widths,
                                                                        strict=True)))
                     .rstrip())
    return "\n".join(lines)


def run(args) -> int:
    """`bopomdp compare RUN_A PLANNER_A RUN_B PLANNER_B [--json]`."""
    doc = compare(load_side(args.run_a, args.planner_a), load_side(args.run_b, args.planner_b))
    print(json.dumps(doc, indent=1) if args.json else format_table(doc))
    return 0
