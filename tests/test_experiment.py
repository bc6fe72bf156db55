"""The experiment: trials x planners on a process pool, its files and statistics."""

from __future__ import annotations

import csv
import json
from dataclasses import replace

import numpy as np
import pytest

from flight.config import ConfigError
from flight.experiments.behaviour import run_behaviour
from flight.experiments.config import ExperimentConfig
from flight.experiments.run import run_experiment
from flight.experiments.stats import mean_ci95
from flight.experiments.trial import pit_centres, sampled_all_pits
from flight.mission.config import MissionConfig
from twin.models.terrain_gen import make_terrain

# A few seconds of work: 3 trials x 3 planners x 4 steps, 10 MCTS iterations.
TINY = ExperimentConfig(
    mission=MissionConfig(terrain="two_pits", steps=4, kappa=5.0, iterations=10, seed=11),
    planners=("random", "myopic", "bopomdp"), trials=3)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The tiny experiment with 1 and with 2 worker processes."""
    out = {}
    for workers in (1, 2):
        folder = tmp_path_factory.mktemp(f"w{workers}")
        summary = run_experiment(replace(TINY, workers=workers), folder, progress=False)
        out[workers] = (folder, summary)
    return out


def test_same_seed_same_files_whatever_the_workers(runs):
    (a, _), (b, _) = runs[1], runs[2]
    for name in ("trials.csv", "table1.md"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    sa, sb = (json.loads((f / "summary.json").read_text()) for f in (a, b))
    for s in (sa, sb):  # the two run-dependent keys
        s.pop("wall_time_s")
        s.pop("workers")
    assert sa == sb


def test_trials_csv_has_one_row_per_planner_trial_and_step(runs):
    folder, _ = runs[1]
    lines = (folder / "trials.csv").read_text().splitlines()
    assert lines[0].split(",")[:8] == ["planner", "trial", "step", "x", "y", "heading",
                                       "reward", "accumulated_reward"]
    assert len(lines) == 1 + 3 * 3 * 4
    rows = [line.split(",") for line in lines[1:]]
    # Accumulated reward is the running sum of the rewards within each trial.
    for p in TINY.planners:
        for t in range(3):
            mine = [r for r in rows if r[0] == p and r[1] == str(t)]
            rewards = np.array([float(r[6]) for r in mine])
            np.testing.assert_allclose([float(r[7]) for r in mine], np.cumsum(rewards),
                                       rtol=1e-12)  # float summation order only


def test_every_planner_starts_trial_i_from_the_same_pose():
    from flight.experiments.trial import run_trial

    for trial in (0, 1):
        starts = [run_trial(TINY, p, trial).path[0] for p in TINY.planners]
        for start in starts[1:]:
            np.testing.assert_array_equal(start, starts[0])
    assert not np.array_equal(run_trial(TINY, "random", 0).path[0],
                              run_trial(TINY, "random", 1).path[0])


def test_summary_shape(runs):
    _, summary = runs[1]
    assert set(summary) >= {"planners", "wall_time_s", "config", "paired", "pits"}
    assert list(summary["planners"]) == list(TINY.planners)
    for entry in summary["planners"].values():
        for key in ("rmse", "wrmse", "mnll", "accumulated_reward"):
            lo, hi = entry[key]["ci95"]
            assert lo <= entry[key]["mean"] <= hi
        assert 0.0 <= entry["both_pits_share"] <= 1.0
    others = [p for p in TINY.planners if p != "bopomdp"]
    assert set(summary["paired"]) == {f"bopomdp_vs_{p}" for p in others}
    folder, _ = runs[1]
    rows = list(csv.DictReader((folder / "trial_metrics.csv").open()))
    value = {(r["planner"], int(r["trial"]), m): float(r[m]) for r in rows
             for m in ("rmse", "wrmse", "mnll")}
    for other in others:
        paired = summary["paired"][f"bopomdp_vs_{other}"]
        assert paired["n"] == 3
        for key in ("accumulated_reward_diff", "rmse_diff", "wrmse_diff", "mnll_diff"):
            assert {"mean", "ci95", "sign_test_p", "wilcoxon_p"} <= set(paired[key])
        for m in ("rmse", "wrmse", "mnll"):  # the trial-by-trial differences, from the CSV
            d = [value["bopomdp", t, m] - value[other, t, m] for t in range(3)]
            assert paired[f"{m}_diff"]["mean"] == pytest.approx(np.mean(d), rel=1e-12)
    assert summary["config"]["trials"] == 3 and summary["wall_time_s"] > 0
    table = (folder / "table1.md").read_text()
    assert "| BO-POMDP |" in table and "7.92" in table and "28.4" in table
    assert (folder / "accumulated_reward.png").stat().st_size > 1000


def test_pit_centres_of_two_pits():
    for size in ((10.0, 10.0), (12.0, 8.0)):
        terrain = make_terrain("two_pits", np.random.default_rng(0), size)
        centres = pit_centres(terrain)
        sx, sy = size
        expected = np.array([[0.25 * sx, -0.25 * sy], [-0.25 * sx, 0.25 * sy]])  # deeper first
        # Grid nodes are 0.1 m apart: the minimum node is within one cell of the true centre.
        np.testing.assert_allclose(centres, expected, atol=0.1 + 1e-9)


def test_sampled_all_pits():
    centres = np.array([[0.0, 0.0], [5.0, 5.0]])
    assert sampled_all_pits(np.array([[0.5, 0.0], [5.0, 4.2]]), centres, 1.0)
    assert not sampled_all_pits(np.array([[0.5, 0.0], [5.0, 3.9]]), centres, 1.0)
    assert not sampled_all_pits(np.zeros((0, 2)), centres, 1.0)


def test_mean_ci95_against_the_t_table():
    out = mean_ci95([1.0, 2.0, 3.0])
    # t(0.975, 2) = 4.302653 (tables); sd = 1; half width = 4.302653 / sqrt(3) = 2.484138.
    np.testing.assert_allclose(out["ci95"], [2 - 2.484138, 2 + 2.484138], atol=1e-6)
    assert mean_ci95([4.0]) == {"mean": 4.0, "ci95": [None, None]}


@pytest.mark.parametrize("changes", [{"trials": 0}, {"planners": ("nope",)},
                                     {"planners": ()}, {"workers": 0},
                                     {"planners": ("random", "random")}])
def test_experiment_config_validation(changes):
    with pytest.raises(ConfigError):
        replace(TINY, **changes)


def test_behaviour_figure(tmp_path):
    mission = MissionConfig(terrain="diagonal", steps=3, kappa=5.0)
    runs = run_behaviour(mission, tmp_path, progress=False)
    assert set(runs) == {"explorer", "myopic"}
    np.testing.assert_array_equal(runs["explorer"].path[0], runs["myopic"].path[0])
    assert (tmp_path / "behaviour.png").stat().st_size > 1000
