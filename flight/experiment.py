"""The paper's simulated comparisons, run on the kinematic link (section "Simulated
experiments").

`bopomdp experiment` runs every (planner, trial) of the second experiment (Figure
twoPitsTerrain: two pits, 50 steps, 50 trials, kappa = 5) on a local process pool (or, with
`--executor ray [--address auto|ray://HOST:PORT]`, one Ray task per run; flight.executors)
and writes, into the output folder:

- trials.csv: one row per planner, trial and step (pose after the step, reward, accumulated
  reward) with that trial's final RMSE, WRMSE, MNLL repeated on each row;
- summary.json: per planner mean and 95 % t-interval of RMSE, WRMSE, MNLL and final
  accumulated reward, the share of trials that sampled both pits, a paired BO-POMDP vs
  myopic comparison over the same start poses, the runs that failed (after `--retries`)
  with their errors, the wall time, workers, executor and the config;
- table1.md: Table I with our numbers beside the paper's;
- accumulated_reward.png: Figure accRewExp, mean accumulated reward per step with 95 % bands.

The run is crash-safe: config.json records the experiment and results/trials.jsonl gets
one line per finished run as it finishes, so `--resume DIR` continues an interrupted run
to the same files. `--sweep sweep.toml` runs a grid of experiments, one sub-folder each,
with a combined sweep.md / sweep.csv / sweep.json (flight.sweep).

`--figure behaviour` instead draws Figure compTraj: the myopic explorer's and the myopic
planner's paths over the diagonal terrain, 35 steps each, into behaviour.png.

Reproducibility: trial i starts from a pose drawn from a stream seeded by (seed, trial)
only, the same for every planner; each (planner, trial) gets its planner and sensor streams
from SeedSequence([seed, trial, planner_index]) (flight.mission.mission_streams). Every run
is done in a worker process with single-threaded BLAS, so the files are the same whatever
the number of workers or the executor (except summary.json's wall_time_s, workers and
executor).
"""

from __future__ import annotations

import argparse
import csv
import functools
import math
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np

from flight.executors import EXECUTORS, RunOptions
from flight.kinematic import KinematicLink
from flight.mission import (
    ConfigError,
    MissionConfig,
    build_planner,
    load_toml,
    mission_streams,
    planner_index,
    run_mission,
    terrain_stream,
)
from twin.models.terrain_gen import Terrain, make_terrain

# Table I of the paper (RMSE, WRMSE, MNLL), in the paper's own (unstated) height units.
PAPER_TABLE1: dict[str, tuple[float, float, float]] = {
    "random": (28.4, 24.3, 7.64),
    "sbo": (18.5, 15.7, 0.329),
    "myopic": (8.34, 7.08, -1.16),
    "bopomdp": (7.92, 6.7, 0.623),
}
DISPLAY_NAMES = {"random": "Random", "explorer": "Myopic explorer", "sbo": "SBO",
                 "myopic": "Myopic", "bopomdp": "BO-POMDP"}
DEFAULT_PLANNERS = ("random", "sbo", "myopic", "bopomdp")
# The experiment's defaults where they differ from MissionConfig's (the paper's second
# experiment; Figure compTraj's first experiment for --figure behaviour).
EXPERIMENT_DEFAULTS = {"terrain": "two_pits", "steps": 50, "kappa": 5.0}
BEHAVIOUR_DEFAULTS = {"terrain": "diagonal", "steps": 35, "kappa": 5.0}
METRICS = ("rmse", "wrmse", "mnll")
TRIAL_COLUMNS = ("planner", "trial", "step", "x", "y", "heading", "reward",
                 "accumulated_reward", "rmse", "wrmse", "mnll", "both_pits")


@dataclass(frozen=True)
class ExperimentConfig:
    """Trials x planners of one experiment; validated when built.

    mission: the flight every trial makes (its `planner` field is replaced per run).
    planners: planner names, in output order.
    trials: trials per planner (> 0).
    workers: worker processes (> 0), or None for every core.
    pit_radius: a trial "sampled a pit" if some observation lies within this many metres of
        the pit's centre; None for a tenth of the terrain's smaller side (1 m on two_pits).
    """

    mission: MissionConfig = field(default_factory=lambda: MissionConfig(**EXPERIMENT_DEFAULTS))
    planners: tuple[str, ...] = DEFAULT_PLANNERS
    trials: int = 50
    workers: int | None = None
    pit_radius: float | None = None

    def __post_init__(self) -> None:
        planners = tuple(self.planners)
        if not planners:
            raise ConfigError("no planners given")
        for name in planners:
            planner_index(name)  # ConfigError naming an unknown planner
        if len(set(planners)) != len(planners):
            raise ConfigError(f"a planner is listed twice in {','.join(planners)}")
        object.__setattr__(self, "planners", planners)
        if isinstance(self.trials, bool) or not isinstance(self.trials, int) or self.trials < 1:
            raise ConfigError(f"trials must be a positive integer, got {self.trials!r}")
        if self.workers is not None and (isinstance(self.workers, bool)
                                         or not isinstance(self.workers, int)
                                         or self.workers < 1):
            raise ConfigError(f"workers must be a positive integer, got {self.workers!r}")
        if self.pit_radius is not None and not (math.isfinite(self.pit_radius)
                                                and self.pit_radius > 0):
            raise ConfigError(f"pit_radius must be a positive length, got {self.pit_radius!r}")

    @property
    def n_workers(self) -> int:
        return self.workers if self.workers is not None else (os.cpu_count() or 1)


@dataclass(frozen=True)
class TrialResult:
    """One (planner, trial) run.

    path: poses (x m, y m, heading rad), shape (steps + 1, 3). rewards, accumulated: per step
    (steps,). metrics: rmse, wrmse (m), mnll (nats), prior_rmse (m). both_pits: whether it
    sampled within pit_radius of every pit (None when the terrain has no pits to find).
    planning_time_s: per step (steps,), wall time, not written to the deterministic files.
    samples_xy: observation points, metres, (n, 2); None when read back from a run folder's
        results log (which does not store them).
    """

    planner: str
    trial: int
    path: np.ndarray
    rewards: np.ndarray
    accumulated: np.ndarray
    metrics: dict[str, float]
    both_pits: bool | None
    planning_time_s: np.ndarray
    samples_xy: np.ndarray | None


# --- terrain helpers ---------------------------------------------------------------------------
@functools.lru_cache(maxsize=8)
def _terrain(spec: str, size: tuple[float, float] | None, seed: int) -> Terrain:
    return make_terrain(spec, terrain_stream(seed), size)


def build_terrain(mission: MissionConfig) -> Terrain:
    """The mission's terrain, built from its own seeded stream (cached per process)."""
    return _terrain(mission.terrain, mission.terrain_size, mission.seed)


def pit_centres(terrain: Terrain, count: int = 2) -> np.ndarray:
    """Centres of the `count` deepest pits, metres, shape (k, 2), k <= count.

    A pit is a grid node that is the minimum of its neighbourhood (a fifth of the grid
    wide) and lies in the lower half of the height range. On terrain_gen.two_pits of size
    (sx, sy) this finds (-0.25 sx, +0.25 sy) and (+0.25 sx, -0.25 sy).
    """
    from scipy.ndimage import minimum_filter

    h = terrain.heights
    ny, nx = h.shape
    window = max(3, min(ny, nx) // 5)
    lowest = minimum_filter(h, size=window, mode="nearest")
    threshold = h.min() + 0.5 * (h.max() - h.min())
    rows, cols = np.nonzero((h == lowest) & (h <= threshold))
    order = np.argsort(h[rows, cols], kind="stable")
    xs, ys = terrain.node_xy()
    centres: list[np.ndarray] = []
    for k in order:  # keep one node per pit (flat bottoms give several equal minima)
        c = np.array([xs[cols[k]], ys[rows[k]]])
        if all(np.linalg.norm(c - other) > window * min(terrain.cell) for other in centres):
            centres.append(c)
        if len(centres) == count:
            break
    return np.array(centres).reshape(-1, 2)


def sampled_all_pits(samples_xy: np.ndarray, centres: np.ndarray, radius: float) -> bool:
    """Whether some sample (n, 2) lies within `radius` metres of every centre (k, 2)."""
    if len(samples_xy) == 0:
        return False
    d = np.linalg.norm(samples_xy[:, None, :] - centres[None, :, :], axis=2)
    return bool(np.all(np.any(d <= radius, axis=0)))


def _pit_radius(config: ExperimentConfig, terrain: Terrain) -> float:
    return config.pit_radius if config.pit_radius is not None else 0.1 * min(terrain.size)


# --- one run -----------------------------------------------------------------------------------
def run_trial(config: ExperimentConfig, planner: str, trial: int) -> TrialResult:
    """Fly one (planner, trial) on the kinematic link; a pure function of its arguments
    (apart from planning_time_s)."""
    from dataclasses import replace

    mission = replace(config.mission, planner=planner)
    terrain = build_terrain(mission)
    start_rng, planner_rng, sensor_rng = mission_streams(mission.seed, trial,
                                                         planner_index(planner))
    link = KinematicLink(terrain, mission.noise_std, sensor_rng, speed=mission.speed)
    result = run_mission(mission, link, build_planner(mission, planner_rng), terrain, start_rng)
    link.close()
    both = None
    if terrain.name == "two_pits":
        both = sampled_all_pits(result.samples_xy, pit_centres(terrain),
                                _pit_radius(config, terrain))
    return TrialResult(planner, trial, result.path, result.rewards, result.accumulated,
                       result.metrics, both, result.planning_time_s, result.samples_xy)


class TrialFailure(RuntimeError):
    """Some (planner, trial) still failed after its retries (run_trials only; run_experiment
    reports failures in summary.json instead)."""


def run_trials(config: ExperimentConfig, progress: bool = True,
               options: RunOptions | None = None) -> list[TrialResult]:
    """Every (planner, trial) on the executor `options` names (default: a local process pool
    of config.workers), nothing written; sorted by planner order then trial. TrialFailure
    if a run fails after its retries."""
    from flight.sweep import RunPlan, _from_record, execute

    options = options or RunOptions(workers=config.workers)
    plan = RunPlan.single(config)
    records, _ = execute(plan, options, None, progress)
    failed = [r for r in records.values() if "error" in r]
    if failed:
        raise TrialFailure(f"{failed[0]['planner']} trial {failed[0]['trial']} failed: "
                           f"{failed[0]['error']}")
    return [_from_record(records[j.key]) for j in plan.jobs()]


# --- statistics --------------------------------------------------------------------------------
def mean_ci95(values: Sequence[float]) -> dict[str, Any]:
    """{"mean": m, "ci95": [lo, hi]}: Student-t 95 % interval of the mean (None if n < 2)."""
    from scipy import stats

    x = np.asarray(values, dtype=float)
    m = float(np.mean(x))
    if len(x) < 2:
        return {"mean": m, "ci95": [None, None]}
    half = float(stats.t.ppf(0.975, len(x) - 1) * np.std(x, ddof=1) / np.sqrt(len(x)))
    return {"mean": m, "ci95": [m - half, m + half]}


def paired_comparison(a: Sequence[TrialResult], b: Sequence[TrialResult]) -> dict[str, Any]:
    """a minus b over the same trials (same start poses): final accumulated reward and RMSE
    differences with 95 % intervals, a two-sided sign test and Wilcoxon signed-rank test."""
    from scipy import stats

    by_trial = {r.trial: r for r in b}
    pairs = [(r, by_trial[r.trial]) for r in a if r.trial in by_trial]
    out: dict[str, Any] = {"n": len(pairs)}
    for key, get in (("accumulated_reward", lambda r: float(r.accumulated[-1])),
                     ("rmse", lambda r: r.metrics["rmse"])):
        d = np.array([get(x) - get(y) for x, y in pairs])
        entry = mean_ci95(d) if len(d) else {"mean": None, "ci95": [None, None]}
        positive, negative = int(np.sum(d > 0)), int(np.sum(d < 0))
        entry["positive"], entry["negative"] = positive, negative
        entry["sign_test_p"] = (float(stats.binomtest(positive, positive + negative).pvalue)
                                if positive + negative else None)
        try:
            entry["wilcoxon_p"] = float(stats.wilcoxon(d).pvalue) if len(d) >= 2 else None
        except ValueError:  # every difference zero
            entry["wilcoxon_p"] = None
        out[f"{key}_diff"] = entry
    return out


def _clean(value: Any) -> Any:
    """JSON-safe: NaN/inf -> None, numpy scalars -> Python, tuples -> lists."""
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if isinstance(value, (np.floating, float)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value


def _mean_ci95_or_none(values: Sequence[float]) -> dict[str, Any]:
    return mean_ci95(values) if len(values) else {"mean": None, "ci95": [None, None]}


def summarise(config: ExperimentConfig, results: Sequence[TrialResult],
              wall_time_s: float, workers: int | None = None, executor: str = "local",
              failures: Sequence[dict[str, Any]] = ()) -> dict[str, Any]:
    """The summary.json document (see the module docstring).

    results: the successful runs. failures: {"planner", "trial", "attempts", "error"} of
    the runs that failed after their retries. workers: concurrent runs (default
    config.n_workers). executor: "local" or "ray".
    """
    planners: dict[str, Any] = {}
    for name in config.planners:
        rs = [r for r in results if r.planner == name]
        entry = {m: _mean_ci95_or_none([r.metrics[m] for r in rs]) for m in METRICS}
        entry["accumulated_reward"] = _mean_ci95_or_none([r.accumulated[-1] for r in rs])
        pits = [r.both_pits for r in rs if r.both_pits is not None]
        entry["both_pits_share"] = float(np.mean(pits)) if pits else None
        entry["trials"] = len(rs)
        entry["failed"] = sum(1 for f in failures if f["planner"] == name)
        planners[name] = entry
    doc: dict[str, Any] = {"planners": planners}
    if "bopomdp" in config.planners and "myopic" in config.planners:
        doc["paired"] = {"bopomdp_vs_myopic": paired_comparison(
            [r for r in results if r.planner == "bopomdp"],
            [r for r in results if r.planner == "myopic"])}
    terrain = build_terrain(config.mission)
    if terrain.name == "two_pits":
        doc["pits"] = {"centres": pit_centres(terrain).tolist(),
                       "radius_m": _pit_radius(config, terrain)}
    doc["failures"] = [dict(f) for f in failures]
    doc["wall_time_s"] = wall_time_s
    doc["workers"] = workers if workers is not None else config.n_workers
    doc["executor"] = executor
    doc["config"] = {"mission": asdict(config.mission), "planners": list(config.planners),
                     "trials": config.trials, "pit_radius": config.pit_radius}
    return _clean(doc)


# --- outputs -----------------------------------------------------------------------------------
def write_trials_csv(path: Path | IO[str], results: Sequence[TrialResult]) -> None:
    """trials.csv (TRIAL_COLUMNS; metres, radians) into a file path or a text stream."""
    if not isinstance(path, (str, Path)):
        _write_trials(path, results)
        return
    with Path(path).open("w", newline="") as fh:
        _write_trials(fh, results)


def _write_trials(fh: IO[str], results: Sequence[TrialResult]) -> None:
    w = csv.writer(fh)
    w.writerow(TRIAL_COLUMNS)
    for r in results:
        both = "" if r.both_pits is None else int(r.both_pits)
        for step in range(len(r.rewards)):
            x, y, heading = r.path[step + 1]
            w.writerow([r.planner, r.trial, step + 1, repr(float(x)), repr(float(y)),
                        repr(float(heading)), repr(float(r.rewards[step])),
                        repr(float(r.accumulated[step])), repr(r.metrics["rmse"]),
                        repr(r.metrics["wrmse"]), repr(r.metrics["mnll"]), both])


def _fmt(entry: dict[str, Any]) -> str:
    lo, hi = entry["ci95"]
    if entry["mean"] is None:
        return "—"
    if lo is None:
        return f"{entry['mean']:.3g}"
    return f"{entry['mean']:.3g} ± {(hi - lo) / 2:.2g}"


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
        ours = [_fmt(entry[m]) for m in METRICS]
        lines.append(f"| {DISPLAY_NAMES.get(name, name)} | " + " | ".join(ours + theirs) + " |")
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
        acc = np.array([r.accumulated for r in results if r.planner == name])
        if acc.size == 0:  # every trial of this planner failed
            continue
        steps = np.arange(1, acc.shape[1] + 1)
        mean = acc.mean(axis=0)
        ax.plot(steps, mean, label=DISPLAY_NAMES.get(name, name))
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


def prepare_out_dir(out: str | Path) -> Path:
    """Create the output folder and check it is writable (OSError with a clear message)."""
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        raise OSError(f"cannot write to output folder {out}: {exc.strerror or exc}") from None
    return out


def run_experiment(config: ExperimentConfig, out: str | Path, progress: bool = True,
                   options: RunOptions | None = None, resume: bool = False) -> dict[str, Any]:
    """Run all trials (or, with resume, those `out` has no result for) on the executor
    `options` names (default: a local pool of config.workers), write trials.csv,
    summary.json, table1.md, accumulated_reward.png into `out`, and return the summary.

    `out` also gets config.json and results/trials.jsonl (flight.sweep); a fresh run
    refuses a folder that already holds one.
    """
    from flight.sweep import RunPlan, run_plan

    options = options or RunOptions(workers=config.workers)
    return run_plan(RunPlan.single(config), out, options, progress, resume)


def run_behaviour(mission: MissionConfig, out: str | Path, progress: bool = True
                  ) -> dict[str, TrialResult]:
    """Figure compTraj: the myopic explorer and the myopic planner from the same start pose
    (trial 0's) over the mission's terrain, side by side in behaviour.png."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    config = ExperimentConfig(mission=mission, planners=("explorer", "myopic"), trials=1,
                              workers=1)
    terrain = build_terrain(mission)
    out = prepare_out_dir(out)
    runs = {name: run_trial(config, name, 0) for name in config.planners}
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.6))
    x0, x1, y0, y1 = terrain.bounds
    for ax, (name, r) in zip(axes, runs.items(), strict=True):
        im = ax.imshow(terrain.heights, origin="lower", extent=(x0, x1, y0, y1), cmap="jet")
        ax.plot(r.path[:, 0], r.path[:, 1], "-", color="white", lw=1.5)
        ax.plot(r.samples_xy[:, 0], r.samples_xy[:, 1], ".", color="black", ms=2)
        ax.plot(*r.path[0, :2], "o", color="white", mec="black", ms=7, label="start")
        ax.set_title(f"{DISPLAY_NAMES[name]} ({len(r.rewards)} steps)")
        ax.set_xlabel("x east (m)")
        ax.set_ylabel("y north (m)")
        ax.set_aspect("equal")
    fig.colorbar(im, ax=axes, label="height (m)", shrink=0.85)
    fig.savefig(out / "behaviour.png", dpi=120)
    plt.close(fig)
    if progress:
        for name, r in runs.items():
            print(f"behaviour: {name}: accumulated reward {r.accumulated[-1]:.3f}, "
                  f"RMSE {r.metrics['rmse']:.4f} m", file=sys.stderr)
    return runs


# --- command line ------------------------------------------------------------------------------
# Flags that are a sweep file's grid axes: not allowed beside --sweep.
GRID_FLAGS = {"terrain": "terrains", "kappa": "kappas", "depth": "depths",
              "sigma": "sigmas", "planners": "planners"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The `bopomdp experiment` flags (defaults: the paper's second experiment)."""
    parser.add_argument("--terrain", default=None,
                        help="terrain name or file (default two_pits; diagonal with "
                             "--figure behaviour)")
    parser.add_argument("--terrain-size", default=None, help="WIDTHxDEPTH in metres")
    parser.add_argument("--planners", default=None,
                        help=f"comma-separated planner names (default "
                             f"{','.join(DEFAULT_PLANNERS)})")
    parser.add_argument("--trials", type=int, default=None, help="trials per planner "
                        "(default 50)")
    parser.add_argument("--steps", type=int, default=None,
                        help="actions per trial (default 50; 35 with --figure behaviour)")
    parser.add_argument("--kappa", type=float, default=None, help="Eq. traj_val_belief kappa "
                        "(default 5)")
    parser.add_argument("--sigma", choices=("std", "var"), default=None,
                        help="sigma term of the reward (default std)")
    parser.add_argument("--depth", type=int, default=None, help="MCTS look-ahead (default 3)")
    parser.add_argument("--iterations", type=int, default=None,
                        help="MCTS iterations per decision (default 300)")
    parser.add_argument("--seed", type=int, default=None, help="seed (default 0)")
    parser.add_argument("--workers", type=int, default=None,
                        help="concurrent runs (default: every core, or every CPU of the Ray "
                             "cluster)")
    parser.add_argument("--executor", choices=EXECUTORS, default="local",
                        help="local: a process pool on this machine (default); ray: one Ray "
                             "task per (planner, trial) (needs the 'cluster' extra)")
    parser.add_argument("--address", default=None,
                        help="Ray cluster: auto (the cluster of `ray start`) or "
                             "ray://HOST:PORT (Ray client); default a private local Ray")
    parser.add_argument("--retries", type=int, default=2,
                        help="further attempts of a failing run before it is reported "
                             "(default %(default)s)")
    parser.add_argument("--config", default=None, help="mission TOML (flags override it)")
    parser.add_argument("--sweep", default=None,
                        help="sweep TOML: a grid of terrains, kappas, depths, planners "
                             "(flight/sweep.py), one sub-folder per cell and sweep.md")
    parser.add_argument("--resume", default=None, metavar="DIR",
                        help="continue the interrupted run in DIR (its config.json defines "
                             "it; flags may not change it)")
    parser.add_argument("--figure", choices=("behaviour",), default=None,
                        help="draw Figure compTraj instead of running the comparison")
    parser.add_argument("--out", default=None, help="output folder (default runs/experiment-"
                        "TIME)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def _given(args: argparse.Namespace, name: str) -> bool:
    return getattr(args, name, None) is not None


def configs_from_args(args: argparse.Namespace,
                      base: ExperimentConfig | None = None) -> ExperimentConfig:
    """ExperimentConfig from parsed flags: flags > --config TOML > `base` (a resumed run's
    config) or the experiment defaults."""
    if base is not None:
        mission_doc = asdict(base.mission)
    else:
        mission_doc = dict(BEHAVIOUR_DEFAULTS if args.figure == "behaviour"
                           else EXPERIMENT_DEFAULTS)
    if args.config is not None:
        mission_doc.update(load_toml(args.config))
    source = args.config or "experiment"
    mission = MissionConfig.from_dict(mission_doc, source=source, terrain=args.terrain,
                                      terrain_size=args.terrain_size, steps=args.steps,
                                      kappa=args.kappa, sigma=args.sigma, depth=args.depth,
                                      iterations=args.iterations, seed=args.seed)
    if args.planners is not None:
        planners = tuple(p.strip() for p in args.planners.split(",") if p.strip())
    else:
        planners = base.planners if base is not None else DEFAULT_PLANNERS
    trials = (args.trials if args.trials is not None
              else base.trials if base is not None else 50)
    return ExperimentConfig(mission=mission, planners=planners, trials=trials,
                            workers=args.workers,
                            pit_radius=base.pit_radius if base is not None else None)


def sweep_from_args(args: argparse.Namespace, base: Any = None) -> Any:
    """SweepSpec from --sweep FILE (or `base`, a resumed sweep) with --trials, --steps,
    --seed, --iterations, --terrain-size and --config (mission keys) over it."""
    from flight.sweep import SweepError, SweepSpec

    for flag, key in GRID_FLAGS.items():
        if _given(args, flag):
            raise SweepError(f"--{flag} conflicts with a sweep (the sweep file's {key!r} "
                             f"sets it)")
    if args.figure is not None:
        raise SweepError("--figure cannot be combined with a sweep")
    doc = base.to_dict() if args.sweep is None else None
    if doc is None:
        doc = load_toml(args.sweep)
        SweepSpec.from_dict(doc, source=args.sweep)  # the file's own errors first
    source = args.sweep or "sweep"
    doc = dict(doc)
    for key in ("trials", "steps", "seed"):
        if _given(args, key):
            doc[key] = getattr(args, key)
    mission = dict(doc.get("mission", {}))
    if args.config is not None:
        mission.update(load_toml(args.config))
    if _given(args, "iterations"):
        mission["iterations"] = args.iterations
    if _given(args, "terrain_size"):
        mission["terrain_size"] = args.terrain_size
    if mission:
        doc["mission"] = mission
    return SweepSpec.from_dict(doc, source=source)


def options_from_args(args: argparse.Namespace) -> RunOptions:
    """How to execute, from --executor, --address, --workers, --retries."""
    return RunOptions(executor=args.executor, address=args.address, workers=args.workers,
                      retries=args.retries)


def plan_from_args(args: argparse.Namespace) -> tuple[Any, Path, bool]:
    """(RunPlan, run folder, resume?) from the flags; with --resume, the recorded plan with
    any defining flags applied (run_plan then refuses it if they changed it)."""
    from flight.sweep import RunPlan, SweepError, read_plan

    if args.resume is not None:
        out = Path(args.resume)
        if args.out is not None and Path(args.out).resolve() != out.resolve():
            raise SweepError(f"--out {args.out} differs from --resume {args.resume}")
        if args.figure is not None:
            raise SweepError("--figure cannot be resumed")
        recorded = read_plan(out)
        if recorded.sweep is not None or args.sweep is not None:
            if recorded.sweep is None:
                raise SweepError(f"cannot resume {out}: it holds a single experiment, not "
                                 f"the sweep {args.sweep}")
            return RunPlan.of_sweep(sweep_from_args(args, recorded.sweep)), out, True
        return RunPlan.single(configs_from_args(args, base=recorded.cells[0].config)), out, True
    stamp = time.strftime('%Y%m%d-%H%M%S')
    if args.sweep is not None:
        out = Path(args.out or f"runs/sweep-{stamp}")
        return RunPlan.of_sweep(sweep_from_args(args)), out, False
    out = Path(args.out or f"runs/experiment-{stamp}")
    return RunPlan.single(configs_from_args(args)), out, False


def main(args: argparse.Namespace) -> int:
    """Run `bopomdp experiment` from parsed flags; returns the exit status."""
    from flight.sweep import run_plan

    if args.figure == "behaviour" and args.resume is None and args.sweep is None:
        config = configs_from_args(args)
        out = args.out or f"runs/experiment-{time.strftime('%Y%m%d-%H%M%S')}"
        run_behaviour(config.mission, out, progress=not args.quiet)
        print(f"wrote {Path(out) / 'behaviour.png'}")
        return 0
    plan, out, resume = plan_from_args(args)
    options = options_from_args(args)
    result = run_plan(plan, out, options, progress=not args.quiet, resume=resume)
    if plan.sweep is not None:
        print(f"wrote {len(plan.cells)} cells and {out}/sweep.md, sweep.csv, sweep.json in "
              f"{result['wall_time_s']:.1f} s")
        failures, listed = result["failures"], "sweep.json"
    else:
        for name, entry in result["planners"].items():
            print(f"{DISPLAY_NAMES.get(name, name):>16}: RMSE {_fmt(entry['rmse'])} m, "
                  f"WRMSE {_fmt(entry['wrmse'])} m, MNLL {_fmt(entry['mnll'])}, "
                  f"accumulated reward {_fmt(entry['accumulated_reward'])}")
        print(f"wrote {out}/trials.csv, summary.json, table1.md, accumulated_reward.png "
              f"in {result['wall_time_s']:.1f} s")
        failures, listed = result["failures"], "summary.json"
    if failures:
        print(f"experiment: {len(failures)} run(s) failed after their retries (listed in "
              f"{listed}); resume with --resume {out} to try them again", file=sys.stderr)
        return 1  # every other run finished and its files are written
    return 0
