"""A flight's logs in its run folder, written as the flight goes (flight.mission.resume
reads them back):

- observations.csv: one row per range reading as it arrives (OBSERVATION_COLUMNS; with a
  defence, SCREENED_COLUMNS: whether the reading reached the belief and why not);
- steps.csv: one row per finished step (STEP_COLUMNS), after that step's observations:
  step (0 = the start pose, before any action), the planner's decision (index of the chosen
  candidate, and the chosen action's end pose), the estimated end pose, reward, accumulated
  reward, planning wall time, the planner Generator's state (JSON) so a resumed planner
  draws what it would have drawn, the learned belief's state (JSON: kernel log parameters,
  noise variance, prior mean, fit count; empty with fixed hyper-parameters) so a resumed
  belief is the one the flight had, the learner's wall time after the step, and the
  telemetry the link refused during the step (JSON counts by reason: a MAVLink link's
  checks; empty when none), so a resumed flight's summary counts them over the whole flight,
  and the chosen action's turn (rad), so a resumed flight flies a continuous planner's turn
  again exactly (its end pose alone does not give the turn to the last bit).
  A steps.csv of an older version, without the last column or the last two
  (STEP_COLUMNS_V2, STEP_COLUMNS_V1), is read and continued in its own columns.

Both are appended a step at a time, fsynced (flight.output.durable): a crash loses nothing
measured. A full disk (ENOSPC, EFBIG under a file-size limit, EDQUOT) is a failsafe,
`DiskFull` (status `disk_full`; a disk turned read-only, EROFS, `disk_read_only`; a failing
one, EIO, `disk_error`): the mission holds and stops, the caller lands, and every row
written before stays whole. Floats are written with repr, so they read back bit for bit. Every
column is in docs/formats.md.
"""

from __future__ import annotations

import csv
import errno
import io
import json
import math
from pathlib import Path

from flight.links.failsafe import FailsafeError
from flight.links.protocol import RangeSamples
from flight.output.durable import (
    DISK_REFUSED_ERRNOS,
    AppendLog,
    disk_status,
    os_error_text,
    write_atomic,
)
from planner.actions import Pose

OBSERVATION_COLUMNS = ("step", "t", "x", "y", "z", "range_m", "valid")
SCREENED_COLUMNS = (*OBSERVATION_COLUMNS, "accepted", "reason")
STEP_COLUMNS = ("step", "decision", "action_end_x", "action_end_y", "action_end_heading",
                "end_x", "end_y", "end_heading", "reward", "accumulated", "planning_time_s",
                "rng_state", "belief_state", "fit_time_s", "telemetry_rejected",
                "action_turn")
# steps.csv before it logged the chosen turn, and before that the telemetry refusals (both
# still read and continued as they are).
STEP_COLUMNS_V2 = STEP_COLUMNS[:-1]
STEP_COLUMNS_V1 = STEP_COLUMNS[:-2]
STEP_HEADERS = (STEP_COLUMNS, STEP_COLUMNS_V2, STEP_COLUMNS_V1)



class LogMismatch(ValueError):
    """An existing log whose columns are not the ones this flight writes."""


class DiskFull(FailsafeError):
    """A log could not be written: the disk (or the file-size limit, or the quota) is full,
    or it turned read-only or failing (DISK_REFUSED_ERRNOS: the same failsafe, its status
    named by the errno: durable.disk_status). The refused rows were cut back; what was
    written before is whole."""

    status = "disk_full"

    def __init__(self, message: str, err: int = errno.ENOSPC) -> None:
        super().__init__(message)
        self.status = disk_status(err)


def _append(log: AppendLog, text: str) -> None:
    """log.append(text), a full disk raised as DiskFull (a failsafe: hold, stop, land)."""
    try:
        log.append(text)
    except OSError as exc:
        if exc.errno not in DISK_REFUSED_ERRNOS:  # full, read-only, failing
            raise
        raise DiskFull(f"writing {log.path.name}: {os_error_text(exc)}", exc.errno) from None


def _csv_line(rows: list[list]) -> str:
    buf = io.StringIO()
    csv.writer(buf).writerows(rows)
    return buf.getvalue()


def _existing_header(path: Path) -> tuple[str, ...] | None:
    """The header row of an existing, non-empty log at `path` (None for a new one)."""
    if not (path.exists() and path.stat().st_size > 0):
        return None
    with path.open(newline="") as fh:
        return tuple(next(csv.reader(fh), ()))


def _mismatch(path: Path, header: tuple[str, ...], whose: str,
              columns: tuple[str, ...]) -> LogMismatch:
    return LogMismatch(f"{path}: its columns {','.join(header)[:60]!r} are not "
                       f"{whose} {','.join(columns)!r}")


class ObservationLog:
    """observations.csv: the rows of each action's readings, appended in one durable write
    per action (columns OBSERVATION_COLUMNS, or SCREENED_COLUMNS when `screened`)."""

    def __init__(self, path: str | Path, screened: bool = False) -> None:
        path = Path(path)
        self.columns = SCREENED_COLUMNS if screened else OBSERVATION_COLUMNS
        header = _existing_header(path)
        if header is not None and header != self.columns:
            raise _mismatch(path, header, "this mission's", self.columns)
        self._log = AppendLog(path, _csv_line([list(self.columns)]))
        self.path = self._log.path

    def write(self, step: int, samples: RangeSamples, screening=None) -> None:
        """Append one action's rows (with `screening`, a flight.mission.defence.Screening:
        the accepted and reason columns)."""
        rows = []
        for i in range(len(samples.z)):
            row = [step, repr(float(samples.t[i])), repr(float(samples.xy[i, 0])),
                   repr(float(samples.xy[i, 1])), repr(float(samples.z[i])),
                   repr(float(samples.range_m[i])), int(bool(samples.valid[i]))]
            if self.columns is SCREENED_COLUMNS:
                row += [int(bool(screening.accepted[i])), screening.reason[i]]
            rows.append(row)
        _append(self._log, _csv_line(rows))

    def close(self) -> None:
        self._log.close()


class StepLog:
    """steps.csv: one row per finished step (columns STEP_COLUMNS; an existing log of an
    older version goes on in its own columns, STEP_COLUMNS_V2 or STEP_COLUMNS_V1)."""

    def __init__(self, path: str | Path) -> None:
        path = Path(path)
        header = _existing_header(path)
        if header is not None and header not in STEP_HEADERS:
            raise _mismatch(path, header, "a steps log's", STEP_COLUMNS)
        self.columns = header or STEP_COLUMNS
        self._log = AppendLog(path, ",".join(STEP_COLUMNS) + "\r\n")
        self.path = self._log.path

    def write(self, step: int, end: Pose, reward: float = 0.0, accumulated: float = 0.0,
              planning_time_s: float = 0.0, decision: int = -1,
              action_end: Pose | None = None, rng_state: dict | None = None,
              belief_state: dict | None = None, fit_time_s: float = 0.0,
              telemetry_rejected: dict[str, int] | None = None,
              action_turn: float = math.nan) -> None:
        a = action_end if action_end is not None else Pose(math.nan, math.nan, math.nan)
        row = [int(step), int(decision), repr(float(a.x)), repr(float(a.y)),
               repr(float(a.heading)), repr(float(end.x)), repr(float(end.y)),
               repr(float(end.heading)), repr(float(reward)), repr(float(accumulated)),
               repr(float(planning_time_s)), json.dumps(rng_state) if rng_state else "",
               json.dumps(belief_state) if belief_state else "", repr(float(fit_time_s))]
        if self.columns != STEP_COLUMNS_V1:
            row.append(json.dumps(telemetry_rejected, sort_keys=True)
                       if telemetry_rejected else "")
        if self.columns == STEP_COLUMNS:
            row.append(repr(float(action_turn)))
        _append(self._log, _csv_line([row]))

    def close(self) -> None:
        self._log.close()


def drop_rows_after(path: str | Path, step: int) -> None:
    """Rewrite observations.csv without its rows of steps after `step` (those of a step a
    kill cut short, which a replayable link flies and logs again), atomically; the rows
    kept are the same bytes."""
    path = Path(path)
    lines = path.read_bytes().splitlines(keepends=True)
    kept = lines[:1] + [ln for ln in lines[1:] if int(ln.split(b",", 1)[0]) <= step]
    write_atomic(path, b"".join(kept))
