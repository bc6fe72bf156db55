"""The kinematic link: the paper's ideal point robot over a known terrain."""

from __future__ import annotations

import numpy as np
import pytest

from flight.links.kinematic import KinematicLink
from flight.links.protocol import LinkError
from planner.actions import ActionSet, Pose
from twin.models.terrain_gen import make_terrain


@pytest.fixture(scope="module")
def terrain():
    return make_terrain("two_pits", np.random.default_rng(0))


def _fly_straight(link: KinematicLink, steps: int):
    actions = ActionSet(bounds=None)
    out = []
    for _ in range(steps):
        action = actions.all_actions(link.pose())[2]  # the straight shape
        out.append((action, link.fly(action)))
    return out


def test_noiseless_samples_are_the_terrain_at_the_action_points(terrain):
    link = KinematicLink(terrain, noise_std=0.0, rng=np.random.default_rng(1))
    link.start(Pose(-3.0, 0.0, 0.0), altitude=3.0)
    (action, samples), = _fly_straight(link, 1)
    np.testing.assert_array_equal(samples.xy, action.points)
    # Exact: with no noise z is terrain.height itself, to the bit.
    np.testing.assert_array_equal(samples.z, terrain.height(action.points))
    np.testing.assert_array_equal(samples.range_m, 3.0 - samples.z)
    assert samples.valid.all() and samples.xy.shape == (8, 2)
    assert link.pose() == action.end  # follows the spline exactly
    # Constant speed 1 m/s over a 1 m spline: arrival times 1/8 .. 1 s.
    np.testing.assert_allclose(samples.t, np.arange(1, 9) / 8, rtol=1e-12)


@pytest.mark.parametrize("rate", [3, 8, 64])
def test_readings_come_at_the_sensor_rate_evenly_along_the_spline(terrain, rate):
    link = KinematicLink(terrain, noise_std=0.0, rng=np.random.default_rng(1),
                         samples_per_action=rate)
    link.start(Pose(-3.0, 0.0, 0.3), altitude=3.0)
    actions = ActionSet(bounds=None)
    action = actions.all_actions(link.pose())[0]  # the sharpest turn: uneven u spacing
    samples = link.fly(action)
    assert samples.xy.shape == (rate, 2)
    # Equal arc-length spacing, the last at the end: the oracle is an ActionSet with that
    # many sample points (its own arc-length tables), to their 1e-7 L trapezoid error.
    dense = ActionSet(bounds=None, samples=rate).all_actions(Pose(-3.0, 0.0, 0.3))[0]
    np.testing.assert_allclose(samples.xy, dense.points, atol=1e-6)
    np.testing.assert_allclose(samples.t, np.arange(1, rate + 1) / rate, rtol=1e-12)
    if rate == 8:  # the paper's rate: the action's own points, to the bit
        np.testing.assert_array_equal(samples.xy, action.points)


def test_noise_has_the_configured_std_and_zero_mean(terrain):
    link = KinematicLink(terrain, noise_std=0.1, rng=np.random.default_rng(2))
    link.start(Pose(-4.0, -4.0, np.pi / 4), altitude=3.0)
    flown = _fly_straight(link, 100)
    noise = np.concatenate([s.z - terrain.height(a.points) for a, s in flown])
    assert noise.size == 800
    # Std estimate of 800 normal draws has relative s.e. 1/sqrt(2*800) = 2.5 %: 10 % is 4 s.e.
    assert abs(noise.std(ddof=1) / 0.1 - 1.0) < 0.10
    # Mean s.e. = 0.1/sqrt(800) = 0.0035 m: 0.015 m is over 4 s.e.
    assert abs(noise.mean()) < 0.015
    # Time stamps keep increasing across actions.
    t = np.concatenate([s.t for _, s in flown])
    assert np.all(np.diff(t) > 0)


def test_same_seed_same_readings(terrain):
    def readings(seed):
        link = KinematicLink(terrain, noise_std=0.05, rng=np.random.default_rng(seed))
        link.start(Pose(0.0, 0.0, 1.0), altitude=3.0)
        return np.concatenate([s.z for _, s in _fly_straight(link, 3)])

    np.testing.assert_array_equal(readings(7), readings(7))
    assert not np.array_equal(readings(7), readings(8))


def test_altitude_must_clear_the_terrain():
    hills = make_terrain("hills", np.random.default_rng(0))
    link = KinematicLink(hills, noise_std=0.0, rng=np.random.default_rng(0))
    top = float(hills.heights.max())
    with pytest.raises(LinkError, match="not above the terrain"):
        link.start(Pose(0.0, 0.0, 0.0), altitude=top - 0.01)
    link.start(Pose(0.0, 0.0, 0.0), altitude=top + 0.01)


@pytest.mark.parametrize("kwargs", [{"noise_std": -0.1}, {"noise_std": float("nan")},
                                    {"noise_std": 0.1, "speed": 0.0},
                                    {"noise_std": 0.1, "samples_per_action": 0},
                                    {"noise_std": 0.1, "samples_per_action": 2.5}])
def test_bad_parameters(terrain, kwargs):
    with pytest.raises(LinkError):
        KinematicLink(terrain, rng=np.random.default_rng(0), **kwargs)


def test_fly_before_start_is_an_error(terrain):
    link = KinematicLink(terrain, noise_std=0.0, rng=np.random.default_rng(0))
    with pytest.raises(LinkError, match="not been started"):
        link.pose()
