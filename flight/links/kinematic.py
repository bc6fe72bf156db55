"""The paper's simulated world: an ideal point robot over a known `Terrain`.

Section "Simulated experiments" of the paper flies a robot that follows every spline
exactly, knows its pose, and gathers 8 noisy height samples per action at equal arc-length
spacing. `KinematicLink` is that robot behind the `DroneLink` protocol, so the mission loop
that flies the MuJoCo twin or a real vehicle also runs the paper's experiments, fast.

Ground truth stays inside this module: the mission only receives `RangeSamples`.
"""

from __future__ import annotations

import numpy as np

from flight.links.protocol import FlightInfo, LinkError, RangeSamples
from planner.actions import Action, Pose
from twin.models.terrain_gen import Terrain


class KinematicLink:
    """An ideal point robot: exact spline following, exact pose, noisy height readings.

    terrain: the ground truth the sensor measures.
    noise_std: standard deviation of the additive Gaussian noise on each height reading,
        metres (the paper's epsilon ~ N(0, sigma_n^2)); >= 0.
    rng: the only source of the sensor noise.
    speed: constant ground speed along the splines, m/s (> 0); it only sets the time stamps.
    samples_per_action: readings per action at equal arc-length spacing (the sensor's rate
        at that speed), or None for the action's own sample points.
    """

    # Started at the same pose with the same Generator, the same actions give the same
    # readings bit for bit: a resumed flight replays its logged steps on it
    # (flight.mission.replay).
    replayable = True

    def __init__(self, terrain: Terrain, noise_std: float, rng: np.random.Generator,
                 speed: float = 1.0, samples_per_action: int | None = None) -> None:
        if not (np.isfinite(noise_std) and noise_std >= 0):
            raise LinkError(f"sensor noise std must be >= 0 m, got {noise_std}")
        if not (np.isfinite(speed) and speed > 0):
            raise LinkError(f"speed must be > 0 m/s, got {speed}")
        self.terrain = terrain
        self.noise_std = float(noise_std)
        self.speed = float(speed)
        if samples_per_action is not None and (isinstance(samples_per_action, bool)
                                               or int(samples_per_action) != samples_per_action
                                               or samples_per_action < 1):
            raise LinkError(f"samples per action must be a positive integer, got "
                            f"{samples_per_action}")
        self.samples_per_action = samples_per_action
        self._rng = rng
        self._pose: Pose | None = None
        self._altitude = float("nan")
        self._t = 0.0  # mission time, s

    def start(self, pose: Pose, altitude: float) -> None:
        """Place the robot at `pose`, `altitude` metres (ENU z); the altitude must clear the
        highest point of the terrain, else LinkError."""
        top = float(np.max(self.terrain.heights))
        if not (np.isfinite(altitude) and altitude > top):
            raise LinkError(f"flight altitude {altitude} m is not above the terrain "
                            f"(highest point {top:.3f} m)")
        self._pose = pose
        self._altitude = float(altitude)
        self._t = 0.0

    def pose(self) -> Pose:
        """The exact planar pose (the paper assumes the robot knows it)."""
        if self._pose is None:
            raise LinkError("the kinematic link has not been started")
        return self._pose

    def fly(self, action: Action) -> RangeSamples:
        """Follow `action` exactly and sample the ground at M points at equal arc-length
        spacing, the last at its end: `action.points`, or samples_per_action of them.

        Returns xy (M, 2) m, z = true height + N(0, noise_std^2) (M,) m,
        all valid, t = arrival time at each point (M,) s, range_m = altitude - z (M,) m.
        """
        if self._pose is None:
            raise LinkError("the kinematic link has not been started")
        m = self.samples_per_action or len(action.points)
        if m == len(action.points):
            xy = np.array(action.points, dtype=float)
        else:
            xy = action.position(action.u_at_distance(action.length * np.arange(1, m + 1) / m))
        z = self.terrain.height(xy) + self.noise_std * self._rng.standard_normal(m)
        # Samples at equal arc-length spacing along the spline, the last one at its end.
        s = action.length * np.arange(1, m + 1) / m
        t = self._t + s / self.speed
        self._t += action.length / self.speed
        self._pose = action.end
        return RangeSamples(xy=xy, z=z, valid=np.ones(m, dtype=bool), t=t,
                            range_m=self._altitude - z,
                            info=FlightInfo(clock_s=self._t,
                                            duration_s=action.length / self.speed,
                                            speed_m_s=self.speed))

    def hold(self) -> None:
        """Hover: nothing moves."""

    def land(self) -> None:
        """Nothing to do for a point robot."""

    def close(self) -> None:
        """No resources held."""

    def real_time_factor(self) -> None:
        """None: the point robot has no clock to compare with the wall clock."""
        return None
