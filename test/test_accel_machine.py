"""The Accelerator facade: sequencing, atomicity, replies, reports."""
from __future__ import annotations

import numpy as np
import pytest
from conftest import per_update

from ekf_fpga_slam.accelerator.config import AcceleratorConfig
from ekf_fpga_slam.accelerator.machine import Accelerator
from ekf_fpga_slam.errors import CapacityError, NumericalError, StateError
from ekf_fpga_slam.models import inverse_measurement, measurement_model, motion_model
from ekf_fpga_slam.protocol import (
    Augment,
    Delete,
    Predict,
    Read,
    Request,
    Reset,
    Status,
    Update,
)

MU0 = np.array([0.5, -0.3, 0.2])
S0 = np.diag([1e-3, 1e-3, 4e-4])
R = np.diag([0.01, 0.002])


def _augment(acc: Accelerator, xy, lid=0) -> Augment:
    pose = acc.pose()[0]
    z = measurement_model(pose, np.asarray(xy, float)).z
    inv = inverse_measurement(pose, z)
    return Augment(lid, inv.landmark, inv.Gv, inv.Gz, R)


def _update(acc: Accelerator, i: int) -> Update:
    pose = acc.pose()[0]
    mm = measurement_model(pose, acc.mean()[3 + 2 * i:5 + 2 * i])
    return Update(i, np.array([0.05, -0.01]), mm.Hv, mm.Hf, R)


def _snapshot(acc: Accelerator):
    return acc.covariance().copy(), acc.mean().copy(), acc.ids.copy(), acc.n_features


def _same(a, b) -> bool:
    return (np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
            and np.array_equal(a[2], b[2]) and a[3] == b[3])


@pytest.fixture
def acc() -> Accelerator:
    a = Accelerator(AcceleratorConfig(capacity=4), MU0, S0, accel_epoch=9)
    for k, xy in enumerate([(2.0, 1.0), (-1.0, 3.0), (0.5, -2.0)]):
        a.apply(_augment(a, xy, lid=10 + k))
    return a


def test_pose_and_landmarks(acc):
    mu, Svv = acc.pose()
    assert mu.dtype == np.float64 and mu.shape == (3,) and Svv.shape == (3, 3)
    assert np.allclose(mu, MU0, atol=1e-6)
    ids, xy, cov = acc.landmarks()
    assert list(ids) == [10, 11, 12]
    assert np.allclose(xy, [(2.0, 1.0), (-1.0, 3.0), (0.5, -2.0)], atol=1e-5)
    C = acc.covariance()
    for i in range(3):
        assert np.array_equal(cov[i], C[3 + 2 * i:5 + 2 * i, 3 + 2 * i:5 + 2 * i])


def test_sequencing(acc):
    r1 = acc.handle(Request(1, 5, Read()))
    assert r1.ok and r1.last_applied == 1 and r1.accel_epoch == 9 and r1.n_features == 3
    before = _snapshot(acc)
    dup = acc.handle(Request(1, 5, _update(acc, 0)))
    assert dup.status == Status.DUPLICATE and 'duplicate' in dup.error
    assert _same(before, _snapshot(acc))
    gap = acc.handle(Request(3, 5, Read()))
    assert gap.status == Status.OUT_OF_ORDER and 'seq must be 2, not 3' in gap.error
    ok = acc.handle(Request(2, 5, _update(acc, 0), read=(0, 2), marginals=True))
    assert ok.ok and ok.cycles > 0 and ok.emulated_s == pytest.approx(ok.cycles / 70e6)
    assert ok.ids == (10, 12) and ok.mu_f.shape == (2, 2)
    assert ok.Sigma_vf.shape == (2, 3, 2) and ok.Sigma_ff.shape == (2, 2, 2)
    C = acc.covariance()
    assert np.array_equal(ok.Sigma_vf[1], C[:3, 7:9])
    assert np.array_equal(ok.Sigma_ff[0], C[3:5, 3:5])
    # a new soft-core epoch restarts at 1
    assert acc.handle(Request(2, 6, Read())).status == Status.OUT_OF_ORDER
    assert acc.handle(Request(1, 6, Read())).ok and acc.last_applied == 1
    aug = acc.handle(Request(2, 6, _augment(acc, (3.0, 3.0), lid=99), read=(3,)))
    assert aug.ok and aug.new_index == 3 and aug.ids == (99,)


def test_rejected_ops_leave_the_state_exactly(acc):
    acc.handle(Request(1, 1, Read()))
    before = _snapshot(acc)
    bad = acc.handle(Request(2, 1, Update(7, [0, 0], np.zeros((2, 3)), np.eye(2), R)))
    assert bad.status == Status.REJECTED and 'feature index must be < 3, not 7' in bad.error
    assert _same(before, _snapshot(acc))
    notpd = Update(0, [0.1, 0.1], np.zeros((2, 3)), np.zeros((2, 2)), -np.eye(2))
    r = acc.handle(Request(3, 1, notpd))
    assert r.status == Status.REJECTED and 'S must be positive definite' in r.error
    assert _same(before, _snapshot(acc))
    acc.apply(_augment(acc, (4.0, 0.0), lid=13))
    before = _snapshot(acc)
    full = acc.handle(Request(4, 1, _augment(acc, (1.0, 1.0))))
    assert full.status == Status.CAPACITY and 'capacity 4, not 5' in full.error
    assert _same(before, _snapshot(acc))
    badread = acc.handle(Request(5, 1, Read(), read=(4,)))
    assert badread.status == Status.REJECTED and 'read index must be < 4' in badread.error
    assert acc.handle(Request(5, 1, Read())).status == Status.DUPLICATE


def test_apply_raises_typed_errors(acc):
    with pytest.raises(StateError, match='feature index must be < 3, not 3'):
        acc.apply(Delete(3))
    with pytest.raises(NumericalError, match='S must be positive definite'):
        acc.apply(Update(0, [0, 0], np.zeros((2, 3)), np.zeros((2, 2)), -np.eye(2)))
    with pytest.raises(NumericalError, match='Q must be positive semi-definite'):
        acc.apply(Predict(MU0, np.eye(3), -np.eye(3)))
    with pytest.raises(NumericalError, match='Sigma_vv must be positive definite'):
        acc.apply(Reset(MU0, np.zeros((3, 3))))
    with pytest.raises(NumericalError, match='must be finite in float32'):
        acc.apply(Predict(MU0 * 1e300, np.eye(3), np.zeros((3, 3))))
    acc.apply(_augment(acc, (4.0, 0.0)))
    with pytest.raises(CapacityError, match='capacity 4'):
        acc.apply(_augment(acc, (4.0, 1.0)))


def test_delete_compacts(acc):
    C, mu = acc.covariance(), acc.mean()
    res = acc.apply(Delete(0))
    assert res.n_features == 2 and list(acc.ids[:2]) == [12, 11]
    keep = [0, 1, 2, 7, 8, 5, 6]
    assert np.array_equal(acc.covariance(), C[np.ix_(keep, keep)])
    assert np.array_equal(acc.mean(), mu[keep])
    # O(n) traffic: the moved rows and columns, not the whole matrix
    assert res.report.read_bytes + res.report.write_bytes < 4 * 4 * 9 * 4
    acc.apply(Delete(1))
    assert acc.n_features == 1 and list(acc.ids[:1]) == [12]


def test_reports_and_margin(acc):
    acc = per_update(acc)                     # the paper's (6): one pass per update
    assert acc.iteration_report() is None and acc.real_time_margin_s() is None
    m = motion_model(acc.pose()[0], 0.5, 0.1, 0.1, 0.05, 0.02)
    p = acc.apply(Predict(m.mu_v, m.F, m.Q))
    u = acc.apply(_update(acc, 1))
    it = acc.iteration_report()
    assert it is not None and it.cycles == p.report.cycles + u.report.cycles
    assert acc.real_time_margin_s() == pytest.approx(1 / 14 - it.time_s)
    assert acc.last_report is u.report
    assert u.report.flops['6'] == 4 * 9 * 9 + 6 * 9
    assert p.report.flops['4'] == 30 * 3
    d = it.to_dict()
    assert d['flops']['total'] == it.total_flops and len(d['bank_bytes']) == 4
