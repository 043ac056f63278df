"""Replay's pure parts: pacing, raw reading and recording, process supervision."""
from __future__ import annotations

import sys
from pathlib import Path

import pytest

from ekf_fpga_slam.bags.playback import LosslessGate, RealTimeClock
from ekf_fpga_slam.bags.raw import RawRecorder, read_raw
from ekf_fpga_slam.errors import BagError, ConfigError
from ekf_fpga_slam.nodes.supervisor import ProcessSupervisor


def test_gate_pipelines_one_topic_up_to_the_window():
    gate = LosslessGate(window=3)
    for _ in range(3):
        assert gate.may_send('odom', processed=0)
        gate.mark_sent('odom')
    assert not gate.may_send('odom', processed=0)
    assert gate.may_send('odom', processed=1)


def test_gate_window_spans_topics():
    gate = LosslessGate(window=2)
    gate.mark_sent('odom')
    gate.mark_sent('landmarks')
    assert not gate.may_send('odom', processed=0)
    assert gate.may_send('landmarks', processed=1)


def test_gate_rejects_empty_window():
    with pytest.raises(ConfigError, match=r'window must be >= 1, not 0'):
        LosslessGate(window=0)


def test_real_time_clock_scales_bag_time():
    clock = RealTimeClock(rate=2.0, bag_start_ns=10_000_000_000, wall_start_s=100.0)
    assert clock.due_s(12_000_000_000) == pytest.approx(101.0)
    with pytest.raises(ConfigError, match=r'rate must be > 0, not 0\.0'):
        RealTimeClock(rate=0.0, bag_start_ns=0, wall_start_s=0.0)


def _uint64(value: int) -> bytes:
    from ekf_fpga_slam.bags.storage import typestore
    ts = typestore()
    msg = ts.types['std_msgs/msg/UInt64'](data=value)
    return bytes(ts.serialize_cdr(msg, 'std_msgs/msg/UInt64'))


def test_recorded_bytes_read_back_in_order(tmp_path: Path):
    out = tmp_path / 'rec'
    with RawRecorder(out) as rec:
        rec.add_topic('a', 'std_msgs/msg/UInt64')
        rec.add_topic('b', 'std_msgs/msg/UInt64')
        for k in range(5):
            rec.write('a' if k % 2 else 'b', 1_000 + k, _uint64(k))
    assert (out / 'metadata.yaml').is_file()
    got = list(read_raw(out, ['a', 'b']))
    assert [m.data for m in got] == [_uint64(k) for k in range(5)]
    assert [m.topic for m in got] == ['b', 'a', 'b', 'a', 'b']
    assert got[0].msgtype == 'std_msgs/msg/UInt64'
    mcap = next(out.glob('*.mcap'))
    assert [m.data for m in read_raw(mcap, ['a'])] == [_uint64(1), _uint64(3)]


def test_recorder_refuses_existing_output_and_undeclared_topics(tmp_path: Path):
    with pytest.raises(BagError, match='output bag must not exist yet'):
        RawRecorder(tmp_path)
    with RawRecorder(tmp_path / 'x') as rec, pytest.raises(
            BagError, match=r"topic must be declared with add_topic first, not 'nope'"):
        rec.write('nope', 0, b'')


def test_read_raw_names_what_is_missing(tmp_path: Path):
    with pytest.raises(BagError, match='does not exist'):
        list(read_raw(tmp_path / 'none', ['odom']))
    (tmp_path / 'f.txt').write_text('x')
    with pytest.raises(BagError, match=r"bag file must end in \.mcap, not '\.txt'"):
        list(read_raw(tmp_path / 'f.txt', ['odom']))
    out = tmp_path / 'rec'
    with RawRecorder(out) as rec:
        rec.add_topic('a', 'std_msgs/msg/UInt64')
        rec.write('a', 1, _uint64(1))
    with pytest.raises(BagError, match=r"must hold at least one of \['odom'\], it has \['a'\]"):
        list(read_raw(out, ['odom']))


def test_supervisor_respawns_a_dead_child_and_gives_up_after_the_limit(tmp_path: Path):
    sup = ProcessSupervisor(tmp_path / 'logs', env={}, max_restarts=2, respawn_delay_s=0.0)
    sup.add('quick', [sys.executable, '-c', 'print("hello")'])
    sup.start()
    restarts = 0
    with pytest.raises(RuntimeError, match=r'quick exited with status 0 \(2 restarts within '
                       r'60 s, at most 2 allowed: a crash loop; 2 restarts in all\)'):
        for _ in range(1000):
            restarts += len(sup.poll())
            import time
            time.sleep(0.01)
    assert restarts == 2
    assert 'hello' in sup.log_tail('quick')
    sup.stop()


def test_supervisor_restarts_a_child_that_dies_less_often_than_the_crash_loop_window(
        tmp_path: Path):
    """Deaths further apart than the window are restarted whatever their number; a child
    that may not respawn is given up at once."""
    import time
    sup = ProcessSupervisor(tmp_path / 'logs', env={}, max_restarts=2, respawn_delay_s=0.0,
                            restart_window_s=0.2)
    sup.add('quick', [sys.executable, '-c', 'print("hello")'])
    sup.add('once', [sys.executable, '-c', 'import time; time.sleep(3)'], respawn=False)
    sup.start()
    restarts = 0
    while restarts < 6:
        got = sup.poll()
        restarts += len(got)
        if got:
            time.sleep(0.25)        # further apart than the window
        time.sleep(0.01)
    assert sup.children['quick'].restarts == 6
    with pytest.raises(RuntimeError, match=r'once exited with status -9 \(it does not '
                                           r'respawn; 0 restarts in all\)'):
        proc = sup.children['once'].proc
        assert proc is not None
        proc.kill()
        proc.wait()
        sup.poll()
    sup.stop()


def test_supervisor_stops_children_with_sigint(tmp_path: Path):
    sup = ProcessSupervisor(tmp_path / 'logs', env={})
    code = ('import signal, sys, time\n'
            'signal.signal(signal.SIGINT, lambda *a: (print("bye", flush=True), sys.exit(0)))\n'
            'print("up", flush=True)\n'
            'time.sleep(60)\n')
    sup.add('sleeper', [sys.executable, '-c', code])
    sup.start()
    import time
    for _ in range(200):
        if 'up' in sup.log_tail('sleeper'):
            break
        time.sleep(0.02)
    sup.stop(timeout_s=5.0)
    assert 'bye' in sup.log_tail('sleeper')
    assert sup.children['sleeper'].proc is not None
    assert sup.children['sleeper'].proc.returncode == 0


def test_the_replay_records_until_the_estimates_stop_coming(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """After the last input, the recorder keeps taking poses while they come (a player
    that lags behind the soft-core), and stops once none came for RECORD_QUIET_S."""
    import time
    from types import SimpleNamespace

    from ekf_fpga_slam.nodes import replay
    monkeypatch.setattr(replay, 'RECORD_QUIET_S', 0.2)
    rec = SimpleNamespace(counts={'slam/pose': 0})
    arrivals = [0.05 * i for i in range(1, 30)]      # poses for 1.45 s, 0.05 s apart
    t0 = time.monotonic()

    def spin_once(timeout_sec: float) -> None:
        time.sleep(0.01)
        rec.counts['slam/pose'] = sum(1 for a in arrivals if time.monotonic() - t0 >= a)

    replay._drain(SimpleNamespace(spin_once=spin_once), rec)  # type: ignore[arg-type]
    assert rec.counts['slam/pose'] == len(arrivals)
    assert time.monotonic() - t0 < arrivals[-1] + 0.2 + 0.3
