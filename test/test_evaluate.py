from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from ekf_fpga_slam.bags import streams
from ekf_fpga_slam.bags.streams import (
    DetectionFrame,
    DiagnosticRecord,
    Estimates,
    InputBag,
    LandmarkMap,
    OdomSeries,
    PoseSeries,
)
from ekf_fpga_slam.cli import main
from ekf_fpga_slam.errors import ConfigError
from ekf_fpga_slam.evaluation import evaluate as ev

S = 1_000_000_000
T0 = 1_700_000_000 * S


def test_interpolation_wrap_safe() -> None:
    truth = PoseSeries(np.array([0, 10]) + T0, np.array([[0.0, 0.0, 3.0], [10.0, 0.0, -3.0]]))
    p, ok = ev.interpolate_poses(truth, np.array([5, 20]) + T0)
    assert ok.tolist() == [True, False]
    assert p[0, 0] == pytest.approx(5.0)
    # from 3 to −3 the short way passes through π
    assert abs(p[0, 2]) == pytest.approx(math.pi, abs=1e-9)


def test_pose_metrics_known_answer() -> None:
    st = T0 + np.arange(4) * S
    truth = PoseSeries(st, np.zeros((4, 3)))
    est = PoseSeries(st, np.array([[3.0, 4.0, 0.1], [0.0, 0.0, -0.1], [0.0, 0.0, 0.0],
                                   [1.0, 0.0, math.pi - 0.1]]),
                     np.tile(np.diag([1.0, 1.0, 0.01]), (4, 1, 1)))
    pm = ev.pose_metrics(est, truth)
    s = pm.summary()
    assert s['ate_rmse_m'] == pytest.approx(math.sqrt((25 + 0 + 0 + 1) / 4))
    assert s['heading_rmse_rad'] == pytest.approx(math.sqrt((0.01 + 0.01 + 0 + (math.pi - 0.1)
                                                              ** 2) / 4))
    assert s['final_position_error_m'] == pytest.approx(1.0)
    assert s['max_position_error_m'] == pytest.approx(5.0)
    expected = [25 + 1, 1, 0, 1 + (math.pi - 0.1) ** 2 / 0.01]
    np.testing.assert_allclose(pm.nees, expected)
    assert s['nees_mean'] == pytest.approx(np.mean(expected))
    assert s['nees_share_in_95'] == pytest.approx(0.5)
    assert s['nees_samples_1hz'] == 4


def test_nees_non_pd_is_nan_and_band() -> None:
    n = ev.nees(np.ones((2, 3)), np.stack([np.eye(3), np.zeros((3, 3))]))
    assert n[0] == pytest.approx(3.0) and math.isnan(n[1])
    lo, hi = ev.nees_mean_band(1)
    assert lo == pytest.approx(0.2158, abs=1e-3) and hi == pytest.approx(9.348, abs=1e-3)
    with pytest.raises(ConfigError, match='n must be >= 1'):
        ev.nees_mean_band(0)


@pytest.mark.parametrize('rho', [0.0, 0.5, 0.9])
def test_autocorrelation_time_of_ar1(rho: float) -> None:
    # AR(1) x_k = ρ x_{k-1} + e_k has τ = (1 + ρ) / (1 − ρ)
    rng = np.random.default_rng(11)
    e = rng.normal(size=200_000)
    x = np.empty_like(e)
    x[0] = e[0]
    for k in range(1, e.size):
        x[k] = rho * x[k - 1] + e[k]
    tau = ev.integrated_autocorrelation_time(x)
    assert tau == pytest.approx((1 + rho) / (1 - rho), rel=0.1, abs=0.1)


def test_autocorrelation_time_edges() -> None:
    assert ev.integrated_autocorrelation_time(np.ones(50)) == 1.0
    assert ev.integrated_autocorrelation_time(np.array([1.0, 2.0])) == 1.0
    with pytest.raises(ConfigError, match=r'window must be > 0, not 0\.0'):
        ev.integrated_autocorrelation_time(np.ones(5), window=0.0)


def test_nees_band_widens_with_correlation() -> None:
    # a slowly varying NEES series (10 s correlation) gets a wider band than 1 Hz samples
    rng = np.random.default_rng(5)
    n = 600
    st = T0 + np.arange(n) * S
    drift = np.convolve(rng.normal(size=n + 30), np.ones(30) / 30, mode='valid')[:n]
    err = np.column_stack([np.sqrt(3.0) * (1.0 + drift), np.zeros(n), np.zeros(n)])
    est = PoseSeries(st, err, np.tile(np.eye(3), (n, 1, 1)))
    s = ev.pose_metrics(est, PoseSeries(st, np.zeros((n, 3)))).summary()
    assert s['nees_autocorrelation_s'] > 5.0
    assert s['nees_effective_samples'] == pytest.approx(n / s['nees_autocorrelation_s'])
    lo, hi = s['nees_mean_band_95']
    lo1, hi1 = s['nees_mean_band_95_independent_1hz']
    assert lo < lo1 < hi1 < hi
    assert (lo, hi) == pytest.approx(ev.nees_mean_band(s['nees_effective_samples']))


def test_landmark_matching() -> None:
    truth = LandmarkMap(np.array([10, 11, 12]), np.array([[0.0, 0.0], [5.0, 0.0], [0.0, 5.0]]))
    est = LandmarkMap(np.array([11, 10, 99, 10]),
                      np.array([[5.0, 0.3], [0.4, 0.0], [9.0, 9.0], [0.0, 0.0]]))
    m = ev.landmark_metrics(est, truth, by_id=True)
    assert m['landmarks_matched'] == 2          # 99 unknown, second 10 a duplicate
    assert m['landmark_rmse_m'] == pytest.approx(math.sqrt((0.09 + 0.16) / 2))
    assert m['matched_share'] == 0.5 and m['spurious_share'] == 0.5
    assert m['truth_coverage'] == pytest.approx(2 / 3)
    unk = LandmarkMap(np.full(4, -1), est.xy)
    mp = ev.landmark_metrics(unk, truth, by_id=False, gate=1.0)
    # nearest pairs first: (0,0)↔10 exact, (5,0.3)↔11; (0.4,0) loses 10; (9,9) out of gate
    assert mp['landmarks_matched'] == 2
    assert mp['landmark_rmse_m'] == pytest.approx(math.sqrt(0.09 / 2))
    with pytest.raises(ConfigError, match='gate must be > 0'):
        ev.match_by_position(unk, truth, 0.0)


def test_accelerator_keys_tolerant() -> None:
    recs = [DiagnosticRecord(T0, 'softcore', 0, 'ok', {'updates': '4'}),
            DiagnosticRecord(T0 + S, 'accelerator: status', 0, 'ok',
                             {'emulated_cycles': '1000', 'Emulated Time S': '0.01',
                              'bank0_bytes': '64', 'bytes_bank_1': '32',
                              'real-time margin': 'n/a'}),
            DiagnosticRecord(T0 + 2 * S, 'accelerator', 0, 'ok',
                             {'emulated_cycles': '3000', 'n_features': '12',
                              'realtime_margin_s': '0.5', 'bank1_read_bytes': '8',
                              'bank1_written_bytes': '24'})]
    acc = ev.accelerator_series(recs)
    assert len(acc) == 2
    s = ev.accelerator_summary(acc)
    assert s is not None
    assert s['emulated_cycles_mean'] == 2000.0 and s['emulated_cycles_max'] == 3000.0
    assert s['emulated_time_s_mean'] == 0.01
    assert s['real_time_margin_min'] == 0.5
    assert s['bank_bytes_mean'] == {'0': 64.0, '1': 32.0}   # read + written summed
    assert acc.features[1] == 12.0
    assert ev.accelerator_summary(ev.accelerator_series([])) is None


def _truth_bag(path: Path) -> InputBag:
    st = T0 + np.arange(11, dtype=np.int64) * S
    truth = PoseSeries(st, np.stack([np.arange(11.0), np.zeros(11), np.zeros(11)], 1))
    data = InputBag(OdomSeries(st, np.ones(11), np.zeros(11)),
                    [DetectionFrame.from_range_bearing(int(st[1]), np.array([2.0]),
                                                       np.array([0.5]), np.array([1]))],
                    truth, LandmarkMap(np.array([1, 2]), np.array([[3.0, 1.0], [6.0, -1.0]])))
    streams.write_input_bag(path, data)
    return data


def test_evaluate_recorded_bag_exact(tmp_path: Path) -> None:
    """A 'recorded' run with known errors: y offset 0.3 m for 5 poses, 0.4 m for 5."""
    _truth_bag(tmp_path / 'truth')
    st = T0 + np.arange(10, dtype=np.int64) * S + S // 2          # between truth samples
    x = np.arange(10) + 0.5
    y = np.r_[np.full(5, 0.3), np.full(5, 0.4)]
    est = Estimates(PoseSeries(st, np.stack([x, y, np.full(10, 0.05)], 1),
                               np.tile(np.diag([0.01, 0.01, 0.0025]), (10, 1, 1))),
                    final_map=LandmarkMap(np.array([2, 1]), np.array([[6.0, -1.5], [3.0, 1.0]]),
                                          np.tile(np.eye(2) * 0.01, (2, 1, 1))),
                    diagnostics=[DiagnosticRecord(int(st[3]), 'accelerator', 0, '',
                                                  {'emulated_cycles': '500',
                                                   'emulated_time_s': '7e-6',
                                                   'features': '2'})])
    streams.write_estimate_bag(tmp_path / 'run', est)
    e = ev.evaluate_bags(tmp_path / 'run', tmp_path / 'truth')
    p = e.report['pose']
    assert p['ate_rmse_m'] == pytest.approx(math.sqrt((5 * 0.09 + 5 * 0.16) / 10))
    assert p['heading_rmse_rad'] == pytest.approx(0.05)
    assert p['final_position_error_m'] == pytest.approx(0.4)
    assert p['max_position_error_m'] == pytest.approx(0.4)
    # NEES = y²/0.01 + 0.05²/0.0025 = 9 + 1 or 16 + 1
    assert p['nees_mean'] == pytest.approx(13.5)
    assert p['nees_share_in_95'] == 0.0
    m = e.report['map']
    assert m['matched_by'] == 'id' and m['landmark_rmse_m'] == pytest.approx(math.sqrt(0.125))
    assert e.report['accelerator']['emulated_cycles_mean'] == 500.0
    # the CLI: table, JSON, report directory with figures
    assert main(['evaluate', str(tmp_path / 'run'), '--truth', str(tmp_path / 'truth'),
                 '--report', str(tmp_path / 'rep')]) == 0
    rep = json.loads((tmp_path / 'rep' / 'report.json').read_text())
    assert rep['pose']['ate_rmse_m'] == pytest.approx(p['ate_rmse_m'])
    names = sorted(q.name for q in (tmp_path / 'rep').glob('*.png'))
    assert names == ['accelerator.png', 'errors.png', 'map.png']
    assert all((tmp_path / 'rep' / n).stat().st_size > 5000 for n in names)


def test_cli_evaluate_missing_truth(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(['evaluate', str(tmp_path / 'x'), '--truth', str(tmp_path / 'y')]) == 1
    assert 'must exist' in capsys.readouterr().err
