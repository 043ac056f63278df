"""Numerical health: a deliberately broken covariance is found, repaired and counted."""
from __future__ import annotations

import numpy as np
import pytest

from ekf_fpga_slam.accelerator.config import AcceleratorConfig
from ekf_fpga_slam.accelerator.health import (
    HealthConfig,
    HealthMonitor,
    check_blocks,
    sweep_symmetry,
)
from ekf_fpga_slam.accelerator.machine import Accelerator
from ekf_fpga_slam.errors import ConfigError, StateError
from ekf_fpga_slam.protocol import Augment, Predict, Request

R = np.diag([0.01, 0.0004])


def _accel(n: int = 4, backend: str = 'emulate', **health: object) -> Accelerator:
    a = Accelerator(AcceleratorConfig(capacity=8, backend=backend), np.zeros(3),
                    np.diag([1e-4, 1e-4, 1e-5]),
                    health=HealthConfig(**health))  # type: ignore[arg-type]
    for k in range(n):
        a.apply(Augment(k, (1.0 + k, 2.0 - k), np.array([[1, 0, -0.5], [0, 1, 0.8]]),
                        np.array([[0.9, -0.4], [0.4, 0.9]]), R))
    return a


def test_healthy_covariance_needs_no_repair() -> None:
    a = _accel()
    before = a.covariance()
    rep = a.check_health(sweep=True)
    assert rep is not None and rep.blocks == 5 and not rep.repaired and rep.non_finite == 0
    assert rep.min_eigenvalue > 0
    np.testing.assert_array_equal(a.covariance(), before)
    st = a.health.stats
    assert st.checks == 1 and st.sweeps == 1 and st.repairs == 0 and a.health_ok


def test_asymmetric_block_and_negative_variance_are_repaired_and_counted() -> None:
    a = _accel()
    S = a.store.Sigma
    S[5, 6] += 0.5 * float(S[5, 6] + 1e-3)      # landmark 1: asymmetric 2×2 block
    S[9, 9] = -1e-3                              # landmark 3: negative variance
    S[0, 1], S[1, 0] = 1e-5, -1e-5               # robot block asymmetric
    rep = a.check_health()
    assert rep is not None
    assert rep.symmetrised == 2 and rep.floored == 1 and rep.min_eigenvalue < 0
    C = a.covariance()
    assert C[5, 6] == C[6, 5] and C[0, 1] == C[1, 0] == 0.0
    floor = a.health.config.variance_floor
    for i in range(3, 11, 2):
        blk = C[i:i + 2, i:i + 2]
        assert np.linalg.eigvalsh(blk).min() >= floor * 0.99
    st = a.health.stats
    assert st.repairs == 1 and st.symmetrised == 2 and st.floored == 1 and st.loaded >= 1
    assert not a.health_ok and 'repaired' in st.last_problem
    values = st.values()
    assert values['health_repairs'] == 1 and values['health_min_eigenvalue'] < 0
    # a second check finds nothing left to repair
    rep2 = a.check_health()
    assert rep2 is not None and not rep2.repaired and st.repairs == 1


def test_whole_matrix_sweep_symmetrises_off_diagonal_blocks() -> None:
    a = _accel()
    S = a.store.Sigma
    S[3, 9] = float(S[9, 3]) + 0.01              # a cross-covariance pair out of step
    rep = sweep_symmetry(S, a.store.dim, a.health.config)
    assert rep.symmetrised == 1 and rep.max_asymmetry > 1e-3
    assert S[3, 9] == S[9, 3]
    assert sweep_symmetry(S, a.store.dim, a.health.config).symmetrised == 0


def test_without_repair_problems_are_counted_but_left() -> None:
    a = _accel(repair=False)
    a.store.Sigma[7, 7] = -1.0
    rep = check_blocks(a.store.Sigma, a.store.dim, a.health.config)
    assert rep.floored == 1 and rep.loaded == 1 and a.store.Sigma[7, 7] == -1.0


def test_non_finite_block_is_counted_as_unrepairable() -> None:
    a = _accel()
    a.store.Sigma[3, 4] = np.nan
    rep = a.check_health()
    assert rep is not None and rep.non_finite == 1 and a.health.stats.non_finite == 1
    assert not a.health_ok


def test_checks_run_every_k_applied_requests() -> None:
    a = _accel(n=2, every_ops=3, sweep_every=2)
    F = np.eye(3)
    for seq in range(1, 8):
        a.handle(Request(seq, 1, Predict(np.zeros(3), F, np.eye(3) * 1e-6)))
    assert a.health.stats.checks == 2 and a.health.stats.sweeps == 1
    assert a.health.due(9) and not a.health.due(10)
    assert not HealthMonitor(HealthConfig(every_ops=0)).due(5)


@pytest.mark.parametrize(('field', 'value', 'match'), [
    ('every_ops', -1, 'every_ops must be an integer >= 0, not -1'),
    ('variance_floor', 0.0, 'variance_floor must be a finite number > 0, not 0.0'),
    ('asym_tol', float('nan'), 'asym_tol must be a finite number > 0, not nan'),
    ('repair', 1, 'repair must be a bool, not 1'),
])
def test_health_config_is_validated(field: str, value: object, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        HealthConfig(**{field: value})  # type: ignore[arg-type]


def test_host_backend_checks_its_blocks_without_repairing_a_healthy_state() -> None:
    a = _accel(backend='host')
    before = a.covariance()
    rep = a.check_health()
    assert rep is not None and rep.blocks == 5 and not rep.repaired and rep.min_eigenvalue > 0
    np.testing.assert_array_equal(a.covariance(), before)
    st = a.health.stats
    assert st.checks == 1 and st.sweeps == 0 and st.repairs == 0 and a.health_ok


def test_host_backend_floors_a_negative_variance_and_a_broken_robot_block() -> None:
    a = _accel(backend='host')
    host = a._host_store()
    assert host is not None
    add = np.zeros((4, 2))
    add[2, 1] = -float(host.marginals([2])[0, 1, 1]) - 1e-3   # landmark 2: variance −1e-3
    host.add_to_variances(np.array([0.0, 0.0, -2e-5]), add)    # robot yaw variance −1e-5
    rep = a.check_health()
    assert rep is not None and rep.floored == 2 and rep.min_eigenvalue < 0
    floor = a.health.config.variance_floor
    C = a.covariance()
    for i in (0, *range(3, 11, 2)):
        w = 3 if i == 0 else 2
        assert np.linalg.eigvalsh(C[i:i + w, i:i + w]).min() >= floor * 0.99
    np.testing.assert_array_equal(a.store.Sigma[:3, :3], host.Svv.astype(a.store.Sigma.dtype))
    st = a.health.stats
    assert st.repairs == 1 and not a.health_ok and 'repaired' in st.last_problem
    rep2 = a.check_health()
    assert rep2 is not None and not rep2.repaired and st.repairs == 1


def test_host_repair_is_exact_with_downdates_pending() -> None:
    a = Accelerator(AcceleratorConfig(capacity=8, backend='host'), np.zeros(3),
                    np.diag([1e-4, 1e-4, 1e-5]))
    from ekf_fpga_slam.accelerator.host import HostBackend, HostStore
    assert isinstance(a.backend, HostBackend)
    a.backend.host = HostStore(8, 'float64', fuse=3, mu_v=np.zeros(3),
                               Sigma_vv=np.diag([1e-4, 1e-4, 1e-5]))
    host = a.backend.host
    for k in range(3):
        host.augment(np.array([1.0 + k, 2.0 - k]), np.array([[1, 0, -0.5], [0, 1, 0.8]]),
                     np.array([[0.9, -0.4], [0.4, 0.9]]), R, k)
    host.update(1, np.array([0.01, 0.0]), np.array([[-1.0, 0.0, 0.2], [0.1, -1.0, -1.0]]),
                np.array([[1.0, 0.0], [-0.1, 1.0]]), R)
    assert host.pending_rank == 2
    before = host.to_dense()
    add = np.array([[0.0, 1e-3], [2e-3, 0.0], [0.0, 0.0]])
    host.add_to_variances(np.array([1e-4, 0.0, 0.0]), add)
    expect = before + np.diag(np.concatenate([[1e-4, 0.0, 0.0], add.reshape(-1)]))
    np.testing.assert_allclose(host.to_dense(), expect, rtol=0, atol=1e-15)
    with pytest.raises(StateError, match=r'additions must have shapes \(3,\) and \(3, 2\)'):
        host.add_to_variances(np.zeros(3), np.zeros((2, 2)))


def test_host_checks_run_every_k_applied_requests() -> None:
    a = _accel(n=2, backend='host', every_ops=3)
    for seq in range(1, 8):
        a.handle(Request(seq, 1, Predict(np.zeros(3), np.eye(3), np.eye(3) * 1e-6)))
    assert a.health.stats.checks == 2 and a.health.stats.sweeps == 0
