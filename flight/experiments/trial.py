"""One (planner, trial) of an experiment, flown on the kinematic link (the paper's section
"Simulated experiments") or the twin (the product's mission, defended as `bopomdp fly`'s:
`trial_defence`), and the pits it found.

A trial is a pure function of its arguments (apart from the planning wall time): trial i
starts from a pose drawn from a stream seeded by (seed, trial) only, the same for every
planner, and each (planner, trial) gets its planner and sensor streams from
SeedSequence([seed, trial, planner_index]) (flight.mission.streams).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, replace

import numpy as np

from flight.experiments.config import ExperimentConfig
from flight.links.kinematic import KinematicLink
from flight.mission.build import build_planner, make_learner, mission_terrain
from flight.mission.config import MissionConfig
from flight.mission.defence import DefenceConfig
from flight.mission.loop import MissionResult, run_mission
from flight.mission.streams import learning_stream, mission_streams, planner_index
from twin.models.terrain_gen import Terrain


@dataclass(frozen=True)
class TrialResult:
    """One (planner, trial) run.

    path: poses (x m, y m, heading rad), shape (steps + 1, 3). rewards, accumulated: per step
    (steps,). metrics: rmse, wrmse (m), mnll (nats), prior_rmse (m). both_pits: whether it
    sampled within pit_radius of every pit (None when the terrain has no pits to find).
    planning_time_s: per step (steps,), wall time, not written to the deterministic files.
    samples_xy: observation points, metres, (n, 2); None when read back from a run folder's
        results log (which does not store them).
    band_fraction: the share of the trial's readings taken in the terrain's high-gradient
        band (`in_band`), for Figure compTraj's claim; None when read from an older log.
    status: the mission's (MissionResult.status): "completed", or "failed_safe" when the
        defence's pose hold ran out and the flight landed early (or a failsafe's kind); a
        trial that stopped early keeps the map it had (its metrics) and its shorter path.
    rejected: readings the defence kept out of the belief, by reason (defence.REASONS);
        None for a trial flown without the defence (the kinematic point robot).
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
    band_fraction: float | None = None
    status: str = "completed"
    rejected: dict[str, int] | None = None

    @property
    def final_reward(self) -> float:
        """The accumulated reward after the last step flown (0 for a trial that flew none:
        one that failed safe before its first step)."""
        return float(self.accumulated[-1]) if len(self.accumulated) else 0.0


# The high-gradient band: where the true slope is at least this share of the steepest slope
# on the evaluation grid (on `diagonal`, the 0.5 m wide band along the step; on `two_pits`,
# the rings of the pits' walls).
BAND_SHARE = 0.5


@functools.lru_cache(maxsize=8)
def _steepest(spec: str, size: tuple[float, float] | None, seed: int, scale: float,
              grid: int) -> float:
    terrain = _terrain(spec, size, seed, scale)
    return float(np.linalg.norm(terrain.gradient(terrain.grid(grid)), axis=1).max())


def in_band(terrain: Terrain, xy: np.ndarray, steepest: float) -> np.ndarray:
    """Whether each point (n, 2) lies where the true slope is >= BAND_SHARE * steepest."""
    return np.linalg.norm(terrain.gradient(xy), axis=1) >= BAND_SHARE * steepest


def band_fraction(mission: MissionConfig, xy: np.ndarray) -> float:
    """The share of readings at xy (n, 2) inside the mission terrain's high-gradient band."""
    if len(xy) == 0:
        return 0.0
    steepest = _steepest(mission.terrain, mission.terrain_size, mission.seed,
                         mission.terrain_scale, mission.grid)
    return float(np.mean(in_band(build_terrain(mission), xy, steepest)))


@functools.lru_cache(maxsize=8)
def _terrain(spec: str, size: tuple[float, float] | None, seed: int, scale: float) -> Terrain:
    return mission_terrain(MissionConfig(terrain=spec, terrain_size=size, seed=seed,
                                         terrain_scale=scale))


def build_terrain(mission: MissionConfig) -> Terrain:
    """The mission's terrain, built from its own seeded stream (cached per process)."""
    return _terrain(mission.terrain, mission.terrain_size, mission.seed, mission.terrain_scale)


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


def pit_radius(config: ExperimentConfig, terrain: Terrain) -> float:
    """How near a pit's centre a trial must have sampled, m (config.pit_radius, or a tenth of
    the terrain's smaller side)."""
    return config.pit_radius if config.pit_radius is not None else 0.1 * min(terrain.size)


def trial_defence(link_kind: str) -> DefenceConfig | None:
    """The mission defence (flight.mission.defence) a trial on `link_kind` flies with.

    The twin flies `bopomdp fly`'s mission, defence included (its readings screened, its
    pose held until usable), so that an experiment's twin tables are of the mission users
    fly. The kinematic point robot flies without it: it is the paper's simulated experiment
    (Table I), whose readings are taken at the exact pose with Gaussian noise, nothing a
    defence is for, and its figures stay those of the paper's setting.
    """
    return None if link_kind == "kinematic" else DefenceConfig()


def fly_trial(mission: MissionConfig, planner: str, trial: int,
              link_kind: str = "kinematic") -> tuple[MissionResult, Terrain]:
    """Fly one (planner, trial) of `mission` on the link `link_kind` ("kinematic" or
    "twin") with the trial's streams and its defence (`trial_defence`); the mission's
    result (its final belief included) and the terrain it flew."""
    mission = replace(mission, planner=planner)
    terrain = build_terrain(mission)
    index = planner_index(planner)
    start_rng, planner_rng, sensor_rng = mission_streams(mission.seed, trial, index)
    if link_kind == "twin":
        from flight.links.twin import mission_twin_link

        link = mission_twin_link(terrain, mission, sensor_rng)
    else:
        link = KinematicLink(terrain, mission.noise_std, sensor_rng, speed=mission.speed,
                             samples_per_action=mission.samples_per_action)
    result = run_mission(mission, link, build_planner(mission, planner_rng), terrain, start_rng,
                         defence=trial_defence(link_kind),
                         learner=make_learner(mission, learning_stream(mission.seed, trial,
                                                                       index)))
    link.close()
    return result, terrain


def run_trial(config: ExperimentConfig, planner: str, trial: int) -> TrialResult:
    """Fly one (planner, trial) on the experiment's link (kinematic or twin); a pure
    function of its arguments (apart from planning_time_s). A trial that fails safe is a
    result like any other (its status says so), not an error: flying it again would fail
    the same way, and its map is what the mission delivered."""
    result, terrain = fly_trial(config.mission, planner, trial, config.link)
    both = None
    if terrain.name == "two_pits":
        both = sampled_all_pits(result.samples_xy, pit_centres(terrain),
                                pit_radius(config, terrain))
    return TrialResult(planner, trial, result.path, result.rewards, result.accumulated,
                       result.metrics, both, result.planning_time_s, result.samples_xy,
                       band_fraction(config.mission, result.samples_xy), result.status,
                       result.rejected if trial_defence(config.link) is not None else None)
