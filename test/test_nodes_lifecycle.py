"""Lifecycle transitions of both nodes: deactivate, reactivate, clean up, configure again."""
from __future__ import annotations

import pytest
from lifecycle_msgs.msg import State
from rclpy.lifecycle import TransitionCallbackReturn

from ekf_fpga_slam.nodes.composed import ComposedSlam

pytestmark = pytest.mark.ros

SUCCESS = TransitionCallbackReturn.SUCCESS


def _state(node: object) -> int:
    return int(node._state_machine.current_state[0])  # type: ignore[attr-defined]


def test_deactivate_reactivate_cleanup_and_configure_again(ros_domain: int):
    with ComposedSlam() as slam:
        for node in (slam.softcore, slam.accelerator):
            assert _state(node) == State.PRIMARY_STATE_ACTIVE
            assert node.trigger_deactivate() == SUCCESS
            assert _state(node) == State.PRIMARY_STATE_INACTIVE and not node.is_active
            assert node.trigger_activate() == SUCCESS and node.is_active
            assert node.trigger_deactivate() == SUCCESS
            assert node.trigger_cleanup() == SUCCESS
            assert _state(node) == State.PRIMARY_STATE_UNCONFIGURED
            assert node._pubs == {}
        assert slam.softcore.core is None and slam.accelerator.server is None
        for node in (slam.accelerator, slam.softcore):
            assert node.trigger_configure() == SUCCESS
            assert node.trigger_activate() == SUCCESS and node.is_active
        assert slam.softcore.core is not None and slam.accelerator.server is not None
