"""The nodes started from a colcon install, found through the ament index as ``ros2 run`` does."""
from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import rclpy
import yaml
from geometry_msgs.msg import PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
from node_inputs import PARAMS, make_inputs
from rclpy.executors import SingleThreadedExecutor
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import UInt64

from ekf_fpga_slam.nodes.softcore_node import POSE_QOS, PROGRESS_QOS
from msg_adapters.clouds import detections_to_cloud
from msg_adapters.geometry import odometry_msg

pytestmark = pytest.mark.ros


def _install_env(install: Path) -> dict[str, str]:
    prefix = install / 'ekf_fpga_slam'
    site = next((prefix / 'lib').glob('python3*/site-packages'))
    env = dict(os.environ)
    env['AMENT_PREFIX_PATH'] = str(prefix)
    env['PYTHONPATH'] = os.pathsep.join([str(site), env.get('PYTHONPATH', '')]).rstrip(os.pathsep)
    return env


def _ros2_run(env: dict[str, str], executable: str) -> Path:
    """Resolve an executable the way ``ros2 run ekf_fpga_slam <exe>`` does."""
    code = ('from ament_index_python.packages import get_package_prefix; '
            "print(get_package_prefix('ekf_fpga_slam'))")
    prefix = subprocess.run([sys.executable, '-c', code], env=env, check=True, cwd='/',
                            capture_output=True, text=True).stdout.strip()
    path = Path(prefix) / 'lib' / 'ekf_fpga_slam' / executable
    assert path.is_file() and os.access(path, os.X_OK), path
    return path


def test_installed_nodes_start_and_talk(colcon_install: Path, ros_domain: int, tmp_path: Path):
    env = _install_env(colcon_install)
    params = tmp_path / 'params.yaml'
    params.write_text(yaml.safe_dump({'/**': {'ros__parameters': PARAMS}}))
    where = subprocess.run([sys.executable, '-c',
                            'import ekf_fpga_slam; print(ekf_fpga_slam.__file__)'],
                           env=env, check=True, capture_output=True, text=True,
                           cwd=tmp_path).stdout
    assert str(colcon_install) in where, f'the install is not what runs: {where}'
    procs = [subprocess.Popen([str(_ros2_run(env, exe)), '--ros-args', '--params-file',
                               str(params)], env=env, cwd=tmp_path, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True)
             for exe in ('accelerator_node', 'softcore_node')]
    inputs = make_inputs(n_odom=10)
    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        node = rclpy.create_node('colcon_feeder', context=context)
        ex = SingleThreadedExecutor(context=context)
        ex.add_node(node)
        po = node.create_publisher(Odometry, 'odom', 1000)
        pl = node.create_publisher(PointCloud2, 'landmarks', 1000)
        poses: list[object] = []
        progress: list[int] = []
        node.create_subscription(PoseWithCovarianceStamped, 'slam/pose', poses.append, POSE_QOS)
        node.create_subscription(UInt64, 'softcore/processed', lambda m: progress.append(m.data),
                                 PROGRESS_QOS)

        def spin_until(cond, timeout: float) -> bool:
            end = time.monotonic() + timeout
            while not cond():
                if time.monotonic() > end or any(p.poll() is not None for p in procs):
                    return False
                ex.spin_once(timeout_sec=0.05)
            return True

        assert spin_until(lambda: po.get_subscription_count() > 0 and bool(progress), 30.0)
        for ev in inputs.events:
            if ev[0] == 'odom':
                po.publish(odometry_msg(ev[1], ev[2], ev[3]))
            else:
                pl.publish(detections_to_cloud(ev[1], 'base_link', ev[2], ev[3]))
        assert spin_until(lambda: progress[-1] == inputs.count, 60.0), progress[-1:]
        assert poses
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
        for p in procs:
            if p.poll() is None:
                p.send_signal(2)
        outs = [p.communicate(timeout=20)[0] for p in procs]
    assert all(p.returncode == 0 for p in procs), outs
