"""State estimation standing in for the paper's PTAM + IMU stack; never imports mujoco.

- `PtamSensor`: a PTAM-like visual pose: captured at 30 Hz, delivered 40 ms late, with white
  noise (3 cm) on top of a slowly drifting random-walk bias (a monocular SLAM map drifts).
- `ImuSensor`: the true accelerometer/gyro plus white noise.
- `AttitudeSensor`: the attitude estimate. Choice: the true attitude rotated by a small
  first-order Gauss-Markov error (default 0.5 deg, 1 s correlation), which is how the tilt
  error of an onboard complementary filter behaves (slow, bounded, zero-mean); integrating
  the gyro here would re-implement the AHRS without changing what the mission sees.
- `PoseEstimator`: a linear Kalman filter on [position, velocity] (6,), predicted with the
  accelerometer rotated to world by the attitude estimate, gravity removed, at the control
  rate, and corrected by PTAM positions. Delay handling: the filter keeps a short history
  of (time, prior state, covariance, input); a pose captured at t_c arrives at t_c + delay,
  updates the state stored at t_c and is re-predicted through the stored inputs up to now
  (exact for a linear filter: the same answer as if the pose had arrived on time).

Every random draw comes from the Generator passed in. Arrays: world ENU metres, body FLU.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from vehicle.rotations import quat_from_rotvec, quat_multiply, quat_normalise


@dataclass(frozen=True)
class EstimatorConfig:
    """Sensor noise and filter tuning.

    ptam_sigma: white noise of each PTAM position axis, m (> 0).
    ptam_rate: PTAM frames per second, Hz (> 0).
    ptam_delay: PTAM latency from capture to delivery, s (>= 0).
    ptam_drift: random-walk intensity of the PTAM bias, m/sqrt(s) (>= 0).
    accel_sigma: accelerometer white noise per axis, m/s^2 (>= 0).
    gyro_sigma: gyro white noise per axis, rad/s (>= 0).
    attitude_sigma: stationary std of the attitude error per axis, rad (>= 0).
    attitude_tau: correlation time of the attitude error, s (> 0).
    process_accel_sigma: acceleration uncertainty assumed by the filter, m/s^2 (> 0): the
        IMU noise plus the gravity leak of the attitude error (g * 0.5 deg ~ 0.09) plus
        margin.
    history: how long the filter remembers its past for late poses, s (> ptam_delay).
    """

    ptam_sigma: float = 0.03
    ptam_rate: float = 30.0
    ptam_delay: float = 0.04
    ptam_drift: float = 0.005
    accel_sigma: float = 0.05
    gyro_sigma: float = 0.005
    attitude_sigma: float = np.radians(0.5)
    attitude_tau: float = 1.0
    process_accel_sigma: float = 0.6
    history: float = 0.25

    def __post_init__(self) -> None:
        positive = ("ptam_sigma", "ptam_rate", "attitude_tau", "process_accel_sigma")
        for name in positive:
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"estimator {name} must be > 0, got {v}")
        for name in ("ptam_delay", "ptam_drift", "accel_sigma", "gyro_sigma",
                     "attitude_sigma"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"estimator {name} must be >= 0, got {v}")
        if not self.history > self.ptam_delay:
            raise ValueError(f"estimator history {self.history} s must exceed the PTAM delay "
                             f"{self.ptam_delay} s")


# --- sensors ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class PoseMeasurement:
    """A PTAM position: captured at t_capture (s), world m (3,)."""

    t_capture: float
    position: np.ndarray


class PtamSensor:
    """Noisy, late, drifting positions at a fixed frame rate (see the module docstring)."""

    def __init__(self, config: EstimatorConfig, rng: np.random.Generator) -> None:
        self.config = config
        self.rng = rng
        self.bias = np.zeros(3)
        self._next_capture = 0.0
        self._last_capture: float | None = None
        self._queue: deque[PoseMeasurement] = deque()

    def reset(self, t: float) -> None:
        """Start capturing at time t (s); forget queued frames (the bias is kept: a map's
        drift does not vanish when the vehicle stops)."""
        self._next_capture = t
        self._last_capture = None
        self._queue.clear()

    def capture(self, t: float, true_position: np.ndarray) -> None:
        """Take a frame at time t (s) if one is due; true_position world m (3,)."""
        if t + 1e-9 < self._next_capture:
            return
        c = self.config
        if self._last_capture is not None and c.ptam_drift > 0:
            gap = t - self._last_capture
            self.bias = self.bias + c.ptam_drift * np.sqrt(gap) * self.rng.standard_normal(3)
        noise = c.ptam_sigma * self.rng.standard_normal(3)
        self._queue.append(PoseMeasurement(t, true_position + self.bias + noise))
        self._last_capture = t
        self._next_capture += 1.0 / c.ptam_rate

    def deliver(self, t: float) -> list[PoseMeasurement]:
        """Frames whose latency has elapsed by time t (s), oldest first."""
        out = []
        delay = self.config.ptam_delay
        while self._queue and self._queue[0].t_capture + delay <= t + 1e-9:
            out.append(self._queue.popleft())
        return out


class ImuSensor:
    """The true IMU plus white noise: specific force m/s^2 and angular rate rad/s, body."""

    def __init__(self, config: EstimatorConfig, rng: np.random.Generator) -> None:
        self.config = config
        self.rng = rng

    def read(self, accel: np.ndarray, gyro: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(accelerometer (3,), gyro (3,)) with noise, from the true values."""
        n = self.rng.standard_normal(6)
        return accel + self.config.accel_sigma * n[:3], gyro + self.config.gyro_sigma * n[3:]


class AttitudeSensor:
    """Attitude estimate = true attitude * exp(e), e a Gauss-Markov rotation vector."""

    def __init__(self, config: EstimatorConfig, rng: np.random.Generator) -> None:
        self.config = config
        self.rng = rng
        self.error = config.attitude_sigma * rng.standard_normal(3)

    def read(self, quat_true: np.ndarray, dt: float) -> np.ndarray:
        """Estimated attitude (w-first (4,)) after dt seconds since the last read."""
        c = self.config
        if c.attitude_sigma > 0 and dt > 0:
            # Exact first-order Gauss-Markov step: e <- a e + sigma sqrt(1 - a^2) N(0, I).
            a = math.exp(-dt / c.attitude_tau)
            self.error = a * self.error + c.attitude_sigma * math.sqrt(1 - a * a) * \
                self.rng.standard_normal(3)
        return quat_normalise(quat_multiply(quat_true, quat_from_rotvec(self.error)))


# --- the filter ---------------------------------------------------------------------------------
def transition(dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Constant-acceleration-input model over dt (s): F (6, 6), B (6, 3), Q (6, 6) per unit
    acceleration variance (the discrete white-noise acceleration model,
    Q = G G^T, G = [dt^2/2 I; dt I])."""
    eye = np.eye(3)
    f = np.block([[eye, dt * eye], [np.zeros((3, 3)), eye]])
    b = np.vstack([0.5 * dt * dt * eye, dt * eye])
    return f, b, b @ b.T


class PoseEstimator:
    """Kalman filter on x = [position (3), velocity (3)], world ENU, m and m/s.

    dt: prediction period, s (the control period). gravity: m/s^2 magnitude (from the model).
    """

    H = np.hstack([np.eye(3), np.zeros((3, 3))])

    def __init__(self, config: EstimatorConfig, dt: float, gravity: float = 9.81) -> None:
        self.config = config
        self.dt = float(dt)
        self.gravity = np.array([0.0, 0.0, -float(gravity)])
        self.F, self.B, q_unit = transition(self.dt)
        self.Q = q_unit * config.process_accel_sigma**2
        self.R = np.eye(3) * config.ptam_sigma**2
        self.x = np.zeros(6)
        self.P = np.eye(6)
        self.t = 0.0
        # (t_k, x_k, P_k, u_k): the state at t_k before the input u_k moved it to t_k + dt.
        self._history: deque[tuple[float, np.ndarray, np.ndarray, np.ndarray]] = deque(
            maxlen=max(2, int(np.ceil(config.history / self.dt)) + 1))
        self.late_dropped = 0

    def initialise(self, t: float, position: np.ndarray,
                   velocity: np.ndarray | None = None) -> None:
        """Start at time t (s) from a position (m, (3,)) known to the PTAM accuracy and a
        velocity (m/s, (3,), default at rest) known to 5 cm/s."""
        self.t = float(t)
        self.x = np.concatenate([position, np.zeros(3) if velocity is None else velocity])
        self.P = np.diag([self.config.ptam_sigma**2] * 3 + [0.05**2] * 3)
        self._history.clear()

    def world_acceleration(self, accel_body: np.ndarray, rotation: np.ndarray) -> np.ndarray:
        """a = R f + g: the accelerometer's specific force (body m/s^2, (3,)) rotated to the
        world with the attitude estimate (3, 3), gravity removed."""
        return rotation @ accel_body + self.gravity

    def predict(self, accel_world: np.ndarray) -> None:
        """Advance by dt with the world acceleration (m/s^2, (3,))."""
        self._history.append((self.t, self.x, self.P, accel_world))
        self.x, self.P = self._predict(self.x, self.P, accel_world)
        self.t += self.dt

    def _predict(self, x: np.ndarray, p: np.ndarray,
                 u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """x = F x + B u; P = F P F' + Q: filterpy.kalman.predict's maths, written out
        because its scalar checks cost more than the 6x6 products at 100 Hz (a test checks
        the two against each other)."""
        f = self.F
        return f @ x + self.B @ u, f @ p @ f.T + self.Q

    def _update(self, x: np.ndarray, p: np.ndarray,
                z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """y = z - H x; K = P H' S^-1; x += K y; P = (I - K H) P (I - K H)' + K R K' (Joseph
        form): filterpy.kalman.update's maths, product for product (so bit for bit: a test
        checks), written out because importing filterpy imports scipy.stats, 0.4 s of every
        twin flight's start."""
        h, r = self.H, self.R
        y = np.asarray(z, dtype=float) - np.atleast_1d(np.dot(h, x))
        s = np.dot(np.dot(h, p), h.T) + r
        k = np.dot(np.dot(p, h.T), np.linalg.inv(s))
        i_kh = np.eye(k.shape[0]) - np.dot(k, h)
        return x + np.dot(k, y), np.dot(np.dot(i_kh, p), i_kh.T) + np.dot(np.dot(k, r), k.T)

    def correct(self, measurement: PoseMeasurement) -> None:
        """Fuse a PTAM position captured at measurement.t_capture <= now."""
        hist = self._history
        t_c = measurement.t_capture
        if not hist or t_c >= self.t - 0.5 * self.dt:
            # On time: an ordinary update of the current state.
            self.x, self.P = self._update(self.x, self.P, measurement.position)
            return
        # Newest stored state at or before the capture (ticks and captures share a clock).
        k = len(hist) - 1
        while k >= 0 and hist[k][0] > t_c + 0.5 * self.dt:
            k -= 1
        if k < 0:
            self.late_dropped += 1
            return
        _, x, p, _ = hist[k]
        # y = z - H x; K = P H' S^-1; x += K y; P = (I - K H) P, at the capture time ...
        x, p = self._update(x, p, measurement.position)
        # ... then re-predicted with the stored inputs up to now (rewriting the history).
        for i in range(k, len(hist)):
            t_i, _, _, u_i = hist[i]
            hist[i] = (t_i, x, p, u_i)
            x, p = self._predict(x, p, u_i)
        self.x, self.P = x, p

    @property
    def position(self) -> np.ndarray:
        """Estimated position, world m, (3,)."""
        return self.x[:3]

    @property
    def velocity(self) -> np.ndarray:
        """Estimated velocity, world m/s, (3,)."""
        return self.x[3:]
