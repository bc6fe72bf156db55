"""`MavlinkLink`: a real vehicle (PX4 offboard or ArduPilot guided) behind `DroneLink`.

The one module (with the twin's endpoint, flight/sitl.py) where NED/FRD appear: every
conversion is here, each its own inverse, with round-trip tests (tests/test_mavlink_frames.py).

Processes: the connection is owned by a *worker process* (`_worker_main`) that reads all
telemetry, sends the GCS heartbeat at 1 Hz and streams SET_POSITION_TARGET_LOCAL_NED at
`setpoint_rate` Hz from the current stream spec (a spline flown with
twin.controller.SplineReference, a go-to line, or a hold), checking every setpoint against the
geofence. The mission's process (GIL-bound planner) only sends it specs and commands and reads
the telemetry it forwards, over two multiprocessing queues: a planner stall never stalls the
stream. The worker also runs the link-loss failsafe itself (hold, then land).

Clocks: the spline runs on the *vehicle's* clock (time_boot_ms of its telemetry, tracked by
`VehicleClock`), so a twin running N times faster than real time (`bopomdp sitl --speed N`)
gets velocities and feed-forward accelerations that agree with its own time. Timeouts are
wall-clock seconds.

Samples: one reading per sample point (8 per action by default): the accepted DISTANCE_SENSOR
reading nearest in vehicle time to the moment the reference passes the point, with the
estimated pose interpolated at that reading's time; ground = p_est + R_est (offset + r axis),
as TwinLink computes it.
"""

from __future__ import annotations

import hashlib
import math
import multiprocessing as mp
import os
import queue
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

import numpy as np  # noqa: E402

from flight.failsafe import (  # noqa: E402
    FailsafeConfig,
    Geofence,
    GeofenceBreach,
    LinkLost,
    LowAltitude,
    TelemetryFilter,
)
from flight.link import RangeSamples  # noqa: E402
from planner.actions import Action, Pose, arc_length  # noqa: E402

# --- frames: ENU/FLU (ours) <-> NED/FRD (MAVLink) ------------------------------------------
# World: x_ned = y_enu, y_ned = x_enu, z_ned = -z_enu. Body: FRD = FLU rotated pi about x.
_Q_ENU_NED = np.array([0.0, math.sqrt(0.5), math.sqrt(0.5), 0.0])  # pi about (1,1,0)/sqrt 2
_Q_FLU_FRD = np.array([0.0, 1.0, 0.0, 0.0])  # pi about x


def enu_to_ned(v: np.ndarray) -> np.ndarray:
    """A world vector (position m or velocity m/s, shape (..., 3)) from ENU to NED."""
    v = np.asarray(v, dtype=float)
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


def ned_to_enu(v: np.ndarray) -> np.ndarray:
    """A world vector (..., 3) from NED to ENU (the same swap: its own inverse)."""
    return enu_to_ned(v)


def _wrap(a: float) -> float:
    return float((a + math.pi) % (2 * math.pi) - math.pi)


def yaw_enu_to_ned(yaw: float) -> float:
    """Heading rad: ENU (from east, counter-clockwise) -> NED (from north, clockwise)."""
    return _wrap(math.pi / 2 - yaw)


def yaw_ned_to_enu(yaw: float) -> float:
    """Heading rad: NED -> ENU (the same map)."""
    return _wrap(math.pi / 2 - yaw)


def _qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def quat_enu_to_ned(q: np.ndarray) -> np.ndarray:
    """Attitude quaternion w-first: body FLU -> world ENU  to  body FRD -> world NED.

    q_ned = q_(ENU->NED) q_enu q_(FRD->FLU); both fixed rotations are by pi, so each is its
    own inverse up to sign and this map is its own inverse. Sign fixed to w >= 0.
    """
    out = _qmul(_qmul(_Q_ENU_NED, np.asarray(q, dtype=float)), _Q_FLU_FRD)
    return -out if out[0] < 0 else out


def quat_ned_to_enu(q: np.ndarray) -> np.ndarray:
    """Body FRD -> NED quaternion to body FLU -> ENU (w-first, w >= 0)."""
    return quat_enu_to_ned(q)


def euler_to_quat(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """ZYX (yaw-pitch-roll) Euler angles rad -> quaternion w-first (MAVLink ATTITUDE)."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return np.array([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy])


def quat_to_euler(q: np.ndarray) -> tuple[float, float, float]:
    """Quaternion w-first -> ZYX Euler (roll, pitch, yaw) rad."""
    w, x, y, z = (float(v) for v in q)
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def quat_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) of a unit quaternion w-first."""
    w, x, y, z = (float(v) for v in q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


# --- MAVLink constants (common.xml / PX4's px4_custom_mode.h) -------------------------------
MAV_FRAME_LOCAL_NED = 1
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12
MAV_TYPE_GCS = 6
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_SENSOR_ROTATION_PITCH_270 = 25
PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD, PX4_MAIN_POSCTL = 4, 6, 3
PX4_SUB_TAKEOFF, PX4_SUB_LOITER, PX4_SUB_LAND = 2, 3, 6
ARDUCOPTER_GUIDED = 4
# type_mask: use position, velocity, acceleration and yaw; ignore yaw rate (bit 11); force
# (bit 9) off.
TYPE_MASK_PVA_YAW = 0b0000_1000_0000_0000


MAV_FRAME_LOCAL_FRD, MAV_FRAME_BODY_FRD = 20, 12
ODOMETRY_MAX_SKEW_S = 1.0  # ODOMETRY time_usec must agree with time_boot_ms this well


def odometry_pose(m: dict) -> tuple[float, np.ndarray, np.ndarray, np.ndarray] | None:
    """(vehicle time s, position ENU m (3,), velocity ENU m/s (3,), attitude quaternion
    body FLU -> ENU w-first (4,)) of an ODOMETRY message's fields, or None if it is not a
    local-frame pose (frame_id LOCAL_NED or LOCAL_FRD) or its quaternion is not a unit one.
    Velocity is in child_frame_id's frame: BODY_FRD is rotated into NED by q."""
    if int(m["frame_id"]) not in (MAV_FRAME_LOCAL_NED, MAV_FRAME_LOCAL_FRD):
        return None
    q_ned = np.asarray(m["q"], dtype=float)
    n = float(np.linalg.norm(q_ned)) if np.all(np.isfinite(q_ned)) else math.nan
    if not abs(n - 1.0) < 1e-2:  # NaN fails too; 1e-2: float32 fields, rounding only
        return None
    q_ned = q_ned / n
    v = np.array([m["vx"], m["vy"], m["vz"]], dtype=float)
    if int(m["child_frame_id"]) == MAV_FRAME_BODY_FRD:
        v = quat_matrix(q_ned) @ v
    p = ned_to_enu(np.array([m["x"], m["y"], m["z"]], dtype=float))
    return m["time_usec"] / 1e6, p, ned_to_enu(v), quat_ned_to_enu(q_ned)


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4's custom_mode word: main mode in bits 16-23, sub mode in bits 24-31."""
    return (main << 16) | (sub << 24)


def px4_mode_of(custom_mode: int) -> tuple[int, int]:
    """(main, sub) of a PX4 custom_mode."""
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


# --- connection strings and signing ---------------------------------------------------------
class LinkError(OSError):
    """The vehicle cannot be reached or refused us (one-line message)."""


def parse_link_spec(spec: str) -> tuple[str, int | None]:
    """(pymavlink device string, baud or None) from a --link value: mavlink://HOST:PORT
    (UDP towards a vehicle listening on PORT, e.g. `bopomdp sitl`), udpin:HOST:PORT,
    udpout:HOST:PORT, tcp:HOST:PORT, or a serial DEVICE:BAUD such as /dev/ttyUSB0:57600."""
    def host_port(rest: str) -> str:
        host, sep, port = rest.rpartition(":")
        if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise ValueError(f"bad MAVLink address {spec!r}: expected HOST:PORT")
        return f"{host}:{port}"

    if spec.startswith("mavlink://"):
        return "udpout:" + host_port(spec[len("mavlink://"):]), None
    for scheme in ("udpin:", "udpout:", "tcp:"):
        if spec.startswith(scheme):
            return scheme + host_port(spec[len(scheme):]), None
    if spec.startswith("/dev/") or spec.upper().startswith("COM"):
        dev, sep, baud = spec.rpartition(":")
        if sep and baud.isdigit():
            return dev, int(baud)
        return spec, 57600
    raise ValueError(f"unknown link {spec!r}: use mavlink://HOST:PORT, udpin:HOST:PORT, "
                     f"udpout:HOST:PORT, tcp:HOST:PORT or /dev/DEVICE:BAUD")


def load_signing_key(path: str | Path) -> bytes:
    """The 32-byte MAVLink 2 secret key: a file of exactly 32 bytes is the key itself;
    otherwise its text (stripped) is a passphrase, hashed with SHA-256 (as MAVProxy does)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise LinkError(f"cannot read signing key {path}: {exc.strerror or exc}") from None
    if len(data) == 32:
        return data
    text = data.strip()
    if not text:
        raise ValueError(f"signing key {path} is empty")
    return hashlib.sha256(text).digest()


def open_connection(device: str, baud: int | None, source_system: int, source_component: int,
                    signing_key: bytes | None):
    """A pymavlink connection (MAVLink 2), signing set up when a key is given: outgoing frames
    signed, unsigned incoming frames refused (no allow-unsigned callback)."""
    from pymavlink import mavutil

    kwargs: dict[str, Any] = dict(source_system=source_system,
                                  source_component=source_component, autoreconnect=False)
    if baud is not None:
        kwargs["baud"] = baud
    if device.startswith("tcp:"):
        kwargs["retries"] = 0
    conn = mavutil.mavlink_connection(device, **kwargs)
    if signing_key is not None:
        conn.setup_signing(signing_key, sign_outgoing=True, allow_unsigned_callback=None)
    return conn


# --- the setpoint stream (pure: a spec and a time -> one setpoint) --------------------------
@dataclass(frozen=True)
class Setpoint:
    """World ENU: position m, velocity m/s, acceleration m/s^2 (3,); yaw rad."""

    position: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    yaw: float


def setpoint_at(spec: dict, t: float) -> tuple[Setpoint, bool]:
    """The setpoint of stream `spec` at t s (vehicle clock) since its start, and whether the
    stream is finished (a finished spline holds its end point).

    spec kinds: {"kind": "hold", "position", "yaw"}; {"kind": "goto", "start", "end", "yaw",
    "speed"} (a straight line at constant speed); {"kind": "spline", "action", "altitude",
    "speed", "v0", "ramp_accel"} (twin.controller.SplineReference).
    """
    zero = np.zeros(3)
    kind = spec["kind"]
    if kind == "hold":
        return Setpoint(np.asarray(spec["position"], float), zero, zero, spec["yaw"]), True
    if kind == "goto":
        p0, p1 = np.asarray(spec["start"], float), np.asarray(spec["end"], float)
        d = p1 - p0
        dist = float(np.linalg.norm(d))
        if dist < 1e-9 or t * spec["speed"] >= dist:
            return Setpoint(p1, zero, zero, spec["yaw"]), True
        u = d / dist
        return Setpoint(p0 + u * spec["speed"] * t, u * spec["speed"], zero, spec["yaw"]), False
    if kind == "spline":
        from twin.controller import SplineReference

        ref_gen = spec.get("_ref")
        if ref_gen is None:
            ref_gen = SplineReference(spec["action"], spec["altitude"], spec["speed"],
                                      spec["v0"], spec["ramp_accel"])
            spec["_ref"] = ref_gen
            spec["_duration"] = ref_gen.duration
        done = t >= spec["_duration"]
        ref = ref_gen.sample(np.array([min(t, spec["_duration"])]))
        if done:
            return Setpoint(ref.position[0], zero, zero, float(ref.yaw[0])), True
        return Setpoint(ref.position[0], ref.velocity[0], ref.acceleration[0],
                        float(ref.yaw[0])), False
    raise ValueError(f"unknown setpoint stream kind {kind!r}")


def setpoint_message_fields(sp: Setpoint, time_boot_ms: int, target_system: int,
                            target_component: int) -> dict:
    """SET_POSITION_TARGET_LOCAL_NED fields (NED) of an ENU setpoint."""
    p, v, a = enu_to_ned(sp.position), enu_to_ned(sp.velocity), enu_to_ned(sp.acceleration)
    return dict(time_boot_ms=int(time_boot_ms) & 0xFFFFFFFF, target_system=target_system,
                target_component=target_component, coordinate_frame=MAV_FRAME_LOCAL_NED,
                type_mask=TYPE_MASK_PVA_YAW, x=float(p[0]), y=float(p[1]), z=float(p[2]),
                vx=float(v[0]), vy=float(v[1]), vz=float(v[2]), afx=float(a[0]),
                afy=float(a[1]), afz=float(a[2]), yaw=yaw_enu_to_ned(sp.yaw), yaw_rate=0.0)


class VehicleClock:
    """The vehicle's clock (s) from its telemetry stamps: the latest stamp moved on by the
    wall time since, at the measured rate of vehicle seconds per wall second (a twin at
    --speed N ticks N times faster)."""

    def __init__(self, window_s: float = 3.0) -> None:
        self.window_s = window_s
        self._pairs: list[tuple[float, float]] = []

    def observe(self, wall: float, vehicle_s: float) -> None:
        if self._pairs and vehicle_s < self._pairs[-1][1] - 1.0:
            self._pairs.clear()  # the vehicle rebooted
        self._pairs.append((wall, vehicle_s))
        while len(self._pairs) > 2 and wall - self._pairs[0][0] > self.window_s:
            self._pairs.pop(0)

    @property
    def rate(self) -> float:
        if len(self._pairs) < 2:
            return 1.0
        (w0, v0), (w1, v1) = self._pairs[0], self._pairs[-1]
        if w1 - w0 < 0.2:
            return 1.0
        return float(min(max((v1 - v0) / (w1 - w0), 0.01), 1000.0))

    def now(self, wall: float) -> float | None:
        if not self._pairs:
            return None
        w, v = self._pairs[-1]
        return v + self.rate * (wall - w)


# --- the worker process -------------------------------------------------------------------
FORWARDED = frozenset({"HEARTBEAT", "LOCAL_POSITION_NED", "ATTITUDE", "DISTANCE_SENSOR",
                       "COMMAND_ACK", "SYS_STATUS", "STATUSTEXT", "ODOMETRY"})


def _worker_main(device: str, baud: int | None, signing_key: bytes | None, fence: Geofence,
                 rate_hz: float, link_loss_s: float, link_loss_land_s: float,
                 inbox: mp.Queue, outbox: mp.Queue) -> None:
    """The worker process: owns the connection; see the module docstring."""
    try:
        conn = open_connection(device, baud, 255, 190, signing_key)
    except Exception as exc:  # socket errors, bad device: reported as one line
        outbox.put(("error", f"cannot open {device}: {exc}"))
        return
    clock = VehicleClock()
    period = 1.0 / rate_hz
    spec: dict | None = None
    t0_vehicle = 0.0
    target = (1, 1)
    last_good: Setpoint | None = None
    # Link loss = no HEARTBEAT *or* no (finite) LOCAL_POSITION_NED for link_loss_s: a
    # vehicle whose heartbeat stopped is not trusted, one without a pose cannot be flown.
    last_hb: float | None = None
    last_pose: float | None = None
    lost_since: float | None = None
    landed_fs = False  # the link-loss landing was commanded: no more offboard streams
    landing_sent = 0.0
    next_sp = next_hb = time.monotonic()
    sent = refused = 0
    gaps_max = 0.0
    last_sent: float | None = None
    mav = conn.mav
    try:
        while True:
            now = time.monotonic()
            # 1. telemetry in (bounded so sending is never starved)
            for _ in range(500):
                try:
                    msg = conn.recv_match(blocking=False)
                except Exception:  # a corrupt frame pymavlink could not turn into BAD_DATA
                    continue
                if msg is None:
                    break
                mtype = msg.get_type()
                if mtype not in FORWARDED:
                    continue
                if mtype == "HEARTBEAT":
                    if msg.type == MAV_TYPE_GCS:
                        continue
                    target = (msg.get_srcSystem(), msg.get_srcComponent())
                    last_hb = now
                elif mtype in ("LOCAL_POSITION_NED", "ATTITUDE", "ODOMETRY"):
                    if mtype != "ATTITUDE" and all(math.isfinite(v) for v in (msg.x, msg.y,
                                                                            msg.z)):
                        last_pose = now
                    if mtype != "ODOMETRY":  # its time base is checked by the link
                        clock.observe(now, msg.time_boot_ms / 1000.0)
                fields_ = msg.to_dict()
                fields_["_src"] = (msg.get_srcSystem(), msg.get_srcComponent())
                outbox.put(("msg", mtype, fields_, now))
            # 2. commands from the mission
            while True:
                try:
                    item = inbox.get_nowait()
                except queue.Empty:
                    break
                op = item[0]
                if op == "close":
                    outbox.put(("stats", dict(sent=sent, refused=refused, max_gap_s=gaps_max)))
                    return
                if op == "send":
                    _, name, kwargs = item
                    kwargs = dict(kwargs)
                    kwargs.setdefault("target_system", target[0])
                    kwargs.setdefault("target_component", target[1])
                    getattr(mav, name + "_send")(**kwargs)
                elif op == "stream":
                    if lost_since is not None or landed_fs:
                        # Link lost: keep holding (or landing); the mission is told to wait.
                        outbox.put(("stream_started", clock.now(now) or 0.0, item[1].get("id")))
                        outbox.put(("event", "stream_refused_link_lost", now))
                        continue
                    spec = dict(item[1])
                    if spec["kind"] == "hold_here":
                        p = last_good.position if last_good is not None else spec["fallback"]
                        spec = {"kind": "hold", "position": np.array(p, float),
                                "yaw": last_good.yaw if last_good is not None else 0.0}
                    t0_vehicle = clock.now(now) or 0.0
                    outbox.put(("stream_started", t0_vehicle, item[1].get("id")))
                elif op == "stop_stream":
                    spec = None
            # 3. link-loss failsafe: hold, then land (the worker's own; the mission is told)
            stale = [now - t for t in (last_hb, last_pose) if t is not None]
            silent = max(stale) if stale else 0.0
            if silent > link_loss_s and not (landed_fs and lost_since is None):
                if lost_since is None:
                    lost_since = now
                    # Hold only a running stream: after stop_stream (landing) none restarts.
                    if spec is not None and last_good is not None:
                        spec = {"kind": "hold", "position": last_good.position,
                                "yaw": last_good.yaw}
                    outbox.put(("event", "link_lost_hold", now))
                if now - lost_since > link_loss_land_s and now - landing_sent > 1.0:
                    mav.command_long_send(target[0], target[1], 21, 0, 0, 0, 0, 0, 0, 0, 0)
                    landing_sent = now
                    outbox.put(("event", "link_lost_land", now))
                    spec = None  # a landing vehicle gets no more offboard setpoints
                    landed_fs = True
            elif lost_since is not None and silent <= link_loss_s:
                lost_since = None  # back in time: keep holding; the mission goes on
                outbox.put(("event", "link_recovered", now))
            # 4. the setpoint stream
            if spec is not None and now >= next_sp:
                vnow = clock.now(now)
                t = 0.0 if vnow is None else vnow - t0_vehicle
                sp, _ = setpoint_at(spec, max(t, 0.0))
                if not bool(fence.contains(sp.position)):
                    refused += 1
                    if refused == 1 or refused % 50 == 0:
                        outbox.put(("event", "fence_refused", sp.position.tolist()))
                    hold = (last_good.position if last_good is not None else None)
                    spec = ({"kind": "hold", "position": hold, "yaw": last_good.yaw}
                            if hold is not None else None)
                    sp = last_good
                if sp is not None:
                    boot_ms = int(1000 * (vnow if vnow is not None else 0.0))
                    mav.set_position_target_local_ned_send(
                        **setpoint_message_fields(sp, boot_ms, *target))
                    sent += 1
                    if last_sent is not None:
                        gaps_max = max(gaps_max, now - last_sent)
                    last_sent = now
                    last_good = sp
                next_sp = max(next_sp + period, now)
            if now >= next_hb:
                mav.heartbeat_send(MAV_TYPE_GCS, 8, 0, 0, 0)  # MAV_AUTOPILOT_INVALID
                next_hb = now + 1.0
            wait = min(next_sp, next_hb) - time.monotonic()
            if wait > 0:
                time.sleep(min(wait, 0.005))
    finally:
        conn.close()


# --- the link ----------------------------------------------------------------------------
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
    max_reading_gap: a sample point with no accepted reading within this much vehicle time is
        invalid, s.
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
    failsafe: FailsafeConfig = field(default_factory=FailsafeConfig)

    def __post_init__(self) -> None:
        for name in ("link_timeout", "speed", "max_lateral_accel", "ramp_accel",
                     "arrive_tolerance", "max_reading_gap"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"mavlink {name} must be > 0, got {v}")
        if not self.setpoint_rate >= 20:
            raise ValueError(f"setpoint_rate must be >= 20 Hz, got {self.setpoint_rate}")


class MavlinkLink:
    """A MAVLink vehicle as a `DroneLink`. See the module docstring.

    spec: --link value. bounds: the mapped area (x0, x1, y0, y1) m, for the geofence.
    signing_key: 32-byte key or None. Attributes: autopilot (MAV_AUTOPILOT_*), telemetry
    (TelemetryFilter with rejection counts), events (worker events seen), stats (worker's
    setpoint count and largest gap, after close()).
    """

    def __init__(self, spec: str, bounds: tuple[float, float, float, float],
                 config: MavlinkConfig | None = None, signing_key: bytes | None = None) -> None:
        self.config = config if config is not None else MavlinkConfig()
        self.spec = spec
        device, baud = parse_link_spec(spec)
        self.fence = Geofence.around(bounds, self.config.failsafe)
        self.telemetry = TelemetryFilter(self.config.failsafe)
        self.events: list[tuple] = []
        self.link_state = "ok"  # "ok", "hold" (link lost, holding) or "landed"
        self.uses_odometry = False  # ODOMETRY seen and consistent: it is the pose
        self.stats: dict = {}
        self.altitude = 0.0
        self.armed = False
        self.autopilot: int | None = None
        self._pos: list[tuple[float, np.ndarray]] = []  # (vehicle s, ENU m)
        self._att: list[tuple[float, np.ndarray]] = []  # (vehicle s, quat FLU->ENU)
        self._ranges: list[tuple[float, int, int, int, int]] = []
        self._acks: list[dict] = []
        self._t_mission: float | None = None
        self._low_fired = False  # the minimum-height failsafe fired (_check_height)
        self._clock = VehicleClock()
        self._stream_id = 0
        self._started_ack: dict[int, float] = {}
        self._last_rx = time.monotonic()
        self.wall_time = 0.0
        ctx = mp.get_context("spawn")
        self._inbox, self._outbox = ctx.Queue(), ctx.Queue()
        c = self.config
        self._proc = ctx.Process(target=_worker_main, daemon=True, name="mavlink-setpoints",
                                 args=(device, baud, signing_key, self.fence, c.setpoint_rate,
                                       c.failsafe.link_loss_s, c.failsafe.link_loss_land_s,
                                       self._inbox, self._outbox))
        self._proc.start()
        try:
            self._wait(lambda: self.autopilot is not None, c.link_timeout,
                       f"no heartbeat from {spec} within {c.link_timeout:g} s")
        except BaseException:
            self.close()
            raise

    # --- telemetry --------------------------------------------------------------------------
    def _drain(self, timeout: float = 0.0) -> None:
        deadline = time.monotonic() + timeout
        while True:
            try:
                item = self._outbox.get(timeout=max(0.0, deadline - time.monotonic())
                                        ) if timeout > 0 else self._outbox.get_nowait()
            except queue.Empty:
                return
            self._handle(item)
            timeout = 0.0

    def _handle(self, item: tuple) -> None:
        kind = item[0]
        if kind == "error":
            raise LinkError(item[1])
        if kind == "stats":
            self.stats = item[1]
            return
        if kind == "stream_started":
            self._started_ack[item[2]] = item[1]
            return
        if kind == "event":
            self.events.append(item[1:])
            # The worker's link-loss failsafe: "ok" -> "hold" -> ("ok" again or) "landed".
            state = {"link_lost_hold": "hold", "link_recovered": "ok",
                     "link_lost_land": "landed"}.get(item[1])
            if state is not None and self.link_state != "landed":
                self.link_state = state
            return
        _, mtype, m, wall = item
        if mtype == "HEARTBEAT":
            self._last_rx = wall
            if self.autopilot is None:
                self.autopilot = int(m["autopilot"])
            self.armed = bool(m["base_mode"] & MAV_MODE_FLAG_SAFETY_ARMED)
        elif mtype == "LOCAL_POSITION_NED" and not self.uses_odometry:
            p = ned_to_enu(np.array([m["x"], m["y"], m["z"]]))
            v = ned_to_enu(np.array([m["vx"], m["vy"], m["vz"]]))
            if self.telemetry.pose(p, v):
                t = m["time_boot_ms"] / 1000.0
                self._clock.observe(wall, t)
                self._pos.append((t, p))
                self._last_rx = wall
        elif mtype == "ATTITUDE" and not self.uses_odometry:
            if self.telemetry.attitude(m["roll"], m["pitch"], m["yaw"]):
                q = quat_ned_to_enu(euler_to_quat(m["roll"], m["pitch"], m["yaw"]))
                self._att.append((m["time_boot_ms"] / 1000.0, q))
        elif mtype == "DISTANCE_SENSOR":
            if m["orientation"] == MAV_SENSOR_ROTATION_PITCH_270:
                self._ranges.append((m["time_boot_ms"] / 1000.0, int(m["current_distance"]),
                                     int(m["min_distance"]), int(m["max_distance"]),
                                     int(m.get("signal_quality", 0))))
        elif mtype == "COMMAND_ACK":
            self._acks.append(m)
        elif mtype == "ODOMETRY":
            self._odometry(m, wall)
        for buf in (self._pos, self._att, self._ranges):
            if len(buf) > 20000:
                del buf[:10000]

    def _odometry(self, m: dict, wall: float) -> None:
        """ODOMETRY, when the vehicle sends it, replaces LOCAL_POSITION_NED and ATTITUDE as
        the pose (one message, one timestamp for position and attitude). Used only once its
        time_usec agrees with the boot-time stamps already seen (a vehicle stamping it with
        UNIX time would break the vehicle clock); otherwise ignored and counted."""
        pose = odometry_pose(m)
        if pose is None:
            self.telemetry.rejected["odometry"] += 1
            return
        t, p, v, q = pose
        if not self.uses_odometry:
            if not self._pos or abs(t - self._pos[-1][0]) > ODOMETRY_MAX_SKEW_S:
                self.telemetry.rejected["odometry"] += 1
                return
            self.uses_odometry = True
        if self.telemetry.pose(p, v):
            self._clock.observe(wall, t)
            self._pos.append((t, p))
            self._att.append((t, q))
            self._last_rx = wall

    def _wait(self, cond, timeout: float, message: str) -> None:
        deadline = time.monotonic() + timeout
        while not cond():
            left = deadline - time.monotonic()
            if left <= 0:
                raise LinkError(message)
            if not self._proc.is_alive() and self._outbox.empty():
                raise LinkError(f"the MAVLink worker for {self.spec} exited")
            self._drain(min(left, 0.05))
            self._check_events()

    def _check_events(self) -> None:
        if self.link_state == "landed":
            raise LinkLost(f"link to {self.spec} lost (no heartbeat or pose) for over "
                           f"{self.config.failsafe.link_loss_s:g} s: held, then landed")

    def _latest_pose(self) -> tuple[float, np.ndarray]:
        self._drain()
        if not self._pos:
            raise LinkError(f"no LOCAL_POSITION_NED from {self.spec}")
        return self._pos[-1]

    def _yaw(self) -> float:
        if not self._att:
            return 0.0
        q = self._att[-1][1]
        return quat_to_euler(q)[2]

    # --- commands ---------------------------------------------------------------------------
    def _command(self, command: int, *params: float, accept_in_progress: bool = False) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        c = self.config
        for attempt in range(3):
            self._acks.clear()
            self._inbox.put(("send", "command_long", dict(command=command, confirmation=attempt,
                                                          param1=p[0], param2=p[1], param3=p[2],
                                                          param4=p[3], param5=p[4], param6=p[5],
                                                          param7=p[6])))
            try:
                self._wait(lambda: any(a["command"] == command for a in self._acks),
                           c.link_timeout / 3, "")
            except LinkError:
                continue
            ack = next(a for a in self._acks if a["command"] == command)
            if ack["result"] == 0 or (accept_in_progress and ack["result"] == 5):
                return
            raise LinkError(f"vehicle refused command {command} (MAV_RESULT {ack['result']})")
        raise LinkError(f"no COMMAND_ACK for command {command} from {self.spec} within "
                        f"{c.link_timeout:g} s")

    def _stream(self, spec: dict) -> float:
        """Send a stream spec; returns its start on the vehicle clock (s)."""
        self._stream_id += 1
        spec = dict(spec, id=self._stream_id)
        self._inbox.put(("stream", spec))
        sid = self._stream_id
        self._wait(lambda: sid in self._started_ack, self.config.link_timeout,
                   "the setpoint worker did not answer")
        return self._started_ack.pop(sid)

    def _vehicle_now(self) -> float:
        now = self._clock.now(time.monotonic())
        return 0.0 if now is None else now

    def _wait_vehicle_time(self, t_end: float) -> None:
        """Wait until the vehicle's telemetry reaches t_end (vehicle s), checking the
        failsafes (link loss, minimum height)."""
        c = self.config
        while True:
            self._drain(0.02)
            self._check_events()
            # While the worker holds for link loss, the mission waits here (no new action)
            # until the link comes back or the worker lands (LinkLost above).
            if self._pos and self._pos[-1][0] >= t_end and self.link_state == "ok":
                return
            if time.monotonic() - self._last_rx > c.failsafe.link_loss_s:
                # Nothing at all arrives: the worker holds and lands on its own; wait for it
                # to say so, or for the vehicle to be heard again.
                self._wait(lambda: self.link_state == "landed"
                           or time.monotonic() - self._last_rx <= c.failsafe.link_loss_s,
                           c.failsafe.link_loss_s + c.failsafe.link_loss_land_s + 2.0,
                           f"link to {self.spec} lost")
                continue
            self._check_height()

    def _check_height(self) -> None:
        """LowAltitude when the latest reading is valid and under failsafe.min_height_agl;
        once only: the mission stops on it, and the hold() that follows must not be cut
        short by the same low readings (it was, to one setpoint, before the CLI lands)."""
        if not self._ranges or self._low_fired:
            return
        t, cur, lo, hi, q = self._ranges[-1]
        h = cur / 100.0
        if (self._t_mission is not None and t > self._t_mission and lo < cur < hi and q != 1
                and h < self.config.failsafe.min_height_agl):
            self._low_fired = True
            self._stream({"kind": "hold_here", "fallback": self._pos[-1][1]})
            raise LowAltitude(f"rangefinder read {h:.2f} m, under the minimum "
                              f"{self.config.failsafe.min_height_agl:g} m above ground")

    # --- DroneLink ---------------------------------------------------------------------------
    def start(self, pose: Pose, altitude: float) -> None:
        """Arm, take off to `altitude` (world z m), enter OFFBOARD (PX4) or GUIDED
        (ArduPilot), fly to the start pose and hover there."""
        wall0 = time.perf_counter()
        c = self.config
        self.altitude = float(altitude)
        target = np.array([pose.x, pose.y, self.altitude])
        if not bool(self.fence.contains(target)):
            raise GeofenceBreach(f"start {target.tolist()} is outside the geofence")
        self._wait(lambda: bool(self._pos), c.link_timeout,
                   f"no LOCAL_POSITION_NED from {self.spec} within {c.link_timeout:g} s")
        px4 = self.autopilot != MAV_AUTOPILOT_ARDUPILOTMEGA
        if not px4:
            self._command(176, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, ARDUCOPTER_GUIDED)
        self._command(400, 1.0)  # MAV_CMD_COMPONENT_ARM_DISARM
        self._command(22, 0, 0, 0, math.nan, math.nan, math.nan, self.altitude,
                      accept_in_progress=True)  # MAV_CMD_NAV_TAKEOFF
        self._wait(lambda: self._pos and self._pos[-1][1][2] > self.altitude - 0.2,
                   c.link_timeout * 3, f"{self.spec} did not reach {self.altitude} m")
        here = self._latest_pose()[1]
        here = np.array([here[0], here[1], self.altitude])
        # PX4 accepts OFFBOARD only once setpoints stream: start them, then switch.
        self._stream({"kind": "hold", "position": here, "yaw": self._yaw()})
        time.sleep(0.3)
        if px4:
            self._command(176, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PX4_MAIN_OFFBOARD)
        self._stream({"kind": "goto", "start": here, "end": target, "yaw": pose.heading,
                      "speed": c.speed})
        self._wait(lambda: float(np.linalg.norm(self._pos[-1][1] - target)) < c.arrive_tolerance,
                   c.link_timeout + float(np.linalg.norm(target - here)) / c.speed * 3,
                   f"{self.spec} did not reach the start pose")
        self._t_mission = self._vehicle_now()
        self._wait_vehicle_time(self._t_mission + c.hold_time)
        self.wall_time += time.perf_counter() - wall0

    def pose(self) -> Pose:
        """The vehicle's estimate: LOCAL_POSITION_NED and ATTITUDE's yaw, in ENU."""
        _, p = self._latest_pose()
        return Pose(float(p[0]), float(p[1]), self._yaw())

    def fly(self, action: Action) -> RangeSamples:
        """Stream the action's reference from the worker and return one reading per sample
        point (module docstring). GeofenceBreach (nothing sent) if any of it leaves the
        fence."""
        wall0 = time.perf_counter()
        c = self.config
        dense = action.position(np.linspace(0.0, 1.0, 101))
        pts = np.column_stack([dense, np.full(len(dense), self.altitude)])
        if not np.all(self.fence.contains(pts)):
            self._stream({"kind": "hold_here", "fallback": self._latest_pose()[1]})
            raise GeofenceBreach(f"action {action.name!r} leaves the geofence; refused")
        from twin.controller import cornering_speed  # pure numpy: no mujoco in this process

        speed = cornering_speed(action, c.speed, c.max_lateral_accel)
        from twin.controller import SplineReference

        ref_gen = SplineReference(action, self.altitude, speed, 0.0, c.ramp_accel)
        t0 = self._stream({"kind": "spline", "action": action, "altitude": self.altitude,
                           "speed": speed, "v0": 0.0, "ramp_accel": c.ramp_accel})
        total = arc_length(action.beta)
        s = np.array([arc_length(action.beta, float(u)) for u in action.sample_u])
        t_samples = t0 + ref_gen.time_at(s * action.length / total)
        t_end = t0 + ref_gen.duration
        self._wait_vehicle_time(t_end + c.max_reading_gap)
        out = self._samples(t_samples)
        out.info.update(duration=float(t_end - t0), speed=speed,
                        sim_time=float(self._pos[-1][0]),
                        rejected=dict(self.telemetry.rejected))
        self.wall_time += time.perf_counter() - wall0
        return out

    def _samples(self, t_samples: np.ndarray) -> RangeSamples:
        c = self.config
        n = len(t_samples)
        pos_t = np.array([p[0] for p in self._pos])
        pos_p = np.array([p[1] for p in self._pos])
        att_t = np.array([a[0] for a in self._att]) if self._att else np.zeros(0)
        # Accepted readings in the window (the filter sees each reading once, in order).
        lo_t, hi_t = t_samples[0] - 1.0, t_samples[-1] + 1.0
        readings = []
        for t, cur, lo, hi, q in self._ranges:
            if lo_t <= t <= hi_t:
                p = np.array([np.interp(t, pos_t, pos_p[:, k]) for k in range(3)])
                if self.telemetry.range(cur, lo, hi, q, p):
                    readings.append((t, cur / 100.0))
        self._ranges = [r for r in self._ranges if r[0] > hi_t]
        xy = np.full((n, 2), np.nan)
        z = np.full(n, np.nan)
        rng = np.full(n, np.nan)
        valid = np.zeros(n, dtype=bool)
        t_out = t_samples - (self._t_mission or 0.0)
        r_t = np.array([r[0] for r in readings])
        offset, axis = np.array(c.sensor_offset), np.array(c.sensor_axis)
        for i, ts in enumerate(t_samples):
            p_est = np.array([np.interp(ts, pos_t, pos_p[:, k]) for k in range(3)])
            xy[i] = p_est[:2]
            if not len(r_t):
                continue
            j = int(np.argmin(np.abs(r_t - ts)))
            if abs(r_t[j] - ts) > c.max_reading_gap or not len(att_t):
                continue
            tr, r = readings[j]
            p_est = np.array([np.interp(tr, pos_t, pos_p[:, k]) for k in range(3)])
            q = self._att[int(np.argmin(np.abs(att_t - tr)))][1]
            # Ground point = p_est + R_est (site offset + range * sensor axis), as TwinLink.
            ground = p_est + quat_matrix(q) @ (offset + r * axis)
            xy[i], z[i], rng[i], valid[i] = ground[:2], ground[2], r, True
            t_out[i] = tr - (self._t_mission or 0.0)
        return RangeSamples(xy=xy, z=z, valid=valid, t=t_out, range_m=rng,
                            info={"readings": len(readings)})

    def hold(self) -> None:
        """Hover at the current estimate (mapping altitude) for hold_time vehicle seconds.
        Nothing after a link-loss landing (a landing vehicle gets no setpoints)."""
        if self._t_mission is None or self.link_state == "landed":
            return
        p = self._latest_pose()[1].copy()
        p[2] = self.altitude
        t0 = self._stream({"kind": "hold_here", "fallback": p})
        self._wait_vehicle_time(t0 + self.config.hold_time)

    def land(self) -> None:
        """MAV_CMD_NAV_LAND; wait until the vehicle reports itself disarmed. After a
        link-loss landing the worker has already sent (and repeats) NAV_LAND: return."""
        self._inbox.put(("stop_stream",))
        if self.link_state == "landed":
            return
        self._command(21, accept_in_progress=True)
        self._wait(lambda: not self.armed, self.config.link_timeout * 6,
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
