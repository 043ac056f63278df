"""Helpers shared by the two lifecycle nodes: the lifecycle teardown, autostart, ``main``."""
from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from typing import Any

import rclpy
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn

from ekf_fpga_slam.errors import ConfigError
from ekf_fpga_slam.parameters import P


class ManagedNode(LifecycleNode):
    """The teardown both managed nodes share; subclasses fill in the three hooks.

    ``_stop`` removes what activation created (subscriptions, timers, services),
    ``_flush`` saves what must survive (the accelerator's final checkpoint), and ``_release``
    drops what configuration built (the core and its config).
    """

    _pubs: dict[str, Any]
    is_active: bool
    #: set by :func:`autostart`: ``autostart`` was true and configure or activate failed
    autostart_failed = False

    def _stop(self) -> None:
        """Remove what activation created."""

    def _flush(self) -> None:
        """Save what must outlive deactivation."""

    def _release(self) -> None:
        """Drop what configuration built."""

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Stop serving (what is queued stays queued until reactivation).

        :param state: the previous state
        :return: SUCCESS
        """
        self._stop()
        self._flush()
        self.is_active = False
        super().on_deactivate(state)
        return TransitionCallbackReturn.SUCCESS

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Drop the core and the publishers.

        :param state: the previous state
        :return: SUCCESS
        """
        self._stop()
        self._flush()
        for pub in self._pubs.values():
            self.destroy_lifecycle_publisher(pub)
        self._pubs = {}
        self._release()
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Release everything.

        :param state: the previous state
        :return: SUCCESS
        """
        return self.on_cleanup(state)


def autostart(node: ManagedNode) -> bool:
    """Configure and activate ``node`` when its ``autostart`` parameter is true.

    :param node: the managed node (declares ``autostart``)
    :return: True when the node ended up active (False also sets ``node.autostart_failed``
        when configure or activate failed)
    """
    if not P.autostart.check(node.get_parameter(P.autostart.name).value):
        node.get_logger().info('autostart is false: waiting for lifecycle transitions')
        return False
    if node.trigger_configure() != TransitionCallbackReturn.SUCCESS:
        node.get_logger().error('autostart: configure failed')
        node.autostart_failed = True
        return False
    if node.trigger_activate() != TransitionCallbackReturn.SUCCESS:
        node.get_logger().error('autostart: activate failed')
        node.autostart_failed = True
        return False
    return True


def run_node(factory: Callable[[], Any], name: str, argv: Sequence[str] | None) -> int:
    """Run one node until shutdown (rclpy.init / spin / destroy_node / try_shutdown).

    A parameter refused at start-up, or a failed autostart (of a lifecycle node with an
    ``autostart`` parameter), ends the process with status 1 and the reason on stderr.

    :param factory: builds the node (after rclpy.init)
    :param name: the node's name for messages
    :param argv: command line (default ``sys.argv``), ROS arguments included
    :return: exit status
    """
    rclpy.init(args=list(argv) if argv is not None else sys.argv)
    node = None
    status = 0
    try:
        node = factory()
        if getattr(node, 'autostart_failed', False):
            print(f'{name}: autostart failed (see the log above)', file=sys.stderr)
            status = 1
        else:
            rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ParameterException, ConfigError) as exc:
        print(f'{name}: parameter refused: {exc}', file=sys.stderr)
        status = 1
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return status
