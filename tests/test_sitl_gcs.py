"""What a ground station or SDK asks of `bopomdp sitl` on connecting and to fly it, over real
UDP, with pymavlink as the ground station: the requests MAVSDK 4.1 was seen to send
(REQUEST_MESSAGE for AUTOPILOT_VERSION and HOME_POSITION, REQUEST_AUTOPILOT_CAPABILITIES,
SET_MESSAGE_INTERVAL, the parameter protocol, NAV_TAKEOFF with NaN parameters, COMMAND_INT)
and the mission download ground stations make, and the answers each must get. Every number
comes from pymavlink's dialect. tests/test_sitl_mavsdk.py flies the vehicle with MAVSDK.
"""

from __future__ import annotations

import math
import os

import numpy as np
import pytest

os.environ["MAVLINK20"] = "1"

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as M  # noqa: E402

from flight.mission.streams import terrain_stream  # noqa: E402
from tests.support import sitl_process  # noqa: E402
from twin.models.terrain_gen import make_terrain  # noqa: E402
from twin.sitl.params import PARAMS  # noqa: E402

NAN = math.nan
MAV_RESULT_ACCEPTED, MAV_RESULT_DENIED = M.MAV_RESULT_ACCEPTED, M.MAV_RESULT_DENIED
MAV_RESULT_UNSUPPORTED = M.MAV_RESULT_UNSUPPORTED
SET_INTERVAL, GET_INTERVAL = M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAV_CMD_GET_MESSAGE_INTERVAL
# Waits are bounded in the vehicle's time (time_boot_ms, on the 25 Hz position stream), so a
# loaded machine only makes them longer; 1 Hz wall-time messages (SYS_STATUS,
# EXTENDED_SYS_STATE) come every 5 s of it at --speed 5, so 15 s sees at least two.
WITHIN_S = 15.0
SILENT_S = 60.0  # no message at all for this long: the vehicle died (a hang guard only)


@pytest.fixture(scope="module")
def gcs():
    """A sitl vehicle at 5x real time standing at (0, 0) on hills (seed 0), and a pymavlink
    ground-station connection to it that has seen its heartbeat."""
    with sitl_process("--speed", "5", "--start", "0,0") as port:
        conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255,
                                          source_component=190)
        try:
            hb = None
            for _ in range(60):  # the vehicle listens already: it answers our first heartbeat
                conn.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                hb = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
                if hb is not None:
                    break
            assert hb is not None, "no heartbeat from the sitl"
            # QGroundControl looks for the autopilot's heartbeat from component 1.
            assert hb.get_srcComponent() == M.MAV_COMP_ID_AUTOPILOT1
            assert hb.autopilot == M.MAV_AUTOPILOT_PX4 and hb.type == M.MAV_TYPE_QUADROTOR
            yield conn
        finally:
            conn.close()


def _recv(conn, mtype: str, within_s: float = WITHIN_S, where=lambda m: True,
          after_ms: int = -1):
    """The next `mtype` message for which where(m) holds (and, if it has a time_boot_ms,
    stamped after after_ms), or None once within_s s of the vehicle's time have passed."""
    start = None
    while True:
        m = conn.recv_match(blocking=True, timeout=SILENT_S)
        assert m is not None, "the vehicle went silent"
        stamp = getattr(m, "time_boot_ms", None)
        if m.get_type() == mtype and where(m) and (stamp is None or stamp > after_ms):
            return m
        if stamp is not None:
            start = stamp if start is None else start
            if stamp - start > within_s * 1000:
                return None


def _command(conn, command: int, *params: float, reply: str | None = None):
    """Send COMMAND_LONG; return (ACK result, the reply message of type `reply` or None)."""
    p = (list(params) + [0.0] * 7)[:7]
    conn.mav.command_long_send(1, 1, command, 0, *p)
    ack = _recv(conn, "COMMAND_ACK", where=lambda m: m.command == command)
    assert ack is not None, f"no COMMAND_ACK for command {command}"
    msg = None
    if reply is not None and ack.result == MAV_RESULT_ACCEPTED:
        msg = _recv(conn, reply)
    return ack.result, msg


def _params(conn, n: int) -> dict[str, tuple[float, int, int]]:
    """The next n PARAM_VALUEs by name (fewer if WITHIN_S s of vehicle time pass first)."""
    out = {}
    while len(out) < n and (m := _recv(conn, "PARAM_VALUE")) is not None:
        out[m.param_id] = (m.param_value, m.param_index, m.param_count)
    return out


def test_autopilot_version_on_request(gcs):
    result, version = _command(gcs, M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                               reply="AUTOPILOT_VERSION")
    assert result == MAV_RESULT_ACCEPTED
    # MISSION_INT: MAVSDK refuses missions client-side to a vehicle without it.
    for bit in (M.MAV_PROTOCOL_CAPABILITY_MAVLINK2, M.MAV_PROTOCOL_CAPABILITY_MISSION_INT,
                M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT,
                M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED):
        assert version.capabilities & bit
    result, version = _command(gcs, M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1,
                               reply="AUTOPILOT_VERSION")
    assert result == MAV_RESULT_ACCEPTED and version is not None


def test_sys_status_says_what_mavsdk_health_needs(gcs):
    m = _recv(gcs, "SYS_STATUS")
    assert m is not None
    # MAVSDK (telemetry_impl.cpp): present and healthy gyro, accelerometer, a vision position
    # for is_local_position_ok, PREARM_CHECK healthy for is_armable; no GPS, no magnetometer.
    for bit in (M.MAV_SYS_STATUS_SENSOR_3D_GYRO, M.MAV_SYS_STATUS_SENSOR_3D_ACCEL,
                M.MAV_SYS_STATUS_SENSOR_VISION_POSITION, M.MAV_SYS_STATUS_PREARM_CHECK):
        assert m.onboard_control_sensors_present & bit and m.onboard_control_sensors_health & bit
    for bit in (M.MAV_SYS_STATUS_SENSOR_GPS, M.MAV_SYS_STATUS_SENSOR_3D_MAG):
        assert not m.onboard_control_sensors_present & bit


def test_command_int_is_answered(gcs):
    # MAVSDK's goto_location: DO_REPOSITION in a global frame, "change mode" in param2.
    gcs.mav.command_int_send(1, 1, M.MAV_FRAME_GLOBAL_INT, M.MAV_CMD_DO_REPOSITION, 0, 0, -1,
                             M.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE, 0, NAN, 470000000,
                             80000000, 500.0)
    ack = _recv(gcs, "COMMAND_ACK", where=lambda m: m.command == M.MAV_CMD_DO_REPOSITION)
    # PX4's Commander: a switch to Hold at a global point, which needs a global position.
    assert ack is not None and ack.result == M.MAV_RESULT_TEMPORARILY_REJECTED
    gcs.mav.command_int_send(1, 1, M.MAV_FRAME_GLOBAL_INT, M.MAV_CMD_REQUEST_MESSAGE, 0, 0,
                             M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)
    ack = _recv(gcs, "COMMAND_ACK", where=lambda m: m.command == M.MAV_CMD_REQUEST_MESSAGE)
    assert ack is not None and ack.result == MAV_RESULT_ACCEPTED


def test_unsupported_requests_are_refused_not_ignored(gcs):
    interval, request = SET_INTERVAL, M.MAV_CMD_REQUEST_MESSAGE
    heartbeat, global_position = M.MAVLINK_MSG_ID_HEARTBEAT, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
    local = M.MAVLINK_MSG_ID_LOCAL_POSITION_NED
    assert _command(gcs, interval, heartbeat, 100000)[0] == MAV_RESULT_UNSUPPORTED  # 1 Hz
    assert _command(gcs, interval, global_position, 100000)[0] == MAV_RESULT_UNSUPPORTED
    assert _command(gcs, interval, local, -5)[0] == MAV_RESULT_DENIED  # not an interval
    assert _command(gcs, request, global_position)[0] == MAV_RESULT_UNSUPPORTED  # no GPS
    assert _command(gcs, 31000)[0] == MAV_RESULT_UNSUPPORTED  # no such command
    # A NaN where an integer goes is denied, and the vehicle keeps serving.
    assert _command(gcs, M.MAV_CMD_DO_SET_MODE, NAN, 6, 0)[0] == MAV_RESULT_DENIED
    assert _command(gcs, request, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                    reply="AUTOPILOT_VERSION")[1] is not None


def test_parameter_list_read_and_set(gcs):
    gcs.mav.param_request_list_send(1, 1)
    listed = _params(gcs, len(PARAMS))
    assert set(listed) == {p.name for p in PARAMS}
    assert sorted(i for _, i, _ in listed.values()) == list(range(len(PARAMS)))
    assert {c for _, _, c in listed.values()} == {len(PARAMS)}
    assert listed["MIS_TAKEOFF_ALT"][0] == pytest.approx(2.5)

    gcs.mav.param_set_send(1, 1, b"MIS_TAKEOFF_ALT", 1.5, 9)
    assert _params(gcs, 1)["MIS_TAKEOFF_ALT"][0] == pytest.approx(1.5)
    gcs.mav.param_set_send(1, 1, b"MIS_TAKEOFF_ALT", 500.0, 9)  # out of range: kept
    assert _params(gcs, 1)["MIS_TAKEOFF_ALT"][0] == pytest.approx(1.5)
    gcs.mav.param_request_read_send(1, 1, b"MIS_TAKEOFF_ALT", -1)
    assert _params(gcs, 1)["MIS_TAKEOFF_ALT"][0] == pytest.approx(1.5)
    gcs.mav.param_request_read_send(1, 1, b"", 1)  # by index
    assert set(_params(gcs, 1)) == {PARAMS[1].name}


def test_mission_download_finds_no_mission_and_uploads_are_refused(gcs):
    gcs.mav.mission_request_list_send(1, 1, 0)
    count = _recv(gcs, "MISSION_COUNT")
    assert count is not None and count.count == 0
    gcs.mav.mission_count_send(1, 1, 3, 0)  # an upload of 3 items
    ack = _recv(gcs, "MISSION_ACK")
    assert ack is not None and ack.type == M.MAV_MISSION_UNSUPPORTED
    gcs.mav.mission_clear_all_send(1, 1, 0)
    ack = _recv(gcs, "MISSION_ACK")
    assert ack is not None and ack.type == M.MAV_MISSION_ACCEPTED


def _boot_ms_gaps(conn, mtype: str, n: int) -> list[int]:
    """Gaps (ms of sim time) between the next n+1 messages of type mtype."""
    stamps = []
    while len(stamps) <= n and (m := _recv(conn, mtype)) is not None:
        stamps.append(m.time_boot_ms)
    return list(np.diff(stamps))


def test_message_intervals_are_set_read_and_restored(gcs):
    # The default: 25 Hz of sim time, every other 50 Hz control tick.
    assert set(_boot_ms_gaps(gcs, "LOCAL_POSITION_NED", 10)) == {40}
    assert _command(gcs, SET_INTERVAL, 32, 200_000)[0] == MAV_RESULT_ACCEPTED  # 5 Hz
    _, reply = _command(gcs, GET_INTERVAL, 32, reply="MESSAGE_INTERVAL")
    assert reply.message_id == 32 and reply.interval_us == 200_000
    _recv(gcs, "LOCAL_POSITION_NED")  # the switch-over
    assert set(_boot_ms_gaps(gcs, "LOCAL_POSITION_NED", 5)) == {200}
    # 50 ms on the 20 ms tick: every 2 or 3 ticks, keeping the average.
    assert _command(gcs, SET_INTERVAL, 132, 50_000)[0] == MAV_RESULT_ACCEPTED
    gaps = _boot_ms_gaps(gcs, "DISTANCE_SENSOR", 21)[1:]
    assert set(gaps) <= {40, 60} and np.mean(gaps) == pytest.approx(50, abs=2)
    assert _command(gcs, SET_INTERVAL, 30, -1)[0] == MAV_RESULT_ACCEPTED  # ATTITUDE off
    # None stamped after the next position (ones sent before the change may be on their
    # way) within 5 s of the vehicle's time: 125 at the default 25 Hz.
    now_ms = _recv(gcs, "LOCAL_POSITION_NED").time_boot_ms
    assert _recv(gcs, "ATTITUDE", within_s=5.0, after_ms=now_ms) is None
    assert _command(gcs, GET_INTERVAL, 30, reply="MESSAGE_INTERVAL")[1].interval_us == -1
    for msg_id in (30, 32, 132):  # defaults back, for the tests that follow
        assert _command(gcs, SET_INTERVAL, msg_id, 0)[0] == MAV_RESULT_ACCEPTED
    _recv(gcs, "LOCAL_POSITION_NED")
    assert set(_boot_ms_gaps(gcs, "LOCAL_POSITION_NED", 10)) == {40}
    no_stream = M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
    assert _command(gcs, GET_INTERVAL, no_stream, reply="MESSAGE_INTERVAL")[1].interval_us == 0


def _landed_state(conn) -> int:
    m = _recv(conn, "EXTENDED_SYS_STATE")
    assert m is not None, "no EXTENDED_SYS_STATE"
    return m.landed_state


def test_takeoff_to_the_parameter_altitude_then_land(gcs):
    # Runs after the parameter test (file order): MIS_TAKEOFF_ALT is 1.5 m.
    gcs.mav.param_set_send(1, 1, b"MIS_TAKEOFF_ALT", 1.5, 9)
    assert _params(gcs, 1)["MIS_TAKEOFF_ALT"][0] == pytest.approx(1.5)
    terrain = make_terrain("hills", terrain_stream(0))  # as `bopomdp sitl --seed 0` builds it
    ground = float(terrain.height(np.zeros((1, 2)))[0])
    assert _landed_state(gcs) == M.MAV_LANDED_STATE_ON_GROUND
    assert _command(gcs, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)[0] == MAV_RESULT_ACCEPTED
    _, home = _command(gcs, M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION,
                       reply="HOME_POSITION")
    # Home: where it was armed, in the local frame whose origin is where it stood at boot:
    # at 0 within the estimate's error, PTAM's 3 cm noise on its random-walk drift (0.005
    # m/sqrt(s): ~5 cm after the ~100 s of sim time the tests before this one ran), so
    # 0.2 m; its altitude (mm) the world height of the estimate, the ground plus 6 mm.
    assert abs(home.x) < 0.2 and abs(home.y) < 0.2 and abs(home.z) < 0.2
    assert home.altitude / 1000 == pytest.approx(ground, abs=0.2)
    takeoff = (NAN,) * 7  # MAVSDK's PX4 take-off: every parameter NaN, MIS_TAKEOFF_ALT
    assert _command(gcs, M.MAV_CMD_NAV_TAKEOFF, *takeoff)[0] == MAV_RESULT_ACCEPTED

    # The climb is 1 m/s of sim time: 1.5 s, 38 positions at 25 Hz; 1000 is 40 s.
    z = None
    for _ in range(1000):
        pos = _recv(gcs, "LOCAL_POSITION_NED")
        z = None if pos is None else -pos.z
        if z is not None and z > 1.4 and abs(pos.vz) < 0.05:
            break
    # 1.5 m above home (z 0): within 0.15 m, the climb stops 0.1 m short, then holds on a
    # noisy estimate.
    assert z == pytest.approx(1.5, abs=0.15)
    assert _landed_state(gcs) == M.MAV_LANDED_STATE_IN_AIR

    assert _command(gcs, M.MAV_CMD_NAV_LAND)[0] == MAV_RESULT_ACCEPTED
    for _ in range(30):  # 1 Hz of wall time, 5 s of sim time each: ~6 s to land
        if _landed_state(gcs) == M.MAV_LANDED_STATE_ON_GROUND:
            break
    assert _landed_state(gcs) == M.MAV_LANDED_STATE_ON_GROUND
