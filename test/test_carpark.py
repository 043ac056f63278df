"""convert carpark: the ACFR car park run to a scan bag (skips without ../shared/datasets)."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from conftest import DATASETS

from ekf_fpga_slam.bags.carpark import (
    ENCODER_H,
    GPS_X,
    GPS_Y,
    LASER_X,
    LASER_Y,
    WHEELBASE,
    axle_twist,
    fit_odometry,
    gps_poses,
    load_carpark,
)
from ekf_fpga_slam.bags.scans import read_scans
from ekf_fpga_slam.bags.storage import bag_topics, read_params
from ekf_fpga_slam.bags.streams import OdomSeries, read_input_bag
from ekf_fpga_slam.cli import main as cli
from ekf_fpga_slam.errors import BagError

CARPARK = DATASETS / 'ACFR_CarPark'


@pytest.fixture(scope='module')
def carpark() -> Path:
    if not (CARPARK / 'data_set.mat').is_file():
        pytest.skip(f'needs {CARPARK} (not on this machine)')
    return CARPARK


def test_axle_twist_follows_the_geometry() -> None:
    vc, w = axle_twist(np.array([2.0, 2.0]), np.array([0.0, 0.3]))
    assert vc[0] == 2.0 and w[0] == 0.0
    t = math.tan(0.3)
    assert math.isclose(vc[1], 2.0 / (1.0 - t * ENCODER_H / WHEELBASE))
    assert math.isclose(w[1], vc[1] * t / WHEELBASE)


def test_missing_dataset_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(BagError, match=r"dataset file must exist, '.*data_set.mat' does not"):
        load_carpark(tmp_path)


def test_convert_writes_scans_odometry_gps_and_beacons(carpark: Path, tmp_path: Path) -> None:
    out = tmp_path / 'carpark'
    assert cli(['convert', 'carpark', str(carpark), '--out', str(out)]) == 0
    topics = bag_topics(out)
    assert topics['scan'] == ('sensor_msgs/msg/LaserScan', 586)
    assert topics['odom'][1] == 5001 and topics['ground_truth/odom'][1] == 626
    assert 'landmarks' not in topics
    scans = read_scans(out)
    s = scans[0].scan
    assert s.ranges.size == 361 and math.isclose(s.angle_min, -0.5 * math.pi, rel_tol=1e-6)
    assert s.intensities is not None
    assert sum(int(np.count_nonzero(x.scan.intensities)) for x in scans) == 1310
    assert np.isinf(s.ranges).any() and np.nanmax(s.ranges[np.isfinite(s.ranges)]) < 81.0
    data = read_input_bag(out)
    assert data.truth_map is not None and len(data.truth_map) == 15
    p = read_params(out / 'params.yaml')
    assert (p['sensor_x'], p['sensor_y'], p['sensor_yaw']) == (LASER_X, LASER_Y, 0.0)
    assert p['reflector_intensity'] > 0.0
    for k in ('range_std', 'bearing_std', 'v_std', 'omega_std'):
        assert p[k] > 0.0, k


def test_initial_pose_is_at_the_first_gps_fix(carpark: Path, tmp_path: Path) -> None:
    """The start pose (fitted to the first fixes) and the first GPS pose agree; they were
    1.8 m apart while the GPS heading ignored the antenna's swing in a turn."""
    out = tmp_path / 'carpark'
    assert cli(['convert', 'carpark', str(carpark), '--out', str(out)]) == 0
    data, p = read_input_bag(out), read_params(out / 'params.yaml')
    assert data.truth is not None
    assert np.allclose([p['init_x'], p['init_y']], data.truth.poses[0, :2], atol=0.5)


def _synthetic_drive(seed: int, scale: float, sv: float, sw: float, sg: float
                     ) -> tuple[OdomSeries, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A vehicle on a wavy course; odometry at 40 Hz reads 1/scale of the truth plus white
    noise σ_v, σ_ω per sample; the antenna's GPS fixes at 5 Hz with σ_gps."""
    rng = np.random.default_rng(seed)
    dt, n = 0.025, 4800
    t = np.arange(n) * dt
    v = 2.0 + 0.5 * np.sin(0.1 * t)
    w = 0.25 * np.sin(0.21 * t) + 0.05
    pose = np.zeros((n, 3))
    for k in range(1, n):
        x, y, th = pose[k - 1]
        pose[k] = (x + v[k - 1] * math.cos(th) * dt, y + v[k - 1] * math.sin(th) * dt,
                   th + w[k - 1] * dt)
    stamps = np.round(t * 1e9).astype(np.int64)
    odom = OdomSeries(stamps, v / scale + rng.normal(0, sv, n), w / scale + rng.normal(0, sw, n))
    g = np.arange(0, n, 8)
    c, s = np.cos(pose[g, 2]), np.sin(pose[g, 2])
    gx = pose[g, 0] + c * GPS_X - s * GPS_Y + rng.normal(0, sg, g.size)
    gy = pose[g, 1] + s * GPS_X + c * GPS_Y + rng.normal(0, sg, g.size)
    return odom, stamps[g], gx, gy, pose[g]


def test_fit_odometry_recovers_a_known_scale_and_noise() -> None:
    """Scale to 1 %, each σ to 35 % (the windowed distance fit this replaced gave the car
    park's scale as 0.53–1.10 depending on the window length)."""
    odom, gs, gx, gy, _ = _synthetic_drive(1, 1.05, 0.3, 0.05, 0.1)
    fit = fit_odometry(odom, gs, gx, gy)
    assert fit.scale == pytest.approx(1.05, abs=0.01)
    assert fit.v_std == pytest.approx(0.3, rel=0.35)
    assert fit.omega_std == pytest.approx(0.05, rel=0.35)
    assert fit.gps_std == pytest.approx(0.1, rel=0.35)
    assert math.hypot(fit.start[0], fit.start[1]) < 0.3 and abs(fit.start[2]) < 0.05


def test_gps_heading_is_the_axles_not_the_antennas() -> None:
    """In a turn the antenna ahead of the axle travels off the heading; corrected, the GPS
    poses' heading is the axle's to within the chord's own error."""
    odom, gs, gx, gy, truth = _synthetic_drive(2, 1.0, 0.0, 0.0, 0.0)
    plain = gps_poses(gs, gx, gy)
    fixed = gps_poses(gs, gx, gy, odom)
    err = lambda p: np.abs(np.angle(np.exp(1j * (p.poses[5:-5, 2] - truth[5:-5, 2]))))  # noqa: E731
    assert float(np.max(err(plain))) > 0.3
    assert float(np.max(err(fixed))) < 0.03


def test_fit_odometry_needs_fixes() -> None:
    odom, gs, gx, gy, _ = _synthetic_drive(3, 1.0, 0.1, 0.01, 0.1)
    with pytest.raises(BagError, match=r'needs >= 3 GPS fixes inside the odometry, not 0'):
        fit_odometry(odom, gs + 10**12, gx, gy)
