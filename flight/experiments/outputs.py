"""An experiment's files, written atomically (flight.output.durable) once every run is done;
every column and key is in docs/formats.md.

- trials.csv: one row per planner, trial and step: the pose after the step, its reward and
  the accumulated reward;
- trial_metrics.csv: one row per planner and trial: its final RMSE, WRMSE, MNLL, the
  prior's RMSE, the final accumulated reward, whether it sampled both pits, its status and
  the readings its defence rejected (a twin trial's; flight.experiments.trial);
- summary.json (flight.experiments.stats); table1.md: Table I with our numbers beside the
  paper's; accumulated_reward.png: Figure accRewExp, the mean accumulated reward per step
  with 95 % bands;
- for a sweep, at the top: sweep.md, sweep.csv and sweep.json, one row per cell and planner.
"""

from __future__ import annotations

import csv
import io
import math
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from flight.experiments.config import ExperimentConfig, SweepSpec
from flight.experiments.stats import METRICS, summarise
from flight.experiments.trial import TrialResult
from flight.mission.defence import REASONS
from flight.output.durable import write_atomic, write_json

# Table I of the paper (RMSE, WRMSE, MNLL), in the paper's own (unstated) height units.
PAPER_TABLE1: dict[str, tuple[float, float, float]] = {
    "random": (28.4, 24.3, 7.64),
    "sbo": (18.5, 15.7, 0.329),
    "myopic": (8.34, 7.08, -1.16),
    "bopomdp": (7.92, 6.7, 0.623),
}
DISPLAY_NAMES = {"random": "Random", "explorer": "Myopic explorer", "sbo": "SBO",
                 "myopic": "Myopic", "bopomdp": "BO-POMDP", "exhaustive": "Exhaustive"}
TRIAL_COLUMNS = ("planner", "trial", "step", "x", "y", "heading", "reward",
                 "accumulated_reward")
TRIAL_METRIC_COLUMNS = ("planner", "trial", "steps", "rmse", "wrmse", "mnll", "prior_rmse",
                        "flat_rmse", "accumulated_reward", "both_pits", "band_fraction",
                        "status", *(f"rejected_{r}" for r in REASONS))
SWEEP_METRICS = ("rmse", "wrmse", "mnll", "accumulated_reward")


def display_name(planner: str) -> str:
    return DISPLAY_NAMES.get(planner, planner)


def _plain(value: float) -> str:
    """At least three significant digits, never in exponent form: 0.167, 177, 1234."""
    if value == 0 or not math.isfinite(value):
        return f"{value:g}"
    return f"{value:.{max(0, 2 - math.floor(math.log10(abs(value))))}f}"


def format_interval(entry: dict[str, Any]) -> str:
    """"mean ± half-width" of a {"mean", "ci95": [lo, hi]} entry: the half-width to two
    significant digits and the mean to the same decimal place, never in exponent form:
    0.167 ± 0.013, 0.24 ± 0.12, 177 ± 200. The mean alone without an interval (one trial);
    "—" for no mean (every trial failed)."""
    mean = entry["mean"]
    lo, hi = entry["ci95"]
    if mean is None:
        return "—"
    if lo is None or hi is None:
        return _plain(mean)
    half = (hi - lo) / 2
    if half <= 0 or not math.isfinite(half):
        return f"{_plain(mean)} ± 0"
    decimals = 1 - math.floor(math.log10(half))  # two significant digits of the half-width
    if decimals > 0:
        return f"{mean:.{decimals}f} ± {half:.{decimals}f}"
    return f"{mean:.0f} ± {round(half, decimals):.0f}"


def _csv(rows: Iterable[Sequence[Any]], header: Sequence[str]) -> str:
    buf = io.StringIO(newline="")
    w = csv.writer(buf)
    w.writerow(header)
    w.writerows(rows)
    return buf.getvalue()


def trials_csv(results: Sequence[TrialResult]) -> str:
    """trials.csv (TRIAL_COLUMNS; metres, radians)."""
    rows = []
    for r in results:
        for step in range(len(r.rewards)):
            x, y, heading = r.path[step + 1]
            rows.append([r.planner, r.trial, step + 1, repr(float(x)), repr(float(y)),
                         repr(float(heading)), repr(float(r.rewards[step])),
                         repr(float(r.accumulated[step]))])
    return _csv(rows, TRIAL_COLUMNS)


def trial_metrics_csv(results: Sequence[TrialResult]) -> str:
    """trial_metrics.csv (TRIAL_METRIC_COLUMNS; metres, nats; both_pits 0/1, empty when the
    terrain has no pits to find; rejected_* empty for a trial flown without the defence)."""
    rows = [[r.planner, r.trial, len(r.rewards), repr(r.metrics["rmse"]),
             repr(r.metrics["wrmse"]), repr(r.metrics["mnll"]), repr(r.metrics["prior_rmse"]),
             repr(r.metrics.get("flat_rmse", float("nan"))),
             repr(float(r.accumulated[-1])) if len(r.accumulated) else "",
             "" if r.both_pits is None else int(r.both_pits),
             "" if r.band_fraction is None else repr(r.band_fraction), r.status,
             *(("",) * len(REASONS) if r.rejected is None
               else (r.rejected.get(k, 0) for k in REASONS))] for r in results]
    return _csv(rows, TRIAL_METRIC_COLUMNS)


def table1_markdown(summary: dict[str, Any]) -> str:
    """Table I's layout, our mean ± 95 % half-width beside the paper's numbers."""
    cfg = summary["config"]
    lines = [
        "# Table I: reconstruction error for the second experiment",
        "",
        f"Ours: terrain {cfg['mission']['terrain']}, {cfg['trials']} trials, "
        f"{cfg['mission']['steps']} steps, kappa = {cfg['mission']['kappa']}; RMSE and WRMSE "
        "in metres, MNLL in nats, mean ± 95 % half-width. The paper's terrain and units are "
        "not ours, so compare the ranking, not the values.",
        "",
        "| Algorithm | RMSE | WRMSE | MNLL | paper RMSE | paper WRMSE | paper MNLL |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, entry in summary["planners"].items():
        paper = PAPER_TABLE1.get(name)
        theirs = [f"{v:g}" for v in paper] if paper else ["—"] * 3
        ours = [format_interval(entry[m]) for m in METRICS]
        lines.append(f"| {display_name(name)} | " + " | ".join(ours + theirs) + " |")
    return "\n".join(lines) + "\n"


def plot_accumulated_reward(path: Path, config: ExperimentConfig,
                            results: Sequence[TrialResult]) -> None:
    """Figure accRewExp: mean accumulated reward per step with 95 % t-bands."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from scipy import stats

    fig, ax = plt.subplots(figsize=(6, 4))
    for name in config.planners:
        runs = [r for r in results if r.planner == name]
        longest = max((len(r.accumulated) for r in runs), default=0)
        if longest == 0:  # every trial of this planner failed
            continue
        # A trial that landed early (failed safe) gains nothing more: its curve stays at its
        # final accumulated reward, the one the tables give it.
        acc = np.array([np.concatenate([r.accumulated, np.full(longest - len(r.accumulated),
                                                               r.final_reward)])
                        for r in runs])
        steps = np.arange(1, acc.shape[1] + 1)
        mean = acc.mean(axis=0)
        ax.plot(steps, mean, label=display_name(name))
        if acc.shape[0] >= 2:
            half = (stats.t.ppf(0.975, acc.shape[0] - 1) * acc.std(axis=0, ddof=1)
                    / np.sqrt(acc.shape[0]))
            ax.fill_between(steps, mean - half, mean + half, alpha=0.2)
    ax.set_xlabel("step")
    ax.set_ylabel("accumulated reward (Eq. traj_val_belief)")
    ax.set_title(f"Accumulated reward, {config.mission.terrain}, {config.trials} trials")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_cell(folder: Path, config: ExperimentConfig, results: Sequence[TrialResult],
               failures: Sequence[dict[str, Any]], wall_time_s: float, workers: int,
               executor: str) -> dict[str, Any]:
    """One experiment's files into `folder` (atomically); returns its summary."""
    folder.mkdir(parents=True, exist_ok=True)
    summary = summarise(config, results, wall_time_s, workers=workers, executor=executor,
                        failures=failures)
    write_atomic(folder / "trials.csv", trials_csv(results))
    write_atomic(folder / "trial_metrics.csv", trial_metrics_csv(results))
    write_json(folder / "summary.json", summary)
    write_atomic(folder / "table1.md", table1_markdown(summary))
    tmp = folder / ".accumulated_reward.tmp.png"
    try:
        plot_accumulated_reward(tmp, config, results)
    except BaseException:  # a full disk, say: no half picture left behind
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, folder / "accumulated_reward.png")
    return summary


def sweep_rows(cells, summaries: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (cell, planner) of the Cells `cells`: the cell's axes and each metric's
    mean and 95 % CI."""
    rows = []
    for cell in cells:
        m = cell.config.mission
        for planner, entry in summaries[cell.name]["planners"].items():
            size = m.terrain_size
            row: dict[str, Any] = {"cell": cell.name, "terrain": m.terrain,
                                   "terrain_size": None if size is None
                                   else f"{size[0]:g}x{size[1]:g}",
                                   "terrain_scale": m.terrain_scale, "kappa": m.kappa,
                                   "depth": m.depth, "sigma": m.sigma, "hyper": m.hyper,
                                   "planner": planner, "trials": entry["trials"],
                                   "failed": entry["failed"]}
            for metric in SWEEP_METRICS:
                lo, hi = entry[metric]["ci95"]
                row[f"{metric}_mean"] = entry[metric]["mean"]
                row[f"{metric}_ci95_lo"], row[f"{metric}_ci95_hi"] = lo, hi
            rows.append(row)
    return rows


def sweep_markdown(rows: Iterable[dict[str, Any]], spec: SweepSpec) -> str:
    """sweep.md: the combined table, mean ± 95 % half-width per cell and planner."""
    lines = ["# Sweep: planners over terrains x sizes x amplitudes x kappas x depths x sigma "
             "readings x hyper-parameters", "",
             f"{spec.trials} trials per planner and cell, {spec.steps} steps, seed {spec.seed};"
             " RMSE and WRMSE in metres, MNLL in nats, accumulated reward of Eq. "
             "traj_val_belief; mean ± 95 % half-width.", "",
             "| terrain | size | amplitude | kappa | depth | sigma | hyper | planner | trials | "
             "RMSE | WRMSE | MNLL | accumulated reward |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        cells = [format_interval({"mean": r[f"{metric}_mean"],
                                  "ci95": [r[f"{metric}_ci95_lo"], r[f"{metric}_ci95_hi"]]})
                 for metric in SWEEP_METRICS]
        trials = f"{r['trials']}" + (f" ({r['failed']} failed)" if r["failed"] else "")
        lines.append(f"| {r['terrain']} | {r['terrain_size'] or 'default'} | "
                     f"{r['terrain_scale']:g} | {r['kappa']:g} | {r['depth']} | {r['sigma']} | "
                     f"{r['hyper']} | {display_name(r['planner'])} | {trials} | "
                     + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def interval_verdict(entry: dict[str, Any]) -> str:
    """"worse", "better" or "" for a paired difference of a lower-is-better metric: whether
    its 95 % interval lies wholly above or below 0."""
    lo, hi = entry["ci95"]
    if lo is not None and lo > 0:
        return "worse"
    if hi is not None and hi < 0:
        return "better"
    return ""


def format_difference(entry: dict[str, Any]) -> str:
    """A paired difference "mean ± half-width", with its verdict where its 95 % interval
    excludes 0."""
    verdict = interval_verdict(entry)
    return format_interval(entry) + (f" ({verdict})" if verdict else "")


def versus_markdown(cells: dict[str, dict[str, Any]]) -> str:
    """BO-POMDP minus each other planner, per cell: RMSE, WRMSE and MNLL paired over the
    same start poses (summary.json's `paired`), mean ± 95 % half-width; "" when no cell
    ran BO-POMDP beside another planner."""
    if not any(doc.get("paired") for doc in cells.values()):
        return ""
    lines = ["## BO-POMDP minus each baseline, paired over the same start poses", "",
             "Negative is better for BO-POMDP; (better) or (worse) where the 95 % interval "
             "excludes 0.", "",
             "| cell | baseline | trials | RMSE | WRMSE | MNLL |",
             "| --- | --- | --- | --- | --- | --- |"]
    for name, doc in cells.items():
        for key, entry in doc.get("paired", {}).items():
            other = key.removeprefix("bopomdp_vs_")
            diffs = [format_difference(entry[f"{m}_diff"]) for m in ("rmse", "wrmse", "mnll")]
            lines.append(f"| {name} | {display_name(other)} | {entry['n']} | "
                         + " | ".join(diffs) + " |")
    return "\n".join(lines) + "\n"


def sweep_csv(rows: Sequence[dict[str, Any]]) -> str:
    """sweep.csv: the rows' keys as columns (floats with repr, None as empty)."""
    buf = io.StringIO(newline="")
    w = csv.writer(buf)
    if rows:
        w.writerow(list(rows[0]))
    for r in rows:
        w.writerow(["" if v is None else repr(v) if isinstance(v, float) else v
                    for v in r.values()])
    return buf.getvalue()


def write_sweep(out: Path, rows: list[dict[str, Any]], doc: dict[str, Any],
                spec: SweepSpec) -> None:
    """sweep.json (`doc`), sweep.csv and sweep.md at the top of a sweep's folder."""
    write_json(out / "sweep.json", doc)
    write_atomic(out / "sweep.csv", sweep_csv(rows))
    versus = versus_markdown(doc["claims"])
    write_atomic(out / "sweep.md", sweep_markdown(rows, spec) + ("\n" + versus if versus
                                                                 else ""))
