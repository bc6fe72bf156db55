"""Fault injection in the twin: parsing, and each fault's effect on the sensor or the motion
(against the healthy twin of the same seed: the fault stream is an extra child stream, so
the two flights share every other random draw); the minimum-height failsafe through
`bopomdp fly`."""

from __future__ import annotations

import csv
import functools
import json
import re

import numpy as np
import pytest

from flight.cli import main
from flight.exits import EXIT_SAFE_STOP
from flight.experiments import campaign
from flight.experiments.campaign import run_one
from flight.links.failsafe import FailsafeConfig
from flight.links.twin import make_twin_link, mission_twin_link
from planner.actions import ActionSet, Pose
from twin.faults import FAULTS, FaultError, FaultSpec, parse_fault
from twin.models.terrain_gen import make_terrain

ALT = 3.0


@pytest.fixture(scope="module")
def hills():
    return make_terrain("hills", np.random.default_rng(0))


def _fly(terrain, faults=(), n=3, seed=1, failsafe=None):
    """Start at the origin, fly n straight-ish actions; (link, [RangeSamples])."""
    link = make_twin_link(terrain, ALT, np.random.default_rng(seed),
                          faults=[parse_fault(f) for f in faults], failsafe=failsafe)
    link.start(Pose(0.0, 0.0, 0.0), ALT)
    actions = ActionSet()
    return link, [link.fly(actions.actions(link.pose())[2]) for _ in range(n)]


@pytest.fixture(scope="module")
def healthy(hills):
    return _fly(hills)


# --- parsing -----------------------------------------------------------------------------------
def test_parse_keyword_and_positional_forms_agree():
    a = parse_fault("range-spikes:start=5,duration=3,strength=0.5")
    b = parse_fault("range-spikes:5,3,0.5")
    assert a == b == FaultSpec("range-spikes", 5.0, 3.0, 0.5)
    assert parse_fault("wind-gust") == FaultSpec("wind-gust", strength=FAULTS["wind-gust"].default)
    assert parse_fault("motor-weak:strength=0.3").start == 4.0  # defaults for the rest
    assert parse_fault(str(a)) == a  # str() round-trips (run.json stores faults as text)


@pytest.mark.parametrize("text", ["gremlins", "pose-loss:start=x", "pose-loss:1,2,3,4",
                                  "pose-loss:speed=2", "pose-loss:duration=0",
                                  "range-dropout:strength=1.5", "motor-weak:0,1,0.5",
                                  "wind-gust:start=-1", "pose-jump:nan", "",
                                  "pose-loss:start=1,start=2"])
def test_bad_fault_specs_are_one_line_errors(text):
    with pytest.raises(FaultError) as info:
        parse_fault(text)
    assert "\n" not in str(info.value)


# --- each fault happens in the twin ----------------------------------------------------------
def test_range_dropout_loses_readings(hills, healthy):
    link, faulty = _fly(hills, ["range-dropout:0,100,1"])
    assert sum(s.valid.sum() for s in healthy[1]) >= 20  # ~1% dropouts when healthy
    assert sum(s.valid.sum() for s in faulty) == 0       # strength 1: every reading lost
    assert link.faults.counts["range-dropout"] > 0


def test_range_spikes_move_readings_by_half_to_two_metres(hills, healthy):
    # The spikes' own sizes: the minimum-height failsafe (off here) would stop the flight at
    # the first one under 0.3 m (tests/test_twin_link.py).
    _, faulty = _fly(hills, ["range-spikes:0,100,1"], failsafe=FailsafeConfig(min_height_agl=0))
    diff = np.concatenate([f.range_m - h.range_m for f, h in zip(faulty, healthy[1],
                                                                  strict=True)])
    diff = diff[np.isfinite(diff)]
    assert len(diff) >= 20
    # Same physics and noise as the healthy flight, so the difference is the spike itself,
    # in SPIKE_RANGE_M (1e-9: float rounding of r + s - r).
    assert np.all((np.abs(diff) >= 0.5 - 1e-9) & (np.abs(diff) <= 2.0 + 1e-9))


def test_range_stuck_repeats_the_last_reading(hills):
    _, faulty = _fly(hills, ["range-stuck:0,100,1"])
    r = np.concatenate([s.range_m for s in faulty])
    assert np.all(np.isfinite(r)) and len(np.unique(r)) == 1


def test_pose_loss_makes_the_filter_coast_and_its_covariance_grow(hills, healthy):
    link, faulty = _fly(hills, ["pose-loss:0,100,1"])
    std_h = np.concatenate([s.info.position_std_m for s in healthy[1]])
    std_f = np.concatenate([s.info.position_std_m for s in faulty])
    assert std_h.max() < 0.03  # tracking: about the PTAM accuracy filtered (~1.5 cm)
    assert np.all(np.diff(std_f) > 0) and std_f[-1] > 0.3  # coasting: grows without bound
    assert link.faults.counts["pose-loss"] > 0
    cov = link.position_covariance()
    assert cov.shape == (3, 3) and np.sqrt(np.linalg.eigvalsh(cov)[-1]) > 0.3


def test_pose_jump_shifts_the_estimate(hills, healthy):
    _, faulty = _fly(hills, ["pose-jump:0,100,1"])
    # A 1 m relocalisation jump: the filter follows PTAM, so the estimate is ~1 m off the
    # truth (healthy: < 0.1 m; 0.8 leaves room for PTAM noise and drift).
    assert max(s.info.truth.estimate_error_end_m for s in healthy[1]) < 0.1
    assert min(s.info.truth.estimate_error_end_m for s in faulty) > 0.8


def test_wind_gust_pushes_the_true_vehicle(hills, healthy):
    link, faulty = _fly(hills, ["wind-gust:0,100,3"])
    assert np.linalg.norm(link.sim.wind_velocity()) == pytest.approx(3.0)
    moved = max(np.abs(f.info.truth.position - h.info.truth.position).max()
                for f, h in zip(faulty, healthy[1], strict=True))
    # A 3 m/s gust on a Crazyflie-class frame (C_d A = 0.004 m^2) pushes it ~3.5 cm before
    # the controller catches up; 1 cm is far above the 0 of an unchanged flight.
    assert moved > 0.01


def test_motor_weak_cuts_one_motor_and_then_recovers(hills, healthy):
    link = make_twin_link(hills, ALT, np.random.default_rng(1),
                          faults=[parse_fault("motor-weak:0,4,0.25")])
    link.start(Pose(0.0, 0.0, 0.0), ALT)  # 2 s settle: inside the window
    np.testing.assert_array_equal(link.sim.motor_efficiency, [0.75, 1.0, 1.0, 1.0])
    s = link.fly(ActionSet().actions(link.pose())[2])
    # The weak motor disturbs the attitude: tracking is worse than healthy (0.079 m vs
    # 0.121 m measured; 0.01 m margin).
    assert s.info.truth.tracking_max_m > healthy[1][0].info.truth.tracking_max_m + 0.01
    link.hold(2.0)  # past t = 4 s
    np.testing.assert_array_equal(link.sim.motor_efficiency, np.ones(4))


def test_no_fault_leaves_the_flight_bit_for_bit(hills, healthy):
    link, again = _fly(hills)
    assert link.faults is None
    for a, b in zip(again, healthy[1], strict=True):
        np.testing.assert_array_equal(a.range_m, b.range_m)


# --- the minimum-height failsafe through `bopomdp fly` -------------------------------------
def test_fly_stops_on_a_low_reading_lands_and_exits_3(tmp_path, capsys):
    # 1 m over flat ground, every reading spiked from 4 s: the first two downward spikes in a
    # row under the 0.3 m minimum height stop the mission (seed 0).
    np.save(tmp_path / "flat.npy", np.zeros((21, 21)))
    (tmp_path / "low.toml").write_text("altitude = 1.0\n")
    out = tmp_path / "run"
    rc = main(["fly", "--terrain", str(tmp_path / "flat.npy"), "--terrain-size", "10x10",
               "--config", str(tmp_path / "low.toml"), "--fault", "range-spikes:4,3,1",
               "--steps", "6", "--seed", "0", "--quiet", "--rerun", "off", "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == EXIT_SAFE_STOP
    assert len(err) == 1 and re.search(r"failsafe low_altitude: rangefinder read 0\.\d\d m, "
                                       r"under the minimum 0\.3 m above ground; landed", err[0])
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "low_altitude" and 0 < summary["steps_flown"] < 6
    with (out / "steps.csv").open() as fh:
        assert len(list(csv.DictReader(fh))) == summary["steps_flown"] + 1  # and the start
    with (out / "observations.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    # The step cut short is logged up to the reading that stopped it (no steps.csv row).
    cut = [r for r in rows if int(r["step"]) == summary["steps_flown"] + 1]
    assert cut and int(rows[-1]["step"]) == summary["steps_flown"] + 1
    ranges = [float(r["range_m"]) for r in cut if r["valid"] == "1"]
    assert 0.05 < ranges[-1] < 0.3  # above the sensor's 0.05 m minimum, where it says nothing
    low = [0.05 < r < 0.3 for r in ranges if r > 0.05]
    assert low[-2:] == [True, True]  # the second of the first two in a row stopped it
    assert not any(a and b for a, b in zip(low[:-2], low[1:-1], strict=True))
    assert f"{float(ranges[-1]):.2f}" in err[0]


def test_the_campaign_run_that_crashed_is_stopped_safe_by_the_failsafe(tmp_path, monkeypatch):
    # docs/faults.md's campaign run: a 1 m pose jump over a hill top, seed 2. Its reference
    # is the same run with the check off (min_height_agl 0), which comes within 0.15 m of
    # the ground (the campaign's "crashed"); with it on, the run stops low_altitude above that.
    jump = FaultSpec("pose-jump", strength=1.0)
    args = (jump, 2, 8, 20, 2, 0.15)
    safe = run_one(*args, tmp_path / "on")
    monkeypatch.setattr(campaign, "mission_twin_link",
                        functools.partial(mission_twin_link,
                                          failsafe=FailsafeConfig(min_height_agl=0.0)))
    free = run_one(*args, tmp_path / "off")
    assert free.status == "crashed" and free.min_clearance < 0.15
    assert safe.status == "low_altitude" and safe.min_clearance > free.min_clearance + 0.1
    # The cut step's readings are counted and logged: nothing lost.
    assert safe.lost == 0 and safe.produced < free.produced
