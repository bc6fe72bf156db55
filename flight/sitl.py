"""`bopomdp sitl`: the MuJoCo twin as a PX4-like MAVLink vehicle on a UDP port.

The vehicle (`SitlVehicle`) is the twin's physics, estimator and controller (a `TwinLink`
driven through its `place` / `step_toward` / `step_idle` methods) under a small PX4-like
commander:
- HEARTBEAT (MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4, PX4 custom modes: main mode in bits
  16-23, sub mode in 24-31) and SYS_STATUS at 1 Hz wall time; LOCAL_POSITION_NED, ATTITUDE
  (the vehicle's *estimate*) and DISTANCE_SENSOR (the twin's rangefinder model: downward,
  MAV_SENSOR_ROTATION_PITCH_270, centimetres, signal_quality 1 and current = max when there is
  no valid reading) at 25 Hz of sim time; time_boot_ms is sim time.
- COMMAND_LONG: COMPONENT_ARM_DISARM (400), NAV_TAKEOFF (22, param7 = target altitude, local
  z up, m; no GPS here; NaN: MIS_TAKEOFF_ALT above the ground), NAV_LAND (21), DO_SET_MODE
  (176), REQUEST_MESSAGE (512) for AUTOPILOT_VERSION, HOME_POSITION and EXTENDED_SYS_STATE,
  REQUEST_AUTOPILOT_CAPABILITIES (520), SET_MESSAGE_INTERVAL (511) and GET_MESSAGE_INTERVAL
  (510) for the telemetry streams (flight.sitl_rates; the heartbeat stays at 1 Hz); SET_MODE;
  every command is answered with COMMAND_ACK (unknown ones MAV_RESULT_UNSUPPORTED), a
  requested message follows its ACK. HOME_POSITION is local only (x, y, z NED of the
  ground where the vehicle stood when armed, or stands; latitude and longitude 0: no GPS;
  altitude its local height).
- EXTENDED_SYS_STATE (landed state) at 1 Hz wall, like SYS_STATUS; the parameter protocol
  for the PX4 parameters the vehicle obeys (flight.sitl_params: MIS_TAKEOFF_ALT,
  COM_OF_LOSS_T, MPC_LAND_SPEED); the mission protocol's download and clear (no mission is
  held; uploads are refused).
These are what MAVSDK asks for on connecting and to fly (README: examples/mavsdk_fly.py).
- SET_POSITION_TARGET_LOCAL_NED (MAV_FRAME_LOCAL_NED) with PX4's offboard rules: OFFBOARD is
  refused unless setpoints arrived within the last 0.5 s; in OFFBOARD, COM_OF_LOSS_T (1 s
  wall) without one holds position (AUTO_LOITER), and `loss_land_s` later it lands. Between
  setpoints the position is extrapolated with the setpoint's velocity and acceleration (the
  link streams at 30 Hz wall; at --speed 5 that is every 0.17 s of sim time).
The server listens on udpin HOST:PORT and answers whoever sends to it (pymavlink's udpin),
so a client connects with `--link mavlink://HOST:PORT` (udpout). With a signing key, its
frames are signed and unsigned frames are refused.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from flight.mavlink_link import (  # noqa: E402
    MAV_FRAME_LOCAL_NED,
    MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
    MAV_MODE_FLAG_SAFETY_ARMED,
    MAV_SENSOR_ROTATION_PITCH_270,
    PX4_MAIN_AUTO,
    PX4_MAIN_OFFBOARD,
    PX4_MAIN_POSCTL,
    PX4_SUB_LAND,
    PX4_SUB_LOITER,
    PX4_SUB_TAKEOFF,
    enu_to_ned,
    ned_to_enu,
    px4_custom_mode,
    px4_mode_of,
    quat_enu_to_ned,
    quat_to_euler,
    yaw_ned_to_enu,
)
from flight.sitl_params import MAV_PARAM_TYPE_REAL32, VehicleParams  # noqa: E402
from flight.sitl_rates import MessageRates  # noqa: E402
from twin.controller import Reference, hold_reference  # noqa: E402
from twin.estimator import quat_yaw  # noqa: E402
from twin.rangefinder import apply_sensor_model  # noqa: E402

MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4 = 2, 12
MAV_STATE_STANDBY, MAV_STATE_ACTIVE = 3, 4
MAV_RESULT_ACCEPTED, MAV_RESULT_TEMPORARILY_REJECTED, MAV_RESULT_DENIED = 0, 1, 2
MAV_RESULT_UNSUPPORTED = 3
MAV_MISSION_ACCEPTED, MAV_MISSION_UNSUPPORTED = 0, 3
MAV_LANDED_STATE_ON_GROUND, MAV_LANDED_STATE_IN_AIR = 1, 2
MAV_LANDED_STATE_TAKEOFF, MAV_LANDED_STATE_LANDING = 3, 4
MSG_AUTOPILOT_VERSION, MSG_HOME_POSITION, MSG_EXTENDED_SYS_STATE = 148, 242, 245
MSG_SYS_STATUS, MSG_ATTITUDE, MSG_LOCAL_POSITION_NED, MSG_DISTANCE_SENSOR = 1, 30, 32, 132
FAST_STREAM_S = 0.04  # LOCAL_POSITION_NED, ATTITUDE, DISTANCE_SENSOR: 25 Hz of sim time
SLOW_STREAM_S = 1.0  # SYS_STATUS, EXTENDED_SYS_STATE: 1 Hz wall, as the heartbeat
# AUTOPILOT_VERSION capabilities: PARAM_FLOAT (2), SET_POSITION_TARGET_LOCAL_NED (128),
# MAVLINK2 (8192).
CAPABILITIES = 2 | 128 | 8192
OFFBOARD_ENTRY_S = 0.5  # setpoints must be this fresh to enter OFFBOARD
# --range-fault low: the reading reported, m. Half the default minimum height above ground
# (FailsafeConfig.min_height_agl, 0.3 m) and well inside the sensor's valid range (0.05 m up).
LOW_RANGE_M = 0.15
RANGE_FAULTS = ("stuck", "invalid", "low")


@dataclass
class SitlStats:
    """What the vehicle saw. setpoint_gaps_s: wall gaps between consecutive setpoints while
    in OFFBOARD; bad_frames: frames pymavlink rejected (bad CRC, garbage, bad signature).
    For the fault tests (wall times are the vehicle's time.monotonic(), s): setpoint_log
    rows (wall, x, y, z ENU m, in OFFBOARD 0/1) of every accepted setpoint; command_log
    rows (wall, command, result); heartbeat_stopped_wall: when --stop-heartbeat-after
    silenced the heartbeat, or None; range_fault_wall: when the first faulted
    DISTANCE_SENSOR reading was sent (--range-fault), or None."""

    setpoints: int = 0
    setpoint_gaps_s: list = field(default_factory=list)
    bad_frames: int = 0
    messages: int = 0
    commands: int = 0
    failsafes: list = field(default_factory=list)
    setpoint_log: list = field(default_factory=list)
    command_log: list = field(default_factory=list)
    heartbeat_stopped_wall: float | None = None
    range_fault_wall: float | None = None

    def summary(self) -> dict:
        gaps = np.array(self.setpoint_gaps_s) if self.setpoint_gaps_s else np.zeros(1)
        return dict(setpoints=self.setpoints, max_gap_s=float(gaps.max()),
                    p99_gap_s=float(np.percentile(gaps, 99)), mean_gap_s=float(gaps.mean()),
                    bad_frames=self.bad_frames, messages=self.messages,
                    commands=self.commands, failsafes=self.failsafes,
                    setpoint_log=self.setpoint_log, command_log=self.command_log,
                    heartbeat_stopped_wall=self.heartbeat_stopped_wall,
                    range_fault_wall=self.range_fault_wall)


def _one_row(p: np.ndarray, v: np.ndarray, a: np.ndarray, yaw: float) -> Reference:
    z1 = np.zeros(1)
    return Reference(z1, p[None, :], v[None, :], a[None, :], np.array([yaw]), z1, z1)


class SitlVehicle:
    """The commander and the twin. `mav` is a pymavlink MAVLink object (its *_send methods
    emit telemetry); `advance(wall)` runs physics up to speed * (wall - wall0) sim seconds;
    `handle(msg, wall)` takes one received message."""

    def __init__(self, terrain, rng: np.random.Generator, mav, speed: float = 1.0,
                 start_xy: tuple[float, float] | None = None, loss_land_s: float = 2.0,
                 system_id: int = 1, heartbeat_stop_s: float | None = None,
                 range_fault: str | None = None, range_fault_start: float = 0.0) -> None:
        """Fault options for tests: heartbeat_stop_s, stop sending HEARTBEAT this many wall
        seconds after arming (telemetry goes on); range_fault "stuck" (the last valid
        reading, repeated), "invalid" (signal_quality 1) or "low" (a valid LOW_RANGE_M
        reading, under the minimum height above ground: an obstacle just below) from
        range_fault_start sim s after arming."""
        from flight.twin_link import make_twin_link

        if not speed > 0:
            raise ValueError(f"sitl speed must be > 0, got {speed}")
        top = float(np.max(terrain.heights))
        self.link = make_twin_link(terrain, top + 1.0, rng, settle_time=0.0)
        self.terrain, self.mav, self.speed = terrain, mav, float(speed)
        self.system_id = system_id
        self.loss_land_s = loss_land_s
        xy = np.array(start_xy if start_xy is not None else terrain.centre, dtype=float)
        ground = float(terrain.height(xy[None, :])[0])
        self.link.place(np.array([xy[0], xy[1], ground + 0.03]), 0.0)
        self.armed, self.on_ground = False, True
        self.main, self.sub = PX4_MAIN_POSCTL, 0
        self.hold_target = np.array([xy[0], xy[1], ground])
        self.home = self.hold_target.copy()  # ENU m: where it stood when armed
        self.params = VehicleParams()
        self._reply = None  # the message a command asked for, sent after its ACK
        self.hold_yaw = 0.0
        self.takeoff_alt = 0.0
        self.climb_z = 0.0
        self.land_z = 0.0
        self.touch = 0
        self.sp: dict | None = None
        self.sp_wall = -math.inf
        self.last_sp_offboard_wall: float | None = None
        self.failsafe_wall: float | None = None
        self.wall0: float | None = None
        self.stats = SitlStats()
        if range_fault is not None and range_fault not in RANGE_FAULTS:
            raise ValueError(f"range fault must be one of {', '.join(RANGE_FAULTS)}, got "
                             f"{range_fault!r}")
        self.range_fault = range_fault  # tests: one of RANGE_FAULTS
        self.range_fault_start = float(range_fault_start)
        self.heartbeat_stop_s = heartbeat_stop_s
        self.range_fault_wall: float | None = None
        self.armed_wall: float | None = None
        self.armed_sim: float | None = None
        self._last_cm = 0
        self._next_1hz = -math.inf
        # SET_MESSAGE_INTERVAL: the fast streams on the sim clock (no faster than a control
        # tick), the slow ones on the wall clock; the heartbeat stays at 1 Hz wall.
        self.fast_rates = MessageRates({m: FAST_STREAM_S for m in (
            MSG_LOCAL_POSITION_NED, MSG_ATTITUDE, MSG_DISTANCE_SENSOR)}, self.link.dt)
        self.slow_rates = MessageRates({MSG_SYS_STATUS: SLOW_STREAM_S,
                                        MSG_EXTENDED_SYS_STATE: SLOW_STREAM_S}, 0.05)
        rf = self.link.config.rangefinder
        self._min_cm, self._max_cm = int(round(rf.min_range * 100)), int(round(rf.max_range * 100))

    # --- state ------------------------------------------------------------------------------
    @property
    def sim_time(self) -> float:
        return self.link.sim.time

    @property
    def custom_mode(self) -> int:
        return px4_custom_mode(self.main, self.sub)

    def _est(self) -> tuple[np.ndarray, np.ndarray]:
        e = self.link.estimator
        return e.position.copy(), e.velocity.copy()

    def _set_mode(self, main: int, sub: int = 0) -> None:
        self.main, self.sub = main, sub

    def _hold_here(self) -> None:
        p, _ = self._est()
        self.hold_target, self.hold_yaw = p, quat_yaw(self.link._q_est)
        self._set_mode(PX4_MAIN_AUTO, PX4_SUB_LOITER)

    def _start_land(self) -> None:
        p, _ = self._est()
        self.land_z = float(p[2])
        self.hold_target, self.hold_yaw = p, quat_yaw(self.link._q_est)
        self._set_mode(PX4_MAIN_AUTO, PX4_SUB_LAND)

    # --- messages in ------------------------------------------------------------------------
    def handle(self, msg, wall: float) -> None:
        mtype = msg.get_type()
        self.stats.messages += 1
        if mtype == "BAD_DATA":
            self.stats.bad_frames += 1
            return
        if mtype == "COMMAND_LONG":
            if msg.target_system not in (0, self.system_id):
                return
            self.stats.commands += 1
            try:
                result = self._command(int(msg.command), msg, wall)
            except (ValueError, OverflowError):  # a NaN or huge parameter where an int goes
                result, self._reply = MAV_RESULT_DENIED, None
            self.stats.command_log.append((wall, int(msg.command), int(result)))
            if int(msg.command) == 400 and self.armed and self.armed_wall is None:
                self.armed_wall, self.armed_sim = wall, self.sim_time
            self.mav.command_ack_send(msg.command, result, 0, 0, msg.get_srcSystem(),
                                      msg.get_srcComponent())
            reply, self._reply = self._reply, None
            if reply is not None:
                reply()
        elif mtype in ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET"):
            if msg.target_system in (0, self.system_id):
                for name, value, index in self.params.handle(msg):
                    self.mav.param_value_send(name.encode(), value, MAV_PARAM_TYPE_REAL32,
                                              len(self.params.specs), index)
        elif mtype in ("MISSION_REQUEST_LIST", "MISSION_COUNT", "MISSION_CLEAR_ALL"):
            if msg.target_system in (0, self.system_id):
                self._mission(msg)
        elif mtype == "SET_MODE":
            if msg.target_system in (0, self.system_id):
                main, sub = px4_mode_of(int(msg.custom_mode))
                self._mode_request(main, sub, wall)
        elif mtype == "SET_POSITION_TARGET_LOCAL_NED":
            self._setpoint(msg, wall)

    def _mission(self, m) -> None:
        """The mission protocol, for ground stations that read the plan on connecting: the
        vehicle holds no mission (MISSION_COUNT 0), refuses uploads (MISSION_ACK
        UNSUPPORTED: it flies offboard setpoints only) and accepts a clear."""
        kind = getattr(m, "mission_type", 0)
        to = (m.get_srcSystem(), m.get_srcComponent())
        if m.get_type() == "MISSION_REQUEST_LIST":
            self.mav.mission_count_send(*to, 0, kind)
        else:
            result = MAV_MISSION_UNSUPPORTED if m.get_type() == "MISSION_COUNT" \
                else MAV_MISSION_ACCEPTED
            self.mav.mission_ack_send(*to, result, kind)

    def _command(self, cmd: int, m, wall: float) -> int:
        if cmd == 400:  # MAV_CMD_COMPONENT_ARM_DISARM
            if m.param1 >= 0.5:
                if not self.armed and self.on_ground:
                    p, _ = self._est()
                    self.home = np.array([p[0], p[1], float(self.terrain.height(p[None, :2])[0])])
                self.armed = True
                return MAV_RESULT_ACCEPTED
            if self.on_ground or int(m.param2) == 21196:
                self.armed = False
                return MAV_RESULT_ACCEPTED
            return MAV_RESULT_DENIED
        if cmd == 22:  # MAV_CMD_NAV_TAKEOFF
            if not self.armed:
                return MAV_RESULT_DENIED
            p, _ = self._est()
            ground = float(self.terrain.height(p[None, :2])[0])
            alt = (float(m.param7) if math.isfinite(m.param7)
                   else ground + self.params["MIS_TAKEOFF_ALT"])
            if alt <= ground + 0.3:
                return MAV_RESULT_DENIED
            self.takeoff_alt, self.climb_z = alt, float(p[2])
            self.hold_target, self.hold_yaw = p, quat_yaw(self.link._q_est)
            self.on_ground = False
            self._set_mode(PX4_MAIN_AUTO, PX4_SUB_TAKEOFF)
            return MAV_RESULT_ACCEPTED
        if cmd == 21:  # MAV_CMD_NAV_LAND
            if not self.armed or self.on_ground:
                return MAV_RESULT_DENIED
            self._start_land()
            return MAV_RESULT_ACCEPTED
        if cmd == 176:  # MAV_CMD_DO_SET_MODE
            if not int(m.param1) & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return MAV_RESULT_UNSUPPORTED
            return self._mode_request(int(m.param2), int(m.param3), wall)
        if cmd == 512:  # MAV_CMD_REQUEST_MESSAGE, param1 = the message id
            senders = {MSG_AUTOPILOT_VERSION: self._send_version,
                       MSG_HOME_POSITION: self._send_home,
                       MSG_EXTENDED_SYS_STATE: self._send_extended_state}
            self._reply = senders.get(int(m.param1)) if math.isfinite(m.param1) else None
            return MAV_RESULT_ACCEPTED if self._reply is not None else MAV_RESULT_UNSUPPORTED
        if cmd in (510, 511):  # MAV_CMD_GET_MESSAGE_INTERVAL, MAV_CMD_SET_MESSAGE_INTERVAL
            msg_id = int(m.param1)
            rates = self.fast_rates if msg_id in self.fast_rates else self.slow_rates
            if cmd == 510:  # answered by MESSAGE_INTERVAL (0: not a stream here)
                self._reply = lambda: self.mav.message_interval_send(msg_id,
                                                                     rates.get_us(msg_id))
                return MAV_RESULT_ACCEPTED
            if msg_id not in rates:
                return MAV_RESULT_UNSUPPORTED  # not a stream here (the heartbeat: fixed)
            rates.set_us(msg_id, m.param2)  # ValueError (NaN, -2, ...): denied by handle()
            return MAV_RESULT_ACCEPTED
        if cmd == 520:  # MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES
            self._reply = self._send_version
            return MAV_RESULT_ACCEPTED
        return MAV_RESULT_UNSUPPORTED

    def _mode_request(self, main: int, sub: int, wall: float) -> int:
        if main == PX4_MAIN_OFFBOARD:
            if wall - self.sp_wall > OFFBOARD_ENTRY_S:
                return MAV_RESULT_TEMPORARILY_REJECTED
            self._set_mode(PX4_MAIN_OFFBOARD)
            self.last_sp_offboard_wall = None
            self.failsafe_wall = None
            return MAV_RESULT_ACCEPTED
        if main == PX4_MAIN_POSCTL or (main == PX4_MAIN_AUTO and sub == PX4_SUB_LOITER):
            if not self.on_ground:
                self._hold_here()
            self._set_mode(main, sub)
            return MAV_RESULT_ACCEPTED
        if main == PX4_MAIN_AUTO and sub == PX4_SUB_LAND:
            if self.on_ground:
                return MAV_RESULT_DENIED
            self._start_land()
            return MAV_RESULT_ACCEPTED
        return MAV_RESULT_UNSUPPORTED

    def _setpoint(self, m, wall: float) -> None:
        if m.target_system not in (0, self.system_id) or m.coordinate_frame != MAV_FRAME_LOCAL_NED:
            return
        vals = [m.x, m.y, m.z, m.vx, m.vy, m.vz, m.afx, m.afy, m.afz, m.yaw]
        if not all(math.isfinite(v) for v in vals[:3]):
            return  # PX4 would need the position; velocity-only setpoints are not supported
        mask = int(m.type_mask)
        p = ned_to_enu(np.array([m.x, m.y, m.z]))
        v = ned_to_enu(np.array([m.vx, m.vy, m.vz])) if not mask & 0b111000 else np.zeros(3)
        a = ned_to_enu(np.array([m.afx, m.afy, m.afz])) if not mask & 0b111000000 \
            else np.zeros(3)
        if not (np.all(np.isfinite(v)) and np.all(np.isfinite(a))):
            v, a = np.zeros(3), np.zeros(3)
        yaw = yaw_ned_to_enu(m.yaw) if not mask & (1 << 10) and math.isfinite(m.yaw) \
            else self.hold_yaw
        self.sp = dict(p=p, v=v, a=a, yaw=yaw, t=self.sim_time)
        self.sp_wall = wall
        self.stats.setpoints += 1
        self.stats.setpoint_log.append((wall, *(float(x) for x in p),
                                        int(self.main == PX4_MAIN_OFFBOARD)))
        if self.main == PX4_MAIN_OFFBOARD:
            if self.last_sp_offboard_wall is not None:
                self.stats.setpoint_gaps_s.append(wall - self.last_sp_offboard_wall)
            self.last_sp_offboard_wall = wall

    # --- physics ----------------------------------------------------------------------------
    def advance(self, wall: float, max_wall_s: float = 0.02) -> None:
        """Run control ticks until sim time reaches speed * (wall - wall0), for at most
        max_wall_s of compute (so messages keep flowing), and send telemetry."""
        if self.wall0 is None:
            self.wall0 = wall - self.sim_time / self.speed
        target = self.speed * (wall - self.wall0)
        t_stop = time.perf_counter() + max_wall_s
        while self.sim_time + 0.5 * self.link.dt < target and time.perf_counter() < t_stop:
            self._tick(wall)
        if wall >= self._next_1hz:
            self._send_heartbeat(wall)
            self._next_1hz = wall + 1.0
        if self.slow_rates.due(MSG_SYS_STATUS, wall):
            # Sensors present/enabled/healthy: 3D gyro, accel, laser position (rangefinder).
            sensors = 0x1 | 0x2 | 0x4000
            self.mav.sys_status_send(sensors, sensors, sensors, 200, 12000, -1, -1, 0, 0, 0, 0,
                                     0, 0)
        if self.slow_rates.due(MSG_EXTENDED_SYS_STATE, wall):
            self._send_extended_state()

    def _tick(self, wall: float) -> None:
        link = self.link
        dt = link.dt
        if self.main == PX4_MAIN_OFFBOARD and wall - self.sp_wall > self.params["COM_OF_LOSS_T"]:
            # PX4 offboard loss: hold, then land.
            self._hold_here()
            self.failsafe_wall = wall
            self.stats.failsafes.append(("offboard_lost_hold", self.sim_time))
        if (self.failsafe_wall is not None and self.main == PX4_MAIN_AUTO
                and self.sub == PX4_SUB_LOITER and wall - self.failsafe_wall > self.loss_land_s):
            self._start_land()
            self.failsafe_wall = None
            self.stats.failsafes.append(("offboard_lost_land", self.sim_time))
        if not self.armed or self.on_ground:
            link.step_idle()
        else:
            zero = np.zeros(3)
            if self.sub == PX4_SUB_TAKEOFF and self.main == PX4_MAIN_AUTO:
                self.climb_z = min(self.takeoff_alt, self.climb_z + 1.0 * dt)
                p = np.array([self.hold_target[0], self.hold_target[1], self.climb_z])
                v = np.array([0.0, 0.0, 1.0 if self.climb_z < self.takeoff_alt else 0.0])
                ref = _one_row(p, v, zero, self.hold_yaw)
                if link.estimator.position[2] > self.takeoff_alt - 0.1:
                    self.hold_target = p
                    self._set_mode(PX4_MAIN_AUTO, PX4_SUB_LOITER)
            elif self.main == PX4_MAIN_OFFBOARD and self.sp is not None:
                sp = self.sp
                h = min(max(self.sim_time - sp["t"], 0.0), 0.5)
                ref = _one_row(sp["p"] + sp["v"] * h + 0.5 * sp["a"] * h * h,
                               sp["v"] + sp["a"] * h, sp["a"], sp["yaw"])
            elif self.main == PX4_MAIN_AUTO and self.sub == PX4_SUB_LAND:
                reading = link.sim.rangefinder_sensor()
                rate = 0.1 if 0 <= reading < 0.3 else self.params["MPC_LAND_SPEED"]
                self.land_z -= rate * dt
                p = np.array([self.hold_target[0], self.hold_target[1], self.land_z])
                ref = _one_row(p, np.array([0.0, 0.0, -rate]), zero, self.hold_yaw)
            else:
                ref = hold_reference(self.hold_target, self.hold_yaw, np.zeros(1))
            link.step_toward(ref, 0)
            if self.main == PX4_MAIN_AUTO and self.sub == PX4_SUB_LAND:
                self.touch = self.touch + 1 if link.sim.data.ncon > 0 else 0
                if self.touch * dt >= 0.2:
                    self.on_ground, self.armed, self.touch = True, False, 0
        self._send_streams()

    # --- messages out -----------------------------------------------------------------------
    def _send_heartbeat(self, wall: float) -> None:
        base = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (MAV_MODE_FLAG_SAFETY_ARMED if self.armed
                                                    else 0)
        state = MAV_STATE_ACTIVE if self.armed else MAV_STATE_STANDBY
        silenced = (self.heartbeat_stop_s is not None and self.armed_wall is not None
                    and wall - self.armed_wall >= self.heartbeat_stop_s)
        if silenced and self.stats.heartbeat_stopped_wall is None:
            self.stats.heartbeat_stopped_wall = wall
        if not silenced:
            self.mav.heartbeat_send(MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4, base,
                                    self.custom_mode, state)

    def _send_extended_state(self) -> None:
        if self.on_ground or not self.armed:
            landed = MAV_LANDED_STATE_ON_GROUND
        elif self.main == PX4_MAIN_AUTO and self.sub == PX4_SUB_TAKEOFF:
            landed = MAV_LANDED_STATE_TAKEOFF
        elif self.main == PX4_MAIN_AUTO and self.sub == PX4_SUB_LAND:
            landed = MAV_LANDED_STATE_LANDING
        else:
            landed = MAV_LANDED_STATE_IN_AIR
        self.mav.extended_sys_state_send(0, landed)  # vtol_state 0: MAV_VTOL_STATE_UNDEFINED

    def _send_version(self) -> None:
        no_hash = [0] * 8
        self.mav.autopilot_version_send(CAPABILITIES, 0, 0, 0, 0, no_hash, no_hash, no_hash,
                                        0, 0, self.system_id)

    def _send_home(self) -> None:
        x, y, z = (float(v) for v in enu_to_ned(self.home))
        # No GPS: latitude and longitude 0; the altitude (mm) is the local height of home,
        # so a client's "home altitude + MIS_TAKEOFF_ALT" takeoff lands where it should.
        self.mav.home_position_send(0, 0, int(round(self.home[2] * 1000)), x, y, z,
                                    [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0)

    def _send_streams(self) -> None:
        """The fast streams that are due after this tick (self.fast_rates)."""
        now, rates = self.sim_time, self.fast_rates
        boot_ms = int(round(now * 1000))
        if rates.due(MSG_LOCAL_POSITION_NED, now):
            p, v = self._est()
            pn, vn = enu_to_ned(p), enu_to_ned(v)
            self.mav.local_position_ned_send(boot_ms, *(float(x) for x in pn),
                                             *(float(x) for x in vn))
        if rates.due(MSG_ATTITUDE, now):
            roll, pitch, yaw = quat_to_euler(quat_enu_to_ned(self.link._q_est))
            g = self.link._gyro  # body FLU rad/s -> FRD: (x, -y, -z)
            self.mav.attitude_send(boot_ms, roll, pitch, yaw, float(g[0]), float(-g[1]),
                                   float(-g[2]))
        if not rates.due(MSG_DISTANCE_SENSOR, now):
            return
        cm, quality = self._range_cm()
        if self.range_fault_wall is None and self._fault_active():
            self.stats.range_fault_wall = self.range_fault_wall = time.monotonic()
        self.mav.distance_sensor_send(boot_ms, self._min_cm, self._max_cm, cm, 0, 0,
                                      MAV_SENSOR_ROTATION_PITCH_270, 0, signal_quality=quality)

    def _fault_active(self) -> bool:
        return (self.range_fault is not None and self.armed_sim is not None
                and self.sim_time - self.armed_sim >= self.range_fault_start)

    def _range_cm(self) -> tuple[int, int]:
        """(current_distance cm, signal_quality): 100 for a valid reading, 1 (invalid) with
        current = max when the sensor model gave none."""
        fault = self.range_fault if self._fault_active() else None
        if fault == "stuck":
            return self._last_cm or self._min_cm + 10, 100
        if fault == "low":
            cm = int(round(LOW_RANGE_M * 100))
            return min(max(cm, self._min_cm + 1), self._max_cm - 1), 100
        sim = self.link.sim
        mujoco.mj_kinematics(sim.model, sim.data)
        dists = sim.cast_rays(self.link.rays)
        reading = apply_sensor_model(dists[None, :], self.link.config.rangefinder,
                                     self.link.range_rng)
        if fault == "invalid" or not bool(reading.valid[0]):
            return self._max_cm, 1
        cm = int(round(float(reading.range_m[0]) * 100))
        cm = min(max(cm, self._min_cm + 1), self._max_cm - 1)
        self._last_cm = cm
        return cm, 100


def serve(terrain, port: int, host: str = "127.0.0.1", speed: float = 1.0,
          signing_key: bytes | None = None, start_xy: tuple[float, float] | None = None,
          seed: int = 0, duration: float | None = None, stats_path: Path | None = None,
          ready=None, faults: dict | None = None) -> SitlStats:
    """Run the vehicle on udpin host:port until SIGTERM/SIGINT or `duration` wall s.
    faults: SitlVehicle's test-only fault options (heartbeat_stop_s, range_fault,
    range_fault_start)."""
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(f"udpin:{host}:{port}", source_system=1,
                                      source_component=1)
    if signing_key is not None:
        conn.setup_signing(signing_key, sign_outgoing=True, allow_unsigned_callback=None)
    vehicle = SitlVehicle(terrain, np.random.default_rng(seed), conn.mav, speed, start_xy,
                          **(faults or {}))

    # A flag, not an exception: an exception raised from the handler can land inside
    # pymavlink's receive code, whose catch-all handlers would swallow it and keep serving.
    stopping = [False]

    def stop(*_):
        stopping[0] = True

    old = signal.signal(signal.SIGTERM, stop)
    t_end = None if duration is None else time.monotonic() + duration
    if ready is not None:
        ready()
    try:
        while not stopping[0] and (t_end is None or time.monotonic() < t_end):
            now = time.monotonic()
            for _ in range(200):
                try:
                    msg = conn.recv_match(blocking=False)
                except Exception:  # anything pymavlink could not even turn into BAD_DATA
                    vehicle.stats.bad_frames += 1
                    continue
                if msg is None:
                    break
                vehicle.handle(msg, now)
            vehicle.advance(now)
            nxt = vehicle.wall0 + (vehicle.sim_time + vehicle.link.dt) / vehicle.speed
            time.sleep(min(max(nxt - time.monotonic(), 0.0), 0.005))
    except (SystemExit, KeyboardInterrupt):
        pass
    finally:
        signal.signal(signal.SIGTERM, old)
        conn.close()
        if stats_path is not None:
            Path(stats_path).write_text(json.dumps(vehicle.stats.summary(), indent=2) + "\n")
    return vehicle.stats


def stop_vehicle(proc: subprocess.Popen, timeout: float = 10.0) -> bool:
    """Stop a `bopomdp sitl` subprocess with SIGTERM (it then writes its --stats file);
    kill it if it is still running after `timeout` s, so none is ever left behind. Returns
    whether it stopped on SIGTERM: a vehicle deaf to SIGTERM is a bug its caller may fail on."""
    proc.terminate()
    try:
        proc.wait(timeout=timeout)
        return True
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        return False
