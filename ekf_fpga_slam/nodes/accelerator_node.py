"""accelerator_node: the emulated FPGA accelerator as a managed ROS 2 node.

Subscribes ``accelerator/request`` and answers on ``accelerator/reply`` (the offload channel,
``msg_adapters.offload``), applying operations strictly in sequence through
:class:`~ekf_fpga_slam.accelerator.machine.Accelerator`. Publishes the map on
``slam/landmarks`` (throttled, and always once more when idle), covariance ellipses on
``slam/landmark_markers`` (throttled, capped to the landmarks nearest the robot), the
timing of every iteration and its health on ``/diagnostics``.
"""
from __future__ import annotations

import sys
import time
from collections.abc import Sequence
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
)
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Float64MultiArray
from visualization_msgs.msg import MarkerArray

from ekf_fpga_slam.errors import EkfSlamError
from ekf_fpga_slam.nodes import params
from ekf_fpga_slam.nodes.common import autostart, run_node
from ekf_fpga_slam.nodes.offload_server import Iteration, OffloadServer
from msg_adapters import diagnostics as diag
from msg_adapters.clouds import map_to_cloud
from msg_adapters.markers import landmark_markers, select_nearest

#: QoS of the offload channel: reliable, deep enough that nothing is dropped.
OFFLOAD_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
#: QoS of the map: reliable, the last map kept for late joiners.
MAP_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                     reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
#: QoS of /diagnostics (reliable, deep: the recorder keeps every iteration's timing).
DIAG_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                      reliability=ReliabilityPolicy.RELIABLE)

NAME = 'accelerator_node'
_IDLE_S = 0.1


class AcceleratorNode(LifecycleNode):
    """The accelerator node.

    :param node_name: node name
    :param kwargs: forwarded to ``LifecycleNode`` (``parameter_overrides``, ``context``…)
    """

    def __init__(self, node_name: str = NAME, **kwargs: Any) -> None:
        """Declare the parameters; configure and activate when ``autostart``."""
        super().__init__(node_name, **kwargs)
        params.declare(self, params.ACCELERATOR)
        self.config: params.AcceleratorNodeParams | None = None
        self.server: OffloadServer | None = None
        self._pubs: dict[str, Any] = {}
        self._sub: Any = None
        self._timers: list[Any] = []
        self._last_map = 0.0
        self._last_markers = 0.0
        self._last_request = 0.0
        self._iterations = 0
        self.is_active = False
        autostart(self)

    # -- lifecycle -----------------------------------------------------------------------
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Read the parameters, build the accelerator and the publishers.

        :param state: the previous state
        :return: SUCCESS, or FAILURE when the configuration is refused
        """
        from ekf_fpga_slam.accelerator.machine import Accelerator
        try:
            cfg = params.AcceleratorNodeParams.from_values(params.read(self, params.ACCELERATOR))
            shared = cfg.shared
            accel = Accelerator(shared.accelerator_config(), shared.init_mu_v,
                                shared.init_Sigma_vv)
        except EkfSlamError as exc:
            self.get_logger().error(f'configuration refused: {exc}')
            return TransitionCallbackReturn.FAILURE
        self.config = cfg
        self.server = OffloadServer(accel, shared.rate_hz)
        self._pubs = {
            'reply': self.create_lifecycle_publisher(Float64MultiArray, 'accelerator/reply',
                                                     OFFLOAD_QOS),
            'map': self.create_lifecycle_publisher(PointCloud2, 'slam/landmarks', MAP_QOS),
            'markers': self.create_lifecycle_publisher(MarkerArray, 'slam/landmark_markers',
                                                       MAP_QOS),
            'diag': self.create_lifecycle_publisher(DiagnosticArray, '/diagnostics',
                                                    DIAG_QOS),
        }
        self.get_logger().info(
            f'configured: {shared.pes} PEs, buffer {shared.buffer}, {shared.banks} banks, '
            f'{shared.clock_mhz} MHz, {shared.precision}, backend {shared.backend}, '
            f'capacity {shared.capacity} landmarks, target {shared.rate_hz} Hz')
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Start serving requests and the periodic publishers.

        :param state: the previous state
        :return: SUCCESS
        """
        assert self.config is not None
        self._sub = self.create_subscription(Float64MultiArray, 'accelerator/request',
                                             self._on_request, OFFLOAD_QOS)
        self._timers = [
            self.create_timer(_IDLE_S, self._on_idle_timer),
            self.create_timer(self.config.diagnostics_period_s, self._publish_health),
        ]
        super().on_activate(state)
        self.is_active = True
        self._publish_map(force=True)
        return TransitionCallbackReturn.SUCCESS

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Stop serving requests.

        :param state: the previous state
        :return: SUCCESS
        """
        self._stop()
        self.is_active = False
        super().on_deactivate(state)
        return TransitionCallbackReturn.SUCCESS

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Drop the accelerator and the publishers.

        :param state: the previous state
        :return: SUCCESS
        """
        self._stop()
        for pub in self._pubs.values():
            self.destroy_lifecycle_publisher(pub)
        self._pubs = {}
        self.server = None
        self.config = None
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Release everything.

        :param state: the previous state
        :return: SUCCESS
        """
        return self.on_cleanup(state)

    def _stop(self) -> None:
        if self._sub is not None:
            self.destroy_subscription(self._sub)
            self._sub = None
        for t in self._timers:
            self.destroy_timer(t)
        self._timers = []

    # -- work ----------------------------------------------------------------------------
    def _on_request(self, msg: Float64MultiArray) -> None:
        server = self.server
        if server is None:
            return
        self._last_request = time.monotonic()
        reply = server.handle_msg(msg)
        if server.stats.malformed and server.stats.last_error:
            self.get_logger().warn(f'request refused: {server.stats.last_error}',
                                   throttle_duration_sec=1.0)
        if reply is not None:
            self._pubs['reply'].publish(reply)
        self._publish_iterations(server.take_finished())
        self._publish_map()

    def _on_idle_timer(self) -> None:
        server = self.server
        if server is None:
            return
        if time.monotonic() - self._last_request < _IDLE_S:
            return
        if server.has_open_iteration:
            server.close_iteration()
            self._publish_iterations(server.take_finished())
        if server.dirty:
            self._publish_map(force=True)

    def _publish_iterations(self, done: Sequence[Iteration]) -> None:
        if not done or self.server is None:
            return
        hw = self._hardware_id()
        statuses = []
        for it in done:
            self._iterations += 1
            values = it.values(self.server.rate_hz)
            values['iteration'] = self._iterations
            margin = float(values['realtime_margin_s'])  # type: ignore[arg-type]
            level = diag.OK if margin >= 0.0 else diag.WARN
            text = (f'{it.n_features} landmarks, {it.emulated_s * 1e3:.3f} ms emulated, '
                    f'margin {margin * 1e3:.3f} ms')
            statuses.append(diag.status(f'{self.get_name()}: timing', hw, level, text, values))
        self._pubs['diag'].publish(diag.array(self._now_ns(), statuses))

    def _publish_health(self) -> None:
        server = self.server
        if server is None:
            return
        st = server.stats
        values: dict[str, object] = {
            'state': 'active', 'n_features': server.accelerator.n_features,
            'accel_epoch': server.accelerator.accel_epoch,
            'last_applied': server.accelerator.last_applied, 'iterations': self._iterations,
            **st.values()}
        bad = st.malformed + st.rejected + st.out_of_order + st.capacity
        level = diag.OK if bad == 0 else diag.WARN
        text = 'ok' if bad == 0 else f'{bad} requests refused; last: {st.last_error}'
        self._pubs['diag'].publish(diag.array(self._now_ns(), [
            diag.status(f'{self.get_name()}: health', self._hardware_id(), level, text,
                        values)]))

    def _publish_map(self, force: bool = False) -> None:
        server, cfg = self.server, self.config
        if server is None or cfg is None:
            return
        now = time.monotonic()
        if not force and (not server.dirty or now - self._last_map < cfg.map_period_s):
            return
        accel = server.accelerator
        ids, xy, cov = accel.landmarks()
        stamp = self._now_ns()
        self._pubs['map'].publish(map_to_cloud(stamp, cfg.shared.map_frame, ids, xy, cov))
        self._last_map = now
        server.dirty = False
        if now - self._last_markers >= cfg.markers_period_s or force:
            mu_v, _ = accel.pose()
            sel = select_nearest(xy, mu_v[:2], cfg.markers_max)
            self._pubs['markers'].publish(landmark_markers(stamp, cfg.shared.map_frame, ids, xy,
                                                           cov, indices=sel))
            self._last_markers = now

    def _hardware_id(self) -> str:
        s = self.config.shared if self.config else params.SharedParams()
        return (f'emulated FPGA EKF: {s.pes} PEs x {s.buffer} words, {s.banks} banks, '
                f'{s.clock_mhz} MHz, {s.precision}, {s.backend}')

    def _now_ns(self) -> int:
        return int(self.get_clock().now().nanoseconds)


def main(argv: Sequence[str] | None = None) -> int:
    """Run accelerator_node (the ``accelerator_node`` console script).

    :param argv: command line (default ``sys.argv``), ROS arguments included
    :return: exit status
    """
    return run_node(AcceleratorNode, NAME, argv)


if __name__ == '__main__':
    sys.exit(main())
