"""The MJCF vehicle and the composed world: compile, step, parameters, divergence."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from twin.models.terrain_gen import GENERATORS, make_terrain
from twin.sim import MOTORS, VEHICLE_BODY, Sim, SimDivergence, build_model, vehicle_params

TERRAINS = sorted(GENERATORS)


def _models():
    yield "vehicle-only", build_model(None)
    for name in TERRAINS:
        yield name, build_model(make_terrain(name, np.random.default_rng(0)))


@pytest.mark.parametrize("name,model", list(_models()), ids=lambda v: v if isinstance(v, str)
                         else "")
def test_every_model_steps_with_random_controls_without_warning(name, model):
    # Random thrusts within the actuator range for 0.6 s from 2 m up: the vehicle tumbles and
    # may hit the ground; MuJoCo must raise no warning (Sim.step raises SimDivergence if so).
    rng = np.random.default_rng(7)
    sim = Sim(model, rng)
    sim.reset(np.array([0.0, 0.0, 2.0]))
    lo, hi = model.actuator_ctrlrange.T
    for _ in range(60):
        sim.step(rng.uniform(lo, hi), 5)
    assert sim.time == pytest.approx(0.6)
    assert np.all(sim.data.warning.number == 0)
    assert np.all(np.isfinite(sim.data.qpos))


def test_physical_parameters_come_from_the_compiled_model():
    model = build_model(None)
    p = vehicle_params(model)
    body = model.body(VEHICLE_BODY).id
    assert p.mass == model.body_subtreemass[body]
    assert p.inertia == tuple(model.body_inertia[body])
    assert model.opt.timestep == 0.002  # the 500 Hz physics the controller rates divide
    # A real nano quadrotor: tens of grams, arms of a few cm, thrust-to-weight above 1.5.
    assert 0.01 < p.mass < 0.1
    arms = np.linalg.norm(np.asarray(p.motor_xy), axis=1)
    assert np.allclose(arms, arms[0]) and 0.02 < arms[0] < 0.1
    assert 4 * p.thrust_max / (p.mass * p.gravity) > 1.5
    # Diagonal rotors share a spin direction: opposite motors have the same sign.
    assert p.spin[0] == p.spin[2] and p.spin[1] == p.spin[3] and p.spin[0] == -p.spin[1]


def test_hover_keyframe_is_weight_over_four():
    model = build_model(None)
    p = vehicle_params(model)
    ctrl = model.key("hover").ctrl
    # The keyframe is written with 7 digits in the XML: 1e-6 N relative to 0.066 N.
    np.testing.assert_allclose(ctrl, p.mass * p.gravity / 4, rtol=1e-6)
    # Holding it, the vehicle barely moves: less than 1 mm in 1 s (the 1e-6 rounding).
    sim = Sim(model, np.random.default_rng(0))
    sim.reset(np.array([0.0, 0.0, 1.0]))
    for _ in range(100):
        sim.step(ctrl, 5)
    assert np.linalg.norm(sim.data.qpos[:3] - [0, 0, 1]) < 1e-3


def test_allocation_matrix_has_full_rank_and_mix_inverts_it():
    p = vehicle_params(build_model(None))
    a = p.allocation
    assert np.linalg.matrix_rank(a) == 4
    wrench = np.array([p.mass * p.gravity, 1e-4, -2e-4, 1e-5])
    f = p.mix(wrench[0], wrench[1:])
    assert np.all((f > p.thrust_min) & (f < p.thrust_max))
    # Unsaturated: the mixed thrusts give back the wrench to rounding.
    np.testing.assert_allclose(a @ f, wrench, rtol=1e-12, atol=1e-15)
    # Saturated by a large yaw demand: thrusts stay in range, and roll/pitch torques and
    # collective thrust are kept (yaw is given up first).
    big_yaw = np.array([p.mass * p.gravity, 1e-4, -2e-4, 1.0])
    f = p.mix(big_yaw[0], big_yaw[1:])
    assert np.all((f >= p.thrust_min) & (f <= p.thrust_max))
    np.testing.assert_allclose((a @ f)[:3], big_yaw[:3], rtol=1e-9, atol=1e-15)
    # Each motor's gear in the MJCF is (0 0 1 0 0 +-k) as the allocation assumes.
    model = build_model(None)
    for name in MOTORS:
        g = model.actuator(name).gear
        assert np.allclose(g[:5], [0, 0, 1, 0, 0]) and abs(g[5]) == p.torque_coeff


def test_heightfield_matches_terrain_placement():
    terrain = make_terrain("diagonal", np.random.default_rng(0))
    model = build_model(terrain)
    g = model.geom("terrain")
    hf = model.hfield("terrain")
    assert (int(hf.nrow[0]), int(hf.ncol[0])) == terrain.shape
    np.testing.assert_allclose(hf.size[:2], np.array(terrain.size) / 2)
    np.testing.assert_allclose(g.pos, [*terrain.centre, terrain.heights.min()])
    data = np.asarray(model.hfield_data)
    assert data.min() == 0.0 and data.max() == pytest.approx(1.0)


def test_divergence_is_raised_not_silently_reset():
    sim = Sim(build_model(None), np.random.default_rng(0))
    sim.reset(np.array([0.0, 0.0, 2.0]))
    # A huge body torque makes qacc blow up; MuJoCo would reset to t = 0 and carry on.
    sim.data.xfrc_applied[sim.body, 3:] = 1e30
    with pytest.raises(SimDivergence, match="BADQACC"):
        sim.step(sim.hover_ctrl, 5)
    # A NaN motor command is a MuJoCo BADCTRL warning.
    sim.reset(np.array([0.0, 0.0, 2.0]))
    with pytest.raises(SimDivergence, match="BADCTRL"):
        sim.step(np.array([np.nan, 0.06, 0.06, 0.06]), 5)
    # A huge but finite control is only clamped by ctrlrange, not a divergence.
    sim.reset(np.array([0.0, 0.0, 2.0]))
    sim.step(np.full(4, 1e6), 5)
    np.testing.assert_allclose(sim.data.actuator_force, sim.model.actuator_ctrlrange[:, 1])


def test_mujoco_rangefinder_site_points_down():
    model = build_model(make_terrain("hills", np.random.default_rng(0)))
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("hover").id)
    data.qpos[2] = 3.0
    mujoco.mj_forward(model, data)
    z_axis = data.site_xmat[model.site("rangefinder").id].reshape(3, 3)[:, 2]
    np.testing.assert_allclose(z_axis, [0, 0, -1], atol=1e-12)


def test_motor_fault_perturbs_hover():
    sim = Sim(build_model(None), np.random.default_rng(0))
    sim.reset(np.array([0.0, 0.0, 2.0]))
    with pytest.raises(ValueError):
        sim.set_motor_fault(np.array([1.2, 1, 1, 1]))
    # Motor 1 at 80 %: the hover thrusts now roll and pitch the vehicle within 0.2 s.
    sim.set_motor_fault(np.array([0.8, 1.0, 1.0, 1.0]))
    for _ in range(20):
        sim.step(sim.hover_ctrl, 5)
    assert np.linalg.norm(sim.data.qvel[3:5]) > 0.1
    np.testing.assert_allclose(sim.data.actuator_force, sim.hover_ctrl * [0.8, 1, 1, 1])
