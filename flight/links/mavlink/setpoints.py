"""Setpoint streams: what the worker sends the vehicle at the setpoint rate, as a pure
function of the stream and the time since it started.

A stream is one of `Hold` (a point), `GoTo` (a straight line at constant speed), `Spline`
(a planner action as vehicle.reference.SplineReference flies it) or `HoldHere` (hold wherever
the last setpoint sent was; the worker resolves it).

A spline does not stop at its end: the mission plans the next one meanwhile, and the twin
flies action after action without stopping (flight.links.twin), so the stream coasts on
along the end tangent at its cruise speed for `coast_s`, then brakes at `ramp_accel` to a
stop. The next spline starts from the speed the stream has when it begins (`speed_at`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from planner.actions import Action
from vehicle.frames import LocalFrame, enu_to_ned, yaw_enu_to_ned
from vehicle.reference import SplineReference

# type_mask: use position, velocity, acceleration and yaw; ignore the yaw rate; force off.
TYPE_MASK_PVA_YAW = mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE


@dataclass(frozen=True)
class Setpoint:
    """World ENU: position m, velocity m/s, acceleration m/s^2 (3,); yaw rad."""

    position: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    yaw: float


@dataclass(frozen=True)
class Hold:
    """Hold `position` (world m, (3,)) facing `yaw` (rad)."""

    position: np.ndarray
    yaw: float


@dataclass(frozen=True)
class HoldHere:
    """Hold the last setpoint sent; `fallback` (world m, (3,)) if none was."""

    fallback: np.ndarray


@dataclass(frozen=True)
class GoTo:
    """From `start` to `end` (world m, (3,)) in a straight line at `speed` m/s, facing yaw."""

    start: np.ndarray
    end: np.ndarray
    yaw: float
    speed: float


@dataclass(frozen=True)
class Spline:
    """A planner action at `altitude` (world z, m): SplineReference(action, altitude, speed,
    v0, ramp_accel); past its end it coasts for coast_s (vehicle s), then brakes."""

    action: Action
    altitude: float
    speed: float
    v0: float
    ramp_accel: float
    coast_s: float = 0.5
    reference: SplineReference = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "reference", SplineReference(
            self.action, self.altitude, self.speed, self.v0, self.ramp_accel))

    @cached_property
    def duration(self) -> float:
        """The reference's flight time, s."""
        return self.reference.duration

    @cached_property
    def stop_time(self) -> float:
        """When the stream has braked to a stop past its end, s after its start."""
        return self.duration + self.coast_s + self.speed / self.ramp_accel

    def speed_at(self, t: float) -> float:
        """The speed along the path t s after the start, m/s (0 once stopped)."""
        if t < self.duration:
            return float(self.reference.arc(np.array([max(t, 0.0)]))[1][0])
        braking = t - self.duration - self.coast_s
        return self.speed if braking <= 0 else max(self.speed - self.ramp_accel * braking, 0.0)

    def run_out(self, t: float) -> Setpoint:
        """The setpoint t >= duration s after the start: coasting, braking, then stopped."""
        coast_end = self.reference.sample(np.array([self.duration + self.coast_s]))
        if t <= self.duration + self.coast_s:
            ref = self.reference.sample(np.array([t]))
            return Setpoint(ref.position[0], ref.velocity[0], np.zeros(3), float(ref.yaw[0]))
        tangent = coast_end.velocity[0] / self.speed
        tb = min(t - self.duration - self.coast_s, self.speed / self.ramp_accel)
        travel = self.speed * tb - 0.5 * self.ramp_accel * tb * tb
        v = self.speed - self.ramp_accel * tb
        a = -self.ramp_accel * tangent if v > 0 else np.zeros(3)
        return Setpoint(coast_end.position[0] + tangent * travel, tangent * v, a,
                        float(coast_end.yaw[0]))


Stream = Hold | HoldHere | GoTo | Spline


def setpoint_at(stream: Hold | GoTo | Spline, t: float) -> tuple[Setpoint, bool]:
    """The setpoint of `stream` at t s (vehicle clock) since its start, and whether the
    stream is finished (a finished go-to or spline holds its end point)."""
    zero = np.zeros(3)
    if isinstance(stream, Hold):
        return Setpoint(np.asarray(stream.position, float), zero, zero, stream.yaw), True
    if isinstance(stream, GoTo):
        p0, p1 = np.asarray(stream.start, float), np.asarray(stream.end, float)
        d = p1 - p0
        dist = float(np.linalg.norm(d))
        if dist < 1e-9 or t * stream.speed >= dist:
            return Setpoint(p1, zero, zero, stream.yaw), True
        u = d / dist
        return Setpoint(p0 + u * stream.speed * t, u * stream.speed, zero, stream.yaw), False
    if isinstance(stream, Spline):
        if t >= stream.duration:
            return stream.run_out(t), True
        ref = stream.reference.sample(np.array([t]))
        return Setpoint(ref.position[0], ref.velocity[0], ref.acceleration[0],
                        float(ref.yaw[0])), False
    raise TypeError(f"not a setpoint stream: {stream!r}")


def setpoint_message_fields(sp: Setpoint, time_boot_ms: int, target_system: int,
                            target_component: int, frame: LocalFrame) -> dict:
    """SET_POSITION_TARGET_LOCAL_NED fields (the vehicle's local NED `frame`) of a world ENU
    setpoint."""
    p, v, a = frame.to_ned(sp.position), enu_to_ned(sp.velocity), enu_to_ned(sp.acceleration)
    return dict(time_boot_ms=int(time_boot_ms) & 0xFFFFFFFF, target_system=target_system,
                target_component=target_component,
                coordinate_frame=mavlink.MAV_FRAME_LOCAL_NED,
                type_mask=TYPE_MASK_PVA_YAW, x=float(p[0]), y=float(p[1]), z=float(p[2]),
                vx=float(v[0]), vy=float(v[1]), vz=float(v[2]), afx=float(a[0]),
                afy=float(a[1]), afz=float(a[2]), yaw=yaw_enu_to_ned(sp.yaw), yaw_rate=0.0)
