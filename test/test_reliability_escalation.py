"""A reply that contradicts the request in flight: re-synchronised or ERROR, never a loop."""
from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest
from nav_msgs.msg import Odometry
from node_inputs import PARAMS, make_inputs
from rclpy.node import Node
from sensor_msgs.msg import PointCloud2

from ekf_fpga_slam.nodes.composed import ComposedSlam
from ekf_fpga_slam.nodes.softcore_node import MAX_RESYNCS
from ekf_fpga_slam.protocol import Read, Request, Status
from msg_adapters.clouds import detections_to_cloud
from msg_adapters.geometry import odometry_msg
from msg_adapters.offload import msg_to_request, reply_to_msg

pytestmark = pytest.mark.ros


class Inputs:
    def __init__(self, slam: ComposedSlam) -> None:
        self.node = Node('escalation_inputs', context=slam.context)
        slam.executor.add_node(self.node)
        self.odom = self.node.create_publisher(Odometry, 'odom', 1000)
        self.frames = self.node.create_publisher(PointCloud2, 'landmarks', 1000)

    def publish(self, events: list[tuple]) -> None:
        for ev in events:
            if ev[0] == 'odom':
                self.odom.publish(odometry_msg(ev[1], ev[2], ev[3]))
            else:
                self.frames.publish(detections_to_cloud(ev[1], 'base_link', ev[2], ev[3]))


def _state(slam: ComposedSlam) -> str:
    assert slam.softcore is not None
    return str(slam.softcore._state_machine.current_state[1])


def test_a_duplicate_answer_to_the_request_in_flight_ends_resynchronised(ros_domain: int
                                                                         ) -> None:
    # The reproduction: the accelerator has applied the soft-core's next seq with another
    # request (here: consumed behind its back), so it answers DUPLICATE to every resend.
    # Before, the soft-core re-sent forever; now it re-synchronises within 10 s.
    inputs = make_inputs(n_odom=40)
    half = inputs.count // 2
    with ComposedSlam({**PARAMS, 'request_timeout_s': 2.0}) as slam:
        sc, acc = slam.softcore, slam.accelerator
        assert sc is not None and acc is not None and acc.server is not None
        feed = Inputs(slam)
        assert slam.spin_until(lambda: sc._link_ready() and feed.odom.get_subscription_count()
                               > 0, 10.0)
        first = inputs.events[:half]
        feed.publish(first)
        assert slam.spin_until(lambda: sc.processed == len(first) and sc.core is not None
                               and sc.core.idle, 20.0)
        core = sc.core
        assert core is not None
        accel = acc.server.accelerator
        old_epoch, last = core.epoch, accel.last_applied
        stolen = accel.handle(Request(last + 1, old_epoch, Read()))
        assert stolen.status == Status.OK
        t0 = time.monotonic()
        rest = inputs.events[half:]
        assert len(rest) > 10
        feed.publish(rest)
        assert slam.spin_until(lambda: core.totals.resyncs == 1, 10.0), (
            core.desynchronised, sc.protocol_errors, sc.last_error, sc.processed, core.queued,
            core.outstanding, accel.last_applied, sc.resends)
        assert time.monotonic() - t0 < 10.0
        # the first DUPLICATE is refused (a right answer may follow), its repeat after
        # the resend is the desynchronisation
        assert sc.protocol_errors == 2 and 'DUPLICATE' in sc.last_error
        assert f'request {last + 1} (epoch {old_epoch}' in sc.last_error
        assert slam.spin_until(lambda: sc.processed == inputs.count and core.idle, 20.0)
        assert core.epoch != old_epoch and accel.epoch == core.epoch
        assert accel.last_applied > 1 and _state(slam) == 'active'
        assert core.n_features == accel.n_features
        np.testing.assert_array_equal(core.landmark_ids, accel.landmarks()[0])
        assert sc.resends <= 2          # one resend found the repeat; no storm


def test_a_contradiction_no_resync_resolves_ends_in_error(ros_domain: int) -> None:
    # An accelerator that answers every request DUPLICATE: each re-synchronisation fails
    # the same way; after MAX_RESYNCS the soft-core goes to ERROR through the lifecycle.
    with ComposedSlam({**PARAMS, 'request_timeout_s': 0.2}) as slam:
        sc, acc = slam.softcore, slam.accelerator
        assert sc is not None and acc is not None and acc.server is not None
        server = acc.server

        def duplicate(msg: object) -> object:
            req = msg_to_request(msg)
            rep = server.accelerator.handle(req)
            return reply_to_msg(dataclasses.replace(rep, status=Status.DUPLICATE,
                                                    error='forced'))
        server.handle_msg = duplicate  # type: ignore[method-assign]
        feed = Inputs(slam)
        assert slam.spin_until(lambda: feed.odom.get_subscription_count() > 0, 10.0)
        feed.publish(make_inputs(n_odom=5).events)
        t0 = time.monotonic()
        assert slam.spin_until(lambda: _state(slam) == 'unconfigured', 10.0), (
            _state(slam), sc.protocol_errors, sc.last_error)
        assert time.monotonic() - t0 < 10.0
        assert sc.protocol_errors == 2 * (MAX_RESYNCS + 1)
        assert f'{MAX_RESYNCS} re-synchronisations with the accelerator in a row' \
            in sc.error_reason and 'DUPLICATE' in sc.error_reason
        assert sc.core is None and not sc.is_active
