"""TwinLink end to end: hover, tracking, wind, repeatability, samples, options, the
minimum-height failsafe."""

from __future__ import annotations

import re

import numpy as np
import pytest

from flight.links.failsafe import FailsafeConfig, LowAltitude
from flight.links.protocol import RangeSamples
from flight.links.twin import TwinLink, make_twin_link
from planner.actions import ActionSet, Pose, turns_up_to
from twin.faults import parse_fault
from twin.models.terrain_gen import Terrain, make_terrain
from twin.sim import WindConfig

ALT = 3.0


@pytest.fixture(scope="module")
def hills():
    return make_terrain("hills", np.random.default_rng(0))


def _hover_altitudes(link: TwinLink, seconds: float) -> np.ndarray:
    """True altitude after each 0.1 s of hold(), metres, shape (n,)."""
    link.start(Pose(0.0, 0.0, 0.0), ALT)
    out = []
    for _ in range(int(round(seconds / 0.1))):
        link.hold(0.1)
        out.append(link.true_state().position[2])
    return np.array(out)


def test_hover_on_true_state_holds_altitude_within_2cm(hills):
    # In gusty wind (0.5 m/s std, vertical too), flying on the true state: the controller's
    # own hold, within 2 cm (measured ~2 mm; the brief's bound).
    wind = WindConfig(steady=(1.0, 0.0, 0.0), gust_sigma=0.5, gust_tau=1.0)
    link = make_twin_link(hills, ALT, np.random.default_rng(2), feedback="truth", wind=wind)
    z = _hover_altitudes(link, 10.0)
    assert np.max(np.abs(z - ALT)) < 0.02


def test_hover_on_estimate_holds_altitude_within_10cm(hills):
    # On the Kalman estimate: the PTAM noise filtered (~1.5 cm) plus its unobservable drift
    # (0.005 m/sqrt(s): ~2 cm after 20 s): within 10 cm, the brief's bound (~4 sigma).
    link = make_twin_link(hills, ALT, np.random.default_rng(3))
    z = _hover_altitudes(link, 20.0)
    assert np.max(np.abs(z - ALT)) < 0.10


@pytest.mark.parametrize("feedback", ["truth", "estimate"])
def test_tracks_each_of_the_five_actions(hills, feedback):
    # RMS of true position minus reference over each action, from hover and then action after
    # action, under 10 cm without wind. Measured ~1.5-3 cm on the truth, ~5 cm on the
    # estimate (which carries the estimator's error); drift off so a slow PTAM bias does not
    # count as a controller error.
    aset = ActionSet(length=1.0)
    for index in range(aset.size):
        link = make_twin_link(hills, ALT, np.random.default_rng(index), feedback=feedback,
                              ptam_drift=0.0)
        link.start(Pose(-1.0, 0.0, 0.0), ALT)
        for _ in range(2):
            action = aset.all_actions(link.pose())[index]
            samples = link.fly(action)
            assert samples.info.truth.tracking_rms_m < 0.10, (index, samples.info)
        # And the vehicle really went along the action: end near the action's end point.
        assert np.linalg.norm(link.true_state().position[:2] - action.end.xy) < 0.15


def test_tracks_turns_between_the_five(hills):
    # The continuous action space (ActionSet.action_at): its sharpest bend, 1.05 1/m at
    # +-60 degrees over 1 m, needs 1.05 m/s^2 at the 1 m/s cruise speed, well inside the
    # 4 m/s^2 max_lateral_accel, so every turn is flown at the cruise speed; the same 10 cm
    # tracking and 15 cm end-point bounds as the five (on the estimate, as a mission flies).
    aset = ActionSet(length=1.0)
    link = make_twin_link(hills, ALT, np.random.default_rng(7), ptam_drift=0.0)
    link.start(Pose(-1.5, -0.5, 0.3), ALT)
    for degrees in (-53.7, 12.4, 41.3, -60.0):
        action = aset.action_at(link.pose(), np.radians(degrees))
        assert link.action_speed(action) == 1.0
        samples = link.fly(action)
        assert samples.info.truth.tracking_rms_m < 0.10, (degrees, samples.info)
        assert np.linalg.norm(link.true_state().position[:2] - action.end.xy) < 0.15
        # A reading every 1/20 s of the flight, all but the 1 % dropouts valid.
        assert abs(len(samples.z) - 20 * samples.info.duration_s) <= 1
        assert samples.valid.sum() >= len(samples.z) - 3


def test_tracks_turns_past_sixty_degrees(hills):
    # The widest shapes a mission may fly (max_turn_deg up to 150): the sharpest bend,
    # 2.78 1/m at 150 degrees over 1 m (the Hermite fit's, 13 % over its arc's 2.62),
    # needs 2.78 m/s^2 at 1 m/s, inside the 4 m/s^2 max_lateral_accel, so these too are
    # flown at the cruise speed, within the five's 10 cm tracking and 15 cm end bounds.
    aset = ActionSet(length=1.0, turns=turns_up_to(150.0))
    link = make_twin_link(hills, ALT, np.random.default_rng(8), ptam_drift=0.0)
    link.start(Pose(-1.5, -0.5, 0.3), ALT)
    for degrees in (90.0, -120.0, 150.0, -75.0):
        action = aset.action_at(link.pose(), np.radians(degrees))
        assert link.action_speed(action) == 1.0
        samples = link.fly(action)
        assert samples.info.truth.tracking_rms_m < 0.10, (degrees, samples.info)
        assert np.linalg.norm(link.true_state().position[:2] - action.end.xy) < 0.15


def test_wind_really_perturbs_the_vehicle(hills):
    action = ActionSet(length=1.0).all_actions(Pose(0.0, 0.0, 0.0))[2]

    def flown(wind: WindConfig) -> np.ndarray:
        link = make_twin_link(hills, ALT, np.random.default_rng(4), wind=wind)
        link.start(Pose(0.0, 0.0, 0.0), ALT)
        return link.fly(action).info.truth.position

    calm = flown(WindConfig())
    windy = flown(WindConfig(steady=(0.0, 4.0, 0.0)))
    gusty = flown(WindConfig(gust_sigma=2.0, gust_tau=0.5))
    # A 4 m/s crosswind is 0.04 N of drag on a 0.26 N vehicle: it pushes the vehicle
    # downwind (+y) by centimetres before the integral term catches up. Same seed, so
    # without the wind the two flights would be identical.
    assert np.mean(windy[:, 1] - calm[:, 1]) > 0.01
    assert np.max(np.linalg.norm(gusty - calm, axis=1)) > 0.005


def test_same_seed_same_samples_bit_for_bit(hills):
    wind = WindConfig(steady=(0.5, 0.0, 0.0), gust_sigma=0.3)

    def run(seed: int) -> list[RangeSamples]:
        link = make_twin_link(hills, ALT, np.random.default_rng(seed), wind=wind)
        link.start(Pose(0.0, 0.0, 0.3), ALT)
        aset = ActionSet(length=1.0)
        return [link.fly(aset.all_actions(link.pose())[i]) for i in (0, 3, 2)]

    a, b, c = run(5), run(5), run(6)
    for x, y in zip(a, b, strict=True):
        for name in ("xy", "z", "valid", "t", "range_m"):
            np.testing.assert_array_equal(getattr(x, name), getattr(y, name))
        np.testing.assert_array_equal(x.info.truth.position, y.info.truth.position)
    assert not np.array_equal(a[0].range_m, c[0].range_m, equal_nan=True)


@pytest.mark.parametrize("rate", [8.0, 20.0, 50.0])
def test_readings_come_at_the_sensor_rate_through_the_flight(hills, rate):
    link = make_twin_link(hills, ALT, np.random.default_rng(8), range_rate_hz=rate)
    link.start(Pose(1.0, 1.0, 0.5), ALT)
    aset = ActionSet(length=1.0)
    flown = [link.fly(aset.all_actions(link.pose())[k]) for k in (2, 0, 4, 1)]
    for s in flown:
        # One reading every 1 / rate s of the action's flight: its duration x rate, within
        # one (where the clock falls at its start and end).
        assert abs(len(s.z) - s.info.duration_s * rate) <= 1
    # The clock runs on across actions: readings 1 / rate apart from the first to the last,
    # none lost or doubled at an action's end, each at the physics step (2 ms) nearest its
    # time, and the first one period after the start hover.
    t = np.concatenate([s.t for s in flown])
    np.testing.assert_allclose(np.diff(t), 1.0 / rate, atol=link.sim.dt + 1e-9)
    np.testing.assert_allclose(t - t[0], np.arange(len(t)) / rate, atol=link.sim.dt + 1e-9)
    assert abs(t[0] - (link.config.settle_time + 1.0 / rate)) <= link.sim.dt / 2 + 1e-9
    total = sum(s.info.duration_s for s in flown)
    assert abs(len(t) - total * rate) <= 1


def test_readings_are_where_the_vehicle_is_and_from_the_estimate(hills):
    link = make_twin_link(hills, ALT, np.random.default_rng(8), ptam_drift=0.0)
    link.start(Pose(1.0, 1.0, 0.5), ALT)
    aset = ActionSet(length=1.0)
    for _ in range(3):
        action = aset.all_actions(link.pose())[1]
        s = link.fly(action)
        n = len(s.z)
        assert n >= 19  # 20 Hz over a second or more of flight
        # Each reading is taken where the vehicle is then: on the action (within the
        # tracking error, a few cm, and the distance flown in one control tick, 2 cm).
        dense = action.position(np.linspace(0.0, 1.0, 2001))
        gap = np.min(np.linalg.norm(s.info.truth.position[:, None, :2] - dense[None], axis=2),
                     axis=1)
        assert np.max(gap) < 0.08
        good_xy, good_z = s.good
        assert len(good_z) >= n - 4  # 1 % dropouts: losing 5 of 20 is ~1e-6 likely
        # Ground heights from the estimated pose: within a few cm of the truth (estimate error
        # ~1.5 cm, the 3 degree cone ~1-3 cm on slopes, 2 cm sensor noise): 15 cm is > 4 sigma.
        truth = hills.height(good_xy)
        assert np.max(np.abs(good_z - truth)) < 0.15
        # What the viewer draws: rays from the estimated sensor position, a 10 Hz pose trace.
        assert s.info.ray_origins.shape == (n, 3)
        assert s.info.trace.est_quat.shape[1] == 4
        assert len(s.info.trace.t) >= 10 * s.info.duration_s
        # The ground points are the estimate's, not the truth's.
        assert not np.allclose(s.info.estimated_position, s.info.truth.position)


def test_pose_land_and_state_access(hills):
    link = make_twin_link(hills, ALT, np.random.default_rng(9))
    link.start(Pose(2.0, -1.0, 1.0), ALT)
    pose = link.pose()
    # The estimated pose after settling: PTAM accuracy (3 cm) and the commanded heading.
    assert np.hypot(pose.x - 2.0, pose.y + 1.0) < 0.1
    assert abs(pose.heading - 1.0) < 0.05
    est, true = link.estimated_state(), link.true_state()
    assert est.position.shape == true.position.shape == (3,)
    link.land()
    ground = float(hills.height(link.true_state().position[None, :2])[0])
    # On the ground: the frame's bottom is 6 mm under the centre of mass.
    assert link.true_state().position[2] - ground < 0.05
    assert np.linalg.norm(link.true_state().velocity) < 0.05
    with pytest.raises(RuntimeError):
        link.fly(ActionSet().all_actions(link.pose())[0])
    link.close()


def test_options_and_validation(hills):
    link = make_twin_link(hills, ALT, np.random.default_rng(0), speed=0.5, sensor="ir",
                          ptam_sigma=0.05, wind=(1.0, 0.0, 0.0), control_rate=100.0)
    assert link.config.speed == 0.5 and link.config.rangefinder.name == "ir"
    assert link.config.estimator.ptam_sigma == 0.05
    assert link.config.wind.steady == (1.0, 0.0, 0.0)
    assert link.nstep == 5
    # A bare number is a steady wind towards +x.
    assert make_twin_link(hills, ALT, np.random.default_rng(0), wind=2.0).config.wind.steady \
        == (2.0, 0.0, 0.0)
    with pytest.raises(TypeError, match="unknown option"):
        make_twin_link(hills, ALT, np.random.default_rng(0), warp_drive=True)
    with pytest.raises(ValueError, match="does not clear"):
        make_twin_link(hills, 0.5, np.random.default_rng(0))
    with pytest.raises(ValueError, match="does not divide"):
        make_twin_link(hills, ALT, np.random.default_rng(0), control_rate=300.0)


def test_only_sharp_actions_are_slowed(hills):
    link = make_twin_link(hills, ALT, np.random.default_rng(0))
    # Every action of 1 m, turn-back included (curvature at most 0.95 pi x 1.11 = 3.3 1/m),
    # needs at most 3.3 m/s^2 at 1 m/s, under the 4 m/s^2 default: cruise.
    aset = ActionSet(length=1.0)
    pose = Pose(0, 0, 0)
    assert all(link.action_speed(a) == 1.0 for a in aset.all_actions(pose) + [aset.turn_back(pose)])
    # The props mission's 0.75 m actions: the five shapes (at most 1.4 1/m) still cruise, the
    # U-turn (4.4 1/m) is flown slower so that v^2 kappa_max is exactly the limit.
    short = ActionSet(length=0.75)
    assert all(link.action_speed(a) == 1.0 for a in short.all_actions(pose))
    turn_back = short.turn_back(pose)
    v = link.action_speed(turn_back)
    assert 0.85 < v < 1.0
    link.start(Pose(0.0, 0.0, 0.0), ALT)
    assert link.fly(turn_back).info.speed_m_s == v


@pytest.mark.parametrize("name", ["props", "diagonal"])
def test_link_readings_noise_free_equal_trimesh(name):
    # Through the whole flight loop (sampling mid-tick, kinematics refreshed): with a single
    # ray, no noise and no dropouts, every reading equals a trimesh cast from the true sensor
    # pose within 1 mm (float32 heights in MuJoCo's hfield).
    terrain = make_terrain(name, np.random.default_rng(1))
    alt = float(terrain.heights.max()) + 1.0
    link = make_twin_link(terrain, alt, np.random.default_rng(2), cone_deg=0.0,
                          range_sigma=0.0, dropout=0.0)
    link.start(Pose(*terrain.centre, 0.4), alt)
    mesh = terrain.to_mesh()
    aset = ActionSet(length=0.5)
    for index in (0, 4, 2):
        s = link.fly(aset.all_actions(link.pose())[index])
        origin, axis = s.info.truth.sensor_origin, s.info.truth.sensor_axis
        locs, idx, _ = mesh.ray.intersects_location(origin, axis, multiple_hits=False)
        assert s.valid.all() and sorted(idx) == list(range(len(s.z)))
        expected = np.empty(len(s.z))
        expected[idx] = np.linalg.norm(locs - origin[idx], axis=1)
        np.testing.assert_allclose(s.range_m, expected, atol=1e-3)


# --- the minimum-height failsafe -------------------------------------------------------------
RAMP_TOP = 0.9  # the ramp's plateau: 0.1 m under the 1 m mapping altitude


@pytest.fixture(scope="module")
def ramp():
    """Flat at 0 for x < 0, rising 0.4 m a metre to RAMP_TOP at x = 2.25 (the vehicle flies
    level towards it along +x), 6 x 4 m."""
    x, y = np.linspace(-1.0, 5.0, 61), np.linspace(-2.0, 2.0, 41)
    heights = np.tile(np.clip(0.4 * x, 0.0, RAMP_TOP), (len(y), 1))
    return Terrain(heights, (-1.0, 5.0), (-2.0, 2.0), "ramp")


def _clearance(terrain: Terrain, positions: np.ndarray) -> float:
    """The lowest true height above the terrain under the vehicle, m."""
    p = np.asarray(positions, dtype=float).reshape(-1, 3)
    return float(np.min(p[:, 2] - terrain.height(p[:, :2])))


def _first_low_run(ranges: np.ndarray, floor: float, count: int) -> int | None:
    """Brute force: the index of the reading that ends the first `count` in a row under
    `floor` (None if none does)."""
    for i in range(count - 1, len(ranges)):
        if np.all(ranges[i - count + 1:i + 1] < floor):
            return i
    return None


def _up_the_ramp(ramp: Terrain, min_height: float, seed: int = 0):
    """Fly three straight 1 m actions up the ramp at 1 m altitude (stopping at a failsafe),
    then hold 2 s. (link, [RangeSamples flown], LowAltitude or None, lowest true clearance
    in flight and in the hold, m)."""
    link = make_twin_link(ramp, 1.0, np.random.default_rng(seed), min_clearance=0.1,
                          failsafe=FailsafeConfig(min_height_agl=min_height))
    link.start(Pose(0.0, 0.0, 0.0), 1.0)
    flown, stop, low = [], None, np.inf
    for _ in range(3):
        try:
            flown.append(link.fly(ActionSet().actions(link.pose())[2]))
        except LowAltitude as exc:
            stop = exc
            flown.append(exc.samples)
        truth = flown[-1].info
        low = min(low, _clearance(ramp, truth.truth.position),
                  _clearance(ramp, truth.trace.true_position))
        if stop is not None:
            break
    for _ in range(20):
        link.hold(0.1)
        low = min(low, _clearance(ramp, link.true_state().position))
    return link, flown, stop, low


def test_a_reading_under_the_minimum_height_stops_the_flight_at_once(ramp):
    link, flown, stop, low = _up_the_ramp(ramp, 0.3)
    # The independent reference: the same seed with the check off (min_height_agl 0) flies
    # the same physics and noise up to the stop, then on up to the plateau.
    free_link, free, free_stop, free_low = _up_the_ramp(ramp, 0.0)
    assert stop is not None and free_stop is None
    assert re.fullmatch(r"rangefinder read 0\.\d\d m, under the minimum 0\.3 m above ground",
                        str(stop))
    assert stop.status == "low_altitude"
    cut = stop.samples
    # It fired on the second of the first two valid readings in a row under 0.3 m
    # (FailsafeConfig.low_readings), and that one ended the action.
    r = np.concatenate([s.range_m[s.valid] for s in flown])
    assert _first_low_run(r, 0.3, 2) == len(r) - 1
    # Every reading up to the stop is returned, bit for bit the unchecked flight's.
    step = len(flown) - 1
    assert len(cut.z) < len(free[step].z)
    for got, want in zip(flown, free, strict=False):
        n = len(got.z)
        for name in ("range_m", "z", "xy", "t"):
            np.testing.assert_array_equal(getattr(got, name), getattr(want, name)[:n])
    # Without the check the vehicle flew on to 0.1 m over the plateau (measured 0.09 m);
    # with it, it held where the reading fell under 0.3 m: braking from 1 m/s there lost
    # it some 6 cm (measured 0.22 m), far above the unchecked flight's.
    assert free_low < RAMP_TOP - 0.75
    assert low > free_low + 0.1
    # It holds where it stopped (its estimate at the stop, 5 cm: the estimator's error and
    # the braking's settling, measured ~1 cm), not at the action's end a metre on.
    stopped_at = cut.info.estimated_position[-1]
    held = link.estimated_state().position
    assert np.linalg.norm(held[:2] - stopped_at[:2]) < 0.05


def test_the_minimum_height_failsafe_fires_once_a_flight(ramp):
    link, _, stop, _ = _up_the_ramp(ramp, 0.3)
    assert stop is not None
    # A caller that flies on (the mission does not) is not stopped again by the same low
    # readings, as the MAVLink link's failsafe (flight.links.mavlink.link._check_height).
    more = link.fly(ActionSet().actions(link.pose())[2])
    assert np.nanmin(more.range_m) < 0.3
    # A new take-off is a new flight: armed again.
    link.start(Pose(0.0, 0.0, 0.0), 1.0)
    with pytest.raises(LowAltitude):
        for _ in range(3):
            link.fly(ActionSet().actions(link.pose())[2])


def test_the_failsafe_reads_the_sensor_as_the_vehicle_does_not_the_truth():
    # Over flat ground 1 m below, spikes of 0.5-2 m (twin.faults): two downward spikes in
    # a row under 0.3 m stop the flight though the true range is ~1 m, a lone one is flown
    # through; without the check the same flight goes on through them all.
    flat = Terrain(np.zeros((11, 11)), (-5.0, 5.0), (-5.0, 5.0), "flat")
    flights = []
    for min_height in (0.3, 0.0):
        link = make_twin_link(flat, 1.0, np.random.default_rng(1), min_clearance=0.1,
                              faults=[parse_fault("range-spikes:start=0,duration=100,"
                                                  "strength=1")],
                              failsafe=FailsafeConfig(min_height_agl=min_height))
        link.start(Pose(-2.0, 0.0, 0.0), 1.0)
        flown, stop = [], None
        for _ in range(4):  # four straight metres
            try:
                flown.append(link.fly(ActionSet().actions(link.pose())[2]))
            except LowAltitude as exc:
                stop = exc
                flown.append(exc.samples)
                break
        flights.append((flown, stop))
    (cut, stop), (free, free_stop) = flights
    assert isinstance(stop, LowAltitude) and free_stop is None
    last = cut[-1]
    assert 0.05 < last.range_m[-1] < 0.3
    ranges = np.concatenate([s.range_m for s in cut])
    usable = ranges[np.concatenate([s.valid for s in cut]) & (ranges > 0.05)]
    assert _first_low_run(usable, 0.3, 2) == len(usable) - 1
    # A lone spike under 0.3 m came first and was flown through (this seed has one: else
    # the test would not show it).
    assert _first_low_run(usable, 0.3, 1) < len(usable) - 2
    # The truth under the sensor: ~0.99 m (1 m less the sensor's 7 mm offset below the
    # centre, the vehicle's few-cm altitude error).
    assert last.info.truth.position[-1, 2] > 0.9
    free_ranges = np.concatenate([s.range_m for s in free])
    assert len(ranges) < len(free_ranges)
    np.testing.assert_array_equal(ranges, free_ranges[:len(ranges)])
