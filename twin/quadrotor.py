"""The twin's quadrotor: MuJoCo physics with wind and faults, its sensors, its Kalman filter
and its controller, stepped one control period at a time.

One control period (default 50 Hz; physics at the model's 500 Hz with the motor thrusts held
in between):
  true state -> IMU (+noise), attitude estimate, PTAM (30 Hz, late, drifting)
  -> Kalman filter -> geometric controller on the *estimate* -> motors -> physics (+wind).
`fly_reference` also fires the rangefinder (cone of rays, noise, limits, dropouts) at given
ticks and records, at each reading, what the vehicle believed (its estimated pose) beside the
truth (for diagnostics and tests only).

Two drivers use it: the mission's link (flight.links.twin, which flies planner actions on it)
and the twin's MAVLink vehicle (twin.sitl, which flies a PX4-like commander's references).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, fields, replace

import mujoco
import numpy as np

from twin.controller import ControllerGains, GeometricController
from twin.estimator import AttitudeSensor, EstimatorConfig, ImuSensor, PoseEstimator, PtamSensor
from twin.faults import FaultInjector, FaultSpec
from twin.models.terrain_gen import Terrain
from twin.rangefinder import (
    PRESETS,
    RangefinderConfig,
    RangeReading,
    SensorNoise,
    apply_sensor_model,
    cone_directions,
)
from twin.sim import RANGEFINDER_SITE, Sim, TrueState, WindConfig, build_model, vehicle_params
from vehicle.reference import Reference
from vehicle.rotations import quat_to_matrix


@dataclass(frozen=True)
class TwinConfig:
    """How the twin flies: its autopilot's settings and its components' configurations.

    speed: cruise speed along an action, m/s (> 0).
    control_rate: controller and estimator rate, Hz; must divide the physics rate (500 Hz).
        50 Hz by default: the zero-order hold costs the 20 rad/s attitude loop about
        20 * 0.01 = 0.2 rad (11 deg) of phase, and tracking matched 100 Hz within 2 mm,
        at half the Python cost per simulated second.
    ramp_accel: peak acceleration of the speed ramp from rest, m/s^2 (> 0).
    max_lateral_accel: an action whose sharpest bend needs more centripetal acceleration at
        the cruise speed is flown slower (still at constant speed), m/s^2 (> 0). 4 m/s^2 (a
        22 degree bank) lets every 1 m action fly at 1 m/s: the +-60 degree turns need
        1.05 m/s^2 and the turn-back U-turn (curvature up to 3.31 1/m) 3.31 m/s^2; above
        1.1 m/s the U-turn is slowed, above 1.95 m/s the +-60 degree turns too.
    settle_time: hover after `start` before the first action, s (>= 0).
    hold_time: duration of `hold()`, s (>= 0).
    land_speed: descent rate of `land()`, m/s (> 0).
    min_clearance: the mapping altitude must clear the highest terrain point by this, m.
    feedback: "estimate" (the controller flies on the Kalman filter, as a real vehicle) or
        "truth" (on the true state: to test the controller alone). The ground points are
        computed from the estimate in both cases.
    trace_rate: rate of the pose trace recorded for the viewer, Hz (>= 0; 0 for none; at
        most the control rate).
    rangefinder, estimator, wind, gains: the components' own configurations.
    """

    speed: float = 1.0
    control_rate: float = 50.0
    ramp_accel: float = 2.0
    max_lateral_accel: float = 4.0
    settle_time: float = 2.0
    hold_time: float = 1.0
    land_speed: float = 0.5
    min_clearance: float = 0.3
    feedback: str = "estimate"
    trace_rate: float = 10.0
    rangefinder: RangefinderConfig = field(default_factory=RangefinderConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    wind: WindConfig = field(default_factory=WindConfig)
    gains: ControllerGains = field(default_factory=ControllerGains)

    def __post_init__(self) -> None:
        for name in ("speed", "control_rate", "ramp_accel", "max_lateral_accel", "land_speed"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"twin {name} must be > 0, got {v}")
        for name in ("settle_time", "hold_time", "min_clearance", "trace_rate"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"twin {name} must be >= 0, got {v}")
        if self.feedback not in ("estimate", "truth"):
            raise ValueError(f"twin feedback must be 'estimate' or 'truth', got "
                             f"{self.feedback!r}")


# Shortcuts of twin_config: flat names for fields of the component configurations.
FLAT_OPTIONS = {
    "wind": ("wind", "steady"), "gust_sigma": ("wind", "gust_sigma"),
    "gust_tau": ("wind", "gust_tau"), "drag_area": ("wind", "drag_area"),
    "range_sigma": ("rangefinder", "sigma"), "cone_deg": ("rangefinder", "cone_deg"),
    "dropout": ("rangefinder", "dropout"), "max_range": ("rangefinder", "max_range"),
    "min_range": ("rangefinder", "min_range"), "range_rate_hz": ("rangefinder", "rate_hz"),
    "ptam_sigma": ("estimator", "ptam_sigma"), "ptam_delay": ("estimator", "ptam_delay"),
    "ptam_rate": ("estimator", "ptam_rate"), "ptam_drift": ("estimator", "ptam_drift"),
}


def twin_config(**options: object) -> TwinConfig:
    """A TwinConfig from keyword options: any TwinConfig field (speed, control_rate,
    settle_time, rangefinder, estimator, wind, gains, feedback, ...); `sensor` = "laser" |
    "ir" (rangefinder preset); or the flat shortcuts of FLAT_OPTIONS: wind=(vx, vy, vz) m/s
    (or one number: blowing towards +x), gust_sigma, gust_tau, drag_area, range_sigma,
    cone_deg, dropout, min_range, max_range, range_rate_hz, ptam_sigma, ptam_delay,
    ptam_rate, ptam_drift.
    Unknown names raise TypeError."""
    options = dict(options)
    wind = options.get("wind")
    if isinstance(wind, int | float) and not isinstance(wind, bool):
        # A bare number: a steady wind of that speed blowing towards +x (east), m/s.
        options["wind"] = (float(wind), 0.0, 0.0)
    top = {f.name for f in fields(TwinConfig)}
    direct = {k: v for k, v in options.items() if k in top and k != "wind"}
    if isinstance(options.get("wind"), WindConfig):
        direct["wind"] = options["wind"]
    config = TwinConfig(**direct)
    sensor = options.get("sensor")
    if sensor is not None:
        if sensor not in PRESETS:
            raise ValueError(f"unknown rangefinder preset {sensor!r}: use one of "
                             f"{', '.join(PRESETS)}")
        config = replace(config, rangefinder=PRESETS[sensor]())
    nested: dict[str, dict[str, object]] = {}
    for key, value in options.items():
        if key in direct or key == "sensor":
            continue
        if key not in FLAT_OPTIONS:
            raise TypeError(f"the twin got an unknown option {key!r}")
        group, name = FLAT_OPTIONS[key]
        nested.setdefault(group, {})[name] = value
    for group, values in nested.items():
        config = replace(config, **{group: replace(getattr(config, group), **values)})
    return config


@dataclass(frozen=True)
class EstimatedState:
    """What the vehicle believes. t: s; position world m (3,); velocity world m/s (3,);
    quat body->world w-first (4,)."""

    t: float
    position: np.ndarray
    velocity: np.ndarray
    quat: np.ndarray


@dataclass(frozen=True)
class PoseTrace:
    """The vehicle's pose through a flown reference at the trace rate, for the viewer.
    t: sim s (k,); est_position, true_position: world m (k, 3); est_quat, true_quat: body ->
    world w-first (k, 4)."""

    t: np.ndarray
    est_position: np.ndarray
    est_quat: np.ndarray
    true_position: np.ndarray
    true_quat: np.ndarray


@dataclass(frozen=True)
class ReferenceFlight:
    """What `fly_reference` recorded: at each of n rangefinder readings, and over the K ticks.

    t: sim time of each reading, s (n,). reading: the sensor's output (noise, limits,
    dropouts and faults applied). est_position: the estimated position at the reading's time,
    world m (n, 3); est_covariance: the filter's position covariance then, m^2 (n, 3, 3);
    est_rotation: the attitude estimate, body -> world (n, 3, 3).
    Ground truth (never for the mission): true_position (n, 3) m; true_sensor_origin and
    true_sensor_axis (n, 3), the sensor's position and unit axis in the world; true_range,
    the exact distance along the axis ray (n,) m, NaN on a miss; tracking_sq_error, the
    squared distance of the true position from the reference at each tick, m^2 (K,);
    estimate_error_end, |estimate - truth| at the end, m. duration: sim s flown. trace: the
    pose trace (None when trace_rate is 0). stopped: fly_reference's `stop_at` ended the
    flight early on a reading (the last reading is that one; the rows of the ticks and
    readings not flown are absent).
    """

    t: np.ndarray
    reading: RangeReading
    est_position: np.ndarray
    est_covariance: np.ndarray
    est_rotation: np.ndarray
    true_position: np.ndarray
    true_sensor_origin: np.ndarray
    true_sensor_axis: np.ndarray
    true_range: np.ndarray
    tracking_sq_error: np.ndarray
    estimate_error_end: float
    duration: float
    trace: PoseTrace | None
    stopped: bool = False


class Quadrotor:
    """The simulated vehicle with its onboard stack.

    terrain: the world's ground. rng: the one Generator; independent child streams are
    spawned for wind, IMU, attitude, PTAM and rangefinder (and, after those, one for the
    faults), so a seed replays a flight bit for bit and a flight without faults is unchanged
    by the option. faults: twin.faults specs to inject.
    Attributes: config, terrain, model, sim (the `Sim`), params (`VehicleParams`), dt (the
    control period, s), nstep (physics steps per control period), estimator, controller,
    faults (the FaultInjector or None), sensor_offset_body and sensor_axis_body (the
    rangefinder's position, m, and unit axis in the body frame FLU, (3,)), wall_time and
    sim_seconds (wall-clock and simulated seconds of the steps taken, for the real-time
    factor).
    """

    def __init__(self, terrain: Terrain, rng: np.random.Generator,
                 config: TwinConfig | None = None, faults: Sequence[FaultSpec] = ()) -> None:
        self.config = config if config is not None else TwinConfig()
        self.terrain = terrain
        c = self.config
        wind_rng, imu_rng, att_rng, ptam_rng, range_rng = rng.spawn(5)
        self.model = build_model(terrain)
        self.sim = Sim(self.model, wind_rng, c.wind)
        self.params = vehicle_params(self.model)
        ratio = 1.0 / (c.control_rate * self.sim.dt)
        self.nstep = int(round(ratio))
        if self.nstep < 1 or abs(ratio - self.nstep) > 1e-6:
            raise ValueError(f"control rate {c.control_rate} Hz does not divide the physics "
                             f"rate {1 / self.sim.dt:.0f} Hz")
        self.dt = self.nstep * self.sim.dt
        self.controller = GeometricController(self.params, c.gains, self.dt)
        self.estimator = PoseEstimator(c.estimator, self.dt, self.params.gravity)
        self.imu = ImuSensor(c.estimator, imu_rng)
        self.attitude = AttitudeSensor(c.estimator, att_rng)
        self.ptam = PtamSensor(c.estimator, ptam_rng)
        self.range_rng = range_rng
        self.rays = cone_directions(c.rangefinder)
        site = self.model.site(RANGEFINDER_SITE)
        self.sensor_offset_body = np.array(site.pos)
        r_site = np.zeros(9)
        mujoco.mju_quat2Mat(r_site, site.quat)
        self.sensor_axis_body = r_site.reshape(3, 3)[:, 2]
        self.attitude_estimate = np.array([1.0, 0.0, 0.0, 0.0])  # body -> world, w-first
        self.rotation_estimate = np.eye(3)  # the same, as a matrix
        self.gyro = np.zeros(3)  # the latest gyro reading, body FLU rad/s
        self._truth = c.feedback == "truth"
        self.faults = (FaultInjector(tuple(faults), rng.spawn(1)[0]) if faults else None)
        self.wall_time = 0.0
        self.sim_seconds = 0.0

    # --- state --------------------------------------------------------------------------------
    def place(self, position: np.ndarray, yaw: float) -> None:
        """Put the vehicle at rest at `position` (world m, (3,)) facing `yaw` (rad), the
        controller reset and the estimator started from one PTAM fix, as if PTAM had been
        tracking for a while (no latency)."""
        position = np.asarray(position, dtype=float)
        self.sim.reset(position, yaw)
        self.controller.reset()
        self.ptam.reset(0.0)
        self.ptam.capture(0.0, position)
        self.estimator.initialise(0.0, self.ptam.deliver(np.inf)[0].position)
        self.attitude_estimate = self.attitude.read(self.sim.data.qpos[3:7], 0.0)
        self.rotation_estimate = quat_to_matrix(self.attitude_estimate)

    @property
    def time(self) -> float:
        """Sim time, s."""
        return self.sim.time

    def position_covariance(self) -> np.ndarray:
        """The Kalman filter's position covariance now, world m^2, (3, 3)."""
        return self.estimator.P[:3, :3].copy()

    def true_state(self) -> TrueState:
        """Ground truth of the vehicle (never used by the mission)."""
        return self.sim.true_state()

    def estimated_state(self) -> EstimatedState:
        """The vehicle's own estimate."""
        return EstimatedState(self.estimator.t, self.estimator.position.copy(),
                              self.estimator.velocity.copy(), self.attitude_estimate.copy())

    def in_contact(self) -> bool:
        """Whether anything touches anything (the frame on the ground)."""
        return self.sim.data.ncon > 0

    def range_below(self) -> float:
        """MuJoCo's exact rangefinder reading along the sensor axis, m (-1 on a miss): what
        the autopilot's landing logic slows down by."""
        return self.sim.rangefinder_sensor()

    # --- stepping -----------------------------------------------------------------------------
    def tick(self, ref: Reference, k: int = 0) -> None:
        """One control period toward reference row k: sense, estimate, control, physics."""
        self.sense()
        self.sim.step(self.control(ref, k), self.nstep)

    def idle(self) -> None:
        """One control period with the motors off (on the ground, disarmed)."""
        self.sense()
        self.controller.reset()
        self.sim.step(np.zeros(self.model.nu), self.nstep)

    def motors_off(self, seconds: float) -> None:
        """Physics alone for `seconds` with the motors off (settling after a landing)."""
        off = np.zeros(self.model.nu)
        for _ in range(int(round(seconds / self.dt))):
            self.sim.step(off, self.nstep)

    def timed(self) -> _Timed:
        """A context that adds the wall-clock and sim seconds spent inside it to wall_time
        and sim_seconds."""
        return _Timed(self)

    def sense(self) -> None:
        """Update the attitude estimate and the Kalman filter to the current sim time."""
        sim, est = self.sim, self.estimator
        data = sim.data
        t = sim.time
        if self.faults is not None:  # fault injection: gust wind, weak motor
            self.faults.update(sim, t)
        # IMU from the last physics step (mj_step computes sensors before integrating: 2 ms
        # old, like a real IMU's latency), attitude estimate of the current attitude.
        accel, gyro = self.imu.read(*sim.imu())
        self.gyro = gyro
        q_est = self.attitude.read(data.qpos[3:7], self.dt)
        if est.t < t - 0.5 * self.dt:
            # The accelerometer's latest reading, from within the period just flown: predict
            # up to now with it, rotated by the attitude estimate of that period.
            est.predict(est.world_acceleration(accel, self.rotation_estimate))
        self.attitude_estimate = q_est
        self.rotation_estimate = quat_to_matrix(q_est)
        self.ptam.capture(t, data.qpos[:3])
        for m in self.ptam.deliver(t):
            if self.faults is not None:  # fault injection: lost or jumped PTAM frames
                m = self.faults.filter_pose(m)
                if m is None:
                    continue
            est.correct(m)

    def control(self, ref: Reference, k: int) -> np.ndarray:
        """Motor thrusts (N, (4,)) towards reference row k, on the estimate (or the truth in
        feedback="truth" mode)."""
        if self._truth:
            d = self.sim.data
            pos, vel = d.qpos[:3], d.qvel[:3]
            rot, omega = quat_to_matrix(d.qpos[3:7]), d.qvel[3:6]
        else:
            pos, vel = self.estimator.x[:3], self.estimator.x[3:]
            rot, omega = self.rotation_estimate, self.gyro
        return self.controller.update(pos, vel, rot, omega, ref.position[k], ref.velocity[k],
                                      ref.acceleration[k], float(ref.yaw[k]),
                                      float(ref.yaw_rate[k]))

    # --- the rangefinder ----------------------------------------------------------------------
    def _cast(self) -> np.ndarray:
        """The rangefinder's rays from where the vehicle is now, m (n_rays,), -1 on a miss."""
        # Bring the kinematics to the current qpos so the rays leave from where the vehicle
        # is now (mj_step leaves them one physics step behind).
        mujoco.mj_kinematics(self.sim.model, self.sim.data)
        return self.sim.cast_rays(self.rays)

    def read_rangefinder(self) -> RangeReading:
        """One reading of the sensor now (its noise, limits and dropouts; no faults): shape
        (1,)."""
        return apply_sensor_model(self._cast()[None, :], self.config.rangefinder,
                                  self.range_rng)

    def fly_reference(self, ref: Reference, sample_ticks: np.ndarray,
                      sample_offsets: np.ndarray,
                      stop_at: Callable[[float, float, bool], bool] | None = None,
                      ) -> ReferenceFlight:
        """Fly every row of `ref`, one per control tick; fire the sensor at control tick
        sample_ticks[i] plus sample_offsets[i] physics steps, for each reading i.

        Each reading is modelled as it is taken (noise, limits, dropouts, then the range
        faults), as the autopilot would see it, and given to `stop_at(sim time s, range m,
        usable)` (usable: valid and above the sensor's minimum); the first on which it
        returns True stops the flight at the end of its control tick (`stopped`), the rest
        of `ref` not flown: the caller's minimum-height failsafe (flight.links.twin)."""
        sim, est = self.sim, self.estimator
        data = sim.data
        c = self.config
        n_s = len(sample_ticks)
        # Every reading's draws at once, as apply_sensor_model takes them, so a flight the
        # check does not stop is bit for bit the same as one modelled after the loop.
        noise = SensorNoise.draw(n_s, c.rangefinder, self.range_rng)
        dists = np.full((n_s, len(self.rays)), -1.0)
        rng_m = np.full(n_s, np.nan)
        valid = np.zeros(n_s, dtype=bool)
        t_s = np.zeros(n_s)
        p_est = np.zeros((n_s, 3))
        p_cov = np.zeros((n_s, 3, 3))
        r_est = np.zeros((n_s, 3, 3))
        p_true = np.zeros((n_s, 3))
        site_true = np.zeros((n_s, 3))
        axis_true = np.zeros((n_s, 3))
        err2 = np.zeros(len(ref.t))
        t_start = sim.time
        every = (max(1, int(round(c.control_rate / c.trace_rate))) if c.trace_rate > 0 else 0)
        trace: dict[str, list] = {"t": [], "est_pos": [], "est_quat": [], "true_pos": [],
                                  "true_quat": []}
        fire: dict[int, list[tuple[int, int]]] = {}
        for i, (k, off) in enumerate(zip(sample_ticks, sample_offsets, strict=True)):
            fire.setdefault(int(k), []).append((int(off), i))
        n_ticks, n_read, stopped = len(ref.t), n_s, False
        for k in range(len(ref.t)):
            err = data.qpos[:3] - ref.position[k]
            err2[k] = err @ err
            self.sense()
            if every and (k % every == 0 or k == len(ref.t) - 1):
                trace["t"].append(sim.time)
                trace["est_pos"].append(est.x[:3].copy())
                trace["est_quat"].append(self.attitude_estimate)
                trace["true_pos"].append(data.qpos[:3].copy())
                trace["true_quat"].append(data.qpos[3:7].copy())
            ctrl = self.control(ref, k)
            done = 0
            for off, i in sorted(fire.get(k, ())):
                if off > done:
                    sim.step(ctrl, off - done)
                    done = off
                dists[i] = self._cast()
                site_true[i], rot = sim.site_pose()
                axis_true[i] = rot[:, 2]
                t_s[i] = sim.time
                p_true[i] = data.qpos[:3]
                # The estimate at the reading's time: the filter's state at this tick moved on
                # by its velocity (at most one tick, 20 ms), as a real system stamps a reading.
                p_est[i] = est.x[:3] + est.x[3:] * (sim.time - est.t)
                p_cov[i] = est.P[:3, :3]
                r_est[i] = self.rotation_estimate
                reading = self._model_reading(noise, dists, t_s, i)
                rng_m[i], valid[i] = reading.range_m[0], reading.valid[0]
                # A reading at the sensor's minimum (a spike clipped to it) is how a sensor
                # says "nothing": the MAVLink link's checks refuse it (failsafe.range_ok).
                usable = bool(valid[i] and rng_m[i] > c.rangefinder.min_range)
                if stop_at is not None and stop_at(t_s[i], float(rng_m[i]), usable):
                    stopped, n_read = True, i + 1
                    break
            sim.step(ctrl, self.nstep - done)
            if stopped:
                n_ticks = k + 1
                break
        traced = (PoseTrace(*(np.array(trace[key]) for key in
                              ("t", "est_pos", "est_quat", "true_pos", "true_quat")))
                  if every else None)
        r = slice(0, n_read)
        return ReferenceFlight(
            t=t_s[r], reading=RangeReading(rng_m[r], valid[r]), est_position=p_est[r],
            est_covariance=p_cov[r], est_rotation=r_est[r], true_position=p_true[r],
            true_sensor_origin=site_true[r], true_sensor_axis=axis_true[r],
            true_range=np.where(dists[r, 0] >= 0, dists[r, 0], np.nan),
            tracking_sq_error=err2[:n_ticks],
            estimate_error_end=float(np.linalg.norm(est.x[:3] - data.qpos[:3])),
            duration=float(sim.time - t_start), trace=traced, stopped=stopped)

    def _model_reading(self, noise: SensorNoise, dists: np.ndarray, t_s: np.ndarray,
                       i: int) -> RangeReading:
        """Reading i of a flight as the sensor reports it: its ray distances through the
        sensor model (its pre-drawn noise), then the range faults (shape (1,))."""
        c = self.config
        reading = noise.apply(dists[i:i + 1], c.rangefinder, slice(i, i + 1))
        if self.faults is not None:  # fault injection: dropouts, spikes, a stuck sensor
            # Drawn as each reading is taken (since 2026-12-20; before, after the action): a
            # flight with pose-loss and a range fault on in one action draws the fault stream
            # in another order than it did (one fault at a time: the same draws).
            reading = self.faults.apply_range(t_s[i:i + 1], reading, c.rangefinder)
        return reading


class _Timed:
    """Quadrotor.timed's context manager."""

    def __init__(self, quadrotor: Quadrotor) -> None:
        self.quadrotor = quadrotor

    def __enter__(self) -> None:
        self.wall0, self.sim0 = time.perf_counter(), self.quadrotor.sim.time

    def __exit__(self, *exc: object) -> None:
        q = self.quadrotor
        q.wall_time += time.perf_counter() - self.wall0
        q.sim_seconds += q.sim.time - self.sim0
