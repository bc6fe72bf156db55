"""`SitlVehicle`: the twin's quadrotor under a PX4-like commander, speaking MAVLink.

`handle(msg, wall)` takes one received message (commands, parameters, the mission protocol,
modes, setpoints); `advance(wall)` runs the physics up to speed * (wall - wall0) sim seconds
and sends the telemetry that is due. The package docstring (twin.sitl) lists what it
speaks.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from twin.quadrotor import Quadrotor, twin_config
from twin.sitl.autopilot import PX4, Autopilot
from twin.sitl.commander import FORCE_DISARM, Commander
from twin.sitl.link_faults import LinkFaults
from twin.sitl.offboard import parse_setpoint
from twin.sitl.params import ParameterTable
from twin.sitl.telemetry import TelemetrySender
from vehicle.frames import LocalFrame

STANDING_CLEARANCE_M = 0.03  # the vehicle is dropped from this far above the ground...
SETTLE_S = 0.5  # ...and settles this long (sim s) before its local frame is fixed
TRACK_S = 0.1  # SitlStats.track's period, sim s: 10 cm apart at 1 m/s


@dataclass
class SitlStats:
    """What the vehicle saw. setpoint_gaps_s: wall gaps between consecutive setpoints while
    in OFFBOARD; bad_frames: frames pymavlink rejected (bad CRC, garbage, bad signature).
    For the fault tests (wall times are the vehicle's time.monotonic(), s): setpoint_log
    rows (wall, x, y, z ENU m, in OFFBOARD 0/1) of every accepted setpoint; command_log
    rows (wall, command, result); failsafes (name, sim s) of the offboard-loss failsafe;
    heartbeat_stopped_wall: when --stop-heartbeat-after silenced the heartbeat, or None;
    range_fault_wall: when the first faulted DISTANCE_SENSOR reading was sent
    (--range-fault), or None; takeover_wall: when --pilot-takeover switched the vehicle
    to its hold mode, or None; refused_setpoints: SET_POSITION_TARGET_LOCAL_NED that PX4
    would refuse (twin.sitl.offboard); refused_missions: mission uploads refused; track
    rows (wall, sim s, x, y, z true ENU m, armed 0/1, landed 0/1, custom_mode) every
    TRACK_S of sim time: where the vehicle was and what it did, whoever flew it."""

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
    takeover_wall: float | None = None
    refused_setpoints: int = 0
    refused_missions: int = 0
    track: list = field(default_factory=list)

    def summary(self) -> dict:
        gaps = np.array(self.setpoint_gaps_s) if self.setpoint_gaps_s else np.zeros(1)
        return dict(setpoints=self.setpoints, max_gap_s=float(gaps.max()),
                    p99_gap_s=float(np.percentile(gaps, 99)), mean_gap_s=float(gaps.mean()),
                    bad_frames=self.bad_frames, messages=self.messages,
                    commands=self.commands, failsafes=self.failsafes,
                    setpoint_log=self.setpoint_log, command_log=self.command_log,
                    heartbeat_stopped_wall=self.heartbeat_stopped_wall,
                    range_fault_wall=self.range_fault_wall,
                    takeover_wall=self.takeover_wall,
                    refused_setpoints=self.refused_setpoints,
                    refused_missions=self.refused_missions, track=self.track)


class SitlVehicle:
    """The twin as a MAVLink vehicle. terrain: the world's ground; rng: the quadrotor's
    Generator; mav: a pymavlink MAVLink object (its *_send methods emit the telemetry);
    speed: sim seconds per wall second (> 0); start_xy: where it stands (default the
    terrain's centre); loss_land_s: offboard-loss hold before landing, wall s; system_id:
    its MAVLink system id; faults: its MAVLink-side faults (tests); autopilot: which
    autopilot it announces itself as (twin.sitl.autopilot).

    It boots standing on the ground: dropped from STANDING_CLEARANCE_M, settled for
    SETTLE_S, and its local frame's origin fixed where it then rests (PX4's local origin is
    where its estimator started), so it reports z = 0 on the ground.

    Attributes: quadrotor, commander, telemetry (the TelemetrySender), params, stats, frame
    (the LocalFrame of its MAVLink positions).
    """

    def __init__(self, terrain, rng: np.random.Generator, mav, speed: float = 1.0,
                 start_xy: tuple[float, float] | None = None, loss_land_s: float = 2.0,
                 system_id: int = 1, faults: LinkFaults | None = None,
                 autopilot: Autopilot = PX4) -> None:
        if not speed > 0:
            raise ValueError(f"sitl speed must be > 0, got {speed}")
        self.quadrotor = q = Quadrotor(terrain, rng, twin_config())
        self.terrain, self.mav, self.speed = terrain, mav, float(speed)
        self.system_id = system_id
        xy = np.array(start_xy if start_xy is not None else terrain.centre, dtype=float)
        ground = float(terrain.height(xy[None, :])[0])
        q.place(np.array([xy[0], xy[1], ground + STANDING_CLEARANCE_M]), 0.0)
        for _ in range(int(round(SETTLE_S / q.dt))):
            q.idle()
        self.frame = LocalFrame(q.true_state().position)
        self.params = ParameterTable()
        self.stats = SitlStats()
        self.commander = Commander(q, terrain, self.params, loss_land_s, self.stats, autopilot)
        self.telemetry = TelemetrySender(mav, self.commander, self.frame, system_id,
                                         faults or LinkFaults(), self.stats)
        self._reply = None  # the message a command asked for, sent after its ACK
        self.wall0: float | None = None
        self._next_track = q.time

    @property
    def sim_time(self) -> float:
        return self.quadrotor.time

    def _for_us(self, msg) -> bool:
        return msg.target_system in (0, self.system_id)

    # --- messages in ------------------------------------------------------------------------
    def handle(self, msg, wall: float) -> None:
        """One message received at wall time `wall`."""
        mtype = msg.get_type()
        self.stats.messages += 1
        if mtype == "BAD_DATA":
            self.stats.bad_frames += 1
        elif mtype in ("COMMAND_LONG", "COMMAND_INT"):
            if self._for_us(msg):
                self._command_message(msg, wall)
        elif mtype in ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET"):
            if self._for_us(msg):
                for name, value, index in self.params.handle(msg):
                    self.mav.param_value_send(name.encode(), value,
                                              mavlink.MAV_PARAM_TYPE_REAL32,
                                              len(self.params.specs), index)
        elif mtype in ("MISSION_REQUEST_LIST", "MISSION_COUNT", "MISSION_CLEAR_ALL"):
            if self._for_us(msg):
                self._mission(msg)
        elif mtype == "SET_MODE":
            if self._for_us(msg):
                mode = self.commander.autopilot.mode_name(int(msg.custom_mode))
                self.commander.request_mode(mode, wall)
        elif mtype == "SET_POSITION_TARGET_LOCAL_NED":
            self._setpoint(msg, wall)

    def _command_message(self, msg, wall: float) -> None:
        """COMMAND_LONG or COMMAND_INT: one dispatcher, as PX4's handle_message_command_both
        (COMMAND_INT's x, y are integers, 1e7 degrees in global frames; z is param7)."""
        self.stats.commands += 1
        if msg.get_type() == "COMMAND_INT":
            p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.x * 1e-7, msg.y * 1e-7,
                 msg.z)
        else:
            p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6,
                 msg.param7)
        try:
            result = self._command(int(msg.command), p, wall)
        except (ValueError, OverflowError):  # a NaN or huge parameter where an int goes
            result, self._reply = mavlink.MAV_RESULT_DENIED, None
        self.stats.command_log.append((wall, int(msg.command), int(result)))
        self.telemetry.note_armed(wall)
        self.mav.command_ack_send(msg.command, result, 0, 0, msg.get_srcSystem(),
                                  msg.get_srcComponent())
        reply, self._reply = self._reply, None
        if reply is not None:
            reply()

    def _command(self, cmd: int, p: tuple, wall: float) -> int:
        """A command's MAV_RESULT (p: its seven parameters); a message it asks for goes in
        self._reply."""
        c, tel = self.commander, self.telemetry
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            # param2: unused is 0 or NaN (MAVSDK sends NaN), forced is the magic number
            return c.arm_disarm(p[0] >= 0.5, force=p[1] == FORCE_DISARM)
        if cmd == mavlink.MAV_CMD_NAV_TAKEOFF:
            return c.takeoff(p[6])
        if cmd == mavlink.MAV_CMD_NAV_LAND:
            return c.land()
        if cmd == mavlink.MAV_CMD_DO_SET_MODE:
            if not int(p[0]) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return mavlink.MAV_RESULT_UNSUPPORTED
            return c.request_mode(c.autopilot.commanded_mode(p[1], p[2]), wall)
        if cmd == mavlink.MAV_CMD_DO_REPOSITION:
            # PX4's Commander: a reposition is a switch to Hold (the navigator then flies to
            # the point), refused unless param2 asks for the switch; Hold at a global point
            # needs a global position, which the twin never has.
            if p[1] != mavlink.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE:
                return mavlink.MAV_RESULT_UNSUPPORTED
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        if cmd == mavlink.MAV_CMD_REQUEST_MESSAGE:  # param1: the message id
            senders = {mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: tel.send_version,
                       mavlink.MAVLINK_MSG_ID_HOME_POSITION: tel.send_home,
                       mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: tel.send_extended_state,
                       mavlink.MAVLINK_MSG_ID_SYS_STATUS: tel.send_sys_status}
            self._reply = senders.get(int(p[0])) if math.isfinite(p[0]) else None
            return (mavlink.MAV_RESULT_ACCEPTED if self._reply is not None
                    else mavlink.MAV_RESULT_UNSUPPORTED)
        if cmd in (mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL):
            msg_id = int(p[0])
            rates = tel.rates_of(msg_id)
            if cmd == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL:  # MESSAGE_INTERVAL (0: no stream)
                self._reply = lambda: self.mav.message_interval_send(msg_id,
                                                                     rates.get_us(msg_id))
                return mavlink.MAV_RESULT_ACCEPTED
            if msg_id not in rates:
                return mavlink.MAV_RESULT_UNSUPPORTED  # not a stream here (the heartbeat)
            rates.set_us(msg_id, p[1])  # ValueError (NaN, -2, ...): denied above
            return mavlink.MAV_RESULT_ACCEPTED
        if cmd == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._reply = tel.send_version
            return mavlink.MAV_RESULT_ACCEPTED
        return mavlink.MAV_RESULT_UNSUPPORTED

    def _mission(self, m) -> None:
        """The mission protocol, for ground stations that read the plan on connecting: the
        vehicle holds no mission (MISSION_COUNT 0), refuses uploads (MISSION_ACK
        UNSUPPORTED: it flies offboard setpoints only) and accepts a clear."""
        kind = getattr(m, "mission_type", 0)
        to = (m.get_srcSystem(), m.get_srcComponent())
        if m.get_type() == "MISSION_REQUEST_LIST":
            self.mav.mission_count_send(*to, 0, kind)
        else:
            self.stats.refused_missions += m.get_type() == "MISSION_COUNT"
            result = (mavlink.MAV_MISSION_UNSUPPORTED if m.get_type() == "MISSION_COUNT"
                      else mavlink.MAV_MISSION_ACCEPTED)
            self.mav.mission_ack_send(*to, result, kind)

    def _setpoint(self, m, wall: float) -> None:
        if not self._for_us(m):
            return
        sp = parse_setpoint(m, self.frame, self.quadrotor.attitude_estimate, self.sim_time)
        if sp is None:
            self.stats.refused_setpoints += 1
            return
        self.commander.take_setpoint(sp, wall)

    # --- physics ----------------------------------------------------------------------------
    def advance(self, wall: float, max_wall_s: float = 0.02) -> None:
        """Run control ticks until sim time reaches speed * (wall - wall0), for at most
        max_wall_s of compute (so messages keep flowing), and send telemetry."""
        if self.wall0 is None:
            self.wall0 = wall - self.sim_time / self.speed
        target = self.speed * (wall - self.wall0)
        t_stop = time.perf_counter() + max_wall_s
        while (self.sim_time + 0.5 * self.quadrotor.dt < target
               and time.perf_counter() < t_stop):
            self.commander.tick(wall)
            self.telemetry.send_sim_streams()
            if self.sim_time >= self._next_track:
                self._track(wall)
        self.telemetry.send_wall_streams(wall)

    def _track(self, wall: float) -> None:
        c = self.commander
        p = self.quadrotor.true_state().position
        self.stats.track.append((wall, self.sim_time, *(float(v) for v in p), int(c.armed),
                                 int(c.landed), c.custom_mode))
        self._next_track += TRACK_S
