"""`MissionConfig`: everything that defines one mapping flight, validated when built.

A mission can be given as a flat TOML file of these keys (`MissionConfig.from_toml`);
command-line flags override it. Every value is checked by flight.config's rules: an unknown
key, a wrong type or an out-of-range value is a one-line ConfigError naming the key.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from flight.config import (
    ConfigError,
    Rule,
    from_mapping,
    integer,
    is_number,
    load_toml,
    number,
    one_of,
    optional,
    setting,
    text,
    validate,
    vector,
)
from flight.limits import (
    MAX_ACTION_S,
    MAX_DEPTH,
    MAX_EXHAUSTIVE_NODES,
    MAX_GRID,
    MAX_ITERATIONS,
    MAX_KAPPA,
    MAX_LENGTH_M,
    MAX_RANGE_RATE_HZ,
    MAX_READINGS,
    MAX_READINGS_SPARSE,
    MAX_REFIT_EVERY,
    MAX_SAMPLES,
    MAX_SEED,
    MAX_STEPS,
    MAX_VARIANCE_M2,
    MIN_LENGTHSCALE_M,
    MIN_TURN_DEG,
)
from planner.actions import MAX_TURN_DEG, turns_up_to
from planner.bo_mcts import ActionBO
from planner.hyper import MEAN_MODELS
from planner.kernels import KERNELS
from planner.planners import PLANNERS
from planner.reward import REWARD_UNITS, SIGMA_READINGS
from twin.models.terrain_gen import TerrainError, parse_size


def parse_terrain_size(value: Any) -> Any:
    """terrain_size as given: WIDTHxDEPTH text is parsed, anything else kept for the rule."""
    if isinstance(value, str):
        try:
            return parse_size(value)
        except TerrainError:
            return value
    return value


TERRAIN_SIZE = optional(vector(2, number(0, strict=True), "two positive lengths in metres"))
START = optional(vector(3, number(), "(x, y, heading)"))
# Lengths (m) and variances (m^2) within flight.limits: their squares stay finite.
LENGTH = number(-MAX_LENGTH_M, what=f"a finite number of metres within +-{MAX_LENGTH_M:g} "
                                    f"(flight.limits)", high=MAX_LENGTH_M)
POSITIVE_LENGTH = number(0, strict=True, high=MAX_LENGTH_M)
VARIANCE = number(0, strict=True, high=MAX_VARIANCE_M2)
LENGTHSCALE = number(MIN_LENGTHSCALE_M, high=MAX_LENGTH_M)
VARIANCE_BOUNDS = vector(2, VARIANCE, f"two positive numbers (low, high), at most "
                                      f"{MAX_VARIANCE_M2:g} (flight.limits)")
LENGTHSCALE_BOUNDS = vector(2, LENGTHSCALE, f"two numbers (low, high) from "
                                            f"{MIN_LENGTHSCALE_M:g} to {MAX_LENGTH_M:g} m "
                                            f"(flight.limits)")
HYPER_MODES = ("fixed", "learned")
BELIEFS = ("exact", "local", "sparse")


MIN_SPEED = 0.05  # m/s: 20 s a metre; the twin tracks each spline at 500 Hz
# The MissionConfig keys `fly` and `experiment` both take as flags of the same name.
LEARNING_FLAGS = ("hyper", "mean_model", "refit_every", "first_fit_span", "terrain_scale",
                  "reward_units", "belief", "samples_per_action", "reward_points", "range_rate_hz",
                  "max_turn_deg", "discrete_turn_deg", "widen_k", "widen_batch")
MAX_TURN = Rule(f"a number of degrees from {MIN_TURN_DEG:g} to {MAX_TURN_DEG:g} "
                f"(flight.limits)",
                lambda v: is_number(v) and MIN_TURN_DEG <= v <= MAX_TURN_DEG, float)
# Past the acquisition grid's points, floor(widen_k sqrt N) passes them from a node's first
# visit: every node may widen to the whole grid at once, as with any larger k.
MAX_WIDEN_K = float(ActionBO.grid)


@dataclass(frozen=True)
class MissionConfig:
    """Everything that defines one mapping flight; validated when built.

    terrain: a terrain_gen name (hills, two_pits, diagonal, props) or a height-map/mesh path.
    terrain_size: (x, y) extent in metres for generators and height maps (or "WxD"), or None
        for the generator's default.
    planner: a name in planner.planners.PLANNERS.
    steps: actions flown (> 0).
    altitude: flight altitude, metres ENU z; must clear the terrain.
    action_length: arc length of each spline action, metres (> 0; the paper: unit length).
    reward_points: the sample points of each action the reward sums over (Eq.
        traj_val_belief; > 0; the paper: 8), a planner parameter, independent of the
        sensor's rate.
    samples_per_action: readings the kinematic link takes along each action, at equal
        arc-length spacing (> 0; the paper: 8): its sensor's rate.
    range_rate_hz: the twin's rangefinder takes a reading every 1 / range_rate_hz seconds
        of flight (> 0, at most flight.limits.MAX_RANGE_RATE_HZ; 20 Hz, the low end of
        real downward rangefinders), so an action of d seconds yields d x range_rate_hz
        readings, within one; at least one an action (range_rate_hz x action_length /
        speed >= 1). A MAVLink vehicle sends what its sensor sends; the limits assume
        this rate for it too.
    max_turn_deg: the widest turn of an action, degrees (in [1, 150]): the discrete set
        is the multiples of 30 degrees within +-max_turn_deg and +-max_turn_deg itself
        (60: the paper's five; 90: seven), and the continuous planners' turn spans it
        (planner.actions.turns_up_to).
    discrete_turn_deg: the widest turn of the discrete set alone, degrees (in [1,
        max_turn_deg]), or None for max_turn_deg (the default): the continuous planners
        seed each node with this set's turns and widen by BO over the whole
        +-max_turn_deg; the discrete planners fly this set (max_turn_deg 90 with 60: a
        continuous tree seeded with the paper's five that proposes the wider turns itself).
    widen_k: the continuous planners' progressive-widening coefficient k (in (0, 61]): a node
        holds at most max(offered, floor(k sqrt N)) children after N visits (planner/
        bo_mcts.py ActionBO; 0.5, the measured default: a larger k widens from fewer
        visits). The discrete planners ignore it.
    widen_batch: how many children a continuous planner's widening node proposes at once
        (an integer in [1, 61], the acquisition grid; planner/bo_mcts.py ActionBO): 1, the
        default, one per widening; q > 1 picks q turns by GP-BUCB and evaluates their first
        visits in one product. The discrete planners ignore it.
    margin: how far inside the terrain's edges samples must stay, metres (>= 0).
    kappa: exploration-exploitation weight of Eq. traj_val_belief (>= 0).
    depth: MCTS look-ahead in actions (> 0; the paper: 3).
    iterations: MCTS iterations per decision (> 0).
    sigma: "std" (the paper's Eq. traj_val_belief uses sigma) or "var".
    reward_units: "paper" (metres and slopes as they are) or "kernel" (slopes and sigma in
        the belief kernel's own units: the paper's sum under its fixed unit kernel, and a
        kappa whose balance does not move with the learned kernel's scale); planner/reward.py.
    belief: the terrain belief (flight.mission.build.make_belief): "exact" (the dense GP,
        planner/gp.py), "local" (the exact GP, planned on through its exact local posterior,
        planner/local.py) or "sparse" (an inducing-point map bounded in memory, planned on
        with exact fantasies, planner/sparse.py).
    kernel: GP kernel name in planner.kernels.KERNELS.
    kernel_variance: kernel signal variance, m^2 (> 0).
    lengthscale: kernel length-scale, metres (> 0).
    noise_std: the sensor's height noise standard deviation, metres (>= 0).
    noise_var: the belief's observation-noise variance, m^2 (> 0), or None for noise_std^2
        (floored at 1e-6 m^2 so the GP stays well conditioned).
    prior_mean: GP prior mean height, metres (with hyper "learned" and a mean_model other
        than "fixed": only the mean before the first readings).
    hyper: "fixed" (the paper: kernel_variance, lengthscale, noise and prior_mean kept for
        the whole flight) or "learned" (planner.hyper: MAP-fitted online, with bounded
        log-normal priors whose medians are kernel_variance, lengthscale and the noise
        variance).
    mean_model: with hyper "learned", the prior mean: planner.hyper.MEAN_MODELS.
    refit_every: with hyper "learned", refit the kernel every this many steps (in [1,
        flight.limits.MAX_REFIT_EVERY]).
    first_fit_span: with hyper "learned", the first fit also waits until the readings'
        largest pairwise distance reaches this many metres (>= 0; 0, the default: it waits
        only for planner.hyper's min_points readings).
    variance_bounds, lengthscale_bounds, noise_var_bounds: the learned parameters' bounds
        (m^2, m, m^2), each (low, high) around its prior median.
    terrain_scale: every terrain height multiplied by this (> 0): the relief's amplitude.
    speed: ground speed along the splines, m/s (>= MIN_SPEED: slower, a 1 m action's
        reference at 500 Hz would outgrow memory).
    grid: the evaluation grid is grid x grid points over the terrain (>= 2).
    seed: the seed of every random stream of the flight (in [0, flight.limits.MAX_SEED]).
    start: start pose (x m, y m, heading rad), or None to draw it from the seeded stream.
    """

    terrain: str = setting("hills", text("a name or a file path"))
    terrain_size: tuple[float, float] | None = setting(None, TERRAIN_SIZE)
    planner: str = setting("bopomdp", one_of(lambda: PLANNERS, "planner"))
    steps: int = setting(25, integer(1, high=MAX_STEPS))
    altitude: float = setting(3.0, LENGTH)
    action_length: float = setting(1.0, POSITIVE_LENGTH)
    reward_points: int = setting(8, integer(1, high=MAX_SAMPLES))
    samples_per_action: int = setting(8, integer(1, high=MAX_SAMPLES))
    range_rate_hz: float = setting(20.0, number(0, strict=True))
    max_turn_deg: float = setting(60.0, MAX_TURN)
    discrete_turn_deg: float | None = setting(None, optional(MAX_TURN))
    widen_k: float = setting(ActionBO.widen_k, number(
        0, strict=True, high=MAX_WIDEN_K,
        what=f"a positive number, at most {MAX_WIDEN_K:g} (the acquisition grid's points: "
             f"past them a larger k changes nothing)"))
    widen_batch: int = setting(ActionBO.widen_batch, integer(1, high=ActionBO.grid))
    margin: float = setting(0.1, number(0, high=MAX_LENGTH_M))
    kappa: float = setting(10.0, number(0, high=MAX_KAPPA))
    depth: int = setting(3, integer(1, high=MAX_DEPTH))
    iterations: int = setting(300, integer(1, high=MAX_ITERATIONS))
    sigma: str = setting("std", one_of(SIGMA_READINGS))
    reward_units: str = setting("paper", one_of(REWARD_UNITS))
    belief: str = setting("exact", one_of(BELIEFS))
    kernel: str = setting("rbf", one_of(lambda: KERNELS, "kernel"))
    kernel_variance: float = setting(1.0, VARIANCE)
    lengthscale: float = setting(1.0, LENGTHSCALE)
    noise_std: float = setting(0.05, number(0, high=MAX_LENGTH_M))
    noise_var: float | None = setting(None, optional(VARIANCE))
    prior_mean: float = setting(0.0, LENGTH)
    hyper: str = setting("learned", one_of(HYPER_MODES))
    mean_model: str = setting("gls", one_of(MEAN_MODELS))
    refit_every: int = setting(5, integer(1, high=MAX_REFIT_EVERY))
    first_fit_span: float = setting(0.0, number(0, high=MAX_LENGTH_M))
    variance_bounds: tuple[float, float] = setting((0.01, 100.0), VARIANCE_BOUNDS)
    lengthscale_bounds: tuple[float, float] = setting((0.2, 10.0), LENGTHSCALE_BOUNDS)
    noise_var_bounds: tuple[float, float] = setting((1e-6, 1.0), VARIANCE_BOUNDS)
    terrain_scale: float = setting(1.0, number(0, strict=True))
    speed: float = setting(1.0, number(MIN_SPEED, what=f"a speed of at least {MIN_SPEED} m/s"))
    grid: int = setting(50, integer(2, high=MAX_GRID))
    seed: int = setting(0, integer(0, high=MAX_SEED))
    start: tuple[float, float, float] | None = setting(None, START)

    def __post_init__(self) -> None:
        object.__setattr__(self, "terrain_size", parse_terrain_size(self.terrain_size))
        validate(self)
        self._check_limits()
        if self.discrete_turn_deg is not None and self.discrete_turn_deg > self.max_turn_deg:
            raise ConfigError(f"discrete_turn_deg {self.discrete_turn_deg:g} must be at most "
                              f"max_turn_deg {self.max_turn_deg:g}")
        if self.planner == "exhaustive":
            self.check_exhaustive()
        if self.hyper == "learned":
            for key, median in (("variance_bounds", self.kernel_variance),
                                ("lengthscale_bounds", self.lengthscale),
                                ("noise_var_bounds", self.gp_noise_var)):
                low, high = getattr(self, key)
                if not low <= median <= high:
                    raise ConfigError(f"{key} ({low:g}, {high:g}) must hold the prior "
                                      f"median {median:g}")

    def _check_limits(self) -> None:
        """ConfigError for sizes past flight.limits that no single key shows (the readings
        a flight takes depend on its link: check_readings)."""
        if self.action_length / self.speed > MAX_ACTION_S:
            raise ConfigError(f"an action of {self.action_length:g} m at {self.speed:g} m/s "
                              f"lasts {self.action_length / self.speed:,.0f} s, more than "
                              f"the limit of {MAX_ACTION_S:g} s (flight.limits): raise speed "
                              f"or shorten action_length")
        if self.range_rate_hz > MAX_RANGE_RATE_HZ:
            raise ConfigError(f"range_rate_hz {self.range_rate_hz:g} is more than the limit "
                              f"of {MAX_RANGE_RATE_HZ:g} Hz (flight.limits)")
        if self.range_rate_hz * self.action_duration_s < 1:
            need = 1 / self.action_duration_s
            # (speed = 1e308 asked for a rate of 1e308 Hz, past the limit just above)
            fix = (f"raise it to at least {need:g} Hz" if need <= MAX_RANGE_RATE_HZ else
                   f"an action must last at least {1 / MAX_RANGE_RATE_HZ:g} s at its limit "
                   f"of {MAX_RANGE_RATE_HZ:g} Hz (flight.limits): lower speed or lengthen "
                   f"action_length")
            raise ConfigError(f"range_rate_hz {self.range_rate_hz:g} gives less than one "
                              f"reading an action of {self.action_duration_s:g} s "
                              f"(action_length / speed): {fix}")

    def check_exhaustive(self) -> None:
        """ConfigError when the exhaustive planner's full tree (n + n^2 + ... + n^depth
        nodes for the n discrete actions) is past MAX_EXHAUSTIVE_NODES (flight.limits)."""
        n = len(turns_up_to(self.discrete_turn_deg or self.max_turn_deg))
        nodes = sum(n**d for d in range(1, self.depth + 1))
        if nodes > MAX_EXHAUSTIVE_NODES:
            deepest = max(d for d in range(1, MAX_DEPTH + 1)
                          if sum(n**i for i in range(1, d + 1)) <= MAX_EXHAUSTIVE_NODES)
            raise ConfigError(f"the exhaustive planner at depth {self.depth} builds "
                              f"{nodes:,} tree nodes a decision ({n} actions), more than the "
                              f"limit of {MAX_EXHAUSTIVE_NODES:,} (flight.limits): depth at "
                              f"most {deepest}, or use bopomdp")

    @property
    def action_duration_s(self) -> float:
        """An action's flight time at the cruise speed, s (the twin flies its sharp bends
        slower, and its first action ramps up from hover: a little more)."""
        return self.action_length / self.speed

    def readings_per_action(self, link: str) -> int:
        """The readings one action yields on `link`: the kinematic link's
        samples_per_action; the twin's (and, assumed, a MAVLink vehicle's) rangefinder
        range_rate_hz x action_duration_s, rounded up."""
        if link == "kinematic":
            return self.samples_per_action
        return math.ceil(self.range_rate_hz * self.action_duration_s - 1e-9)

    def check_readings(self, link: str) -> None:
        """ConfigError when the flight's readings (steps x readings_per_action(link)) or
        an action's pass flight.limits (the belief's: the sparse map takes more)."""
        per_action = self.readings_per_action(link)
        if per_action > MAX_SAMPLES:
            raise ConfigError(f"an action yields {per_action:,} readings on the {link} link, "
                              f"more than the limit of {MAX_SAMPLES:,} (flight.limits): "
                              f"lower range_rate_hz or shorten action_length")
        limit = MAX_READINGS_SPARSE if self.belief == "sparse" else MAX_READINGS
        if self.steps * per_action > limit:
            hint = "" if self.belief == "sparse" else ', or use belief = "sparse"'
            raise ConfigError(f"steps x readings an action = {self.steps} x {per_action} "
                              f"readings is more than the {self.belief} belief's limit of "
                              f"{limit:,} (flight.limits): fly fewer steps or readings{hint}")

    @property
    def gp_noise_var(self) -> float:
        """The belief's observation-noise variance, m^2."""
        if self.noise_var is not None:
            return float(self.noise_var)
        return max(self.noise_std**2, 1e-6)

    @classmethod
    def from_toml(cls, path: str | Path, **overrides: Any) -> MissionConfig:
        """Read a flat TOML file of MissionConfig keys; `overrides` (not None) win over it.

        Raises ConfigError (one line) on a missing or malformed file or an unknown key.
        """
        return cls.from_dict(load_toml(path), source=str(path), **overrides)

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "config",
                  **overrides: Any) -> MissionConfig:
        """Build from a mapping of MissionConfig keys; an unknown key is a ConfigError. The
        key `samples` of earlier run folders is read as reward_points, which it was."""
        data = dict(data)
        if "samples" in data and "reward_points" not in data:
            data["reward_points"] = data.pop("samples")
        return from_mapping(cls, data, source, **overrides)

    def override(self, **changes: Any) -> MissionConfig:
        """A copy with the changes that are not None (CLI flags over a TOML file)."""
        return replace(self, **{k: v for k, v in changes.items() if v is not None})

    def to_dict(self) -> dict[str, Any]:
        """The config as a TOML/JSON mapping of its keys (tuples as lists)."""
        return {f: (list(v) if isinstance(v, tuple) else v)
                for f, v in ((f, getattr(self, f)) for f in self.__dataclass_fields__)}

