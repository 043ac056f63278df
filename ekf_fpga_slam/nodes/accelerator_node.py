"""accelerator_node: the emulated FPGA accelerator as a managed ROS 2 node.

Subscribes ``accelerator/request`` and answers on ``accelerator/reply`` (the offload channel,
``msg_adapters.offload``), applying operations strictly in sequence through
:class:`~ekf_fpga_slam.accelerator.machine.Accelerator`. Publishes the map on
``slam/landmarks`` (throttled, and always once more when idle), covariance ellipses on
``slam/landmark_markers`` (throttled, capped to the landmarks nearest the robot), the
timing of every iteration on ``accelerator/timing`` (:data:`TIMING_TOPIC`) and its health
on ``/diagnostics``, one DiagnosticArray every ``diagnostics_period_s`` (channel counters,
numerical health, checkpoints, capacity; the level from the last ``diagnostics_window_s``:
WARN while it holds a refused request, a refused landmark or a repair).

Reliability (docs/reliability.md): checkpoints are on by default (``checkpoints``),
in ``checkpoint_dir`` ('' = :func:`default_checkpoint_dir`, under ``ROS_HOME``); the
accelerator restores the newest valid checkpoint there on configure and writes one every
``checkpoint_every_ops`` requests, every ``checkpoint_period_s`` seconds when requests were
handled, and on deactivate / shutdown. Services (``std_srvs/srv/Trigger``): ``save_map``
(the map to ``map_file`` as YAML), ``reset`` (clear the map, back to the initial pose),
``pause`` and ``resume`` (idempotent: requests are queued unanswered while paused; a
retried call does the same again).
"""
from __future__ import annotations

import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.lifecycle import LifecycleState, TransitionCallbackReturn
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
)
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from ekf_fpga_slam.accelerator.power import energy
from ekf_fpga_slam.accelerator.server import Iteration, OffloadServer
from ekf_fpga_slam.errors import EkfSlamError
from ekf_fpga_slam.nodes import params
from ekf_fpga_slam.nodes.common import ManagedNode, autostart, default_state_dir, run_node
from ekf_fpga_slam.nodes.health_window import RecentCounts
from ekf_fpga_slam.parameters import (
    ACCELERATOR,
    P,
    Values,
    accelerator_config,
    health_config,
    initial_pose,
)
from ekf_fpga_slam.softcore.local_maps import published_map
from msg_adapters import diagnostics as diag
from msg_adapters.clouds import map_to_cloud
from msg_adapters.markers import landmark_markers, select_nearest
from msg_adapters.offload import reply_to_cdr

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
#: per-iteration timing: a diagnostic_msgs/DiagnosticArray with one
#: ``accelerator_node: timing`` status per finished iteration (the keys of
#: :meth:`~ekf_fpga_slam.accelerator.server.Iteration.values`)
TIMING_TOPIC = 'accelerator/timing'
_IDLE_S = 0.1

def default_checkpoint_dir(node_name: str) -> Path:
    """Return where a node keeps its checkpoints when ``checkpoint_dir`` is ''.

    :param node_name: the node's fully qualified name (e.g. ``/accelerator_node``)
    :return: ``$ROS_HOME/ekf_fpga_slam/checkpoints/<name>`` (:func:`default_state_dir`)
    """
    return default_state_dir('checkpoints', node_name)


def map_document(ids: Any, xy: Any, cov: Any, mu_v: Any, Sigma_vv: Any, stamp_ns: int,
                 frame_id: str) -> dict[str, object]:
    """Return the map as the documented save_map YAML document.

    :param ids: landmark ids (n,)
    :param xy: means (n, 2)
    :param cov: 2 × 2 marginals (n, 2, 2)
    :param mu_v: robot pose (3,)
    :param Sigma_vv: robot covariance (3, 3)
    :param stamp_ns: when the map was saved [ns]
    :param frame_id: the map frame
    :return: ``format``, ``stamp_ns``, ``frame_id``, ``pose``, ``landmarks``
    """
    return {
        'format': 'ekf_fpga_slam map 1',
        'stamp_ns': int(stamp_ns),
        'frame_id': frame_id,
        'pose': {'x': float(mu_v[0]), 'y': float(mu_v[1]), 'yaw': float(mu_v[2]),
                 'covariance': [[float(v) for v in row] for row in Sigma_vv]},
        'landmarks': [{'id': int(i), 'x': float(p[0]), 'y': float(p[1]),
                       'covariance': [[float(c[0, 0]), float(c[0, 1])],
                                      [float(c[1, 0]), float(c[1, 1])]]}
                      for i, p, c in zip(ids, xy, cov, strict=True)],
    }


class AcceleratorNode(ManagedNode):
    """The accelerator node.

    :param node_name: node name
    :param kwargs: forwarded to ``LifecycleNode`` (``parameter_overrides``, ``context``…)
    """

    def __init__(self, node_name: str = NAME, **kwargs: Any) -> None:
        """Declare the parameters; configure and activate when ``autostart``."""
        super().__init__(node_name, **kwargs)
        params.declare(self, ACCELERATOR)
        self._services: list[Any] = []
        self.config: Values | None = None
        self.server: OffloadServer | None = None
        self._pubs: dict[str, Any] = {}
        self._sub: Any = None
        self._timers: list[Any] = []
        self._last_map = 0.0
        self._last_markers = 0.0
        self._last_request = 0.0
        self._iterations = 0
        self._recent = RecentCounts(10.0)
        self.checkpoint_failures = 0
        self.last_checkpoint_error = ''
        self._breakdowns_logged = 0
        self.is_active = False
        autostart(self)

    # -- lifecycle -----------------------------------------------------------------------
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Read the parameters, build the accelerator and the publishers.

        :param state: the previous state
        :return: SUCCESS, or FAILURE when the configuration is refused
        """
        from ekf_fpga_slam.accelerator.machine import Accelerator, open_checkpoints
        try:
            cfg = params.read(self, ACCELERATOR)
            ckpt = None
            if cfg[P.checkpoints]:
                ckpt = open_checkpoints(
                    Path(cfg[P.checkpoint_dir]).expanduser() if cfg[P.checkpoint_dir]
                    else default_checkpoint_dir(self.get_fully_qualified_name()),
                    cfg[P.checkpoint_keep])
            mu_v, Sigma_vv = initial_pose(cfg)
            accel = Accelerator(accelerator_config(cfg), mu_v, Sigma_vv, checkpoints=ckpt,
                                checkpoint_every_ops=cfg[P.checkpoint_every_ops],
                                health=health_config(cfg), checkpoint_in_background=True,
                                max_hypotheses=cfg[P.max_hypotheses])
        except EkfSlamError as exc:
            self.get_logger().error(f'configuration refused: {exc}')
            return TransitionCallbackReturn.FAILURE
        self.config = cfg
        self._report_kernel(accel)
        if ckpt is None:
            self.get_logger().warn('checkpoints are off: a restarted accelerator starts '
                                   'from the initial pose and the soft-core must re-sync')
        else:
            self.get_logger().info(f'checkpoints in {ckpt.directory}')
            for path, why in ckpt.refused:
                self.get_logger().error(f'checkpoint {path.name} refused: {why}')
            r = accel.restored
            self.get_logger().info(
                f'restored checkpoint {r.path.name}: {r.n_features} landmarks, soft-core '
                f'epoch {r.epoch}, last applied seq {r.last_applied}; accel_epoch now '
                f'{accel.accel_epoch}' if r is not None else
                f'no valid checkpoint in {ckpt.directory}: starting from the initial pose')
        self.server = OffloadServer(accel, cfg[P.rate_hz], encode_reply=reply_to_cdr)
        self._pubs = {
            'reply': self.publisher(Float64MultiArray, 'accelerator/reply',
                                    OFFLOAD_QOS),
            'map': self.publisher(PointCloud2, 'slam/landmarks', MAP_QOS),
            'markers': self.publisher(MarkerArray, 'slam/landmark_markers',
                                      MAP_QOS),
            'diag': self.publisher(DiagnosticArray, '/diagnostics',
                                   DIAG_QOS),
            'timing': self.publisher(DiagnosticArray, TIMING_TOPIC,
                                     DIAG_QOS),
        }
        self._recent = RecentCounts(cfg[P.diagnostics_window_s])
        self.get_logger().info(
            f'configured: {cfg[P.pes]} PEs, buffer {cfg[P.buffer]}, {cfg[P.banks]} banks, '
            f'{cfg[P.clock_mhz]} MHz, {cfg[P.precision]}, backend {cfg[P.backend]}, '
            f'capacity {cfg[P.capacity]} landmarks, {cfg[P.max_hypotheses]} hypothesis '
            f'slots, target {cfg[P.rate_hz]} Hz')
        return TransitionCallbackReturn.SUCCESS

    def _report_kernel(self, accel: Any) -> None:
        """Say which downdate kernel the host backend runs, and why when it is BLAS."""
        host = accel._host_store()
        if host is None:
            return
        from ekf_fpga_slam.accelerator.host_kernels import kernel_unavailable_reason
        if host.kernel_name == 'blas':
            self.get_logger().warn(
                f'host backend: the compiled downdate kernel is not available '
                f'({kernel_unavailable_reason() or "not built"}); falling back to BLAS, '
                f'slower (install a C compiler for the fast kernel)')
        else:
            self.get_logger().info(f'host backend: compiled downdate kernel, '
                                   f'{host.kernel.threads} threads')

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Start serving requests and the periodic publishers.

        :param state: the previous state
        :return: SUCCESS
        """
        assert self.config is not None
        self._sub = self.subscribe(Float64MultiArray, 'accelerator/request',
                                   self._on_request, OFFLOAD_QOS)
        self._timers = [
            self.steady_timer(_IDLE_S, self._on_idle_timer),
            self.create_timer(self.config[P.diagnostics_period_s], self._publish_health),
        ]
        period = self.config[P.checkpoint_period_s]
        if self.server is not None and self.server.accelerator.checkpoints:
            # also collects a finished background write while no request comes in
            self._timers.append(self.steady_timer(min(period, 1.0) if period > 0 else 1.0,
                                                  self._on_checkpoint_timer))
        self._services = [
            self.create_service(Trigger, '~/save_map', self._srv_save_map),
            self.create_service(Trigger, '~/reset', self._srv_reset),
            self.create_service(Trigger, '~/pause', self._srv_pause),
            self.create_service(Trigger, '~/resume', self._srv_resume),
        ]
        super().on_activate(state)
        self.is_active = True
        self._publish_map(force=True)
        return TransitionCallbackReturn.SUCCESS

    def _flush(self) -> None:
        self._final_checkpoint()

    def _release(self) -> None:
        self.server = None
        self.config = None

    def destroy_node(self) -> None:
        """Checkpoint what is not yet checkpointed, then destroy the node."""
        self._final_checkpoint()
        super().destroy_node()

    def _final_checkpoint(self) -> None:
        server = self.server
        if server is None or server.accelerator.checkpoints is None:
            return
        accel = server.accelerator
        try:
            accel.finish_background_checkpoint()   # else it dies with this process
        except EkfSlamError as exc:
            self._checkpoint_failed(exc)
        if accel.uncheckpointed_ops == 0:
            return
        try:
            info = server.accelerator.checkpoint()
        except EkfSlamError as exc:
            self.get_logger().error(f'final checkpoint failed: {exc}')
            return
        if info is not None:
            self.get_logger().info(f'checkpoint {info.path.name} written at shutdown '
                                   f'(seq {info.last_applied})')

    def _stop(self) -> None:
        for srv in self._services:
            self.destroy_service(srv)
        self._services = []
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
        self._checkpoint_step()
        self._publish_iterations(server.take_finished())
        self._publish_map()

    def _on_checkpoint_timer(self) -> None:
        self._checkpoint_step()

    def _checkpoint_step(self) -> None:
        """Collect a finished background checkpoint and start the next one when due.

        Runs after a reply was sent (and on a timer): the file is written by a forked child,
        so no reply waits for it.
        """
        server, cfg = self.server, self.config
        if server is None or cfg is None or server.accelerator.checkpoints is None:
            return
        try:
            server.accelerator.background_checkpoint(cfg[P.checkpoint_period_s])
        except EkfSlamError as exc:
            self._checkpoint_failed(exc)

    def _checkpoint_failed(self, exc: Exception) -> None:
        self.checkpoint_failures += 1
        self.last_checkpoint_error = str(exc)
        self.get_logger().error(f'checkpoint failed: {exc}', throttle_duration_sec=5.0)

    # -- services ------------------------------------------------------------------------
    def _srv_save_map(self, request: Trigger.Request, response: Trigger.Response
                      ) -> Trigger.Response:
        server, cfg = self.server, self.config
        if server is None or cfg is None:
            response.success, response.message = False, 'not configured'
            return response
        accel = server.accelerator
        ids, xy, cov = published_map(accel)
        mu_v, Svv = accel.pose()
        doc = map_document(ids, xy, cov, mu_v, Svv, self._now_ns(), cfg[P.map_frame])
        path = Path(P.map_file.check(self.get_parameter(P.map_file.name).value)).expanduser()
        tmp = path.with_name(f'.{path.name}.tmp')
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            with open(tmp, 'w', encoding='utf-8') as f:
                yaml.safe_dump(doc, f, sort_keys=False)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except OSError as exc:
            response.success = False
            response.message = f'map_file {str(path)!r} must be writable: {exc}'
            return response
        response.success = True
        response.message = f'saved {len(ids)} landmarks and the pose to {path}'
        return response

    def _srv_reset(self, request: Trigger.Request, response: Trigger.Response
                   ) -> Trigger.Response:
        server = self.server
        if server is None:
            response.success, response.message = False, 'not configured'
            return response
        n = server.accelerator.n_features
        try:
            server.accelerator.service_reset()
        except EkfSlamError as exc:
            response.success, response.message = False, f'reset failed: {exc}'
            return response
        server.dirty = True
        self._publish_map(force=True)
        response.success = True
        response.message = (f'map of {n} landmarks cleared, pose back to the initial pose; '
                            f'map_generation {server.accelerator.map_generation}')
        return response

    def _srv_pause(self, request: Trigger.Request, response: Trigger.Response
                   ) -> Trigger.Response:
        server = self.server
        if server is None:
            response.success, response.message = False, 'not configured'
            return response
        response.success = True
        if server.paused:
            response.message = (f'paused already: {server.held} requests queued unanswered '
                                f'until resume')
            return response
        server.pause()
        response.message = 'paused: requests are queued unanswered until resume'
        return response

    def _srv_resume(self, request: Trigger.Request, response: Trigger.Response
                    ) -> Trigger.Response:
        server = self.server
        if server is None:
            response.success, response.message = False, 'not configured'
            return response
        response.success = True
        if not server.paused:
            response.message = 'not paused: nothing to resume'
            return response
        held = server.held
        replies = server.resume()
        for reply in replies:
            self._pubs['reply'].publish(reply)
        self._publish_iterations(server.take_finished())
        self._publish_map()
        response.message = f'resumed: {held} queued requests applied in order'
        return response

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
        statuses: list[diag.StatusArgs] = []
        for it in done:
            self._iterations += 1
            values = it.values(self.server.rate_hz)
            values['iteration'] = self._iterations
            values.update(energy(it.n_features, it.emulated_s, int(sum(it.flops.values())),
                                 int(it.bank_read.sum() + it.bank_written.sum()),
                                 self.server.rate_hz,
                                 self.server.accelerator.config.power).to_dict())
            margin = float(values['realtime_margin_s'])  # type: ignore[arg-type]
            level = diag.OK if margin >= 0.0 else diag.WARN
            text = (f'{it.n_features} landmarks, {it.emulated_s * 1e3:.3f} ms emulated, '
                    f'margin {margin * 1e3:.3f} ms')
            statuses.append((f'{self.get_name()}: timing', hw, level, text, values))
        self._pubs['timing'].publish(diag.array_cdr(self._now_ns(), statuses))

    def _publish_health(self) -> None:
        server = self.server
        if server is None:
            return
        st = server.stats
        accel = server.accelerator
        hs = accel.health.stats
        ck = accel.checkpoints
        values: dict[str, object] = {
            'state': 'paused' if server.paused else 'active',
            'n_features': accel.n_features, 'capacity': accel.config.capacity,
            'capacity_refused': accel.capacity_refused,
            'accel_epoch': accel.accel_epoch,
            'last_applied': accel.last_applied, 'iterations': self._iterations,
            'map_generation': accel.map_generation, 'held_while_paused': server.held,
            'checkpoint_seq': accel.checkpoint_seq,
            'checkpoints_written': ck.written if ck is not None else 0,
            'checkpoints_refused': len(ck.refused) if ck is not None else 0,
            'restored_from': accel.restored.path.name if accel.restored is not None else '',
            'checkpoint_failures': self.checkpoint_failures,
            **st.values(), **hs.values()}
        assert self.config is not None
        recent = self._recent.update(time.monotonic(), {
            'refused': st.malformed + st.rejected + st.out_of_order + st.capacity,
            'capacity': accel.capacity_refused, 'repairs': hs.repairs,
            'non_finite': hs.non_finite, 'checkpoint_failures': self.checkpoint_failures})
        problems = []
        level = diag.OK
        if recent['refused']:
            level = diag.WARN
            problems.append(f'{recent["refused"]} requests refused; last: {st.last_error}')
        if recent['capacity']:
            level = diag.WARN
            problems.append(f'store full: capacity {accel.config.capacity} landmarks, '
                            f'{recent["capacity"]} new landmarks refused')
        if recent['repairs']:
            level = diag.WARN
            problems.append(f'covariance repaired {recent["repairs"]} times: '
                            f'{hs.last_problem}')
        if recent['checkpoint_failures']:
            level = diag.WARN
            problems.append(f'{recent["checkpoint_failures"]} checkpoints failed: '
                            f'{self.last_checkpoint_error}')
        if recent['non_finite']:
            level = diag.ERROR
            problems.append(f'{recent["non_finite"]} non-finite covariance blocks')
        text = 'ok' if not problems else (
            f'in the last {self.config[P.diagnostics_window_s]:g} s: ' + '; '.join(problems))
        if hs.breakdowns:   # the state is broken for good: an error for the node's life
            level = diag.ERROR
            broken = (f'STATE BROKEN DOWN ({hs.breakdowns} findings), the map and pose are '
                      f'not estimates: {hs.breakdown}')
            text = broken if not problems else f'{broken}; {text}'
            if hs.breakdowns != self._breakdowns_logged:
                self._breakdowns_logged = hs.breakdowns
                self.get_logger().error(f'the filter state has broken down '
                                        f'({hs.breakdowns} findings; first: {hs.breakdown})')
        self._pubs['diag'].publish(diag.array(self._now_ns(), [
            diag.status(f'{self.get_name()}: health', self._hardware_id(), level, text,
                        values)]))

    def _publish_map(self, force: bool = False) -> None:
        server, cfg = self.server, self.config
        if server is None or cfg is None:
            return
        now = time.monotonic()
        if not force and (not server.dirty or now - self._last_map < cfg[P.map_period_s]):
            return
        accel = server.accelerator
        ids, xy, cov = published_map(accel)
        stamp = server.state_stamp_ns or self._now_ns()   # data time: the state's input stamp
        self._pubs['map'].publish(map_to_cloud(stamp, cfg[P.map_frame], ids, xy, cov))
        self._last_map = now
        server.dirty = False
        if now - self._last_markers >= cfg[P.markers_period_s] or force:
            mu_v, _ = accel.pose()
            sel = select_nearest(xy, mu_v[:2], cfg[P.markers_max])
            self._pubs['markers'].publish(landmark_markers(stamp, cfg[P.map_frame], ids, xy,
                                                           cov, indices=sel))
            self._last_markers = now

    def _hardware_id(self) -> str:
        s = self.config or Values(node=ACCELERATOR)
        return (f'emulated FPGA EKF: {s[P.pes]} PEs x {s[P.buffer]} words, {s[P.banks]} banks, '
                f'{s[P.clock_mhz]} MHz, {s[P.precision]}, {s[P.backend]}')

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
