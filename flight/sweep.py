"""Sweeps and crash-safe runs: a grid of experiments in one run folder, resumable.

A run folder holds

- config.json: what was run (an experiment, or a sweep spec), so `--resume DIR` alone
  rebuilds it;
- results/trials.jsonl: one JSON line per finished (cell, planner, trial), appended,
  flushed and fsynced as each run finishes (floats are written with repr, so they read
  back bit for bit). A failed run (after its retries) is a line with "error"; a later
  successful line for the same run supersedes it. A line cut short by a crash is dropped
  when the folder is resumed;
- the experiment's files (trials.csv, summary.json, table1.md, accumulated_reward.png),
  written atomically (temp + rename) from the results once every run is done: at the top
  for a single experiment, in one sub-folder per cell for a sweep, with sweep.md,
  sweep.csv and sweep.json at the top (one row per cell and planner).

Resuming skips every run with a result line and runs the rest (failed runs are tried
again); the files it writes are those of an uninterrupted run, except wall_time_s,
workers and executor in summary.json / sweep.json.

A sweep file (TOML):

    terrains = ["two_pits", "hills"]    # required: terrain names or files
    kappas = [1.0, 5.0]                 # required: Eq. traj_val_belief kappa
    depths = [3, 5]                     # required: MCTS look-ahead, actions
    planners = ["random", "myopic", "bopomdp"]   # required: every cell runs each
    sigmas = ["std", "var"]             # optional, default ["std"]
    trials = 50                         # optional, per planner and cell (default 50)
    steps = 50                          # optional, actions per trial (default 50)
    seed = 0                            # optional (default 0)
    [mission]                           # optional: other MissionConfig keys for all cells
    iterations = 300

The cells are terrains x kappas x depths x sigmas, in that order; every cell uses the same
seed, so trial i starts from the same pose in every cell (paired comparisons).
"""

from __future__ import annotations

import contextlib
import csv
import io
import itertools
import json
import os
import re
import sys
import time
from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from flight.executors import (
    FAIL_ENV,
    Job,
    RunOptions,
    error_message,
    make_executor,
    parse_fail_env,
)
from flight.mission import SIGMAS, ConfigError, MissionConfig, check_altitude, load_toml

FORMAT = "bopomdp-run/1"
CONFIG_FILE = "config.json"
RESULTS_FILE = Path("results") / "trials.jsonl"
SWEEP_KEYS = ("terrains", "kappas", "depths", "planners", "sigmas", "trials", "steps", "seed",
              "mission")
GRID_MISSION_KEYS = ("terrain", "kappa", "depth", "sigma", "planner", "steps", "seed")
SWEEP_METRICS = ("rmse", "wrmse", "mnll", "accumulated_reward")


class SweepError(ConfigError):
    """A sweep file or run folder that cannot be run (one-line message)."""


# --- the sweep spec ----------------------------------------------------------------------------
def _slug(text: str) -> str:
    stem = Path(text).stem if ("/" in text or "." in text) else text
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", stem).strip("-") or "terrain"


@dataclass(frozen=True)
class Cell:
    """One point of the grid: its folder name and the experiment run there ("" = the run
    folder itself, for a single experiment)."""

    name: str
    config: Any  # flight.experiment.ExperimentConfig


@dataclass(frozen=True)
class SweepSpec:
    """A grid of experiments; validated when built (SweepError, one line).

    terrains, kappas, depths, sigmas: the grid axes (cells = their product, in this order).
    planners: run in every cell. trials: per planner and cell. steps: actions per trial.
    seed: of every cell. mission: other MissionConfig keys shared by every cell, as sorted
    (key, value) pairs.
    """

    terrains: tuple[str, ...]
    kappas: tuple[float, ...]
    depths: tuple[int, ...]
    planners: tuple[str, ...]
    sigmas: tuple[str, ...] = ("std",)
    trials: int = 50
    steps: int = 50
    seed: int = 0
    mission: tuple[tuple[str, Any], ...] = field(default=())

    def __post_init__(self) -> None:
        self.cells()  # every cell's MissionConfig and ExperimentConfig validate

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "sweep") -> SweepSpec:
        """From a parsed sweep file; SweepError naming the file and the key on bad input."""
        for key in data:
            if key not in SWEEP_KEYS:
                raise SweepError(f"{source}: unknown sweep key {key!r} (known keys: "
                                 f"{', '.join(SWEEP_KEYS)})")
        for key in ("terrains", "kappas", "depths", "planners"):
            if key not in data:
                raise SweepError(f"{source}: missing sweep key {key!r}")

        def axis(key: str, ok, what: str, convert=lambda v: v) -> tuple:
            values = data.get(key, ["std"] if key == "sigmas" else None)
            if not isinstance(values, list) or not values:
                raise SweepError(f"{source}: {key} must be a non-empty list, got {values!r}")
            for v in values:
                if not ok(v):
                    raise SweepError(f"{source}: {key} must hold {what}, got {v!r}")
            out = tuple(convert(v) for v in values)
            if len(set(out)) != len(out):
                raise SweepError(f"{source}: {key} lists a value twice: {values!r}")
            return out

        def is_int(v: Any) -> bool:
            return isinstance(v, int) and not isinstance(v, bool)

        def is_num(v: Any) -> bool:
            return (isinstance(v, (int, float)) and not isinstance(v, bool)
                    and np.isfinite(v) and v >= 0)

        mission = data.get("mission", {})
        if not isinstance(mission, dict):
            raise SweepError(f"{source}: [mission] must be a table of MissionConfig keys")
        known = {f.name for f in fields(MissionConfig)}
        for key in mission:
            if key in GRID_MISSION_KEYS:
                raise SweepError(f"{source}: [mission] may not set {key!r} (a sweep key sets it)")
            if key not in known:
                raise SweepError(f"{source}: unknown mission key {key!r} in [mission]")
        scalars = {}
        for key, default in (("trials", 50), ("steps", 50), ("seed", 0)):
            value = data.get(key, default)
            if not is_int(value) or value < (0 if key == "seed" else 1):
                kind = "a non-negative" if key == "seed" else "a positive"
                raise SweepError(f"{source}: {key} must be {kind} integer, got {value!r}")
            scalars[key] = value
        try:
            return cls(terrains=axis("terrains", lambda v: isinstance(v, str) and v, "names"),
                       kappas=axis("kappas", is_num, "non-negative numbers", float),
                       depths=axis("depths", lambda v: is_int(v) and v >= 1,
                                   "positive integers"),
                       planners=axis("planners", lambda v: isinstance(v, str), "names"),
                       sigmas=axis("sigmas", lambda v: v in SIGMAS, f"one of {SIGMAS}"),
                       mission=tuple(sorted((k, tuple(v) if isinstance(v, list) else v)
                                            for k, v in mission.items())),
                       **scalars)
        except SweepError:
            raise
        except ConfigError as exc:
            raise SweepError(f"{source}: {exc}") from None

    @classmethod
    def from_toml(cls, path: str | Path) -> SweepSpec:
        return cls.from_dict(load_toml(path), source=str(path))

    def to_dict(self) -> dict[str, Any]:
        """The sweep file's keys (JSON-ready), as recorded in config.json."""
        d = asdict(self)
        d["mission"] = {k: list(v) if isinstance(v, tuple) else v for k, v in self.mission}
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    def cells(self) -> list[Cell]:
        """Every cell, terrains x kappas x depths x sigmas; names unique folder names."""
        from flight.experiment import ExperimentConfig

        grid = list(itertools.product(self.terrains, self.kappas, self.depths, self.sigmas))
        names = [f"{_slug(t)}_kappa{k:g}_depth{d}_{s}" for t, k, d, s in grid]
        if len(set(names)) != len(names):  # e.g. two terrain files with the same stem
            names = [f"{i:02d}_{n}" for i, n in enumerate(names)]
        out = []
        for name, (terrain, kappa, depth, sigma) in zip(names, grid, strict=True):
            mission = MissionConfig(**{**dict(self.mission), "terrain": terrain,
                                       "kappa": kappa, "depth": depth, "sigma": sigma,
                                       "steps": self.steps, "seed": self.seed})
            out.append(Cell(name, ExperimentConfig(mission=mission, planners=self.planners,
                                                   trials=self.trials)))
        return out


# --- what a run folder holds -------------------------------------------------------------------
def _jsonable(value: Any) -> Any:
    return json.loads(json.dumps(value))


def experiment_record(config: Any) -> dict[str, Any]:
    """An ExperimentConfig as config.json holds it (its result-defining fields)."""
    return _jsonable({"mission": asdict(config.mission), "planners": list(config.planners),
                      "trials": config.trials, "pit_radius": config.pit_radius})


def experiment_from_record(doc: dict[str, Any], source: str) -> Any:
    from flight.experiment import ExperimentConfig

    try:
        return ExperimentConfig(mission=MissionConfig.from_dict(doc["mission"], source=source),
                                planners=tuple(doc["planners"]), trials=doc["trials"],
                                pit_radius=doc.get("pit_radius"))
    except (KeyError, TypeError) as exc:
        raise SweepError(f"{source}: not a bopomdp run config ({exc})") from None


@dataclass(frozen=True)
class RunPlan:
    """Everything a run folder runs: one experiment, or a sweep's cells."""

    cells: tuple[Cell, ...]
    sweep: SweepSpec | None = None

    @classmethod
    def single(cls, config: Any) -> RunPlan:
        return cls((Cell("", config),))

    @classmethod
    def of_sweep(cls, spec: SweepSpec) -> RunPlan:
        return cls(tuple(spec.cells()), spec)

    def record(self) -> dict[str, Any]:
        """config.json's content."""
        if self.sweep is not None:
            return {"format": FORMAT, "kind": "sweep", "sweep": _jsonable(self.sweep.to_dict())}
        return {"format": FORMAT, "kind": "experiment",
                "experiment": experiment_record(self.cells[0].config)}

    @classmethod
    def from_record(cls, doc: dict[str, Any], source: str) -> RunPlan:
        if not isinstance(doc, dict) or doc.get("format") != FORMAT:
            raise SweepError(f"{source}: not a bopomdp run config (format {FORMAT} expected)")
        if doc.get("kind") == "sweep":
            return cls.of_sweep(SweepSpec.from_dict(doc.get("sweep", {}), source))
        return cls.single(experiment_from_record(doc.get("experiment", {}), source))

    def jobs(self, fail: dict[tuple[str, int], tuple[int, bool]] | None = None) -> list[Job]:
        """Every (cell, planner, trial), in output order; `fail`: injected failures
        (flight.executors.parse_fail_env)."""
        fail = fail or {}
        jobs = []
        for c in self.cells:
            for p in c.config.planners:
                for t in range(c.config.trials):
                    times, crash = fail.get((p, t), (0, False))
                    jobs.append(Job(c.name, c.config, p, t, fail_attempts=times, crash=crash))
        return jobs


def read_plan(folder: str | Path) -> RunPlan:
    """The RunPlan recorded in a run folder's config.json (SweepError if there is none)."""
    path = Path(folder) / CONFIG_FILE
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise SweepError(f"cannot resume {folder}: no {CONFIG_FILE} (not a run folder)") from None
    except (OSError, ValueError) as exc:
        raise SweepError(f"cannot resume {folder}: unreadable {CONFIG_FILE}: {exc}") from None
    return RunPlan.from_record(doc, str(path))


def record_differences(a: Any, b: Any, prefix: str = "") -> list[str]:
    """Dotted keys where two JSON documents differ, with both values."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b), key=str):
            out += record_differences(a.get(k), b.get(k), f"{prefix}{k}.")
        return out
    return [] if a == b else [f"{prefix.rstrip('.')} ({a!r} recorded, {b!r} now)"]


# --- the append-only results log ---------------------------------------------------------------
def _to_record(job: Job, result: Any) -> dict[str, Any]:
    return {"cell": job.cell, "planner": job.planner, "trial": job.trial,
            "attempts": job.attempt, "path": result.path.tolist(),
            "rewards": result.rewards.tolist(), "accumulated": result.accumulated.tolist(),
            "metrics": result.metrics, "both_pits": result.both_pits,
            "planning_time_s": result.planning_time_s.tolist()}


def _from_record(rec: dict[str, Any]) -> Any:
    from flight.experiment import TrialResult

    return TrialResult(rec["planner"], rec["trial"], np.asarray(rec["path"], dtype=float),
                       np.asarray(rec["rewards"], dtype=float),
                       np.asarray(rec["accumulated"], dtype=float),
                       {k: float(v) for k, v in rec["metrics"].items()}, rec["both_pits"],
                       np.asarray(rec["planning_time_s"], dtype=float), None)


class ResultsLog:
    """results/trials.jsonl: one JSON line per finished run, appended, flushed and fsynced.

    Opening an existing log drops a last line cut short by a crash. `finished` maps
    (cell, planner, trial) to its latest record (a success supersedes a failure).
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.finished: dict[tuple[str, str, int], dict[str, Any]] = {}
        if self.path.exists():
            data = self.path.read_bytes()
            cut = data.rfind(b"\n") + 1
            if cut < len(data):  # a partial last line: the write a crash interrupted
                with self.path.open("r+b") as fh:
                    fh.truncate(cut)
                    os.fsync(fh.fileno())
            for n, line in enumerate(data[:cut].decode().splitlines(), 1):
                try:
                    rec = json.loads(line)
                    self._keep(rec)
                except (ValueError, KeyError, TypeError):
                    raise SweepError(f"{self.path}: line {n} is not a result record") from None
        self._fh = self.path.open("a")

    def _keep(self, rec: dict[str, Any]) -> None:
        key = (rec["cell"], rec["planner"], int(rec["trial"]))
        old = self.finished.get(key)
        if old is None or "error" in old or "error" not in rec:
            self.finished[key] = rec

    def append(self, rec: dict[str, Any]) -> None:
        """Write one record and make it durable before returning."""
        self._fh.write(json.dumps(rec, allow_nan=True) + "\n")
        self._fh.flush()
        os.fsync(self._fh.fileno())
        self._keep(rec)

    def close(self) -> None:
        self._fh.close()


# --- running -----------------------------------------------------------------------------------
class _Progress:
    """A one-line progress bar on stderr (runs done of total, elapsed, ETA)."""

    def __init__(self, total: int, enabled: bool, done: int = 0, label: str = "experiment"):
        self.total, self.done, self.enabled, self.label = total, done, enabled, label
        self.start_done = done
        self.t0 = time.perf_counter()

    def tick(self, what: str) -> None:
        self.done += 1
        if not self.enabled:
            return
        elapsed = time.perf_counter() - self.t0
        fresh = self.done - self.start_done
        eta = elapsed / fresh * (self.total - self.done) if fresh else 0.0
        width = 30
        filled = int(width * self.done / self.total)
        sys.stderr.write(f"\r{self.label} [{'#' * filled}{'.' * (width - filled)}] "
                         f"{self.done}/{self.total} runs, {elapsed:.0f} s, ETA {eta:.0f} s "
                         f"({what})   ")
        if self.done == self.total:
            sys.stderr.write("\n")
        sys.stderr.flush()

    def note(self, message: str) -> None:
        """A line on stderr that does not garble the bar."""
        sys.stderr.write(("\n" if self.enabled and self.done < self.total else "")
                         + message + "\n")
        sys.stderr.flush()


def _describe(job: Job) -> str:
    return f"{job.cell + ' ' if job.cell else ''}{job.planner} trial {job.trial}"


def execute(plan: RunPlan, options: RunOptions, log: ResultsLog | None = None,
            progress: bool = True, executor: Any = None
            ) -> tuple[dict[tuple[str, str, int], dict[str, Any]], int]:
    """Run every job of `plan` not finished in `log` on the executor `options` names (or
    on `executor`, an entered LocalExecutor / RayExecutor the caller owns, e.g. a warmed-up
    one in a benchmark).

    A failing job is tried `options.retries` more times, then recorded with its error
    (and reported on stderr); the others carry on. Returns ({key: record} of every job,
    the executor's worker count).
    """
    fail = parse_fail_env(os.environ.get(FAIL_ENV))
    jobs = plan.jobs(fail)
    finished = {} if log is None else {k: v for k, v in log.finished.items() if "error" not in v}
    records: dict[tuple[str, str, int], dict[str, Any]] = dict(finished)
    queue = deque(j for j in jobs if j.key not in finished)
    bar = _Progress(len(jobs), progress, done=len(jobs) - len(queue),
                    label="sweep" if plan.sweep is not None else "experiment")
    owned = executor is None
    executor = make_executor(options) if owned else executor
    with executor if owned else contextlib.nullcontext(executor):
        workers = executor.workers
        bar.t0 = time.perf_counter()  # the bar's clock excludes the executor's start-up
        inflight: dict[Any, Job] = {}
        while queue or inflight:
            while queue and (executor.capacity is None or len(inflight) < executor.capacity):
                job = queue.popleft()
                inflight[executor.submit(job)] = job
            for handle, result, exc in executor.wait(list(inflight)):
                job = inflight.pop(handle)
                if exc is None:
                    rec = _to_record(job, result)
                elif job.attempt <= options.retries:
                    bar.note(f"{bar.label}: {_describe(job)} failed (attempt {job.attempt} of "
                             f"{options.retries + 1}), retrying: {error_message(exc)}")
                    queue.append(replace(job, attempt=job.attempt + 1))
                    continue
                else:
                    rec = {"cell": job.cell, "planner": job.planner, "trial": job.trial,
                           "attempts": job.attempt, "error": error_message(exc)}
                    bar.note(f"{bar.label}: {_describe(job)} FAILED after {job.attempt} "
                             f"attempts: {rec['error']}")
                if log is not None:
                    log.append(rec)
                records[job.key] = rec
                bar.tick(_describe(job))
    return records, workers


# --- writing the files -------------------------------------------------------------------------
def write_atomic(path: Path, data: str | bytes) -> None:
    """Write a file via a temporary sibling and a rename (never half-written)."""
    tmp = path.with_name(f".{path.name}.tmp")
    with tmp.open("wb") as fh:
        fh.write(data.encode() if isinstance(data, str) else data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def write_cell(folder: Path, config: Any, results: Sequence[Any],
               failures: Sequence[dict[str, Any]], wall_time_s: float, workers: int,
               executor: str) -> dict[str, Any]:
    """One experiment's four files into `folder` (atomically); returns its summary."""
    from flight.experiment import (
        plot_accumulated_reward,
        summarise,
        table1_markdown,
        write_trials_csv,
    )

    folder.mkdir(parents=True, exist_ok=True)
    summary = summarise(config, results, wall_time_s, workers=workers, executor=executor,
                        failures=failures)
    buf = io.StringIO(newline="")
    write_trials_csv(buf, results)
    write_atomic(folder / "trials.csv", buf.getvalue())
    write_atomic(folder / "summary.json", json.dumps(summary, indent=2) + "\n")
    write_atomic(folder / "table1.md", table1_markdown(summary))
    tmp = folder / ".accumulated_reward.tmp.png"
    plot_accumulated_reward(tmp, config, results)
    os.replace(tmp, folder / "accumulated_reward.png")
    return summary


def sweep_rows(plan: RunPlan, summaries: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (cell, planner): the cell's axes and each metric's mean and 95 % CI."""
    rows = []
    for cell in plan.cells:
        m = cell.config.mission
        for planner, entry in summaries[cell.name]["planners"].items():
            row: dict[str, Any] = {"cell": cell.name, "terrain": m.terrain, "kappa": m.kappa,
                                   "depth": m.depth, "sigma": m.sigma, "planner": planner,
                                   "trials": entry["trials"], "failed": entry["failed"]}
            for metric in SWEEP_METRICS:
                lo, hi = entry[metric]["ci95"]
                row[f"{metric}_mean"] = entry[metric]["mean"]
                row[f"{metric}_ci95_lo"], row[f"{metric}_ci95_hi"] = lo, hi
            rows.append(row)
    return rows


def sweep_markdown(rows: Iterable[dict[str, Any]], spec: SweepSpec) -> str:
    """sweep.md: the combined table, mean ± 95 % half-width per cell and planner."""
    from flight.experiment import DISPLAY_NAMES, _fmt

    lines = ["# Sweep: planners over terrains x kappas x depths x sigma readings", "",
             f"{spec.trials} trials per planner and cell, {spec.steps} steps, seed {spec.seed};"
             " RMSE and WRMSE in metres, MNLL in nats, accumulated reward of Eq. "
             "traj_val_belief; mean ± 95 % half-width.", "",
             "| terrain | kappa | depth | sigma | planner | trials | RMSE | WRMSE | MNLL | "
             "accumulated reward |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        cells = []
        for metric in SWEEP_METRICS:
            lo, hi = r[f"{metric}_ci95_lo"], r[f"{metric}_ci95_hi"]
            cells.append(_fmt({"mean": r[f"{metric}_mean"], "ci95": [lo, hi]}))
        trials = f"{r['trials']}" + (f" ({r['failed']} failed)" if r["failed"] else "")
        lines.append(f"| {r['terrain']} | {r['kappa']:g} | {r['depth']} | {r['sigma']} | "
                     f"{DISPLAY_NAMES.get(r['planner'], r['planner'])} | {trials} | "
                     + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _csv_text(rows: Sequence[dict[str, Any]]) -> str:
    buf = io.StringIO(newline="")
    w = csv.writer(buf)
    if rows:
        w.writerow(list(rows[0]))
    for r in rows:
        w.writerow(["" if v is None else repr(v) if isinstance(v, float) else v
                    for v in r.values()])
    return buf.getvalue()


def prepare_run(plan: RunPlan, out: str | Path, resume: bool) -> Path:
    """Check the plan's terrains, create the run folder, and check that it is new (or, on
    resume, that it records this very plan). config.json is written by record_plan."""
    from flight.experiment import build_terrain, prepare_out_dir

    for cell in plan.cells:  # fail fast, in the driver, on a bad terrain or altitude
        check_altitude(cell.config.mission, build_terrain(cell.config.mission))
    out = prepare_out_dir(out)
    record = plan.record()
    path = out / CONFIG_FILE
    if resume:
        recorded = read_plan(out).record()
        diffs = record_differences(recorded, record)
        if diffs:
            raise SweepError(f"cannot resume {out}: the flags change {'; '.join(diffs)}")
    elif path.exists() or (out / RESULTS_FILE).exists():
        raise SweepError(f"{out} already holds a run: resume it with --resume {out}, or "
                         f"choose another --out")
    return out


def record_plan(plan: RunPlan, out: Path) -> None:
    """Write config.json (once: a resumed folder keeps its own)."""
    if not (out / CONFIG_FILE).exists():
        write_atomic(out / CONFIG_FILE, json.dumps(plan.record(), indent=2) + "\n")


def run_plan(plan: RunPlan, out: str | Path, options: RunOptions | None = None,
             progress: bool = True, resume: bool = False) -> dict[str, Any]:
    """Run (or resume) `plan` in the folder `out` and write its files.

    Returns the single experiment's summary, or for a sweep {"cells": {name: summary},
    "rows": sweep rows, ...} as in sweep.json.
    """
    options = options or RunOptions()
    out = prepare_run(plan, out, resume)
    # Connect the executor before recording the run, so a bad Ray address leaves no run
    # folder behind that would then need --resume.
    with make_executor(options) as executor:
        record_plan(plan, out)
        log = ResultsLog(out / RESULTS_FILE)
        t0 = time.perf_counter()
        try:
            records, workers = execute(plan, options, log, progress, executor=executor)
        except KeyboardInterrupt:
            sys.stderr.write(f"\nexperiment: interrupted; every finished run is saved in "
                             f"{out} (continue with: bopomdp experiment --resume {out})\n")
            raise
        finally:
            log.close()
        wall = time.perf_counter() - t0
    summaries: dict[str, dict[str, Any]] = {}
    all_failures = []
    for cell in plan.cells:
        keys = [(cell.name, p, t) for p in cell.config.planners
                for t in range(cell.config.trials)]
        results = [_from_record(records[k]) for k in keys if "error" not in records[k]]
        failures = [{"planner": k[1], "trial": k[2], "attempts": records[k]["attempts"],
                     "error": records[k]["error"]} for k in keys if "error" in records[k]]
        all_failures += [{"cell": cell.name, **f} for f in failures]
        summaries[cell.name] = write_cell(out / cell.name if cell.name else out, cell.config,
                                          results, failures, wall, workers, options.executor)
    if plan.sweep is None:
        return summaries[""]
    rows = sweep_rows(plan, summaries)
    doc = {"rows": rows, "failures": all_failures, "sweep": plan.sweep.to_dict(),
           "wall_time_s": wall, "workers": workers, "executor": options.executor}
    from flight.experiment import _clean

    write_atomic(out / "sweep.json", json.dumps(_clean(doc), indent=2) + "\n")
    write_atomic(out / "sweep.csv", _csv_text(rows))
    write_atomic(out / "sweep.md", sweep_markdown(rows, plan.sweep))
    return {**_clean(doc), "cells": summaries}
