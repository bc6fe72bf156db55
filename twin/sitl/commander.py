"""A PX4-like commander over the twin's quadrotor: arming, flight modes, take-off, landing,
offboard setpoints, the land detector, auto-disarm and the offboard-loss failsafe, stepped
one control tick at a time. Positions are world ENU here; the local frame is the telemetry's.

Tasks (the mode names are the autopilot's, twin.sitl.autopilot): HOLD at a point; TAKEOFF
climbs at MPC_TKO_SPEED to the take-off altitude, then holds; LAND descends at
MPC_LAND_SPEED (0.1 m/s under 0.3 m of range) until the land detector says landed; OFFBOARD
flies the latest setpoint (twin.sitl.offboard). What is copied from PX4:
- take-off from the ground in OFFBOARD when armed with a fresh (< 1 s) setpoint above the
  vehicle, or an upward velocity or acceleration (mc_pos_control's want_takeoff); armed on
  the ground otherwise, the motors idle;
- OFFBOARD is refused unless setpoints arrived within OFFBOARD_ENTRY_S; in OFFBOARD,
  COM_OF_LOSS_T wall seconds without one hold position, and `loss_land_s` later it lands
  (COM_OBL_RC_ACT 4; 5 stays in Hold, 0 in the pilot's position mode, hovering until a
  client switches it back: a resumed mission takes it there);
- auto-disarm (Commander.cpp): COM_DISARM_LAND s after landing once it has taken off since
  arming, COM_DISARM_PRFLT s after arming if it never took off (<= 0 disables either);
- arming is refused in LAND (PX4's mode requirements); disarming in the air only forced
  (COMPONENT_ARM_DISARM param2 = 21196).
The land detector is the twin's own: landed after LANDED_S of ground contact with a small
vertical speed, in the air after AIRBORNE_S without contact.
"""

from __future__ import annotations

import math

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from twin.quadrotor import Quadrotor
from twin.sitl.autopilot import HOLD, LAND, OFFBOARD, PX4, TAKEOFF, Autopilot
from twin.sitl.offboard import OffboardSetpoint, OffboardTracker, VelocityLimits
from twin.sitl.params import ParameterTable
from vehicle.reference import hold_reference, point_reference
from vehicle.rotations import quat_yaw

OFFBOARD_ENTRY_S = 0.5  # setpoints must be this fresh to enter OFFBOARD (wall s)
SETPOINT_FRESH_S = 1.0  # a setpoint this recent (sim s) can trigger an offboard take-off
MIN_TAKEOFF_HEIGHT_M = 0.3  # a take-off altitude must clear home by this
SLOW_LANDING_BELOW_M = 0.3  # LAND slows to SLOW_LANDING_M_S under this range
SLOW_LANDING_M_S = 0.1
LANDED_S = 0.3  # ground contact, slow vertically, this long: landed
LANDED_MAX_VZ = 0.3  # m/s, the estimate's vertical speed that still counts as landed
AIRBORNE_S = 0.1  # no contact this long: in the air
TAKEOFF_DONE_M = 0.1  # AUTO TAKEOFF ends this far below its altitude
OFFBOARD_LOSS_POSITION, OFFBOARD_LOSS_LAND = 0, 4  # COM_OBL_RC_ACT's values (PX4's)
FORCE_DISARM = 21196  # COMPONENT_ARM_DISARM param2: disarm even in the air (MAVLink's magic)


class Commander:
    """The flight modes of `autopilot` over `quadrotor` on `terrain`. params: the PX4
    parameters it obeys; loss_land_s: wall s from the offboard-loss hold to the landing;
    stats: a twin.sitl.vehicle.SitlStats, for the setpoints and failsafes seen.

    Attributes: armed, landed (the land detector), mode (the autopilot's mode name), task,
    home (world m, where it was armed), hold_target and hold_yaw (where it holds), setpoint
    (the latest OffboardSetpoint or None) and setpoint_wall (when it arrived, wall s),
    taken_off (since arming), disarm_reason (the last auto-disarm's, or None).
    """

    def __init__(self, quadrotor: Quadrotor, terrain, params: ParameterTable,
                 loss_land_s: float, stats, autopilot: Autopilot = PX4) -> None:
        self.quadrotor, self.terrain, self.params = quadrotor, terrain, params
        self.autopilot = autopilot
        self.loss_land_s = loss_land_s
        self.stats = stats
        self.armed, self.landed = False, True
        self.mode, self.task = autopilot.ground_mode, HOLD
        self.hold_target = self._estimate()
        self.hold_yaw = quat_yaw(quadrotor.attitude_estimate)
        self.home = self.hold_target.copy()
        self.takeoff_alt = 0.0
        self.climb_z = 0.0
        self.land_z = 0.0
        self.contact_s = 0.0  # how long the frame has touched the ground, sim s
        self.free_s = 0.0  # how long it has not
        self.armed_at = 0.0  # sim s
        self.landed_at = 0.0  # sim s
        self.taken_off = False
        self.disarm_reason: str | None = None
        self.tracker = OffboardTracker()
        self.setpoint: OffboardSetpoint | None = None
        self.setpoint_wall = -math.inf
        self.last_offboard_wall: float | None = None  # last setpoint in OFFBOARD
        self.failsafe_wall: float | None = None  # when the offboard-loss hold began

    @property
    def custom_mode(self) -> int:
        return self.autopilot.custom_mode(self.mode)

    def _estimate(self) -> np.ndarray:
        return self.quadrotor.estimator.position.copy()

    def _yaw(self) -> float:
        return quat_yaw(self.quadrotor.attitude_estimate)

    def _enter(self, task: str, mode: str) -> None:
        self.task, self.mode = task, mode
        if task == OFFBOARD:
            # From where the vehicle is (a take-off starts on the ground; PX4 likewise
            # starts its setpoint at the current state).
            self.tracker.reset(self._estimate(), self._yaw())

    def hold_here(self) -> None:
        """Hold at the estimated position (the autopilot's hold mode)."""
        self.hold_target, self.hold_yaw = self._estimate(), self._yaw()
        self._enter(HOLD, self.autopilot.hold_mode)

    def start_land(self) -> None:
        """LAND from the estimated position."""
        p = self._estimate()
        self.land_z = float(p[2])
        self.hold_target, self.hold_yaw = p, self._yaw()
        self._enter(LAND, self.autopilot.landing_mode)

    def _disarm(self, reason: str | None = None) -> None:
        self.armed = False
        self.disarm_reason = reason
        if reason is not None:
            self.stats.failsafes.append((reason, self.quadrotor.time))

    # --- commands: each returns a MAV_RESULT ------------------------------------------------
    def arm_disarm(self, arm: bool, force: bool = False) -> int:
        """COMPONENT_ARM_DISARM: arming records home; disarming only when landed (or
        forced)."""
        if arm:
            if self.task == LAND:
                return mavlink.MAV_RESULT_DENIED  # PX4: the mode prevents arming
            if not self.armed:
                self.home = self._estimate()
                self.armed_at = self.quadrotor.time
                self.taken_off = False
                if self.task == HOLD:
                    self.hold_target, self.hold_yaw = self._estimate(), self._yaw()
            self.armed = True
            return mavlink.MAV_RESULT_ACCEPTED
        if self.landed or force:
            self._disarm()
            return mavlink.MAV_RESULT_ACCEPTED
        return mavlink.MAV_RESULT_DENIED

    def takeoff(self, altitude: float) -> int:
        """NAV_TAKEOFF to `altitude` (param7: world z for PX4, metres above home for
        ArduPilot; NaN: MIS_TAKEOFF_ALT above home)."""
        ap = self.autopilot
        if not self.armed or (ap.takeoff_relative and self.mode != ap.offboard_mode):
            return mavlink.MAV_RESULT_DENIED  # ArduCopter takes off in GUIDED only
        home_z = float(self.home[2])
        if not math.isfinite(altitude):
            alt = home_z + self.params["MIS_TAKEOFF_ALT"]
        else:
            alt = home_z + float(altitude) if ap.takeoff_relative else float(altitude)
        if alt <= home_z + MIN_TAKEOFF_HEIGHT_M:
            return mavlink.MAV_RESULT_DENIED
        p = self._estimate()
        self.takeoff_alt, self.climb_z = alt, float(p[2])
        self.hold_target, self.hold_yaw = p, self._yaw()
        self._enter(TAKEOFF, ap.takeoff_mode)
        return mavlink.MAV_RESULT_ACCEPTED

    def land(self) -> int:
        """NAV_LAND."""
        if not self.armed or self.landed:
            return mavlink.MAV_RESULT_DENIED
        self.start_land()
        return mavlink.MAV_RESULT_ACCEPTED

    def request_mode(self, mode: str, wall: float) -> int:
        """DO_SET_MODE or SET_MODE to the autopilot's mode `mode` at wall time `wall`."""
        ap = self.autopilot
        task = ap.tasks.get(mode)
        if task is None:
            return mavlink.MAV_RESULT_UNSUPPORTED
        if task == OFFBOARD:
            if ap.offboard_needs_stream and wall - self.setpoint_wall > OFFBOARD_ENTRY_S:
                return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
            if self.mode != mode:
                self._enter(OFFBOARD, mode)
                self.setpoint = self.setpoint if ap.offboard_needs_stream else None
            self.last_offboard_wall = None
            self.failsafe_wall = None
            return mavlink.MAV_RESULT_ACCEPTED
        if task == HOLD:
            self.hold_here()
            self.mode = mode
            return mavlink.MAV_RESULT_ACCEPTED
        if task == LAND:
            if self.landed:
                return mavlink.MAV_RESULT_DENIED
            self.start_land()
            return mavlink.MAV_RESULT_ACCEPTED
        return self.takeoff(math.nan)  # PX4's TAKEOFF mode: to MIS_TAKEOFF_ALT

    def take_setpoint(self, setpoint: OffboardSetpoint, wall: float) -> None:
        """A setpoint received at wall time `wall` (counted and logged in stats)."""
        self.setpoint = setpoint
        self.setpoint_wall = wall
        stats = self.stats
        offboard = self.task == OFFBOARD
        stats.setpoints += 1
        stats.setpoint_log.append((wall, *(float(x) for x in setpoint.position), int(offboard)))
        if offboard:
            if self.last_offboard_wall is not None:
                stats.setpoint_gaps_s.append(wall - self.last_offboard_wall)
            self.last_offboard_wall = wall

    # --- one control tick -------------------------------------------------------------------
    def tick(self, wall: float) -> None:
        """The failsafes at wall time `wall`, then one control period of the current task,
        then the land detector and auto-disarm."""
        q = self.quadrotor
        self._offboard_loss(wall)
        if self.armed and (not self.landed or self._wants_takeoff()):
            q.tick(self._reference(), 0)
        else:
            if self.task == OFFBOARD:
                self.tracker.reset(self._estimate(), self._yaw())
            q.idle()
        self._detect_landing()
        self._auto_disarm()

    def _offboard_loss(self, wall: float) -> None:
        q = self.quadrotor
        if (self.task == OFFBOARD and self.autopilot.offboard_needs_stream
                and wall - self.setpoint_wall > self.params["COM_OF_LOSS_T"]):
            # PX4 offboard loss: hold, then COM_OBL_RC_ACT's action: land (the twin's
            # default), or stay, in Hold or in the pilot's position mode (holding, sticks
            # centred), until a client takes it back.
            self.hold_here()
            action = int(self.params["COM_OBL_RC_ACT"])
            if action == OFFBOARD_LOSS_POSITION:
                self.mode = self.autopilot.pilot_mode
            self.failsafe_wall = wall if action == OFFBOARD_LOSS_LAND else None
            self.stats.failsafes.append(("offboard_lost_hold", q.time))
        if (self.failsafe_wall is not None and self.task == HOLD
                and wall - self.failsafe_wall > self.loss_land_s):
            self.failsafe_wall = None
            if not self.landed:
                self.start_land()
                self.stats.failsafes.append(("offboard_lost_land", q.time))

    def _wants_takeoff(self) -> bool:
        """Armed on the ground: whether the task lifts off (mc_pos_control's want_takeoff)."""
        if self.task == TAKEOFF:
            return True
        sp = self.setpoint
        return (self.task == OFFBOARD and sp is not None
                and self.quadrotor.time - sp.t < SETPOINT_FRESH_S
                and sp.wants_takeoff(float(self._estimate()[2])))

    def _detect_landing(self) -> None:
        q = self.quadrotor
        if q.in_contact():
            self.contact_s += q.dt
            self.free_s = 0.0
        else:
            self.free_s += q.dt
            self.contact_s = 0.0
        slow = abs(float(q.estimator.velocity[2])) < LANDED_MAX_VZ
        if not self.landed and self.contact_s >= LANDED_S and slow:
            self.landed, self.landed_at = True, q.time
            if self.task == HOLD:
                self.hold_target = self._estimate()
        elif self.landed and self.free_s >= AIRBORNE_S and self.armed:
            self.landed = False
            self.taken_off = True

    def _auto_disarm(self) -> None:
        if not self.armed:
            return
        now = self.quadrotor.time
        after_landing, preflight = (self.params["COM_DISARM_LAND"],
                                    self.params["COM_DISARM_PRFLT"])
        if self.taken_off:
            if after_landing > 0 and self.landed and now - self.landed_at >= after_landing:
                self._disarm("auto_disarm_land")
        elif preflight > 0 and now - self.armed_at >= preflight:
            self._disarm("auto_disarm_preflight")

    def _reference(self):
        """The reference row of this control tick, by task."""
        q = self.quadrotor
        dt = q.dt
        zero = np.zeros(3)
        if self.task == TAKEOFF:
            rate = self.params["MPC_TKO_SPEED"]
            self.climb_z = min(self.takeoff_alt, self.climb_z + rate * dt)
            p = np.array([self.hold_target[0], self.hold_target[1], self.climb_z])
            v = np.array([0.0, 0.0, rate if self.climb_z < self.takeoff_alt else 0.0])
            if q.estimator.position[2] > self.takeoff_alt - TAKEOFF_DONE_M:
                self.hold_target = p
                if self.autopilot.takeoff_relative:  # ArduCopter: back to GUIDED, holding
                    self._enter(OFFBOARD, self.autopilot.offboard_mode)
                    self.tracker.reset(p, self.hold_yaw)
                    self.setpoint = None
                else:
                    self._enter(HOLD, self.autopilot.hold_mode)
            return point_reference(p, v, zero, self.hold_yaw)
        if self.task == OFFBOARD:
            if self.setpoint is None:  # GUIDED before any target: hold where it is
                return point_reference(self.tracker.position, zero, zero, self.tracker.yaw)
            prm = self.params
            limits = VelocityLimits(prm["MPC_XY_VEL_MAX"], prm["MPC_Z_VEL_MAX_UP"],
                                    prm["MPC_Z_VEL_MAX_DN"])
            return self.tracker.step(self.setpoint, q.time, dt, self._estimate(), limits)
        if self.task == LAND:
            reading = q.range_below()
            rate = (SLOW_LANDING_M_S if 0 <= reading < SLOW_LANDING_BELOW_M
                    else self.params["MPC_LAND_SPEED"])
            if not self.landed:
                self.land_z -= rate * dt
            p = np.array([self.hold_target[0], self.hold_target[1], self.land_z])
            return point_reference(p, np.array([0.0, 0.0, -rate]), zero, self.hold_yaw)
        return hold_reference(self.hold_target, self.hold_yaw, np.zeros(1))
