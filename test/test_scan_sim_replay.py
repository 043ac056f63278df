"""sim --scan writes a LaserScan bag; replay plays it through the scan front-end and the nodes."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ekf_fpga_slam.bags.scan_sim import ScanSimConfig
from ekf_fpga_slam.bags.scans import read_scans
from ekf_fpga_slam.bags.storage import bag_topics, read_bag, read_params
from ekf_fpga_slam.cli import main as cli
from ekf_fpga_slam.errors import ConfigError


@pytest.fixture(scope='module')
def scan_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    bag = tmp_path_factory.mktemp('scan') / 'world'
    assert cli(['sim', '--scan', '--out', str(bag), '--landmarks', '20', '--duration', '6',
                '--seed', '2', '--rate-hz', '5', '--odom-hz', '20', '--beams', '540']) == 0
    return bag


def test_sim_scan_writes_scans_and_pole_truth(scan_bag: Path) -> None:
    topics = bag_topics(scan_bag)
    assert topics['scan'] == ('sensor_msgs/msg/LaserScan', 30)
    assert 'landmarks' not in topics
    assert topics['ground_truth/landmarks'][1] == 1 and topics['odom'][1] == 121
    scans = read_scans(scan_bag)
    assert all(s.scan.ranges.size == 540 and s.frame_id == 'laser' for s in scans)
    r = np.concatenate([s.scan.ranges for s in scans])
    assert np.isinf(r).any() and np.isfinite(r).any()
    p = read_params(scan_bag / 'params.yaml')
    assert 0.0 < p['range_std'] < 0.1 and 0.0 < p['bearing_std'] < 0.05
    truth = next(iter(read_bag(scan_bag, ['ground_truth/landmarks']))).msg
    assert truth.width == 20


def test_scan_sim_config_errors() -> None:
    with pytest.raises(ConfigError, match=r'miss_rate must be in \[0, 1\), not 1.0'):
        ScanSimConfig(miss_rate=1.0)
    with pytest.raises(ConfigError, match=r'diameters must satisfy 0 < min_diameter <= '
                                          r'max_diameter, not 0.5, 0.2'):
        ScanSimConfig(min_diameter=0.5, max_diameter=0.2)


@pytest.mark.ros
def test_replay_runs_the_scan_front_end(scan_bag: Path, tmp_path: Path, ros_domain: int) -> None:
    out = tmp_path / 'run'
    proc = subprocess.run([sys.executable, '-m', 'ekf_fpga_slam.cli', 'replay', str(scan_bag),
                           '--record', str(out), '--quiet', '--timeout', '120',
                           '--backend', 'host'],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert 'played odom 121, scan 30; processed 151;' in proc.stdout
    rec = bag_topics(out)
    assert rec['slam/landmarks'][1] > 0
    last = list(read_bag(out, ['slam/landmarks']))[-1].msg
    assert last.width >= 5                              # poles mapped from the scans
