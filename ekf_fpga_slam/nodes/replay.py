"""``ekf-fpga-slam replay``: play a bag into both node processes and record their outputs.

Starts ``softcore_node`` and ``accelerator_node`` as separate processes (respawned if they
die), publishes the bag's ``odom`` and ``landmarks`` messages as stored (CDR bytes) and
records ``slam/pose``, ``slam/path``, ``slam/landmarks``, ``/diagnostics`` and
``accelerator/timing`` into a rosbag2
directory with MCAP storage. The default is lossless (paced by the soft-core's
``softcore/processed`` acknowledgements); ``--rate R`` plays in real time scaled by R with
``/clock`` published and ``use_sim_time`` set on the nodes. The accelerator checkpoints into
``OUT/checkpoints`` (unless the params file names a ``checkpoint_dir`` or turns
``checkpoints`` off), so a killed accelerator is respawned and restored without losing an
input. The soft-core keeps its session snapshot in ``OUT/session`` (unless the params file
names a ``session_dir``); a killed soft-core is respawned, resumes from it and announces
where on ``softcore/session``, and the lossless player publishes again every input from that
stamp on (the soft-core skips those it already holds), so each input is processed once. In
real time (``--rate``) nothing is published again: the inputs of the downtime are lost, as a
live robot's would be, and counted in ``lost``.

A bag with ``scan`` (``sensor_msgs/LaserScan``) and no ``landmarks`` is played through the
scan front-end in this process: each scan goes through the same conversion
``landmark_extractor_node`` runs (:func:`~ekf_fpga_slam.nodes.landmark_extractor_node.
scan_to_landmarks`, configured from the params file's extractor parameters) and the
resulting ``landmarks`` cloud is published in its place, so lossless pacing and the
soft-core's input count are unchanged.

A bag's own /tf and /tf_static (a robot's recording) are played too, where tf2_msgs is
importable: in bag order, outside the lossless window (they are not inputs the soft-core
acknowledges), /tf_static transient local as a robot's static publisher sends it. With
``--odom-tf`` each odometry message's pose also goes out on /tf as ``header.frame_id``
→ ``child_frame_id`` at its stamp, just before the message (what a robot's driver
publishes), for a soft-core with ``odom_source: tf``. Where tf2_msgs is importable /tf is
recorded too.
"""
from __future__ import annotations

import argparse
import os
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import rclpy
from rclpy.context import Context
from rclpy.executors import Executor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from ekf_fpga_slam.bags.playback import LosslessGate, RealTimeClock
from ekf_fpga_slam.bags.raw import RawMessage, RawRecorder, header_stamp_ns, read_raw
from ekf_fpga_slam.bags.storage import bag_topics, params_path, read_params
from ekf_fpga_slam.errors import BagError, ConfigError
from ekf_fpga_slam.nodes.common import make_executor
from ekf_fpga_slam.nodes.supervisor import ProcessSupervisor
from ekf_fpga_slam.parameters import P

INPUT_TOPICS = ('odom', 'landmarks')
#: a bag's transforms, played (not counted as inputs) where tf2_msgs is importable
TF_TOPICS = ('/tf', '/tf_static')


def _tf_topic(topic: str) -> str | None:
    """Return '/tf' or '/tf_static' for a bag topic that is one, else None.

    :param topic: a bag topic (recorded with or without its leading slash)
    :return: the topic to publish it on, or None
    """
    name = '/' + topic.lstrip('/')
    return name if name in TF_TOPICS else None
#: The scan front-end's input: played as ``landmarks`` when the bag has no ``landmarks``.
SCAN_TOPIC = 'scan'
#: where replay's accelerator checkpoints, under the output directory
CHECKPOINTS = 'checkpoints'
#: at most this long the player waits for a restarted soft-core's input subscriptions [s]
RENEW_WAIT_S = 10.0
#: where replay's soft-core keeps its session snapshot, under the output directory
SESSION = 'session'
PROCESSED_TOPIC = 'softcore/processed'
#: the soft-core's session announcement (softcore_node.SESSION_TOPIC)
SESSION_TOPIC = 'softcore/session'
#: topic → message type of what replay records
RECORDED: dict[str, str] = {
    'slam/pose': 'geometry_msgs/msg/PoseWithCovarianceStamped',
    'slam/path': 'nav_msgs/msg/Path',
    'slam/map_to_odom': 'geometry_msgs/msg/TransformStamped',
    'slam/landmarks': 'sensor_msgs/msg/PointCloud2',
    '/diagnostics': 'diagnostic_msgs/msg/DiagnosticArray',
    'accelerator/timing': 'diagnostic_msgs/msg/DiagnosticArray',
}
#: QoS of the recorder's subscriptions: reliable, and deep enough that a player busy
#: publishing inputs does not let its reader history overwrite estimates it has not taken
RECORD_QOS = QoSProfile(depth=10_000, reliability=ReliabilityPolicy.RELIABLE,
                        history=HistoryPolicy.KEEP_LAST)
#: after the last input is processed, record until no new ``slam/pose`` came for this long [s]
RECORD_QUIET_S = 1.5
#: ... but at most this long [s]
RECORD_DRAIN_MAX_S = 30.0
NODES = {
    'softcore_node': 'ekf_fpga_slam.nodes.softcore_node',
    'accelerator_node': 'ekf_fpga_slam.nodes.accelerator_node',
}


@dataclass(frozen=True)
class ReplayConfig:
    """What to replay and how.

    :ivar bag: input rosbag2 directory or .mcap file
    :ivar out: output rosbag2 directory (must not exist)
    :ivar params: params YAML for both nodes (None: the bag's own params file, if any)
    :ivar rate: real-time rate, or None for lossless as fast as possible
    :ivar backend: accelerator backend override, or None
    :ivar window: lossless: inputs in flight at most
    :ivar timeout_s: give up after this long without progress
    :ivar quiet: no progress bar
    :ivar extra_args: extra ``--ros-args`` for both nodes
    :ivar odom_tf: also publish each odometry pose as odom -> base on /tf
    """

    bag: Path
    out: Path
    params: Path | None = None
    rate: float | None = None
    backend: str | None = None
    window: int = 64
    timeout_s: float = 600.0
    quiet: bool = False
    extra_args: tuple[str, ...] = ()
    odom_tf: bool = False


@dataclass
class ReplayResult:
    """What a replay did.

    :ivar played: input messages published, by topic
    :ivar processed: inputs the soft-core acknowledged
    :ivar recorded: messages recorded, by topic
    :ivar wall_s: wall time of the playback
    :ivar restarts: node restarts, by node
    :ivar bag_duration_s: stamp span of the played inputs
    :ivar rewinds: times the player went back to a restarted soft-core's resume point
    :ivar lost: real time: inputs published while a restarted soft-core was down
    """

    played: dict[str, int] = field(default_factory=dict)
    processed: int = 0
    recorded: dict[str, int] = field(default_factory=dict)
    wall_s: float = 0.0
    restarts: dict[str, int] = field(default_factory=dict)
    bag_duration_s: float = 0.0
    rewinds: int = 0
    lost: int = 0

    @property
    def real_time_factor(self) -> float:
        """Bag time over wall time."""
        return self.bag_duration_s / self.wall_s if self.wall_s > 0 else 0.0


def _msg_class(msgtype: str) -> type:
    pkg, _, name = msgtype.split('/')
    module = __import__(f'{pkg}.msg', fromlist=[name])
    cls: type = getattr(module, name)
    return cls


def _node_argv(module: str, cfg: ReplayConfig, params: Path | None, name: str) -> list[str]:
    argv = [sys.executable, '-m', module, '--ros-args']
    if params is not None:
        argv += ['--params-file', str(params)]
    argv += ['-p', f'use_sim_time:={"true" if cfg.rate is not None else "false"}']
    given = read_params(params) if params is not None else {}
    if name == 'softcore_node':   # the lossless path: every message delivered
        argv += ['-p', 'input_reliability:=reliable']
        if 'session_dir' not in given:
            argv += ['-p', f'session_dir:={(cfg.out / SESSION).resolve()}']
    if cfg.backend is not None and name == 'accelerator_node':
        argv += ['-p', f'backend:={cfg.backend}']
    if name == 'accelerator_node' and 'checkpoint_dir' not in given:
        argv += ['-p', f'checkpoint_dir:={(cfg.out / CHECKPOINTS).resolve()}']
    argv += list(cfg.extra_args)
    return argv


class _Progress:
    def __init__(self, total: int, enabled: bool) -> None:
        self.total = max(total, 1)
        self.enabled = enabled and sys.stderr.isatty()
        self._last = 0.0

    def show(self, done: int, force: bool = False) -> None:
        now = time.monotonic()
        if not self.enabled or (not force and now - self._last < 0.2):
            return
        self._last = now
        frac = min(done / self.total, 1.0)
        bar = '#' * int(30 * frac)
        sys.stderr.write(f'\rreplay [{bar:<30}] {done}/{self.total}')
        if force:
            sys.stderr.write('\n')
        sys.stderr.flush()


class _ReplayNode:
    """The player and recorder, in this process."""

    def __init__(self, context: Context, recorder: RawRecorder,
                 scan_front_end: Callable[[bytes], Any] | None = None,
                 odom_tf: bool = False) -> None:
        self.node = Node('ekf_fpga_slam_replay', context=context)
        self.recorder = recorder
        self.scan_front_end = scan_front_end
        self.processed = 0
        self.session: int | None = None
        #: the resume point of a restarted soft-core not yet acted on: (stamp, processed)
        self.rewind: tuple[int, int] | None = None
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                         history=HistoryPolicy.KEEP_LAST)
        self.pubs = {t: self.node.create_publisher(
            _msg_class('nav_msgs/msg/Odometry' if t == 'odom' else 'sensor_msgs/msg/PointCloud2'),
            t, qos) for t in INPUT_TOPICS}
        from rosgraph_msgs.msg import Clock
        from std_msgs.msg import UInt64
        self.clock_pub = self.node.create_publisher(Clock, '/clock', 10)
        self._clock_cls = Clock
        self.node.create_subscription(UInt64, PROCESSED_TOPIC, self._on_processed, qos)
        from std_msgs.msg import Int64MultiArray
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             history=HistoryPolicy.KEEP_LAST,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.node.create_subscription(Int64MultiArray, SESSION_TOPIC, self._on_session,
                                      latched)
        from ekf_fpga_slam.nodes.softcore_node import TF_QOS, tf_message_class
        self._tf_msg = tf_message_class()
        if odom_tf and self._tf_msg is None:
            raise ConfigError('--odom-tf needs tf2_msgs, which is not importable')
        self.tf_pub = (self.node.create_publisher(self._tf_msg, '/tf', TF_QOS) if odom_tf
                       else None)
        #: the bag's /tf and /tf_static, played as recorded
        self.tf_pubs: dict[str, Any] = {}
        if self._tf_msg is not None:
            from ekf_fpga_slam.nodes.softcore_node import TF_STATIC_QOS
            self.tf_pubs = {
                '/tf': self.tf_pub or self.node.create_publisher(self._tf_msg, '/tf', TF_QOS),
                '/tf_static': self.node.create_publisher(self._tf_msg, '/tf_static',
                                                         TF_STATIC_QOS)}
        recorded = dict(RECORDED)
        if self._tf_msg is not None:
            recorded['/tf'] = 'tf2_msgs/msg/TFMessage'
        for topic, msgtype in recorded.items():
            recorder.add_topic(topic, msgtype)
            self.node.create_subscription(_msg_class(msgtype), topic, self._recorder(topic),
                                          RECORD_QOS, raw=True)

    def _on_processed(self, msg: object) -> None:
        self.processed = max(self.processed, int(msg.data))  # type: ignore[attr-defined]

    def _on_session(self, msg: object) -> None:
        """Take a session announcement: a new session after the first is a restart."""
        sid, resumed, stamp, _, _, processed = (int(x) for x in msg.data)  # type: ignore
        if sid == self.session:
            return
        first, self.session = self.session is None, sid
        if resumed:
            self.rewind = (stamp, processed)
        elif not first:
            self.rewind = (-1, 0)    # a fresh session (no snapshot): everything again

    def take_rewind(self) -> tuple[int, int] | None:
        """Return the pending resume point (and forget it), or None."""
        out, self.rewind = self.rewind, None
        if out is not None:
            self.processed = out[1]
        return out

    def _recorder(self, topic: str) -> Callable[[bytes], None]:
        def write(data: bytes) -> None:
            self.recorder.write(topic, time.time_ns(), data)
        return write

    def publish(self, msg: RawMessage) -> None:
        tf = _tf_topic(msg.topic)
        if tf is not None:
            self.tf_pubs[tf].publish(msg.data)
            return
        if msg.topic == SCAN_TOPIC and self.scan_front_end is not None:
            self.pubs['landmarks'].publish(self.scan_front_end(msg.data))
            return
        if msg.topic == 'odom' and self.tf_pub is not None:
            self.tf_pub.publish(self._odom_as_tf(msg.data))
        self.pubs[msg.topic].publish(msg.data)

    def _odom_as_tf(self, data: bytes) -> Any:
        """Return the /tf message a driver sends with this odometry message (CDR bytes)."""
        from geometry_msgs.msg import TransformStamped
        from nav_msgs.msg import Odometry
        from rclpy.serialization import deserialize_message
        odom = deserialize_message(data, Odometry)
        t = TransformStamped()
        t.header = odom.header
        t.child_frame_id = odom.child_frame_id
        p = odom.pose.pose
        t.transform.translation.x, t.transform.translation.y = p.position.x, p.position.y
        t.transform.translation.z = p.position.z
        t.transform.rotation = p.orientation
        return self._tf_msg(transforms=[t])

    def publish_clock(self, stamp_ns: int) -> None:
        clock = self._clock_cls()
        clock.clock.sec, clock.clock.nanosec = divmod(stamp_ns, 1_000_000_000)
        self.clock_pub.publish(clock)

    def input_readers(self) -> dict[str, frozenset[bytes]]:
        """Return the subscriptions to each input topic the graph knows (endpoint ids)."""
        return {t: frozenset(bytes(i.endpoint_gid)
                             for i in self.node.get_subscriptions_info_by_topic(t))
                for t in self.pubs}

    def readers_renewed(self, before: dict[str, frozenset[bytes]]) -> bool:
        """Whether each input topic read before has a subscription not among ``before``'s."""
        now = self.input_readers()
        return all(not before.get(t) or bool(now[t] - before[t]) for t in now)

    def connected(self) -> bool:
        return (all(p.get_subscription_count() > 0 for p in self.pubs.values())
                and self.session is not None
                and self.node.count_publishers(PROCESSED_TOPIC) > 0
                and self.node.count_publishers('slam/landmarks') > 0)


def run_replay(cfg: ReplayConfig) -> ReplayResult:
    """Replay a bag through both node processes and record their outputs.

    :param cfg: what and how
    :return: counts and timing
    :raises BagError: if the bag is unreadable or has no input topics, or OUT exists
    :raises ConfigError: if the params file does not exist or names an unknown executor
    :raises RuntimeError: if a node keeps dying or no progress is made within the timeout
    """
    topics = bag_topics(cfg.bag)
    played = _played_topics(topics)
    inputs = {t: topics[t][1] for t in played if t in topics}
    if not inputs:
        raise BagError(f'bag {str(cfg.bag)!r} must hold {list(INPUT_TOPICS)}, it has '
                       f'{sorted(topics)}')
    params = cfg.params
    if params is None and params_path(cfg.bag).is_file():
        params = params_path(cfg.bag)
    if params is not None and not params.is_file():
        raise ConfigError(f'params file must exist, {str(params)!r} does not')
    front_end = _scan_front_end(params) if SCAN_TOPIC in played else None
    from ekf_fpga_slam.nodes.softcore_node import tf_message_class
    if tf_message_class() is not None:
        played += tuple(t for t in topics if _tf_topic(t) is not None)
    total = sum(inputs.values())
    recorder = RawRecorder(cfg.out)
    env = dict(os.environ)
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    env.setdefault('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp')
    sup = ProcessSupervisor(cfg.out.with_name(cfg.out.name + '.logs'), env)
    for name, module in NODES.items():
        sup.add(name, _node_argv(module, cfg, params, name))
    # the player runs on the executor the nodes run on (the params file's ``executor``)
    kind = (read_params(params) if params is not None else {}).get(
        P.executor.name, P.executor.default)
    result = ReplayResult()
    context = Context()
    rclpy.init(context=context)
    recorder.open()
    executor: Executor | None = None
    try:
        player = _ReplayNode(context, recorder, front_end, cfg.odom_tf)
        executor = make_executor(str(kind), context)
        executor.add_node(player.node)
        sup.start()
        _wait(executor, player.connected, cfg.timeout_s, sup, 'the nodes to come up')
        result = _play(cfg, executor, player, sup, total, played)
        # the nodes publish the final map and path on their timers, and estimates may still
        # be on their way: record until no new pose came for a while
        _drain(executor, recorder)
        result.processed = player.processed
        result.recorded = dict(recorder.counts)
        result.restarts = {c.name: c.restarts for c in sup.children.values()}
        executor.shutdown()
        executor = None
        player.node.destroy_node()
    finally:
        if executor is not None:
            executor.shutdown()
        sup.stop()
        recorder.close()
        rclpy.try_shutdown(context=context)
    return result


def _drain(executor: Executor, recorder: RawRecorder) -> None:
    """Record until no ``slam/pose`` came for :data:`RECORD_QUIET_S`.

    :param executor: the player's executor
    :param recorder: the recorder whose counts show what came (at most
        :data:`RECORD_DRAIN_MAX_S` of waiting)
    """
    start = time.monotonic()
    last, quiet_from = recorder.counts.get('slam/pose', 0), start
    while time.monotonic() - quiet_from < RECORD_QUIET_S and \
            time.monotonic() - start < RECORD_DRAIN_MAX_S:
        executor.spin_once(timeout_sec=0.05)
        now = recorder.counts.get('slam/pose', 0)
        if now != last:
            last, quiet_from = now, time.monotonic()


def _wait(executor: Executor, cond: Callable[[], bool], timeout_s: float,
          sup: ProcessSupervisor, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise RuntimeError(f'timed out after {timeout_s:.0f} s waiting for {what}')
        executor.spin_once(timeout_sec=0.01)
        sup.poll()


def _played_topics(topics: dict[str, tuple[str, int]]) -> tuple[str, ...]:
    """Return the topics to play: odom and landmarks, or odom and scan without landmarks."""
    if 'landmarks' not in topics and SCAN_TOPIC in topics:
        return ('odom', SCAN_TOPIC)
    return INPUT_TOPICS


def _scan_front_end(params: Path | None) -> Callable[[bytes], Any]:
    """Build the in-process scan front-end: CDR LaserScan bytes → ``landmarks`` cloud."""
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import LaserScan

    from ekf_fpga_slam.bags.storage import read_params
    from ekf_fpga_slam.frontend.extractor import PoleExtractor
    from ekf_fpga_slam.nodes.landmark_extractor_node import scan_to_landmarks
    from ekf_fpga_slam.parameters import EXTRACTOR, Values, extractor_config, only
    values = read_params(params) if params is not None else {}
    extractor = PoleExtractor(extractor_config(Values(only(values, EXTRACTOR), EXTRACTOR)))

    def convert(data: bytes) -> Any:
        return scan_to_landmarks(deserialize_message(data, LaserScan), extractor)
    return convert


def _play(cfg: ReplayConfig, executor: Executor, player: _ReplayNode,
          sup: ProcessSupervisor, total: int,
          topics: tuple[str, ...] = INPUT_TOPICS) -> ReplayResult:
    """Publish the inputs and wait until the soft-core has processed them all.

    A restarted soft-core's resume point (:meth:`_ReplayNode.take_rewind`) sends the
    lossless player back to its stamp; in real time the inputs it missed are counted lost.
    From a soft-core's respawn until its session announcement the lossless player sends
    nothing: an input sent then could reach the new soft-core before the inputs from its
    resume point, which it would then refuse as older than that one.
    """
    result = ReplayResult(played={t: 0 for t in topics})
    progress = _Progress(total, not cfg.quiet)
    gate = LosslessGate(cfg.window)
    clock: RealTimeClock | None = None
    first_ns = last_ns = 0
    t0 = time.monotonic()
    seen = 0
    target = total
    messages = read_raw(cfg.bag, topics)
    pending: RawMessage | None = None
    ended = False
    before, progress_at = player.processed, t0
    readers = player.input_readers()
    awaiting = False      # a respawned soft-core has not announced its session yet

    def poll() -> None:
        nonlocal awaiting
        if 'softcore_node' in sup.poll():
            awaiting = clock is None

    def rewind() -> None:
        nonlocal messages, pending, target, ended, readers, awaiting
        point = player.take_rewind()
        if point is None:
            return
        awaiting = False
        stamp, processed = point
        result.rewinds += 1
        if clock is not None:      # a live robot's inputs of the downtime are lost
            result.lost = max(gate.sent - processed, result.lost)
            target = total - result.lost
            return
        # the restarted soft-core announced itself: wait (a while) until the graph shows its
        # input subscriptions too, or what is sent now, before they match, is lost for good
        deadline = time.monotonic() + RENEW_WAIT_S
        while not player.readers_renewed(readers) and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.01)
            poll()
        readers = player.input_readers()
        gate.sent = processed
        # (/tf_static needs no second delivery: it is transient local)
        messages = (m for m in read_raw(cfg.bag, topics)
                    if _tf_topic(m.topic) != '/tf_static' and (
                        m.log_time_ns >= stamp if _tf_topic(m.topic) is not None else
                        (h := header_stamp_ns(m.data)) is not None and h >= stamp))
        pending, ended = None, False

    def spin() -> None:
        nonlocal before, progress_at
        executor.spin_once(timeout_sec=0.01)
        poll()
        if player.processed != before:
            before, progress_at = player.processed, time.monotonic()
        elif time.monotonic() - progress_at > cfg.timeout_s:
            raise RuntimeError(f'no progress for {cfg.timeout_s:.0f} s: the soft-core '
                               f'acknowledged {player.processed} of {gate.sent} inputs '
                               f'({target} to process)')

    while True:
        if player.rewind is not None:
            rewind()
        if ended:
            if player.processed >= target:
                break
            spin()
            continue
        msg = pending if pending is not None else next(messages, None)
        pending = None
        if msg is None:
            ended = True
            progress.show(total, force=True)
            result.wall_s = time.monotonic() - t0
            result.bag_duration_s = (last_ns - first_ns) * 1e-9
            continue
        if seen == 0:
            first_ns = msg.log_time_ns
            if cfg.rate is not None:
                clock = RealTimeClock(cfg.rate, msg.log_time_ns, time.monotonic())
        if clock is not None:
            due = clock.due_s(msg.log_time_ns)
            while time.monotonic() < due:
                executor.spin_once(timeout_sec=min(0.01, max(due - time.monotonic(), 0.0)))
                poll()
            player.publish_clock(msg.log_time_ns)
        elif _tf_topic(msg.topic) is None:
            while (awaiting or not gate.may_send(msg.topic, player.processed)) \
                    and player.rewind is None:
                spin()
            if player.rewind is not None:
                pending = msg
                continue
        if _tf_topic(msg.topic) is not None:
            player.publish(msg)
            result.played[msg.topic] += 1
            continue
        seen += 1
        last_ns = max(last_ns, msg.log_time_ns)
        gate.mark_sent(msg.topic)
        player.publish(msg)
        result.played[msg.topic] += 1
        executor.spin_once(timeout_sec=0)
        progress.show(player.processed if clock is None else seen)
    result.wall_s = time.monotonic() - t0
    return result


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt(f'signal {signum}')


def cli_replay(args: argparse.Namespace) -> int:
    """Run ``ekf-fpga-slam replay``.

    :param args: parsed arguments
    :return: exit status
    """
    from ekf_fpga_slam.cli import SAFE_DOMAIN_ID
    if args.domain_id is not None:
        os.environ['ROS_DOMAIN_ID'] = str(args.domain_id)
    domain = os.environ.get('ROS_DOMAIN_ID', '0')
    if domain.isdigit() and int(domain) > SAFE_DOMAIN_ID:
        print(f'replay: ROS_DOMAIN_ID {domain} is above {SAFE_DOMAIN_ID}: its DDS ports lie in '
              f"Linux's ephemeral port range, where another process's socket may already hold "
              f'them (ROS 2 advises 0..{SAFE_DOMAIN_ID})',
              file=sys.stderr)
    signal.signal(signal.SIGTERM, _interrupt)  # stop the nodes and close the bag on SIGTERM
    cfg = ReplayConfig(bag=Path(args.bag), out=Path(args.record),
                       params=Path(args.params) if args.params else None, rate=args.rate,
                       backend=args.backend, timeout_s=args.timeout, quiet=args.quiet,
                       odom_tf=args.odom_tf)
    try:
        res = run_replay(cfg)
    except RuntimeError as exc:
        print(f'ekf-fpga-slam replay: error: {exc}', file=sys.stderr)
        return 1
    played = ', '.join(f'{k} {v}' for k, v in res.played.items())
    recorded = ', '.join(f'{k} {v}' for k, v in res.recorded.items())
    print(f'played {played}; processed {res.processed}; recorded {recorded}; '
          f'{res.wall_s:.1f} s wall, real-time factor {res.real_time_factor:.1f}'
          + (f'; restarts {res.restarts}' if any(res.restarts.values()) else '')
          + (f'; rewinds {res.rewinds}' if res.rewinds else '')
          + (f'; lost {res.lost}' if res.lost else ''))
    return 0
