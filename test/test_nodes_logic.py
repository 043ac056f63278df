"""The nodes' pure parts: the stamp merge of the inputs and the accelerator's offload server."""
from __future__ import annotations

import array

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from ekf_fpga_slam.accelerator.config import AcceleratorConfig
from ekf_fpga_slam.accelerator.machine import Accelerator
from ekf_fpga_slam.accelerator.server import OffloadServer
from ekf_fpga_slam.errors import ConfigError
from ekf_fpga_slam.models import inverse_measurement, motion_model
from ekf_fpga_slam.nodes.merge import StampMerger
from ekf_fpga_slam.protocol import Augment, Predict, Read, Request, Reset, Status
from msg_adapters.offload import msg_to_reply, request_to_msg


# -- StampMerger ---------------------------------------------------------------------------
def test_merge_waits_for_the_other_stream() -> None:
    m: StampMerger[str] = StampMerger(('odom', 'landmarks'), timeout_s=1.0)
    m.push('landmarks', 250, 'f1', 0.0)
    assert m.pop_ready(0.0) == []                 # odom might still bring something earlier
    m.push('odom', 100, 'o1', 0.0)
    assert m.pop_ready(0.0) == [('odom', 100, 'o1')]
    m.push('odom', 300, 'o2', 0.0)
    assert m.pop_ready(0.0) == [('landmarks', 250, 'f1')]
    assert m.pop_ready(0.5) == []                 # o2 waits for landmarks' watermark
    assert m.pop_ready(1.0) == [('odom', 300, 'o2')]
    assert m.released_by_timeout == 1


def test_merger_waits_while_the_other_stream_is_catching_up() -> None:
    # a frame overtook an odometry backlog that is still being delivered one by one
    m: StampMerger[str] = StampMerger(('odom', 'landmarks'), timeout_s=0.1)
    m.push('landmarks', 1000, 'f', 0.0)
    out = []
    for k in range(10):                       # one odom every 0.05 s, all before the frame
        t = 0.05 * (k + 1)
        m.push('odom', 100 * k, f'o{k}', t)
        out += m.pop_ready(t)
    assert [x[2] for x in out] == [f'o{k}' for k in range(10)]   # the frame still waits
    assert m.pop_ready(0.55) == []            # odom delivered 0.05 s ago: still catching up
    assert m.pop_ready(0.61) == [('landmarks', 1000, 'f')]       # silent for 0.1 s
    assert m.released_by_timeout == 1


def test_merge_ties_keep_arrival_order_and_flush() -> None:
    m: StampMerger[int] = StampMerger(('a', 'b'), timeout_s=1.0)
    m.push('b', 5, 1, 0.0)
    m.push('a', 5, 2, 0.0)
    m.push('a', 9, 3, 0.0)
    assert m.pop_ready(0.0) == [('b', 5, 1), ('a', 5, 2)]
    assert m.flush() == [('a', 9, 3)] and len(m) == 0


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(0, 50), max_size=30), st.lists(st.integers(0, 50), max_size=30),
       st.randoms(use_true_random=False))
def test_merge_outputs_stamp_order_for_any_interleaving(a, b, rnd) -> None:
    sa, sb = sorted(a), sorted(b)
    arrivals = [('a', t) for t in sa] + [('b', t) for t in sb]
    # Any interleaving that keeps each stream's own order.
    ia, ib, order = 0, 0, []
    while ia < len(sa) or ib < len(sb):
        if ib >= len(sb) or (ia < len(sa) and rnd.random() < 0.5):
            order.append(('a', sa[ia]))
            ia += 1
        else:
            order.append(('b', sb[ib]))
            ib += 1
    m: StampMerger[None] = StampMerger(('a', 'b'), timeout_s=10.0)
    out = []
    for name, t in order:
        m.push(name, t, None, 0.0)
        out += m.pop_ready(0.0)
    out += m.flush()
    assert [t for _, t, _ in out] == sorted(sa + sb)
    assert sorted((n, t) for n, t, _ in out) == sorted(arrivals)


def test_merge_refuses_bad_configuration() -> None:
    with pytest.raises(ConfigError, match=r'timeout_s must be > 0, not 0'):
        StampMerger(('a',), 0)
    m: StampMerger[None] = StampMerger(('a',), 1.0)
    with pytest.raises(ConfigError, match=r"stream must be one of \['a'\], not 'z'"):
        m.push('z', 0, None, 0.0)


# -- OffloadServer -------------------------------------------------------------------------
def _server() -> OffloadServer:
    accel = Accelerator(AcceleratorConfig(capacity=10), np.zeros(3), np.eye(3) * 1e-4)
    return OffloadServer(accel, rate_hz=14.0)


def _req(seq: int, op, stamp: int = 0, read=(), marginals=False) -> Float64MultiArray:
    return request_to_msg(Request(seq=seq, epoch=7, op=op, read=read, marginals=marginals,
                                  stamp_ns=stamp))


def _augment() -> Augment:
    inv = inverse_measurement(np.zeros(3), np.array([2.0, 0.3]))
    return Augment(5, inv.landmark, inv.Gv, inv.Gz, np.diag([0.01, 0.001]))


def _predict() -> Predict:
    m = motion_model(np.zeros(3), 1.0, 0.1, 0.1, 0.05, 0.02)
    return Predict(m.mu_v, m.F, m.Q)


def test_server_applies_in_sequence_and_resends_the_original_reply() -> None:
    srv = _server()
    r1 = msg_to_reply(srv.handle_msg(_req(1, Reset(np.zeros(3), np.eye(3) * 1e-4))))
    r2 = msg_to_reply(srv.handle_msg(_req(2, _augment(), 5, read=(0,), marginals=True)))
    assert r1.ok and r2.ok and r2.new_index == 0 and r2.read == (0,)
    # A resend of seq 2 (its reply was lost): not applied again, the original reply returns.
    again = msg_to_reply(srv.handle_msg(_req(2, _augment(), 5, read=(0,), marginals=True)))
    assert again.status == Status.OK and again.read == (0,) and again.n_features == 1
    np.testing.assert_array_equal(again.Sigma_ff, r2.Sigma_ff)
    assert srv.accelerator.n_features == 1
    assert srv.stats.duplicates == 1 and srv.stats.resent_replies == 1
    # An older duplicate is answered DUPLICATE; a gap OUT_OF_ORDER; neither is applied.
    assert msg_to_reply(srv.handle_msg(_req(1, Read()))).status == Status.DUPLICATE
    gap = msg_to_reply(srv.handle_msg(_req(9, _predict(), 6)))
    assert gap.status == Status.OUT_OF_ORDER and srv.stats.out_of_order == 1
    assert srv.accelerator.last_applied == 2


def test_server_rejects_malformed_and_leaves_state() -> None:
    srv = _server()
    srv.handle_msg(_req(1, Reset(np.zeros(3), np.eye(3) * 1e-4)))
    srv.handle_msg(_req(2, _augment(), 5))
    before = srv.accelerator.covariance()
    msg = _req(3, _predict(), 6)
    data = list(msg.data)
    data[-2] = float('inf')       # last element of Q (Qf follows it)
    msg.data = array.array('d', data)
    rep = msg_to_reply(srv.handle_msg(msg))
    assert rep.status == Status.REJECTED and rep.seq == 3 and rep.epoch == 7
    assert "'Q' must be finite" in rep.error and srv.stats.malformed == 1
    junk = Float64MultiArray()
    junk.layout.dim = [MultiArrayDimension(label='x', size=1, stride=1)]
    junk.data = array.array('d', [1.0])
    assert srv.handle_msg(junk) is None and srv.stats.unanswerable == 1
    np.testing.assert_array_equal(srv.accelerator.covariance(), before)
    assert srv.accelerator.last_applied == 2
    # Index beyond the capacity is refused by the adapter with the field named.
    bad = msg_to_reply(srv.handle_msg(_req(3, Read(), 6, read=(10,))))
    assert bad.status == Status.REJECTED and "'read' must hold indices < 10" in bad.error


def test_server_accounts_one_iteration_per_input() -> None:
    srv = _server()
    srv.handle_msg(_req(1, Reset(np.zeros(3), np.eye(3) * 1e-4)))
    srv.handle_msg(_req(2, _augment(), 5))
    srv.handle_msg(_req(3, _predict(), 6))
    srv.handle_msg(_req(4, Read(), 6, read=(0,), marginals=True))
    done = srv.take_finished()
    assert [it.stamp_ns for it in done] == [0, 5]
    it = srv.close_iteration()
    assert it is not None and it.stamp_ns == 6 and dict(it.ops) == {'predict': 1, 'read': 1}
    v = it.values(14.0)
    assert v['emulated_cycles'] == it.cycles > 0
    assert v['realtime_margin_s'] == pytest.approx(1 / 14.0 - it.emulated_s)
    assert int(v['flops_eq3']) > 0 and int(v['flops_eq4']) > 0
    assert v['flops_total'] == sum(it.flops.values())
    assert sum(int(v[f'bank{b}_read_bytes']) for b in range(4)) > 0


def test_host_time_includes_the_covariance_pass_after_handle() -> None:
    import time
    acc = Accelerator(AcceleratorConfig(backend='host', capacity=10), np.zeros(3),
                      np.eye(3) * 1e-4)
    srv = OffloadServer(acc, 14.0)
    srv.handle(Request(1, 1, Reset(np.zeros(3), np.eye(3) * 1e-4), stamp_ns=5))
    host = acc.backend.host                          # type: ignore[attr-defined]
    host._inflight = lambda: time.sleep(0.2)         # a pass still running after handle
    srv.handle(Request(2, 1, Read(), stamp_ns=9))     # the next iteration starts
    srv.close_iteration()
    first, second = srv.take_finished()
    assert first.host_s >= 0.2 > second.host_s
    assert host._inflight is None
    merger = StampMerger(('a', 'b'), 1.0)
    merger.push('a', 7, 'x', 0.0)
    merger.push('a', 3, 'y', 0.0)
    assert merger.pop_oldest() == ('a', 3, 'y') and len(merger) == 1
    assert merger.pop_ready(0.5) == [] and merger.pop_oldest() == ('a', 7, 'x')
    assert merger.pop_oldest() is None
