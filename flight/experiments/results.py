"""results/trials.jsonl: one JSON line per finished (cell, planner, trial), appended and
fsynced as each run finishes (flight.output.durable). Floats are written with repr, so they
read back bit for bit. A failed run (after its retries) is a line with "error"; a later
successful line for the same run supersedes it. A line cut short by a crash is dropped
when the folder is resumed.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from flight.experiments.executors import Job
from flight.experiments.trial import TrialResult
from flight.output.durable import AppendLog, read_json_lines

RESULTS_FILE = Path("results") / "trials.jsonl"


def to_record(job: Job, result: TrialResult) -> dict[str, Any]:
    """A finished run's line."""
    return {"cell": job.cell, "planner": job.planner, "trial": job.trial,
            "attempts": job.attempt, "path": result.path.tolist(),
            "rewards": result.rewards.tolist(), "accumulated": result.accumulated.tolist(),
            "metrics": result.metrics, "both_pits": result.both_pits,
            "band_fraction": result.band_fraction, "status": result.status,
            "rejected": result.rejected, "planning_time_s": result.planning_time_s.tolist()}


def failure_record(job: Job, error: str) -> dict[str, Any]:
    """A run that failed after its retries."""
    return {"cell": job.cell, "planner": job.planner, "trial": job.trial,
            "attempts": job.attempt, "error": error}


def check_record(rec: Any) -> None:
    """ValueError saying what is wrong unless `rec` is a line to_record or failure_record
    writes: cell, planner, trial, and either an error or every field of a finished run."""
    if not isinstance(rec, dict):
        raise ValueError("not a JSON object")
    for key, kind in (("cell", str), ("planner", str), ("trial", int)):
        if not isinstance(rec.get(key), kind) or isinstance(rec.get(key), bool):
            raise ValueError(f"{key!r} missing or not a {kind.__name__}")
    if "error" in rec:
        if not isinstance(rec["error"], str):
            raise ValueError("'error' is not a text")
        return
    for key in ("path", "rewards", "accumulated", "metrics", "both_pits", "planning_time_s"):
        if key not in rec:
            raise ValueError(f"no {key!r} (and no 'error')")
    try:
        path = np.asarray(rec["path"], dtype=float)
        steps = {len(np.asarray(rec[k], dtype=float).reshape(-1))
                 for k in ("rewards", "accumulated", "planning_time_s")}
        metrics = {k: float(v) for k, v in rec["metrics"].items()}
    except (TypeError, ValueError, AttributeError):
        raise ValueError("'path', 'rewards', 'accumulated', 'planning_time_s' or 'metrics' "
                         "is not numbers") from None
    if path.ndim != 2 or path.shape[1] != 3 or steps != {len(path) - 1} or not metrics:
        raise ValueError(f"'path' {path.shape} and the per-step lists disagree")
    if not isinstance(rec.get("status", ""), str):
        raise ValueError("'status' is not a text")
    rejected = rec.get("rejected")
    if rejected is not None and not (isinstance(rejected, dict) and all(
            isinstance(v, int) and not isinstance(v, bool) for v in rejected.values())):
        raise ValueError("'rejected' is not a mapping of counts")


def from_record(rec: dict[str, Any]) -> TrialResult:
    """The TrialResult of a finished run's line (without its samples)."""
    return TrialResult(rec["planner"], rec["trial"], np.asarray(rec["path"], dtype=float),
                       np.asarray(rec["rewards"], dtype=float),
                       np.asarray(rec["accumulated"], dtype=float),
                       {k: float(v) for k, v in rec["metrics"].items()}, rec["both_pits"],
                       np.asarray(rec["planning_time_s"], dtype=float), None,
                       rec.get("band_fraction"), rec.get("status", "completed"),
                       rec.get("rejected"))


def _keep(finished: dict[tuple[str, str, int], dict[str, Any]], rec: dict[str, Any]) -> None:
    """Keep `rec` as its run's latest record (a success supersedes a failure)."""
    key = (rec["cell"], rec["planner"], int(rec["trial"]))
    old = finished.get(key)
    if old is None or "error" in old or "error" not in rec:
        finished[key] = rec


def read_results(path: str | Path) -> dict[tuple[str, str, int], dict[str, Any]]:
    """A results log's latest record of each (cell, planner, trial), read without touching
    the file (a run may be writing it: a last line cut short is ignored, not dropped)."""
    finished: dict[tuple[str, str, int], dict[str, Any]] = {}
    for rec in read_json_lines(Path(path), check_record, "a result record", repair=False):
        _keep(finished, rec)
    return finished


class ResultsLog:
    """The results log at `path`. Opening an existing one drops a last line cut short by a
    crash and checks every other (check_record: ConfigError naming the line). `finished`
    maps (cell, planner, trial) to its latest record (a success supersedes a failure)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.finished: dict[tuple[str, str, int], dict[str, Any]] = {}
        if self.path.exists():
            for rec in read_json_lines(self.path, check_record, "a result record"):
                _keep(self.finished, rec)
        self._log = AppendLog(self.path)

    def append(self, rec: dict[str, Any]) -> None:
        """Write one record and make it durable before returning."""
        self._log.append(json.dumps(rec, allow_nan=True) + "\n")
        _keep(self.finished, rec)

    def close(self) -> None:
        self._log.close()
