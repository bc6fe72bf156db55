"""Failsafes end to end: `bopomdp sitl` in a subprocess with a test-only fault, flown over
real UDP by `bopomdp fly --link mavlink://` or a MavlinkLink; every assertion is on what the
*vehicle* received (its --stats log), or on the run folder.

Wall times in the sitl's log are its time.monotonic(); on Linux that is CLOCK_MONOTONIC,
shared by every process of the machine, so they compare with this process's clock.
"""

from __future__ import annotations

import contextlib
import csv
import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest

os.environ["MAVLINK20"] = "1"

from flight.cli import main  # noqa: E402
from flight.exits import EXIT_SAFE_STOP  # noqa: E402
from flight.links.failsafe import FailsafeConfig, GeofenceBreach  # noqa: E402
from flight.links.mavlink.link import MavlinkConfig, MavlinkLink  # noqa: E402
from flight.links.mavlink.setpoints import GoTo  # noqa: E402
from flight.links.protocol import LinkError  # noqa: E402
from planner.actions import ActionSet, Pose  # noqa: E402
from tests.support import free_udp_port, sitl_with_stats  # noqa: E402
from twin.sitl.link_faults import LOW_RANGE_M, LinkFaults  # noqa: E402

FS = FailsafeConfig()  # the limits the CLI's link flies with
HB_PERIOD_S = 1.0  # the sitl's heartbeat period (wall)
SLACK_S = 0.3  # scheduling on a loaded 2-core machine: worker loop 5 ms, sitl loop 5 ms,
# plus process wake-ups; measured < 0.05 s when idle. Used only where lateness cannot make
# an assertion fail (a lower bound, or the start of a window that lateness only shortens).
LATE_S = 3.0  # how late a reaction may come when the machine is loaded: the link's and
# the sitl's processes can be descheduled for whole seconds on a busy 2-core CI (measured
# reactions when idle: ~25 ms for the low reading, ~50 ms for the heartbeat deadline). A
# reaction *early* is a bug at any load and is bounded tightly.


def _fly(tmp_path, link: str, steps: int, *extra: str) -> tuple[int, dict]:
    (tmp_path / "m.toml").write_text('planner = "random"\nstart = [0.0, 0.0, 0.0]\n')
    out = tmp_path / "run"
    rc = main(["fly", "--link", link, "--steps", str(steps), "--config",
               str(tmp_path / "m.toml"), "--rerun", "off", "--out", str(out), "--quiet",
               "--link-timeout", "8", *extra])
    summary = json.loads((out / "summary.json").read_text()) if (out / "summary.json"
                                                                 ).exists() else {}
    return rc, summary


def test_heartbeat_stops_mission_holds_then_lands_within_deadline(tmp_path, capsys):
    with sitl_with_stats(tmp_path, "--stop-heartbeat-after", "3") as (link, stats_path):
        rc, summary = _fly(tmp_path, link, 40)  # 40 actions take ~15 s: cut short at ~3 s
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == EXIT_SAFE_STOP
    assert len(err) == 1 and "link_lost" in err[0] and "held, then landed" in err[0]
    assert "landed; landed" not in err[0]  # the failsafe's own words, not said twice
    assert summary["status"] == "link_lost" and 0 < summary["steps_flown"] < 40
    s = json.loads(stats_path.read_text())
    t_stop = s["heartbeat_stopped_wall"]  # first heartbeat *not* sent
    assert t_stop is not None
    lands = [c for c in s["command_log"] if c[1] == 21]  # MAV_CMD_NAV_LAND
    assert lands and lands[0][2] == 0  # accepted: the vehicle was flying
    t_land = lands[0][0]
    # The last heartbeat went out in [t_stop - HB_PERIOD_S, t_stop); the worker holds
    # link_loss_s after it and lands link_loss_land_s later.
    deadline = FS.link_loss_s + FS.link_loss_land_s
    assert t_stop - HB_PERIOD_S + deadline - SLACK_S < t_land < t_stop + deadline + LATE_S
    sp = np.array(s["setpoint_log"])  # (wall, x, y, z, offboard)
    before = sp[(sp[:, 0] > t_stop - 2.0) & (sp[:, 0] < t_stop - HB_PERIOD_S)]
    assert np.ptp(before[:, 1:3], axis=0).max() > 0.2  # it was flying actions
    # The hold: every setpoint between hold and land is one point (bit-equal floats).
    hold = sp[(sp[:, 0] > t_land - FS.link_loss_land_s + SLACK_S) & (sp[:, 0] < t_land)]
    assert len(hold) > 20 and np.ptp(hold[:, 1:4], axis=0).max() == 0.0
    # Then no setpoint at all (a landing vehicle gets none); 50 ms for frames in flight.
    assert not np.any(sp[:, 0] > t_land + 0.05)


def test_geofence_breach_is_refused_and_nothing_outside_is_sent(tmp_path):
    with sitl_with_stats(tmp_path) as (spec, stats_path):
        link = MavlinkLink(spec, (-2.0, 2.0, -2.0, 2.0), MavlinkConfig(link_timeout=8.0))
        fence = link.fence  # the area grown by 1 m: |x|, |y| <= 3 m, z in [-1, 20] m
        try:
            link.start(Pose(0.0, 0.0, 0.0), 3.0)
            far = ActionSet(length=5.0).all_actions(link.pose())[2]  # 5 m straight on
            with pytest.raises(GeofenceBreach):
                link.fly(far)
            # Past the action check, the worker checks every setpoint: a go-to 10 m east is
            # cut at the fence and held there.
            t_sent, here = link.position()
            link.send_stream(GoTo(here, np.array([10.0, here[1], 3.0]), 0.0, 1.0))
            # Wait for the event in the vehicle's time: the fence is under 3 m away at 1 m/s,
            # so the go-to meets it within 3 vehicle s; 10 s leaves its ramp-up a margin.
            while not any(e[0] == "fence_refused" for e in link.events):
                link.poll(0.05)
                assert link.position()[0] < t_sent + 10.0, "the go-to never met the fence"
                assert link.link_state == "ok", "the vehicle went silent"  # no hang on it
            link.land()
        finally:
            link.close()
    assert link.stats["refused"] > 0
    sp = np.array(json.loads(stats_path.read_text())["setpoint_log"])
    assert len(sp) > 50
    assert np.all(fence.contains(sp[:, 1:4]))  # nothing outside the fence on the wire
    # ...and the go-to did reach the fence, so the check was exercised: one 30 Hz step of
    # 1 m/s at 5x is 0.17 m.
    assert sp[:, 1].max() > fence.x1 - 0.2


@pytest.mark.parametrize("fault, reason", [("stuck", "range_stuck"),
                                           ("invalid", "range_invalid")])
def test_distance_sensor_fault_is_rejected_and_counted(tmp_path, fault, reason):
    # Fault once the vehicle is 1.5 m from where it armed: take-off, the hold and the first
    # 1 m action are clean (tracking keeps it within 0.5 m of its plan); the fault comes in
    # the second action or, if the turns curl it back, the third (five 1 m arcs of the
    # tightest turn, 60 degrees, lie on a circle 1.91 m across, 1.65 m from the start after
    # two), and the fifth sees nothing else. A time would count the hover while the client
    # plans, five-fold at --speed 5 on a loaded machine: a 6 s fault once fell in step 1.
    with sitl_with_stats(tmp_path, "--range-fault", f"{fault}@1.5m") as (link, _):
        rc, summary = _fly(tmp_path, link, 5)
    assert rc == 0 and summary["status"] == "completed"
    counts = summary["telemetry_rejected"]
    # 25 Hz readings, ~1.2 s per action: a stuck reading passes 8 times (stuck_count), then
    # every one is rejected; an invalid one never passes.
    assert counts.get(reason, 0) > 40
    rows = list(csv.DictReader((tmp_path / "run" / "observations.csv").open()))
    last = [r for r in rows if r["step"] == "5"]
    # Every DISTANCE_SENSOR message of the action (25 Hz, a second or more), all refused.
    assert len(last) >= 20 and all(r["valid"] == "0" for r in last)
    first = [r for r in rows if r["step"] == "1"]
    assert sum(r["valid"] == "1" for r in first) >= 4  # before the fault: readings good
    if fault == "invalid":  # (a stuck reading passes 8 times, ~0.3 m, before it is caught)
        # No reading passed from past 1.5 m: the rows log the estimated pose, within
        # 0.25 m of the true one the trigger measures (the filter's error is centimetres;
        # the vehicle moves 4 cm between two 25 Hz readings).
        away = [np.hypot(float(r["x"]), float(r["y"])) for r in rows if r["valid"] == "1"]
        assert max(away) < 1.5 + 0.25


@pytest.mark.parametrize("autopilot, pilot_mode", [("px4", "POSCTL"), ("ardupilot", "LOITER")])
def test_a_pilots_takeover_stops_the_mission_and_leaves_the_vehicle_to_the_pilot(
        tmp_path, capsys, autopilot, pilot_mode):
    # The pilot flips the RC mode switch once the vehicle is 1.5 m from where it armed (in
    # the second or third action: see the range-fault test). The mission must stop and send
    # nothing more: no setpoint, no hold of its own, no NAV_LAND (which would take the
    # vehicle back from the pilot), whatever its failsafes would do otherwise.
    with sitl_with_stats(tmp_path, "--pilot-takeover", "1.5", "--autopilot", autopilot) as (
            link, stats_path):
        rc, summary = _fly(tmp_path, link, 40)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == EXIT_SAFE_STOP
    assert summary["status"] == "mode_changed", summary["stop_reason"]
    assert 0 < summary["steps_flown"] < 40
    # Named as the autopilot names its modes (pymavlink's tables, not ours).
    flown = "OFFBOARD" if autopilot == "px4" else "GUIDED"
    assert f"left {flown} for {pilot_mode}" in summary["stop_reason"]
    assert len(err) == 1 and "failsafe mode_changed" in err[0] and "; landed" not in err[0]
    s = json.loads(stats_path.read_text())
    t_takeover = s["takeover_wall"]
    assert t_takeover is not None
    assert not [c for c in s["command_log"] if c[1] == 21]  # no MAV_CMD_NAV_LAND, ever
    assert not [c for c in s["command_log"] if c[0] > t_takeover]  # no command at all
    # The setpoints stop once the mission has seen the new mode: its next heartbeat (1 Hz
    # wall) and its worker's next queue read, within LATE_S on a loaded machine.
    sp = np.array(s["setpoint_log"])
    assert sp[:, 0].max() - t_takeover < HB_PERIOD_S + LATE_S
    assert not np.any(sp[sp[:, 0] > t_takeover, 4])  # none flown: the pilot's mode ignores them


def test_a_range_fault_starts_at_its_time_or_its_distance_and_stays():
    timed = LinkFaults(range_fault="low", range_fault_start=6.0)
    assert timed.range_fault_at(100.0, None) is None  # not armed: no clock yet
    assert [timed.range_fault_at(t, 10.0, 99.0) for t in (15.9, 16.0)] == [None, "low"]
    placed = LinkFaults(range_fault="invalid", range_fault_after_m=1.5)
    # The distance alone decides (the farthest the vehicle has been, so it stays on).
    assert [placed.range_fault_at(1e6, 0.0, d) for d in (1.49, 1.5)] == [None, "invalid"]
    assert placed.range_fault_at(0.0, None, 9.0) is None
    with pytest.raises(ValueError, match="distance must be >= 0 m"):
        LinkFaults(range_fault="low", range_fault_after_m=-1.0)


def test_signed_flight_works_and_unsigned_sender_is_ignored(tmp_path):
    key = tmp_path / "key.txt"
    key.write_text("test passphrase\n")
    with sitl_with_stats(tmp_path, "--signing-key", str(key)) as (spec, stats_path):
        rc, summary = _fly(tmp_path, spec, 2, "--signing-key", str(key))
        t_signed_done = time.monotonic()
        # Then an unsigned GCS to the same (running, answering) vehicle: refused.
        link = None
        # It hears the signed heartbeats, and its unsigned commands go unanswered: the line
        # names signing as the cause.
        with pytest.raises(LinkError, match=r"no COMMAND_ACK .* requires signed commands"):
            link = MavlinkLink(spec, (-5.0, 5.0, -5.0, 5.0), MavlinkConfig(link_timeout=1.5))
            link.start(Pose(0.0, 0.0, 0.0), 3.0)
        if link is not None:
            link.close()
    assert rc == 0 and summary["status"] == "completed" and summary["steps_flown"] == 2
    s = json.loads(stats_path.read_text())
    assert s["setpoints"] > 30
    # The unsigned frames were counted bad and none of its commands was handled.
    assert s["bad_frames"] > 0
    assert s["command_log"] and max(c[0] for c in s["command_log"]) < t_signed_done


def test_signed_link_ignores_an_unsigned_vehicle(tmp_path):
    key = tmp_path / "key.bin"
    key.write_bytes(bytes(range(32)))
    with sitl_with_stats(tmp_path) as (spec, _):
        link = None
        # It gives up after its own link_timeout (the message names it), not at a wall-clock
        # bound of this test's.
        with pytest.raises(LinkError, match=r"no heartbeat from .* within 1\.5 s \(signing: "):
            link = MavlinkLink(spec, (-5.0, 5.0, -5.0, 5.0), MavlinkConfig(link_timeout=1.5),
                               signing_key=key.read_bytes())
        assert link is None


def test_time_limit_holds_and_stops_cleanly(tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(["fly", "--link", "kinematic", "--steps", "5", "--rerun", "off", "--out",
               str(out), "--quiet", "--time-limit", "1e-9"])
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "time_limit" and summary["steps_flown"] == 0
    assert summary["stop_reason"].startswith("mission time limit 1e-09 s reached")
    assert "stopped: mission time limit" in capsys.readouterr().out



HOLD_TOL_M = 1e-6  # the hold is one ENU point re-sent as the same float32 NED fields, so
# in practice bit-equal; 1 um only forgives float noise, far below one 30 Hz step of a
# flown spline (>= 0.02 m even at its 2 m/s^2 ramp-up, at 5x)


def test_low_range_holds_at_once_then_lands_and_exits_failsafe(tmp_path, capsys):
    # Once the vehicle is 1.5 m from where it armed (in its second or third action, as in
    # test_distance_sensor_fault_is_rejected_and_counted) the rangefinder reads 0.15 m,
    # under the 0.3 m minimum height: take-off, the hold and the first action fly clean,
    # and the fault meets it flying.
    with sitl_with_stats(tmp_path, "--range-fault", "low@1.5m") as (link, stats_path):
        rc, summary = _fly(tmp_path, link, 40)  # ~15 s of actions, cut short in the 2nd or 3rd
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == EXIT_SAFE_STOP
    assert len(err) == 1 and "failsafe low_altitude" in err[0]
    assert summary["status"] == "low_altitude" and 0 < summary["steps_flown"] < 40
    assert "under the minimum" in summary["stop_reason"]
    # The action it cut short is logged up to the low reading that stopped it (the step's
    # rows, without a steps.csv row): flown heights, then the low ones. When the two low
    # readings in a row came between two actions (the next being planned; the link reads
    # them at the next action's first check) that action read nothing before the stop and
    # has no rows; every logged reading is then a flown height.
    with (tmp_path / "run" / "observations.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    cut = [r for r in rows if int(r["step"]) == summary["steps_flown"] + 1]
    ranges = [float(r["range_m"]) for r in rows if r["valid"] == "1"]
    low = ranges.index(LOW_RANGE_M) if LOW_RANGE_M in ranges else len(ranges)
    assert min(ranges[:low]) > 1.0 and set(ranges[low:]) <= {LOW_RANGE_M}
    if cut:  # it ends the log, on the reading that fired the failsafe
        assert rows[-1] is cut[-1] and float(cut[-1]["range_m"]) == LOW_RANGE_M
    else:  # at most the first of the two was logged, at the end of the last action flown
        assert len(ranges) - low <= 1
    s = json.loads(stats_path.read_text())
    t_fault = s["range_fault_wall"]  # the first low reading left the vehicle
    assert t_fault is not None
    lands = [c for c in s["command_log"] if c[1] == 21]  # MAV_CMD_NAV_LAND
    assert len(lands) == 1 and lands[0][2] == 0 and lands[0][0] > t_fault  # accepted
    t_land = lands[0][0]
    # The GCS landed it, not the vehicle's offboard-loss failsafe (then it disarmed itself).
    assert not [f for f in s["failsafes"] if f[0].startswith("offboard_lost")]
    sp = np.array(s["setpoint_log"])  # (wall, x, y, z, offboard)
    before = sp[(sp[:, 0] > t_fault - 0.5) & (sp[:, 0] < t_fault)]
    assert np.ptp(before[:, 1:3], axis=0).max() > 0.2  # it was flying actions (~2 m/s wall)
    after = sp[(sp[:, 0] > t_fault) & (sp[:, 0] < t_land)]
    hold_p = after[-1, 1:4]  # the last setpoint before the landing: the hold point
    at_hold = np.abs(after[:, 1:4] - hold_p).max(axis=1) <= HOLD_TOL_M
    first = int(np.argmax(at_hold))
    # Held at once: the link reacts to the second low reading in a row (FailsafeConfig
    # .low_readings; 25 Hz vehicle time, i.e. 8 ms wall after the first) at its next 20 ms
    # wait, and the worker's next 30 Hz setpoint is the hold; LATE_S for a loaded machine.
    assert after[first, 0] - t_fault < LATE_S
    assert np.all(at_hold[first:])  # ...and from then on one point until NAV_LAND
    # The mission's hold() lasts hold_time (1 vehicle s = 0.2 s wall at 5x) before the CLI
    # lands: at 30 Hz that is ~6 setpoints; 3 leaves room for scheduling.
    assert len(after) - first >= 3
    assert abs(hold_p[2] - before[-1, 3]) <= HOLD_TOL_M  # no climb, no descent: same height
    # Then no setpoint at all (a landing vehicle gets none); 50 ms for frames in flight.
    assert not np.any(sp[:, 0] > t_land + 0.05)


@contextlib.contextmanager
def _router_with_strangers(vehicle_link: str):
    """A MAVLink router (as mavlink-router on a real drone) between the client and the
    vehicle, over real UDP, that also forwards the link's other talkers to the client: the
    vehicle's own camera (system 1, component 100, MAV_AUTOPILOT_INVALID) and another
    vehicle (system 2: an autopilot, disarmed, custom mode 0), each heartbeating at 5 Hz,
    the camera from the start, the other vehicle once the client has heard the vehicle's
    own heartbeat (which of two vehicles heard first to fly is not the client's to guess).
    Yields (the client's link spec, a list that counts the strangers' heartbeats sent)."""
    import select
    import socket
    import threading

    from pymavlink.dialects.v20 import common as mavlink

    vehicle = ("127.0.0.1", int(vehicle_link.rsplit(":", 1)[1]))
    port = free_udp_port()
    front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    front.bind(("127.0.0.1", port))
    back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    back.bind(("127.0.0.1", 0))
    client, sent, done = [], [], threading.Event()

    class ToClient:
        def write(self, data: bytes) -> None:
            if client:
                front.sendto(data, client[0])
                sent.append(1)

    camera = mavlink.MAVLink(ToClient(), srcSystem=1, srcComponent=100)
    other = mavlink.MAVLink(ToClient(), srcSystem=2, srcComponent=1)
    reader = mavlink.MAVLink(None)  # the vehicle's frames, as the client reads them
    reader.robust_parsing = True
    heard = []

    def route() -> None:
        next_beat = time.monotonic()
        while not done.is_set():
            for sock in select.select([front, back], [], [], 0.05)[0]:
                data, addr = sock.recvfrom(65536)
                if sock is front:
                    client[:] = [addr]
                    back.sendto(data, vehicle)
                elif client:
                    front.sendto(data, client[0])
                    heard.extend(m for m in reader.parse_buffer(data) or []
                                 if m.get_type() == "HEARTBEAT")
            if time.monotonic() >= next_beat:
                camera.heartbeat_send(mavlink.MAV_TYPE_CAMERA, mavlink.MAV_AUTOPILOT_INVALID,
                                      0, 0, mavlink.MAV_STATE_ACTIVE)
                if heard:
                    other.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR,
                                         mavlink.MAV_AUTOPILOT_PX4, 0, 0,
                                         mavlink.MAV_STATE_STANDBY)
                next_beat += 0.2

    thread = threading.Thread(target=route, daemon=True)
    thread.start()
    try:
        yield f"mavlink://127.0.0.1:{port}", sent
    finally:
        done.set()
        thread.join()
        front.close()
        back.close()


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_other_talkers_on_the_link_are_not_taken_for_the_vehicle(tmp_path, autopilot):
    # The vehicle's camera's heartbeat (MAV_AUTOPILOT_INVALID, mode 0, disarmed) was taken
    # for the vehicle's: "the vehicle left OFFBOARD for UNKNOWN", failsafe mode_changed, and
    # the vehicle left in the air without setpoints; its commands went to the camera.
    with sitl_with_stats(tmp_path, "--autopilot", autopilot) as (link, stats_path), \
            _router_with_strangers(link) as (routed, strangers):
        rc, summary = _fly(tmp_path, routed, 3)
    assert rc == 0, summary.get("stop_reason")
    assert len(strangers) > 10  # heard all along the mission (5 Hz each, several seconds)
    assert summary["status"] == "completed" and summary["steps_flown"] == 3
    s = json.loads(stats_path.read_text())
    assert s["setpoints"] > 0 and s["commands"] > 0  # the vehicle itself was flown


REFUSING_VEHICLE = """
import sys, time
from pymavlink import mavutil
port, refused, result = (int(v) for v in sys.argv[1:4])
m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=1, source_component=1)
print("listening", flush=True)
t0 = next_beat = time.monotonic()
while True:
    now = time.monotonic()
    msg = m.recv_match(blocking=True, timeout=0.02)
    if msg is not None and msg.get_type() == "COMMAND_LONG":
        if msg.command == refused:  # PX4 says why first
            m.mav.statustext_send(mavutil.mavlink.MAV_SEVERITY_CRITICAL,
                                  b"Arming denied: Resolve system health failures")
        m.mav.command_ack_send(msg.command, result if msg.command == refused else 0)
    if now >= next_beat:
        t = int((now - t0) * 1000)
        try:  # a PX4 quadrotor, disarmed, on the ground
            m.mav.heartbeat_send(2, 12, 1, 0, 3)
            m.mav.local_position_ned_send(t, 0, 0, 0, 0, 0, 0)
            m.mav.attitude_send(t, 0, 0, 0, 0, 0, 0)
            m.mav.distance_sensor_send(t, 5, 4000, 3, 0, 0, 25, 255)
        except OSError:  # no client yet
            pass
        next_beat = now + 0.05
"""


@pytest.mark.parametrize(("command", "result", "names"), [
    (400, 1, "command 400 MAV_CMD_COMPONENT_ARM_DISARM: MAV_RESULT_TEMPORARILY_REJECTED"),
    (176, 2, "command 176 MAV_CMD_DO_SET_MODE: MAV_RESULT_DENIED"),
])
def test_a_vehicle_that_refuses_to_arm_is_named_with_its_reason(tmp_path, capsys, command,
                                                               result, names):
    # It said "vehicle refused command 400 (MAV_RESULT 1)": numbers a user must look up,
    # and not the vehicle's own reason. A stand-in for a real drone whose pre-arm checks
    # fail (the sitl's never do on the ground), over real UDP.
    port = free_udp_port()
    vehicle = subprocess.Popen([sys.executable, "-c", REFUSING_VEHICLE, str(port),
                                str(command), str(result)], stdout=subprocess.PIPE,
                               text=True, env={**os.environ, "MAVLINK20": "1"})
    try:
        assert vehicle.stdout.readline() == "listening\n"
        rc, _ = _fly(tmp_path, f"udpout:127.0.0.1:{port}", 2)
    finally:
        vehicle.kill()
        vehicle.wait()
        vehicle.stdout.close()
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1, err
    assert err[0] == (f"bopomdp: error: the vehicle refused {names}; it says 'Arming denied: "
                      f"Resolve system health failures'")
    assert not (tmp_path / "run").exists()  # nothing flown, nothing kept
