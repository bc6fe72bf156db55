"""What the twin's MAVLink vehicle sends, and when.

The fast streams (LOCAL_POSITION_NED, ATTITUDE: the vehicle's *estimate*; DISTANCE_SENSOR:
the twin's rangefinder model) run on the sim clock, at most once a control tick; the slow
ones (SYS_STATUS, EXTENDED_SYS_STATE) on the wall clock, as the 1 Hz heartbeat does.
SET_MESSAGE_INTERVAL changes any of them but the heartbeat (twin.sitl.rates). Positions are
in the vehicle's local frame (NED about where it stood at boot, vehicle.frames.LocalFrame).

SYS_STATUS says what the twin has, as MAVSDK's health reads it (telemetry_impl.cpp,
process_sys_status): a 3D gyro and accelerometer, the PTAM pose as a vision position (so
`is_local_position_ok`), the rangefinder as a laser position, and the PREARM_CHECK bit
while the estimate is good enough to arm on (`is_armable`). It has no magnetometer and no
GPS: MAVSDK's magnetometer, global-position and so all-ok checks stay false.
"""

from __future__ import annotations

import time

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from twin.sitl.autopilot import LAND, TAKEOFF
from twin.sitl.commander import Commander
from twin.sitl.link_faults import LOW_RANGE_M, LinkFaults
from twin.sitl.rates import MessageRates
from vehicle.frames import LocalFrame, enu_to_ned, flu_to_frd, quat_enu_to_ned
from vehicle.rotations import quat_to_euler

FAST_STREAMS = (mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink.MAVLINK_MSG_ID_ATTITUDE,
                mavlink.MAVLINK_MSG_ID_DISTANCE_SENSOR)
SLOW_STREAMS = (mavlink.MAVLINK_MSG_ID_SYS_STATUS, mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE)
FAST_STREAM_S = 0.04  # 25 Hz of sim time
SLOW_STREAM_S = 1.0  # 1 Hz wall, as the heartbeat
SLOW_CLOCK_TICK_S = 0.05  # the finest slow-stream interval (the server loop's pace)
# MISSION_INT: MAVSDK uploads missions only to a vehicle that says so (and the vehicle then
# refuses them itself); COMMAND_INT: DO_REPOSITION and the rest are answered.
CAPABILITIES = (mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2)
# Sensors present, enabled and healthy (module docstring).
SENSORS = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
           | mavlink.MAV_SYS_STATUS_SENSOR_VISION_POSITION
           | mavlink.MAV_SYS_STATUS_SENSOR_LASER_POSITION)
PREARM_MAX_STD_M = 0.2  # the estimate's position std (each axis) that still allows arming
QUALITY_GOOD, QUALITY_INVALID = 100, 1  # DISTANCE_SENSOR signal_quality


class TelemetrySender:
    """The vehicle's outgoing messages on `mav` (a pymavlink MAVLink object), from the
    commander's state and the quadrotor's estimate and rangefinder. faults: the MAVLink-side
    faults to show; stats: the SitlStats that records when they began."""

    def __init__(self, mav, commander: Commander, frame: LocalFrame, system_id: int,
                 faults: LinkFaults, stats) -> None:
        self.mav, self.commander, self.system_id = mav, commander, system_id
        self.frame = frame
        self.quadrotor = commander.quadrotor
        self.faults, self.stats = faults, stats
        self.fast_rates = MessageRates({m: FAST_STREAM_S for m in FAST_STREAMS},
                                       self.quadrotor.dt)
        self.slow_rates = MessageRates({m: SLOW_STREAM_S for m in SLOW_STREAMS},
                                       SLOW_CLOCK_TICK_S)
        rf = self.quadrotor.config.rangefinder
        self.min_cm, self.max_cm = int(round(rf.min_range * 100)), int(round(rf.max_range * 100))
        self.last_cm = 0  # the last valid reading sent, cm
        self.armed_wall: float | None = None  # first armed, wall s / sim s
        self.armed_sim: float | None = None
        self.armed_xy: np.ndarray | None = None  # true position at the first arming, m
        self.farthest_m = 0.0  # the true position's farthest horizontal distance from it
        self.next_heartbeat = -np.inf

    def rates_of(self, msg_id: int) -> MessageRates:
        """The rate table a message id's stream is in (the slow one if none)."""
        return self.fast_rates if msg_id in self.fast_rates else self.slow_rates

    def note_armed(self, wall: float) -> None:
        """The faults' clocks start at the first arming."""
        if self.commander.armed and self.armed_wall is None:
            self.armed_wall, self.armed_sim = wall, self.quadrotor.time
            self.armed_xy = self.quadrotor.true_state().position[:2]

    def range_fault(self) -> str | None:
        """The range fault active now (LinkFaults.range_fault_at)."""
        return self.faults.range_fault_at(self.quadrotor.time, self.armed_sim,
                                          self.farthest_m)

    def note_travel(self) -> None:
        """Update farthest_m, and take over as a pilot would (LinkFaults.takeover_after_m)
        once the vehicle is that far from where it armed, in flight and in OFFBOARD."""
        faults = self.faults
        if self.armed_xy is None or (faults.range_fault_after_m is None
                                     and faults.takeover_after_m is None):
            return
        away = float(np.hypot(*(self.quadrotor.true_state().position[:2] - self.armed_xy)))
        self.farthest_m = max(self.farthest_m, away)
        commander = self.commander
        if (faults.takeover_after_m is not None and self.stats.takeover_wall is None
                and self.farthest_m >= faults.takeover_after_m
                and commander.mode == commander.autopilot.offboard_mode):
            wall = time.monotonic()
            commander.request_mode(commander.autopilot.pilot_mode, wall)
            self.stats.takeover_wall = wall

    # --- on the wall clock ------------------------------------------------------------------
    def send_wall_streams(self, wall: float) -> None:
        """The heartbeat (1 Hz) and the slow streams that are due at wall time `wall`."""
        if wall >= self.next_heartbeat:
            self.send_heartbeat(wall)
            self.next_heartbeat = wall + 1.0
        if self.slow_rates.due(mavlink.MAVLINK_MSG_ID_SYS_STATUS, wall):
            self.send_sys_status()
        if self.slow_rates.due(mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, wall):
            self.send_extended_state()

    def prearm_ok(self) -> bool:
        """PX4's pre-arm checks as far as the twin has them: a position estimate to fly on."""
        std = np.sqrt(np.diag(self.quadrotor.position_covariance()))
        return bool(np.all(std < PREARM_MAX_STD_M))

    def send_sys_status(self) -> None:
        prearm = mavlink.MAV_SYS_STATUS_PREARM_CHECK
        health = SENSORS | (prearm if self.prearm_ok() else 0)
        # Battery: 12 V, current and remaining unknown (-1).
        self.mav.sys_status_send(SENSORS | prearm, SENSORS | prearm, health, 200, 12000, -1,
                                 -1, 0, 0, 0, 0, 0, 0)

    def send_heartbeat(self, wall: float) -> None:
        c = self.commander
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (
            mavlink.MAV_MODE_FLAG_SAFETY_ARMED if c.armed else 0)
        state = mavlink.MAV_STATE_ACTIVE if c.armed else mavlink.MAV_STATE_STANDBY
        if self.faults.heartbeat_silenced(wall, self.armed_wall):
            if self.stats.heartbeat_stopped_wall is None:
                self.stats.heartbeat_stopped_wall = wall
            return
        self.mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, c.autopilot.mav_autopilot, base,
                                c.custom_mode, state)

    def send_extended_state(self) -> None:
        c = self.commander
        if c.landed or not c.armed:
            landed = mavlink.MAV_LANDED_STATE_ON_GROUND
        elif c.task == TAKEOFF:
            landed = mavlink.MAV_LANDED_STATE_TAKEOFF
        elif c.task == LAND:
            landed = mavlink.MAV_LANDED_STATE_LANDING
        else:
            landed = mavlink.MAV_LANDED_STATE_IN_AIR
        self.mav.extended_sys_state_send(mavlink.MAV_VTOL_STATE_UNDEFINED, landed)

    def send_version(self) -> None:
        no_hash = [0] * 8
        self.mav.autopilot_version_send(CAPABILITIES, 0, 0, 0, 0, no_hash, no_hash, no_hash,
                                        0, 0, self.system_id)

    def send_home(self) -> None:
        home = self.commander.home
        x, y, z = (float(v) for v in self.frame.to_ned(home))
        # No GPS: latitude and longitude 0; the altitude (mm above "sea level") is the
        # twin's world height of home, the frame NAV_TAKEOFF's param7 is read in.
        self.mav.home_position_send(0, 0, int(round(home[2] * 1000)), x, y, z,
                                    [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0)

    # --- on the sim clock -------------------------------------------------------------------
    def send_sim_streams(self) -> None:
        """The fast streams that are due after this control tick."""
        q = self.quadrotor
        now, rates = q.time, self.fast_rates
        boot_ms = int(round(now * 1000))
        if rates.due(mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, now):
            pn = self.frame.to_ned(q.estimator.position)
            vn = enu_to_ned(q.estimator.velocity)
            self.mav.local_position_ned_send(boot_ms, *(float(x) for x in pn),
                                             *(float(x) for x in vn))
        if rates.due(mavlink.MAVLINK_MSG_ID_ATTITUDE, now):
            roll, pitch, yaw = quat_to_euler(quat_enu_to_ned(q.attitude_estimate))
            g = flu_to_frd(q.gyro)
            self.mav.attitude_send(boot_ms, roll, pitch, yaw, float(g[0]), float(g[1]),
                                   float(g[2]))
        if not rates.due(mavlink.MAVLINK_MSG_ID_DISTANCE_SENSOR, now):
            return
        self.note_travel()  # at the rangefinder's rate: 4 cm apart at 1 m/s
        fault = self.range_fault()
        cm, quality = self.range_cm(fault)
        if self.stats.range_fault_wall is None and fault is not None:
            self.stats.range_fault_wall = time.monotonic()
        self.mav.distance_sensor_send(boot_ms, self.min_cm, self.max_cm, cm, 0, 0,
                                      mavlink.MAV_SENSOR_ROTATION_PITCH_270, 0,
                                      signal_quality=quality)

    def range_cm(self, fault: str | None) -> tuple[int, int]:
        """(current_distance cm, signal_quality) under the range fault `fault` (or None):
        QUALITY_GOOD for a valid reading, QUALITY_INVALID with current = max when the
        sensor model gave none (or a fault)."""
        if fault == "stuck":
            return self.last_cm or self.min_cm + 10, QUALITY_GOOD
        if fault == "low":
            cm = int(round(LOW_RANGE_M * 100))
            return min(max(cm, self.min_cm + 1), self.max_cm - 1), QUALITY_GOOD
        reading = self.quadrotor.read_rangefinder()
        if fault == "invalid" or not bool(reading.valid[0]):
            return self.max_cm, QUALITY_INVALID
        cm = int(round(float(reading.range_m[0]) * 100))
        cm = min(max(cm, self.min_cm + 1), self.max_cm - 1)
        self.last_cm = cm
        return cm, QUALITY_GOOD
