"""Epoch prediction: the odometry between frames is composed in the soft-core.

One Predict per frame (or per ``max_predict_period`` without frames) instead of one per
odometry message; the result equals per-sample prediction to rounding, and the soft-core
still gives one pose estimate per input.
"""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ekf_fpga_slam.accelerator.config import AcceleratorConfig
from ekf_fpga_slam.accelerator.machine import Accelerator
from ekf_fpga_slam.errors import ConfigError
from ekf_fpga_slam.models import measurement_model
from ekf_fpga_slam.protocol import Predict, Request
from ekf_fpga_slam.softcore.config import SoftCoreConfig
from ekf_fpga_slam.softcore.core import SoftCore

_MS = 1_000_000
LANDMARKS = np.array([[3.0, 1.0], [2.0, -2.0], [-1.0, 2.5], [4.0, 3.0]])


def _run(period: float, n_odom: int = 200, frame_every: int = 7, seed: int = 3,
         fej: bool = False) -> tuple[SoftCore, Accelerator, list[Request]]:
    cfg = SoftCoreConfig(range_std=0.05, bearing_std=0.01, v_std=0.1, omega_std=0.05,
                         v_density=0.01, max_predict_period=period,
                         first_estimate_jacobians=fej)
    core = SoftCore(cfg, epoch=1)
    acc = Accelerator(AcceleratorConfig(capacity=8, precision='float64', backend='emulate'),
                      cfg.mu_v0, cfg.Sigma_vv0)
    sent: list[Request] = []

    def handle(req: Request) -> object:
        sent.append(req)
        return acc.handle(req)

    rng = np.random.default_rng(seed)
    t = 0
    for k in range(n_odom):
        v, w = 0.5 + 0.2 * np.sin(k / 9), 0.3 * np.cos(k / 13)
        core.on_odom(t, v, w)
        core.run_with(handle)  # type: ignore[arg-type]
        t += int(rng.choice([10, 20, 20, 30])) * _MS
        if k % frame_every == frame_every - 1:
            z = np.array([measurement_model(core.mu_v, f, cfg.sensor).z for f in LANDMARKS])
            z = z + rng.normal(0.0, [0.05, 0.01], z.shape)
            xyz = np.column_stack([z[:, 0] * np.cos(z[:, 1]), z[:, 0] * np.sin(z[:, 1]),
                                   np.zeros(len(z))])
            core.on_frame(t - 5 * _MS, xyz, np.arange(len(z)))
            core.run_with(handle)  # type: ignore[arg-type]
    core.on_frame(t, np.zeros((0, 3)))  # a last (empty) frame sends what was composed
    core.run_with(handle)  # type: ignore[arg-type]
    return core, acc, sent


@pytest.mark.parametrize('fej', [False, True])
def test_composed_prediction_equals_per_sample(fej: bool) -> None:
    """Composing the odometry between frames changes the result only by rounding."""
    _, acc0, sent0 = _run(0.0, fej=fej)
    _, acc1, sent1 = _run(0.1, fej=fej)
    np.testing.assert_allclose(acc1.mean(), acc0.mean(), rtol=0, atol=1e-9)
    np.testing.assert_allclose(acc1.covariance(), acc0.covariance(), rtol=1e-8, atol=1e-13)
    n0 = sum(isinstance(r.op, Predict) for r in sent0)
    n1 = sum(isinstance(r.op, Predict) for r in sent1)
    assert n0 == 200 + 29 - 1 and n1 <= 2 * 29, (n0, n1)  # frames every ~0.14 s


def test_one_estimate_per_input() -> None:
    core, _, _ = _run(0.1, n_odom=60)
    # run_with drained everything: every input gave exactly one estimate, in stamp order
    est = core.take_estimates()
    assert len(est) == 60 + 60 // 7 + 1
    stamps = [e.stamp_ns for e in est]
    assert stamps == sorted(stamps)
    assert sum(e.frame for e in est) == 60 // 7 + 1
    assert core.take_estimates() == []
    # the last estimate is the state after the last input
    np.testing.assert_array_equal(est[-1].mu_v, core.mu_v)


def test_odometry_alone_is_sent_every_max_predict_period() -> None:
    cfg = SoftCoreConfig(range_std=0.05, bearing_std=0.01, v_std=0.1, omega_std=0.05,
                         max_predict_period=0.1)
    core = SoftCore(cfg, epoch=1)
    acc = Accelerator(AcceleratorConfig(capacity=4, precision='float64'), cfg.mu_v0,
                      cfg.Sigma_vv0)
    sent: list[Request] = []
    for k in range(101):                       # 1 s of odometry at 100 Hz
        core.on_odom(k * 10 * _MS, 1.0, 0.2)
    while (req := core.next_request()) is not None:
        sent.append(req)
        core.on_reply(acc.handle(req))
    predicts = [r for r in sent if isinstance(r.op, Predict)]
    assert len(predicts) == 10                 # every 0.1 s of composed motion
    assert [r.stamp_ns for r in predicts] == [(k + 1) * 100 * _MS for k in range(10)]
    # the composed predictions reach the per-sample pose
    np.testing.assert_allclose(acc.mean()[:3], core.mu_v, atol=1e-12)


@settings(max_examples=15, deadline=None)
@given(st.floats(0.0, 0.5), st.integers(2, 12))
def test_any_period_matches_per_sample(period: float, frame_every: int) -> None:
    _, acc0, _ = _run(0.0, n_odom=50, frame_every=frame_every)
    _, acc1, _ = _run(period, n_odom=50, frame_every=frame_every)
    np.testing.assert_allclose(acc1.covariance(), acc0.covariance(), rtol=1e-8, atol=1e-13)


def test_max_predict_period_refused_when_negative() -> None:
    with pytest.raises(ConfigError, match=r'max_predict_period must be >= 0, not -0\.1'):
        SoftCoreConfig(range_std=0.1, bearing_std=0.01, v_std=0.1, omega_std=0.1,
                       max_predict_period=-0.1)
