"""Range noise growing with the range (``range_std_per_m``): soft-core and reference."""
from __future__ import annotations

import numpy as np
import pytest

from ekf_fpga_slam.accelerator.config import AcceleratorConfig
from ekf_fpga_slam.accelerator.machine import Accelerator
from ekf_fpga_slam.bags.sim import SimConfig, simulate
from ekf_fpga_slam.errors import ConfigError
from ekf_fpga_slam.evaluation.offline import run_reference
from ekf_fpga_slam.evaluation.pipeline import run_pipeline
from ekf_fpga_slam.softcore.core import SoftCore, SoftCoreConfig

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
    with pytest.raises(ConfigError, match=r'range_std_per_m must be >= 0, not -0\.1'):
        run_reference(w.to_input_bag(), {**w.params(), 'range_std_per_m': -0.1})
    with pytest.raises(ConfigError, match=r'known_gate_confidence must be in \[0, 1\), not 1\.0'):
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


@pytest.mark.parametrize('per_m', [0.0, 0.03])
def test_pipeline_equals_the_float64_reference(per_m: float) -> None:
    w = simulate(SimConfig(landmarks=25, duration=20, seed=2))
    params = {**w.params(), 'range_std_per_m': per_m}
    ref = run_reference(w.to_input_bag(), params)
    run = run_pipeline(w.to_input_bag(), params, precision='float64')
    np.testing.assert_allclose(run.estimates.poses.poses[-1], ref.ekf.mu[:3], atol=1e-7)
    np.testing.assert_allclose(run.estimates.poses.cov[-1], ref.ekf.Sigma[:3, :3], atol=1e-9)
    order = np.argsort(ref.estimates.final_map.ids)
    mine = np.argsort(run.estimates.final_map.ids)
    np.testing.assert_allclose(run.estimates.final_map.xy[mine],
                               ref.estimates.final_map.xy[order], atol=1e-7)
