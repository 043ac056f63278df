"""Noise models (range-dependent R, odometry noise density) and first-estimate Jacobians.

Both are options of the soft-core and of the float64 reference filter; the two must agree.
"""
from __future__ import annotations

import numpy as np
import pytest

from ekf_fpga_slam.accelerator.config import AcceleratorConfig
from ekf_fpga_slam.accelerator.machine import Accelerator
from ekf_fpga_slam.bags.sim import SimConfig, simulate
from ekf_fpga_slam.errors import ConfigError, ModelError
from ekf_fpga_slam.evaluation.offline import run_reference
from ekf_fpga_slam.evaluation.pipeline import run_pipeline
from ekf_fpga_slam.models import (
    OdometryNoise,
    inverse_measurement,
    measurement_model,
)
from ekf_fpga_slam.protocol import Operation, Predict, Reply, Request, Update
from ekf_fpga_slam.softcore.config import SoftCoreConfig
from ekf_fpga_slam.softcore.core import SoftCore

BASE = dict(range_std=0.05, bearing_std=0.01, v_std=0.05, omega_std=0.02)


def test_R_at_grows_with_the_range() -> None:
    cfg = SoftCoreConfig(**BASE, range_std_per_m=0.1)
    R = cfg.R_at(np.array([0.0, 2.0, 10.0]))
    assert R.shape == (3, 2, 2)
    np.testing.assert_allclose(R[:, 0, 0], [0.05 ** 2, 0.05 ** 2 + 0.2 ** 2, 0.05 ** 2 + 1.0])
    np.testing.assert_allclose(R[:, 1, 1], 0.01 ** 2)
    assert np.all(R[:, 0, 1] == 0.0) and np.all(R[:, 1, 0] == 0.0)
    np.testing.assert_array_equal(SoftCoreConfig(**BASE).R_at(7.0), SoftCoreConfig(**BASE).R)


def test_negative_growth_is_refused() -> None:
    with pytest.raises(ConfigError, match=r'range_std_per_m must be >= 0, not -0\.1'):
        SoftCoreConfig(**BASE, range_std_per_m=-0.1)
    w = simulate(SimConfig(landmarks=5, duration=2, seed=1))
    with pytest.raises(ConfigError, match=r'range_std_per_m must be in \[0.0, 10.0\], not -0\.1'):
        run_reference(w.to_input_bag(), {**w.params(), 'range_std_per_m': -0.1})
    with pytest.raises(ConfigError, match=r'known_gate_confidence must be in \[0.0, 0.999999\], '
                                          r'not 1\.0'):
        run_reference(w.to_input_bag(), {**w.params(), 'known_gate_confidence': 1.0})


def _far_outlier(per_m: float) -> int:
    """Observe a landmark 8 m away, then again 0.6 m too far; return the updates applied."""
    cfg = SoftCoreConfig(**BASE, range_std_per_m=per_m, known_gate_confidence=0.99)
    core = SoftCore(cfg, epoch=1)
    acc = Accelerator(AcceleratorConfig(capacity=4), cfg.mu_v0, cfg.Sigma_vv0)
    core.on_odom(0, 0.0, 0.0)
    core.on_frame(10_000_000, np.array([[8.0, 0.0, 0.0]]), np.array([1]))
    core.run_with(acc.handle)
    core.on_frame(20_000_000, np.array([[8.6, 0.0, 0.0]]), np.array([1]))
    core.run_with(acc.handle)
    return core.totals.updates


def test_gate_uses_the_noise_at_the_predicted_range() -> None:
    # σ_r(8 m) = 0.05 m without growth: 0.6 m is 12 σ, refused; with 0.1/m it is 0.75 σ
    assert _far_outlier(0.0) == 0
    assert _far_outlier(0.1) == 1


def test_odometry_noise_density() -> None:
    # the density terms add variance ∝ dt to Q: two half steps add what one step adds
    d = OdometryNoise(v_density=0.3, omega_density=0.4)
    one = d.motion(np.zeros(3), 0.0, 0.0, 1.0, 0.02).Q
    half = d.motion(np.zeros(3), 0.0, 0.0, 0.5, 0.02).Q
    np.testing.assert_allclose(2.0 * half, one)
    np.testing.assert_allclose(one[2, 2], 0.4 ** 2)
    with pytest.raises(ModelError, match=r'v_density must be finite and >= 0, not -1\.0'):
        OdometryNoise(v_density=-1.0)
    with pytest.raises(ConfigError, match=r'omega_density must be >= 0, not -0\.5'):
        SoftCoreConfig(**BASE, omega_density=-0.5)


@pytest.mark.parametrize(('per_m', 'fej', 'density', 'q_f'), [
    (0.0, False, False, 0.0), (0.03, False, False, 0.0), (0.0, True, False, 0.0),
    (0.03, True, True, 0.0), (0.0, False, False, 1e-3)])
def test_pipeline_equals_the_float64_reference(per_m: float, fej: bool, density: bool,
                                               q_f: float) -> None:
    # the soft-core + accelerator and the reference filter use the same models
    w = simulate(SimConfig(landmarks=25, duration=20, seed=2))
    params = {**w.params(), 'range_std_per_m': per_m, 'first_estimate_jacobians': fej,
              'landmark_noise_density': q_f}
    if density:
        params.update(v_density=0.02, omega_density=0.01, v_density_per_v=0.05,
                      omega_density_per_omega=0.05)
    ref = run_reference(w.to_input_bag(), params)
    run = run_pipeline(w.to_input_bag(), params, precision='float64')
    np.testing.assert_allclose(run.estimates.poses.poses[-1], ref.ekf.mu[:3], atol=1e-7)
    np.testing.assert_allclose(run.estimates.poses.cov[-1], ref.ekf.Sigma[:3, :3], atol=1e-9)
    order = np.argsort(ref.estimates.final_map.ids)
    mine = np.argsort(run.estimates.final_map.ids)
    np.testing.assert_allclose(run.estimates.final_map.xy[mine],
                               ref.estimates.final_map.xy[order], atol=1e-7)


def test_first_estimate_jacobians_change_the_linearisation_only() -> None:
    w = simulate(SimConfig(landmarks=25, duration=20, seed=2))
    base = run_reference(w.to_input_bag(), w.params())
    fej = run_reference(w.to_input_bag(), {**w.params(), 'first_estimate_jacobians': True})
    # a different filter (not the same numbers) that tracks as well
    assert not np.allclose(base.ekf.Sigma[:3, :3], fej.ekf.Sigma[:3, :3], rtol=1e-6)
    assert np.linalg.norm(fej.ekf.mu[:2] - w.truth.poses[-1, :2]) < 0.3
    assert fej.updates == base.updates and fej.augments == base.augments


def _one_update_then_predict(fej: bool, max_shift: float = 1.0) -> list[Operation]:
    """Augment, update (moves the pose), predict; return the Predict and Update ops sent."""
    cfg = SoftCoreConfig(**BASE, first_estimate_jacobians=fej, observability_constrained=False,
                         init_yaw_std=0.2,
                         fej_max_shift=max_shift, known_gate_confidence=0.0)
    core = SoftCore(cfg, epoch=1)
    acc = Accelerator(AcceleratorConfig(capacity=4, precision='float64'), cfg.mu_v0,
                      cfg.Sigma_vv0)
    sent: list[Operation] = []

    def handle(req: Request) -> Reply:
        if isinstance(req.op, Predict | Update):
            sent.append(req.op)
        return acc.handle(req)

    core.on_odom(0, 1.0, 0.1)
    core.on_frame(100_000_000, np.array([[3.0, 1.0, 0.0]]), np.array([1]))
    core.run_with(handle)
    core.on_frame(200_000_000, np.array([[2.8, 1.3, 0.0]]), np.array([1]))
    core.run_with(handle)
    core.on_odom(300_000_000, 1.0, 0.1)
    core.run_with(handle)
    return sent


def test_fej_uses_the_predicted_pose_and_the_first_estimate() -> None:
    plain, fej = _one_update_then_predict(False), _one_update_then_predict(True)
    kinds = [type(o).__name__ for o in fej]
    assert kinds == [type(o).__name__ for o in plain] == ['Predict', 'Predict', 'Update',
                                                          'Predict']
    p1, p2, up, p3 = fej
    assert isinstance(p2, Predict) and isinstance(up, Update) and isinstance(p3, Predict)
    # the update's Jacobians: at the frame's predicted pose and the first estimate
    sensor = SoftCoreConfig(**BASE).sensor
    assert isinstance(p1, Predict)
    lm0 = inverse_measurement(p1.mu_v, np.array([np.hypot(3.0, 1.0), np.arctan2(1.0, 3.0)]),
                              sensor).landmark
    mm = measurement_model(p2.mu_v, lm0, sensor)
    np.testing.assert_allclose(up.Hv, mm.Hv, atol=1e-12)
    np.testing.assert_allclose(up.Hf, mm.Hf, atol=1e-12)
    # the next F: the last predicted pose p2.mu_v in place of the updated one
    np.testing.assert_allclose(p3.F[0, 2], -(p3.mu_v[1] - p2.mu_v[1]), atol=1e-12)
    np.testing.assert_allclose(p3.F[1, 2], p3.mu_v[0] - p2.mu_v[0], atol=1e-12)
    pp2, pp3 = plain[1], plain[3]
    assert isinstance(pp3, Predict) and not np.isclose(pp3.F[0, 2], p3.F[0, 2])
    # without an update in between, F is the textbook one
    assert isinstance(pp2, Predict)
    np.testing.assert_allclose(p2.F, pp2.F, atol=1e-15)


def test_fej_relinearises_after_a_large_shift() -> None:
    # with a tiny fej_max_shift the update's correction counts as large: the update is
    # linearised at the latest estimates and the next F is the textbook one
    plain, guarded = _one_update_then_predict(False), _one_update_then_predict(True, 1e-6)
    for a, b in zip(plain, guarded, strict=True):
        assert type(a) is type(b)
        if isinstance(a, Predict) and isinstance(b, Predict):
            np.testing.assert_allclose(b.F, a.F, atol=1e-12)
        if isinstance(a, Update) and isinstance(b, Update):
            np.testing.assert_allclose(b.Hv, a.Hv, atol=1e-12)
            np.testing.assert_allclose(b.Hf, a.Hf, atol=1e-12)
    with pytest.raises(ConfigError, match=r'fej_max_shift must be > 0, not 0\.0'):
        SoftCoreConfig(**BASE, fej_max_shift=0.0)
