"""landmark_extractor_node through DDS, and the LaserScan adapter it reads with."""
from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
import pytest
import rclpy
from rclpy.context import Context
from rclpy.exceptions import InvalidParameterValueException
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import LaserScan, PointCloud2

from ekf_fpga_slam.bags.scan_sim import cast
from ekf_fpga_slam.errors import ConfigError
from ekf_fpga_slam.nodes.landmark_extractor_node import LandmarkExtractorNode
from msg_adapters.clouds import detections_from_cloud
from msg_adapters.errors import FieldError, NonFiniteError, RangeError, ShapeError
from msg_adapters.scan import scan_from_msg, scan_to_msg

BEAMS = 720
INC = math.pi / BEAMS
A0 = -0.5 * math.pi + 0.5 * INC
POLES = np.array([[4.0, 1.0], [6.0, -2.0]])


def pole_scan(stamp_ns: int = 1_700_000_000_123_000_000) -> LaserScan:
    rel = A0 + INC * np.arange(BEAMS)
    r, _ = cast((0.0, 0.0), rel, POLES, np.array([0.1, 0.15]), np.zeros((0, 2, 2)))
    r[r > 20.0] = np.inf
    return scan_to_msg(stamp_ns, 'laser_front', A0, INC, r, 0.05, 20.0)


# -- adapter -----------------------------------------------------------------------------------
def test_scan_round_trip() -> None:
    msg = pole_scan()
    s = scan_from_msg(msg)
    assert s.stamp_ns == 1_700_000_000_123_000_000 and s.frame_id == 'laser_front'
    assert s.ranges.shape == (BEAMS,) and s.intensities is None
    assert math.isclose(s.angle_increment, INC, rel_tol=1e-6)
    assert np.isinf(s.ranges).sum() > BEAMS // 2       # no return kept as +inf


def _bad(**kw: Any) -> LaserScan:
    msg = pole_scan()
    for k, v in kw.items():
        setattr(msg, k, v)
    return msg


@pytest.mark.parametrize(('kw', 'exc', 'match'), [
    ({'angle_max': 0.0}, ShapeError, r'scan must hold .* = 361 ranges for angles .*, not 720'),
    ({'angle_increment': 0.0}, RangeError, r'angle_increment must be non-zero'),
    ({'range_max': float('inf')}, NonFiniteError, r'scan range_max must be finite, not inf'),
    ({'range_min': 30.0}, RangeError, r'range_min < range_max, not range_min = 30.0'),
    ({'intensities': [1.0, 2.0]}, ShapeError,
     r'intensities must be empty or hold 720 values like ranges, not 2'),
])
def test_scan_errors(kw: dict[str, Any], exc: type[Exception], match: str) -> None:
    with pytest.raises(exc, match=match):
        scan_from_msg(_bad(**kw))


def test_scan_refuses_negative_ranges_and_other_types() -> None:
    msg = pole_scan()
    r = np.asarray(msg.ranges)
    r[3] = -1.0
    msg.ranges = r.astype(np.float32).tolist()
    with pytest.raises(RangeError, match=r'ranges must be >= 0 \(or NaN/±inf\), not -1.0 at '
                                         r'indices \[3\]'):
        scan_from_msg(msg)
    with pytest.raises(FieldError, match='scan must be a sensor_msgs/msg/LaserScan, not int'):
        scan_from_msg(3)
    with pytest.raises(FieldError, match='intensities must hold 720 values like ranges, not 1'):
        scan_to_msg(0, 'l', A0, INC, np.ones(BEAMS), 0.0, 10.0, [1.0])


# -- node ----------------------------------------------------------------------------------
@pytest.fixture
def context(ros_domain: int) -> Any:
    ctx = Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.try_shutdown(context=ctx)


@pytest.mark.parametrize('reliability', [ReliabilityPolicy.BEST_EFFORT,
                                         ReliabilityPolicy.RELIABLE])
def test_node_turns_scans_into_landmarks(context: Context,
                                         reliability: ReliabilityPolicy) -> None:
    node = LandmarkExtractorNode(context=context)
    peer = rclpy.create_node('scan_peer', context=context)
    got: list[PointCloud2] = []
    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=reliability)
    pub = peer.create_publisher(LaserScan, 'scan', qos)
    peer.create_subscription(PointCloud2, 'landmarks', got.append,
                             QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
    ex = SingleThreadedExecutor(context=context)
    ex.add_node(node)
    ex.add_node(peer)
    try:
        deadline = time.monotonic() + 20.0
        while not got and time.monotonic() < deadline:
            if pub.get_subscription_count() > 0:
                pub.publish(pole_scan())
            ex.spin_once(timeout_sec=0.05)
        assert got, f'no landmarks within 20 s ({reliability.name} publisher)'
        d = detections_from_cloud(got[0])
        assert d.stamp_ns == 1_700_000_000_123_000_000 and d.frame_id == 'laser_front'
        assert np.all(d.ids == -1) and d.xyz.shape == (2, 3)
        err = np.min(np.hypot(d.xyz[:, None, 0] - POLES[None, :, 0],
                              d.xyz[:, None, 1] - POLES[None, :, 1]), axis=0)
        assert np.all(err < 0.05)
        # a malformed scan is counted and skipped
        bad = pole_scan()
        bad.angle_max = 0.0
        node._on_scan(bad)
        assert node.rejected['bad_shape'] == 1
    finally:
        ex.shutdown()
        peer.destroy_node()
        node.destroy_node()


def test_node_parameters_have_ranges(context: Context) -> None:
    node = LandmarkExtractorNode(context=context)
    try:
        d = node.describe_parameter('max_diameter')
        assert d.floating_point_range[0].to_value == 10.0
        res = node.set_parameters([Parameter('min_diameter', value=0.8)])[0]
        assert not res.successful and 'min_diameter must be < max_diameter' in res.reason
        assert node.set_parameters([Parameter('max_diameter', value=1.0)])[0].successful
        assert node.extractor.config.max_diameter == 1.0
    finally:
        node.destroy_node()
    with pytest.raises(InvalidParameterValueException):
        LandmarkExtractorNode(context=context, parameter_overrides=[
            Parameter('min_beams', value=0)])
    with pytest.raises(ConfigError, match='min_diameter must be < max_diameter'):
        LandmarkExtractorNode(context=context, parameter_overrides=[
            Parameter('min_diameter', value=0.7)])
