"""What an experiment is: `ExperimentConfig` (trials x planners of one mission) and
`SweepSpec` (a grid of experiments), validated by flight.config's rules.

A sweep file (TOML):

    terrains = ["two_pits", "hills"]    # required: terrain names or files
    kappas = [1.0, 5.0]                 # required: Eq. traj_val_belief kappa
    depths = [3, 5]                     # required: MCTS look-ahead, actions
    planners = ["random", "myopic", "bopomdp"]   # required: every cell runs each
    sigmas = ["std", "var"]             # optional, default ["std"]
    sizes = ["10x10", "20x20"]          # optional: terrain sizes (default: the terrain's)
    amplitudes = [0.5, 1.0, 2.0]        # optional: terrain height scales (default 1)
    hypers = ["fixed", "learned"]       # optional: the belief's hyper-parameters
    trials = 50                         # optional, per planner and cell (default 50)
    link = "twin"                       # optional: kinematic (default) or twin
    steps = 50                          # optional, actions per trial (default 50)
    seed = 0                            # optional (default 0)
    [mission]                           # optional: other MissionConfig keys for all cells
    iterations = 300

The cells are terrains x sizes x amplitudes x kappas x depths x sigmas x hypers, in that
order; an optional axis left out is not part of the cells' names and takes the [mission]
table's value (or MissionConfig's default). Every cell uses the same seed, so trial i
starts from the same pose in every cell (paired comparisons).
"""

from __future__ import annotations

import itertools
import math
import os
import re
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from flight.config import (
    ConfigError,
    Rule,
    integer,
    items,
    load_toml,
    number,
    one_of,
    optional,
    reject_unknown,
    required,
    setting,
    text,
    validate,
)
from flight.limits import MAX_DEPTH, MAX_RUNS, MAX_SEED, MAX_STEPS, MAX_TRIALS, MAX_WORKERS
from flight.mission.config import HYPER_MODES, TERRAIN_SIZE, MissionConfig, parse_terrain_size
from planner.planners import PLANNERS
from planner.reward import SIGMA_READINGS

# The paper's four planners and the myopic explorer of Figure compTraj, so the default
# experiment tests all four claims (flight/experiments/claims.py).
DEFAULT_PLANNERS = ("random", "sbo", "myopic", "bopomdp", "explorer")
# The experiment's defaults where they differ from MissionConfig's: the paper's second
# experiment (two_pits, 50 steps, kappa 5, its fixed unit kernel) with the pits twice as
# deep, the regime of the README's sweep where the most of the paper's claims hold (a and
# d; at the paper's depth only a). Figure compTraj's first experiment for --figure
# behaviour.
EXPERIMENT_DEFAULTS = {"terrain": "two_pits", "steps": 50, "kappa": 5.0, "terrain_scale": 2.0,
                       "hyper": "fixed"}
BEHAVIOUR_DEFAULTS = {"terrain": "diagonal", "steps": 35, "kappa": 5.0}
DEFAULT_TRIALS = 50
EXPERIMENT_LINKS = ("kinematic", "twin")
# Here, not in executors (which uses them): the command's --help lists them without
# importing the pools and the trial.
EXECUTORS = ("local", "ray")
PLANNER_NAMES = items(one_of(lambda: PLANNERS, "planner"), "planner names")
MISSION = Rule("a MissionConfig", lambda v: isinstance(v, MissionConfig))


@dataclass(frozen=True)
class ExperimentConfig:
    """Trials x planners of one experiment; validated when built.

    mission: the flight every trial makes (its `planner` field is replaced per run).
    planners: planner names, in output order.
    trials: trials per planner (> 0).
    workers: worker processes (> 0), or None for every core.
    pit_radius: a trial "sampled a pit" if some observation lies within this many metres of
        the pit's centre; None for a tenth of the terrain's smaller side (1 m on two_pits).
    link: "kinematic" (the paper's ideal point robot, default) or "twin" (the MuJoCo twin:
        a Kalman-filtered pose, the cone rangefinder, tracking errors; far slower).
    """

    mission: MissionConfig = setting(None, MISSION)
    planners: tuple[str, ...] = setting(DEFAULT_PLANNERS, PLANNER_NAMES)
    trials: int = setting(DEFAULT_TRIALS, integer(1, high=MAX_TRIALS))
    workers: int | None = setting(None, optional(integer(1, high=MAX_WORKERS)))
    pit_radius: float | None = setting(None, optional(number(0, strict=True)))
    link: str = setting("kinematic", one_of(EXPERIMENT_LINKS))

    def __post_init__(self) -> None:
        if self.mission is None:
            object.__setattr__(self, "mission", MissionConfig(**EXPERIMENT_DEFAULTS))
        validate(self)
        self.mission.check_readings(self.link)
        if "exhaustive" in self.planners:
            self.mission.check_exhaustive()

    @property
    def n_workers(self) -> int:
        return self.workers if self.workers is not None else (os.cpu_count() or 1)

    def record(self) -> dict[str, Any]:
        """Its result-defining fields, as config.json and summary.json hold them."""
        return {"mission": asdict(self.mission), "planners": list(self.planners),
                "trials": self.trials, "pit_radius": self.pit_radius, "link": self.link}

    @classmethod
    def from_record(cls, doc: dict[str, Any], source: str) -> ExperimentConfig:
        """Back from `record()`'s mapping; ConfigError naming `source` if it is not one."""
        try:
            return cls(mission=MissionConfig.from_dict(doc["mission"], source=source),
                       planners=tuple(doc["planners"]), trials=doc["trials"],
                       pit_radius=doc.get("pit_radius"), link=doc.get("link", "kinematic"))
        except (KeyError, TypeError) as exc:
            raise ConfigError(f"{source}: not a bopomdp run config ({exc})") from None


def slug(text_: str) -> str:
    """A folder-name-safe form of a terrain name or file (its stem)."""
    stem = Path(text_).stem if ("/" in text_ or "." in text_) else text_
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", stem).strip("-") or "terrain"


@dataclass(frozen=True)
class Cell:
    """One point of the grid: its folder name and the experiment run there ("" = the run
    folder itself, for a single experiment)."""

    name: str
    config: ExperimentConfig


SWEEP_KEYS = ("terrains", "kappas", "depths", "planners", "sigmas", "sizes", "amplitudes",
              "hypers", "trials", "steps", "seed", "link", "mission")
REQUIRED_SWEEP_KEYS = ("terrains", "kappas", "depths", "planners")
# Mission keys a sweep sets itself, so its [mission] table may not.
GRID_MISSION_KEYS = ("terrain", "kappa", "depth", "sigma", "planner", "steps", "seed")
# The optional axes and the mission key each sets (then [mission] may not set it).
OPTIONAL_AXES = {"sizes": "terrain_size", "amplitudes": "terrain_scale", "hypers": "hyper"}
SIZE = Rule("a terrain size", lambda v: TERRAIN_SIZE.test(parse_terrain_size(v)) and v is not None,
            lambda v: TERRAIN_SIZE.convert(parse_terrain_size(v)))


@dataclass(frozen=True)
class SweepSpec:
    """A grid of experiments; validated when built (ConfigError, one line).

    terrains, kappas, depths, sigmas: the grid axes (cells = their product, in this order),
    with the optional axes sizes (terrain_size), amplitudes (terrain_scale) and hypers
    (hyper) when given (None: not an axis).
    planners: run in every cell. trials: per planner and cell. steps: actions per trial.
    seed: of every cell. link: what every trial flies (ExperimentConfig.link). mission:
    other MissionConfig keys shared by every cell, as sorted (key, value) pairs.
    """

    terrains: tuple[str, ...] = required(items(text("a name or a file"), "names"))
    kappas: tuple[float, ...] = required(items(number(0), "non-negative numbers"))
    depths: tuple[int, ...] = required(items(integer(1, high=MAX_DEPTH),
                                             f"positive integers, at most {MAX_DEPTH}"))
    planners: tuple[str, ...] = required(PLANNER_NAMES)
    sigmas: tuple[str, ...] = setting(("std",), items(one_of(SIGMA_READINGS), "sigmas"))
    sizes: tuple[tuple[float, float], ...] | None = setting(
        None, optional(items(SIZE, "terrain sizes (WxD in metres)")))
    amplitudes: tuple[float, ...] | None = setting(
        None, optional(items(number(0, strict=True), "positive height scales")))
    hypers: tuple[str, ...] | None = setting(None, optional(items(one_of(HYPER_MODES),
                                                                  "hyper modes")))
    trials: int = setting(DEFAULT_TRIALS, integer(1, high=MAX_TRIALS))
    steps: int = setting(50, integer(1, high=MAX_STEPS))
    seed: int = setting(0, integer(0, high=MAX_SEED))
    link: str = setting("kinematic", one_of(EXPERIMENT_LINKS))
    mission: tuple[tuple[str, Any], ...] = field(default=())

    def __post_init__(self) -> None:
        validate(self)
        axes = (self.terrains, self.sizes or (None,), self.amplitudes or (None,), self.kappas,
                self.depths, self.sigmas, self.hypers or (None,))
        cells = math.prod(len(a) for a in axes)
        if cells * len(self.planners) * self.trials > MAX_RUNS:  # before any cell is built
            raise ConfigError(f"the sweep has {cells:,} cells x {len(self.planners)} planners "
                              f"x {self.trials:,} trials = "
                              f"{cells * len(self.planners) * self.trials:,} runs, more than "
                              f"the limit of {MAX_RUNS:,} (flight.limits): split it or "
                              f"shorten its lists")
        self.cells()  # every cell's MissionConfig and ExperimentConfig validate

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "sweep") -> SweepSpec:
        """From a parsed sweep file; ConfigError naming the file and the key on bad input."""
        reject_unknown(data, SWEEP_KEYS, source, "sweep key")
        for key in REQUIRED_SWEEP_KEYS:
            if key not in data:
                raise ConfigError(f"{source}: missing sweep key {key!r}")
        mission = data.get("mission", {})
        if not isinstance(mission, dict):
            raise ConfigError(f"{source}: [mission] must be a table of MissionConfig keys")
        known = {f.name for f in fields(MissionConfig)}
        # (an axis recorded as null in config.json is no axis: its key may be in [mission])
        grid_keys = GRID_MISSION_KEYS + tuple(k for axis, k in OPTIONAL_AXES.items()
                                              if data.get(axis) is not None)
        for key in mission:
            if key in grid_keys:
                raise ConfigError(f"{source}: [mission] may not set {key!r} (a sweep key "
                                  f"sets it)")
            if key not in known:
                raise ConfigError(f"{source}: unknown mission key {key!r} in [mission]")
        values = {k: v for k, v in data.items() if k != "mission"}
        pairs = tuple(sorted((k, tuple(v) if isinstance(v, list) else v)
                             for k, v in mission.items()))
        try:
            return cls(**values, mission=pairs)
        except ConfigError as exc:
            raise ConfigError(f"{source}: {exc}") from None

    @classmethod
    def from_toml(cls, path: str | Path) -> SweepSpec:
        return cls.from_dict(load_toml(path), source=str(path))

    def to_dict(self) -> dict[str, Any]:
        """The sweep file's keys (JSON-ready), as recorded in config.json."""
        d = asdict(self)
        d["mission"] = {k: list(v) if isinstance(v, tuple) else v for k, v in self.mission}
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    def cells(self) -> list[Cell]:
        """Every cell, terrains x sizes x amplitudes x kappas x depths x sigmas x hypers;
        names unique folder names (an optional axis only named when given)."""
        grid = list(itertools.product(self.terrains, self.sizes or (None,),
                                      self.amplitudes or (None,), self.kappas, self.depths,
                                      self.sigmas, self.hypers or (None,)))

        def name(terrain, size, amp, kappa, depth, sigma, hyper) -> str:
            parts = [slug(terrain)]
            if size is not None:
                parts.append(f"size{size[0]:g}x{size[1]:g}")
            if amp is not None:
                parts.append(f"amp{amp:g}")
            parts += [f"kappa{kappa:g}", f"depth{depth}", sigma]
            if hyper is not None:
                parts.append(hyper)
            return "_".join(parts)

        names = [name(*g) for g in grid]
        if len(set(names)) != len(names):  # e.g. two terrain files with the same stem
            names = [f"{i:02d}_{n}" for i, n in enumerate(names)]
        out = []
        for cell_name, (terrain, size, amp, kappa, depth, sigma, hyper) in zip(
                names, grid, strict=True):
            axes = {k: v for k, v in (("terrain_size", size), ("terrain_scale", amp),
                                      ("hyper", hyper)) if v is not None}
            mission = MissionConfig(**{**dict(self.mission), **axes, "terrain": terrain,
                                       "kappa": kappa, "depth": depth, "sigma": sigma,
                                       "steps": self.steps, "seed": self.seed})
            out.append(Cell(cell_name, ExperimentConfig(mission=mission,
                                                        planners=self.planners,
                                                        trials=self.trials, link=self.link)))
        return out
