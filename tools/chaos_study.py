r"""Chaos: a replay with offload faults, malformed inputs and SIGKILLed nodes (a study script).

The replay's offload messages are dropped, duplicated and reordered, some of its inputs are
malformed and its nodes are SIGKILLed on a schedule.

Usage::

    .venv/bin/ekf-fpga-slam sim --out /tmp/chaos_world --landmarks 2000 --duration 3600 \
        --seed 21 --rate-hz 5 --odom-hz 20
    nice -n 10 .venv/bin/python tools/chaos_study.py /tmp/chaos_world /tmp/chaos_run \
        [--seed 1] [--fault 0.10] [--malformed 0.01] [--kill-accelerator-s 300] \
        [--kill-softcore-s 420] [--kill-both-s 0] [--request-timeout-s 0.3]

What it does, in this process: writes a copy of the bag in which a seeded ``--malformed``
fraction of the inputs is malformed, each in one of the ways :data:`MALFORMATIONS` lists
(odometry: a non-finite twist, a speed beyond ``max_speed``, a zero quaternion; landmarks: a
NaN point, data shorter than its layout says, no ``y`` field, a point beyond
``max_point_range``; the soft-core refuses every one), and a clean copy without them (the
undisturbed run's inputs); runs ``run_replay`` on the
first, with both nodes' offload topics remapped (``--ros-args -r <node>:accelerator/request
:=…``) through a relay that, on a seeded schedule, drops, duplicates or holds back (reorders
past the next message) ``--fault`` of the messages each way; SIGKILLs the accelerator every
``--kill-accelerator-s`` and the soft-core every ``--kill-softcore-s`` of bag time (the
stamps of the requests the relay forwards), the first accelerator kill while a checkpoint is
being written, and no kill before the run has gone on ``KILL_GAP_S`` of bag time after the
last one (a kill that waited for a checkpoint write must not take the other node down in
the same instant: the kills are separate failures); with ``--kill-both-s`` (0: never) it
also SIGKILLs both nodes in the same instant every that much bag time, as soon as the
accelerator's newest checkpoint is newer than the soft-core's session snapshot (the kill log
records both seqs); samples the nodes' RSS every second. At
the end it compares the final map and pose with the in-process run of the clean copy
(``run_pipeline``) and prints one JSON line of figures: kills, restarts, rewinds, requests
and re-sends (from the soft-core's health, per process), relay faults, RSS of the first and
last quarter, wall time, map and pose differences, and whether every input was processed
once.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import random
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from ekf_fpga_slam.bags.raw import RawRecorder, read_raw
from ekf_fpga_slam.bags.storage import bag_topics, params_path, read_params
from ekf_fpga_slam.nodes.replay import ReplayConfig, run_replay

OFFLOAD = ('accelerator/request', 'accelerator/reply')
#: bag time the run must go on after a kill before the next one [s]
KILL_GAP_S = 1.0


def remaps() -> tuple[str, ...]:
    """Return the ``--ros-args`` that route both nodes' offload topics through the relay."""
    args: list[str] = []
    for node in ('softcore_node', 'accelerator_node'):
        for topic in OFFLOAD:
            args += ['-r', f'{node}:{topic}:=chaos/{node}/{topic.split("/")[1]}']
    return tuple(args)


#: the ways an input is malformed, per stream (each one a refusal the soft-core must make)
MALFORMATIONS = {
    'odom': ('nan_twist', 'too_fast', 'zero_quaternion'),
    'landmarks': ('nan_point', 'short_data', 'no_y_field', 'too_far'),
}


def malform(topic: str, data: bytes, kind: str) -> bytes:
    """Return an input's serialised message malformed in the way ``kind`` names.

    :param topic: ``odom`` or ``landmarks``
    :param data: the message's CDR bytes
    :param kind: one of :data:`MALFORMATIONS` [topic]
    :return: the malformed message's CDR bytes
    :raises ValueError: if ``kind`` is not one of the topic's
    """
    from nav_msgs.msg import Odometry
    from rclpy.serialization import deserialize_message, serialize_message
    from sensor_msgs.msg import PointCloud2
    if kind not in MALFORMATIONS.get(topic, ()):
        raise ValueError(f'kind must be one of {MALFORMATIONS.get(topic, ())} for {topic!r}, '
                         f'not {kind!r}')
    if topic == 'odom':
        odom = deserialize_message(data, Odometry)
        if kind == 'nan_twist':
            odom.twist.twist.linear.x = math.nan
        elif kind == 'too_fast':
            odom.twist.twist.linear.x = 1e6
        else:
            q = odom.pose.pose.orientation
            q.x = q.y = q.z = q.w = 0.0
        return bytes(serialize_message(odom))
    cloud = deserialize_message(data, PointCloud2)
    raw = np.frombuffer(bytes(cloud.data), dtype=np.uint8).copy()
    x_at = next(f.offset for f in cloud.fields if f.name == 'x')
    if cloud.width == 0 or kind == 'short_data':     # an empty frame: claim one point more
        if cloud.width == 0:
            cloud.width = 1
        else:
            raw = raw[:-1]
    elif kind == 'no_y_field':
        for f in cloud.fields:
            if f.name == 'y':
                f.name = 'q'
    else:
        value = math.nan if kind == 'nan_point' else 1e9
        raw[x_at:x_at + 4] = np.frombuffer(np.float32(value).tobytes(), dtype=np.uint8)
    cloud.data = raw.tobytes()
    return bytes(serialize_message(cloud))


def write_bags(bag: Path, out: Path, fraction: float, seed: int
               ) -> tuple[Path, Path, dict[str, int]]:
    """Write the chaos copy (some inputs malformed) and the clean copy (without them).

    :return: the chaos bag, the clean bag, the malformed messages per kind
    """
    rng = random.Random(seed)
    topics = bag_topics(bag)
    paths = out / 'chaos_bag', out / 'clean_bag'
    recs = [RawRecorder(p) for p in paths]
    for r in recs:
        r.open()
        for t in ('odom', 'landmarks'):
            r.add_topic(t, topics[t][0])
    bad: dict[str, int] = {}
    for m in read_raw(bag, ('odom', 'landmarks')):
        if rng.random() < fraction:
            kind = rng.choice(MALFORMATIONS[m.topic])
            recs[0].write(m.topic, m.log_time_ns, malform(m.topic, m.data, kind))
            bad[f'{m.topic}/{kind}'] = bad.get(f'{m.topic}/{kind}', 0) + 1
            continue
        for r in recs:
            r.write(m.topic, m.log_time_ns, m.data)
    for r, p in zip(recs, paths, strict=True):
        r.close()
        params_path(p).write_text(params_path(bag).read_text())
    return paths[0], paths[1], bad


@dataclass
class Relay:
    """Forward the offload messages both ways with seeded faults; follow the bag time."""

    fault: float
    rng: random.Random
    counts: dict[str, int] = field(default_factory=lambda: dict.fromkeys(
        ('forwarded', 'dropped', 'duplicated', 'reordered', 'requests'), 0))
    stamp_ns: int = 0
    held: dict[str, tuple[float, Any]] = field(default_factory=dict)

    def build(self, node: Any) -> None:
        """Create the relay's publishers, subscriptions and timer on ``node``."""
        from std_msgs.msg import Float64MultiArray

        from ekf_fpga_slam.nodes.accelerator_node import OFFLOAD_QOS
        self.pubs = {
            'request': node.create_publisher(Float64MultiArray,
                                             'chaos/accelerator_node/request', OFFLOAD_QOS),
            'reply': node.create_publisher(Float64MultiArray,
                                           'chaos/softcore_node/reply', OFFLOAD_QOS)}
        node.create_subscription(Float64MultiArray, 'chaos/softcore_node/request',
                                 lambda m: self.on('request', m), OFFLOAD_QOS)
        node.create_subscription(Float64MultiArray, 'chaos/accelerator_node/reply',
                                 lambda m: self.on('reply', m), OFFLOAD_QOS)
        node.create_timer(0.05, self.release_held)

    def on(self, way: str, msg: Any) -> None:
        """Forward, drop, duplicate or hold back one message ('request' or 'reply')."""
        if way == 'request':
            self.counts['requests'] += 1
            try:
                from msg_adapters.offload import msg_to_request
                self.stamp_ns = max(self.stamp_ns, msg_to_request(msg).stamp_ns)
            except Exception:  # a malformed request: forwarded as it is
                pass
        held = self.held.pop(way, None)
        r = self.rng.random()
        if r < self.fault / 3:
            self.counts['dropped'] += 1
        elif r < 2 * self.fault / 3:
            self.counts['duplicated'] += 1
            self.send(way, msg)
            self.send(way, msg)
        elif r < self.fault:
            self.counts['reordered'] += 1
            self.held[way] = (time.monotonic(), msg)   # goes out after the next one
        else:
            self.send(way, msg)
        if held is not None:
            self.send(way, held[1])

    def send(self, way: str, msg: Any) -> None:
        """Publish one message on to its node."""
        self.counts['forwarded'] += 1
        self.pubs[way].publish(msg)

    def release_held(self) -> None:
        """Send a held-back message that no later one has overtaken within 0.1 s."""
        for way, (at, msg) in list(self.held.items()):
            if time.monotonic() - at > 0.1:
                del self.held[way]
                self.send(way, msg)


def _node_pid(node: str) -> int | None:
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / 'test'))
    from process_kill import node_pid
    return node_pid(os.getpid(), node)


def _rss_kib(pid: int) -> int:
    try:
        for line in Path(f'/proc/{pid}/status').read_text().splitlines():
            if line.startswith('VmRSS:'):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


def _writing_checkpoint(ck: Path) -> bool:
    return ck.is_dir() and any(p.name.endswith('.tmp') for p in ck.iterdir())


def _newest_checkpoint(ck: Path) -> tuple[int | None, int]:
    """Return (soft-core epoch, last_applied) of the newest readable checkpoint."""
    from ekf_fpga_slam.accelerator.checkpoint import list_checkpoints, read_header
    for p in list_checkpoints(ck) if ck.is_dir() else []:
        try:
            h = read_header(p)[0]
        except Exception:  # being replaced or deleted under us: look again
            continue
        return h.epoch, h.last_applied
    return None, 0


def _snapshot_seq(session: Path) -> tuple[int | None, int]:
    """Return (epoch, seq) of the soft-core's session snapshot ((None, 0): none)."""
    import pickle
    try:
        doc = pickle.loads((session / 'session.pkl').read_bytes())
        core = pickle.loads(doc['core'])
        channel = core._channel
        return int(channel.epoch), int(channel._seq)
    except Exception:  # none yet, or being replaced under us
        return None, 0


def _both_due(rec: Path) -> dict[str, Any] | None:
    """Return the seqs of a both-nodes kill once the newest checkpoint is past the snapshot.

    :return: the checkpoint's and the snapshot's seq, or None while not (or not readable)
    """
    ck_epoch, ck_seq = _newest_checkpoint(rec / 'checkpoints')
    sn_epoch, sn_seq = _snapshot_seq(rec / 'session')
    if ck_epoch is None or ck_epoch != sn_epoch or ck_seq <= sn_seq:
        return None
    return {'checkpoint_seq': ck_seq, 'snapshot_seq': sn_seq}


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Run the chaos replay and return its figures (see the module docstring)."""
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    from ekf_fpga_slam.bags.streams import read_estimate_bag
    from ekf_fpga_slam.evaluation.pipeline import run_pipeline
    out = Path(args.out)
    out.mkdir(parents=True)
    chaos_bag, clean_bag, malformed = write_bags(Path(args.bag), out, args.malformed,
                                                 args.seed)
    params = out / 'params.yaml'
    import yaml
    params.write_text(yaml.safe_dump({'/**': {'ros__parameters': {
        **read_params(params_path(chaos_bag)),
        'request_timeout_s': args.request_timeout_s}}}))
    rec = out / 'run'
    cfg = ReplayConfig(bag=chaos_bag, out=rec, params=params, quiet=True,
                       timeout_s=args.timeout_s, extra_args=remaps())
    context = Context()
    rclpy.init(context=context)
    node = Node('chaos_relay', context=context)
    relay = Relay(args.fault, random.Random(args.seed + 1))
    relay.build(node)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    result: dict[str, Any] = {}

    def replay() -> None:
        try:
            result['replay'] = run_replay(cfg)
        except BaseException as exc:  # reported in the figures
            result['error'] = f'{type(exc).__name__}: {exc}'
    thread = threading.Thread(target=replay, daemon=True)
    t0 = time.monotonic()
    thread.start()
    kills = {'accelerator_node': 0, 'softcore_node': 0}
    kill_log: list[dict[str, Any]] = []
    every = {'accelerator_node': args.kill_accelerator_s * 1e9,
             'softcore_node': args.kill_softcore_s * 1e9}
    every_both = getattr(args, 'kill_both_s', 0.0) * 1e9
    # no kill in the bag's last KILL_GAP_S: the run could end before the node is respawned
    from ekf_fpga_slam.bags.streams import read_input_bag
    odom_ns = read_input_bag(clean_bag, with_truth=False).odom.stamps
    last_kill_at = float(odom_ns[-1] - odom_ns[0]) - KILL_GAP_S * 1e9
    both = 0
    last_look = 0.0
    first_ns: int | None = None
    rss: dict[str, list[tuple[float, int]]] = {n: [] for n in kills}
    last_rss = 0.0
    during_write = False
    last_kill_ns: float | None = None
    try:
        while thread.is_alive():
            executor.spin_once(timeout_sec=0.01)
            if relay.stamp_ns and first_ns is None:
                first_ns = relay.stamp_ns
            now = time.monotonic()
            if now - last_rss >= 1.0:
                last_rss = now
                for n in kills:
                    pid = _node_pid(n)
                    if pid:
                        rss[n].append((now - t0, _rss_kib(pid)))
            if first_ns is None:
                continue
            elapsed = relay.stamp_ns - first_ns
            if elapsed > last_kill_at:
                continue
            if every_both and elapsed >= (both + 1) * every_both and (
                    last_kill_ns is None or elapsed - last_kill_ns >= KILL_GAP_S * 1e9) \
                    and now - last_look >= 0.1:
                last_look = now
                seqs = _both_due(rec)
                pids = [_node_pid(n) for n in kills]
                if seqs is not None and all(pids):
                    for pid in pids:                 # the same instant
                        assert pid is not None
                        os.kill(pid, signal.SIGKILL)
                    both += 1
                    for n in kills:
                        kills[n] += 1
                    last_kill_ns = elapsed
                    kill_log.append({'node': 'both', 'bag_s': round(elapsed * 1e-9, 1),
                                     'wall_s': round(time.monotonic() - t0, 1), **seqs,
                                     'while_writing_checkpoint': False})
                    continue
            for n in kills:
                if not every[n]:
                    continue
                if elapsed < (kills[n] - both + 1) * every[n]:
                    continue
                if last_kill_ns is not None and elapsed - last_kill_ns < KILL_GAP_S * 1e9:
                    continue          # the last kill's node has not brought the run on yet
                if n == 'accelerator_node' and not during_write:
                    deadline = time.monotonic() + 30.0  # the first: while a checkpoint is written
                    while not _writing_checkpoint(rec / 'checkpoints') and \
                            time.monotonic() < deadline:
                        executor.spin_once(timeout_sec=0.001)
                    during_write = _writing_checkpoint(rec / 'checkpoints')
                    elapsed = relay.stamp_ns - first_ns     # bag time went on while waiting
                pid = _node_pid(n)
                if pid:
                    os.kill(pid, signal.SIGKILL)
                    kills[n] += 1
                    last_kill_ns = elapsed
                    kill_log.append({'node': n, 'bag_s': round(elapsed * 1e-9, 1),
                                     'wall_s': round(time.monotonic() - t0, 1),
                                     'while_writing_checkpoint': n == 'accelerator_node'
                                     and kills[n] - both == 1 and during_write})
    finally:
        thread.join(timeout=60)
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
    wall = time.monotonic() - t0
    figures: dict[str, Any] = {'wall_s': round(wall, 1), 'kills': kills, 'both_kills': both,
                               'kill_log': kill_log,
                               'malformed_inputs': malformed, 'relay': relay.counts}
    if 'error' in result:
        figures['error'] = result['error']
        return figures
    res = result['replay']
    topics = bag_topics(chaos_bag)
    n_in = topics['odom'][1] + topics['landmarks'][1]
    figures.update(processed=res.processed, inputs=n_in, restarts=res.restarts,
                   rewinds=res.rewinds, bag_s=round(res.bag_duration_s, 1))
    est = read_estimate_bag(rec)
    health = [d.values for d in est.diagnostics if d.name == 'softcore_node: health']
    # the soft-core's totals carry on across a resume (they are in its snapshot); its node
    # counters (resends, refused inputs) start at 0 in each process: summed over processes
    last = health[-1] if health else {}
    figures['requests'] = int(last.get('total_requests', -1))
    figures['resyncs'] = int(last.get('total_resyncs', -1))
    figures['replayed_ops'] = int(last.get('total_replayed_ops', -1))
    for key in ('resends', 'rejected_inputs'):
        total = prev = 0
        for h in health:
            v = int(h[key])
            if v < prev:          # a new process
                total += prev
            prev = v
        figures[key] = total + prev
    clean = run_pipeline(clean_bag)
    fm, cm = est.final_map, clean.estimates.final_map
    same_ids = fm is not None and cm is not None and np.array_equal(fm.ids, cm.ids)
    figures['map_ids_equal'] = bool(same_ids)
    if same_ids and fm is not None and cm is not None:
        figures['map_max_diff_m'] = float(np.abs(fm.xy - cm.xy).max()) if len(fm.ids) else 0.0
    figures['pose_max_diff'] = float(np.abs(est.poses.poses[-1]
                                            - clean.estimates.poses.poses[-1]).max())
    for n, series in rss.items():
        q = max(len(series) // 4, 1)
        first = [v for _, v in series[:q] if v]
        last = [v for _, v in series[-q:] if v]
        figures[f'rss_kib_{n}'] = {'first_quarter_mean': int(np.mean(first)) if first else 0,
                                   'last_quarter_mean': int(np.mean(last)) if last else 0,
                                   'max': max((v for _, v in series), default=0)}
    return figures


def main() -> int:
    """Parse the arguments, run, print the figures as one JSON line.

    :return: 0 when every input was processed once and the map is the undisturbed one's
    """
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('bag')
    ap.add_argument('out')
    ap.add_argument('--seed', type=int, default=1)
    ap.add_argument('--fault', type=float, default=0.10)
    ap.add_argument('--malformed', type=float, default=0.01)
    ap.add_argument('--kill-accelerator-s', type=float, default=300.0)
    ap.add_argument('--kill-softcore-s', type=float, default=420.0)
    ap.add_argument('--kill-both-s', type=float, default=0.0,
                    help='also kill both nodes at once every this much bag time (0: never)')
    ap.add_argument('--request-timeout-s', type=float, default=0.3)
    ap.add_argument('--timeout-s', type=float, default=120.0)
    args = ap.parse_args()
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    figures = run(args)
    print(json.dumps(figures))
    ok = figures.get('processed') == figures.get('inputs') and figures.get('map_ids_equal')
    return 0 if ok else 1


if __name__ == '__main__':
    sys.exit(main())
