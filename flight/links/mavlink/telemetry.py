"""What the vehicle reports, as the mission's process keeps it: poses, attitudes, range
readings and command acks, each checked (flight.links.failsafe.TelemetryFilter) and
stamped with the vehicle's clock."""

from __future__ import annotations

import math

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from flight.links.failsafe import FailsafeConfig, TelemetryFilter
from vehicle.frames import LocalFrame, ned_to_enu, quat_ned_to_enu
from vehicle.rotations import euler_to_quat, quat_to_euler, quat_to_matrix

ODOMETRY_MAX_SKEW_S = 1.0  # ODOMETRY time_usec must agree with time_boot_ms this well
BUFFER_ROWS = 20000  # rows kept per buffer; the oldest half is dropped beyond


def odometry_pose(m: dict) -> tuple[float, np.ndarray, np.ndarray, np.ndarray] | None:
    """(vehicle time s, position ENU m (3,), velocity ENU m/s (3,), attitude quaternion
    body FLU -> ENU w-first (4,)) of an ODOMETRY message's fields, or None if it is not a
    local-frame pose (frame_id LOCAL_NED or LOCAL_FRD) or its quaternion is not a unit one.
    Velocity is in child_frame_id's frame: BODY_FRD is rotated into NED by q."""
    if int(m["frame_id"]) not in (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_FRD):
        return None
    q_ned = np.asarray(m["q"], dtype=float)
    n = float(np.linalg.norm(q_ned)) if np.all(np.isfinite(q_ned)) else math.nan
    if not abs(n - 1.0) < 1e-2:  # NaN fails too; 1e-2: float32 fields, rounding only
        return None
    q_ned = q_ned / n
    v = np.array([m["vx"], m["vy"], m["vz"]], dtype=float)
    if int(m["child_frame_id"]) == mavlink.MAV_FRAME_BODY_FRD:
        v = quat_to_matrix(q_ned) @ v
    p = ned_to_enu(np.array([m["x"], m["y"], m["z"]], dtype=float))
    return m["time_usec"] / 1e6, p, ned_to_enu(v), quat_ned_to_enu(q_ned)


class VehicleTelemetry:
    """The vehicle's telemetry, fed by `take` (message type, fields, wall time received).

    frame: the vehicle's local frame in the mission's world (positions are reported about
    its origin, the take-off point).
    Attributes: autopilot (MAV_AUTOPILOT_* of the first heartbeat, or None), system (its
    MAVLink system id), custom_mode (the heartbeat's), armed (its base_mode's
    MAV_MODE_FLAG_SAFETY_ARMED), landed_state (EXTENDED_SYS_STATE's MAV_LANDED_STATE_*, None
    before one arrived),
    uses_odometry (ODOMETRY seen and consistent: it is the pose), filter (the checks, with
    their rejection counts), last_rx (wall time of the last heartbeat or accepted pose),
    positions [(vehicle s, ENU m (3,))], attitudes [(vehicle s, quaternion FLU -> ENU)],
    ranges [(vehicle s, current cm, min cm, max cm, signal quality)], acks [COMMAND_ACK
    fields], said (the text of its last STATUSTEXT of warning severity or worse, or None),
    and clock (vehicle.clock.VehicleClock) fed by the pose stamps.
    """

    def __init__(self, failsafe: FailsafeConfig, clock, wall: float,
                 frame: LocalFrame | None = None) -> None:
        self.filter = TelemetryFilter(failsafe)
        self.clock = clock
        self.frame = frame if frame is not None else LocalFrame(np.zeros(3))
        self.autopilot: int | None = None
        self.system: int | None = None
        self.custom_mode = 0
        self.armed = False
        self.landed_state: int | None = None
        self.uses_odometry = False
        self.last_rx = wall
        self.positions: list[tuple[float, np.ndarray]] = []
        self.attitudes: list[tuple[float, np.ndarray]] = []
        self.ranges: list[tuple[float, int, int, int, int]] = []
        self.acks: list[dict] = []
        self.said: str | None = None  # the vehicle's last STATUSTEXT warning (or worse)

    def take(self, mtype: str, m: dict, wall: float) -> None:
        """One forwarded message."""
        if mtype == "HEARTBEAT":
            self.last_rx = wall
            if self.autopilot is None:
                self.autopilot = int(m["autopilot"])
            self.custom_mode = int(m["custom_mode"])
            self.armed = bool(m["base_mode"] & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        elif mtype == "LOCAL_POSITION_NED" and not self.uses_odometry:
            p = self.frame.to_world(np.array([m["x"], m["y"], m["z"]]))
            v = ned_to_enu(np.array([m["vx"], m["vy"], m["vz"]]))
            if self.filter.pose(p, v):
                t = m["time_boot_ms"] / 1000.0
                self.clock.observe(wall, t)
                self.positions.append((t, p))
                self.last_rx = wall
        elif mtype == "ATTITUDE" and not self.uses_odometry:
            if self.filter.attitude(m["roll"], m["pitch"], m["yaw"]):
                q = quat_ned_to_enu(euler_to_quat(m["roll"], m["pitch"], m["yaw"]))
                self.attitudes.append((m["time_boot_ms"] / 1000.0, q))
        elif mtype == "DISTANCE_SENSOR":
            if m["orientation"] == mavlink.MAV_SENSOR_ROTATION_PITCH_270:
                self.ranges.append((m["time_boot_ms"] / 1000.0, int(m["current_distance"]),
                                    int(m["min_distance"]), int(m["max_distance"]),
                                    int(m.get("signal_quality", 0))))
        elif mtype == "COMMAND_ACK":
            self.acks.append(m)
        elif mtype == "STATUSTEXT" and m["severity"] <= mavlink.MAV_SEVERITY_WARNING:
            self.said = str(m["text"]).strip()  # PX4's "Arming denied: ..." says why
        elif mtype == "EXTENDED_SYS_STATE":
            self.landed_state = int(m["landed_state"])
        elif mtype == "ODOMETRY":
            self._odometry(m, wall)
        for buf in (self.positions, self.attitudes, self.ranges):
            if len(buf) > BUFFER_ROWS:
                del buf[:BUFFER_ROWS // 2]

    def _odometry(self, m: dict, wall: float) -> None:
        """ODOMETRY, when the vehicle sends it, replaces LOCAL_POSITION_NED and ATTITUDE as
        the pose (one message, one timestamp for position and attitude). Used only once its
        time_usec agrees with the boot-time stamps already seen (a vehicle stamping it with
        UNIX time would break the vehicle clock); otherwise ignored and counted."""
        pose = odometry_pose(m)
        if pose is None:
            self.filter.rejected["odometry"] += 1
            return
        t, p, v, q = pose
        p = p + self.frame.origin
        if not self.uses_odometry:
            if not self.positions or abs(t - self.positions[-1][0]) > ODOMETRY_MAX_SKEW_S:
                self.filter.rejected["odometry"] += 1
                return
            self.uses_odometry = True
        if self.filter.pose(p, v):
            self.clock.observe(wall, t)
            self.positions.append((t, p))
            self.attitudes.append((t, q))
            self.last_rx = wall

    @property
    def rejected(self) -> dict[str, int]:
        """Telemetry refused so far, by reason (pose, attitude, range_invalid, range_stuck,
        odometry)."""
        return dict(self.filter.rejected)

    def yaw(self) -> float:
        """The latest heading, ENU rad (0 before any attitude)."""
        return quat_to_euler(self.attitudes[-1][1])[2] if self.attitudes else 0.0

    def position_track(self) -> tuple[np.ndarray, np.ndarray]:
        """Every position kept: (vehicle s (k,), ENU m (k, 3))."""
        return (np.array([p[0] for p in self.positions]),
                np.array([p[1] for p in self.positions]).reshape(-1, 3))

    def ranges_in(self, t0: float, t1: float) -> list[tuple[float, float, bool]]:
        """[(vehicle s, range m, passed)] of every downward reading stamped in [t0, t1], in
        order, each checked once by the filter (passed: it is usable); those stamped up to
        t1 are dropped from the buffer (a reading belongs to one action at most)."""
        track = self.position_track()
        out = [(t, cur / 100.0, self.filter.range(cur, lo, hi, q, position_at(track, t)))
               for t, cur, lo, hi, q in self.ranges if t0 <= t <= t1]
        self.ranges = [r for r in self.ranges if r[0] > t1]
        return out

    def attitude_at(self, t: float) -> np.ndarray | None:
        """The attitude received nearest vehicle time t (quaternion FLU -> ENU), or None."""
        if not self.attitudes:
            return None
        att_t = np.array([a[0] for a in self.attitudes])
        return self.attitudes[int(np.argmin(np.abs(att_t - t)))][1]


def position_at(track: tuple[np.ndarray, np.ndarray], t: float) -> np.ndarray:
    """A position_track interpolated at vehicle time t, ENU m (3,)."""
    pos_t, pos_p = track
    return np.array([np.interp(t, pos_t, pos_p[:, k]) for k in range(3)])
