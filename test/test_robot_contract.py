"""The contract a robot stack relies on: map -> odom against the driver's odom, one transform
per stamp, a periodic re-broadcast, data-time map stamps, and sensor QoS."""
from __future__ import annotations

import math
import os
import time
from typing import Any

import numpy as np
import pytest
import rclpy
from nav_msgs.msg import Odometry
from node_harness import FakePub, NodePair
from node_inputs import PARAMS, make_inputs
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

from ekf_fpga_slam.models import se2_compose, wrap_angle
from ekf_fpga_slam.nodes.softcore_node import SoftcoreNode
from msg_adapters import clouds
from msg_adapters.geometry import (
    OdomFrame,
    odom_poses,
    odometry_msg,
    pose_from_msg,
    quaternion_to_yaw,
)
from msg_adapters.stamps import stamp_to_ns

pytestmark = pytest.mark.ros

OVERRIDES = {**PARAMS, 'input_merge_timeout_s': 0.001, 'known_gate_confidence': 0.0}


class FakeBroadcaster:
    """A tf2_ros.TransformBroadcaster stand-in that keeps what it is sent."""

    def __init__(self) -> None:
        self.sent: list[Any] = []

    def sendTransform(self, t: Any) -> None:
        self.sent.append(t)


def _drive(pair: NodePair, drift: float) -> list[np.ndarray]:
    """Feed the synthetic inputs with a driver pose that drifts off the twist's integral.

    :return: the driver's odom pose of each odometry message
    """
    inputs = make_inputs(n_odom=20)
    odom = [ev for ev in inputs.events if ev[0] == 'odom']
    poses = odom_poses([e[1] for e in odom], [e[2] for e in odom], [e[3] for e in odom])
    poses[:, 0] += drift * np.arange(len(poses))       # the driver's own integration differs
    poses[:, 2] += 0.5 * drift * np.arange(len(poses))
    k = 0
    for ev in inputs.events:
        if ev[0] == 'odom':
            pair.sc._on_odom(odometry_msg(ev[1], ev[2], ev[3], pose=poses[k]))
            k += 1
        else:
            pair.sc._on_landmarks(clouds.detections_to_cloud(ev[1], 'base_link', ev[2], ev[3]))
        pair.drain()
    pair.settle()
    return list(poses)


def _worst_composition_error(pair: NodePair) -> float:
    """Largest |map->odom ∘ odom->base − slam/pose| over the estimates [m], odom->base being
    the driver's pose of the last odometry message at or before the stamp, advanced by its
    twist held."""
    frame = OdomFrame('message')
    for m in pair.sent_odom:
        frame.add(stamp_to_ns(m.header.stamp), m.twist.twist.linear.x, m.twist.twist.angular.z,
                  np.array([m.pose.pose.position.x, m.pose.pose.position.y,
                            quaternion_to_yaw(m.pose.pose.orientation)]))
    poses = [pose_from_msg(m) for m in pair.sc._pubs['pose'].msgs]
    tfs = pair.sc._pubs['map_to_odom'].msgs
    assert len(poses) == len(tfs) > 10
    worst = 0.0
    for (s, mu, _), t in zip(poses, tfs, strict=True):
        assert stamp_to_ns(t.header.stamp) == s
        m_o = np.array([t.transform.translation.x, t.transform.translation.y,
                        quaternion_to_yaw(t.transform.rotation)])
        c = se2_compose(m_o, frame.pose_at(s))
        worst = max(worst, float(np.hypot(*(c[:2] - mu[:2]))),
                    abs(wrap_angle(float(c[2] - mu[2]))))
    return worst


def _pair(ros_domain: int, **extra: object) -> NodePair:
    pair = NodePair({**OVERRIDES, **extra})
    pair.sent_odom = []  # type: ignore[attr-defined]
    on_odom = pair.sc._on_odom

    def spy(msg: Odometry) -> None:
        pair.sent_odom.append(msg)  # type: ignore[attr-defined]
        on_odom(msg)
    pair.sc._on_odom = spy  # type: ignore[method-assign]
    return pair


@pytest.mark.parametrize('source, holds', [('message', True), ('twist', False)])
def test_map_to_odom_composes_with_the_drivers_odom_to_slam_pose(
        ros_domain: int, source: str, holds: bool) -> None:
    """With odom_source 'message' the contract holds to 1e-9; the twist integral (what the
    node used before) is off by the driver's drift, which shows the check can fail."""
    pair = _pair(ros_domain, odom_source=source)
    try:
        _drive(pair, drift=0.01)
        worst = _worst_composition_error(pair)
    finally:
        pair.close()
    assert (worst < 1e-9) is holds, worst


def test_one_tf_per_stamp_the_last_estimate_and_a_periodic_rebroadcast(ros_domain: int) -> None:
    pair = _pair(ros_domain, transform_publish_period=0.01)
    try:
        tf = pair.sc._tf = FakeBroadcaster()
        inputs = make_inputs(n_odom=20)
        # a frame at an odometry stamp: two estimates (odometry, then the frame's update) share it
        ev = next(e for e in inputs.events if e[0] == 'frame')
        same = ('frame', inputs.events[0][1] + 300_000_000, ev[2], ev[3])
        for e in sorted([*inputs.events, same], key=lambda e: (e[1], e[0] != 'odom')):
            if e[0] == 'odom':
                pair.sc._on_odom(odometry_msg(e[1], e[2], e[3]))
            else:
                pair.sc._on_landmarks(clouds.detections_to_cloud(e[1], 'base_link', e[2], e[3]))
            pair.drain()
        pair.settle()
        time.sleep(0.06)
        pair.sc._on_tick()           # idle: the held transform goes out
        stamps = [stamp_to_ns(t.header.stamp) for t in tf.sent]
        poses = pair.sc._pubs['pose'].msgs
        assert len(poses) == len(inputs.events) + 1          # one slam/pose per input
        assert stamps == sorted(set(stamps))                 # one transform per stamp
        assert len(stamps) == len({stamp_to_ns(p.header.stamp) for p in poses})
        last_of = {stamp_to_ns(t.header.stamp): t for t in pair.sc._pubs['map_to_odom'].msgs}
        for t in tf.sent:                                    # the stamp's last estimate
            assert t.transform == last_of[stamp_to_ns(t.header.stamp)].transform
        # standing still: re-broadcast, stamped now, same transform
        n = len(tf.sent)
        time.sleep(0.02)
        pair.sc._republish_tf()
        assert len(tf.sent) == n + 1 and tf.sent[-1].transform == tf.sent[-2].transform
        assert stamp_to_ns(tf.sent[-1].header.stamp) > stamps[-1]
    finally:
        pair.close()


def test_map_and_markers_carry_the_data_stamp(ros_domain: int) -> None:
    pair = _pair(ros_domain)
    try:
        pair.acc._pubs['markers'] = FakePub()
        _drive(pair, drift=0.0)
        pair.acc._publish_map(force=True)
        last = max(e[1] for e in make_inputs(n_odom=20).events)
        applied = pair.acc.server.state_stamp_ns
        assert 0 < applied <= last      # an input's stamp, not the clock's now (1.8e18 ns)
        assert stamp_to_ns(pair.acc._pubs['map'].msgs[-1].header.stamp) == applied
        assert stamp_to_ns(pair.acc._pubs['markers'].msgs[-1].markers[0].header.stamp) == applied
    finally:
        pair.close()


def _spin_until(ex: SingleThreadedExecutor, done: Any, timeout: float = 10.0) -> None:
    end = time.monotonic() + timeout
    while not done() and time.monotonic() < end:
        ex.spin_once(timeout_sec=0.05)


@pytest.mark.parametrize('reliability', [ReliabilityPolicy.BEST_EFFORT,
                                         ReliabilityPolicy.RELIABLE])
def test_best_effort_and_reliable_publishers_both_drive_the_default_node(
        ros_domain: int, reliability: ReliabilityPolicy) -> None:
    assert os.environ.get('ROS_AUTOMATIC_DISCOVERY_RANGE') == 'LOCALHOST'
    context = Context()
    rclpy.init(context=context)
    try:
        params = [Parameter(k, value=v) for k, v in OVERRIDES.items()]
        sc = SoftcoreNode(context=context, parameter_overrides=params)
        sc._link_ready = lambda: False  # type: ignore[method-assign]  (no accelerator here)
        feeder = rclpy.create_node('driver', context=context)
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=reliability)
        pub = feeder.create_publisher(Odometry, 'odom', qos)
        ex = SingleThreadedExecutor(context=context)
        ex.add_node(sc)
        ex.add_node(feeder)
        _spin_until(ex, lambda: pub.get_subscription_count() > 0)
        assert pub.get_subscription_count() == 1
        got: list[int] = []
        on = sc._merger.push

        def spy(stream: str, stamp: int, *a: Any) -> None:
            got.append(stamp)
            on(stream, stamp, *a)
        sc._merger.push = spy  # type: ignore[method-assign]
        for k in range(5):
            pub.publish(odometry_msg(k * 100_000_000, 0.5, 0.1))
        _spin_until(ex, lambda: len(got) == 5)
        assert got == [k * 100_000_000 for k in range(5)]
        assert sc.incompatible_qos == 0
        ex.shutdown()
        sc.destroy_node()
        feeder.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)


def test_incompatible_qos_is_counted_and_logged_once(ros_domain: int) -> None:
    """A reliable subscription (input_reliability: reliable) never hears a best-effort
    driver: the node says so once per topic and policy and counts it."""
    context = Context()
    rclpy.init(context=context)
    try:
        params = [Parameter(k, value=v) for k, v in
                  {**OVERRIDES, 'input_reliability': 'reliable'}.items()]
        sc = SoftcoreNode(context=context, parameter_overrides=params)
        feeder = rclpy.create_node('driver', context=context)
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                         reliability=ReliabilityPolicy.BEST_EFFORT)
        feeder.create_publisher(Odometry, 'odom', qos)
        feeder.create_publisher(Odometry, 'odom', qos)   # a second one: still logged once
        ex = SingleThreadedExecutor(context=context)
        ex.add_node(sc)
        ex.add_node(feeder)
        _spin_until(ex, lambda: sc.incompatible_qos >= 2)
        assert sc.incompatible_qos >= 2
        assert sc._qos_logged == {('odom', 'RELIABILITY')}
        ex.shutdown()
        sc.destroy_node()
        feeder.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)


def test_yaw_drift_helper_is_exact() -> None:
    """odom_poses integrates a held twist exactly (the arc of the motion model)."""
    p = odom_poses([0, 1_000_000_000], [1.0, 0.0], [math.pi / 2, 0.0])
    np.testing.assert_allclose(p[1], [2 / math.pi, 2 / math.pi, math.pi / 2], atol=1e-12)
