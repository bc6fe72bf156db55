"""Running a RunPlan into its run folder, crash-safe and resumable.

A run folder holds config.json (flight.experiments.plan), results/trials.jsonl
(flight.experiments.results) and, once every run is done, the experiment's files
(flight.experiments.outputs): at the top for a single experiment, in one sub-folder per
cell for a sweep, with sweep.md, sweep.csv and sweep.json at the top.

Resuming skips every run with a result line and runs the rest (failed runs are tried
again); the files it writes are those of an uninterrupted run, except wall_time_s, workers
and executor in summary.json / sweep.json.
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from collections import deque
from pathlib import Path
from typing import Any

from flight.config import ConfigError, record_differences
from flight.experiments.config import ExperimentConfig
from flight.experiments.executors import (
    FAIL_ENV,
    Job,
    RunOptions,
    error_message,
    make_executor,
    parse_fail_env,
)
from flight.experiments.outputs import sweep_rows, write_cell, write_sweep
from flight.experiments.plan import CONFIG_FILE, RunPlan, read_plan
from flight.experiments.results import (
    RESULTS_FILE,
    ResultsLog,
    failure_record,
    from_record,
    to_record,
)
from flight.experiments.trial import TrialResult, build_terrain
from flight.mission.build import check_altitude
from flight.output.durable import disk_refused, disk_words, jsonable, os_error_text, write_json
from flight.output.progress import Progress
from flight.output.run_folder import RUN_MARKERS, RunFolder, open_folder, refuse_other_runs

Records = dict[tuple[str, str, int], dict[str, Any]]


class DiskFullStop(RuntimeError):
    """A full disk refused the results log or the experiment's files: the run stopped
    (its workers too), every finished run is in the results log, whole up to its last
    record; `--resume` once there is space runs the rest and writes the files. Not an
    OSError: the command says it in one line and exits EXIT_SAFE_STOP, not as bad input."""


class TrialFailure(RuntimeError):
    """Some (planner, trial) still failed after its retries (run_trials only; run_plan
    reports failures in summary.json instead)."""


def _describe(job: Job) -> str:
    return f"{job.cell + ' ' if job.cell else ''}{job.planner} trial {job.trial}"


def execute(plan: RunPlan, options: RunOptions, log: ResultsLog | None = None,
            progress: bool = True, executor: Any = None) -> tuple[Records, int]:
    """Run every job of `plan` not finished in `log` on the executor `options` names (or
    on `executor`, an entered LocalExecutor / RayExecutor the caller owns, e.g. a warmed-up
    one in a benchmark).

    A failing job is tried `options.retries` more times, then recorded with its error
    (and reported on stderr); the others carry on. Returns ({key: record} of every job,
    the executor's worker count).
    """
    jobs = plan.jobs(parse_fail_env(os.environ.get(FAIL_ENV)))
    finished = {} if log is None else {k: v for k, v in log.finished.items() if "error" not in v}
    records: Records = dict(finished)
    queue = deque(j for j in jobs if j.key not in finished)
    bar = Progress(len(jobs), "sweep" if plan.sweep is not None else "experiment",
                   enabled=progress, done=len(jobs) - len(queue))
    owned = executor is None
    executor = make_executor(options) if owned else executor
    with executor if owned else contextlib.nullcontext(executor):
        workers = executor.workers
        bar.restart_clock()  # the bar's clock excludes the executor's start-up
        inflight: dict[Any, Job] = {}
        while queue or inflight:
            while queue and (executor.capacity is None or len(inflight) < executor.capacity):
                job = queue.popleft()
                inflight[executor.submit(job)] = job
            for handle, result, exc in executor.wait(list(inflight)):
                job = inflight.pop(handle)
                if exc is None:
                    rec = to_record(job, result)
                elif job.attempt <= options.retries:
                    bar.note(f"{bar.label}: {_describe(job)} failed (attempt {job.attempt} of "
                             f"{options.retries + 1}), retrying: {error_message(exc)}")
                    queue.append(job.retry())
                    continue
                else:
                    rec = failure_record(job, error_message(exc))
                    bar.note(f"{bar.label}: {_describe(job)} FAILED after {job.attempt} "
                             f"attempts: {rec['error']}")
                if log is not None:
                    log.append(rec)
                records[job.key] = rec
                bar.tick(_describe(job))
    return records, workers


def run_trials(config: ExperimentConfig, progress: bool = True,
               options: RunOptions | None = None) -> list[TrialResult]:
    """Every (planner, trial) on the executor `options` names (default: a local process pool
    of config.workers), nothing written; sorted by planner order then trial. TrialFailure
    if a run fails after its retries."""
    options = options or RunOptions(workers=config.workers)
    plan = RunPlan.single(config)
    records, _ = execute(plan, options, None, progress)
    failed = [r for r in records.values() if "error" in r]
    if failed:
        raise TrialFailure(f"{failed[0]['planner']} trial {failed[0]['trial']} failed: "
                           f"{failed[0]['error']}")
    return [from_record(records[j.key]) for j in plan.jobs()]


def prepare_run(plan: RunPlan, out: str | Path | None, resume: bool) -> RunFolder:
    """Check the plan's terrains, open the run folder (a new runs/experiment-TIME or
    runs/sweep-TIME when `out` is None), and check that it is new (or, on resume, that it
    records this very plan and its results log only runs of it). config.json is written
    by record_plan."""
    for cell in plan.cells:  # fail fast, in the driver, on a bad terrain or altitude
        check_altitude(cell.config.mission, build_terrain(cell.config.mission))
    folder = open_folder(out, "sweep" if plan.sweep is not None else "experiment")
    path = folder.path
    if resume:
        diffs = record_differences(read_plan(path).record(), plan.record())
        if diffs:
            raise ConfigError(f"cannot resume {path}: the flags change {'; '.join(diffs)}")
        log = ResultsLog(path / RESULTS_FILE)  # its lines checked, a torn last one dropped
        log.close()
        check_results(plan, log, path)
    else:
        refuse_other_runs(folder, "experiment")
        made = [n for n in RUN_MARKERS["experiment"] if (path / n).exists()]
        if made:
            folder.discard()  # its lock released (and the lock file, if this made it)
            if (path / CONFIG_FILE).exists() or (path / RESULTS_FILE).exists():
                raise ConfigError(f"{path} already holds a run: resume it with --resume "
                                  f"{path}, or choose another --out")
            # A sweep's cell: a new experiment replaced its summary.json and tables.
            raise ConfigError(f"{path} holds an experiment's {made[0]} without its "
                              f"{CONFIG_FILE} (a sweep's cell, say), which cannot be resumed: "
                              f"choose another --out")
    return folder


def check_results(plan: RunPlan, log: ResultsLog, out: Path) -> None:
    """ConfigError unless every record of the results log is a run config.json plans, with
    the steps it plans (a results log copied from another run, or a config.json edited)."""
    steps = {c.name: c.config.mission.steps for c in plan.cells}
    planned = {j.key for j in plan.jobs()}
    for key, rec in log.finished.items():
        what = f"{key[0] + ' ' if key[0] else ''}{key[1]} trial {key[2]}"
        if key not in planned:
            raise ConfigError(f"cannot resume {out}: {RESULTS_FILE} holds {what}, which its "
                              f"{CONFIG_FILE} does not plan (a results log of another run?)")
        if "error" not in rec and len(rec["path"]) != steps[key[0]] + 1:
            raise ConfigError(f"cannot resume {out}: {RESULTS_FILE} holds {what} with "
                              f"{len(rec['path']) - 1} steps, its {CONFIG_FILE} plans "
                              f"{steps[key[0]]} (a results log of another run?)")


def record_plan(plan: RunPlan, out: Path) -> None:
    """Write config.json (once: a resumed folder keeps its own)."""
    if not (out / CONFIG_FILE).exists():
        write_json(out / CONFIG_FILE, plan.record())


def run_plan(plan: RunPlan, out: str | Path | None, options: RunOptions | None = None,
             progress: bool = True, resume: bool = False) -> tuple[Path, dict[str, Any]]:
    """Run (or resume) `plan` in the folder `out` (None: a new default one) and write its
    files. Returns (the folder, the single experiment's summary, or for a sweep
    {"cells": {name: summary}, "rows": sweep rows, ...} as in sweep.json).
    """
    options = options or RunOptions()
    folder = prepare_run(plan, out, resume)
    out = folder.path
    executor = make_executor(options)
    try:
        # Connect the executor before recording the run, so a bad Ray address leaves no
        # run folder behind that would then need --resume.
        executor.__enter__()
    except BaseException:
        if not resume:
            folder.discard()
        raise
    with contextlib.ExitStack() as stack:
        stack.push(executor)
        try:
            record_plan(plan, out)
        except OSError as exc:
            if not disk_refused(exc):
                raise
            if not resume:
                folder.discard()
            raise DiskFullStop(f"{disk_words(exc.errno)[0]} stopped the experiment before "
                               f"its first run: writing {CONFIG_FILE}: {os_error_text(exc)}") \
                from None
        log = ResultsLog(out / RESULTS_FILE)
        stack.callback(log.close)
        t0 = time.perf_counter()
        try:
            records, workers = execute(plan, options, log, progress, executor=executor)
        except KeyboardInterrupt:
            open_bar = "\n" if sys.stderr.isatty() else ""  # end the progress bar's line
            sys.stderr.write(f"{open_bar}experiment: interrupted; every finished run is saved in "
                             f"{out} (continue with: bopomdp experiment --resume {out})\n")
            raise
        except OSError as exc:
            if not disk_refused(exc):
                raise
            raise _stopped(exc, RESULTS_FILE, out, "every finished run is saved") from None
        wall = time.perf_counter() - t0
    try:
        return out, _write_outputs(plan, out, records, wall, workers, options)
    except OSError as exc:
        if not disk_refused(exc):
            raise
        name = Path(exc.filename).name if exc.filename else "the experiment's files"
        raise _stopped(exc, name, out, f"every run is saved in {RESULTS_FILE}") from None


def _stopped(exc: OSError, name: str | Path, out: Path, kept: str) -> DiskFullStop:
    what, when = disk_words(exc.errno)
    return DiskFullStop(f"{what} stopped the experiment: writing {name}: "
                        f"{os_error_text(exc)}; {kept} in {out}; continue with: bopomdp "
                        f"experiment --resume {out} {when}")


def _write_outputs(plan: RunPlan, out: Path, records: Records, wall: float, workers: int,
                   options: RunOptions) -> dict[str, Any]:
    """Every cell's files and, for a sweep, the sweep's; returns run_plan's summary."""
    summaries: dict[str, dict[str, Any]] = {}
    all_failures = []
    for cell in plan.cells:
        keys = [(cell.name, p, t) for p in cell.config.planners
                for t in range(cell.config.trials)]
        results = [from_record(records[k]) for k in keys if "error" not in records[k]]
        failures = [{"planner": k[1], "trial": k[2], "attempts": records[k]["attempts"],
                     "error": records[k]["error"]} for k in keys if "error" in records[k]]
        all_failures += [{"cell": cell.name, **f} for f in failures]
        summaries[cell.name] = write_cell(out / cell.name if cell.name else out, cell.config,
                                          results, failures, wall, workers, options.executor)
    if plan.sweep is None:
        return summaries[""]
    rows = sweep_rows(plan.cells, summaries)
    claims = {name: {"claims": summary["claims"],
                     "rmse_ratio_random_bopomdp": summary["rmse_ratio_random_bopomdp"],
                     "paired": summary.get("paired", {})}
              for name, summary in summaries.items()}
    doc = jsonable({"rows": rows, "claims": claims, "failures": all_failures,
                    "sweep": plan.sweep.to_dict(), "wall_time_s": wall, "workers": workers,
                    "executor": options.executor})
    write_sweep(out, rows, doc, plan.sweep)
    return {**doc, "cells": summaries}


def run_experiment(config: ExperimentConfig, out: str | Path, progress: bool = True,
                   options: RunOptions | None = None, resume: bool = False) -> dict[str, Any]:
    """Run all trials of one experiment (or, with resume, those `out` has no result for) on
    the executor `options` names (default: a local pool of config.workers), write its files
    into `out`, and return the summary. A fresh run refuses a folder that holds a run."""
    options = options or RunOptions(workers=config.workers)
    return run_plan(RunPlan.single(config), out, options, progress, resume)[1]
