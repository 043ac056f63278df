"""The ideal EKF (Jacobians at the truth): exact on noise-free data, consistent on noisy data."""
from __future__ import annotations

import dataclasses

import pytest

from ekf_fpga_slam.bags.sim import SimConfig, simulate
from ekf_fpga_slam.errors import BagError
from ekf_fpga_slam.evaluation.evaluate import evaluate
from ekf_fpga_slam.evaluation.ideal import run_ideal
from ekf_fpga_slam.evaluation.pipeline import run_pipeline


def _report(data, est):
    return evaluate(est, data.truth, data.truth_map, by_id=True).report


def test_noise_free_data_give_the_truth():
    cfg = SimConfig(landmarks=60, duration=20.0, seed=2, speed=1.5, range_std=1e-6,
                    bearing_std=1e-6, v_std=1e-6, omega_std=1e-6, init_pos_std=1e-6,
                    init_yaw_std=1e-6, sensor_x=0.2,
                    sensor_yaw=0.1)
    w = simulate(cfg)
    data = w.to_input_bag()
    rep = _report(data, run_ideal(data, w.params()))
    assert rep['pose']['ate_rmse_m'] < 1e-3
    assert rep['map']['landmark_rmse_m'] < 1e-3


def test_consistent_and_as_accurate_as_the_filter_on_a_small_world():
    w = simulate(SimConfig(landmarks=100, duration=25.0, seed=4, speed=1.5))
    data = w.to_input_bag()
    ideal = _report(data, run_ideal(data, w.params()))
    textbook = _report(data, run_pipeline(data, w.params(), backend='host',
                                          precision='float64', capacity=150).estimates)
    assert ideal['pose']['nees_share_in_95'] >= 0.9
    assert ideal['pose']['ate_rmse_m'] == pytest.approx(textbook['pose']['ate_rmse_m'],
                                                        rel=0.5)


def test_needs_the_truth():
    w = simulate(SimConfig(landmarks=10, duration=2.0, seed=0))
    data = w.to_input_bag()
    with pytest.raises(BagError, match=r'ideal EKF needs .*no true map'):
        run_ideal(dataclasses.replace(data, truth_map=None), w.params())
    with pytest.raises(BagError, match=r'ideal EKF needs .*no true poses'):
        run_ideal(dataclasses.replace(data, truth=None), w.params())
