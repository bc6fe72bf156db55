"""A fault campaign's run folder, crash-safe and resumable as an experiment's is
(flight.experiments.run): campaign.json records the campaign (its cases, seeds and mission
settings) before any run, and runs.jsonl gets one JSON line per finished run
(flight.experiments.campaign.RunOutcome), appended and fsynced as each finishes
(flight.output.durable). Floats are written with repr, NaN and infinities included, so
they read back bit for bit. A line cut short by a kill is dropped when the folder is
resumed; `bopomdp faults --resume DIR` runs only the runs without a line and then writes
the tables an uninterrupted campaign writes.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

from flight.config import ConfigError, record_differences
from flight.output.durable import AppendLog, read_json_lines, write_json

CAMPAIGN_FILE = "campaign.json"
OUTCOMES_FILE = Path("runs.jsonl")


@dataclass(frozen=True)
class CampaignSpec:
    """What a campaign runs: cases (each fault spec's text, in order), seeds (0..seeds-1),
    and each mission's steps, MCTS iterations and depth, and the crash clearance (m)."""

    cases: tuple[str, ...]
    seeds: int
    steps: int
    iterations: int
    depth: int
    clearance: float

    def record(self) -> dict[str, Any]:
        return {**asdict(self), "cases": list(self.cases)}

    @classmethod
    def read(cls, folder: Path) -> CampaignSpec:
        """The spec campaign.json in `folder` records (ConfigError, one line, if none or
        malformed)."""
        path = folder / CAMPAIGN_FILE
        if not path.is_file():
            raise ConfigError(f"cannot resume {folder}: no {CAMPAIGN_FILE} (not a campaign's "
                              f"folder)")
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
            kwargs = {f.name: doc[f.name] for f in fields(cls)}
            if not (isinstance(kwargs["cases"], list)
                    and all(isinstance(c, str) for c in kwargs["cases"])):
                raise TypeError("cases is not a list of texts")
            spec = cls(**{**kwargs, "cases": tuple(kwargs["cases"])})
        except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError) as exc:
            raise ConfigError(f"{path}: malformed {CAMPAIGN_FILE} ({type(exc).__name__}: "
                              f"{exc})") from None
        return spec

    def write(self, folder: Path) -> None:
        write_json(folder / CAMPAIGN_FILE, self.record())

    def check_resumes(self, recorded: CampaignSpec, folder: Path) -> None:
        """ConfigError naming every key where this (the flags) differs from `recorded`."""
        diffs = record_differences(recorded.record(), self.record())
        if diffs:
            raise ConfigError(f"cannot resume {folder}: the flags change {'; '.join(diffs)} "
                              f"(a resumed campaign is the recorded one)")


OUTCOME_FIELDS = {"fault": str, "seed": int, "status": str, "rejected": int,
                  "produced": int, "logged": int, "rmse": float, "min_clearance": float}


def check_outcome(rec: Any) -> None:
    """ValueError saying what is wrong unless `rec` is an outcome line."""
    if not isinstance(rec, dict):
        raise ValueError("not a JSON object")
    for key, kind in OUTCOME_FIELDS.items():
        value = rec.get(key)
        ok = (isinstance(value, (int, float)) if kind is float else isinstance(value, kind))
        if not ok or isinstance(value, bool):
            raise ValueError(f"{key!r} missing or not a {kind.__name__}")


class OutcomeLog:
    """runs.jsonl in a campaign's folder. Opening an existing one drops a last line
    cut short by a kill and checks every other (ConfigError naming the line); `finished`
    maps (fault, seed) to its record."""

    def __init__(self, folder: Path) -> None:
        self.path = folder / OUTCOMES_FILE
        self.finished: dict[tuple[str, int], dict[str, Any]] = {}
        if self.path.exists():
            for rec in read_json_lines(self.path, check_outcome, "a run's outcome"):
                self.finished[(rec["fault"], rec["seed"])] = rec
        self._log = AppendLog(self.path)

    def check_planned(self, planned: set[tuple[str, int]], folder: Path) -> None:
        """ConfigError unless every logged run is one of `planned` (fault text, seed)."""
        for fault, seed in self.finished:
            if (fault, seed) not in planned:
                raise ConfigError(f"cannot resume {folder}: {OUTCOMES_FILE} holds {fault} seed "
                                  f"{seed}, which its {CAMPAIGN_FILE} does not plan")

    def append(self, rec: dict[str, Any]) -> None:
        """Write one outcome's line and make it durable before returning."""
        self._log.append(json.dumps(rec, allow_nan=True) + "\n")
        self.finished[(rec["fault"], rec["seed"])] = rec

    def close(self) -> None:
        self._log.close()
