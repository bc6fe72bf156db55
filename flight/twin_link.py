"""`TwinLink`: the MuJoCo digital twin behind the `DroneLink` protocol.

Flying one action runs, at the control rate (default 100 Hz; physics at the model's 500 Hz
with the motor thrusts held in between):
  true state -> IMU (+noise), attitude estimate, PTAM (30 Hz, late, drifting)
  -> Kalman filter -> geometric controller on the *estimate* -> motors -> physics (+wind),
and fires the rangefinder (cone of rays, noise, limits, dropouts) when the reference
passes each sample point's arc length. Ground points are computed from the estimated pose
and attitude, never the true ones; the truth goes only into `RangeSamples.info` and
`true_state()` for diagnostics, metrics and tests.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, fields, replace

import mujoco
import numpy as np

from flight.link import RangeSamples
from planner.actions import Action, Pose, arc_length
from twin.controller import (
    ControllerGains,
    GeometricController,
    Reference,
    SplineReference,
    cornering_speed,
    hold_reference,
)
from twin.estimator import (
    AttitudeSensor,
    EstimatorConfig,
    ImuSensor,
    PoseEstimator,
    PtamSensor,
    quat_to_matrix,
    quat_yaw,
)
from twin.models.terrain_gen import Terrain
from twin.rangefinder import PRESETS, RangefinderConfig, apply_sensor_model, cone_directions
from twin.sim import RANGEFINDER_SITE, Sim, TrueState, WindConfig, build_model, vehicle_params


@dataclass(frozen=True)
class TwinConfig:
    """How the twin flies.

    speed: cruise speed along an action, m/s (> 0).
    control_rate: controller and estimator rate, Hz; must divide the physics rate (500 Hz).
        50 Hz by default: the zero-order hold costs the 20 rad/s attitude loop about
        20 * 0.01 = 0.2 rad (11 deg) of phase, and tracking matched 100 Hz within 2 mm,
        at half the Python cost per simulated second.
    ramp_accel: peak acceleration of the speed ramp from rest, m/s^2 (> 0).
    max_lateral_accel: an action whose sharpest bend needs more centripetal acceleration at
        the cruise speed is flown slower (still at constant speed), m/s^2 (> 0). 4 m/s^2 (a
        22 degree bank) lets the five 1 m actions fly at 1 m/s (their peak is 3.5 m/s^2)
        and slows the turn-back U-turn to ~0.89 m/s.
    settle_time: hover after `start` before the first action, s (>= 0).
    hold_time: duration of `hold()`, s (>= 0).
    land_speed: descent rate of `land()`, m/s (> 0).
    min_clearance: the mapping altitude must clear the highest terrain point by this, m.
    feedback: "estimate" (the controller flies on the Kalman filter, as a real vehicle) or
        "truth" (on the true state: to test the controller alone). The ground points are
        computed from the estimate in both cases.
    trace_rate: rate of the pose trace put in RangeSamples.info["trace"] for the viewer, Hz
        (>= 0; 0 for none; at most the control rate).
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


@dataclass(frozen=True)
class EstimatedState:
    """What the vehicle believes. t: s; position world m (3,); velocity world m/s (3,);
    quat body->world w-first (4,)."""

    t: float
    position: np.ndarray
    velocity: np.ndarray
    quat: np.ndarray


class TwinLink:
    """The MuJoCo twin as a `DroneLink`.

    terrain: the world's ground. altitude: default mapping altitude, world z m.
    rng: the one Generator; independent child streams are spawned for wind, IMU, attitude,
    PTAM and rangefinder, so a seed replays a flight bit for bit.
    Attributes for diagnostics: sim (the `Sim`), model, params (`VehicleParams`), wall_time
    (wall-clock seconds spent simulating in start/fly/hold, for the real-time factor).
    """

    def __init__(self, terrain: Terrain, altitude: float, rng: np.random.Generator,
                 config: TwinConfig | None = None) -> None:
        self.config = config if config is not None else TwinConfig()
        self.terrain = terrain
        self._check_altitude(altitude)
        self.altitude = float(altitude)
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
        # The sensor's offset and axis in the body frame, to turn a range into a ground point.
        self._site_body = np.array(site.pos)
        r_site = np.zeros(9)
        mujoco.mju_quat2Mat(r_site, site.quat)
        self._axis_body = r_site.reshape(3, 3)[:, 2]
        self._q_est = np.array([1.0, 0.0, 0.0, 0.0])
        self._r_est = np.eye(3)
        self._gyro = np.zeros(3)
        self._truth = c.feedback == "truth"
        self._ref_speed = 0.0
        self._hold_target: np.ndarray | None = None
        self._hold_yaw = 0.0
        self.started = False
        self.landed = False
        self.wall_time = 0.0
        # Fault injection (issue 8): a twin.faults.FaultInjector, or None for a healthy twin.
        self.faults = None

    def _check_altitude(self, altitude: float) -> None:
        top = float(np.max(self.terrain.heights))
        if not (np.isfinite(altitude) and altitude >= top + self.config.min_clearance):
            raise ValueError(f"altitude {altitude} m does not clear the terrain's highest point "
                             f"{top:.2f} m by {self.config.min_clearance} m")

    # --- DroneLink ---------------------------------------------------------------------------
    def start(self, pose: Pose, altitude: float | None = None) -> None:
        """Place the vehicle hovering at (pose.x, pose.y, altitude) facing pose.heading, start
        the estimator from a PTAM fix, and hover for `settle_time`."""
        if altitude is not None:
            self._check_altitude(altitude)
            self.altitude = float(altitude)
        target = np.array([pose.x, pose.y, self.altitude])
        self.sim.reset(target, pose.heading)
        self.controller.reset()
        self.ptam.reset(0.0)
        # Start as if PTAM had been tracking for a while: one fix, no latency.
        self.ptam.capture(0.0, target)
        fix = self.ptam.deliver(np.inf)[0]
        self.estimator.initialise(0.0, fix.position)
        self._q_est = self.attitude.read(self.sim.data.qpos[3:7], 0.0)
        self._r_est = quat_to_matrix(self._q_est)
        self.started, self.landed = True, False
        self._ref_speed = 0.0
        self._hold_target, self._hold_yaw = target, pose.heading
        self._hover(self.config.settle_time)

    def pose(self) -> Pose:
        """The estimated planar pose: estimated x, y and yaw (the yaw lags the path tangent
        by a few degrees after sharp turns; the velocity direction was tried and lags more)."""
        p = self.estimator.position
        return Pose(float(p[0]), float(p[1]), quat_yaw(self._q_est))

    def fly(self, action: Action) -> RangeSamples:
        """Fly `action` at the mapping altitude and return the rangefinder samples fired at
        its sample points' arc lengths.

        Invalid readings keep NaN in z and range_m, and the estimated nadir in xy. info
        (diagnostics, never for the planner): tracking_rms / tracking_max (m, true position
        vs reference over the action), sim_time (s, at the end), duration (s),
        true_position (m, (n, 3), the vehicle at each reading), true_ground (m, (n, 3), the
        axis ray's true hit; NaN on a miss), true_sensor_origin and true_sensor_axis (m and
        unit vector, (n, 3), world), estimated_position (m, (n, 3)),
        estimate_error_end (m, |estimate - truth| at the end), speed (m/s, this action's),
        tracking_error_m (= tracking_rms, the viewer's name), ray_origins (m, (n, 3), the
        estimated sensor position of each reading, where the rays are drawn from), trace
        (the viewer's dict at trace_rate: t (k,), est_pos, true_pos (k, 3), est_quat,
        true_quat (k, 4) w-first), position_cov (m^2, (n, 3, 3), the filter's position
        covariance at each reading), position_std (m, (n,), the square root of its largest
        eigenvalue)."""
        self._require_flying()
        c = self.config
        speed = self.action_speed(action)
        ref_gen = SplineReference(action, self.altitude, speed, self._ref_speed, c.ramp_accel)
        # Arc length of each sample point (scaled so the end is exactly action.length).
        total = arc_length(action.beta)
        s_samples = np.array([arc_length(action.beta, float(u)) for u in action.sample_u])
        s_samples *= action.length / total
        t_samples = ref_gen.time_at(s_samples)
        # The sensor fires at the physics step nearest each sample time (2 ms: 2 mm at
        # 1 m/s), inside the control tick that contains it.
        phys = np.round(t_samples / self.sim.dt).astype(int)
        ticks, offsets = phys // self.nstep, phys % self.nstep
        n_ticks = int(ticks.max()) + 1
        ref = ref_gen.sample(np.arange(n_ticks) * self.dt)
        out = self._run(ref, ticks, offsets)
        out.info["speed"] = speed
        self._ref_speed = speed
        self._hold_target = None
        return out

    def action_speed(self, action: Action) -> float:
        """The constant speed (m/s) to fly `action` at (twin.controller.cornering_speed)."""
        return cornering_speed(action, self.config.speed, self.config.max_lateral_accel)

    def hold(self, duration: float | None = None) -> None:
        """Hover in place for `duration` s (default hold_time): after a flight, brake and
        hold the estimated position where hold() was called; while already holding, keep
        the same point (re-targeting every call would creep with the estimation error)."""
        self._require_flying()
        if self._hold_target is None:
            self._hold_target = self.estimator.position.copy()
            self._hold_target[2] = self.altitude
            self._hold_yaw = quat_yaw(self._q_est)
        self._hover(self.config.hold_time if duration is None else duration)

    def land(self) -> None:
        """Descend at land_speed, slowing to 0.1 m/s when the rangefinder reads under
        0.3 m, until the frame touches the ground; then cut the motors and settle."""
        self._require_flying()
        c = self.config
        target = self.estimator.position.copy()
        yaw = quat_yaw(self._q_est)
        ground = float(self.terrain.height(target[None, :2])[0])
        n_max = int(np.ceil(((target[2] - ground) / 0.1 + 5.0) / self.dt))
        data = self.sim.data
        touched = 0
        for _ in range(n_max):
            reading = self.sim.rangefinder_sensor()
            rate = c.land_speed if not 0 <= reading < 0.3 else 0.1
            target[2] -= rate * self.dt
            ref = hold_reference(target, yaw, np.zeros(1))
            ref.velocity[0, 2] = -rate
            self._tick(ref, 0)
            # Touch-down: contact for 0.2 s (the frame has settled on its skid).
            touched = touched + 1 if data.ncon > 0 else 0
            if touched * self.dt >= 0.2:
                break
        off = np.zeros(4)
        for _ in range(int(round(1.0 / self.dt))):
            self.sim.step(off, self.nstep)
        self.landed = True
        self._ref_speed = 0.0

    def close(self) -> None:
        """Nothing to release: the twin holds no sockets, processes or files."""
        self.started = False

    # --- for the twin as a MAVLink vehicle (issue 6, flight/sitl.py) ---------------------------
    def place(self, position: np.ndarray, yaw: float) -> None:
        """Put the vehicle at rest at `position` (world m, (3,)) facing `yaw` (rad), the
        estimator started from one PTAM fix, as start() does but with no altitude check and
        no settling (the MAVLink vehicle starts on the ground)."""
        position = np.asarray(position, dtype=float)
        self.sim.reset(position, yaw)
        self.controller.reset()
        self.ptam.reset(0.0)
        self.ptam.capture(0.0, position)
        self.estimator.initialise(0.0, self.ptam.deliver(np.inf)[0].position)
        self._q_est = self.attitude.read(self.sim.data.qpos[3:7], 0.0)
        self._r_est = quat_to_matrix(self._q_est)
        self.started, self.landed = True, False

    def step_toward(self, ref: Reference, k: int = 0) -> None:
        """One control period toward reference row k (sense, estimate, control, physics)."""
        self._tick(ref, k)

    def step_idle(self) -> None:
        """One control period with the motors off (on the ground, disarmed)."""
        self._sense()
        self.controller.reset()
        self.sim.step(np.zeros(self.model.nu), self.nstep)

    # --- state for tests, metrics and visualisation --------------------------------------------
    def position_covariance(self) -> np.ndarray:
        """The Kalman filter's position covariance now, world m^2, (3, 3): the mission
        holds while it is too large to fly on (flight.defence)."""
        return self.estimator.P[:3, :3].copy()

    def true_state(self) -> TrueState:
        """Ground truth of the vehicle (never used by the mission)."""
        return self.sim.true_state()

    def estimated_state(self) -> EstimatedState:
        """The vehicle's own estimate."""
        return EstimatedState(self.estimator.t, self.estimator.position.copy(),
                              self.estimator.velocity.copy(), self._q_est.copy())

    # --- the loop -----------------------------------------------------------------------------
    def _require_flying(self) -> None:
        if not self.started or self.landed:
            raise RuntimeError("the twin is not flying: call start() first (and not after "
                               "land())")

    def _hover(self, duration: float) -> None:
        wall0 = time.perf_counter()
        n = int(round(duration / self.dt))
        if n > 0:
            ref = hold_reference(self._hold_target, self._hold_yaw, np.arange(n) * self.dt)
            for k in range(n):
                self._tick(ref, k)
        self._ref_speed = 0.0
        self.wall_time += time.perf_counter() - wall0

    def _tick(self, ref: Reference, k: int) -> None:
        """One control period: sensors -> estimator -> controller on reference row k ->
        physics for nstep steps."""
        self._sense()
        self._act(ref, k)

    def _sense(self) -> None:
        """Update the attitude estimate and the Kalman filter to the current sim time."""
        sim, est = self.sim, self.estimator
        data = sim.data
        t = sim.time
        if self.faults is not None:  # fault injection: gust wind, weak motor
            self.faults.update(sim, t)
        # IMU from the last physics step (mj_step computes sensors before integrating: 2 ms
        # old, like a real IMU's latency), attitude estimate of the current attitude.
        accel, gyro = self.imu.read(*sim.imu())
        self._gyro = gyro
        q_est = self.attitude.read(data.qpos[3:7], self.dt)
        if est.t < t - 0.5 * self.dt:
            # The accelerometer's latest reading, from within the period just flown: predict
            # up to now with it, rotated by the attitude estimate of that period.
            est.predict(est.world_acceleration(accel, self._r_est))
        self._q_est = q_est
        self._r_est = quat_to_matrix(q_est)
        self.ptam.capture(t, data.qpos[:3])
        for m in self.ptam.deliver(t):
            if self.faults is not None:  # fault injection: lost or jumped PTAM frames
                m = self.faults.filter_pose(m)
                if m is None:
                    continue
            est.correct(m)

    def _act(self, ref: Reference, k: int) -> None:
        """Control on the estimate towards reference row k, then physics for nstep steps."""
        self.sim.step(self._control(ref, k), self.nstep)

    def _control(self, ref: Reference, k: int) -> np.ndarray:
        """Motor thrusts (N, (4,)) towards reference row k, on the estimate (or the truth in
        feedback="truth" mode)."""
        if self._truth:
            d = self.sim.data
            pos, vel = d.qpos[:3], d.qvel[:3]
            rot, omega = quat_to_matrix(d.qpos[3:7]), d.qvel[3:6]
        else:
            pos, vel = self.estimator.x[:3], self.estimator.x[3:]
            rot, omega = self._r_est, self._gyro
        return self.controller.update(pos, vel, rot, omega, ref.position[k], ref.velocity[k],
                                      ref.acceleration[k], float(ref.yaw[k]),
                                      float(ref.yaw_rate[k]))

    def _run(self, ref: Reference, sample_ticks: np.ndarray,
             sample_offsets: np.ndarray) -> RangeSamples:
        """Fly the reference rows; fire the sensor at control tick sample_ticks[i] plus
        sample_offsets[i] physics steps, for each sample i."""
        wall0 = time.perf_counter()
        sim, est = self.sim, self.estimator
        data = sim.data
        n_s = len(sample_ticks)
        dists = np.full((n_s, len(self.rays)), -1.0)
        t_s = np.zeros(n_s)
        p_est = np.zeros((n_s, 3))
        p_cov = np.zeros((n_s, 3, 3))
        r_est = np.zeros((n_s, 3, 3))
        p_true = np.zeros((n_s, 3))
        site_true = np.zeros((n_s, 3))
        axis_true = np.zeros((n_s, 3))
        err2 = np.zeros(len(ref.t))
        t_start = sim.time
        every = (max(1, int(round(self.config.control_rate / self.config.trace_rate)))
                 if self.config.trace_rate > 0 else 0)
        trace: dict[str, list] = {"t": [], "est_pos": [], "est_quat": [], "true_pos": [],
                                  "true_quat": []}
        fire: dict[int, list[tuple[int, int]]] = {}
        for i, (k, off) in enumerate(zip(sample_ticks, sample_offsets, strict=True)):
            fire.setdefault(int(k), []).append((int(off), i))
        for k in range(len(ref.t)):
            err = data.qpos[:3] - ref.position[k]
            err2[k] = err @ err
            self._sense()
            if every and (k % every == 0 or k == len(ref.t) - 1):
                trace["t"].append(sim.time)
                trace["est_pos"].append(est.x[:3].copy())
                trace["est_quat"].append(self._q_est)
                trace["true_pos"].append(data.qpos[:3].copy())
                trace["true_quat"].append(data.qpos[3:7].copy())
            ctrl = self._control(ref, k)
            done = 0
            for off, i in sorted(fire.get(k, ())):
                if off > done:
                    sim.step(ctrl, off - done)
                    done = off
                # Bring the kinematics to the current qpos so the rays leave from where the
                # vehicle is now (mj_step leaves them one physics step behind).
                mujoco.mj_kinematics(sim.model, data)
                dists[i] = sim.cast_rays(self.rays)
                site_true[i], rot = sim.site_pose()
                axis_true[i] = rot[:, 2]
                t_s[i] = sim.time
                p_true[i] = data.qpos[:3]
                # The estimate at the reading's time: the filter's state at this tick moved on
                # by its velocity (at most one tick, 20 ms), as a real system stamps a reading.
                p_est[i] = est.x[:3] + est.x[3:] * (sim.time - est.t)
                p_cov[i] = est.P[:3, :3]
                r_est[i] = self._r_est
            sim.step(ctrl, self.nstep - done)
        reading = apply_sensor_model(dists, self.config.rangefinder, self.range_rng)
        if self.faults is not None:  # fault injection: dropouts, spikes, a stuck sensor
            reading = self.faults.apply_range(t_s, reading, self.config.rangefinder)
        rng_m = reading.range_m
        # Ground point = p_est + R_est (site offset + range * sensor axis), body frame.
        local = self._site_body[None, :] + np.nan_to_num(rng_m)[:, None] * self._axis_body
        ground = p_est + np.einsum("nij,nj->ni", r_est, local)
        ray_origins = p_est + r_est @ self._site_body
        z = np.where(reading.valid, ground[:, 2], np.nan)
        xy = np.where(reading.valid[:, None], ground[:, :2], p_est[:, :2])
        exact = np.where(dists[:, 0] >= 0, dists[:, 0], np.nan)
        self.wall_time += time.perf_counter() - wall0
        tracking_rms = float(np.sqrt(err2.mean()))
        info = {
            "tracking_rms": tracking_rms,
            "tracking_error_m": tracking_rms,
            "tracking_max": float(np.sqrt(err2.max())),
            "sim_time": float(sim.time),
            "duration": float(sim.time - t_start),
            "true_position": p_true,
            "true_ground": site_true + exact[:, None] * axis_true,
            "true_sensor_origin": site_true,
            "true_sensor_axis": axis_true,
            "estimated_position": p_est,
            "estimate_error_end": float(np.linalg.norm(est.x[:3] - data.qpos[:3])),
            "ray_origins": ray_origins,
            "position_cov": p_cov,
            "position_std": np.sqrt(np.linalg.eigvalsh(p_cov)[:, -1]),
            "trace": {key: np.array(v) for key, v in trace.items()},
        }
        return RangeSamples(xy=xy, z=z, valid=reading.valid, t=t_s, range_m=rng_m, info=info)


_FLAT_OPTIONS = {
    "wind": ("wind", "steady"), "gust_sigma": ("wind", "gust_sigma"),
    "gust_tau": ("wind", "gust_tau"), "drag_area": ("wind", "drag_area"),
    "range_sigma": ("rangefinder", "sigma"), "cone_deg": ("rangefinder", "cone_deg"),
    "dropout": ("rangefinder", "dropout"), "max_range": ("rangefinder", "max_range"),
    "min_range": ("rangefinder", "min_range"),
    "ptam_sigma": ("estimator", "ptam_sigma"), "ptam_delay": ("estimator", "ptam_delay"),
    "ptam_rate": ("estimator", "ptam_rate"), "ptam_drift": ("estimator", "ptam_drift"),
}


def mission_twin_link(terrain: Terrain, config, rng: np.random.Generator,
                      faults=()) -> TwinLink:
    """The twin for a mission `config` (flight.mission.MissionConfig): one home for the
    sensor noise and the speed, the config (the belief's noise_var defaults to
    noise_std^2, so the GP knows the sensor it is fed by)."""
    return make_twin_link(terrain, config.altitude, rng, range_sigma=config.noise_std,
                          speed=config.speed, faults=tuple(faults))


def make_twin_link(terrain: Terrain, altitude: float, rng: np.random.Generator,
                   **options: object) -> TwinLink:
    """The CLI's entry point: a `TwinLink` over `terrain` at `altitude` (m).

    options: any `TwinConfig` field (speed, control_rate, settle_time, rangefinder,
    estimator, wind, gains, feedback, ...); `sensor` = "laser" | "ir" (rangefinder preset);
    or the flat shortcuts wind=(vx, vy, vz) m/s (or one number: blowing towards +x),
    gust_sigma, gust_tau, drag_area, range_sigma, cone_deg, dropout, min_range, max_range,
    ptam_sigma, ptam_delay, ptam_rate, ptam_drift; faults = a sequence of
    twin.faults.FaultSpec to inject. Unknown names raise TypeError.
    """
    options = dict(options)
    faults = options.pop("faults", None) or ()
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
        if key not in _FLAT_OPTIONS:
            raise TypeError(f"make_twin_link got an unknown option {key!r}")
        group, name = _FLAT_OPTIONS[key]
        nested.setdefault(group, {})[name] = value
    for group, values in nested.items():
        config = replace(config, **{group: replace(getattr(config, group), **values)})
    link = TwinLink(terrain, altitude, rng, config)
    if faults:
        # An extra child stream (after TwinLink's five), so a healthy flight is unchanged.
        from twin.faults import FaultInjector

        link.faults = FaultInjector(tuple(faults), rng.spawn(1)[0])
    return link
