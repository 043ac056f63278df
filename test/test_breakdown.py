"""Breakdown detection: a state that is no longer a filter's state is found and reported."""
from __future__ import annotations

import logging

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ekf_fpga_slam.accelerator.config import AcceleratorConfig
from ekf_fpga_slam.accelerator.health import HealthConfig, correction_excess
from ekf_fpga_slam.accelerator.machine import Accelerator
from ekf_fpga_slam.bags.streams import (
    DiagnosticRecord,
    Estimates,
    LandmarkMap,
    PoseSeries,
)
from ekf_fpga_slam.errors import ConfigError
from ekf_fpga_slam.evaluation.evaluate import breakdown_findings, evaluate, format_table
from ekf_fpga_slam.models import inverse_measurement, measurement_model
from ekf_fpga_slam.protocol import Augment, Predict, Request, Status, Update

MU0 = np.array([0.5, -0.3, 0.2])
S0 = np.diag([1e-3, 1e-3, 4e-4])
R = np.diag([0.01, 0.002])
BACKENDS = [('emulate', 'float32'), ('emulate', 'float64'), ('host', 'float32'),
            ('host', 'float64'), ('reference', 'float64')]


def _accel(backend: str, precision: str, n: int = 3) -> Accelerator:
    a = Accelerator(AcceleratorConfig(capacity=6, backend=backend, precision=precision), MU0,
                    S0, accel_epoch=1)
    for k, xy in enumerate([(2.0, 1.0), (-1.0, 3.0), (0.5, -2.0)][:n]):
        pose = a.pose()[0]
        inv = inverse_measurement(pose, measurement_model(pose, np.asarray(xy)).z)
        a.apply(Augment(k, inv.landmark, inv.Gv, inv.Gz, R))
    return a


def _update(a: Accelerator, i: int, nu: tuple[float, float]) -> Update:
    mm = measurement_model(a.pose()[0], a.mean()[3 + 2 * i:5 + 2 * i])
    return Update(i, np.array(nu), mm.Hv, mm.Hf, R)


# -- the invariant ---------------------------------------------------------------------------
@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_a_kalman_correction_never_exceeds_its_innovation(seed: int) -> None:
    rng = np.random.default_rng(seed)
    m = 7
    A = rng.normal(size=(m, m)) * rng.uniform(0.01, 10.0, size=m)
    P = A @ A.T + 1e-6 * np.eye(m)
    H = rng.normal(size=(2, m))
    Rm = np.diag(rng.uniform(1e-4, 1.0, size=2))
    nu = rng.normal(size=2) * rng.uniform(1e-3, 1e3)
    S = H @ P @ H.T + Rm
    nis = float(nu @ np.linalg.solve(S, nu))
    delta = P @ H.T @ np.linalg.solve(S, nu)
    assert correction_excess(nis, delta[:3], P[:3, :3]) <= 1.0 + 1e-9


def test_correction_excess_edges() -> None:
    P = np.diag([1.0, 1.0, 0.1])
    assert correction_excess(1.0, np.zeros(3), P) == 0.0
    assert correction_excess(1.0, np.array([3.0, 0.0, 0.0]), P) == pytest.approx(9.0)
    assert correction_excess(0.0, np.array([1e-3, 0.0, 0.0]), P) == float('inf')
    assert correction_excess(1.0, np.array([1.0, 0.0, 0.0]), -P) == float('inf')
    # rounding slack: a correction within it counts as none
    assert correction_excess(0.0, np.array([1e-6, 0.0, 0.0]), P,
                             slack=np.full(3, 2e-6)) == 0.0


@pytest.mark.parametrize(('field', 'value', 'match'), [
    ('breakdown_eigen', 0.0, 'breakdown_eigen must be a finite number > 0, not 0.0'),
    ('breakdown_ratio', -1.0, 'breakdown_ratio must be a finite number > 0, not -1.0'),
])
def test_breakdown_bounds_are_validated(field: str, value: float, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        HealthConfig(**{field: value})  # type: ignore[arg-type]


# -- the accelerator, every backend ----------------------------------------------------------
@pytest.mark.parametrize(('backend', 'precision'), BACKENDS)
def test_healthy_updates_are_not_a_breakdown(backend: str, precision: str) -> None:
    a = _accel(backend, precision)
    for i, nu in [(0, (0.05, -0.01)), (1, (-0.2, 0.03)), (2, (0.0, 0.0)), (0, (1.5, 0.4))]:
        a.apply(Predict(a.pose()[0], np.eye(3), np.eye(3) * 1e-6))
        a.apply(_update(a, i, nu))
    st_ = a.health.stats
    assert not a.broken_down and st_.breakdowns == 0 and st_.breakdown == ''
    assert 0.0 < st_.max_correction_ratio <= 1.0 + 1e-3


def _break_cross_covariance(a: Accelerator) -> None:
    """Make Σ indefinite: landmark 0 far more correlated with the robot than possible."""
    if a.backend.name == 'host':
        host = a._host_store()
        assert host is not None
        host.flush()
        host.sync()
        host.Svf[0, 0:2] += 0.5
    else:
        S = a.store.Sigma
        S[0, 3:5] += 0.5
        S[3:5, 0] += 0.5


@pytest.mark.parametrize(('backend', 'precision'), BACKENDS)
def test_an_indefinite_state_is_a_breakdown_logged_once(
        backend: str, precision: str, caplog: pytest.LogCaptureFixture) -> None:
    a = _accel(backend, precision)
    _break_cross_covariance(a)
    with caplog.at_level(logging.ERROR, logger='ekf_fpga_slam.accelerator'):
        reply = a.handle(Request(1, 1, _update(a, 0, (0.05, -0.01))))
        a.handle(Request(2, 1, _update(a, 0, (0.05, -0.01))))
    st_ = a.health.stats
    assert a.broken_down and not a.health_ok and st_.breakdowns >= 1
    assert 'update of landmark 0 (request 1)' in st_.breakdown
    assert ('what its innovation allows' in st_.breakdown
            or 'S = HΣHᵀ + R must be positive definite' in st_.breakdown)
    if reply.status == Status.REJECTED:
        assert 'S must be positive definite' in reply.error
    logged = [r for r in caplog.records if 'the filter state has broken down' in r.message]
    assert len(logged) == 1 and 'update of landmark 0' in logged[0].message
    assert st_.values()['health_breakdowns'] == st_.breakdowns


@pytest.mark.parametrize('backend', ['emulate', 'host'])
def test_an_indefinite_innovation_covariance_is_a_breakdown(backend: str) -> None:
    a = _accel(backend, 'float64', n=1)
    if backend == 'host':
        host = a._host_store()
        assert host is not None
        host.add_to_variances(np.zeros(3), np.array([[-5.0, 0.0]]))
    else:
        a.store.Sigma[3, 3] -= 5.0
    reply = a.handle(Request(1, 1, _update(a, 0, (0.05, -0.01))))
    assert reply.status == Status.REJECTED and 'S must be positive definite' in reply.error
    assert a.broken_down
    assert a.health.stats.breakdown.startswith(
        'update of landmark 0 (request 1): S = HΣHᵀ + R must be positive definite with R '
        'positive definite, it is [[')


def test_a_bad_measurement_noise_is_refused_but_is_no_breakdown() -> None:
    a = _accel('emulate', 'float64', n=1)
    a.store.Sigma[3, 3] -= 5.0
    op = _update(a, 0, (0.05, -0.01))
    bad = Update(0, op.nu, op.Hv, op.Hf, np.diag([-10.0, 0.002]))
    reply = a.handle(Request(1, 1, bad))
    assert reply.status == Status.REJECTED and not a.broken_down


@pytest.mark.parametrize('backend', ['emulate', 'host'])
def test_health_check_tells_rounding_from_an_indefinite_block(backend: str) -> None:
    a = _accel(backend, 'float64')
    B = a.covariance()[5:7, 5:7]
    lam, scale = float(np.linalg.eigvalsh(B).min()), float(np.diag(B).max())
    # the block's eigenvalues shifted a rounding-sized step below zero: repaired silently;
    # well below zero: a breakdown
    for shift, broken in ((lam + 1e-7 * scale, False), (0.01 * scale, True)):
        if backend == 'host':
            host = a._host_store()
            assert host is not None
            add = np.zeros((3, 2))
            add[1] = -shift
            host.add_to_variances(np.zeros(3), add)
        else:
            a.store.Sigma[[5, 6], [5, 6]] -= shift
        a.check_health()
        assert a.broken_down is broken
    assert a.health.stats.indefinite == 1
    assert a.health.stats.breakdown.startswith('1 covariance blocks not positive semi-definite')


# -- evaluate --------------------------------------------------------------------------------
def _estimates(cov_scale: float = 1.0, diag: list[DiagnosticRecord] | None = None
               ) -> Estimates:
    n = 5
    stamps = np.arange(n, dtype=np.int64) * 10**9
    poses = np.zeros((n, 3))
    cov = np.tile(np.diag([0.01, 0.01, 0.001]), (n, 1, 1))
    cov[3, 0, 0] *= cov_scale
    lm = LandmarkMap(np.array([0, 1]), np.array([[1.0, 2.0], [3.0, 4.0]]),
                     np.tile(np.eye(2) * 0.01, (2, 1, 1)))
    return Estimates(PoseSeries(stamps, poses, cov), lm, diagnostics=diag or [])


def _truth() -> tuple[PoseSeries, LandmarkMap]:
    stamps = np.arange(5, dtype=np.int64) * 10**9
    return (PoseSeries(stamps, np.zeros((5, 3))),
            LandmarkMap(np.array([0, 1]), np.array([[1.0, 2.0], [3.0, 4.0]])))


def test_evaluate_reports_no_breakdown_for_a_healthy_run() -> None:
    ev = evaluate(_estimates(), *_truth())
    assert ev.report['breakdown'] == {'detected': False, 'reasons': [], 'first_stamp_ns': None}
    assert 'state breakdown' in format_table(ev.report)
    assert 'none detected' in format_table(ev.report)


def test_evaluate_flags_a_published_covariance_that_is_not_psd() -> None:
    ev = evaluate(_estimates(cov_scale=-1.0), *_truth())
    bd = ev.report['breakdown']
    assert bd['detected'] and bd['first_stamp_ns'] == 3 * 10**9
    assert bd['reasons'] == ['1 of 5 published poses are not finite or have a covariance '
                             'that is not positive semi-definite (the first at stamp '
                             '3000000000)']
    assert format_table(ev.report).splitlines()[0].split(None, 2)[2].startswith('DETECTED: 1 of 5')


def test_evaluate_flags_the_accelerators_breakdown_diagnostic() -> None:
    rec = DiagnosticRecord(2 * 10**9, 'accelerator_node: health', 2, 'STATE BROKEN DOWN',
                           {'health_breakdowns': '3', 'health_breakdown': 'update of landmark 4'})
    bd = breakdown_findings(_estimates(diag=[rec]))
    assert bd['detected'] and bd['first_stamp_ns'] == 2 * 10**9
    assert bd['reasons'] == ['the accelerator reported a breakdown on /diagnostics '
                             '(accelerator_node: health): update of landmark 4']
    ok = DiagnosticRecord(1, 'accelerator_node: health', 0, 'ok', {'health_breakdowns': '0'})
    assert not breakdown_findings(_estimates(diag=[ok]))['detected']


def test_evaluate_flags_a_non_finite_landmark() -> None:
    est = _estimates()
    assert est.final_map is not None
    est.final_map.xy[1, 0] = np.nan
    bd = breakdown_findings(est)
    assert bd['detected'] and bd['reasons'] == [
        '1 of 2 landmarks of the final map are not finite or have a covariance that is not '
        'positive semi-definite']


def test_the_pipeline_hands_the_accelerators_health_to_evaluate() -> None:
    from ekf_fpga_slam.bags.sim import SimConfig, simulate
    from ekf_fpga_slam.evaluation.pipeline import run_pipeline

    w = simulate(SimConfig(landmarks=12, duration=4.0, seed=3))
    params = {'range_std': 0.1, 'bearing_std': 0.01, 'v_std': 0.1, 'omega_std': 0.05,
              'init_x': float(w.truth.poses[0, 0]), 'init_y': float(w.truth.poses[0, 1]),
              'init_yaw': float(w.truth.poses[0, 2]), 'capacity': 20}
    run = run_pipeline(w.to_input_bag(), params)
    rec = run.estimates.diagnostics[-1]
    assert rec.name == 'pipeline: health' and rec.level == 0 and rec.message == 'ok'
    assert rec.values['health_breakdowns'] == '0'
    assert not breakdown_findings(run.estimates)['detected']
