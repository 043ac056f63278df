"""convert carpark: the ACFR car park run to a scan bag (skips without ../shared/datasets)."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from conftest import DATASETS

from ekf_fpga_slam.bags.carpark import (
    ENCODER_H,
    LASER_X,
    LASER_Y,
    WHEELBASE,
    axle_twist,
    load_carpark,
)
from ekf_fpga_slam.bags.scans import read_scans
from ekf_fpga_slam.bags.storage import bag_topics, read_params
from ekf_fpga_slam.bags.streams import read_input_bag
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


@pytest.mark.xfail(strict=True, reason='the converted initial pose is 1.8 m from the first GPS '
                   'fix (rear axle at (6.98, 7.81), fix at (5.23, 8.02)): the initial-pose fit '
                   'and the antenna placement disagree; the car park targets are not met')
def test_initial_pose_is_at_the_first_gps_fix(carpark: Path, tmp_path: Path) -> None:
    out = tmp_path / 'carpark'
    assert cli(['convert', 'carpark', str(carpark), '--out', str(out)]) == 0
    data, p = read_input_bag(out), read_params(out / 'params.yaml')
    assert data.truth is not None
    assert np.allclose([p['init_x'], p['init_y']], data.truth.poses[0, :2], atol=0.5)
