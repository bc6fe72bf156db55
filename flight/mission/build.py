"""What a mission config builds: the belief, the planner, the action set, and the check that
the flight altitude clears the terrain."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from flight.interrupt import deferred
from flight.mission.config import MissionConfig
from flight.mission.streams import terrain_stream
from planner import numerics
from planner.actions import TURN_BACK_SWING, ActionSet, turns_up_to
from planner.gp import GaussianProcess
from planner.hyper import HyperLearner, HyperPriors, LearningConfig, LogNormalPrior
from planner.kernels import make_kernel
from planner.local import LOCAL_TOL
from planner.planners import PlannerConfig, make_planner
from planner.sparse import SparseGP
from twin.models.terrain_gen import MAX_TERRAIN_HEIGHT_M, Terrain, make_terrain

# The learned belief's prior widths: the standard deviation of each parameter's log. The
# signal variance is the least known before flying (a flat floor or metres of relief:
# 1.5, a factor 4.5 at one sd); the length scale is tied to the features a terrain has
# and the 1 m actions that sample them (0.7, a factor 2); the noise to the sensor's data
# sheet (1.0). Chosen by measurement (README, "A belief that learns").
VARIANCE_LOG_SD, LENGTHSCALE_LOG_SD, NOISE_LOG_SD = 1.5, 0.7, 1.0

MIN_CLEARANCE_M = 0.3  # the twin's own floor (TwinConfig.min_clearance); a real drone's too


class MissionError(ValueError):
    """A mission that cannot start, e.g. an altitude at or below the terrain."""


def make_belief(config: MissionConfig,
                bounds: tuple[float, float, float, float]) -> GaussianProcess | SparseGP:
    """An empty belief over the terrain height (prior mean config.prior_mean, m): the exact
    GP, or with belief "sparse" a VFE map on an inducing grid over bounds (x0, x1, y0, y1),
    metres (benchmarks/bench_belief.py: its map is the exact GP's to 0.02 %)."""
    kernel = make_kernel(config.kernel, config.kernel_variance, config.lengthscale)
    if config.belief == "sparse":
        return SparseGP(kernel, bounds, config.gp_noise_var, config.prior_mean)
    return GaussianProcess(kernel, noise_var=config.gp_noise_var, prior_mean=config.prior_mean)


def hyper_priors(config: MissionConfig) -> HyperPriors:
    """The learned belief's bounded log-normal priors, centred on the config's values."""
    return HyperPriors(
        LogNormalPrior(config.kernel_variance, VARIANCE_LOG_SD, config.variance_bounds),
        LogNormalPrior(config.lengthscale, LENGTHSCALE_LOG_SD, config.lengthscale_bounds),
        LogNormalPrior(config.gp_noise_var, NOISE_LOG_SD, config.noise_var_bounds))


def make_learner(config: MissionConfig, rng: np.random.Generator) -> HyperLearner | None:
    """The belief's online hyper-parameter learning, or None for hyper "fixed"."""
    if config.hyper == "fixed":
        return None
    return HyperLearner(LearningConfig(hyper_priors(config), config.mean_model,
                                       refit_every=int(config.refit_every),
                                       first_fit_span=float(config.first_fit_span)), rng,
                        c0=config.prior_mean)


def terrain_spec(spec: str, seed: int) -> tuple[str, int]:
    """(terrain, the seed of its stream): "hills" -> ("hills", seed); "mixed:1007", a
    generator with a seed of its own, -> ("mixed", 1007), so a sweep can range over random
    terrains while every trial's streams keep the mission seed. MissionError on a bad seed."""
    name, sep, own = spec.rpartition(":")
    if not sep or not name or "/" in own or "." in own:
        return spec, seed
    if not own.isdigit():
        raise MissionError(f"terrain {spec!r}: the seed after ':' must be a non-negative "
                           f"integer")
    return name, int(own)


def terrain_digest(terrain: str) -> str | None:
    """The SHA-256 (hex) of the terrain file a mission names (a height map, a mesh); None
    for a generator's name: a resume over a file changed since would fly another map."""
    path = Path(terrain)
    if not path.is_file():
        return None
    digest = hashlib.sha256()
    with path.open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def mission_terrain(config: MissionConfig) -> Terrain:
    """The mission's terrain from its own seeded stream (the mission seed, or the one its
    spec names: `terrain_spec`), heights times terrain_scale."""
    spec, seed = terrain_spec(config.terrain, config.seed)
    terrain = make_terrain(spec, terrain_stream(seed), config.terrain_size)
    if config.terrain_scale == 1.0:
        return terrain
    peak = float(np.max(np.abs(terrain.heights)))
    if peak * config.terrain_scale > MAX_TERRAIN_HEIGHT_M:  # checked before it overflows
        raise MissionError(f"terrain_scale {config.terrain_scale:g} raises the terrain's "
                           f"heights to {peak * config.terrain_scale:g} m, past the limit "
                           f"of {MAX_TERRAIN_HEIGHT_M:g} m (flight.limits)")
    return Terrain(terrain.heights * config.terrain_scale, terrain.x_range, terrain.y_range,
                   terrain.name)


def planner_config(config: MissionConfig) -> PlannerConfig:
    """The planner's share of the mission config."""
    return PlannerConfig(kappa=float(config.kappa), depth=int(config.depth),
                         iterations=int(config.iterations), sigma=config.sigma,
                         units=config.reward_units, widen_k=float(config.widen_k),
                         widen_batch=int(config.widen_batch),
                         local_tol=LOCAL_TOL if config.belief == "local" else None)


def load_numerics() -> None:
    """planner.numerics.load() (the planner's and learner's scipy) with Ctrl-C, SIGTERM and
    SIGHUP held until it is done (flight.interrupt.deferred). A KeyboardInterrupt raised
    inside scipy's imports, which run code from strings, left CPython marked as stopped by
    an unhandled one: the command said `bopomdp: interrupted` and then killed itself with
    SIGINT at exit, status -2 instead of 130 (in 8 of 20 Ctrl-Cs 0.1-0.8 s into a flight)."""
    with deferred():
        numerics.load()


def build_planner(config: MissionConfig, rng: np.random.Generator):
    """make_planner(config.planner, planner_config(config), rng)."""
    load_numerics()
    return make_planner(config.planner, planner_config(config), rng)


def make_action_set(config: MissionConfig, terrain: Terrain) -> ActionSet:
    """The paper's five splines (or the set widened to max_turn_deg, or to
    discrete_turn_deg with the continuous turn spanning max_turn_deg), kept `margin` metres
    inside the terrain plus TURN_BACK_SWING action lengths, the most a turn-back swings out
    from any pose the actions can reach (tests: test_a_long_random_walk_never_leaves_the_area,
    for the five and the wider sets), so no sample leaves the area."""
    discrete = config.discrete_turn_deg
    span = None
    if discrete is not None and discrete < config.max_turn_deg:
        widest = float(np.radians(config.max_turn_deg))
        span = (-widest, widest)
    else:
        discrete = config.max_turn_deg
    return ActionSet(length=float(config.action_length), samples=int(config.reward_points),
                     turns=turns_up_to(discrete), bounds=terrain.bounds,
                     margin=float(config.margin)
                     + TURN_BACK_SWING * float(config.action_length), turn_span=span)


def check_altitude(config: MissionConfig, terrain: Terrain) -> None:
    """MissionError unless the flight altitude clears the highest point of the terrain by
    MIN_CLEARANCE_M metres, a given start lies over the terrain, and the area leaves room
    for the actions inside make_action_set's margin."""
    room = 2 * (float(config.margin) + TURN_BACK_SWING * float(config.action_length))
    width, depth = terrain.size
    if not (width > room and depth > room):
        raise MissionError(f"the terrain's {width:g} x {depth:g} m area leaves no room for "
                           f"the actions: each side must be more than {room:g} m (twice "
                           f"margin plus an action's widest swing)")
    top = float(np.max(terrain.heights))
    if config.altitude < top + MIN_CLEARANCE_M:
        raise MissionError(f"flight altitude {config.altitude} m is below the terrain "
                           f"(highest point {top:.3f} m) plus {MIN_CLEARANCE_M} m clearance")
    if config.start is not None and not terrain.contains(np.array(config.start[:2]))[0]:
        x0, x1, y0, y1 = terrain.bounds
        raise MissionError(f"start ({config.start[0]:g}, {config.start[1]:g}) m lies outside "
                           f"the terrain (x {x0:g} to {x1:g} m, y {y0:g} to {y1:g} m)")
