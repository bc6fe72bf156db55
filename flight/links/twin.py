"""`TwinLink`: the MuJoCo twin (twin.quadrotor) behind the `DroneLink` protocol.

Flying one action: the action becomes a `vehicle.reference.SplineReference` at the speed its
sharpest bend allows, the quadrotor tracks it one control tick at a time, and its
rangefinder fires every 1 / rate_hz seconds of flight (at the physics step nearest that
time), on a clock that runs on from one action to the next (through the control ticks
flown, not the hovers between): an action flown for d seconds yields d x rate_hz readings,
within one, and actions flown for D seconds in all D x rate_hz, within one. Ground points
are computed from the estimated pose and attitude, never the true ones; the truth goes only
into `FlightInfo.truth` and `true_state()`, for diagnostics, metrics and tests.

The minimum-height failsafe, as the MAVLink link's (flight.links.mavlink.link
`_check_height`): each reading is checked as it is taken, as the vehicle reads it (the
sensor model and the injected range faults, never the truth), by the same trigger
(flight.links.failsafe.LowHeightWatch: `low_readings` usable readings in a row under
`FailsafeConfig.min_height_agl`, once a flight); the reading that fires it ends the action
at that control tick, the vehicle holds at its estimated position (no climb: the reading
may be the fault) and `LowAltitude` carries the readings taken up to it
(`FailsafeError.samples`), so the mission logs them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from flight.limits import MAX_ACTION_S
from flight.links.failsafe import FailsafeConfig, LowHeightWatch
from flight.links.protocol import FlightInfo, LinkError, PoseTrace, RangeSamples, TwinTruth
from flight.links.protocol import ground_points as ground_points_of
from planner.actions import Action, Pose
from twin.faults import FaultInjector, FaultSpec
from twin.models.terrain_gen import Terrain
from twin.quadrotor import EstimatedState, Quadrotor, TwinConfig, twin_config
from twin.sim import TrueState
from vehicle.reference import SplineReference, cornering_speed, hold_reference
from vehicle.rotations import quat_yaw


class TwinLink:
    """The MuJoCo twin as a `DroneLink`.

    terrain: the world's ground. altitude: default mapping altitude, world z m.
    rng: the quadrotor's one Generator (twin.quadrotor.Quadrotor spawns its streams).
    faults: twin.faults specs to inject. failsafe: its min_height_agl is the
    minimum-height failsafe's limit (0 turns it off; the other limits are the MAVLink link's).
    Attributes: quadrotor, and for diagnostics config, sim, model, params, dt, nstep (the
    quadrotor's) and faults (its FaultInjector or None).
    """

    # A simulation: started at the same pose with the same Generator, the same actions give
    # the same physics, estimate and readings bit for bit (MuJoCo is deterministic on one
    # machine), so a resumed flight replays its logged steps on it (flight.mission.replay).
    replayable = True

    def __init__(self, terrain: Terrain, altitude: float, rng: np.random.Generator,
                 config: TwinConfig | None = None, faults: Sequence[FaultSpec] = (),
                 failsafe: FailsafeConfig | None = None) -> None:
        self.config = config if config is not None else TwinConfig()
        self.failsafe = failsafe if failsafe is not None else FailsafeConfig()
        self.terrain = terrain
        self._check_altitude(altitude)
        self.altitude = float(altitude)
        self.quadrotor = Quadrotor(terrain, rng, self.config, faults)
        q = self.quadrotor
        self.sim, self.model, self.params = q.sim, q.model, q.params
        self.dt, self.nstep = q.dt, q.nstep
        self._ref_speed = 0.0
        self._hold_target: np.ndarray | None = None
        self._hold_yaw = 0.0
        self._next_reading = self.reading_period  # flight s from the next action's start
        self._low = LowHeightWatch(self.failsafe)  # the minimum-height failsafe's trigger
        self.started = False
        self.landed = False

    @property
    def faults(self) -> FaultInjector | None:
        return self.quadrotor.faults

    def _check_altitude(self, altitude: float) -> None:
        top = float(np.max(self.terrain.heights))
        if not (np.isfinite(altitude) and altitude >= top + self.config.min_clearance):
            raise LinkError(f"altitude {altitude} m does not clear the terrain's highest point "
                            f"{top:.2f} m by {self.config.min_clearance} m")
        reach = self.config.rangefinder.max_range
        if altitude - top > reach:  # then no reading anywhere on the map would be valid
            raise LinkError(f"altitude {altitude} m is {altitude - top:.2f} m above the "
                            f"terrain's highest point, beyond the rangefinder's {reach:g} m "
                            f"range: no reading would be valid")

    # --- DroneLink ---------------------------------------------------------------------------
    def start(self, pose: Pose, altitude: float | None = None) -> None:
        """Place the vehicle hovering at (pose.x, pose.y, altitude) facing pose.heading, start
        the estimator from a PTAM fix, and hover for `settle_time`."""
        if altitude is not None:
            self._check_altitude(altitude)
            self.altitude = float(altitude)
        target = np.array([pose.x, pose.y, self.altitude])
        self.quadrotor.place(target, pose.heading)
        self.started, self.landed = True, False
        self._low = LowHeightWatch(self.failsafe)  # a new flight: armed again
        self._ref_speed = 0.0
        self._next_reading = self.reading_period
        self._hold_target, self._hold_yaw = target, pose.heading
        self._hover(self.config.settle_time)

    def pose(self) -> Pose:
        """The estimated planar pose: estimated x, y and yaw (the yaw lags the path tangent
        by a few degrees after sharp turns; the velocity direction was tried and lags more)."""
        p = self.quadrotor.estimator.position
        return Pose(float(p[0]), float(p[1]), quat_yaw(self.quadrotor.attitude_estimate))

    @property
    def reading_period(self) -> float:
        """Flight seconds between two rangefinder readings (1 / the sensor's rate_hz)."""
        return 1.0 / self.config.rangefinder.rate_hz

    def fly(self, action: Action) -> RangeSamples:
        """Fly `action` at the mapping altitude and return the rangefinder readings taken
        every reading_period seconds of its flight (the module docstring).

        Invalid readings keep NaN in z and range_m, and the estimated nadir in xy. info: the
        sim clock, duration and speed, the estimated position, position std and sensor
        position (ray origin) at each reading, the pose trace at trace_rate, and the truth
        (TwinTruth).

        LowAltitude (the module docstring) when a reading in flight is under the minimum
        height: the vehicle then holds where it is, and the exception's `samples` are the
        readings up to that one."""
        self._require_flying()
        q = self.quadrotor
        c = self.config
        speed = self.action_speed(action)
        ref_gen = SplineReference(action, self.altitude, speed, self._ref_speed, c.ramp_accel)
        # The flight lasts to the control tick that holds the action's end; the sensor
        # fires at the physics step nearest each reading's time (2 ms: 2 mm at 1 m/s),
        # inside the control tick that contains it.
        n_ticks = int(round(ref_gen.duration / self.sim.dt)) // self.nstep + 1
        if n_ticks * self.dt > MAX_ACTION_S:  # a sharp bend slows it past the config's check
            raise LinkError(f"an action of {action.length:g} m would last "
                            f"{n_ticks * self.dt:,.0f} s at {speed:.3g} m/s, more than the "
                            f"limit of {MAX_ACTION_S:g} s (flight.limits)")
        t_samples = self._reading_times(n_ticks * self.dt)
        phys = np.round(t_samples / self.sim.dt).astype(int)
        ticks, offsets = phys // self.nstep, phys % self.nstep
        ref = ref_gen.sample(np.arange(n_ticks) * self.dt)
        with q.timed():
            flown = q.fly_reference(ref, ticks, offsets, stop_at=self._low.feed)
        self._ref_speed = speed
        self._hold_target = None
        samples = self._samples(flown, speed)
        if flown.stopped:
            # The sensor's clock runs on from the tick the flight stopped at.
            span = len(flown.tracking_sq_error) * self.dt
            self._next_reading = max(0.0, t_samples[len(flown.t) - 1] + self.reading_period
                                     - span)
            self._stop_low(flown.reading.range_m[-1], samples)
        return samples

    def _stop_low(self, height: float, samples: RangeSamples) -> None:
        """The minimum-height failsafe: hold at the estimated position from now on (its
        height too: no climb) and raise LowAltitude with the readings taken so far."""
        self._hold_target = self.quadrotor.estimator.position.copy()
        self._hold_yaw = quat_yaw(self.quadrotor.attitude_estimate)
        self._ref_speed = 0.0
        error = self._low.error(height)
        error.samples = samples
        raise error

    def _reading_times(self, span: float) -> np.ndarray:
        """The times (s since this action's start) of the readings in the `span` s it is
        flown, on the sensor's clock: the first where the last action left it; the clock
        is moved on to the next action's start."""
        period, first = self.reading_period, self._next_reading
        # A reading is this action's if its physics step is: its time rounds inside span.
        n = max(0, math.ceil((span - 0.5 * self.sim.dt - first) / period))
        times = first + period * np.arange(n)
        self._next_reading = (times[-1] + period - span) if n else first - span
        return times

    def _samples(self, flown, speed: float) -> RangeSamples:
        """RangeSamples of a twin.quadrotor.ReferenceFlight: ground points from the estimate."""
        q = self.quadrotor
        reading = flown.reading
        rng_m = reading.range_m
        ground = ground_points_of(flown.est_position, flown.est_rotation, q.sensor_offset_body,
                                  q.sensor_axis_body, rng_m)
        z = np.where(reading.valid, ground[:, 2], np.nan)
        xy = np.where(reading.valid[:, None], ground[:, :2], flown.est_position[:, :2])
        trace = flown.trace
        err2 = flown.tracking_sq_error
        truth = TwinTruth(position=flown.true_position,
                          ground=flown.true_sensor_origin
                          + flown.true_range[:, None] * flown.true_sensor_axis,
                          sensor_origin=flown.true_sensor_origin,
                          sensor_axis=flown.true_sensor_axis,
                          tracking_rms_m=float(np.sqrt(err2.mean())),
                          tracking_max_m=float(np.sqrt(err2.max())),
                          estimate_error_end_m=flown.estimate_error_end)
        info = FlightInfo(
            clock_s=float(q.time), duration_s=flown.duration, speed_m_s=speed,
            estimated_position=flown.est_position,
            position_std_m=np.sqrt(np.linalg.eigvalsh(flown.est_covariance)[:, -1]),
            ray_origins=flown.est_position + flown.est_rotation @ q.sensor_offset_body,
            trace=(PoseTrace(trace.t, trace.est_position, trace.est_quat, trace.true_position,
                             trace.true_quat) if trace is not None else None),
            truth=truth)
        return RangeSamples(xy=xy, z=z, valid=reading.valid, t=flown.t, range_m=rng_m,
                            info=info)

    def action_speed(self, action: Action) -> float:
        """The constant speed (m/s) to fly `action` at (vehicle.reference.cornering_speed)."""
        return cornering_speed(action, self.config.speed, self.config.max_lateral_accel)

    def hold(self, duration: float | None = None) -> None:
        """Hover in place for `duration` s (default hold_time): after a flight, brake and
        hold the estimated position where hold() was called; while already holding, keep
        the same point (re-targeting every call would creep with the estimation error)."""
        self._require_flying()
        if self._hold_target is None:
            self._hold_target = self.quadrotor.estimator.position.copy()
            self._hold_target[2] = self.altitude
            self._hold_yaw = quat_yaw(self.quadrotor.attitude_estimate)
        self._hover(self.config.hold_time if duration is None else duration)

    def land(self) -> None:
        """Descend at land_speed, slowing to 0.1 m/s when the rangefinder reads under
        0.3 m, until the frame touches the ground; then cut the motors and settle."""
        self._require_flying()
        q = self.quadrotor
        c = self.config
        target = q.estimator.position.copy()
        yaw = quat_yaw(q.attitude_estimate)
        ground = float(self.terrain.height(target[None, :2])[0])
        n_max = int(np.ceil(((target[2] - ground) / 0.1 + 5.0) / self.dt))
        touched = 0
        for _ in range(n_max):
            reading = q.range_below()
            rate = c.land_speed if not 0 <= reading < 0.3 else 0.1
            target[2] -= rate * self.dt
            ref = hold_reference(target, yaw, np.zeros(1))
            ref.velocity[0, 2] = -rate
            q.tick(ref, 0)
            # Touch-down: contact for 0.2 s (the frame has settled on its skid).
            touched = touched + 1 if q.in_contact() else 0
            if touched * self.dt >= 0.2:
                break
        q.motors_off(1.0)
        self.landed = True
        self._ref_speed = 0.0

    def close(self) -> None:
        """Nothing to release: the twin holds no sockets, processes or files."""
        self.started = False

    def real_time_factor(self) -> float | None:
        """Sim seconds per wall-clock second of the steps start, fly and hold took (the twin
        waits while the mission plans); None before any."""
        q = self.quadrotor
        return q.sim_seconds / q.wall_time if q.wall_time > 0 else None

    # --- state for tests, metrics and visualisation --------------------------------------------
    def position_covariance(self) -> np.ndarray:
        """The Kalman filter's position covariance now, world m^2, (3, 3): the mission
        holds while it is too large to fly on (flight.mission.defence)."""
        return self.quadrotor.position_covariance()

    def true_state(self) -> TrueState:
        """Ground truth of the vehicle (never used by the mission)."""
        return self.quadrotor.true_state()

    def estimated_state(self) -> EstimatedState:
        """The vehicle's own estimate."""
        return self.quadrotor.estimated_state()

    # --- the loop -----------------------------------------------------------------------------
    def _require_flying(self) -> None:
        if not self.started or self.landed:
            raise RuntimeError("the twin is not flying: call start() first (and not after "
                               "land())")

    def _hover(self, duration: float) -> None:
        q = self.quadrotor
        n = int(round(duration / self.dt))
        with q.timed():
            if n > 0:
                ref = hold_reference(self._hold_target, self._hold_yaw, np.arange(n) * self.dt)
                for k in range(n):
                    q.tick(ref, k)
        self._ref_speed = 0.0


def make_twin_link(terrain: Terrain, altitude: float, rng: np.random.Generator,
                   faults: Sequence[FaultSpec] = (), failsafe: FailsafeConfig | None = None,
                   **options: object) -> TwinLink:
    """A `TwinLink` over `terrain` at `altitude` (m), configured by `options`
    (twin.quadrotor.twin_config's: any TwinConfig field, a rangefinder preset, or the flat
    shortcuts such as wind, range_sigma, ptam_sigma), with `faults` injected and the
    `failsafe` limits (None: FailsafeConfig's). Unknown option names raise TypeError."""
    return TwinLink(terrain, altitude, rng, twin_config(**options), faults=tuple(faults),
                    failsafe=failsafe)


def mission_twin_link(terrain: Terrain, config, rng: np.random.Generator,
                      faults: Sequence[FaultSpec] = (),
                      failsafe: FailsafeConfig | None = None) -> TwinLink:
    """The twin for a mission `config` (flight.mission.config.MissionConfig): the sensor
    noise, its rate and the speed come from the mission (the belief's noise_var defaults to
    noise_std^2, so the GP knows the sensor it is fed by); `failsafe` as make_twin_link's."""
    return make_twin_link(terrain, config.altitude, rng, faults=faults, failsafe=failsafe,
                          range_sigma=config.noise_std, range_rate_hz=config.range_rate_hz,
                          speed=config.speed)
