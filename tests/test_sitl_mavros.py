"""PX4's classic offboard take-off, as MAVROS's offb_node example in PX4's offboard guide flies
it, written with pymavlink over real UDP against `bopomdp sitl`: stream position setpoints
2 m above the take-off point, then switch to OFFBOARD and arm, in either order. Every
number comes from pymavlink (MAV_CMD_*, MAV_RESULT_*, mavutil.px4_map); every wait is
bounded by LOCAL_POSITION_NED messages received (25 Hz of the vehicle's simulated time).
"""

from __future__ import annotations

import os
import time

import pytest

os.environ["MAVLINK20"] = "1"

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from tests.support import sitl_vehicle  # noqa: E402

TARGET_DOWN_M = -2.0  # NED z of the setpoint: 2 m above the take-off point
STREAM_S = 0.05  # offb_node streams at 20 Hz
MAX_POSITIONS = 1500  # 60 s of the vehicle's time
# The heartbeat is 1 Hz of wall time, 125 positions apart at --speed 5: a mode or arming
# change shows within HEARTBEAT_POSITIONS (four heartbeats).
HEARTBEAT_POSITIONS = 500
POSITION_ONLY = (mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE
                 | mavlink.POSITION_TARGET_TYPEMASK_VY_IGNORE
                 | mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE
                 | mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE
                 | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE
                 | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE
                 | mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE)


class Companion:
    """A companion computer's loop: a setpoint every STREAM_S while it reads telemetry."""

    def __init__(self, port: int, vehicle) -> None:
        self.vehicle = vehicle  # the sitl's process: its death, not a silence, fails a wait
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255,
                                               source_component=mavlink.MAV_COMP_ID_ONBOARD_COMPUTER)
        self.next_sp = 0.0
        self.last: dict[str, object] = {}
        self.positions = 0
        self.acks: list = []

    def pump(self) -> None:
        """Send a setpoint when one is due, then take what arrived until the next is."""
        now = time.monotonic()
        if now >= self.next_sp:
            self.conn.mav.set_position_target_local_ned_send(
                0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, POSITION_ONLY, 0.0, 0.0, TARGET_DOWN_M,
                0, 0, 0, 0, 0, 0, 0.0, 0.0)
            self.next_sp = now + STREAM_S
        while (m := self.conn.recv_match(blocking=True, timeout=max(
                self.next_sp - time.monotonic(), 0.001))) is not None:
            self.last[m.get_type()] = m
            if m.get_type() == "LOCAL_POSITION_NED":
                self.positions += 1
            elif m.get_type() == "COMMAND_ACK":
                self.acks.append(m)
            if time.monotonic() >= self.next_sp:
                break

    def until(self, done, what: str, limit: int = MAX_POSITIONS) -> None:
        """Stream until done() is true; fail after `limit` more positions, or if the vehicle
        dies (its process exits: not a wall-clock silence, which a slow machine makes)."""
        end = self.positions + limit
        while not done():
            assert self.positions < end, f"{what}: not within {limit} positions"
            assert self.vehicle.poll() is None, f"{what}: the vehicle's process died"
            self.pump()

    def command(self, command: int, *params: float) -> int:
        """COMMAND_LONG, streaming on; its COMMAND_ACK's result."""
        p = (list(params) + [0.0] * 7)[:7]
        self.acks.clear()
        self.conn.mav.command_long_send(1, 1, command, 0, *p)
        self.until(lambda: any(a.command == command for a in self.acks), "COMMAND_ACK", 100)
        return next(a.result for a in self.acks if a.command == command)

    def set_mode(self, name: str) -> int:
        _, main, sub = mavutil.px4_map[name]
        return self.command(mavlink.MAV_CMD_DO_SET_MODE,
                            mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub)

    def heartbeat(self):
        return self.last.get("HEARTBEAT")

    def mode(self) -> str:
        hb = self.heartbeat()
        return mavutil.interpret_px4_mode(hb.base_mode, hb.custom_mode) if hb else "none"

    def armed(self) -> bool:
        hb = self.heartbeat()
        return bool(hb and hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    def down(self) -> float:
        return self.last["LOCAL_POSITION_NED"].z


def _take_off(c: Companion, order: str) -> None:
    c.until(lambda: c.positions >= 10, "telemetry")  # setpoints streaming since
    arm = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
    steps = ([lambda: c.set_mode("OFFBOARD"), lambda: c.command(arm, 1)] if order == "mode"
             else [lambda: c.command(arm, 1), lambda: c.set_mode("OFFBOARD")])
    for step in steps:
        assert step() == mavlink.MAV_RESULT_ACCEPTED
    c.until(lambda: c.heartbeat() is not None and c.armed() and c.mode() == "OFFBOARD",
            "heartbeat armed in OFFBOARD", HEARTBEAT_POSITIONS)
    # It leaves the ground on the setpoints alone and holds 2 m above the take-off point.
    c.until(lambda: abs(c.down() - TARGET_DOWN_M) < 0.1
            and abs(c.last["LOCAL_POSITION_NED"].vz) < 0.05, "the setpoint's height")


def test_offboard_takeoff_in_either_order_then_land_and_disarm():
    with sitl_vehicle("--speed", "5", "--start", "0,0") as (port, vehicle):
        c = Companion(port, vehicle)
        try:
            c.until(lambda: c.heartbeat() is not None, "heartbeat", HEARTBEAT_POSITIONS)
            # On the ground z is 0: the local origin is where the vehicle stood at boot.
            assert c.down() == pytest.approx(0.0, abs=0.06)  # the estimate's noise
            for order in ("mode", "arm"):  # OFFBOARD then arm (offb_node), arm then OFFBOARD
                assert c.set_mode("POSCTL") == mavlink.MAV_RESULT_ACCEPTED
                _take_off(c, order)
                assert c.command(mavlink.MAV_CMD_NAV_LAND) == mavlink.MAV_RESULT_ACCEPTED
                c.until(lambda: c.mode() == "LAND", "LAND", HEARTBEAT_POSITIONS)
                # Landed, it disarms by itself (COM_DISARM_LAND, 2 s) and stays down.
                c.until(lambda: not c.armed(), "auto-disarm")
                assert c.down() == pytest.approx(0.0, abs=0.1)
        finally:
            c.conn.close()
