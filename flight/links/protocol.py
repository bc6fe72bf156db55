"""The DroneLink protocol: what the mission loop needs from any vehicle.

Three links implement it: `kinematic.KinematicLink` (the paper's ideal point robot),
`twin.TwinLink` (the MuJoCo twin) and `mavlink.link.MavlinkLink` (a real vehicle). The mission
never sees ground truth through it: only the vehicle's own pose estimate and the ground
points its rangefinder implies. What a link knows besides (the flight's timing, its pose
trace, and for the twin the truth) comes as a typed `FlightInfo`, for the logs, the viewer
and the tests only.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from planner.actions import Action, Pose


class LinkError(ValueError):
    """A link that cannot fly as asked: a vehicle that cannot be reached or refused a
    command, an altitude at or below the ground, a bad address (one line, reported by the
    command as bad input)."""


class StalePlan(Exception):
    """fly(action) flew nothing: the vehicle is no longer where the action was planned from.
    A real vehicle flies on while the mission plans, along the previous action's stream (a
    straight coast, then braking); a plan that comes late would start where the vehicle
    was, not where it is. The vehicle holds where it stopped; plan again from pose(). A
    plan made at rest is never stale, so a link raises it at most once in a row."""


@dataclass(frozen=True)
class PoseTrace:
    """The vehicle's pose through one action, for the viewer.

    t: the link's clock, s (k,). est_position: estimated position, world m (k, 3).
    est_quat: estimated attitude body -> world, w-first (k, 4). true_position, true_quat:
    the same from the ground truth when the link knows it (the twin), else None.
    """

    t: np.ndarray
    est_position: np.ndarray
    est_quat: np.ndarray
    true_position: np.ndarray | None = None
    true_quat: np.ndarray | None = None


@dataclass(frozen=True)
class TwinTruth:
    """Ground truth of one action flown by the twin: for metrics, tests and the viewer, never
    for the mission.

    position: the true vehicle position at each reading, world m (n, 3). ground: the true hit
    of each reading's axis ray, m (n, 3), NaN on a miss. sensor_origin, sensor_axis: the
    sensor's true position (m) and unit axis in the world at each reading, (n, 3).
    tracking_rms_m, tracking_max_m: RMS and largest distance of the true position from the
    reference over the action. estimate_error_end_m: |estimate - truth| at the end.
    """

    position: np.ndarray
    ground: np.ndarray
    sensor_origin: np.ndarray
    sensor_axis: np.ndarray
    tracking_rms_m: float
    tracking_max_m: float
    estimate_error_end_m: float


@dataclass(frozen=True)
class FlightInfo:
    """How one action was flown, beside its readings (never for the planner).

    clock_s: the link's clock at the end of the action: sim seconds for the twin, the
        vehicle's boot clock for MAVLink, mission seconds for the kinematic robot.
    duration_s: the action's flight time on that clock. speed_m_s: the speed it was flown at.
    estimated_position: the estimated position at each reading, world m (n, 3), or None.
    position_std_m: the square root of the largest eigenvalue of the position covariance at
        each reading, m (n,), or None when the link has no covariance (the defence then
        trusts the pose).
    ray_origins: the estimated sensor position of each reading, m (n, 3), where the viewer
        draws the rays from; None: straight down from the mapping altitude.
    trace: the pose through the action, or None. truth: the twin's ground truth, or None.
    readings: accepted rangefinder readings received over the action (MAVLink), or None.
    window_s: the vehicle-clock interval (start, end), s, whose DISTANCE_SENSOR readings the
        action took (MAVLink: its stream's start to its reference's end), or None.
    """

    clock_s: float | None = None
    duration_s: float | None = None
    speed_m_s: float | None = None
    estimated_position: np.ndarray | None = None
    position_std_m: np.ndarray | None = None
    ray_origins: np.ndarray | None = None
    trace: PoseTrace | None = None
    truth: TwinTruth | None = None
    readings: int | None = None
    window_s: tuple[float, float] | None = None


@dataclass(frozen=True)
class RangeSamples:
    """What one flown action observed.

    xy: ground points hit by the rangefinder, world ENU metres, from the *estimated* pose,
        shape (n, 2).
    z: ground height at those points, metres (estimated altitude minus the measured range
        projected on the vertical), shape (n,).
    valid: whether each reading passed the sensor's own checks (range limits, dropouts),
        shape (n,); invalid rows keep NaN in z.
    t: time of each reading, seconds since the mission started, shape (n,).
    range_m: the raw range readings, metres, shape (n,) (NaN where the sensor gave none).
    info: how the action was flown (FlightInfo).
    """

    xy: np.ndarray
    z: np.ndarray
    valid: np.ndarray
    t: np.ndarray
    range_m: np.ndarray
    info: FlightInfo = field(default_factory=FlightInfo)

    def __post_init__(self) -> None:
        n = len(self.z)
        lengths = {len(self.valid), len(self.t), len(self.range_m)}
        if self.xy.shape != (n, 2) or lengths != {n}:
            raise ValueError("RangeSamples arrays disagree in length")

    @property
    def good(self) -> tuple[np.ndarray, np.ndarray]:
        """The valid, finite observations: (xy (k, 2), z (k,))."""
        ok = self.valid & np.isfinite(self.z) & np.all(np.isfinite(self.xy), axis=1)
        return self.xy[ok], self.z[ok]


def ground_points(position: np.ndarray, rotation: np.ndarray, offset_body: np.ndarray,
                  axis_body: np.ndarray, range_m: np.ndarray) -> np.ndarray:
    """Where each range reading hit the ground: p + R (offset + r axis), world m (n, 3).

    position: the vehicle's estimated position at each reading, world m (n, 3). rotation: its
    estimated attitude, body -> world (n, 3, 3). offset_body, axis_body: the sensor's position
    (m) and unit axis in the body frame FLU, (3,). range_m: the readings, m (n,); NaN reads
    as 0 (the sensor's own position).
    """
    local = offset_body[None, :] + np.nan_to_num(range_m)[:, None] * axis_body
    return position + np.einsum("nij,nj->ni", rotation, local)


class DroneLink(Protocol):
    """A vehicle the mission can fly. Poses are ENU; altitudes metres above z = 0."""

    def start(self, pose: Pose, altitude: float) -> None:
        """Take off (or be placed) at `pose`, `altitude` metres, and hover there."""

    def pose(self) -> Pose:
        """The vehicle's own estimate of its planar pose."""

    def fly(self, action: Action) -> RangeSamples:
        """Fly the spline at the mapping altitude and return what the rangefinder saw."""

    def hold(self) -> None:
        """Hover in place."""

    def land(self) -> None:
        """Land and disarm."""

    def close(self) -> None:
        """Release sockets, processes and files."""

    def real_time_factor(self) -> float | None:
        """Simulated (or vehicle) seconds per wall-clock second of the flight so far; None
        for a link without a clock (docs/formats.md defines it per link)."""
