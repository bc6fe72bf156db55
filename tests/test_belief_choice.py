"""The mission's `belief` key (the sparse map and the local planner against the exact GP)
and its reading rate (`samples_per_action`, apart from `reward_points`), in real
kinematic flights."""

from __future__ import annotations

import pytest

from flight.config import ConfigError
from flight.links.kinematic import KinematicLink
from flight.mission.build import build_planner, make_learner, planner_config
from flight.mission.config import MissionConfig
from flight.mission.loop import run_mission
from flight.mission.streams import mission_streams, planner_index, terrain_stream
from planner.gp import GaussianProcess
from planner.sparse import SparseGP
from twin.models.terrain_gen import make_terrain


def fly(config: MissionConfig):
    terrain = make_terrain(config.terrain, terrain_stream(config.seed), config.terrain_size)
    start_rng, planner_rng, sensor_rng = mission_streams(config.seed, 0,
                                                         planner_index(config.planner))
    link = KinematicLink(terrain, config.noise_std, sensor_rng,
                         samples_per_action=config.samples_per_action)
    return run_mission(config, link, build_planner(config, planner_rng), terrain, start_rng,
                       learner=make_learner(config, planner_rng))


@pytest.mark.parametrize("terrain", ["hills", "two_pits"])
def test_the_sparse_map_of_a_flight_is_the_exact_maps(terrain):
    # The random planner flies the same path whatever the belief (its choices never read
    # it), so both beliefs see the same readings and learn on the same 400-reading subsets.
    config = MissionConfig(terrain=terrain, planner="random", steps=30, seed=4)
    exact = fly(config)
    sparse = fly(config.override(belief="sparse"))
    assert isinstance(exact.belief, GaussianProcess) and isinstance(sparse.belief, SparseGP)
    assert sparse.belief.n == exact.belief.n == 240
    # The target for the map: within 1 % of the exact GP's RMSE and MNLL
    # (benchmarks/bench_belief.py measures 0.02 % at 4,000 readings).
    assert sparse.metrics["rmse"] == pytest.approx(exact.metrics["rmse"], rel=0.01)
    assert sparse.metrics["mnll"] == pytest.approx(exact.metrics["mnll"], rel=0.01)


def test_a_bopomdp_flight_plans_on_the_sparse_map_and_on_the_local_posterior():
    config = MissionConfig(terrain="two_pits", steps=6, iterations=40, seed=5)
    for belief in ("sparse", "local"):
        result = fly(config.override(belief=belief))
        assert result.status == "completed" and result.belief.n == 48
        assert result.metrics["rmse"] < result.metrics["prior_rmse"]
    assert planner_config(config.override(belief="local")).local_tol is not None
    assert planner_config(config).local_tol is None


def test_an_unknown_belief_is_refused_naming_the_key():
    with pytest.raises(ConfigError, match="belief"):
        MissionConfig(belief="dense")


def test_readings_at_the_sensor_rate_are_apart_from_the_reward_points():
    config = MissionConfig(terrain="two_pits", planner="myopic", steps=3, seed=6,
                           samples_per_action=64, belief="sparse")
    seen = []
    terrain = make_terrain(config.terrain, terrain_stream(config.seed))
    start_rng, planner_rng, sensor_rng = mission_streams(config.seed, 0,
                                                         planner_index(config.planner))
    link = KinematicLink(terrain, config.noise_std, sensor_rng, samples_per_action=64)
    result = run_mission(config, link, build_planner(config, planner_rng), terrain, start_rng,
                         on_step=lambda rec: seen.append((len(rec.samples.z),
                                                          len(rec.action.points))))
    # Every reading of the 64-per-action sensor enters the belief, while the reward sums
    # over each action's 8 points.
    assert seen == [(64, 8)] * 3 and result.belief.n == 3 * 64
    assert MissionConfig.from_dict({"samples": 5}).reward_points == 5  # old run folders
    with pytest.raises(ConfigError, match="samples_per_action"):
        MissionConfig(samples_per_action=0)
