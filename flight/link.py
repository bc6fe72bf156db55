"""The DroneLink protocol: what the mission loop needs from any vehicle.

Three links implement it: `kinematic.KinematicLink` (the paper's ideal point robot),
`twin_link.TwinLink` (the MuJoCo twin) and `mavlink_link.MavlinkLink` (a real vehicle).
The mission never sees ground truth through it: only the vehicle's own pose estimate and
the ground points its rangefinder implies.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from planner.actions import Action, Pose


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
    info: per-action diagnostics (tracking error, sim time...), never ground truth for the
        planner.
    """

    xy: np.ndarray
    z: np.ndarray
    valid: np.ndarray
    t: np.ndarray
    range_m: np.ndarray
    info: dict = field(default_factory=dict)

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
