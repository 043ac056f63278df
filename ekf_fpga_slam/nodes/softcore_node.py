"""softcore_node: the paper's soft-core (motion/measurement models) as a managed ROS 2 node.

Wires :class:`~ekf_fpga_slam.softcore.core.SoftCore` to ROS: ``odom`` and ``landmarks``
inputs are queued into the core in stamp order (at most ``max_pending_inputs``: beyond, the
oldest queued one is dropped and counted in ``total_dropped_inputs``; a malformed or
out-of-order input is counted and skipped), its requests go out one at a time on
``accelerator/request`` and the replies come back on ``accelerator/reply``; an unanswered
request is sent again after ``request_timeout_s`` (the accelerator answers a resend as a
duplicate and never applies it twice). Publishes one ``slam/pose`` per input (at the input's
stamp, after the frame's updates), ``slam/path`` (throttled), the progress counter
``softcore/processed`` (inputs fully processed, for a player's flow control), the
map → odom transform and its health on ``/diagnostics``. With ``association: multi`` the
core is a :class:`~ekf_fpga_slam.softcore.hypotheses.HypothesisManager` (several hypotheses
in the accelerator's hypothesis slots, the same driver interface); the estimates and the
accelerator's map are the best hypothesis', and ``/diagnostics`` adds its ``mh_*`` counters.

map → odom follows slam_toolbox's contract: map → odom = (map → base at the estimate's
stamp) ∘ (odom → base at the same stamp)⁻¹, with odom → base from the Odometry messages'
``pose`` (``odom_source: message``; between two messages, the last one's pose advanced by
its twist, the motion model's own assumption) or from their twist integrated
(``odom_source: twist``), or from ``odom_frame`` → ``base_frame`` on /tf interpolated to the
stamp (``odom_source: tf``, with tf2_msgs importable; an estimate waits up to
``tf_timeout_s`` for it, and without it its transform is not published, rather than a wrong
one). With ``sensor_pose_source: tf`` the sensor's pose is ``base_frame`` → the landmarks'
``frame_id`` from TF instead of ``sensor_*``: looked up once the first frame arrives, the
inputs waiting for it; it is fixed for the run (a frame in another ``frame_id`` is refused).
It goes out on ``slam/map_to_odom`` once per estimate and, with
``publish_tf``, on /tf (through tf2_ros, or a plain TFMessage publisher where only tf2_msgs
is importable), re-broadcast every
``transform_publish_period`` so it never goes stale.
"""
from __future__ import annotations

import math
import sys
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import asdict, replace
from pathlib import Path as FsPath
from typing import Any, NamedTuple

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseWithCovarianceStamped, TransformStamped
from nav_msgs.msg import Odometry, Path
from rclpy.lifecycle import LifecycleState, TransitionCallbackReturn
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Float64MultiArray, Int64MultiArray, UInt64

from ekf_fpga_slam.accelerator.machine import REPLY_CACHE
from ekf_fpga_slam.errors import (
    ConfigError,
    DesyncError,
    EkfSlamError,
    StampOrderError,
    StateError,
    TransformError,
)
from ekf_fpga_slam.models import Array, SensorPose
from ekf_fpga_slam.nodes import params
from ekf_fpga_slam.nodes.accelerator_node import DIAG_QOS, OFFLOAD_QOS
from ekf_fpga_slam.nodes.common import ManagedNode, autostart, default_state_dir, run_node
from ekf_fpga_slam.nodes.health_window import RecentCounts
from ekf_fpga_slam.nodes.input_guard import (
    INPUT_REASONS,
    RejectCounts,
    TimeJumpTracker,
    input_reason,
)
from ekf_fpga_slam.nodes.merge import StampMerger
from ekf_fpga_slam.parameters import SOFTCORE, P, Values, multi_config, softcore_config
from ekf_fpga_slam.protocol import Status
from ekf_fpga_slam.softcore.config import SoftCoreConfig
from ekf_fpga_slam.softcore.core import SoftCore
from ekf_fpga_slam.softcore.hypotheses import HypothesisManager
from ekf_fpga_slam.softcore.records import Estimate
from ekf_fpga_slam.softcore.session import (
    SESSION_FILE,
    Driven,
    ResumePoint,
    SessionTracker,
    load_session,
)
from ekf_fpga_slam.tf_buffer import TfBuffer
from msg_adapters import diagnostics as diag
from msg_adapters.cdr import PlanarTransform, pose_with_covariance_cdr, tf_message_cdr, uint64_cdr
from msg_adapters.clouds import Detections, detections_from_cloud
from msg_adapters.errors import AdapterError
from msg_adapters.geometry import (
    OdomFrame,
    PathBuffer,
    map_to_odom,
    odometry_input,
    odometry_pose,
    tf_entries,
)
from msg_adapters.offload import msg_to_reply, request_to_cdr

NAME = 'softcore_node'
#: where a soft-core announces its session: [session id, resumed (0/1), the resume point's
#: stamp (-1: from the start), inputs at that stamp processed (odom, landmarks), inputs
#: accounted for]; a player delivers again every input stamped at or after the stamp
SESSION_TOPIC = 'softcore/session'

#: QoS of the progress counter: reliable, the latest value kept for late joiners.
PROGRESS_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                          reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.TRANSIENT_LOCAL)
#: QoS of slam/pose: reliable and deep (a recorder keeps every estimate).
POSE_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                      reliability=ReliabilityPolicy.RELIABLE)
_TICK_S = 0.05
#: a sensor frame tilted more than this from base_frame's plane is warned about [rad]
SENSOR_TILT_WARN_RAD = math.radians(1.0)
#: QoS of the /tf and /tf_static subscriptions (tf2_ros's listener's: the static transforms
#: transient local, so they are heard from publishers that sent them before we joined)
TF_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                    reliability=ReliabilityPolicy.RELIABLE)
TF_STATIC_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                           reliability=ReliabilityPolicy.RELIABLE,
                           durability=DurabilityPolicy.TRANSIENT_LOCAL)


class OdomSample(NamedTuple):
    """One odometry input as queued for the stamp merge.

    :ivar v: linear velocity [m/s]
    :ivar omega: angular velocity [rad/s]
    :ivar pose: the message's base pose in odom (None with ``odom_source: twist``)
    """

    v: float
    omega: float
    pose: Array | None
#: re-synchronisations in a row (no input processed in between) before the node goes to ERROR
MAX_RESYNCS = 3


def _header_ns(msg: Any) -> int | None:
    """Return a message's header stamp [ns], or None when it has none."""
    try:
        return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)
    except (AttributeError, TypeError, ValueError):
        return None


class TfMessageBroadcaster:
    """tf2_ros.TransformBroadcaster's job where only tf2_msgs is importable.

    That is the PyPI environment: each transform goes out as a TFMessage on /tf (reliable,
    depth 100), as tf2_ros sends it.

    :param node: the node that publishes
    """

    def __init__(self, node: Any) -> None:
        """Create the /tf publisher."""
        self._msg = tf_message_class()
        self._pub = node.create_publisher(self._msg, '/tf', TF_QOS)

    def sendTransform(self, t: TransformStamped) -> None:
        """Publish one transform.

        :param t: the transform
        """
        self._pub.publish(self._msg(transforms=[t]))

    def send_planar(self, t: PlanarTransform) -> None:
        """Publish one planar transform, serialised without building the message.

        :param t: the transform
        """
        self._pub.publish(tf_message_cdr([t]))


def tf_broadcaster_class() -> Any:
    """Return the /tf broadcaster class: tf2_ros's, else :class:`TfMessageBroadcaster`.

    tf2_ros.TransformBroadcaster when tf2_ros is importable, else TfMessageBroadcaster when
    tf2_msgs is, else None.

    :return: the class or None
    """
    try:
        from tf2_ros import TransformBroadcaster
    except ImportError:
        return TfMessageBroadcaster if tf_message_class() is not None else None
    return TransformBroadcaster


def tf_message_class() -> Any:
    """Return tf2_msgs.msg.TFMessage when tf2_msgs is importable, else None.

    :return: the class or None
    """
    try:
        from tf2_msgs.msg import TFMessage
    except ImportError:
        return None
    return TFMessage


class SoftcoreNode(ManagedNode):
    """The soft-core node.

    :param node_name: node name
    :param kwargs: forwarded to ``LifecycleNode`` (``parameter_overrides``, ``context``…)
    """

    def __init__(self, node_name: str = NAME, **kwargs: Any) -> None:
        """Declare the parameters; configure and activate when ``autostart``."""
        super().__init__(node_name, **kwargs)
        params.declare(self, SOFTCORE)
        self.config: Values | None = None
        self.core: Driven | None = None
        self.sc_config: SoftCoreConfig | None = None
        self.session: SessionTracker | None = None
        self.resumed_from: ResumePoint | None = None
        self.session_id = time.time_ns()
        self._pubs: dict[str, Any] = {}
        self._subs: list[Any] = []
        self._timers: list[Any] = []
        self._tf: Any = None
        self.is_active = False
        self._reset_counters()
        autostart(self)

    def _reset_counters(self) -> None:
        self.rejected_inputs = 0
        self.rejected_by_reason = RejectCounts(INPUT_REASONS)
        self.time_jump_resets = 0
        self.duplicate_stamps = 0
        self._timeline = 0
        self._odom_next: list[OdomFrame] = []
        self._odom_restarts = 0
        cfg = self.config or Values(node=SOFTCORE)
        self._stamp_order = TimeJumpTracker(
            ('odom', 'landmarks'), cfg[P.reset_on_time_jump] if self.config else False,
            round(cfg[P.time_jump_threshold_s] * 1e9) if self.config else 0)
        self._pending_rejects: deque[int] = deque()
        self._seen_at_point = {'odom': 0, 'landmarks': 0}
        self.resume_skipped = 0
        self._rejects_done = 0
        self._accepted = 0
        self.bad_replies = 0
        self.protocol_errors = 0
        self.resyncs_in_row = 0
        self._processed_at_resync = -1
        self.error_reason = ''
        self._recent = RecentCounts(cfg[P.diagnostics_window_s])
        self.resends = 0
        self.poses_published = 0
        self._last_input_at = time.monotonic()
        self.last_error = ''
        self._sent_at = 0.0
        self._idle_since: float | None = None
        self._last_processed = -1
        self._last_path = 0.0
        self._path_dirty = False
        self._odom = self._odom_frame()
        self._latest_tf: PlanarTransform | None = None
        self._tf_pending: PlanarTransform | None = None
        self._tf_sent_at = 0.0
        self._child_frame_warned = False
        self._tf_buffer = TfBuffer()
        #: estimates whose map -> odom waits for odom -> base: (stamp, mu_v, since)
        self._map_odom_waiting: deque[tuple[int, Array, float]] = deque()
        self.tf_missing = 0
        self.tf_refused = 0
        #: sensor_pose_source 'tf': the sensor frame (the first frame's frame_id), and
        #: whether its pose has been taken from TF
        self._sensor_frame: str | None = None
        self._sensor_fixed = False
        self._path = PathBuffer('')
        self._merger: StampMerger[tuple[int, OdomSample | Detections]] = StampMerger(
            ('odom', 'landmarks'), cfg[P.input_merge_timeout_s])

    def _odom_frame(self) -> OdomFrame:
        source = (self.config or Values(node=SOFTCORE))[P.odom_source]
        return OdomFrame('message' if source == 'message' else 'twist')   # (tf: unused)

    # -- lifecycle -----------------------------------------------------------------------
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Read the parameters, build the soft-core and the publishers.

        :param state: the previous state
        :return: SUCCESS, or FAILURE when the configuration is refused
        """
        try:
            cfg = params.read(self, SOFTCORE)
            config = softcore_config(cfg)
            multi = multi_config(cfg)
        except EkfSlamError as exc:
            self.get_logger().error(f'configuration refused: {exc}')
            return TransitionCallbackReturn.FAILURE
        for name, value, other in (('odom_source', cfg[P.odom_source], 'message'),
                                   ('sensor_pose_source', cfg[P.sensor_pose_source],
                                    'parameters')):
            if value == 'tf' and tf_message_class() is None:
                self.get_logger().error(f"configuration refused: {name} 'tf' needs tf2_msgs, "
                                        f"which is not importable (use {other!r})")
                return TransitionCallbackReturn.FAILURE
        tracker = SessionTracker(
            (FsPath(cfg[P.session_dir]).expanduser() if cfg[P.session_dir] else
             default_state_dir('sessions', self.get_fully_qualified_name())) / SESSION_FILE,
            cfg[P.session_snapshot_period_s], REPLY_CACHE // 4)
        resumed = None
        if cfg[P.start] == 'auto':
            try:
                resumed = load_session(
                    tracker.path, config, None if multi is None else
                    lambda data: HypothesisManager.from_snapshot(data, config, multi, True))
            except StateError as exc:
                self.get_logger().error(f'the session left in {tracker.path} cannot be '
                                        f'resumed: {exc}; starting afresh (as start: reset)')
        if resumed is None:
            tracker.remove()
        core: Driven
        if resumed is not None:
            core = resumed.core
        elif multi is not None:
            core = HypothesisManager(config, None, multi, select_best=True)
        else:
            core = SoftCore(config)
        self.config, self.core, self.session = cfg, core, tracker
        self.sc_config = config
        self._reset_counters()
        self.resumed_from = None
        self.session_id = time.time_ns()
        if resumed is not None:
            point = resumed.point
            tracker.resumed(core, point)
            self.resumed_from = point
            self._rejects_done = point.processed - core.processed
            self._accepted = core.processed
            self.get_logger().warn(
                f'the last soft-core did not shut down cleanly: resuming its session '
                f'(epoch {core.epoch}, {core.totals.requests} requests, {point.processed} '
                f'inputs up to stamp {point.stamp_ns} ns, {core.n_features} landmarks) from '
                f'{tracker.path}; inputs up to that stamp are skipped, later ones processed')
        core.on_input_done = self._on_input_done
        self._path = PathBuffer(cfg[P.map_frame], cfg[P.path_max_length])
        if resumed is not None and 'path' in resumed.node_state:
            self._path.extend(*resumed.node_state['path'])   # slam/path as it was then
            self._path_dirty = True
        self._pubs = {
            'request': self.publisher(Float64MultiArray, 'accelerator/request',
                                      OFFLOAD_QOS),
            'pose': self.publisher(PoseWithCovarianceStamped, 'slam/pose',
                                   POSE_QOS),
            'path': self.publisher(Path, 'slam/path', PROGRESS_QOS),
            'processed': self.publisher(UInt64, 'softcore/processed',
                                        PROGRESS_QOS),
            'map_to_odom': self.publisher(TransformStamped,
                                          'slam/map_to_odom', POSE_QOS),
            'diag': self.publisher(DiagnosticArray, '/diagnostics', DIAG_QOS),
            'session': self.publisher(Int64MultiArray, SESSION_TOPIC, PROGRESS_QOS),
        }
        broadcaster = tf_broadcaster_class() if cfg[P.publish_tf] else None
        self._tf = broadcaster(self) if broadcaster is not None else None
        via = 'tf2_msgs' if isinstance(self._tf, TfMessageBroadcaster) else 'tf2_ros'
        self.get_logger().info(
            'TF: ' + (f'on ({via}): broadcasting map -> odom' if self._tf is not None else
                      'off (publish_tf false): map -> odom only on slam/map_to_odom'
                      if not cfg[P.publish_tf] else
                      'off (tf2_msgs not importable): map -> odom only on slam/map_to_odom'))
        self.get_logger().info(
            f'configured: epoch {core.epoch}, start={cfg[P.start]}, '
            f'R = diag({cfg[P.range_std]}^2, {cfg[P.bearing_std]}^2), association '
            + (f'multi (at most {multi.max_hypotheses} hypotheses, ratio {multi.ratio:g}, '
               f'prune {multi.prune:g})' if multi is not None else 'single'))
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Subscribe to the inputs and the replies; start the timers.

        :param state: the previous state
        :return: SUCCESS
        """
        cfg = self.config
        assert cfg is not None
        reliability = (ReliabilityPolicy.RELIABLE if cfg[P.input_reliability] == 'reliable'
                       else ReliabilityPolicy.BEST_EFFORT)
        inputs = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=cfg[P.input_depth],
                            reliability=reliability)
        self._subs = [
            self.subscribe(Odometry, 'odom', self._on_odom, inputs),
            self.subscribe(PointCloud2, 'landmarks', self._on_landmarks, inputs),
            self.subscribe(Float64MultiArray, 'accelerator/reply', self._on_reply,
                           OFFLOAD_QOS),
        ]
        if 'tf' in (cfg[P.odom_source], cfg[P.sensor_pose_source]):
            tf_msg = tf_message_class()
            self._subs += [
                self.subscribe(tf_msg, '/tf', lambda m: self._on_tf(m, False), TF_QOS),
                self.subscribe(tf_msg, '/tf_static', lambda m: self._on_tf(m, True),
                               TF_STATIC_QOS)]
        if cfg[P.odom_source] == 'tf':
            self.get_logger().info(f"odom_source 'tf': odom -> base from "
                                   f"{cfg[P.odom_frame]!r} -> {cfg[P.base_frame]!r} on /tf")
        self._timers = [
            self.steady_timer(_TICK_S, self._on_tick),
            self.create_timer(cfg[P.diagnostics_period_s], self._publish_health),
        ]
        if self._tf is not None and cfg[P.transform_publish_period] > 0:
            self._timers.append(self.create_timer(cfg[P.transform_publish_period],
                                                  self._republish_tf))
        super().on_activate(state)
        self.is_active = True
        point = self.resumed_from or ResumePoint()
        self._pubs['session'].publish(Int64MultiArray(data=[
            self.session_id % 2 ** 63, int(self.resumed_from is not None), point.stamp_ns,
            *point.at_stamp, point.processed]))
        self._publish_progress(force=True)
        self._pump()
        return TransitionCallbackReturn.SUCCESS

    def _release(self) -> None:
        if self.session is not None:
            self.session.remove()   # a clean end: the next soft-core starts afresh
        self.session = None
        self.core = None
        self.config = None
        self._tf = None

    def _stop(self) -> None:
        for sub in self._subs:
            self.destroy_subscription(sub)
        self._subs = []
        for t in self._timers:
            self.destroy_timer(t)
        self._timers = []

    def destroy_node(self) -> None:
        """Remove the session file (a clean shutdown), then destroy the node."""
        if self.session is not None:
            self.session.remove()
        super().destroy_node()

    def _on_input_done(self) -> None:
        """Between two inputs: write the session snapshot when one is due."""
        core, tracker = self.core, self.session
        if core is None or tracker is None:
            return
        tracker.follow(core)
        now = time.monotonic()
        if tracker.due(core, now):
            # the estimates of the inputs the snapshot holds are published first, so that
            # none is lost by a kill after it and its path holds them
            self._publish_estimates(core)
            try:
                tracker.write(core, now, {'path': self._path.arrays()})
            except Exception as exc:  # OSError, or the state not picklable: never fatal
                self.last_error = f'session snapshot not written ({type(exc).__name__}): {exc}'
                self.get_logger().error(self.last_error, throttle_duration_sec=5.0)

    # -- inputs --------------------------------------------------------------------------
    def _covered(self, stream: str, msg: Any) -> bool:
        """Whether an input is one the resumed session already holds (skipped, not counted)."""
        point = self.resumed_from
        if point is None:
            return False
        self._last_input_at = time.monotonic()
        ns = _header_ns(msg)
        if ns is None:
            return False      # refused as it goes on
        seen = self._seen_at_point[stream]
        if ns == point.stamp_ns:
            self._seen_at_point[stream] = seen + 1
        if point.covers(stream, ns, seen):
            self.resume_skipped += 1
            return True
        return False

    def _reject_input(self, what: str, exc: Exception, stamp_ns: int | None) -> None:
        """Count and log a refused input; the soft-core's state is untouched."""
        if self.session is not None:
            self.session.rejected(stamp_ns)
        reason = input_reason(exc)
        self.rejected_inputs += 1
        self.rejected_by_reason.add(reason)
        self._pending_rejects.append(self._accepted)
        self.last_error = f'{what} refused ({reason}): {exc}'
        if reason == 'internal_error':
            self.get_logger().error(f'{self.last_error} ({type(exc).__name__})',
                                    throttle_duration_sec=1.0)
        else:
            self.get_logger().warn(self.last_error, throttle_duration_sec=1.0)
        self._publish_progress()

    def _on_odom(self, msg: Odometry) -> None:
        cfg = self.config
        if self.core is None or cfg is None or self._covered('odom', msg):
            return
        try:
            stamp, v, w = odometry_input(msg, cfg[P.max_speed], cfg[P.max_yaw_rate])
            pose = odometry_pose(msg) if cfg[P.odom_source] == 'message' else None
            timeline, duplicate = self._stamp_order.admit('odom', stamp)
        except Exception as exc:  # typed (AdapterError, EkfSlamError) or, last resort, any
            self._reject_input('odom', exc, _header_ns(msg))
            return
        self.duplicate_stamps += duplicate
        self._check_child_frame(msg.child_frame_id, cfg[P.base_frame])
        self._merger.push('odom', stamp, (timeline, OdomSample(v, w, pose)), time.monotonic(),
                          timeline)
        self._feed()

    def _on_landmarks(self, msg: PointCloud2) -> None:
        cfg = self.config
        if self.core is None or cfg is None or self._covered('landmarks', msg):
            return
        try:
            det = detections_from_cloud(msg, cfg[P.max_points_per_frame],
                                        cfg[P.max_point_range])
            self._check_sensor_frame(det.frame_id)
            timeline, duplicate = self._stamp_order.admit('landmarks', det.stamp_ns)
        except Exception as exc:  # typed (AdapterError, EkfSlamError) or, last resort, any
            self._reject_input('landmarks', exc, _header_ns(msg))
            return
        self.duplicate_stamps += duplicate
        self._merger.push('landmarks', det.stamp_ns, (timeline, det), time.monotonic(), timeline)
        self._feed()

    def _on_tf(self, msg: Any, static: bool) -> None:
        """Take the transforms of a /tf or /tf_static message into the TF buffer."""
        try:
            entries = tf_entries(msg)
        except AdapterError as exc:
            entries = []
            self._tf_refused(exc)
        for parent, child, stamp, xyz, q in entries:
            try:
                self._tf_buffer.set_transform(parent, child, stamp, xyz, q, static)
            except TransformError as exc:
                self._tf_refused(exc)
        self._drain_map_to_odom()
        if not self._sensor_fixed and self._sensor_frame is not None:
            self._feed()

    def _check_sensor_frame(self, frame_id: str) -> None:
        """With ``sensor_pose_source: tf``: take the first frame's frame_id as the sensor's.

        :raises ConfigError: if a later frame names another one (the pose is fixed)
        """
        assert self.config is not None
        if self.config[P.sensor_pose_source] != 'tf':
            return
        if self._sensor_frame is None:
            if not frame_id:
                raise ConfigError("sensor_pose_source 'tf' needs the landmarks' "
                                  'header.frame_id, not an empty one')
            self._sensor_frame = frame_id
        elif frame_id != self._sensor_frame:
            raise ConfigError(f'landmarks frame_id must be {self._sensor_frame!r} (the '
                              f'sensor pose was taken from TF for it), not {frame_id!r}')

    def _sensor_pose_ready(self, core: Driven) -> bool:
        """Return whether inputs may go to the core.

        With ``sensor_pose_source: tf``: once the sensor's pose in ``base_frame`` is known
        (handed to the core here, once).

        :param core: the soft-core
        :return: True when ready
        """
        cfg = self.config
        if cfg is None or cfg[P.sensor_pose_source] != 'tf' or self._sensor_fixed \
                or self._sensor_frame is None:
            return True
        base, frame = cfg[P.base_frame], self._sensor_frame
        try:
            t = self._tf_buffer.lookup(base, frame)
        except TransformError as exc:
            self.get_logger().warn(f"sensor_pose_source 'tf': waiting for {base!r} -> "
                                   f'{frame!r} on /tf_static or /tf before processing inputs '
                                   f'({exc})', throttle_duration_sec=5.0)
            return False
        x, y, yaw = (float(v) for v in t.planar())
        if not isinstance(core, SoftCore):     # multi_config refuses the combination
            raise StateError("sensor_pose_source 'tf' needs association 'single'")
        core.config = replace(core.config, sensor=SensorPose(x, y, yaw))
        self._sensor_fixed = True
        self.get_logger().info(f"sensor_pose_source 'tf': the sensor pose is {base!r} -> "
                               f'{frame!r} = (x {x:.4f} m, y {y:.4f} m, yaw {yaw:.4f} rad)')
        tilt = t.tilt()
        if tilt > SENSOR_TILT_WARN_RAD:
            self.get_logger().warn(
                f"sensor_pose_source 'tf': {frame!r} is tilted {math.degrees(tilt):.2f} deg "
                f'from the plane of {base!r} (roll/pitch); the planar model takes x, y and yaw '
                f'only, so detections are used as if the sensor were level')
        return True

    def _tf_refused(self, exc: Exception) -> None:
        self.tf_refused += 1
        self.last_error = f'transform refused: {exc}'
        self.get_logger().warn(self.last_error, throttle_duration_sec=5.0)

    def _start_timeline(self, stream: str, stamp: int, timeline: int) -> None:
        """Restart the filter for the first input of a new timeline (a clock jump back)."""
        core = self.core
        assert core is not None
        core.restart()
        self._tf_buffer.clear_moving()   # /tf of the old timeline (static transforms stay)
        self._timeline = timeline
        self._odom_next.append(self._odom_frame())
        self.time_jump_resets += 1
        self.get_logger().warn(f'{stream} stamp jumped back to {stamp} ns (reset_on_time_jump):'
                               f' restarting the filter from the initial pose, timeline '
                               f'{timeline}')

    def _sync_timeline(self) -> None:
        """Switch the odom frame and the path once the core has done its queued restarts."""
        core = self.core
        while core is not None and self._odom_next and self._odom_restarts < core.restarts:
            self._odom = self._odom_next.pop(0)
            self._odom_restarts += 1
            self._path.clear()
            self._path_dirty = True

    def _merge_clock(self, core: Driven) -> float:
        """Return the time the stamp merge's wait limit is measured against.

        A held message is only released early (``input_merge_timeout_s``) once the core has
        been idle that long: while it works through a backlog, or waits for the accelerator
        (e.g. a restart), the other topic's next message may be held back by the player's
        flow control, and releasing early would refuse it as out of order.
        """
        now = time.monotonic()
        if not core.idle:
            self._idle_since = None
            return -math.inf
        if self._idle_since is None:
            self._idle_since = now
        return now if now - self._idle_since >= self._merger.timeout_s else -math.inf

    def _bound_inputs(self, core: Driven) -> None:
        """Keep at most ``max_pending_inputs`` inputs queued (core and stamp merge together).

        Beyond, the oldest is dropped: from the core's queue, else the earliest held by
        the merge. Counted in ``dropped_inputs``; it counts as processed.
        """
        cfg = self.config
        assert cfg is not None
        while len(self._merger) + core.queued > cfg[P.max_pending_inputs]:
            if not core.drop_oldest():
                if self._merger.pop_oldest() is None:
                    return
                core.totals.dropped_inputs += 1
                self._rejects_done += 1
            self.get_logger().warn(
                f'more than max_pending_inputs = {cfg[P.max_pending_inputs]} inputs queued: '
                f'the oldest was dropped ({core.totals.dropped_inputs} so far)',
                throttle_duration_sec=1.0)

    def _feed(self) -> None:
        """Hand the inputs that are next in stamp order to the core, then pump."""
        core = self.core
        if core is None:
            return
        self._bound_inputs(core)
        if not self._sensor_pose_ready(core):
            return
        for stream, stamp, (timeline, item) in self._merger.pop_ready(self._merge_clock(core)):
            if timeline < self._timeline:
                self._reject_input(stream, StampOrderError(
                    f'{stream} header.stamp {stamp} ns is from before the last clock jump '
                    f'(timeline {timeline} < {self._timeline})'), stamp)
                continue
            if timeline > self._timeline:
                self._start_timeline(stream, stamp, timeline)
            try:
                if isinstance(item, Detections):
                    core.on_frame(stamp, item.xyz, item.ids)
                else:
                    core.on_odom(stamp, item.v, item.omega)
            except Exception as exc:  # typed (EkfSlamError) or, last resort, any
                self._reject_input(stream, exc, stamp)
                continue
            if self.session is not None:
                self.session.fed(stream, stamp)
            self._accepted += 1
            self._last_input_at = time.monotonic()
            if not isinstance(item, Detections):
                (self._odom_next[-1] if self._odom_next else self._odom).add(
                    stamp, item.v, item.omega, item.pose)
        self._pump()

    # -- the offload round trip ----------------------------------------------------------
    def _link_ready(self) -> bool:
        """Whether the accelerator's request subscription and reply publisher are matched."""
        return bool(self._pubs['request'].get_subscription_count() > 0
                    and self._subs and self._subs[2].get_publisher_count() > 0)

    def _pump(self) -> None:
        core = self.core
        if core is None or not self.is_active or core.outstanding is not None:
            return
        if not self._link_ready():
            return  # the tick timer retries once the accelerator is matched
        try:
            req = core.next_request()
        except EkfSlamError as exc:
            self._protocol_error(exc)
            return
        if req is not None:
            self._pubs['request'].publish(request_to_cdr(req))
            self._sent_at = time.monotonic()
        self._publish_progress()

    def _on_reply(self, msg: Float64MultiArray) -> None:
        core = self.core
        if core is None:
            return
        try:
            reply = msg_to_reply(msg)
        except AdapterError as exc:
            self.bad_replies += 1
            self.last_error = f'reply refused: {exc}'
            self.get_logger().warn(self.last_error, throttle_duration_sec=1.0)
            return
        req = core.outstanding
        try:
            consumed = core.on_reply(reply)
        except DesyncError as exc:
            self._desynchronised(exc)
            return
        except ConfigError as exc:      # the accelerator lacks the hypothesis slots
            self._fail(str(exc))
            return
        except EkfSlamError as exc:
            self._protocol_error(exc)
            consumed = False
        self._merge_clock(core)     # marks when the core went idle
        kind = core.last_reply_kind
        if consumed and kind in ('collapse', 'recovery') and isinstance(core, HypothesisManager):
            self.get_logger().warn(core.last_collapse)
        elif consumed and req is not None and kind == 'recovery':
            self.get_logger().warn(
                f'the accelerator (epoch {reply.accel_epoch}) has applied up to seq '
                f'{reply.last_applied}: re-sending {core.replaying} logged operations, then '
                f'request {req.seq}', throttle_duration_sec=1.0)
        elif consumed and req is not None and kind == 'map_reset':
            self.get_logger().warn(f'the accelerator map was reset (map_generation '
                                   f'{reply.map_generation}): map cleared, input abandoned')
        elif consumed and req is not None and kind == 'task':
            if reply.status == Status.CAPACITY:
                self.get_logger().warn(f'landmark store full: {reply.error}; observation '
                                       f'dropped', throttle_duration_sec=5.0)
            elif reply.status != Status.OK:
                self.last_error = (f'request {req.seq} ({type(req.op).__name__}) answered '
                                   f'{reply.status.name}: {reply.error}')
                self.get_logger().warn(self.last_error, throttle_duration_sec=1.0)
        self._pump()

    def _protocol_error(self, exc: Exception) -> None:
        self.protocol_errors += 1
        self.last_error = f'offload protocol error: {exc}'
        self.get_logger().error(self.last_error, throttle_duration_sec=1.0)

    def _desynchronised(self, exc: DesyncError) -> None:
        """Resolve a reply that contradicts the request in flight: re-sync, or go to ERROR.

        Re-sending cannot help (the accelerator would answer the same way), so the core has
        stopped sending. It re-synchronises from the accelerator's state (a new epoch, its
        pose and landmarks read back); after :data:`MAX_RESYNCS` re-synchronisations with no
        input processed in between, the node goes to ERROR through the lifecycle.
        """
        core = self.core
        assert core is not None
        self.protocol_errors += 1
        self.last_error = f'offload protocol error: {exc}'
        self.get_logger().error(self.last_error)
        if core.processed != self._processed_at_resync:
            self.resyncs_in_row = 0
        self.resyncs_in_row += 1
        if self.resyncs_in_row > MAX_RESYNCS:
            self._fail(f'{MAX_RESYNCS} re-synchronisations with the accelerator in a row '
                       f'processed no input; last error: {exc}')
            return
        old = core.epoch
        epoch = core.resync()
        self._processed_at_resync = core.processed
        if isinstance(core, HypothesisManager):
            self.get_logger().warn(core.last_collapse)
        self.get_logger().warn(
            f're-synchronising from the accelerator\'s state ({self.resyncs_in_row} of '
            f'{MAX_RESYNCS} in a row): epoch {old} -> {epoch}, reading back its pose and '
            f'landmarks; the input in progress is abandoned, {core.queued} queued inputs '
            f'follow')
        self._pump()

    def _fail(self, reason: str) -> None:
        """Go to ERROR through the lifecycle (ErrorProcessing, then unconfigured), saying why."""
        self.error_reason = reason
        self.get_logger().error(f'going to ERROR: {reason}')
        self._publish_health()
        self.trigger_deactivate()

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Stop serving; ERROR (to ErrorProcessing) when the node failed (see :meth:`_fail`).

        :param state: the previous state
        :return: SUCCESS, or ERROR after a failure
        """
        out = super().on_deactivate(state)
        return TransitionCallbackReturn.ERROR if self.error_reason else out

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Release everything after a failure; the node ends unconfigured and says why.

        :param state: the state the failure happened in
        :return: SUCCESS (to unconfigured: a configure starts afresh)
        """
        self.get_logger().error(f'in ERROR (from {state.label}): {self.error_reason}; '
                                f'configure the node again to start afresh')
        self.on_cleanup(state)
        self.is_active = False
        return TransitionCallbackReturn.SUCCESS

    def _on_tick(self) -> None:
        core, cfg = self.core, self.config
        if core is None or cfg is None:
            return
        out = core.outstanding
        paused = False
        if out is not None and time.monotonic() - self._sent_at > cfg[P.request_timeout_s]:
            if self._link_ready():
                self.resends += 1
                self.get_logger().warn(f'no reply to request {out.seq} after '
                                       f'{cfg[P.request_timeout_s]} s: sending it again',
                                       throttle_duration_sec=1.0)
                self._pubs['request'].publish(request_to_cdr(out))
                self._sent_at = time.monotonic()
        else:
            # no Predict is ever sent because the inputs paused: what the soft-core sends
            # depends on the inputs alone (their stamps), so a resumed soft-core fed the
            # same inputs sends the same requests; the composed odometry waits for the next
            # frame or ``max_predict_period`` of stamps (its pose estimates include it)
            self._feed()
            paused = core.idle and not len(self._merger) \
                and time.monotonic() - self._last_input_at >= _TICK_S
            self._drain_map_to_odom()
            if paused:
                self._flush_tf()
        # the whole path is serialised each time: at the period while inputs come, and once
        # more when they pause (not after every input of a fast replay)
        if self._path_dirty and (paused or time.monotonic() - self._last_path
                                 >= cfg[P.path_period_s]):
            self._publish_path()

    # -- outputs -------------------------------------------------------------------------
    def _publish_estimates(self, core: Driven) -> None:
        for est in core.take_estimates():
            self._publish_pose(est)

    def _publish_pose(self, est: Estimate) -> None:
        cfg = self.config
        assert cfg is not None
        stamp_ns, mu_v = est.stamp_ns, est.mu_v
        s = cfg
        self._pubs['pose'].publish(pose_with_covariance_cdr(stamp_ns, s[P.map_frame], mu_v,
                                                            est.Sigma_vv))
        self.poses_published += 1
        self._path.append(stamp_ns, mu_v)
        self._path_dirty = True
        self._map_odom_waiting.append((stamp_ns, mu_v.copy(), time.monotonic()))
        self._drain_map_to_odom()

    def _drain_map_to_odom(self) -> None:
        """Publish map -> odom for the waiting estimates, in order, as odom -> base is known.

        With ``odom_source: tf`` an estimate waits for odom -> base at its stamp on /tf; past
        ``tf_timeout_s`` its transform is not published (logged, counted in ``tf_missing``).
        """
        cfg = self.config
        while cfg is not None and self._map_odom_waiting:
            stamp_ns, mu_v, since = self._map_odom_waiting[0]
            if cfg[P.odom_source] == 'tf':
                try:
                    odom_base = self._tf_buffer.lookup(cfg[P.odom_frame], cfg[P.base_frame],
                                                       stamp_ns).planar()
                except TransformError as exc:
                    if time.monotonic() - since < cfg[P.tf_timeout_s]:
                        return
                    self._map_odom_waiting.popleft()
                    self.tf_missing += 1
                    self.last_error = (f'map -> odom at {stamp_ns} ns not published: no '
                                       f'odom -> base within tf_timeout_s = '
                                       f'{cfg[P.tf_timeout_s]} s: {exc}')
                    self.get_logger().warn(self.last_error, throttle_duration_sec=5.0)
                    continue
            else:
                odom_base = self._odom.pose_at(stamp_ns)
            self._map_odom_waiting.popleft()
            x, y, yaw = map_to_odom(mu_v, odom_base).tolist()
            self._send_map_to_odom(PlanarTransform(stamp_ns, cfg[P.map_frame],
                                                   cfg[P.odom_frame], (x, y, yaw)))

    def _send_map_to_odom(self, t: PlanarTransform) -> None:
        """Publish one estimate's map -> odom; /tf gets the last of each stamp."""
        self._pubs['map_to_odom'].publish(t.cdr())
        if self._tf_pending is not None and self._tf_pending.stamp_ns < t.stamp_ns:
            self._send_tf(self._tf_pending)
        self._tf_pending = t   # an input at the same stamp may follow: TF keeps its last

    def _send_tf(self, t: PlanarTransform) -> None:
        """Broadcast one map -> odom on /tf (once per stamp: tf2 drops a repeated stamp)."""
        self._latest_tf = t
        if isinstance(self._tf, TfMessageBroadcaster):
            self._tf.send_planar(t)
            self._tf_sent_at = time.monotonic()
        elif self._tf is not None:
            self._tf.sendTransform(t.to_msg())
            self._tf_sent_at = time.monotonic()

    def _flush_tf(self) -> None:
        """Broadcast the held map -> odom once no input at its stamp can follow (idle)."""
        if self._tf_pending is not None:
            self._send_tf(self._tf_pending)
            self._tf_pending = None

    def _republish_tf(self) -> None:
        """Re-broadcast the latest map -> odom, stamped now, once it is a period old."""
        cfg, t = self.config, self._latest_tf
        if cfg is None or t is None or self._tf is None:
            return
        period = cfg[P.transform_publish_period]
        if period <= 0 or time.monotonic() - self._tf_sent_at < period:
            return
        now = int(self.get_clock().now().nanoseconds)
        if now <= t.stamp_ns:
            return  # (sim time not yet past the estimate: the estimate's own is the latest)
        self._send_tf(t._replace(stamp_ns=now))

    def _check_child_frame(self, child: str, base_frame: str) -> None:
        """Warn once when the odometry's child frame is not ``base_frame``."""
        if child and child != base_frame and not self._child_frame_warned:
            self._child_frame_warned = True
            self.get_logger().warn(
                f'odom child_frame_id must be base_frame = {base_frame!r}, not {child!r}: '
                f'map -> odom is computed for {base_frame!r} (set base_frame)')

    def _publish_progress(self, force: bool = False) -> None:
        core = self.core
        if core is None:
            return
        self._sync_timeline()
        n_in = core.processed
        new = False
        while self._pending_rejects and self._pending_rejects[0] <= n_in:
            self._pending_rejects.popleft()
            self._rejects_done += 1
            new = True
        self._publish_estimates(core)
        if n_in != self._last_processed:
            self._last_processed = n_in
            new = True
        if new or force:
            self._pubs['processed'].publish(uint64_cdr(self.processed))

    @property
    def processed(self) -> int:
        """Inputs fully processed: by the core, or refused (counted in arrival order)."""
        core = self.core
        return (core.processed if core is not None else 0) + self._rejects_done

    def _publish_path(self) -> None:
        self._pubs['path'].publish(self._path.to_cdr())
        self._last_path = time.monotonic()
        self._path_dirty = False

    def _publish_health(self) -> None:
        core = self.core
        if core is None:
            return
        out = core.outstanding
        values: dict[str, object] = {
            'state': 'active' if self.is_active else 'inactive',
            'epoch': core.epoch, 'processed': self.processed, 'queued': core.queued,
            'outstanding_seq': out.seq if out is not None else 0,
            'link_ready': self._link_ready(), 'resends': self.resends,
            'replay_log': core.log_length, 'replaying': core.replaying,
            'accel_epoch': core.accel_epoch if core.accel_epoch is not None else -1,
            'held_for_order': len(self._merger),
            'released_by_timeout': self._merger.released_by_timeout,
            'rejected_inputs': self.rejected_inputs,
            **self.rejected_by_reason.values('rejected_inputs'),
            'duplicate_stamps': self.duplicate_stamps, 'time_jump_resets': self.time_jump_resets,
            'reset_on_time_jump': self._stamp_order.reset_on_jump,
            'bad_replies': self.bad_replies,
            'protocol_errors': self.protocol_errors, 'n_features': core.n_features,
            'poses_published': self.poses_published, 'tf': self._tf is not None,
            'tf_missing': self.tf_missing, 'tf_refused': self.tf_refused,
            'incompatible_qos': self.incompatible_qos,
            'session_snapshots': self.session.written if self.session is not None else 0,
            'resumed': self.resumed_from is not None, 'resume_skipped': self.resume_skipped,
        }
        values.update({f'total_{k}': v for k, v in asdict(core.totals).items()})
        if core.last_stats is not None:
            values.update({f'frame_{k}': v for k, v in asdict(core.last_stats).items()})
        if isinstance(core, HypothesisManager):
            values.update({f'mh_{k}': v for k, v in core.values().items()})
        level, text = self._health_level(core)
        values['error'] = self.error_reason
        self._pubs['diag'].publish(diag.array(int(self.get_clock().now().nanoseconds), [
            diag.status(f'{self.get_name()}: health', 'soft-core (host CPU)', level, text,
                        values)]))

    def _health_level(self, core: Driven) -> tuple[bytes, str]:
        """Return the level and message from the events of the recent window.

        ERROR while the node failed (see :meth:`_fail`); WARN while the window holds a
        refused input or reply, a protocol error, a re-synchronisation, a forgotten log
        entry, a dropped input or (``association: multi``) a collapse of the hypotheses;
        else OK.
        """
        assert self.config is not None
        recent = self._recent.update(time.monotonic(), {
            'inputs refused': self.rejected_inputs, 'replies refused': self.bad_replies,
            'protocol errors': self.protocol_errors, 're-synchronisations': core.totals.resyncs,
            'log entries forgotten (no accelerator checkpoint)': core.totals.log_forgotten,
            'inputs dropped (max_pending_inputs)': core.totals.dropped_inputs,
            **({'hypothesis collapses': core.stats.collapses}
               if isinstance(core, HypothesisManager) else {})})
        if self.error_reason:
            return diag.ERROR, f'ERROR: {self.error_reason}'
        events = [f'{n} {what}' for what, n in recent.items() if n > 0]
        if not events:
            return diag.OK, 'ok'
        return diag.WARN, (f'in the last {self.config[P.diagnostics_window_s]:g} s: '
                           f'{", ".join(events)}; last: {self.last_error}')


def main(argv: Sequence[str] | None = None) -> int:
    """Run softcore_node (the ``softcore_node`` console script).

    :param argv: command line (default ``sys.argv``), ROS arguments included
    :return: exit status
    """
    return run_node(SoftcoreNode, NAME, argv)


if __name__ == '__main__':
    sys.exit(main())
