"""The learned belief inside the mission loop: it maps better than a flat plane at the true
mean where fixed hyper-parameters cannot, refits on its schedule, logs its state, and a
resumed flight gets back the belief it had."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from flight.config import ConfigError
from flight.links.kinematic import KinematicLink
from flight.mission.build import build_planner, make_learner, mission_terrain
from flight.mission.config import MissionConfig
from flight.mission.loop import run_mission
from flight.mission.resume import load_resume
from flight.mission.streams import learning_stream, mission_streams, planner_index

# A mixed terrain whose ground lies far above the take-off level 0: mean height 1.19 m,
# heights' standard deviation 0.28 m (terrain_gen.mixed, seed 4; not one of the held-out
# seeds 1000-1019 of the README's per-terrain table).
RAISED = MissionConfig(terrain="mixed", seed=4, planner="bopomdp", steps=20, kappa=5.0,
                       iterations=100, altitude=3.5)


def _fly(config: MissionConfig, out_dir=None, resume=None):
    terrain = mission_terrain(config)
    index = planner_index(config.planner)
    start_rng, planner_rng, sensor_rng = mission_streams(config.seed, 0, index)
    link = KinematicLink(terrain, config.noise_std, sensor_rng)
    learner = make_learner(config, learning_stream(config.seed, 0, index))
    return run_mission(config, link, build_planner(config, planner_rng), terrain, start_rng,
                       out_dir=out_dir, resume=resume, learner=learner)


def test_a_learned_belief_beats_a_flat_plane_at_the_true_mean_height():
    learned = _fly(RAISED)
    fixed = _fly(RAISED.override(hyper="fixed"))
    flat = learned.metrics["flat_rmse"]
    assert flat == pytest.approx(float(np.std(mission_terrain(RAISED).height(
        mission_terrain(RAISED).grid(RAISED.grid)))), rel=1e-12)
    # 160 readings: the learned mean finds the ground level, so the map beats the best flat
    # plane; the paper's fixed prior mean 0 leaves every unseen point ~1.2 m too low.
    assert learned.metrics["rmse"] < flat < fixed.metrics["rmse"]
    assert learned.belief.prior_mean == pytest.approx(1.19, abs=0.3)
    assert fixed.belief.prior_mean == 0.0 and fixed.belief.kernel.variance == 1.0
    assert np.all(fixed.fit_time_s == 0.0) and np.all(learned.fit_time_s > 0.0)


def test_refits_follow_the_schedule_and_steps_csv_holds_the_belief(tmp_path):
    config = RAISED.override(steps=8, refit_every=3, planner="myopic")
    result = _fly(config, out_dir=tmp_path)
    with (tmp_path / "steps.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    states = [json.loads(r["belief_state"]) for r in rows[1:]]
    # 8 readings per step, the first fit once 16 are in (step 2), then every third step.
    assert [s["fits"] for s in states] == [0, 1, 2, 2, 2, 3, 3, 3]
    last = states[-1]
    assert np.exp(last["theta"][0]) == pytest.approx(result.belief.kernel.variance, rel=1e-12)
    assert last["noise_var"] == result.belief.noise_var
    assert last["mean"][0] == result.belief.prior_mean
    assert [float(r["fit_time_s"]) for r in rows[1:]] == list(result.fit_time_s)


def test_a_resumed_flight_gets_back_the_belief_it_had(tmp_path):
    config = RAISED.override(steps=6, planner="myopic")
    first = _fly(config, out_dir=tmp_path)
    state = load_resume(tmp_path)
    assert state.step == 6 and state.belief_state is not None
    # Resume with nothing left to fly: the rebuilt belief is the flight's own.
    again = _fly(config, out_dir=tmp_path, resume=state)
    a, b = first.belief, again.belief
    assert b.kernel == a.kernel and b.noise_var == a.noise_var
    assert b.prior_mean == a.prior_mean
    grid = mission_terrain(config).grid(20)
    # The replay adds the same blocks in the same order and refits on the same schedule
    # (flight.mission.replay): the same factor, bit for bit.
    np.testing.assert_array_equal(b.posterior(grid).mean, a.posterior(grid).mean)
    np.testing.assert_array_equal(b.posterior(grid).var, a.posterior(grid).var)


def test_learning_settings_are_checked_by_name():
    with pytest.raises(ConfigError, match="lengthscale_bounds .* must hold the prior median 1"):
        MissionConfig(lengthscale_bounds=(2.0, 5.0))
    with pytest.raises(ConfigError, match="hyper must be one of fixed, learned"):
        MissionConfig(hyper="sometimes")
    with pytest.raises(ConfigError, match="refit_every must be a positive integer"):
        MissionConfig(refit_every=0)
    with pytest.raises(ConfigError, match="terrain_scale must be a positive number"):
        MissionConfig(terrain_scale=0.0)
    # The bounds only matter when learning: the paper's fixed setting takes any.
    assert MissionConfig(hyper="fixed", lengthscale_bounds=(2.0, 5.0)).hyper == "fixed"


def test_terrain_scale_multiplies_every_height():
    base = mission_terrain(MissionConfig(terrain="two_pits"))
    scaled = mission_terrain(MissionConfig(terrain="two_pits", terrain_scale=2.5))
    np.testing.assert_array_equal(scaled.heights, 2.5 * base.heights)
    assert scaled.bounds == base.bounds


def test_a_generator_can_carry_a_seed_of_its_own():
    from flight.mission.build import MissionError, terrain_spec
    from flight.mission.streams import terrain_stream
    from twin.models.terrain_gen import make_terrain

    assert terrain_spec("hills", 3) == ("hills", 3)
    assert terrain_spec("mixed:1007", 3) == ("mixed", 1007)
    assert terrain_spec("maps/a:1.npy", 3) == ("maps/a:1.npy", 3)  # a file, kept whole
    own = mission_terrain(MissionConfig(terrain="mixed:1007", seed=3))
    np.testing.assert_array_equal(own.heights,
                                  make_terrain("mixed", terrain_stream(1007)).heights)
    assert not np.array_equal(own.heights,
                              mission_terrain(MissionConfig(terrain="mixed", seed=3)).heights)
    with pytest.raises(MissionError, match="non-negative integer"):
        terrain_spec("mixed:-4", 0)


def test_first_fit_span_at_its_default_or_reached_leaves_the_flight_bit_identical(tmp_path):
    # The default 0 skips the span test; a span the first fit's readings already exceed
    # (1 mm) runs it and must change nothing either: same readings, same belief states.
    config = RAISED.override(steps=6, planner="myopic")
    assert config.first_fit_span == 0.0
    runs = {}
    for name, span in (("default", None), ("reached", 1e-3), ("waits", 4.0)):
        out = tmp_path / name
        _fly(config if span is None else config.override(first_fit_span=span), out_dir=out)
        with (out / "steps.csv").open() as fh:
            states = [json.loads(r["belief_state"]) for r in list(csv.DictReader(fh))[1:]]
        runs[name] = ((out / "observations.csv").read_bytes(), states)
    assert runs["reached"] == runs["default"]
    # Raised to 4 m, the first fit waits: the readings of step 2 (16 of them, min_points)
    # span less, so the flight differs from its first fit on.
    assert runs["default"][1][1]["fits"] == 1
    assert runs["waits"][1][1]["fits"] == 0
    assert runs["waits"][0] != runs["default"][0]


def test_bad_first_fit_spans_are_refused_in_one_line(tmp_path, capsys):
    from flight.cli import main

    for bad in (-1.0, float("nan")):
        with pytest.raises(ConfigError, match="first_fit_span must be a non-negative"):
            MissionConfig(first_fit_span=bad)
        capsys.readouterr()
        assert main(["fly", "--link", "kinematic", "--first-fit-span", str(bad), "--steps",
                     "1", "--quiet", "--out", str(tmp_path / "bad")]) == 2
        err = capsys.readouterr().err
        assert err.startswith("bopomdp: error:") and "first_fit_span" in err
        assert err.count("\n") == 1 and not (tmp_path / "bad").exists()
