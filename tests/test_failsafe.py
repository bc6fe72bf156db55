"""Failsafes: geofence, telemetry rejection, the twin's offboard-loss hold-then-land."""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ["MAVLINK20"] = "1"

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from flight.links.failsafe import (  # noqa: E402
    FailsafeConfig,
    Geofence,
    LowHeightWatch,
    TelemetryFilter,
)
from tests.support import sitl_vehicle_on_a_sink  # noqa: E402

# PX4's OFFBOARD as DO_SET_MODE carries it: (base mode, main mode, sub mode), pymavlink's.
_, OFFBOARD_MAIN, _ = mavutil.px4_map["OFFBOARD"]


def test_geofence_grows_the_area_by_the_margin():
    fence = Geofence.around((-5, 5, -5, 5), FailsafeConfig(fence_margin=1.0))
    assert fence.contains(np.array([5.9, -5.9, 3.0]))
    assert not fence.contains(np.array([6.1, 0.0, 3.0]))
    assert not fence.contains(np.array([0.0, 0.0, 25.0]))  # above the 20 m ceiling
    assert not fence.contains(np.array([np.nan, 0.0, 3.0]))


def _fires(readings, **limits) -> list[bool]:
    watch = LowHeightWatch(FailsafeConfig(**limits))
    return [watch.feed(t, h, usable) for t, h, usable in readings]


def test_the_minimum_height_failsafe_needs_readings_in_a_row():
    # (time s, range m, usable): a lone 0.1 m spike among 1 m readings does not fire it;
    # two usable readings in a row under 0.3 m do, on the second.
    lone = [(0.0, 1.0, True), (0.05, 0.1, True), (0.1, 1.0, True), (0.15, 0.1, True)]
    assert _fires(lone) == [False] * 4
    assert _fires(lone, low_readings=1) == [False, True, False, False]  # once only
    pair = [(0.0, 1.0, True), (0.05, 0.2, True), (0.1, 0.29, True), (0.15, 0.1, True)]
    assert _fires(pair) == [False, False, True, False]
    # An unusable reading between two low ones neither counts nor breaks the run; a reading
    # at exactly the minimum is not under it.
    assert _fires([(0.0, 0.2, True), (0.05, 0.2, False), (0.1, 0.2, True)]) == [False,
                                                                              False, True]
    assert _fires([(0.0, 0.3, True), (0.05, 0.3, True)]) == [False, False]
    # A reading fed again (the MAVLink link re-reads its buffer at every check) is one
    # reading, not two.
    assert _fires([(0.0, 0.2, True), (0.0, 0.2, True)]) == [False, False]
    assert _fires(pair, min_height_agl=0.0) == [False] * 4  # 0: off
    for bad in (0, 1.5, -1):
        with pytest.raises(ValueError, match="low_readings"):
            FailsafeConfig(low_readings=bad)


def test_invalid_and_stuck_ranges_are_rejected_and_counted():
    f = TelemetryFilter(FailsafeConfig(stuck_count=4, stuck_distance=0.3))
    assert f.range(250, 5, 1000, 100)
    assert not f.range(1000, 5, 1000, 100)  # at max: "nothing"
    assert not f.range(5, 5, 1000, 100)  # at min
    assert not f.range(250, 5, 1000, 1)  # signal_quality 1: invalid
    ok = [f.range(300, 5, 1000, 100, np.array([0.1 * i, 0, 3])) for i in range(8)]
    # The same value while moving 0.7 m: rejected from the 4th repeat once moved > 0.3 m.
    assert ok[:3] == [True] * 3 and not any(ok[4:])
    assert f.rejected["range_invalid"] == 3 and f.rejected["range_stuck"] >= 4
    assert not f.pose(np.array([np.nan, 0, 0])) and f.rejected["pose"] == 1


def _cmd(v, gcs, wall, command, *p):
    p = list(p) + [0.0] * (7 - len(p))
    m = gcs.command_long_encode(1, 1, command, 0, *p)
    m.pack(gcs)
    v.handle(m, wall)


def _sp(v, gcs, wall, xyz_ned):
    m = gcs.set_position_target_local_ned_encode(
        0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE,
        *xyz_ned, 0, 0, 0, 0, 0, 0, 0.0, 0.0)
    m.pack(gcs)
    v.handle(m, wall)


def test_twin_refuses_offboard_without_setpoints_then_holds_then_lands_on_loss():
    v, gcs, _ = sitl_vehicle_on_a_sink()
    wall = 0.0

    def run(seconds):
        nonlocal wall
        for _ in range(int(seconds / 0.02)):
            wall += 0.02
            v.advance(wall)

    def mode() -> str:  # what the heartbeat says, read by pymavlink
        return mavutil.interpret_px4_mode(0, v.commander.custom_mode)

    cmd = mavlink.MAV_CMD_DO_SET_MODE
    custom = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    _cmd(v, gcs, wall, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    _cmd(v, gcs, wall, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, np.nan, np.nan, np.nan,
         v.frame.origin[2] + 3.0)  # param7: an altitude in the twin's world frame
    run(4.0)
    _cmd(v, gcs, wall, cmd, custom, OFFBOARD_MAIN)
    assert mode() != "OFFBOARD"  # no setpoints yet: refused (PX4's rule)
    for _ in range(10):
        _sp(v, gcs, wall, (0.0, 0.0, -3.0))
        run(0.05)
    _cmd(v, gcs, wall, cmd, custom, OFFBOARD_MAIN)
    assert mode() == "OFFBOARD"
    # The stream stops: after 1 s it holds (AUTO_LOITER), 2 s later it lands.
    run(1.2)
    assert mode() == "LOITER"
    z_hold = v.quadrotor.true_state().position[2] - v.frame.origin[2]
    assert abs(z_hold - 3.0) < 0.2
    run(2.0)
    assert mode() == "LAND"
    # 3 m down: 2.7 m at MPC_LAND_SPEED 0.5 m/s and 0.3 m at 0.1 m/s is 8.4 s, then
    # COM_DISARM_LAND's 2 s after touch-down.
    run(12.0)
    assert v.commander.landed and not v.commander.armed
    assert [f[0] for f in v.stats.failsafes] == ["offboard_lost_hold", "offboard_lost_land",
                                                 "auto_disarm_land"]
