"""The float64 reference EKF-SLAM: consistency on an in-memory world, and its operations."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import chi2

from ekf_fpga_slam.errors import NumericalError, StateError
from ekf_fpga_slam.models import SensorPose, angle_diff, motion_model, wrap_angle
from ekf_fpga_slam.protocol import Delete, Update
from ekf_fpga_slam.reference import ReferenceEkf

V_STD, W_STD = 0.05, 0.03
RANGE_STD, BEARING_STD = 0.1, 0.01
R = np.diag([RANGE_STD**2, BEARING_STD**2])
SENSOR = SensorPose(0.1, 0.0, 0.0)


def run_world(seed: int, steps: int, dt: float = 0.1) -> tuple[list[float], float, float]:
    """Drive a circle among 30 landmarks; return pose NEES per step and final error/σ."""
    rng = np.random.default_rng(seed)
    landmarks = rng.uniform(-8.0, 8.0, size=(30, 2))
    truth = np.array([0.0, -5.0, 0.0])
    ekf = ReferenceEkf(truth.copy(), np.diag([1e-6, 1e-6, 1e-6]))
    index: dict[int, int] = {}
    nees = []
    for _ in range(steps):
        v_cmd, w_cmd = 1.0, 0.2
        # the robot moves with noisy velocities held over dt; odometry reports the commands
        v_true = v_cmd + rng.normal(0.0, V_STD)
        w_true = w_cmd + rng.normal(0.0, W_STD)
        truth = motion_model(truth, v_true, w_true, dt).mu_v
        ekf.predict(v_cmd, w_cmd, dt, V_STD, W_STD)
        for j, lm in enumerate(landmarks):
            c, s = math.cos(truth[2]), math.sin(truth[2])
            sx, sy = truth[0] + c * SENSOR.x, truth[1] + s * SENSOR.x
            r = math.hypot(lm[0] - sx, lm[1] - sy)
            b = wrap_angle(math.atan2(lm[1] - sy, lm[0] - sx) - truth[2])
            if r > 6.0 or abs(b) > math.radians(70):
                continue
            z = np.array([r + rng.normal(0, RANGE_STD), b + rng.normal(0, BEARING_STD)])
            if j in index:
                ekf.update(index[j], z, R, SENSOR)
            else:
                index[j] = ekf.augment(z, R, j, SENSOR)
        e = ekf.mu_v - truth
        e[2] = angle_diff(ekf.mu_v[2], truth[2])
        nees.append(float(e @ np.linalg.solve(ekf.Sigma[:3, :3], e)))
    err = float(np.hypot(*(ekf.mu_v[:2] - truth[:2])))
    sigma = math.sqrt(max(np.linalg.eigvalsh(ekf.Sigma[:2, :2])))
    return nees, err, sigma


def test_reference_filter_is_consistent():
    """Monte Carlo NEES: the run-averaged pose NEES lies in the 95 % χ² band of R runs.

    Errors of one run are strongly correlated in time, so the band is that of the average
    over R independent runs (χ²(3R)/R), applied to the time-mean of that average.
    """
    runs, steps = 20, 200
    results = [run_world(seed, steps) for seed in range(runs)]
    anees = np.mean([r[0] for r in results], axis=0)
    lo, hi = chi2.ppf([0.025, 0.975], 3 * runs) / runs
    mean = float(np.mean(anees))
    assert lo <= mean <= hi, f'mean NEES {mean:.2f} outside [{lo:.2f}, {hi:.2f}]'
    inside = float(np.mean((anees >= lo) & (anees <= hi)))
    assert inside >= 0.9, f'only {inside:.0%} of steps inside the band'
    for _nees, err, sigma in results[:5]:
        assert err < 3.0 * sigma, f'final position error {err:.3f} m >= 3σ = {3 * sigma:.3f} m'


def test_covariance_stays_symmetric_positive_definite():
    ekf = ReferenceEkf(np.zeros(3), np.eye(3) * 1e-4)
    for k in range(5):
        ekf.augment(np.array([2.0 + k, 0.3 * k]), R, k)
    for _ in range(20):
        ekf.predict(0.5, 0.1, 0.1, V_STD, W_STD)
        for i in range(5):
            ekf.update(i, np.array([2.0 + i, 0.3 * i]), R)
    np.testing.assert_array_equal(ekf.Sigma, ekf.Sigma.T)
    assert np.all(np.linalg.eigvalsh(ekf.Sigma) > 0)


def test_augment_cross_covariance_is_gv_sigma():
    ekf = ReferenceEkf(np.zeros(3), np.diag([0.1, 0.2, 0.05]))
    i = ekf.augment(np.array([3.0, 0.5]), R, 7)
    assert (i, ekf.ids) == (0, [7])
    c, s = math.cos(0.5), math.sin(0.5)
    Gv = np.array([[1, 0, -3 * s], [0, 1, 3 * c]])
    np.testing.assert_allclose(ekf.Sigma[3:5, :3], Gv @ np.diag([0.1, 0.2, 0.05]))


def test_delete_moves_last_landmark_into_the_slot():
    ekf = ReferenceEkf(np.zeros(3), np.eye(3) * 1e-3)
    for k in range(3):
        ekf.augment(np.array([2.0 + k, 0.1 * k]), R, 10 + k)
    last = ekf.landmark(2)
    block = ekf.Sigma[7:9, 7:9].copy()
    ekf.apply(Delete(0))
    assert ekf.ids == [12, 11]
    np.testing.assert_array_equal(ekf.landmark(0), last)
    np.testing.assert_array_equal(ekf.Sigma[3:5, 3:5], block)


def test_update_rejects_unknown_feature_and_bad_s():
    ekf = ReferenceEkf(np.zeros(3), np.eye(3))
    with pytest.raises(StateError, match=r'feature index must be < 0, not 0'):
        ekf.update(0, np.array([1.0, 0.0]), R)
    ekf.augment(np.array([2.0, 0.0]), R)
    bad = Update(0, np.zeros(2), np.zeros((2, 3)), np.zeros((2, 2)), -np.eye(2))
    with pytest.raises(NumericalError, match='S must be positive definite'):
        ekf.apply(bad)
