"""The landmark random walk (``landmark_noise_density``, ``Predict.Qf``): validated, sent as
q·dt by the soft-core, applied to every landmark variance by every backend, and counted by
the timing model under its own key."""
from __future__ import annotations

import numpy as np
import pytest

from ekf_fpga_slam.accelerator.config import AcceleratorConfig
from ekf_fpga_slam.accelerator.machine import Accelerator
from ekf_fpga_slam.accelerator.schedule import predict_schedule
from ekf_fpga_slam.accelerator.timing import time_schedule
from ekf_fpga_slam.errors import ConfigError, ProtocolError
from ekf_fpga_slam.protocol import Augment, Predict, Request
from ekf_fpga_slam.reference import ReferenceEkf
from ekf_fpga_slam.softcore.config import SoftCoreConfig
from ekf_fpga_slam.softcore.core import SoftCore

R = np.diag([0.01, 0.0004])
GV = np.array([[1.0, 0.0, -0.5], [0.0, 1.0, 0.8]])
GZ = np.array([[0.9, -0.4], [0.4, 0.9]])


@pytest.mark.parametrize(('value', 'match'), [
    (-1e-9, r'Qf must be >= 0, not -1e-09'),
    (float('nan'), r'Qf must be finite, not nan'),
    ([1.0, 2.0], r'Qf must have shape \(\), not \(2,\)'),
])
def test_predict_refuses_a_bad_landmark_noise(value: object, match: str) -> None:
    with pytest.raises(ProtocolError, match=match):
        Predict(np.zeros(3), np.eye(3), np.zeros((3, 3)), value)  # type: ignore[arg-type]


def test_softcore_refuses_a_negative_density() -> None:
    with pytest.raises(ConfigError, match=r'landmark_noise_density must be >= 0, not -1.0'):
        SoftCoreConfig(range_std=0.1, bearing_std=0.01, v_std=0.1, omega_std=0.1,
                       landmark_noise_density=-1.0)


@pytest.mark.parametrize(('backend', 'precision'), [
    ('emulate', 'float32'), ('emulate', 'float64'), ('host', 'float32'),
    ('host', 'float64'), ('reference', 'float64')])
def test_every_backend_adds_qf_to_the_landmark_variances_only(backend: str,
                                                              precision: str) -> None:
    a = Accelerator(AcceleratorConfig(capacity=8, backend=backend, precision=precision),
                    np.zeros(3), np.diag([1e-4, 1e-4, 1e-5]))
    ref = ReferenceEkf(np.zeros(3), np.diag([1e-4, 1e-4, 1e-5]))
    for k in range(3):
        op = Augment(k, np.array([1.0 + k, 2.0 - k]), GV, GZ, R)
        a.apply(op)
        ref.apply(op)
    F = np.array([[1.0, 0.0, -0.05], [0.0, 1.0, 0.1], [0.0, 0.0, 1.0]])
    op = Predict(np.array([0.1, 0.0, 0.0]), F, np.eye(3) * 1e-6, 2.5e-3)
    before = a.covariance()
    res = a.apply(op)
    ref.apply(op)
    after = a.covariance()
    tol = 1e-6 if precision == 'float32' else 1e-12
    np.testing.assert_allclose(after, ref.Sigma, atol=tol)
    d = np.arange(3, 9)
    np.testing.assert_allclose(np.diag(after)[3:] - np.diag(before)[3:], 2.5e-3, atol=tol)
    off = after.copy()
    off[d, d] = before[d, d]                            # landmark block otherwise unchanged
    np.testing.assert_allclose(off[3:, 3:], before[3:, 3:], atol=tol)
    rep = res.report
    assert rep.flops['landmark_noise'] == 6
    # the same op without Qf schedules no landmark_noise step and no such FLOPs
    res0 = a.apply(Predict(np.array([0.1, 0.0, 0.0]), F, np.eye(3) * 1e-6))
    assert res0.report.flops['landmark_noise'] == 0


def test_landmark_noise_step_is_counted_from_the_schedule() -> None:
    cfg = AcceleratorConfig()
    m = 3 + 2 * 1000
    plain = time_schedule(predict_schedule(m, cfg.buffer), cfg)
    noisy = time_schedule(predict_schedule(m, cfg.buffer, landmark_noise=True), cfg)
    assert noisy.flops['landmark_noise'] == m - 3 and plain.flops['landmark_noise'] == 0
    assert {k: v for k, v in noisy.flops.items() if k != 'landmark_noise'} == \
        {k: v for k, v in plain.flops.items() if k != 'landmark_noise'}
    wb = cfg.word_bytes
    extra_r = sum(b.read_bytes for b in noisy.bank_bytes) - \
        sum(b.read_bytes for b in plain.bank_bytes)
    extra_w = sum(b.write_bytes for b in noisy.bank_bytes) - \
        sum(b.write_bytes for b in plain.bank_bytes)
    assert extra_r == extra_w == (m - 3) * wb      # each diagonal word read and written once
    assert noisy.cycles > plain.cycles


def test_softcore_sends_density_times_dt() -> None:
    cfg = SoftCoreConfig(range_std=0.1, bearing_std=0.01, v_std=0.1, omega_std=0.1,
                         landmark_noise_density=2e-4)
    core = SoftCore(cfg, epoch=1)
    accel = Accelerator(AcceleratorConfig(capacity=4), core.mu_v, core.Sigma_vv)
    sent: list[Request] = []

    def handle(req: Request):  # type: ignore[no-untyped-def]
        sent.append(req)
        return accel.handle(req)

    core.on_odom(1_000_000_000, 0.5, 0.1)
    core.run_with(handle)
    core.on_odom(1_250_000_000, 0.5, 0.1)
    core.run_with(handle)
    preds = [r.op for r in sent if isinstance(r.op, Predict)]
    assert preds and preds[-1].Qf == pytest.approx(2e-4 * 0.25)
