"""A killed soft-core resumes its session: in process (snapshots, reply cache) and SIGKILLed."""
from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from process_kill import newest_applied, node_pid

from ekf_fpga_slam.accelerator.machine import Accelerator
from ekf_fpga_slam.bags.raw import header_stamp_ns, read_raw
from ekf_fpga_slam.bags.storage import bag_topics, read_bag
from ekf_fpga_slam.bags.streams import SLAM_PATH, read_estimate_bag
from ekf_fpga_slam.cli import main as cli
from ekf_fpga_slam.errors import StateError
from ekf_fpga_slam.evaluation.pipeline import (
    feed_input,
    initial_pose,
    input_events,
    load_inputs,
    published_map,
    run_pipeline,
)
from ekf_fpga_slam.parameters import Values, accelerator_config, softcore_config
from ekf_fpga_slam.protocol import Predict, Read, Request, Status
from ekf_fpga_slam.softcore.core import SoftCore
from ekf_fpga_slam.softcore.records import Estimate
from ekf_fpga_slam.softcore.session import ResumePoint, SessionTracker, load_session
from msg_adapters.stamps import stamp_to_ns


@pytest.fixture(scope='module')
def world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    bag = tmp_path_factory.mktemp('restart') / 'world'
    assert cli(['sim', '--out', str(bag), '--landmarks', '20', '--duration', '40', '--seed',
                '11', '--rate-hz', '5', '--odom-hz', '20']) == 0
    return bag


# -- in process -----------------------------------------------------------------------------
@pytest.mark.parametrize(('seed', 'mapping'), [(1, 'global'), (2, 'global'), (3, 'local')])
def test_a_core_resumed_from_its_snapshot_mid_input_runs_as_if_undisturbed(
        world: Path, seed: int, mapping: str) -> None:
    # Kill the core in the middle of inputs (requests applied, replies lost with it), resume
    # from its last snapshot and feed the inputs after it again: bit-identical to no kill.
    rng = random.Random(seed)
    data, given = load_inputs(world, None)
    given = {**given, 'mapping': mapping, 'local_map_landmarks': 6}
    cfg = Values(given)
    clean = run_pipeline(world, given)
    events = input_events(data)
    acc = Accelerator(accelerator_config(cfg), *initial_pose(cfg))
    snap: list[tuple[bytes, int]] = []

    def watch(core: SoftCore) -> SoftCore:
        def take() -> None:
            if rng.random() < 0.3:
                snap[:] = [(core.snapshot(), core.processed)]
        core.on_input_done = take
        return core

    core = watch(SoftCore(softcore_config(cfg)))
    i = kills = cached = 0
    est: list[Estimate] = []
    while i < len(events):
        stamp, kind, k = events[i]
        i += 1
        feed_input(core, data, kind, k, stamp)
        while (req := core.next_request()) is not None:
            core.on_reply(acc.handle(req))
            cached += acc.answered_resend
            est = core.take_estimates() or est
            if snap and rng.random() < 0.01:
                kills += 1
                core = watch(SoftCore.from_snapshot(snap[0][0], softcore_config(cfg)))
                i = snap[0][1]
                break
    core.flush()
    while (req := core.next_request()) is not None:
        core.on_reply(acc.handle(req))
    est = core.take_estimates() or est
    assert kills >= 3 and cached > 0
    assert core.processed == len(events) and core.totals.resyncs == 0
    ids, xy, _ = published_map(acc)
    fm = clean.estimates.final_map
    np.testing.assert_array_equal(ids, fm.ids)
    np.testing.assert_array_equal(xy, fm.xy)
    np.testing.assert_array_equal(est[-1].mu_v, clean.estimates.poses.poses[-1])


@pytest.mark.parametrize(('seed', 'mapping'), [(4, 'global'), (5, 'global'), (6, 'local')])
def test_both_killed_at_once_with_a_checkpoint_newer_than_the_snapshot_run_as_undisturbed(
        world: Path, tmp_path: Path, seed: int, mapping: str) -> None:
    # Both die in the same instant: the accelerator restarts from its newest checkpoint,
    # written after the soft-core's last snapshot (seq c > s), the soft-core from that
    # snapshot; the inputs after the snapshot are delivered again. Its requests s+1..c were
    # applied before the kill: answered from the reply cache the checkpoint carries, they
    # are applied once, and the run ends bit-identical to the undisturbed one.
    from ekf_fpga_slam.accelerator.checkpoint import CheckpointDir
    rng = random.Random(seed)
    data, given = load_inputs(world, None)
    given = {**given, 'mapping': mapping, 'local_map_landmarks': 6}
    cfg = Values(given)
    clean = run_pipeline(world, given)
    events = input_events(data)

    def accelerator() -> Accelerator:
        return Accelerator(accelerator_config(cfg), *initial_pose(cfg),
                           checkpoints=CheckpointDir(tmp_path / 'ck', keep=3),
                           checkpoint_every_ops=int(rng.choice([7, 13, 40])))

    acc = accelerator()
    snap: list[tuple[bytes, int, int]] = []        # snapshot, inputs, seq it covers

    def watch(core: SoftCore) -> SoftCore:
        def take() -> None:
            if rng.random() < 0.2:
                snap[:] = [(core.snapshot(), core.processed, acc.last_applied)]
        core.on_input_done = take
        return core

    core = watch(SoftCore(softcore_config(cfg)))
    i = kills = 0
    est: list[Estimate] = []
    while i < len(events):
        stamp, kind, k = events[i]
        i += 1
        feed_input(core, data, kind, k, stamp)
        while (req := core.next_request()) is not None:
            core.on_reply(acc.handle(req))
            est = core.take_estimates() or est
            ck = acc.checkpoints.retained if acc.checkpoints is not None else []
            if snap and ck and ck[0].epoch == core.epoch and ck[0].last_applied > snap[0][2] \
                    and rng.random() < 0.15:
                kills += 1                          # both, in the same instant
                acc = accelerator()
                assert acc.last_applied > snap[0][2]
                core = watch(SoftCore.from_snapshot(snap[0][0], softcore_config(cfg)))
                i = snap[0][1]
                snap.clear()
                break
    core.flush()
    while (req := core.next_request()) is not None:
        core.on_reply(acc.handle(req))
    est = core.take_estimates() or est
    assert kills >= 2
    assert core.processed == len(events) and core.totals.resyncs == 0
    ids, xy, _ = published_map(acc)
    fm = clean.estimates.final_map
    np.testing.assert_array_equal(ids, fm.ids)
    np.testing.assert_array_equal(xy, fm.xy)
    np.testing.assert_array_equal(est[-1].mu_v, clean.estimates.poses.poses[-1])


def test_a_snapshot_older_than_the_saved_replies_is_refused_saying_why(
        world: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # The sub-case that cannot be exact: the checkpoint holds no reply to the resumed
    # soft-core's next request (here: checkpoints saving none). Its DUPLICATE reply says
    # so; the node then re-synchronises (test_reliability_escalation).
    from ekf_fpga_slam.accelerator import machine
    from ekf_fpga_slam.accelerator.checkpoint import CheckpointDir
    from ekf_fpga_slam.errors import ProtocolError
    monkeypatch.setattr(machine, 'CHECKPOINT_REPLIES', 0)
    data, given = load_inputs(world, None)
    cfg = Values(given)
    events = input_events(data)[:120]
    acc = Accelerator(accelerator_config(cfg), *initial_pose(cfg),
                      checkpoints=CheckpointDir(tmp_path))
    core = SoftCore(softcore_config(cfg))
    core.run_with(acc.handle)
    snap = core.snapshot()
    for stamp, kind, k in events:
        feed_input(core, data, kind, k, stamp)
    core.run_with(acc.handle)
    acc.checkpoint()
    last = acc.last_applied
    acc = Accelerator(accelerator_config(cfg), *initial_pose(cfg),
                      checkpoints=CheckpointDir(tmp_path))
    core = SoftCore.from_snapshot(snap, softcore_config(cfg))
    req = None
    for stamp, kind, k in events:            # delivered again, until the first request
        feed_input(core, data, kind, k, stamp)
        if (req := core.next_request()) is not None:
            break
    assert req is not None and req.seq < last
    with pytest.raises(ProtocolError, match=(
            rf'not DUPLICATE: .*; the accelerator has applied this session up to seq {last} '
            rf'and keeps no reply to request {req.seq} .*applies the inputs of seqs '
            rf'{req.seq}..{last} again')):
        core.on_reply(acc.handle(req))


@settings(max_examples=60, deadline=None)
@given(steps=st.lists(st.tuples(st.sampled_from(['append', 'trim', 'clear', 'restart',
                                                'snapshot']),
                                st.integers(1, 7)), max_size=40))
def test_the_replay_log_pickles_incrementally_and_restores_exactly(
        steps: list[tuple[str, int]]) -> None:
    """The channel pickles each log entry once and reuses it; whatever the log went through
    between two snapshots (appends, trims at its start, a clear, seqs starting again), the
    restored log is the live one, and a snapshot equals a fresh channel's pickle of the
    same state."""
    import pickle

    from ekf_fpga_slam.softcore.channel import OffloadChannel
    ch = OffloadChannel(5, 10_000)
    seq = 0
    for what, k in steps:
        if what == 'append':
            for _ in range(k):
                seq += 1
                ch._log.append((Request(seq, 5, Predict(np.full(3, 0.1 * seq), np.eye(3),
                                                        np.eye(3) * 1e-4)), Status.OK))
        elif what == 'trim':
            ch._trim(ch._log[min(k, len(ch._log)) - 1][0].seq if ch._log else 0)
        elif what == 'clear':
            ch._log.clear()
        elif what == 'restart':                 # a new session: seqs start again at 1
            ch._log.clear()
            seq = 0
        back = pickle.loads(pickle.dumps(ch))
        assert [(r.seq, r.op.mu_v.tolist(), st_) for r, st_ in back._log] == \
            [(r.seq, r.op.mu_v.tolist(), st_) for r, st_ in ch._log]
        fresh = pickle.loads(pickle.dumps(back))          # no memo: pickled from scratch
        assert pickle.dumps(fresh) == pickle.dumps(ch)


def test_a_snapshot_is_refused_with_an_input_in_progress(world: Path) -> None:
    _, given = load_inputs(world, None)
    core = SoftCore(softcore_config(Values(given)))
    assert not core.between_inputs            # the reset is in flight
    with pytest.raises(StateError, match='snapshot must be taken between inputs'):
        core.snapshot()


def test_a_session_file_that_is_torn_or_of_another_configuration_is_refused(
        world: Path, tmp_path: Path) -> None:
    _, given = load_inputs(world, None)
    cfg = softcore_config(Values(given))
    acc = Accelerator(accelerator_config(Values(given)), *initial_pose(Values(given)))
    core = SoftCore(cfg)
    core.run_with(acc.handle)
    tracker = SessionTracker(tmp_path / 'session.pkl', 0.0, 100)
    assert load_session(tracker.path, cfg) is None         # none: a clean start
    point = tracker.write(core, 0.0)
    resumed = load_session(tracker.path, cfg)
    assert resumed is not None and resumed.point == point and resumed.core.epoch == core.epoch
    assert resumed.node_state == {}
    path = (np.array([5, 7]), np.array([[0.0, 1.0, 0.5], [2.0, 3.0, -0.5]]))
    tracker.write(core, 1.0, {'path': path})               # the node's state beside the core
    resumed = load_session(tracker.path, cfg)
    assert resumed is not None
    np.testing.assert_array_equal(resumed.node_state['path'][1], path[1])
    other = softcore_config(Values({**given, 'range_std': 0.2}))
    with pytest.raises(StateError, match='same configuration'):
        load_session(tracker.path, other)
    tracker.path.write_bytes(tracker.path.read_bytes()[:40])
    with pytest.raises(StateError, match='must be a soft-core session, not unreadable'):
        load_session(tracker.path, cfg)
    tracker.remove()
    assert not tracker.path.exists()


def test_the_resume_point_accounts_for_inputs_at_its_stamp_and_refused_ones(
        tmp_path: Path, world: Path) -> None:
    _, given = load_inputs(world, None)
    core = SoftCore(softcore_config(Values(given)))
    acc = Accelerator(accelerator_config(Values(given)), *initial_pose(Values(given)))
    tracker = SessionTracker(tmp_path / 's.pkl', 0.0, 100)
    core.on_odom(10, 0.1, 0.0)
    tracker.fed('odom', 10)
    tracker.rejected(5)        # refused, stamped before: accounted for
    tracker.rejected(20)       # refused, stamped after: delivered again, refused again
    tracker.rejected(None)     # no stamp: accounted for
    core.on_frame(20, np.zeros((0, 3)))
    tracker.fed('landmarks', 20)
    core.on_odom(20, 0.1, 0.0)
    tracker.fed('odom', 20)
    core.run_with(acc.handle)
    point = tracker.write(core, 0.0)
    assert point == ResumePoint(20, (1, 1), 3 + 2)
    assert point.covers('odom', 19, 0) and point.covers('odom', 20, 0)
    assert not point.covers('odom', 20, 1) and not point.covers('landmarks', 21, 0)


def test_the_accelerator_answers_a_resumed_cores_requests_from_its_reply_cache() -> None:
    from ekf_fpga_slam.accelerator.config import AcceleratorConfig
    acc = Accelerator(AcceleratorConfig(capacity=8), np.zeros(3), np.eye(3) * 1e-3)
    F, Q = np.eye(3), np.eye(3) * 1e-4
    reqs = [Request(s, 7, Predict(np.array([0.1 * s, 0.0, 0.0]), F, Q), (), False, s)
            for s in range(1, 6)]
    replies = [acc.handle(r) for r in reqs]
    again = acc.handle(reqs[1])                         # seq 2 < last_applied 5
    assert acc.answered_resend and again is replies[1] and acc.last_applied == 5
    other = Request(2, 7, Read(), (), False, 2)         # seq 2, but another request
    assert acc.handle(other).status == Status.DUPLICATE and not acc.answered_resend


def test_a_cdr_header_stamp_is_read_from_the_raw_bytes(world: Path) -> None:
    from nav_msgs.msg import Odometry
    from rclpy.serialization import deserialize_message
    msg = next(m for m in read_raw(world, ['odom']))
    odom = deserialize_message(msg.data, Odometry)
    assert header_stamp_ns(msg.data) == odom.header.stamp.sec * 10**9 + \
        odom.header.stamp.nanosec
    assert header_stamp_ns(b'\x00\x01') is None


# -- real processes --------------------------------------------------------------------------
def _replay_with_kills(bag: Path, out: Path, kills: list[tuple[str, int]],
                       timeout_s: float = 120.0, backend: str | None = None,
                       params: Path | None = None) -> str:
    """Replay ``bag`` with its own params (or ``params``, and ``backend``); SIGKILL each
    (node, after that many checkpointed operations) in turn; return replay's stdout."""
    extra = ['--backend', backend] if backend else []
    extra += ['--params', str(params)] if params else []
    proc = subprocess.Popen([sys.executable, '-m', 'ekf_fpga_slam.cli', 'replay', str(bag),
                             '--record', str(out), '--quiet', '--timeout', '60', *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=os.environ.copy())
    todo = list(kills)
    try:
        deadline = time.monotonic() + timeout_s
        while todo and time.monotonic() < deadline and proc.poll() is None:
            node, after = todo[0]
            if newest_applied(out / 'checkpoints') >= after:
                pid = node_pid(proc.pid, node)
                if pid is not None:
                    os.kill(pid, signal.SIGKILL)
                    todo.pop(0)
            time.sleep(0.05)
        stdout, stderr = proc.communicate(timeout=timeout_s)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert not todo, f'not killed: {todo}'
    assert proc.returncode == 0, stdout + stderr[-3000:]
    return stdout


def _assert_as_undisturbed(bag: Path, out: Path, stdout: str, restarts: dict[str, int],
                           tol: float = 1e-6, **overrides: object) -> None:
    topics = bag_topics(bag)
    n_in = topics['odom'][1] + topics['landmarks'][1]
    assert f'processed {n_in};' in stdout, stdout
    assert f'restarts {restarts}' in stdout, stdout
    assert f'rewinds {restarts["softcore_node"]}' in stdout, stdout
    logs = out.with_name(out.name + '.logs')
    sc_log = (logs / 'softcore_node.log').read_text()
    assert 'the last soft-core did not shut down cleanly: resuming its session' in sc_log
    assert 'offload protocol error' not in sc_log, sc_log[-3000:]
    est = read_estimate_bag(out)
    sc = [d.values for d in est.diagnostics if d.name == 'softcore_node: health']
    assert sc and sc[-1]['resumed'] == 'true' and int(sc[-1]['processed']) == n_in
    assert int(sc[-1]['total_resyncs']) == 0 and int(sc[-1]['total_replay_mismatches']) == 0
    assert int(sc[-1]['total_map_resets']) == 0
    clean = run_pipeline(bag, **overrides)
    fm, cm = est.final_map, clean.estimates.final_map
    assert fm is not None and cm is not None
    np.testing.assert_array_equal(fm.ids, cm.ids)
    np.testing.assert_allclose(fm.xy, cm.xy, rtol=tol, atol=tol)
    np.testing.assert_allclose(est.poses.poses[-1], clean.estimates.poses.poses[-1],
                               rtol=tol, atol=tol)
    # every estimate of the undisturbed run was published (those after the resume point
    # may be published twice), and slam/path holds each once, those before the resume too
    want, n_want = np.unique(clean.estimates.poses.stamps, return_counts=True)
    got, n_got = np.unique(est.poses.stamps, return_counts=True)
    np.testing.assert_array_equal(got, want)
    assert np.all(n_got >= n_want)
    *_, last = read_bag(out, [SLAM_PATH])
    stamps = [stamp_to_ns(p.header.stamp) for p in last.msg.poses]
    np.testing.assert_array_equal(stamps, clean.estimates.poses.stamps)
    np.testing.assert_allclose([p.pose.position.x for p in last.msg.poses],
                               clean.estimates.poses.poses[:, 0], rtol=tol, atol=tol)
    assert not (out / 'session' / 'session.pkl').exists()   # removed at the clean end


@pytest.mark.ros
def test_sigkill_of_the_softcore_mid_replay_loses_nothing(ros_domain: int,
                                                          tmp_path: Path, world: Path) -> None:
    out = tmp_path / 'run'
    stdout = _replay_with_kills(world, out, [('softcore_node', 400)])
    _assert_as_undisturbed(world, out, stdout, {'softcore_node': 1, 'accelerator_node': 0})


@pytest.mark.ros
@pytest.mark.parametrize('backend', ['emulate', 'host'])
def test_sigkill_of_both_nodes_at_different_moments_loses_nothing(
        ros_domain: int, tmp_path: Path, world: Path, backend: str) -> None:
    """Both nodes killed; on the host backend its checkpoints come from a snapshot in the
    store written by a thread (the emulate backend's from a forked child)."""
    out = tmp_path / 'run'
    stdout = _replay_with_kills(world, out, [('accelerator_node', 300),
                                             ('softcore_node', 600)], backend=backend)
    # the host backend's passes stack downdates differently in process (up to 8 updates a
    # pass) and in the node (a pass at each input's end): equal to float32 rounding only
    _assert_as_undisturbed(world, out, stdout, {'softcore_node': 1, 'accelerator_node': 1},
                           tol=1e-6 if backend == 'emulate' else 1e-5, backend=backend)
    acc_log = (out.with_name(out.name + '.logs') / 'accelerator_node.log').read_text()
    assert 'restored checkpoint' in acc_log
