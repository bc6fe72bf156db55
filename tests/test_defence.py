"""The mission's defences: screening rules, the pose hold, and defended twin missions under
every fault (no rejected reading reaches the belief, nothing is lost, no crash)."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest

from flight.experiments.campaign import run_one
from flight.links.protocol import FlightInfo, RangeSamples
from flight.mission.defence import DefenceConfig, screen, wait_for_pose
from flight.mission.logs import SCREENED_COLUMNS
from planner.gp import GaussianProcess
from planner.kernels import RBF
from twin.faults import FAULTS, parse_fault

NOISE_VAR = 0.05**2


def _belief(rng: np.random.Generator) -> GaussianProcess:
    """A GP confident around the origin (a flat 1 m terrain, 200 points in [-1, 1]^2)."""
    gp = GaussianProcess(RBF(variance=1.0, lengthscale=1.0), noise_var=NOISE_VAR)
    xy = rng.uniform(-1, 1, size=(200, 2))
    gp.add(xy, 1.0 + 0.05 * rng.standard_normal(200))
    return gp


def _samples(xy, z, range_m=None, std=None) -> RangeSamples:
    n = len(z)
    info = FlightInfo(position_std_m=None if std is None else np.asarray(std, dtype=float))
    r = np.arange(n, dtype=float) + 2.0 if range_m is None else np.asarray(range_m, float)
    return RangeSamples(xy=np.asarray(xy, float), z=np.asarray(z, float),
                        valid=np.isfinite(z), t=np.arange(n, dtype=float), range_m=r,
                        info=info)


def test_gate_rejects_outliers_only_where_the_belief_is_confident():
    gp = _belief(np.random.default_rng(0))
    # Two readings near the origin (confident): 1.05 m agrees, 2.0 m is ~19 sigma off;
    # one 2.0 m reading far away (x = 8 m: posterior std ~ prior 1 m) is not gated.
    s = _samples([[0.1, 0.0], [0.0, 0.1], [8.0, 0.0]], [1.05, 2.0, 2.0])
    out = screen(gp, s, DefenceConfig(), NOISE_VAR)
    assert list(out.reason) == ["", "gate", ""]
    assert list(out.accepted) == [True, False, True]
    assert out.counts()["gate"] == 1


def test_a_belief_of_small_signal_variance_is_not_confident_where_it_has_no_readings():
    # A learned belief on gentle ground: signal std 0.15 m, under confident_std 0.3 m, so
    # its std is under 0.3 m everywhere; readings only around the origin. 1 m above it is
    # off by 6 predictive std near the readings (gated) and 3 m away, where no reading
    # has shrunk its variance (a step it has not crossed yet), too: that one must enter.
    rng = np.random.default_rng(2)
    gp = GaussianProcess(RBF(variance=0.15**2, lengthscale=1.0), noise_var=NOISE_VAR)
    gp.add(rng.uniform(-0.5, 0.5, size=(100, 2)), 0.02 * rng.standard_normal(100))
    s = _samples([[0.1, 0.0], [3.0, 0.0]], [1.0, 1.0])
    assert float(np.sqrt(gp.posterior(s.xy, grad=False).var[1])) < 0.3  # "confident" by std
    out = screen(gp, s, DefenceConfig(), NOISE_VAR)
    assert list(out.reason) == ["gate", ""]
    # The share is what decides: with 1 (any variance counts) the far reading is gated too.
    assert list(screen(gp, s, DefenceConfig(confident_share=1.0), NOISE_VAR).reason) == [
        "gate", "gate"]


def test_pose_stuck_and_invalid_reasons():
    gp = _belief(np.random.default_rng(1))
    s = _samples([[0.0, 0.0]] * 4, [1.0, 1.0, np.nan, 1.0], range_m=[2.0, 2.0, np.nan, 2.5],
                 std=[0.01, 0.01, 0.01, 0.5])
    out = screen(gp, s, DefenceConfig(), NOISE_VAR, last_range=1.7)
    # Reading 2 repeats reading 1's range exactly; 3 is the sensor's own invalid; 4 came
    # from a 0.5 m-std pose.
    assert list(out.reason) == ["", "stuck", "invalid", "pose"]
    assert out.last_range == 2.5
    # The previous action's last range carries over.
    out2 = screen(gp, _samples([[0.0, 0.0]], [1.0], range_m=[1.7]), DefenceConfig(),
                  NOISE_VAR, last_range=1.7)
    assert list(out2.reason) == ["stuck"]


class _CoastingLink:
    """A link whose position std is `std` until `good_after` seconds of hold."""

    def __init__(self, std: float, good_after: float) -> None:
        self.std, self.good_after, self.held = std, good_after, 0.0

    def position_covariance(self):
        s = 0.01 if self.held >= self.good_after else self.std
        return np.eye(3) * s * s

    def hold(self, duration=None):
        self.held += duration


def test_wait_for_pose_holds_until_usable_and_gives_up_after_max_hold():
    cfg = DefenceConfig(hold_step=0.5, max_hold=3.0)
    link = _CoastingLink(0.5, good_after=1.2)
    assert wait_for_pose(link, cfg) == (True, 1.5)  # three 0.5 s slices
    never = _CoastingLink(0.5, good_after=math.inf)
    assert wait_for_pose(never, cfg) == (False, 3.0)
    assert wait_for_pose(object(), cfg) == (True, 0.0)  # no covariance: kinematic link


@pytest.mark.parametrize("fault", [*(f"{n}:start=3,duration=4,strength={FAULTS[n].hi:g}"
                                     for n in FAULTS), "pose-loss:start=3,duration=30"])
def test_defended_mission_survives_each_fault(fault, tmp_path):
    out = run_one(parse_fault(fault), seed=0, steps=5, iterations=10, depth=2,
                  clearance=0.15, out=str(tmp_path / "run"))
    assert out.status in ("completed", "failed_safe")  # never "crashed"
    assert out.min_clearance > 0.15                    # the true vehicle kept clear
    assert out.produced > 0 and out.lost == 0          # every reading is in the log
    if "duration=30" in fault:
        assert out.status == "failed_safe"  # 30 s without tracking > max_hold: it lands
    run = tmp_path / "run"
    with (run / "observations.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert tuple(rows[0]) == SCREENED_COLUMNS
    rejected = [r for r in rows if r["accepted"] == "0"]
    assert all(r["reason"] in ("invalid", "pose", "stuck", "gate") for r in rejected)
    assert all(r["reason"] == "" for r in rows if r["accepted"] == "1")
    if fault.startswith(("range-stuck", "range-spikes", "pose-jump", "range-dropout",
                         "pose-loss")):
        assert rejected, "the fault produced no rejected reading"


@pytest.mark.parametrize("min_height", [0.0, 0.3])
def test_no_rejected_reading_reaches_the_belief(tmp_path, min_height):
    """Fly a defended mission directly and compare the belief with the log; with the
    minimum-height failsafe on, a spike under 0.3 m stops it mid-action."""
    from flight.links.failsafe import FailsafeConfig
    from flight.links.twin import make_twin_link
    from flight.mission.build import build_planner
    from flight.mission.config import MissionConfig
    from flight.mission.loop import run_mission
    from flight.mission.streams import mission_streams, planner_index, terrain_stream
    from twin.models.terrain_gen import make_terrain

    config = MissionConfig(steps=5, iterations=10, depth=2, seed=3)
    terrain = make_terrain(config.terrain, terrain_stream(3))
    start_rng, planner_rng, sensor_rng = mission_streams(3, 0, planner_index(config.planner))
    link = make_twin_link(terrain, config.altitude, sensor_rng,
                          faults=[parse_fault("range-spikes:3,6,1"),
                                  parse_fault("range-stuck:8,2,1")],
                          # One low reading is enough here (the default wants two in a
                          # row): the test is of the cut step's log, not of the trigger.
                          failsafe=FailsafeConfig(min_height_agl=min_height, low_readings=1))
    readings = []
    result = run_mission(config, link, build_planner(config, planner_rng), terrain, start_rng,
                         out_dir=tmp_path, defence=DefenceConfig(),
                         on_step=lambda rec: readings.append(len(rec.samples.z)))
    with (tmp_path / "observations.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    acc = np.array([[float(r["x"]), float(r["y"]), float(r["z"])] for r in rows
                    if r["accepted"] == "1"])
    # The belief holds exactly the accepted rows, in order (repr() round-trips floats).
    np.testing.assert_array_equal(result.samples_xy, acc[:, :2])
    np.testing.assert_array_equal(result.samples_z, acc[:, 2])
    if not min_height:
        assert sum(result.rejected[k] for k in ("gate", "stuck")) > 0
        # Every reading the link returned is a row: 20 Hz over 5 actions of a second or more.
        assert len(rows) == sum(readings) and len(readings) == 5 and min(readings) >= 19
        return
    # Stopped by a spike in an action (seed 3: the third): the finished steps' rows, then
    # the cut step's, up to the low reading, which is in the belief's log like the others.
    assert result.status == "low_altitude" and len(readings) < 5
    cut = [r for r in rows if int(r["step"]) == len(readings) + 1]
    assert len(rows) == sum(readings) + len(cut) and 0 < len(cut) < 19
    assert 0.05 < float(cut[-1]["range_m"]) < 0.3
