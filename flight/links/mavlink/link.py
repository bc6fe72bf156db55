"""`MavlinkLink`: a real vehicle (PX4 offboard or ArduPilot guided) behind `DroneLink`.

The worker process (flight.links.mavlink.worker) owns the connection and streams the
setpoints; this side arms, takes off, sends each action as a `Spline` stream and turns the
telemetry it forwards into range samples.

Taking off: on PX4 the classic offboard take-off (PX4's offboard guide, MAVROS's offb_node):
a setpoint at the take-off altitude streams first, then OFFBOARD, then arming lifts it off; on
ArduPilot GUIDED, arming and NAV_TAKEOFF (param7 metres above home), then the same streams.
A vehicle that is already in the air (a resumed flight's, after a pilot's takeover or the
mission's death: flight.links.mavlink.airborne) is neither armed nor taken off: a hold
where it flies streams, then OFFBOARD (GUIDED), then it climbs or descends to the mapping
altitude and flies to the start pose.
Each action starts at the speed the previous one's stream still has (setpoints.Spline), as
the twin flies them. Positions are the mission's world frame; the vehicle reports them about
its local origin (MavlinkConfig.origin). One progress line per phase: connecting, armed,
taking off, mapping, landing.

Readings: every downward DISTANCE_SENSOR message stamped (vehicle time) within the action's
flight, from its stream's start to the reference's end, at whatever rate the vehicle's
sensor sends them; each is a row, valid when the telemetry checks pass (the others stay, as
invalid rows). Each is placed with the estimated pose interpolated at its time; ground =
p_est + R_est (offset + r axis) (flight.links.protocol.ground_points, as the twin computes
it).
"""

from __future__ import annotations

import contextlib
import math
import multiprocessing as mp
import os
import queue
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from flight.lifeline import sigint_ignored
from flight.links.failsafe import (
    FailsafeConfig,
    Geofence,
    GeofenceBreach,
    LinkLost,
    LowAltitude,
    LowHeightWatch,
    ModeChanged,
    range_ok,
)
from flight.links.mavlink.airborne import flying
from flight.links.mavlink.clock import VehicleClock
from flight.links.mavlink.connection import parse_link_spec
from flight.links.mavlink.setpoints import GoTo, Hold, HoldHere, Spline, Stream, setpoint_at
from flight.links.mavlink.telemetry import VehicleTelemetry, position_at
from flight.links.mavlink.worker import run_worker
from flight.links.protocol import (
    FlightInfo,
    LinkError,
    RangeSamples,
    StalePlan,
    ground_points,
)
from planner.actions import Action, Pose
from vehicle.frames import LocalFrame
from vehicle.mavlink import (
    arducopter_custom_mode,
    arducopter_mode_name,
    px4_custom_mode,
    px4_mode_name,
    px4_mode_params,
)
from vehicle.reference import cornering_speed
from vehicle.rotations import quat_to_matrix

COMMAND_ATTEMPTS = 3
OFFBOARD_PRIMING_S = 0.3  # setpoints stream this long before OFFBOARD is asked for


# A new action's first setpoint this far (m) from the previous stream's: its plan came too
# late (StalePlan). The vehicle tracks its setpoints within 0.1-0.2 m at the cruise speed;
# a smaller jump is flown through, as a plan within the coast always was.
STALE_JUMP_M = 0.15


@dataclass(frozen=True)
class MavlinkConfig:
    """How the link flies.

    link_timeout: wall seconds to wait for the first heartbeat, a command's ack (> 0).
    speed: cruise speed along an action, m/s (> 0). max_lateral_accel: bends that need more
        are flown slower, m/s^2 (as TwinConfig). ramp_accel: m/s^2 (SplineReference).
    setpoint_rate: Hz (>= 20; PX4 needs > 2 Hz and drops offboard after 0.5-1 s).
    hold_time: duration of hold(), vehicle s. arrive_tolerance: go-to arrival, m.
    sensor_offset: rangefinder position in the body frame FLU, m (3,); sensor_axis: its unit
        axis, body FLU (default straight down; the twin's sensor is 7 mm below the centre,
        inside the tests' tolerance).
    max_reading_gap: how long past an action's end (vehicle s) its last readings may take to
        arrive: the link waits this long before it reads them.
    origin: the vehicle's local origin (where its estimator started: PX4's take-off point)
        in the mission's world frame, m (3,).
    failsafe: geofence, minimum height, link loss, telemetry checks.
    """

    link_timeout: float = 10.0
    speed: float = 1.0
    max_lateral_accel: float = 4.0
    ramp_accel: float = 2.0
    setpoint_rate: float = 30.0
    hold_time: float = 1.0
    arrive_tolerance: float = 0.15
    sensor_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    sensor_axis: tuple[float, float, float] = (0.0, 0.0, -1.0)
    max_reading_gap: float = 0.1
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    failsafe: FailsafeConfig = field(default_factory=FailsafeConfig)

    def __post_init__(self) -> None:
        for name in ("link_timeout", "speed", "max_lateral_accel", "ramp_accel",
                     "arrive_tolerance", "max_reading_gap"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"mavlink {name} must be > 0, got {v}")
        if not self.setpoint_rate >= 20:
            raise ValueError(f"setpoint_rate must be >= 20 Hz, got {self.setpoint_rate}")
        if not all(math.isfinite(v) for v in self.origin):
            raise ValueError(f"mavlink origin must be finite, got {self.origin}")


def enum_name(enum: str, value: int) -> str:
    """pymavlink's name of `value` in MAVLink enum `enum` ('MAV_RESULT_DENIED'), or the
    number for a value the dialect does not know."""
    entry = mavlink.enums.get(enum, {}).get(int(value))
    return entry.name if entry is not None else f"{enum} {value}"


def command_name(command: int) -> str:
    """'176 MAV_CMD_DO_SET_MODE': a command's number, which ground stations show, and its
    name."""
    return f"{command} {enum_name('MAV_CMD', command)}"


class MavlinkLink:
    """A MAVLink vehicle as a `DroneLink`. See the module docstring.

    spec: --link value. bounds: the mapped area (x0, x1, y0, y1) m, for the geofence.
    signing_key: 32-byte key or None. progress: called with one line per phase (None:
    silent). Attributes: fence (the Geofence), frame (the vehicle's LocalFrame), telemetry
    (what the vehicle reported, with the rejection counts), events (worker events seen),
    link_state ("ok", "hold": link lost and holding, "landed", or "released": the
    vehicle left the mission's mode, ModeChanged), stats (the worker's
    setpoint count and largest gap, after close()), airborne (None, or the mode and world
    position, m, of a vehicle start() found in the air and took back there).
    """

    def __init__(self, spec: str, bounds: tuple[float, float, float, float],
                 config: MavlinkConfig | None = None, signing_key: bytes | None = None,
                 progress: Callable[[str], None] | None = None) -> None:
        self.config = config if config is not None else MavlinkConfig()
        self.spec = spec
        self._progress = progress
        device, baud = parse_link_spec(spec)
        self.fence = Geofence.around(bounds, self.config.failsafe)
        self.frame = LocalFrame(np.array(self.config.origin))
        self.clock = VehicleClock()
        self.telemetry = VehicleTelemetry(self.config.failsafe, self.clock, time.monotonic(),
                                          self.frame)
        self.events: list[tuple] = []
        self.link_state = "ok"
        self.stats: dict = {}
        # A signing mismatch is silence on the wire (MAVLink 2 drops frames that fail the
        # check): the timeouts' lines name it as a cause.
        self._unheard = (" (signing: a vehicle that signs with another key, or does not "
                         "sign, is not heard)" if signing_key is not None else
                         " (a vehicle that requires signed commands ignores unsigned ones: "
                         "--signing-key)")
        self.altitude = 0.0
        # Where and in which mode start() took back a vehicle already in the air, or None.
        self.airborne: dict | None = None
        self._t_mission: float | None = None  # vehicle s at the end of start()
        self._mission_mode: int | None = None  # the custom_mode flown in, while it is watched
        self._mode_seen = False  # a heartbeat has reported it (they come at 1 Hz: late)
        self._low = LowHeightWatch(self.config.failsafe)  # the minimum-height failsafe
        self._low_at = 0.0  # vehicle s of the reading it fired on
        self._stream_id = 0
        self._started_ack: dict[int, float] = {}
        self._span: tuple[tuple[float, float], tuple[float, float]] | None = None
        self._pose_time: float | None = None  # vehicle s of the last pose() read
        self._spline: tuple[Spline, float] | None = None  # the last action's stream, start
        self.late_plans = 0  # actions planned again: their first plan came too late (StalePlan)
        ctx = mp.get_context("spawn")
        self._inbox, self._outbox = ctx.Queue(), ctx.Queue()
        c = self.config
        self._proc = ctx.Process(target=run_worker, daemon=True, name="mavlink-setpoints",
                                 args=(device, baud, signing_key, self.fence, self.frame,
                                       c.setpoint_rate, c.failsafe.link_loss_s,
                                       c.failsafe.link_loss_land_s, self._inbox, self._outbox,
                                       os.getpid()))
        self._say(f"connecting to {spec}")
        with sigint_ignored():  # Ctrl-C is the mission's (it holds and lands)
            self._proc.start()
        self._worker_ready = False
        try:
            # The worker's start-up (a spawned interpreter: seconds on a loaded machine) is
            # not the vehicle's silence: the heartbeat timeout starts once it listens.
            while not self._worker_ready:
                if not self._proc.is_alive() and self._outbox.empty():
                    raise LinkError(f"the MAVLink worker for {spec} exited")
                self.poll(0.1)
            self._wait(lambda: self.telemetry.autopilot is not None, c.link_timeout,
                       f"no heartbeat from {spec} within {c.link_timeout:g} s"
                       f"{self._unheard if signing_key is not None else ''}")
        except BaseException:
            self.close()
            raise

    def _say(self, line: str) -> None:
        if self._progress is not None:
            self._progress(f"mavlink: {line}")

    @property
    def px4(self) -> bool:
        """Whether the vehicle flies PX4's OFFBOARD (anything but ArduPilot does)."""
        return self.telemetry.autopilot != mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA

    # --- what the worker sends ------------------------------------------------------------
    def poll(self, timeout: float = 0.0) -> None:
        """Take whatever the worker has sent, waiting up to `timeout` s for the first item."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                item = self._outbox.get(timeout=max(0.0, deadline - time.monotonic())
                                        ) if timeout > 0 else self._outbox.get_nowait()
            except queue.Empty:
                return
            self._take(item)
            timeout = 0.0

    def _take(self, item: tuple) -> None:
        kind = item[0]
        if kind == "error":
            raise LinkError(item[1])
        if kind == "ready":
            self._worker_ready = True
        elif kind == "stats":
            self.stats = item[1]
        elif kind == "stream_started":
            self._started_ack[item[2]] = item[1]
        elif kind == "event":
            self.events.append(item[1:])
            # The worker's link-loss failsafe: "ok" -> "hold" -> ("ok" again or) "landed".
            state = {"link_lost_hold": "hold", "link_recovered": "ok",
                     "link_lost_land": "landed"}.get(item[1])
            if state is not None and self.link_state != "landed":
                self.link_state = state
        else:
            _, mtype, m, wall = item
            self.telemetry.take(mtype, m, wall)

    def _wait(self, cond: Callable[[], object], timeout: float, message: str) -> None:
        deadline = time.monotonic() + timeout
        while not cond():
            left = deadline - time.monotonic()
            if left <= 0:
                raise LinkError(message)
            if not self._proc.is_alive() and self._outbox.empty():
                raise LinkError(f"the MAVLink worker for {self.spec} exited")
            self.poll(min(left, 0.05))
            self._check_events()

    def _check_events(self) -> None:
        if self.link_state == "landed":
            raise LinkLost(f"link to {self.spec} lost (no heartbeat or pose) for over "
                           f"{self.config.failsafe.link_loss_s:g} s: held, then landed")
        mode = self.telemetry.custom_mode
        if mode == self._mission_mode:
            self._mode_seen = True
        elif self._mode_seen and self._mission_mode is not None and self.link_state == "ok":
            self.link_state = "released"
            self._inbox.put(("stop_stream",))  # and the worker's close lands nothing
            names = self._mode_name
            raise ModeChanged(f"the vehicle left {names(self._mission_mode)} for "
                              f"{names(mode)} (a pilot took over, or its own failsafe): "
                              f"setpoints stopped, the vehicle left to it, not landed")

    def position(self) -> tuple[float, np.ndarray]:
        """The latest position: (vehicle s, ENU m (3,)). LinkError before any."""
        self.poll()
        if not self.telemetry.positions:
            raise LinkError(f"no LOCAL_POSITION_NED from {self.spec}")
        return self.telemetry.positions[-1]

    # --- commands ---------------------------------------------------------------------------
    def _command(self, command: int, *params: float, accept_in_progress: bool = False) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        c = self.config
        acks = self.telemetry.acks
        for attempt in range(COMMAND_ATTEMPTS):
            acks.clear()
            self.telemetry.said = None  # what it says from now on is about this command
            self._inbox.put(("send", "command_long", dict(command=command, confirmation=attempt,
                                                          param1=p[0], param2=p[1], param3=p[2],
                                                          param4=p[3], param5=p[4], param6=p[5],
                                                          param7=p[6])))
            try:
                self._wait(lambda: any(a["command"] == command for a in acks),
                           c.link_timeout / COMMAND_ATTEMPTS, "")
            except LinkError:
                continue
            ack = next(a for a in acks if a["command"] == command)
            if ack["result"] == mavlink.MAV_RESULT_ACCEPTED or (
                    accept_in_progress and ack["result"] == mavlink.MAV_RESULT_IN_PROGRESS):
                return
            said = self.telemetry.said
            raise LinkError(f"the vehicle refused command {command_name(command)}: "
                            f"{enum_name('MAV_RESULT', ack['result'])}"
                            f"{f'; it says {said!r}' if said else ''}")
        raise LinkError(f"no COMMAND_ACK for command {command_name(command)} from "
                        f"{self.spec} within {c.link_timeout:g} s{self._unheard}")

    def send_stream(self, stream: Stream, start_at: float | None = None) -> float:
        """Make `stream` the worker's setpoint stream, started at vehicle time `start_at`
        (None: now); returns its start on the vehicle clock (s). Not checked against the
        geofence here: the worker checks every setpoint."""
        self._stream_id += 1
        sid = self._stream_id
        self._inbox.put(("stream", sid, stream, start_at))
        self._wait(lambda: sid in self._started_ack, self.config.link_timeout,
                   "the setpoint worker did not answer")
        return self._started_ack.pop(sid)

    def _vehicle_now(self) -> float:
        now = self.clock.now(time.monotonic())
        return 0.0 if now is None else now

    def _wait_vehicle_time(self, t_end: float) -> None:
        """Wait until the vehicle's telemetry reaches t_end (vehicle s), checking the
        failsafes (link loss, minimum height)."""
        c = self.config
        positions = self.telemetry.positions
        while True:
            self.poll(0.02)
            self._check_events()
            # While the worker holds for link loss, the mission waits here (no new action)
            # until the link comes back or the worker lands (LinkLost above).
            if positions and positions[-1][0] >= t_end and self.link_state == "ok":
                return
            if time.monotonic() - self.telemetry.last_rx > c.failsafe.link_loss_s:
                # Nothing at all arrives: the worker holds and lands on its own; wait for it
                # to say so, or for the vehicle to be heard again.
                self._wait(lambda: self.link_state == "landed"
                           or time.monotonic() - self.telemetry.last_rx
                           <= c.failsafe.link_loss_s,
                           c.failsafe.link_loss_s + c.failsafe.link_loss_land_s + 2.0,
                           f"link to {self.spec} lost")
                continue
            self._check_height()

    def _check_height(self) -> None:
        """LowAltitude when the readings since the mission started fire the minimum-height
        failsafe (LowHeightWatch: usable readings in a row under failsafe.min_height_agl);
        once only: the mission stops on it, and the hold() that follows must not be cut
        short by the same low readings (it was, to one setpoint, before the CLI lands)."""
        if self._t_mission is None or self._low.fired:
            return
        for t, cur, lo, hi, q in self.telemetry.ranges:  # the watch skips those seen
            if t > self._t_mission and self._low.feed(t, cur / 100.0,
                                                      range_ok(cur, lo, hi, q)):
                self._low_at = t
                self.send_stream(HoldHere(self.telemetry.positions[-1][1]))
                raise self._low.error(cur / 100.0)

    def _mark_span(self) -> None:
        """Extend the span the real-time factor is measured over to now (wall, vehicle s)."""
        wall = time.monotonic()
        mark = (wall, self.clock.now(wall) or 0.0)
        self._span = (mark, mark) if self._span is None else (self._span[0], mark)

    # --- DroneLink ---------------------------------------------------------------------------
    def start(self, pose: Pose, altitude: float) -> None:
        """Arm, take off to `altitude` (world z m) in OFFBOARD (PX4) or GUIDED (ArduPilot),
        fly to the start pose and hover there. A vehicle already in the air (a resumed
        flight's: flight.links.mavlink.airborne) is taken back where it flies instead, with
        no arming and no take-off, and climbs or descends to `altitude` first."""
        c = self.config
        self.altitude = float(altitude)
        target = np.array([pose.x, pose.y, self.altitude])
        if not bool(self.fence.contains(target)):
            raise GeofenceBreach(f"start {target.tolist()} is outside the geofence")
        positions = self.telemetry.positions
        self._wait(lambda: bool(positions), c.link_timeout,
                   f"no LOCAL_POSITION_NED from {self.spec} within {c.link_timeout:g} s")
        self._mark_span()
        self._spline = None
        if self._in_the_air():
            self._take_back()
        else:
            self._take_off()
        here = self.position()[1]
        here = np.array([here[0], here[1], self.altitude])
        self.send_stream(GoTo(here, target, pose.heading, c.speed))
        self._wait(lambda: float(np.linalg.norm(positions[-1][1] - target)) < c.arrive_tolerance,
                   c.link_timeout + float(np.linalg.norm(target - here)) / c.speed * 3,
                   f"{self.spec} did not reach the start pose")
        self._t_mission = self._vehicle_now()
        # Watched from here to the landing, once a heartbeat has reported it (the last one
        # may predate the switch: PX4's heartbeat comes at 1 Hz).
        self._mission_mode = self._flown_mode()
        self._mode_seen = False
        self._wait_vehicle_time(self._t_mission + c.hold_time)
        self._mark_span()
        self._say("mapping")

    def _flown_mode(self) -> int:
        """The custom_mode the mission flies the vehicle in: OFFBOARD or GUIDED."""
        return (px4_custom_mode("OFFBOARD") if self.px4 else arducopter_custom_mode("GUIDED"))

    def _switch_to_flown_mode(self) -> None:
        """DO_SET_MODE to the mission's mode: OFFBOARD (PX4's main and sub mode) or GUIDED."""
        custom = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.px4:
            self._command(mavlink.MAV_CMD_DO_SET_MODE, custom, *px4_mode_params("OFFBOARD"))
        else:
            self._command(mavlink.MAV_CMD_DO_SET_MODE, custom, arducopter_custom_mode("GUIDED"))

    def _mode_name(self, custom_mode: int) -> str:
        return (px4_mode_name if self.px4 else arducopter_mode_name)(custom_mode)

    def _in_the_air(self) -> bool:
        """Whether the vehicle flies already (flight.links.mavlink.airborne.flying): armed
        (its heartbeat) and in the air (EXTENDED_SYS_STATE, asked for once if it has not
        come yet; a disarmed vehicle needs none)."""
        tel, c = self.telemetry, self.config
        if tel.armed and tel.landed_state is None:
            self._inbox.put(("send", "command_long", dict(
                command=mavlink.MAV_CMD_REQUEST_MESSAGE, confirmation=0,
                param1=mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, param2=0, param3=0,
                param4=0, param5=0, param6=0, param7=0)))
            with contextlib.suppress(LinkError):  # none within the timeout: flying() says
                self._wait(lambda: tel.landed_state is not None, c.link_timeout, "")
        return flying(tel.armed, tel.landed_state, self._mode_name(tel.custom_mode), self.px4,
                      self.spec)

    def _take_off(self) -> None:
        """Arm and take off to the mapping altitude above where the vehicle stands."""
        c = self.config
        positions = self.telemetry.positions
        ground = self.position()[1]
        yaw = self.telemetry.yaw()
        top = np.array([ground[0], ground[1], self.altitude])
        name = "PX4" if self.px4 else "ArduPilot"
        if self.px4:
            # PX4 accepts OFFBOARD only once setpoints stream: stream, switch, then arm. The
            # setpoint is already the take-off altitude (offb_node's way), so the vehicle
            # lifts off as it arms, climbing at PX4's speed limits, and never sits armed on
            # the ground into COM_DISARM_PRFLT.
            self.send_stream(Hold(top, yaw))
            time.sleep(OFFBOARD_PRIMING_S)
            self._switch_to_flown_mode()
            self._command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
            self._say(f"{name} vehicle armed in OFFBOARD")
            self._say(f"taking off to {self.altitude:.2f} m")
        else:
            self._switch_to_flown_mode()
            self._command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
            self._say(f"{name} vehicle armed in GUIDED")
            self._say(f"taking off to {self.altitude:.2f} m")
            self._command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan,
                          self.altitude - float(self.frame.origin[2]), accept_in_progress=True)
        self._wait(lambda: positions and positions[-1][1][2] > self.altitude - 0.2,
                   c.link_timeout * 3, f"{self.spec} did not reach {self.altitude} m")

    def _take_back(self) -> None:
        """Take a flying vehicle back where it is: a hold of its position streams, then
        OFFBOARD (GUIDED), as PX4 asks of a switch in flight (setpoints first); then climb
        or descend to the mapping altitude there. Nothing is sent to a vehicle outside the
        geofence (LinkError: the pilot brings it back first). `airborne` records it."""
        c = self.config
        positions = self.telemetry.positions
        here = self.position()[1].copy()
        yaw = self.telemetry.yaw()
        was = self._mode_name(self.telemetry.custom_mode)
        if not bool(self.fence.contains(here)):
            raise LinkError(f"{self.spec} is in the air at {np.round(here, 2).tolist()} m, "
                            f"outside the geofence: bring it back inside, then resume")
        self.send_stream(Hold(here, yaw))
        time.sleep(OFFBOARD_PRIMING_S)
        self._switch_to_flown_mode()
        flown = self._flown_mode()
        # A pilot's switch away from here on stops the mission, as in flight.
        self._mission_mode, self._mode_seen = flown, False
        self.airborne = {"mode": was, "position": [float(v) for v in here]}
        self._say(f"{'PX4' if self.px4 else 'ArduPilot'} vehicle in the air in {was} at "
                  f"{here[2]:.2f} m: taken back in {self._mode_name(flown)}, no arming, no "
                  f"take-off")
        self._say(f"{'climbing' if self.altitude >= here[2] else 'descending'} to "
                  f"{self.altitude:.2f} m")
        top = np.array([here[0], here[1], self.altitude])
        self.send_stream(GoTo(here, top, yaw, c.speed))
        self._wait(lambda: abs(positions[-1][1][2] - self.altitude) < 0.2,
                   c.link_timeout + abs(self.altitude - here[2]) / c.speed * 3,
                   f"{self.spec} did not reach {self.altitude} m")

    def pose(self) -> Pose:
        """The vehicle's estimate: LOCAL_POSITION_NED and ATTITUDE's yaw, in ENU."""
        self._pose_time, p = self.position()
        return Pose(float(p[0]), float(p[1]), self.telemetry.yaw())

    def fly(self, action: Action) -> RangeSamples:
        """Stream the action's reference from the worker and return every reading the
        vehicle sent over its flight (module docstring). GeofenceBreach (nothing sent) if
        any of it leaves the fence; LowAltitude (_check_height) with the readings up to the
        low one as its `samples`."""
        c = self.config
        dense = action.position(np.linspace(0.0, 1.0, 101))
        pts = np.column_stack([dense, np.full(len(dense), self.altitude)])
        if not np.all(self.fence.contains(pts)):
            self.send_stream(HoldHere(self.position()[1]))
            raise GeofenceBreach(f"action {action.name!r} leaves the geofence; refused")
        speed = cornering_speed(action, c.speed, c.max_lateral_accel)
        # Straight on from the previous action: its stream still moves (coasting) when the
        # mission read the pose this action starts from; start there, at that speed, as if
        # it had started then (the coast and the spline's first metres nearly coincide).
        v0, start_at, previous = 0.0, None, None
        if self._spline is not None and self._pose_time is not None:
            previous, t_prev = self._spline
            v0 = previous.speed_at(self._pose_time - t_prev)
            start_at = self._pose_time if v0 > 0 else None  # at rest: from where it holds
        stream = Spline(action, self.altitude, speed, v0, c.ramp_accel)
        if start_at is not None:
            # What the vehicle follows now against where this stream would have it: apart
            # once the plan came late (the previous stream brakes, the coast runs straight
            # past the spline's bend): plan again from where it stops.
            now = self._vehicle_now()
            jump = np.linalg.norm(setpoint_at(stream, now - start_at)[0].position
                                  - setpoint_at(previous, now - t_prev)[0].position)
            if jump > STALE_JUMP_M:
                self._stale(previous, t_prev)
        t0 = self.send_stream(stream, start_at)
        self._spline = (stream, t0)
        t_end = t0 + stream.duration
        try:
            self._wait_vehicle_time(t_end + c.max_reading_gap)
        except LowAltitude as exc:  # held at once: what it read up to then is the step's
            exc.samples = self._samples(t0, self._low_at, speed)
            raise
        self._mark_span()
        return self._samples(t0, t_end, speed)

    def _stale(self, previous: Spline, t_prev: float) -> None:
        """The plan came too late: the vehicle, following the previous stream on (its coast
        straight past the new spline's bend, then its braking), is no longer where the new
        stream would have it. Wait until it stands, then StalePlan (the mission plans again
        from there; the stream holds its stop point meanwhile)."""
        self._wait_vehicle_time(t_prev + previous.stop_time)
        self._pose_time = None
        self.late_plans += 1
        raise StalePlan("the plan came after the vehicle had flown on from where it was "
                        "made; it stopped, to be planned again")

    def _samples(self, t0: float, t_end: float, speed: float) -> RangeSamples:
        """A row for each reading stamped in [t0, t_end] (vehicle s)."""
        c = self.config
        tel = self.telemetry
        readings = tel.ranges_in(t0, t_end)
        n = len(readings)
        r_t = np.array([r[0] for r in readings], dtype=float)
        rng = np.array([r[1] for r in readings], dtype=float)
        valid = np.array([r[2] for r in readings], dtype=bool)
        track = tel.position_track()
        p_at = np.array([position_at(track, t) for t in r_t]).reshape(n, 3)
        quats = [tel.attitude_at(t) for t in r_t]
        valid &= np.array([q is not None for q in quats], dtype=bool)
        rot = np.array([quat_to_matrix(q) if q is not None else np.eye(3) for q in quats])
        ground = ground_points(p_at, rot.reshape(n, 3, 3), np.array(c.sensor_offset),
                               np.array(c.sensor_axis), np.where(valid, rng, np.nan))
        xy = np.where(valid[:, None], ground[:, :2], p_at[:, :2])
        info = FlightInfo(clock_s=float(tel.positions[-1][0]), duration_s=float(t_end - t0),
                          speed_m_s=speed, estimated_position=p_at, readings=int(valid.sum()),
                          window_s=(float(t0), float(t_end)))
        return RangeSamples(xy=xy, z=np.where(valid, ground[:, 2], np.nan), valid=valid,
                            t=r_t - (self._t_mission or 0.0),
                            range_m=np.where(valid, rng, np.nan), info=info)

    def hold(self) -> None:
        """Hover at the current estimate (mapping altitude) for hold_time vehicle seconds.
        Nothing after a link-loss landing (a landing vehicle gets no setpoints)."""
        if self._t_mission is None or self.link_state in ("landed", "released"):
            return
        p = self.position()[1].copy()
        p[2] = self.altitude
        self._spline = None
        t0 = self.send_stream(HoldHere(p))
        self._wait_vehicle_time(t0 + self.config.hold_time)

    def land(self) -> None:
        """MAV_CMD_NAV_LAND; wait until the vehicle reports itself disarmed. After a
        link-loss landing the worker has already sent (and repeats) NAV_LAND: return."""
        self._inbox.put(("stop_stream",))
        if self.link_state in ("landed", "released"):  # landing, or not ours to land
            return
        self._mission_mode = None  # NAV_LAND changes it: ours
        self._say("landing")
        self._command(mavlink.MAV_CMD_NAV_LAND, accept_in_progress=True)
        self._wait(lambda: not self.telemetry.armed, self.config.link_timeout * 6,
                   f"{self.spec} did not land and disarm")

    def close(self) -> None:
        """Stop the worker (its connection closes with it)."""
        if self._proc.is_alive():
            self._inbox.put(("close",))
            self._proc.join(timeout=3.0)
            with_stats = time.monotonic() + 0.5
            while time.monotonic() < with_stats:
                try:
                    item = self._outbox.get(timeout=0.05)
                except queue.Empty:
                    break
                if item[0] == "stats":
                    self.stats = item[1]
                    break
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(timeout=2.0)
        self._inbox.close()
        self._outbox.close()

    def real_time_factor(self) -> float | None:
        """The vehicle's clock (its telemetry stamps) over the wall clock, from the first pose
        of start() to the end of the last action: 1 for a real vehicle, about N for
        `bopomdp sitl --speed N`; None before an action."""
        if self._span is None:
            return None
        (w0, v0), (w1, v1) = self._span
        return (v1 - v0) / (w1 - w0) if w1 > w0 else None
