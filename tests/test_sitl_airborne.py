"""A mission resumed on a vehicle that is still in the air: `bopomdp sitl` in a subprocess,
flown over real UDP by `bopomdp fly`, stopped by a pilot's takeover or by a SIGKILL of the
mission (its worker with it), then `bopomdp fly --resume`. Every assertion on the vehicle is
on its own log (--stats: its commands, setpoints and track), or on the run folder.

Wall times in the sitl's log are its time.monotonic(): CLOCK_MONOTONIC, shared by every
process of the machine, so they compare with this process's clock.
"""

from __future__ import annotations

import csv
import json
import os
import re
import time

import numpy as np
import pytest

os.environ["MAVLINK20"] = "1"

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as M  # noqa: E402

from flight.cli import main  # noqa: E402
from flight.exits import EXIT_SAFE_STOP  # noqa: E402
from flight.links.mavlink.airborne import flying  # noqa: E402
from flight.links.protocol import LinkError  # noqa: E402
from flight.mission.streams import terrain_stream  # noqa: E402
from tests.support import free_udp_port, sigkill_when_logged, sitl_with_stats  # noqa: E402
from twin.models.terrain_gen import make_terrain  # noqa: E402
from vehicle.mavlink import arducopter_custom_mode, px4_custom_mode  # noqa: E402

STEPS = 8  # the takeover at 1.5 m comes within 4 actions, however they turn
ARM, TAKEOFF, LAND = (M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_CMD_NAV_TAKEOFF,
                      M.MAV_CMD_NAV_LAND)
# What a resume in the air may command: the mode switch, a request for EXTENDED_SYS_STATE
# (when it has not come yet: 1 Hz wall) and, at the end of the mission, the landing.
RESUME_COMMANDS = {M.MAV_CMD_DO_SET_MODE, M.MAV_CMD_REQUEST_MESSAGE, LAND}
# The resume's first setpoint holds where the vehicle is: within the estimate's error
# (centimetres) plus the drift of a hover between two 0.1 s track rows; a setpoint at the
# mission's start pose or altitude instead would be metres off, or a take-off from the ground.
CONTINUITY_M = 0.15
HOVER_SIM_S = 15.0  # after a kill: 3 wall s at 5x, past the offboard-loss hold (1 s) and
# the 2 s after which the sitl lands when COM_OBL_RC_ACT is 4; longer under load
POSITION_ONLY = (M.POSITION_TARGET_TYPEMASK_VX_IGNORE | M.POSITION_TARGET_TYPEMASK_VY_IGNORE
                 | M.POSITION_TARGET_TYPEMASK_VZ_IGNORE | M.POSITION_TARGET_TYPEMASK_AX_IGNORE
                 | M.POSITION_TARGET_TYPEMASK_AY_IGNORE | M.POSITION_TARGET_TYPEMASK_AZ_IGNORE
                 | M.POSITION_TARGET_TYPEMASK_YAW_IGNORE
                 | M.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE)
# The vehicle's local origin in the world: the ground where it stands, at (0, 0) (the
# link's mavlink_origin, as the fly command takes it).
ORIGIN_Z = float(make_terrain("hills", terrain_stream(0)).height(np.zeros((1, 2)))[0])
ALTITUDE = 3.0  # the mission's (MissionConfig's default)
SILENT_S = 60.0  # no message at all for this long: the vehicle died (a hang guard only)


def _argv(tmp_path, link: str) -> list[str]:
    (tmp_path / "m.toml").write_text('planner = "random"\nstart = [0.0, 0.0, 0.0]\n')
    return ["fly", "--link", link, "--steps", str(STEPS), "--config", str(tmp_path / "m.toml"),
            "--rerun", "off", "--out", str(tmp_path / "run"), "--quiet", "--link-timeout", "8"]


def _resume(tmp_path, link: str) -> int:
    return main(["fly", "--resume", str(tmp_path / "run"), "--rerun", "off",
                 "--link-timeout", "8", "--link", link])


def _hovering(link: str, mode: int, lower_m: float = 0.0) -> float:
    """Wait, as a ground station listening to the vehicle, until its heartbeat reports
    `mode` (a custom_mode) armed and EXTENDED_SYS_STATE says it is in the air, then
    HOVER_SIM_S more of its own time: it hovers, left alone, instead of landing. Then, with
    `lower_m`, fly it that much lower, as a ground station flies ArduCopter in GUIDED (a
    position setpoint). Returns the height it hovers at, world z m."""
    conn = mavutil.mavlink_connection(link.replace("mavlink://", "udpout:"),
                                      source_system=255, source_component=190)
    try:
        seen, since, stamp = set(), None, 0
        while since is None or stamp - since < HOVER_SIM_S * 1000:
            conn.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            m = conn.recv_match(blocking=True, timeout=SILENT_S)
            assert m is not None, "the vehicle went silent"
            if m.get_type() == "HEARTBEAT" and m.type != M.MAV_TYPE_GCS:
                assert m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED, "it disarmed"
                if m.custom_mode == mode:
                    seen.add("mode")
            elif m.get_type() == "EXTENDED_SYS_STATE":
                assert m.landed_state != M.MAV_LANDED_STATE_LANDING, "it lands"
                if m.landed_state == M.MAV_LANDED_STATE_IN_AIR:
                    seen.add("air")
            elif m.get_type() == "LOCAL_POSITION_NED":  # the vehicle's clock, ms
                stamp, here = m.time_boot_ms, m
                if since is None and seen == {"mode", "air"}:
                    since = stamp
        if lower_m:
            z = here.z + lower_m  # NED: down is +z
            t_end = here.time_boot_ms + 30_000  # 0.6 m at MPC_Z_VEL_MAX_DN 1 m/s: ~1 s
            while abs(here.z - z) > 0.05:
                conn.mav.set_position_target_local_ned_send(
                    here.time_boot_ms, 1, 1, M.MAV_FRAME_LOCAL_NED, POSITION_ONLY, here.x,
                    here.y, z, 0, 0, 0, 0, 0, 0, 0, 0)
                here = conn.recv_match(type="LOCAL_POSITION_NED", blocking=True,
                                       timeout=SILENT_S)
                assert here is not None and here.time_boot_ms < t_end, "it did not descend"
        return -here.z + ORIGIN_Z
    finally:
        conn.close()


def _check_vehicle(stats_path, t_between: float) -> dict:
    """The vehicle's own log across both sessions (t_between: wall time after the first
    session ended, before the resume): no arming or take-off after it, one flight from
    lift-off to the final landing (armed, never landed), and the resume's first setpoint
    where the vehicle was. Returns the log."""
    s = json.loads(stats_path.read_text())
    after = [c for c in s["command_log"] if c[0] > t_between]
    assert {c[1] for c in after} <= RESUME_COMMANDS, after
    assert not [c for c in after if c[1] in (ARM, TAKEOFF)]
    # Armed by the first session alone (a command is re-sent when its ack is late: each
    # attempt is logged), and landed by the resumed one alone, at its end.
    arms = [c for c in s["command_log"] if c[1] == ARM]
    assert arms and arms[-1][0] < t_between and arms[-1][2] == M.MAV_RESULT_ACCEPTED
    lands = [c for c in s["command_log"] if c[1] == LAND]
    assert lands and lands[0][0] > t_between
    track = np.array(s["track"])  # wall, sim s, x, y, z, armed, landed, custom_mode
    flown = track[(track[:, 0] < lands[0][0]) & (track[:, 0] > t_between)]
    assert len(flown) > 50 and np.all(flown[:, 5] == 1) and np.all(flown[:, 6] == 0)
    # ...and from the first session's lift-off on (before t_between) too.
    lifted = int(np.argmax(track[:, 6] == 0))
    span = track[lifted:][track[lifted:, 0] < lands[0][0]]
    assert np.all(span[:, 5] == 1) and np.all(span[:, 6] == 0), "it touched down between"
    sp = np.array(s["setpoint_log"])  # wall, x, y, z, offboard
    resumed = sp[sp[:, 0] > t_between]
    first = resumed[0]
    at = track[int(np.argmin(np.abs(track[:, 0] - first[0])))]
    assert np.linalg.norm(first[1:4] - at[2:5]) < CONTINUITY_M, (first, at)
    assert resumed[:, 4].any()  # flown in OFFBOARD (GUIDED) again
    return s


def _check_run(out, first_lines: list[str], first_steps: int, mode: str) -> None:
    """The run folder: the first session's rows kept as they were, every step once in
    steps.csv, no row twice, the mission completed, the airborne start recorded."""
    final = (out / "observations.csv").read_text().splitlines()
    assert final[:len(first_lines)] == first_lines  # append-only: nothing lost
    assert len(set(final)) == len(final)  # no reading logged twice
    with (out / "observations.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    # Every DISTANCE_SENSOR message of each step's flight (25 Hz, a second or more a step).
    assert all(sum(r["step"] == str(k) for r in rows) >= 20 for k in range(1, STEPS + 1))
    with (out / "steps.csv").open() as fh:
        assert [int(r["step"]) for r in csv.DictReader(fh)] == list(range(STEPS + 1))
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["steps_flown"] == STEPS
    assert summary["observations"] == sum(r["accepted"] == "1" for r in rows)
    start = summary["airborne_start"]
    assert start["after_step"] == first_steps and start["mode"] == mode
    assert len(start["position"]) == 3 and start["position"][2] > 1.0  # in the air


@pytest.mark.parametrize("autopilot, pilot_mode", [("px4", "POSCTL"), ("ardupilot", "LOITER")])
def test_resume_after_a_pilots_takeover_continues_in_the_air(tmp_path, capsys, autopilot,
                                                            pilot_mode):
    """The pilot takes over 1.5 m from where the vehicle armed (the second or third action:
    tests/test_sitl_faults.py); the mission stops, mode_changed, the vehicle hovering in the
    pilot's mode; `fly --resume` takes it back there and finishes the mission."""
    with sitl_with_stats(tmp_path, "--pilot-takeover", "1.5", "--autopilot", autopilot) as (
            link, stats):
        assert main(_argv(tmp_path, link)) == EXIT_SAFE_STOP
        out = tmp_path / "run"
        stopped = json.loads((out / "summary.json").read_text())
        assert stopped["status"] == "mode_changed" and 0 < stopped["steps_flown"] < STEPS
        assert stopped["airborne_start"] is None  # it took off
        first_lines = (out / "observations.csv").read_text().splitlines()
        t_between = time.monotonic()  # its worker has exited: no frame of it comes later
        capsys.readouterr()
        assert _resume(tmp_path, link) == 0
    s = _check_vehicle(stats, t_between)
    assert s["takeover_wall"] < t_between
    err = capsys.readouterr().err
    flown = "OFFBOARD" if autopilot == "px4" else "GUIDED"
    assert f"in the air in {pilot_mode} at" in err
    assert f"taken back in {flown}, no arming, no take-off" in err
    assert "armed in" not in err and "taking off" not in err
    _check_run(out, first_lines, stopped["steps_flown"], pilot_mode)


@pytest.mark.parametrize("autopilot, hover_mode, lower_m", [
    # PX4: offboard loss, then COM_OBL_RC_ACT 0: the pilot's position mode, hovering.
    ("px4", "POSCTL", 0.0),
    # ArduCopter: GUIDED has no offboard loss; it holds its last target, in GUIDED; and a
    # ground station then flies it 0.6 m lower, so that the resume climbs back first.
    ("ardupilot", "GUIDED", 0.6)])
def test_resume_after_the_mission_was_killed_continues_in_the_air(tmp_path, capsys, autopilot,
                                                                  hover_mode, lower_m):
    """The mission and its worker die at once (a SIGKILL of its process group) in step 4;
    the autopilot's own offboard-loss behaviour leaves the vehicle hovering; `fly --resume`
    takes it back there (climbing back to the mission's altitude before it flies on), flies
    step 4 again and finishes."""
    custom = (px4_custom_mode(hover_mode) if autopilot == "px4"
              else arducopter_custom_mode(hover_mode))
    with sitl_with_stats(tmp_path, "--autopilot", autopilot, "--param", "COM_OBL_RC_ACT=0") as (
            link, stats):
        out = tmp_path / "run"
        sigkill_when_logged(_argv(tmp_path, link), out / "steps.csv", 4)  # rows 0..3
        height = _hovering(link, custom, lower_m)
        t_between = time.monotonic()
        first_lines = (out / "observations.csv").read_text().splitlines()
        assert _resume(tmp_path, link) == 0
    s = _check_vehicle(stats, t_between)
    err = capsys.readouterr().err
    assert f"in the air in {hover_mode} at" in err and "taking off" not in err
    # The kill's offboard loss, held, never landed (then the auto-disarm after the landing).
    failsafes = [f[0] for f in s["failsafes"]]
    assert failsafes == (["offboard_lost_hold"] if autopilot == "px4" else []) + [
        "auto_disarm_land"]
    _check_run(out, first_lines, 3, hover_mode)
    # Taken back at the height it hovered at (the mission's, or 0.6 m lower: 0.1 m for the
    # hover's drift and the estimate), then straight up (or down) to the mission's altitude
    # where it was before it moves on: every setpoint away from the first one's x, y is at
    # one altitude (1e-4 m: the float32 fields of the message; the climb's x, y are the
    # same floats sent again, a diagonal climb's would move), the mission's: 0.01 m for the
    # vehicle's log being in its own world, whose origin rests 6 mm above the ground the
    # link takes it to be on (flight.commands.fly.mavlink_origin).
    start = json.loads((tmp_path / "run" / "summary.json").read_text())["airborne_start"]
    assert abs(start["position"][2] - height) < 0.1
    assert abs(height - (ALTITUDE - lower_m)) < 0.1
    sp = np.array(s["setpoint_log"])
    resumed = sp[sp[:, 0] > t_between]
    away = np.hypot(*(resumed[:, 1:3] - resumed[0, 1:3]).T) > 1e-4
    assert away.any() and np.ptp(resumed[away, 3]) < 1e-4
    assert abs(resumed[away, 3][0] - ALTITUDE) < 0.01
    assert abs(resumed[0, 3] - height) < 0.1  # the first held where it was


@pytest.mark.parametrize("state, mode, words", [
    (M.MAV_LANDED_STATE_LANDING, "LAND", "is landing (LAND)"),
    (M.MAV_LANDED_STATE_IN_AIR, "RTL", "in the air in RTL"),
    (M.MAV_LANDED_STATE_IN_AIR, "MISSION", "in the air in MISSION"),
    (M.MAV_LANDED_STATE_TAKEOFF, "TAKEOFF", "in the air in TAKEOFF"),
    (None, "POSCTL", "does not say whether it is in the air")])
def test_a_flying_vehicle_is_not_taken_from_its_autopilot(state, mode, words):
    with pytest.raises(LinkError, match=re.escape(words)):
        flying(True, state, mode, True, "v")


def test_a_vehicle_on_the_ground_or_held_is_told_apart():
    on_ground = M.MAV_LANDED_STATE_ON_GROUND
    assert not flying(False, None, "POSCTL", True, "v")  # disarmed: no landed state needed
    assert not flying(True, on_ground, "OFFBOARD", True, "v")
    air = M.MAV_LANDED_STATE_IN_AIR
    assert flying(True, air, "LOITER", True, "v") and flying(True, air, "POSHOLD", False, "v")
    with pytest.raises(LinkError):  # ArduCopter's AUTO is its mission
        flying(True, air, "AUTO", False, "v")


@pytest.mark.parametrize("word, says", [("NOPE=1", "NAME one of"),
                                        ("COM_OBL_RC_ACT=3", "takes 0, 4, 5"),
                                        ("MPC_TKO_SPEED=nan", "takes 0.3 to 3"),
                                        ("COM_OBL_RC_ACT", "NAME=VALUE")])
def test_a_bad_sitl_param_is_one_line(capsys, word, says):
    assert main(["sitl", "--port", str(free_udp_port()), "--param", word]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and says in err[0]


def _ground_station_flies(link: str, east_m: float) -> None:
    """As a ground station: switch the (ArduCopter) vehicle to GUIDED, fly it to east_m m
    east of its origin (world x; its local frame is NED: east is y) at its height, and leave
    it hovering in LOITER. Every wait is bounded in the vehicle's time."""
    conn = mavutil.mavlink_connection(link.replace("mavlink://", "udpout:"),
                                      source_system=255, source_component=190)

    def recv(mtype: str):
        m = conn.recv_match(type=mtype, blocking=True, timeout=SILENT_S)
        assert m is not None, "the vehicle went silent"
        return m

    def set_mode(name: str) -> None:
        conn.mav.command_long_send(1, 1, M.MAV_CMD_DO_SET_MODE, 0,
                                   M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                   arducopter_custom_mode(name), 0, 0, 0, 0, 0)
        while (ack := recv("COMMAND_ACK")).command != M.MAV_CMD_DO_SET_MODE:
            pass
        assert ack.result == M.MAV_RESULT_ACCEPTED

    try:
        conn.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        here = recv("LOCAL_POSITION_NED")  # the vehicle answers the heartbeat's sender
        set_mode("GUIDED")
        t_end = here.time_boot_ms + 60_000  # 6 m at MPC_XY_VEL_MAX 2 m/s: ~3 s
        z = here.z
        while abs(here.y - east_m) > 0.1 or abs(here.x) > 0.1:
            conn.mav.set_position_target_local_ned_send(
                here.time_boot_ms, 1, 1, M.MAV_FRAME_LOCAL_NED, POSITION_ONLY, 0.0, east_m, z,
                0, 0, 0, 0, 0, 0, 0, 0)
            here = recv("LOCAL_POSITION_NED")
            assert here.time_boot_ms < t_end, "it did not get there"
        set_mode("LOITER")
    finally:
        conn.close()


def test_a_vehicle_outside_the_geofence_is_not_taken_back_until_it_is_inside(tmp_path,
                                                                            capsys):
    """After the takeover the pilot (a ground station here) flies the vehicle outside the
    mapped area's geofence (the 10 m hills grown by 1 m: |x| <= 6 m) and leaves it in
    LOITER: the resume refuses, one line, sending the vehicle nothing and writing nothing;
    flown back inside, the same resume goes on."""
    with sitl_with_stats(tmp_path, "--pilot-takeover", "1.5", "--autopilot", "ardupilot") as (
            link, stats):
        assert main(_argv(tmp_path, link)) == EXIT_SAFE_STOP
        out = tmp_path / "run"
        files = [p for p in out.iterdir() if p.is_file() and p.name != ".lock"]
        before = {p.name: p.read_bytes() for p in files}
        _ground_station_flies(link, 6.5)
        t_refused = time.monotonic()
        capsys.readouterr()
        assert main(["fly", "--resume", str(out), "--rerun", "off", "--quiet",
                     "--link-timeout", "8", "--link", link]) == 2
        t_after = time.monotonic()
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "outside the geofence" in err[0], err
        assert {p.name: p.read_bytes() for p in files} == before
        assert sorted(p.name for p in out.iterdir() if p.name != ".lock") == sorted(before)
        _ground_station_flies(link, 2.0)
        t_between = time.monotonic()
        assert _resume(tmp_path, link) == 0
    s = json.loads(stats.read_text())
    window = [c for c in s["command_log"] if t_refused < c[0] < t_after]
    assert {c[1] for c in window} <= {M.MAV_CMD_REQUEST_MESSAGE}  # nothing to fly it
    sp = np.array(s["setpoint_log"])
    assert not np.any((sp[:, 0] > t_refused) & (sp[:, 0] < t_after))
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["steps_flown"] == STEPS
    assert summary["airborne_start"]["mode"] == "LOITER"
    assert abs(summary["airborne_start"]["position"][0] - 2.0) < 0.15  # where it was flown
    _check_vehicle(stats, t_between)
