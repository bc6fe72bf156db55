"""Resuming a flight: reading its run folder back (flight.mission.logs writes the logs;
flight.mission.replay brings the mission back to where they stop).

`bopomdp fly` writes run.json (the whole flight's configuration: the mission config, link and
faults) before flying. `load_resume(run_dir)` reads the logs into a `ResumeState`: the start
pose and every finished step of steps.csv with that step's rows of observations.csv, and the
rows of a step that was cut short (logged before its steps.csv row). A flight killed before
its start row has no start: it starts again as a new one would. Any malformed or
inconsistent file is a ResumeError (one line).
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from flight.mission.defence import REASONS
from flight.mission.logs import (
    OBSERVATION_COLUMNS,
    SCREENED_COLUMNS,
    STEP_COLUMNS,
    STEP_HEADERS,
)
from flight.output.durable import write_atomic
from planner.actions import Pose

RUN_INFO = "run.json"


class ResumeError(ValueError):
    """A run folder that cannot be resumed (one-line message)."""


@dataclass(frozen=True)
class LoggedReadings:
    """One step's rows of observations.csv, as logged (floats read back bit for bit).

    xy: ground points, m, (n, 2). z: heights, m, (n,). valid: the sensor's flag, (n,) bool.
    t: times, s, (n,). range_m: raw ranges, m, (n,). accepted: whether each reached the
    belief, (n,) bool. reason: "" where accepted, else the defence's reason, (n,) str.
    """

    xy: np.ndarray
    z: np.ndarray
    valid: np.ndarray
    t: np.ndarray
    range_m: np.ndarray
    accepted: np.ndarray
    reason: np.ndarray

    @classmethod
    def of(cls, rows: list[dict[str, Any]]) -> LoggedReadings:
        """From read_observations' records of one step."""
        return cls(np.array([[r["x"], r["y"]] for r in rows], dtype=float).reshape(-1, 2),
                   np.array([r["z"] for r in rows], dtype=float),
                   np.array([r["valid"] == 1 for r in rows], dtype=bool),
                   np.array([r["t"] for r in rows], dtype=float),
                   np.array([r["range_m"] for r in rows], dtype=float),
                   np.array([r["accepted"] == 1 for r in rows], dtype=bool),
                   np.array([r["reason"] for r in rows], dtype=str))

    @property
    def good(self) -> tuple[np.ndarray, np.ndarray]:
        """The accepted readings: (xy (k, 2), z (k,))."""
        return self.xy[self.accepted], self.z[self.accepted]

    @property
    def last_range(self) -> float:
        """The last finite range, m, or NaN (the defence's stuck check carries it on)."""
        finite = self.range_m[np.isfinite(self.range_m)]
        return float(finite[-1]) if len(finite) else math.nan

    def counts(self) -> dict[str, int]:
        """Rejected readings by reason (every reason, zeros included)."""
        return {r: int(np.sum(self.reason == r)) for r in REASONS}


@dataclass(frozen=True)
class LoggedStep:
    """One finished step of steps.csv. action_end: the chosen action's end pose. end: the
    estimated pose after it. reward, accumulated: as logged. planning_time_s, fit_time_s:
    wall times, s. readings: its rows of observations.csv. action_turn: the chosen action's
    heading change, rad (NaN in a log older than that column)."""

    step: int
    action_end: Pose
    end: Pose
    reward: float
    accumulated: float
    planning_time_s: float
    fit_time_s: float
    readings: LoggedReadings
    action_turn: float = math.nan


@dataclass(frozen=True)
class ResumeState:
    """Where a run stopped.

    step: steps finished (>= 0). start: the mission's start pose, or None when the flight
    was killed before it logged one (it then starts as a new flight would). steps: the
    finished steps, (step,). cut: the rows of step + 1, logged before a kill cut that step
    short, or None. rows: rows in observations.csv. rng_state: the planner Generator's state
    after the last finished step, or None. belief_state: the learned belief's state then
    (flight.mission.loop.belief_state), or None. telemetry_rejected: the telemetry the link
    refused, by reason, summed over every row of steps.csv (the start row included).
    """

    step: int
    start: Pose | None
    steps: tuple[LoggedStep, ...]
    cut: LoggedReadings | None
    rows: int
    rng_state: dict | None
    belief_state: dict | None = None
    telemetry_rejected: dict[str, int] = field(default_factory=dict)

    @property
    def pose(self) -> Pose | None:
        """The estimated pose after the last finished step (the start if none)."""
        return self.steps[-1].end if self.steps else self.start

    @property
    def path(self) -> np.ndarray:
        """The start and every finished step's end pose (x m, y m, heading rad), (step+1, 3)
        ((0, 3) without a start)."""
        poses = ([self.start] if self.start is not None else []) + [s.end for s in self.steps]
        return np.array([[p.x, p.y, p.heading] for p in poses], dtype=float).reshape(-1, 3)

    @property
    def xy(self) -> np.ndarray:
        """Every accepted reading's ground point (the cut-short step's included), m, (n, 2)."""
        return np.concatenate([r.good[0] for r in self._readings()] + [np.zeros((0, 2))])

    @property
    def z(self) -> np.ndarray:
        """Their heights, m, (n,)."""
        return np.concatenate([r.good[1] for r in self._readings()] + [np.zeros(0)])

    def _readings(self) -> list[LoggedReadings]:
        return [s.readings for s in self.steps] + ([self.cut] if self.cut is not None else [])


def _float(text: str, what: str, where: str) -> float:
    try:
        v = float(text)
    except (TypeError, ValueError):
        raise ResumeError(f"{where}: {what} is not a number: {text!r}") from None
    return v


def _int(text: str, what: str, where: str) -> int:
    try:
        return int(text)
    except (TypeError, ValueError):
        raise ResumeError(f"{where}: {what} is not an integer: {text!r}") from None


def _read_csv(path: Path) -> tuple[list[str], list[list[str]]]:
    if not path.is_file():
        raise ResumeError(f"cannot resume: no {path.name} in {path.parent}")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ResumeError(f"cannot read {path}: {exc}") from None
    if "\x00" in text:
        raise ResumeError(f"{path}: not a CSV log (NUL bytes)")
    try:
        rows = list(csv.reader(io.StringIO(text, newline="")))
    except csv.Error as exc:
        raise ResumeError(f"{path}: malformed CSV: {exc}") from None
    if not rows:
        raise ResumeError(f"{path}: empty log (no header)")
    return rows[0], rows[1:]


def _records(path: Path, headers: tuple[tuple[str, ...], ...]):
    """A log's header (one of `headers`) and its rows as (where, {column: text}) pairs,
    each row checked to have one field per column ("where" is path:line for errors)."""
    header, rows = _read_csv(path)
    if tuple(header) not in headers:
        raise ResumeError(f"{path}: unexpected header {','.join(header)[:80]!r}")

    def records():
        for line, row in enumerate(rows, start=2):
            where = f"{path}:{line}"
            if len(row) != len(header):
                raise ResumeError(f"{where}: expected {len(header)} fields, got {len(row)}")
            yield where, dict(zip(header, row, strict=True))

    return header, records()


def _json_object(text: str, what: str, where: str) -> dict | None:
    """A JSON object column, or None when empty."""
    if not text:
        return None
    try:
        value = json.loads(text)
    except json.JSONDecodeError:
        raise ResumeError(f"{where}: {what} is not JSON") from None
    if not isinstance(value, dict):
        raise ResumeError(f"{where}: {what} is not a JSON object")
    return value


def _counts(text: str, what: str, where: str) -> dict[str, int]:
    """A JSON object of counts (reason -> integer >= 0) column; {} when empty."""
    value = _json_object(text, what, where) or {}
    if not all(isinstance(v, int) and not isinstance(v, bool) and v >= 0
               for v in value.values()):
        raise ResumeError(f"{where}: {what} is not counts (integers >= 0)")
    return value


def read_steps(path: Path) -> list[dict[str, Any]]:
    """The rows of steps.csv, checked: header (STEP_COLUMNS, or an older version's
    STEP_COLUMNS_V2, whose rows then log no turn, or STEP_COLUMNS_V1, whose rows count no
    telemetry either), step numbers 0, 1, 2, ..., finite poses.
    No rows (the file missing, empty or only its header: a flight killed before it
    logged its start) is an empty list."""
    if not path.exists() or (path.is_file() and path.stat().st_size == 0):
        return []
    _, records = _records(path, STEP_HEADERS)
    out = []
    for where, rec in records:
        rec["step"] = _int(rec["step"], "step", where)
        if rec["step"] != len(out):
            raise ResumeError(f"{where}: step {rec['step']} out of order (expected {len(out)})")
        rec["decision"] = _int(rec["decision"], "decision", where)
        for key in (*STEP_COLUMNS[2:11], "fit_time_s"):
            rec[key] = _float(rec[key], key, where)
        chosen = ("action_end_x", "action_end_y", "action_end_heading", "accumulated")
        for key in ("end_x", "end_y", "end_heading", "reward", "planning_time_s",
                    "fit_time_s", *(chosen if rec["step"] else ())):
            if not math.isfinite(rec[key]):
                raise ResumeError(f"{where}: {key} is not finite")
        for key in ("rng_state", "belief_state"):
            rec[key] = _json_object(rec[key], key, where)
        rec["telemetry_rejected"] = _counts(rec.get("telemetry_rejected", ""),
                                            "telemetry_rejected", where)
        rec["action_turn"] = _float(rec.get("action_turn", "nan"), "action_turn", where)
        out.append(rec)
    return out


def read_observations(path: Path) -> tuple[list[str], list[dict[str, Any]]]:
    """The rows of observations.csv, checked against one of the known headers (no rows when
    the file is missing or empty: a flight killed before it opened its log)."""
    if not path.exists() or (path.is_file() and path.stat().st_size == 0):
        return [], []
    header, records = _records(path, (OBSERVATION_COLUMNS, SCREENED_COLUMNS))
    out = []
    for where, rec in records:
        rec["step"] = _int(rec["step"], "step", where)
        if rec["step"] < 1:
            raise ResumeError(f"{where}: step must be >= 1, got {rec['step']}")
        for key in ("t", "x", "y", "z", "range_m"):
            rec[key] = _float(rec[key], key, where)
        rec["valid"] = _int(rec["valid"], "valid", where)
        if rec["valid"] not in (0, 1):
            raise ResumeError(f"{where}: valid must be 0 or 1")
        if "accepted" in rec:
            rec["accepted"] = _int(rec["accepted"], "accepted", where)
            if rec["accepted"] not in (0, 1):
                raise ResumeError(f"{where}: accepted must be 0 or 1")
        else:
            rec["accepted"] = int(rec["valid"] == 1 and math.isfinite(rec["z"]))
        if "reason" not in rec:
            rec["reason"] = "" if rec["accepted"] else "invalid"
        elif rec["accepted"] != (rec["reason"] == ""):
            raise ResumeError(f"{where}: reason {rec['reason']!r} disagrees with accepted")
        elif rec["reason"] and rec["reason"] not in REASONS:
            raise ResumeError(f"{where}: unknown reason {rec['reason']!r}")
        if rec["accepted"] and not all(math.isfinite(rec[k]) for k in ("x", "y", "z")):
            raise ResumeError(f"{where}: an accepted observation is not finite")
        out.append(rec)
    return header, out


def load_resume(run_dir: str | Path) -> ResumeState:
    """Where the run in `run_dir` stopped (see the module docstring)."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ResumeError(f"cannot resume: {run_dir} is not a run folder")
    steps = read_steps(run_dir / "steps.csv")
    obs_header, obs = read_observations(run_dir / "observations.csv")
    done = len(steps) - 1
    if done >= 1 and not obs_header:  # both logs are opened before the first step
        raise ResumeError(f"{run_dir}: steps.csv has {done} finished steps but "
                          f"observations.csv is missing or empty: their readings are lost, "
                          f"so the flight cannot be resumed (fly it again into another --out)")
    if not steps and obs:
        raise ResumeError(f"{run_dir}: observations.csv has readings but steps.csv has no "
                          f"start row (step 0)")
    late = [r["step"] for r in obs if r["step"] > done + 1]
    if late:
        raise ResumeError(f"{run_dir}: observations.csv has step {late[0]} but steps.csv "
                          f"ends at step {max(done, 0)}")
    if any(b["step"] < a["step"] for a, b in zip(obs, obs[1:], strict=False)):
        raise ResumeError(f"{run_dir}: observations.csv is not in step order")
    by_step: dict[int, list[dict[str, Any]]] = {}
    for rec in obs:
        by_step.setdefault(rec["step"], []).append(rec)
    finished = tuple(
        LoggedStep(s["step"], Pose(s["action_end_x"], s["action_end_y"],
                                   s["action_end_heading"]),
                   Pose(s["end_x"], s["end_y"], s["end_heading"]), s["reward"],
                   s["accumulated"], s["planning_time_s"], s["fit_time_s"],
                   LoggedReadings.of(by_step.get(s["step"], [])), s["action_turn"])
        for s in steps[1:])
    cut = by_step.get(done + 1)
    start = Pose(steps[0]["end_x"], steps[0]["end_y"], steps[0]["end_heading"]) if steps \
        else None
    last = steps[-1] if steps else {"rng_state": None, "belief_state": None}
    telemetry: Counter = Counter()
    for s in steps:
        telemetry.update(s["telemetry_rejected"])
    return ResumeState(step=max(done, 0), start=start, steps=finished,
                       cut=LoggedReadings.of(cut) if cut else None, rows=len(obs),
                       rng_state=last["rng_state"], belief_state=last["belief_state"],
                       telemetry_rejected=dict(telemetry))


# --- run.json ------------------------------------------------------------------------------------
def write_run_info(run_dir: str | Path, info: dict[str, Any]) -> None:
    """run.json: what `--resume` needs to fly the same mission again."""
    write_atomic(Path(run_dir) / RUN_INFO, json.dumps(info, indent=2) + "\n")


def read_run_info(run_dir: str | Path) -> dict[str, Any]:
    """run.json as a dict with keys config (dict), link (kinematic, twin or the MAVLink
    address flown) and faults (list of str)."""
    path = Path(run_dir) / RUN_INFO
    if not path.is_file():
        raise ResumeError(f"cannot resume: no run.json in {run_dir}")
    try:
        info = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ResumeError(f"{path}: malformed run.json: {exc}") from None
    if (not isinstance(info, dict) or not isinstance(info.get("config"), dict)
            or not _is_link(info.get("link"))
            or not isinstance(info.get("faults", []), list)
            or not all(isinstance(f, str) for f in info.get("faults", []))):
        raise ResumeError(f"{path}: run.json needs config (object), link (kinematic, twin or "
                          f"a MAVLink address) and faults (list of strings)")
    return info


def _is_link(link: Any) -> bool:
    """Whether `link` names a link `bopomdp fly --link` takes."""
    if link in ("kinematic", "twin"):
        return True
    if not isinstance(link, str):
        return False
    from flight.links.mavlink.connection import parse_link_spec  # lazily: the mavlink extra

    try:
        parse_link_spec(link)
    except ValueError:
        return False
    return True
