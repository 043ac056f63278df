from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from ekf_fpga_slam.bags import storage, streams
from ekf_fpga_slam.bags.mrclam import (
    dead_reckoning_horizon,
    fit_odometry_lag,
    fit_odometry_noise,
    fit_range_noise,
    fit_sensor_pose,
    load_run,
    long_run_factor,
    robust_rms,
    seconds_to_ns,
    sensor_residuals,
)
from ekf_fpga_slam.cli import main
from ekf_fpga_slam.errors import BagError, ConfigError


def _rows(path: Path, cols: int) -> np.ndarray:
    return np.loadtxt(path, comments='#', ndmin=2)[:, :cols]


def test_seconds_to_ns_exact() -> None:
    assert seconds_to_ns(np.array([1248444187.156])).tolist() == [1248444187156000000]


def test_robust_rms_drops_outliers() -> None:
    res = np.r_[np.tile([-0.1, 0.1], 50), 10.0]
    assert robust_rms(res) == pytest.approx(0.1)


def test_convert_robot1_slice(mrclam6: Path, tmp_path: Path) -> None:
    out = tmp_path / 'r1'
    assert main(['convert', 'mrclam', str(mrclam6), '--robot', '1', '--out', str(out),
                 '--duration', '60']) == 0
    data = streams.read_input_bag(out)
    # the raw rows of the same window
    od = _rows(mrclam6 / 'Robot1_Odometry.dat', 3)
    t0 = seconds_to_ns(od[:1, 0])[0]
    t_end = t0 + 60 * 10**9
    od_ns = seconds_to_ns(od[:, 0])
    keep = od_ns <= t_end
    assert len(data.odom) == int(keep.sum())
    np.testing.assert_array_equal(data.odom.stamps, od_ns[keep])
    np.testing.assert_array_equal(data.odom.v, od[keep, 1])           # file order kept
    ms = _rows(mrclam6 / 'Robot1_Measurement.dat', 4)
    m_ns = seconds_to_ns(ms[:, 0])
    win = (m_ns >= t0) & (m_ns <= t_end)
    bc = _rows(mrclam6 / 'Barcodes.dat', 2).astype(int)
    lut = dict(zip(bc[:, 1], bc[:, 0], strict=True))
    subj = np.array([lut.get(int(b), -1) for b in ms[win, 1]])
    landmark_rows = (subj >= 6)
    assert np.any(subj < 0) or np.any((subj >= 1) & (subj <= 5))     # something to drop
    ids = np.concatenate([f.ids for f in data.frames])
    assert ids.size == int(landmark_rows.sum())
    assert ids.min() >= 6 and ids.max() <= 20                         # robots, spurious gone
    # frames: one per distinct stamp of the kept rows, rows grouped
    assert len(data.frames) == np.unique(m_ns[win][landmark_rows]).size
    assert len({f.stamp_ns for f in data.frames}) == len(data.frames)
    assert max(f.ids.size for f in data.frames) > 1
    f0 = data.frames[0]
    first = win & (m_ns == f0.stamp_ns)
    rows = ms[first][np.array([lut.get(int(b), -1) for b in ms[first, 1]]) >= 6]
    np.testing.assert_allclose(f0.ranges, rows[:, 2], rtol=1e-6)
    np.testing.assert_allclose(f0.bearings, rows[:, 3], atol=1e-6)
    # ground truth and params
    assert data.truth is not None and data.truth_map is not None
    assert data.truth.stamps[0] <= t0 <= data.truth.stamps[-1]
    assert sorted(data.truth_map.ids.tolist()) == list(range(6, 21))
    p = storage.read_params(out / 'params.yaml')
    gt = _rows(mrclam6 / 'Robot1_Groundtruth.dat', 4)
    j = np.searchsorted(seconds_to_ns(gt[:, 0]), t0)
    assert abs(p['init_x'] - gt[j, 1]) < 0.02 and abs(p['init_y'] - gt[j, 2]) < 0.02
    sigma_3m = math.hypot(p['range_std'], 3.0 * p['range_std_per_m'])
    assert 0.05 < sigma_3m < 0.5 and 0.005 <= p['bearing_std'] < 0.1
    # only what the converter fits: no filter switches
    assert 'known_gate_confidence' not in p and 'first_estimate_jacobians' not in p
    assert p['v_std'] > 0 and p['omega_std'] > 0


def test_fit_range_noise_recovers_growth() -> None:
    rng = np.random.default_rng(3)
    r = rng.uniform(0.5, 6.0, 20000)
    res = rng.normal(0.0, np.sqrt(0.05 ** 2 + (0.04 * r) ** 2))
    res[:50] = 30.0                                    # gross outliers are left out
    a, b = fit_range_noise(r, res)
    assert a == pytest.approx(0.05, rel=0.15) and b == pytest.approx(0.04, rel=0.05)
    assert fit_range_noise(np.zeros(0), np.zeros(0)) == (0.0, 0.0)


def test_strip_ids(mrclam6: Path) -> None:
    run = load_run(mrclam6, 2, strip_ids=True, duration=20)
    assert all(np.all(f.ids == -1) for f in run.data.frames)
    assert run.measurement_rows == sum(f.ids.size for f in run.data.frames) > 0


def test_errors(mrclam6: Path, tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r'robot must be 1\.\.5'):
        load_run(mrclam6, 6)
    with pytest.raises(BagError, match='dataset file must exist'):
        load_run(tmp_path, 1)


def test_fit_odometry_lag_finds_a_delay() -> None:
    t = np.arange(0, 120_000, 10) * 1_000_000                  # 10 ms odometry for 120 s
    w = np.sin(np.arange(t.size) * 0.01 * 1.3) * 0.8
    delay = 170_000_000
    # the robot turns at the commanded rate 0.17 s later
    gt_t = np.arange(0, 120_000, 10) * 1_000_000
    yaw = np.cumsum(np.interp(gt_t - delay, t, w, left=0.0)) * 0.01
    truth = streams.PoseSeries(gt_t, np.column_stack([np.zeros_like(yaw), np.zeros_like(yaw),
                                                    yaw]))
    lag = fit_odometry_lag(streams.OdomSeries(t, np.zeros_like(w), w), truth)
    assert lag == pytest.approx(0.17, abs=0.015)


def test_long_run_factor_of_correlated_residuals() -> None:
    rng = np.random.default_rng(4)
    n, rho = 20000, 0.6
    e = rng.normal(size=n)
    y = np.empty(n)
    y[0] = e[0]
    for k in range(1, n):
        y[k] = rho * y[k - 1] + math.sqrt(1 - rho ** 2) * e[k]
    stamps = np.arange(n, dtype=np.int64) * 100_000_000         # 10 Hz, one landmark
    f = long_run_factor(stamps, np.zeros(n, dtype=np.int64), y, 1.0)
    assert f == pytest.approx((1 + rho) / (1 - rho), rel=0.1)
    white = long_run_factor(stamps, np.zeros(n, dtype=np.int64), e, 1.0)
    assert white == pytest.approx(1.0, abs=0.05)


def test_fit_sensor_pose_recovers_the_mounting() -> None:
    rng = np.random.default_rng(5)
    m = 3000
    pose = np.column_stack([rng.uniform(-2, 2, m), rng.uniform(-2, 2, m),
                            rng.uniform(-np.pi, np.pi, m)])
    lm = rng.uniform(-6, 6, (m, 2))
    mount = np.array([-0.03, 0.01, 0.014])
    r0, b0 = sensor_residuals(pose, lm, np.zeros(m), np.zeros(m), mount)
    r, b = -r0 + rng.normal(0, 0.05, m), -b0 + rng.normal(0, 0.01, m)
    np.testing.assert_allclose(fit_sensor_pose(pose, lm, r, b), mount, atol=4e-3)


def _odometry_world(v_err: np.ndarray, w_err: np.ndarray, dt: float = 0.01) -> streams.InputBag:
    """A robot driving arcs (true v, ω integrated exactly), odometry = truth + the errors."""
    n = v_err.size
    k = np.arange(n)
    v = 0.3 + 0.1 * np.sin(k * dt * 0.2)
    w = 0.4 * np.sin(k * dt * 0.05)
    yaw = np.concatenate([[0.0], np.cumsum(w * dt)])
    mid = yaw[:-1] + 0.5 * w * dt
    x = np.concatenate([[0.0], np.cumsum(v * dt * np.cos(mid))])
    y = np.concatenate([[0.0], np.cumsum(v * dt * np.sin(mid))])
    stamps = np.arange(n + 1, dtype=np.int64) * round(dt * 1e9)
    truth = streams.PoseSeries(stamps, np.column_stack([x, y, yaw]))
    odom = streams.OdomSeries(stamps[:-1], v + v_err, w + w_err)
    return streams.InputBag(odom, [], truth, None)


def test_fit_odometry_noise_recovers_white_noise_at_every_horizon() -> None:
    rng = np.random.default_rng(7)
    n, sv, sw = 60_000, 0.05, 0.2                               # 600 s at 100 Hz
    data = _odometry_world(rng.normal(0.0, sv, n), rng.normal(0.0, sw, n))
    for horizon in (0.0, 16.0):
        v_std, w_std = fit_odometry_noise(data, 1.0, horizon_s=horizon)
        assert v_std == pytest.approx(sv, rel=0.15)
        assert w_std == pytest.approx(sw, rel=0.15)


def test_fit_odometry_noise_bounds_a_bias_at_the_horizon() -> None:
    rng = np.random.default_rng(8)
    n, sv, bias = 60_000, 0.05, 0.01
    data = _odometry_world(rng.normal(0.0, sv, n) + bias, rng.normal(0.0, 0.1, n))
    single, _ = fit_odometry_noise(data, 1.0, horizon_s=0.0)
    assert single == pytest.approx(sv, rel=0.15)                # std: blind to the bias
    v_std, _ = fit_odometry_noise(data, 1.0, horizon_s=16.0)
    # the white density v_std²·T̄ must give the drift over 16 s: (bias·16)² + sv²·T̄·16
    drift = math.sqrt((bias * 16.0) ** 2 + sv ** 2 * 0.01 * 16.0)
    assert v_std * math.sqrt(0.01 * 16.0) == pytest.approx(drift, rel=0.15)
    frames = [round(t * 1e9) for t in (0.0, 1.0, 2.0, 3.0, 10.0)]
    auto, _ = fit_odometry_noise(data, 1.0, horizon_s=None, frames=frames)
    assert single < auto < v_std                                  # horizon 5.2 s: scales 1–4 s


def test_dead_reckoning_horizon() -> None:
    st = np.array([0, 1, 2, 3, 10, 10], dtype=np.int64) * 1_000_000_000
    assert dead_reckoning_horizon(st) == pytest.approx((3 * 1 + 49) / 10)
    assert dead_reckoning_horizon(st[:1]) == 0.0


def test_fit_odometry_noise_errors() -> None:
    data = _odometry_world(np.zeros(1000), np.zeros(1000))
    with pytest.raises(ConfigError, match=r'window_s must be > 0, not 0\.0'):
        fit_odometry_noise(data, 0.0)
    with pytest.raises(ConfigError, match='needs the frame stamps'):
        fit_odometry_noise(data, 1.0, horizon_s=None)
    with pytest.raises(BagError, match='needs ground truth poses'):
        fit_odometry_noise(streams.InputBag(data.odom, []), 1.0)
