from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ekf_fpga_slam.bags import storage, streams
from ekf_fpga_slam.bags.sim import SimConfig, simulate, write_sim_bag
from ekf_fpga_slam.cli import main
from ekf_fpga_slam.errors import ConfigError
from ekf_fpga_slam.evaluation.evaluate import evaluate, nees_mean_band
from ekf_fpga_slam.evaluation.offline import run_reference
from ekf_fpga_slam.models import motion_model, wrap_angles
from ekf_fpga_slam.reference import BlockReferenceEkf, ReferenceEkf


def test_world_is_consistent_with_its_models() -> None:
    c = SimConfig(landmarks=30, duration=20, seed=4, v_std=0.0, omega_std=0.0,
                  range_std=1e-9, bearing_std=1e-9)
    w = simulate(c)
    # noise-free odometry reproduces the truth exactly through α
    x = w.truth.poses[0]
    dt = np.diff(w.odom.stamps) * 1e-9
    for k in range(len(dt)):
        x = motion_model(x, float(w.odom.v[k]), float(w.odom.omega[k]), float(dt[k])).mu_v
    np.testing.assert_allclose(x, w.truth.poses[-1], atol=1e-9)
    # detections are the landmarks seen from the true pose at the frame stamp
    f, p = w.frames[10], w.frame_truth.poses[10]
    assert np.all(f.ids >= 0)
    lm = w.truth_map.xy[f.ids]
    d = lm - p[:2]
    np.testing.assert_allclose(f.ranges, np.hypot(d[:, 0], d[:, 1]), atol=1e-6)
    np.testing.assert_allclose(wrap_angles(f.bearings - np.arctan2(d[:, 1], d[:, 0]) + p[2]),
                               0.0, atol=1e-6)
    assert np.all(f.ranges <= c.max_range) and np.all(np.abs(f.bearings) <= c.fov / 2 + 1e-9)


def test_seeded_and_options() -> None:
    a = simulate(SimConfig(landmarks=20, duration=10, seed=1))
    b = simulate(SimConfig(landmarks=20, duration=10, seed=1))
    np.testing.assert_array_equal(a.odom.v, b.odom.v)
    np.testing.assert_array_equal(a.truth_map.xy, b.truth_map.xy)
    u = simulate(SimConfig(landmarks=20, duration=10, seed=1, unknown_ids=True, clutter=2.0,
                           miss_rate=0.3))
    assert all(np.all(f.ids == -1) for f in u.frames)
    n_a = sum(f.ids.size for f in a.frames)
    n_u = sum(f.ids.size for f in u.frames)
    # 30 % misses, about 2 clutter points a frame
    assert abs(n_u - (0.7 * n_a + 2 * len(a.frames))) < 0.15 * n_a
    assert len(a.frames) == 140 and len(a.odom) == 501  # 14 Hz frames, 50 Hz odometry


def test_paper_scale_density() -> None:
    w = simulate(SimConfig(landmarks=2000, duration=60, seed=2))
    assert len(w.truth_map) == 2000
    k = np.array([f.ids.size for f in w.frames])
    assert 5 <= k.mean() <= 20
    assert w.loop_length > 1000  # the world grows with N
    # no two landmarks closer than 0.25 grid steps (jittered grid)
    from scipy.spatial import cKDTree
    d, _ = cKDTree(w.truth_map.xy).query(w.truth_map.xy, k=2)
    assert d[:, 1].min() > 0.25


def test_config_errors() -> None:
    with pytest.raises(ConfigError, match='miss_rate must be in'):
        simulate(SimConfig(miss_rate=1.0))
    with pytest.raises(ConfigError, match='fov must be in'):
        simulate(SimConfig(fov=7.0))
    with pytest.raises(ConfigError, match='odom_hz must be >= rate_hz'):
        simulate(SimConfig(odom_hz=5.0))


def test_cli_sim_bag_readback(tmp_path: Path) -> None:
    out = tmp_path / 'sim'
    assert main(['sim', '--out', str(out), '--landmarks', '25', '--duration', '8',
                 '--seed', '3', '--unknown-ids', '--clutter', '0.5']) == 0
    topics = storage.bag_topics(out)
    assert topics == {'ground_truth/landmarks': ('sensor_msgs/msg/PointCloud2', 1),
                      'ground_truth/odom': ('nav_msgs/msg/Odometry', 401),
                      'odom': ('nav_msgs/msg/Odometry', 401),
                      'landmarks': ('sensor_msgs/msg/PointCloud2', 112)}
    msg = next(m for m in storage.read_bag(out, ['landmarks'])).msg
    assert [(f.name, f.datatype) for f in msg.fields] == [('x', 7), ('y', 7), ('z', 7),
                                                          ('id', 5)]
    assert msg.header.frame_id == 'sensor'
    data = streams.read_input_bag(out)
    assert all(np.all(f.ids == -1) for f in data.frames)
    params = storage.read_params(out / 'params.yaml')
    assert set(params) == {'sensor_x', 'sensor_y', 'sensor_yaw', 'range_std', 'bearing_std',
                           'v_std', 'omega_std', 'init_x', 'init_y', 'init_yaw',
                           'init_pos_std', 'init_yaw_std'}
    assert data.truth is not None
    np.testing.assert_allclose([params['init_x'], params['init_y'], params['init_yaw']],
                               data.truth.poses[0], atol=1e-9)


def test_block_reference_equals_dense() -> None:
    w = simulate(SimConfig(landmarks=15, duration=5, seed=5))
    a = run_reference(w.to_input_bag(), w.params())
    b = run_reference(w.to_input_bag(), w.params(), dense=True)
    assert isinstance(a.ekf, BlockReferenceEkf) and type(b.ekf) is ReferenceEkf
    np.testing.assert_allclose(a.ekf.Sigma, b.ekf.Sigma, atol=1e-12)
    np.testing.assert_allclose(a.ekf.mu, b.ekf.mu, atol=1e-12)


def test_reference_on_sim_bag_is_consistent(tmp_path: Path) -> None:
    # Monte Carlo over seeds: the mean NEES over runs lies in the χ² band of the run count
    means = []
    for seed in range(4):
        w = simulate(SimConfig(landmarks=30, duration=30, seed=seed))
        bag = tmp_path / f's{seed}'
        write_sim_bag(bag, w)
        run = run_reference(bag)                         # params from bag/params.yaml
        assert run.augments == int(w.seen.sum())
        assert run.totals['rejected'] == run.totals['known_gated']  # none refused otherwise
        ev = evaluate(run.estimates, w.truth, w.truth_map)
        p = ev.report['pose']
        assert p['ate_rmse_m'] < 0.15
        assert p['nees_share_in_95'] > 0.85
        assert ev.report['map']['landmark_rmse_m'] < 0.15
        means.append(p['nees_mean'])
    lo, hi = nees_mean_band(len(means))
    assert lo <= float(np.mean(means)) <= hi
