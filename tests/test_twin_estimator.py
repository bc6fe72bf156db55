"""The PTAM + IMU Kalman filter: against filterpy, delayed fusion, and accuracy."""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter
from filterpy.kalman import predict as kf_predict
from filterpy.kalman import update as kf_update

from twin.estimator import (
    AttitudeSensor,
    EstimatorConfig,
    ImuSensor,
    PoseEstimator,
    PoseMeasurement,
    PtamSensor,
    quat_multiply,
)
from vehicle.rotations import quat_from_rotvec, quat_to_matrix

DT = 0.02
G = np.array([0.0, 0.0, -9.81])


def test_matches_filterpy_kalmanfilter_without_delay():
    # STYLE 5: the hand-written predict and update, against filterpy's own
    # KalmanFilter object, to 1e-12 (float rounding of the same products).
    cfg = EstimatorConfig(ptam_delay=0.0)
    est = PoseEstimator(cfg, DT)
    est.initialise(0.0, np.array([0.1, -0.2, 1.0]))
    kf = KalmanFilter(dim_x=6, dim_z=3, dim_u=3)
    kf.x, kf.P = est.x.copy(), est.P.copy()
    kf.F, kf.B, kf.Q, kf.H, kf.R = est.F, est.B, est.Q, est.H, est.R
    rng = np.random.default_rng(0)
    for k in range(200):
        u = rng.normal(0, 1, 3)
        est.predict(u)
        kf.predict(u=u)
        if k % 3 == 0:
            z = rng.normal(0, 0.1, 3)
            est.correct(PoseMeasurement(est.t, z))
            kf.update(z)
        np.testing.assert_allclose(est.x, kf.x, rtol=0, atol=1e-12)
        np.testing.assert_allclose(est.P, kf.P, rtol=0, atol=1e-12)
    # And the written-out predict is filterpy.kalman.predict.
    x, p = kf_predict(est.x, est.P, est.F, est.Q, np.ones(3), est.B)
    x2, p2 = est._predict(est.x, est.P, np.ones(3))
    np.testing.assert_allclose(x, x2, atol=1e-15)
    np.testing.assert_allclose(p, p2, atol=1e-15)


def test_the_written_out_update_is_filterpys_bit_for_bit():
    # The estimator's update is filterpy.kalman.update written out (twin/estimator.py says
    # why): the same products in the same order, so equal to the last bit, no tolerance
    # (a seeded twin flight's files must not change with it).
    est = PoseEstimator(EstimatorConfig(), DT)
    rng = np.random.default_rng(2)
    for _ in range(50):
        a = rng.normal(0, 1, (6, 6))
        x, p, z = rng.normal(0, 1, 6), a @ a.T + 1e-3 * np.eye(6), rng.normal(0, 1, 3)
        want, got = kf_update(x, p, z, est.R, est.H), est._update(x, p, z)
        assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])


def test_late_pose_equals_on_time_pose():
    # Fusing a pose captured 40 ms ago and re-predicting must equal fusing it on time: the
    # filter is linear and the inputs are replayed exactly (1e-12: rounding only).
    cfg = EstimatorConfig()
    late, on_time = PoseEstimator(cfg, DT), PoseEstimator(cfg, DT)
    for e in (late, on_time):
        e.initialise(0.0, np.zeros(3))
    rng = np.random.default_rng(1)
    inputs = rng.normal(0, 1, (30, 3))
    z = np.array([0.05, -0.02, 0.01])
    for k, u in enumerate(inputs):
        if k == 10:
            on_time.correct(PoseMeasurement(on_time.t, z))
            t_capture = on_time.t
        late.predict(u)
        on_time.predict(u)
        if k == 10 + 1:  # two ticks later (40 ms at 50 Hz)
            late.correct(PoseMeasurement(t_capture, z))
    np.testing.assert_allclose(late.x, on_time.x, atol=1e-12)
    np.testing.assert_allclose(late.P, on_time.P, atol=1e-12)


def _fly_synthetic(cfg: EstimatorConfig, seed: int, seconds: float = 40.0):
    """A vehicle circling with a tilt, sensed by the twin's sensor models; returns the
    estimator's and PTAM's position errors, (n, 3) each, after a 2 s burn-in."""
    rng = np.random.default_rng(seed)
    ptam, att, imu = PtamSensor(cfg, rng), AttitudeSensor(cfg, rng), ImuSensor(cfg, rng)
    est = PoseEstimator(cfg, DT)
    est.initialise(0.0, np.array([1.0, 0.0, 2.0]), np.array([0.0, 1.0, 0.0]))
    est_err, ptam_err = [], []
    r_prev = np.eye(3)
    for k in range(1, int(seconds / DT)):
        t = k * DT
        pos = np.array([np.cos(t), np.sin(t), 2.0 + 0.1 * np.sin(0.5 * t)])
        acc = np.array([-np.cos(t), -np.sin(t), -0.025 * np.sin(0.5 * t)])
        q = quat_from_rotvec(np.array([0.1 * np.sin(t), 0.1 * np.cos(t), 0.3 * t]))
        r = quat_to_matrix(q)
        accel, _ = imu.read(r.T @ (acc - G), np.zeros(3))
        est.predict(est.world_acceleration(accel, r_prev))
        r_prev = quat_to_matrix(att.read(q, DT))
        ptam.capture(t, pos)
        for m in ptam.deliver(t):
            ptam_err.append(m.position - np.array([np.cos(m.t_capture), np.sin(m.t_capture),
                                                   2.0 + 0.1 * np.sin(0.5 * m.t_capture)]))
            est.correct(m)
        if t > 2.0:
            est_err.append(est.position - pos)
    return np.array(est_err), np.array(ptam_err)


@pytest.mark.parametrize("drift,ratio", [(0.0, 0.6), (0.005, 0.9)])
def test_position_error_below_raw_ptam_noise(drift, ratio):
    # The filter must beat the raw PTAM fixes it is fed. Measured: 0.42 of the PTAM RMS
    # without drift; 0.75 with the default drift, which both share and no filter can see
    # (40 s, 3 seeds: the RMS values are known to ~5 %, hence the margins).
    cfg = EstimatorConfig(ptam_drift=drift)
    est_err, ptam_err = zip(*(_fly_synthetic(cfg, seed) for seed in range(3)), strict=True)
    est_rms = np.sqrt(np.mean(np.concatenate(est_err) ** 2))
    ptam_rms = np.sqrt(np.mean(np.concatenate(ptam_err) ** 2))
    assert est_rms < ratio * ptam_rms, (est_rms, ptam_rms)


def test_ptam_is_late_noisy_and_at_its_rate():
    cfg = EstimatorConfig(ptam_drift=0.0)
    ptam = PtamSensor(cfg, np.random.default_rng(0))
    got = []
    for k in range(500):  # 10 s at 50 Hz
        t = k * DT
        ptam.capture(t, np.zeros(3))
        for m in ptam.deliver(t):
            got.append((t, m))
    delays = np.array([t - m.t_capture for t, m in got])
    # Delivered no earlier than the latency, and within one control tick after it.
    assert np.all(delays >= cfg.ptam_delay - 1e-9) and np.all(delays < cfg.ptam_delay + DT)
    # 30 Hz over 10 s, sampled on 50 Hz ticks: 300 frames (+-1 at the ends).
    assert abs(len(got) - 300) <= 2
    noise = np.array([m.position for _, m in got])
    assert np.std(noise) == pytest.approx(cfg.ptam_sigma, rel=0.1)


def test_attitude_error_is_small_and_bounded():
    cfg = EstimatorConfig()
    att = AttitudeSensor(cfg, np.random.default_rng(0))
    q_true = quat_from_rotvec(np.array([0.1, -0.2, 1.0]))
    errs = []
    for _ in range(5000):
        q = att.read(q_true, DT)
        # Angle of q_true^-1 q.
        conj = q_true * np.array([1, -1, -1, -1])
        errs.append(2 * np.arccos(min(1.0, abs(quat_multiply(conj, q)[0]))))
    errs = np.array(errs)
    # Three axes of std sigma: the angle's RMS is sqrt(3) sigma (+-20 % over ~100 tau).
    assert np.sqrt(np.mean(errs**2)) == pytest.approx(np.sqrt(3) * cfg.attitude_sigma, rel=0.2)


def test_config_is_validated():
    with pytest.raises(ValueError):
        EstimatorConfig(ptam_sigma=0)
    with pytest.raises(ValueError):
        EstimatorConfig(ptam_delay=0.5, history=0.25)
