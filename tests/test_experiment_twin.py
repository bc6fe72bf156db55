"""Experiments on the twin fly `bopomdp fly`'s mission, its defence included
(flight.experiments.trial.trial_defence); the kinematic point robot, the paper's setting,
flies without it. Every flight here is the real MuJoCo twin; a fault is injected through the
twin's own fault injector (twin.faults), as `bopomdp fly --fault` does."""

from __future__ import annotations

import csv
import json
from dataclasses import replace
from pathlib import Path

import flight.links.twin as twin_links
from flight.cli import main
from flight.experiments.campaign import TruthWatch
from flight.experiments.config import ExperimentConfig
from flight.experiments.executors import FAIL_ENV, Job
from flight.experiments.outputs import write_cell
from flight.experiments.results import RESULTS_FILE, check_record, from_record, to_record
from flight.experiments.trial import run_trial, trial_defence
from flight.mission.config import MissionConfig
from flight.mission.defence import REASONS, DefenceConfig
from twin.faults import parse_fault

# Short twin trials: 10 MCTS iterations, a few steps of ~1.3 s of sim time each.
TWIN = ExperimentConfig(mission=MissionConfig(terrain="hills", steps=4, kappa=10.0,
                                              iterations=10, seed=7),
                        planners=("bopomdp",), trials=2, link="twin")


def test_the_twin_flies_fly_s_defence_and_the_point_robot_none():
    assert trial_defence("twin") == DefenceConfig()  # bopomdp fly's (flight/commands/fly.py)
    assert trial_defence("kinematic") is None
    point = run_trial(replace(TWIN, link="kinematic"), "bopomdp", 0)
    assert point.rejected is None and point.status == "completed"


def _with_fault(monkeypatch, text: str) -> list[TruthWatch]:
    """Every twin link an experiment trial builds in this process gets the fault `text`,
    and is watched (campaign.TruthWatch counts the readings it produced)."""
    real = twin_links.mission_twin_link
    watches: list[TruthWatch] = []

    def faulty(terrain, config, rng, faults=()):
        watches.append(TruthWatch(real(terrain, config, rng, (parse_fault(text),)), terrain))
        return watches[-1]

    monkeypatch.setattr(twin_links, "mission_twin_link", faulty)
    return watches


def test_a_twin_trial_keeps_a_stuck_sensor_s_readings_out_of_its_belief(monkeypatch):
    # A frozen driver repeats half the readings exactly from take-off on: the defence's
    # `stuck` check is the only one that rejects them (an undefended trial adds them all).
    watches = _with_fault(monkeypatch, "range-stuck:start=0,duration=100,strength=0.5")
    result = run_trial(TWIN, "bopomdp", 0)
    assert result.status == "completed" and len(result.rewards) == TWIN.mission.steps
    assert set(result.rejected) == set(REASONS)
    assert result.rejected["stuck"] > 0
    # The belief holds exactly the readings the defence accepted: every rejected one is out.
    produced = watches[0].produced
    assert len(result.samples_xy) == produced - sum(result.rejected.values())
    record = to_record(Job("", TWIN, "bopomdp", 0), result)
    check_record(json.loads(json.dumps(record)))
    assert from_record(record).rejected == result.rejected


def test_a_twin_trial_that_fails_safe_is_a_recorded_result(monkeypatch, tmp_path):
    # Tracking lost from sim second 4 for 30 s, longer than the defence's 8 s pose hold:
    # the mission lands early, as `bopomdp fly` would. The experiment records the trial
    # (its status, its map at landing, its shorter path) rather than failing the run.
    _with_fault(monkeypatch, "pose-loss:start=4,duration=30,strength=1")
    config = replace(TWIN, mission=replace(TWIN.mission, steps=8))
    result = run_trial(config, "bopomdp", 0)
    assert result.status == "failed_safe"
    assert 0 < len(result.rewards) < config.mission.steps
    assert len(result.path) == len(result.rewards) + 1
    full = replace(result, trial=1, status="completed")  # a completed trial beside it
    summary = write_cell(tmp_path, config, [result, full], [], 1.0, 1, "local")
    assert summary["planners"]["bopomdp"]["statuses"] == {"completed": 1, "failed_safe": 1}
    rows = list(csv.DictReader((tmp_path / "trial_metrics.csv").open()))
    assert [r["status"] for r in rows] == ["failed_safe", "completed"]
    assert int(rows[0]["steps"]) == len(result.rewards)
    assert (tmp_path / "accumulated_reward.png").stat().st_size > 1000


def _files(folder: Path) -> dict[str, object]:
    doc = json.loads((folder / "summary.json").read_text())
    for key in ("wall_time_s", "workers", "executor"):
        doc.pop(key)
    out = {name: (folder / name).read_bytes()
           for name in ("trials.csv", "trial_metrics.csv", "table1.md", "accumulated_reward.png")}
    return {**out, "summary": doc}


def test_a_resumed_twin_experiment_equals_an_uninterrupted_one(tmp_path, monkeypatch):
    args = ["experiment", "--link", "twin", "--terrain", "hills", "--planners", "bopomdp",
            "--trials", "2", "--steps", "4", "--kappa", "10", "--iterations", "10",
            "--seed", "7", "--workers", "1", "--quiet"]
    clean = tmp_path / "clean"
    assert main([*args, "--out", str(clean)]) == 0
    monkeypatch.setenv(FAIL_ENV, "bopomdp:1")  # trial 1 fails every attempt
    broken = tmp_path / "broken"
    assert main([*args, "--retries", "0", "--out", str(broken)]) == 1
    monkeypatch.delenv(FAIL_ENV)
    assert main(["experiment", "--resume", str(broken), "--quiet"]) == 0
    assert _files(broken) == _files(clean)
    records = [json.loads(x) for x in (clean / RESULTS_FILE).read_text().splitlines()]
    assert all(set(r["rejected"]) == set(REASONS) for r in records)  # screened, both trials
