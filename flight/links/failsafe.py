"""A flown vehicle's failsafes: pure checks with small stateful wrappers, and the errors a
link raises to stop the mission.

- `Geofence`: the mapped area plus a margin, and an altitude band (world ENU, m). The
  MAVLink link checks *every* setpoint against it before sending (flight.links.mavlink)
  and refuses actions that would leave it.
- `TelemetryFilter`: rejects (and counts) NaN or out-of-range poses and rangefinder readings
  that are invalid, at the sensor's limits, flagged bad (signal_quality 1) or stuck.
- `Watchdog`: link loss, "no heartbeat or pose for `timeout` s" (the MAVLink worker keeps
  one for each).
- `FailsafeError` and its kinds: what stops a mission (flight.mission.loop).

Everything here is plain numpy; no I/O, no MAVLink. The mission's own time limit is
flight.mission.guard's.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field

import numpy as np


class FailsafeError(RuntimeError):
    """A failsafe fired; the vehicle has been told to hold (and, for link loss, land).

    flight.mission.loop.run_mission stops on one and returns a MissionResult whose status is
    the subclass's `status` and whose reason is the message; `bopomdp fly` then lands (unless
    the link-loss failsafe already did), writes the run folder and exits with status 3.
    samples: the readings of the action it cut short (a flight.links.protocol.RangeSamples),
    which the mission logs as that step's, or None when there were none to return.
    """

    status = "failsafe"
    samples = None


class GeofenceBreach(FailsafeError):
    """A commanded setpoint or action would leave the geofence; it was refused."""

    status = "geofence_breach"


class LinkLost(FailsafeError):
    """No heartbeat or pose for longer than the link-loss timeout (held, then landed)."""

    status = "link_lost"


class LowAltitude(FailsafeError):
    """The rangefinder read less than the minimum height above ground. The choice: the
    vehicle holds at once (no climb: the reading may be the fault) and the mission stops;
    the caller lands."""

    status = "low_altitude"


class ModeChanged(FailsafeError):
    """The vehicle left the mode the mission flies it in (OFFBOARD, GUIDED) during the
    mission: a pilot took over with the RC mode switch, or the autopilot's own failsafe
    did. The link stops its setpoints and commands nothing more, not even the hold and the
    landing the other failsafes end with: the vehicle is whoever took it's (a NAV_LAND
    would take it back from the pilot)."""

    status = "mode_changed"


@dataclass(frozen=True)
class FailsafeConfig:
    """Failsafe limits.

    fence_margin: the geofence is the mapped area grown by this, m (>= 0).
    fence_ceiling: highest allowed setpoint, world z m (> 0).
    fence_floor: lowest allowed setpoint, world z m.
    min_height_agl: minimum rangefinder height above ground in flight, m (>= 0; 0: off).
    low_readings: the minimum-height failsafe fires on this many usable readings in a row
        under min_height_agl (>= 1; `LowHeightWatch`).
    link_loss_s: no heartbeat or pose for this long = link lost: hold, s (> 0). It must
        exceed the vehicle's heartbeat period (1 s for PX4 and the sitl) by more than the
        scheduling jitter: at 1.0 s every heartbeat that came a few ms late was a link loss.
    link_loss_land_s: then land if still lost after this much more, s (>= 0).
    stuck_count: this many identical range readings in a row while the vehicle moved more
        than stuck_distance m are a stuck sensor (>= 2).
    """

    fence_margin: float = 1.0
    fence_ceiling: float = 20.0
    fence_floor: float = -1.0
    min_height_agl: float = 0.3
    low_readings: int = 2
    link_loss_s: float = 1.5
    link_loss_land_s: float = 2.0
    stuck_count: int = 8
    stuck_distance: float = 0.3

    def __post_init__(self) -> None:
        for name in ("fence_margin", "min_height_agl", "link_loss_land_s", "stuck_distance"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"failsafe {name} must be >= 0, got {v}")
        if not (math.isfinite(self.link_loss_s) and self.link_loss_s > 0):
            raise ValueError(f"failsafe link_loss_s must be > 0, got {self.link_loss_s}")
        if not self.fence_floor < self.fence_ceiling:
            raise ValueError("failsafe fence_floor must be below fence_ceiling")
        if int(self.stuck_count) != self.stuck_count or self.stuck_count < 2:
            raise ValueError(f"stuck_count must be an integer >= 2, got {self.stuck_count}")
        if int(self.low_readings) != self.low_readings or self.low_readings < 1:
            raise ValueError(f"low_readings must be an integer >= 1, got {self.low_readings}")


@dataclass
class LowHeightWatch:
    """The minimum-height failsafe's trigger, one per flight, for every link: it fires on
    `config.low_readings` usable readings in a row under `config.min_height_agl` (unusable
    ones, dropouts and readings at the sensor's limits, neither count nor break the run),
    and once only: the hold and landing after it must not be cut short by the same low
    readings. Two in a row by default: on one, a lone spike (dust, a rotor's wash, the
    twin's range-spikes fault) stopped 4 of the fault campaign's 6 spike runs 1.8-2.3 m up,
    while a true descent is caught one reading (50 ms at 20 Hz) later.

    last_t: the time of the last reading fed; a reading stamped at or before it is one
    already seen (the MAVLink link feeds its buffer again at every check)."""

    config: FailsafeConfig
    run: int = 0
    last_t: float = -math.inf
    fired: bool = False

    def feed(self, t: float, height: float, usable: bool) -> bool:
        """One reading (time s, range m, usable): whether the failsafe fires on it."""
        if self.fired or t <= self.last_t:
            return False
        self.last_t = t
        if not usable:
            return False
        self.run = self.run + 1 if height < self.config.min_height_agl else 0
        self.fired = self.run >= self.config.low_readings
        return self.fired

    def error(self, height: float) -> LowAltitude:
        """The LowAltitude a link raises when the reading of `height` m fired the watch."""
        return LowAltitude(f"rangefinder read {height:.2f} m, under the minimum "
                           f"{self.config.min_height_agl:g} m above ground")


@dataclass(frozen=True)
class Geofence:
    """An axis-aligned box, world ENU metres: x in [x0, x1], y in [y0, y1], z in [z0, z1]."""

    x0: float
    x1: float
    y0: float
    y1: float
    z0: float
    z1: float

    @classmethod
    def around(cls, bounds: tuple[float, float, float, float],
               config: FailsafeConfig) -> Geofence:
        """The area `bounds` (x0, x1, y0, y1, m) grown by config.fence_margin."""
        m = config.fence_margin
        x0, x1, y0, y1 = bounds
        return cls(x0 - m, x1 + m, y0 - m, y1 + m, config.fence_floor, config.fence_ceiling)

    def contains(self, p: np.ndarray) -> np.ndarray:
        """Whether points p (m, shape (3,) or (n, 3)) are inside; NaN is outside."""
        p = np.asarray(p, dtype=float)
        x, y, z = p[..., 0], p[..., 1], p[..., 2]
        return ((x >= self.x0) & (x <= self.x1) & (y >= self.y0) & (y <= self.y1)
                & (z >= self.z0) & (z <= self.z1))


# --- telemetry checks ----------------------------------------------------------------------
POSITION_LIMIT_M = 1.0e4  # |position| beyond 10 km of the origin is a corrupt estimate
VELOCITY_LIMIT_M_S = 100.0


def pose_ok(position: np.ndarray, velocity: np.ndarray | None = None) -> bool:
    """Finite position (m) within POSITION_LIMIT_M and velocity (m/s) within
    VELOCITY_LIMIT_M_S."""
    p = np.asarray(position, dtype=float)
    if not (np.all(np.isfinite(p)) and np.all(np.abs(p) < POSITION_LIMIT_M)):
        return False
    if velocity is not None:
        v = np.asarray(velocity, dtype=float)
        if not (np.all(np.isfinite(v)) and np.all(np.abs(v) < VELOCITY_LIMIT_M_S)):
            return False
    return True


def attitude_ok(roll: float, pitch: float, yaw: float) -> bool:
    """Finite Euler angles (rad) in their ranges (roll, yaw in [-pi, pi], pitch in
    [-pi/2, pi/2]), with 1e-3 rad slack for float rounding."""
    s = 1e-3
    return (all(math.isfinite(a) for a in (roll, pitch, yaw))
            and abs(roll) <= math.pi + s and abs(pitch) <= math.pi / 2 + s
            and abs(yaw) <= math.pi + s)


def range_ok(current_cm: int, min_cm: int, max_cm: int, signal_quality: int) -> bool:
    """A DISTANCE_SENSOR reading is usable: strictly inside (min, max) (readings *at* the
    limits are how sensors report "nothing") and not flagged invalid (signal_quality 1)."""
    return min_cm < current_cm < max_cm and signal_quality != 1 and min_cm < max_cm


@dataclass
class TelemetryFilter:
    """Stateful wrapper of the checks above, counting rejections by reason.

    rejected: Counter of reason -> count ("pose", "attitude", "range_invalid",
    "range_stuck").
    """

    config: FailsafeConfig = field(default_factory=FailsafeConfig)
    rejected: Counter = field(default_factory=Counter)
    _last_cm: int | None = None
    _repeat: int = 0
    _repeat_from: np.ndarray | None = None

    def pose(self, position: np.ndarray, velocity: np.ndarray | None = None) -> bool:
        ok = pose_ok(position, velocity)
        if not ok:
            self.rejected["pose"] += 1
        return ok

    def attitude(self, roll: float, pitch: float, yaw: float) -> bool:
        ok = attitude_ok(roll, pitch, yaw)
        if not ok:
            self.rejected["attitude"] += 1
        return ok

    def range(self, current_cm: int, min_cm: int, max_cm: int, signal_quality: int,
              position: np.ndarray | None = None) -> bool:
        """Check one reading; `position` (m, (3,)) is where the vehicle was, for the stuck
        detector (identical readings while the vehicle moved stuck_distance m)."""
        if not range_ok(current_cm, min_cm, max_cm, signal_quality):
            self.rejected["range_invalid"] += 1
            self._last_cm, self._repeat = None, 0
            return False
        if current_cm == self._last_cm:
            self._repeat += 1
        else:
            self._last_cm, self._repeat = current_cm, 1
            self._repeat_from = None if position is None else np.asarray(position, float)
        moved = (position is not None and self._repeat_from is not None
                 and float(np.linalg.norm(np.asarray(position)[:2] - self._repeat_from[:2]))
                 > self.config.stuck_distance)
        if self._repeat >= self.config.stuck_count and moved:
            self.rejected["range_stuck"] += 1
            return False
        return True


@dataclass
class Watchdog:
    """How long something fed at times `now` (the caller's clock, s) has been silent; never
    fed counts as not silent (a vehicle not heard yet is not a vehicle lost)."""

    last: float | None = None

    def feed(self, now: float) -> None:
        self.last = now

    def silent_for(self, now: float) -> float:
        return 0.0 if self.last is None else now - self.last
