"""`RunPlan`: everything a run folder runs (one experiment, or a sweep's cells), and its
config.json, so that `--resume DIR` alone rebuilds it."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from flight.config import ConfigError
from flight.experiments.config import Cell, ExperimentConfig, SweepSpec
from flight.experiments.executors import Job
from flight.mission.build import terrain_digest

FORMAT = "bopomdp-run/1"
CONFIG_FILE = "config.json"


def terrain_digests(cells) -> dict[str, str]:
    """The SHA-256 of every terrain file (height map, mesh) the cells fly, by the name
    their missions give it (terrain_digest)."""
    names = dict.fromkeys(cell.config.mission.terrain for cell in cells)
    return {name: digest for name in names if (digest := terrain_digest(name)) is not None}


def check_terrain_files(doc: dict[str, Any], plan: RunPlan, folder: Path) -> None:
    """ConfigError if a terrain file config.json (`doc`) recorded has changed (a config.json
    of an older version, without the digests, is not checked)."""
    recorded = doc.get("terrain_files")
    if not isinstance(recorded, dict):
        return
    now = terrain_digests(plan.cells)
    for name, digest in recorded.items():
        if now.get(name) != digest:
            raise ConfigError(f"cannot resume {folder}: the terrain file {name} has changed "
                              f"(or gone) since the run started (its SHA-256 differs): the "
                              f"runs left would fly another map than the runs done")


def _as_json(value: Any) -> Any:
    """What `value` reads back as from JSON (tuples become lists)."""
    return json.loads(json.dumps(value))


@dataclass(frozen=True)
class RunPlan:
    """cells: the experiments, in output order. sweep: the spec they came from, or None for
    a single experiment (one cell named "")."""

    cells: tuple[Cell, ...]
    sweep: SweepSpec | None = None

    @classmethod
    def single(cls, config: ExperimentConfig) -> RunPlan:
        return cls((Cell("", config),))

    @classmethod
    def of_sweep(cls, spec: SweepSpec) -> RunPlan:
        return cls(tuple(spec.cells()), spec)

    def record(self) -> dict[str, Any]:
        """config.json's content."""
        files = {"terrain_files": terrain_digests(self.cells)}
        if self.sweep is not None:
            return {"format": FORMAT, "kind": "sweep", "sweep": _as_json(self.sweep.to_dict()),
                    **files}
        return {"format": FORMAT, "kind": "experiment",
                "experiment": _as_json(self.cells[0].config.record()), **files}

    @classmethod
    def from_record(cls, doc: dict[str, Any], source: str) -> RunPlan:
        if not isinstance(doc, dict) or doc.get("format") != FORMAT:
            raise ConfigError(f"{source}: not a bopomdp run config (format {FORMAT} expected)")
        if doc.get("kind") == "sweep":
            return cls.of_sweep(SweepSpec.from_dict(doc.get("sweep", {}), source))
        return cls.single(ExperimentConfig.from_record(doc.get("experiment", {}), source))

    def jobs(self, fail: dict[tuple[str, int], tuple[int, bool]] | None = None) -> list[Job]:
        """Every (cell, planner, trial), in output order; `fail`: injected failures
        (flight.experiments.executors.parse_fail_env)."""
        fail = fail or {}
        jobs = []
        for c in self.cells:
            for p in c.config.planners:
                for t in range(c.config.trials):
                    times, crash = fail.get((p, t), (0, False))
                    jobs.append(Job(c.name, c.config, p, t, fail_attempts=times, crash=crash))
        return jobs


def read_plan(folder: str | Path) -> RunPlan:
    """The RunPlan recorded in a run folder's config.json (ConfigError if there is none)."""
    path = Path(folder) / CONFIG_FILE
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"cannot resume {folder}: no {CONFIG_FILE} (not a run folder)") \
            from None
    except OSError as exc:  # a folder in its place, say: the OS's words alone
        raise ConfigError(f"cannot resume {folder}: unreadable {CONFIG_FILE}: "
                          f"{exc.strerror or exc}") from None
    except ValueError as exc:
        raise ConfigError(f"cannot resume {folder}: unreadable {CONFIG_FILE}: {exc}") \
            from None
    plan = RunPlan.from_record(doc, str(path))
    check_terrain_files(doc, plan, Path(folder))
    return plan
