"""Hypothesis slots of the accelerator: Branch, Drop, addressed operations, their timing."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ekf_fpga_slam.accelerator.checkpoint import CheckpointDir
from ekf_fpga_slam.accelerator.config import AcceleratorConfig
from ekf_fpga_slam.accelerator.machine import Accelerator
from ekf_fpga_slam.accelerator.schedule import branch_schedule, read_schedule
from ekf_fpga_slam.accelerator.timing import time_schedule
from ekf_fpga_slam.errors import ConfigError, ProtocolError
from ekf_fpga_slam.models import inverse_measurement, measurement_model, motion_model
from ekf_fpga_slam.protocol import (
    Augment,
    Branch,
    Delete,
    Drop,
    Operation,
    Predict,
    Read,
    Reply,
    Request,
    Status,
    Update,
)
from ekf_fpga_slam.reference import ReferenceAccelerator
from msg_adapters import offload

MU0 = np.array([0.5, -0.3, 0.2])
S0 = np.diag([1e-3, 1e-3, 4e-4])
R = np.diag([0.01, 0.002])
BACKENDS = ['emulate', 'host']


def _cfg(backend: str, capacity: int = 6) -> AcceleratorConfig:
    return AcceleratorConfig(capacity=capacity, backend=backend)


def _predict(mu_v: np.ndarray, v: float = 0.3, w: float = 0.1) -> Predict:
    mm = motion_model(mu_v, v, w, 0.1, 0.05, 0.02)
    return Predict(mm.mu_v, mm.F, mm.Q)


def _augment(mu_v: np.ndarray, xy: tuple[float, float], lid: int) -> Augment:
    z = measurement_model(mu_v, np.asarray(xy, float)).z
    inv = inverse_measurement(mu_v, z)
    return Augment(lid, inv.landmark, inv.Gv, inv.Gz, R)


def _update(mu_v: np.ndarray, mean: np.ndarray, i: int, nu: float) -> Update:
    mm = measurement_model(mu_v, mean[3 + 2 * i:5 + 2 * i])
    return Update(i, np.array([nu, -0.5 * nu]), mm.Hv, mm.Hf, R)


def _state(acc: Accelerator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = acc.n_features
    return acc.mean(), acc.covariance(), acc.ids[:n].copy()


class _Stream:
    """Requests of one soft-core epoch to one accelerator."""

    def __init__(self, acc: Accelerator | ReferenceAccelerator, epoch: int = 7) -> None:
        self.acc, self.epoch, self.seq = acc, epoch, 0

    def send(self, op: Operation, h: int = 0, read: tuple[int, ...] = ()) -> Reply:
        self.seq += 1
        return self.acc.handle(Request(self.seq, self.epoch, op, read, hypothesis=h))


def _op_for(acc: Accelerator, h: int, kind: int, x: float) -> Operation:
    acc.select(h)
    mu_v = acc.pose()[0]
    n = acc.n_features
    if kind == 0 or (kind >= 2 and n == 0):
        return _predict(mu_v, 0.2 + x, 0.3 * x)
    if kind == 1:
        if n >= acc.config.capacity:
            return Read()
        return _augment(mu_v, (2.0 + 3 * x, -1.0 + 2 * x), 100 + n)
    if kind == 2:
        return _update(mu_v, acc.mean(), int(x * 97) % n, 0.02 * (x - 0.5))
    return Delete(int(x * 89) % n)


# -- functional: every slot is an independently run single-hypothesis accelerator ----------
actions = st.lists(st.tuples(st.integers(0, 5), st.integers(0, 3), st.integers(0, 3),
                             st.floats(0.0, 1.0)), min_size=4, max_size=24)


@pytest.mark.parametrize('backend', BACKENDS)
@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seq=actions)
def test_random_branch_drop_keeps_every_slot_an_independent_run(
        backend: str, seq: list[tuple[int, int, int, float]]) -> None:
    k = 4
    acc = Accelerator(_cfg(backend), MU0, S0, accel_epoch=1, max_hypotheses=k)
    stream = _Stream(acc)
    history: dict[int, list[Operation]] = {0: []}
    for action, a, b, x in seq:
        if action == 4 and a in history and b != a:            # Branch(a, b)
            reply = stream.send(Branch(a, b))
            assert reply.ok, reply.error
            history[b] = list(history[a])
        elif action == 5 and b != 0 and b in history:          # Drop(b), addressed to 0
            assert stream.send(Drop(b)).ok
            del history[b]
        else:
            h = sorted(history)[a % len(history)]
            op = _op_for(acc, h, action % 4, x)
            reply = stream.send(op, h)
            assert reply.hypothesis == h
            if reply.ok:
                history[h].append(op)
    assert acc.live_hypotheses == tuple(sorted(history))
    for h, ops in history.items():
        single = Accelerator(_cfg(backend), MU0, S0, accel_epoch=2)
        for op in ops:
            single.apply(op)
        acc.select(h)
        for got, want in zip(_state(acc), _state(single), strict=True):
            np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize('backend', BACKENDS)
def test_slots_follow_the_reference(backend: str) -> None:
    acc = Accelerator(_cfg(backend), MU0, S0, accel_epoch=1, max_hypotheses=3)
    ref = ReferenceAccelerator(MU0, S0, max_hypotheses=3)
    sa, sr = _Stream(acc), _Stream(ref)

    def both(op: Operation, h: int = 0) -> None:
        ra, rr = sa.send(op, h, (0,) if acc.n_features else ()), sr.send(op, h)
        assert ra.ok and rr.ok and ra.hypothesis == rr.hypothesis == h
        np.testing.assert_allclose(ra.mu_v, rr.mu_v, atol=1e-5)

    for i, xy in enumerate([(2.0, 1.0), (-1.0, 3.0), (0.5, -2.0)]):
        both(_augment(acc.pose()[0], xy, i))
    both(Branch(0, 2))
    both(Branch(2, 1), 2)
    acc.select(1)
    both(_update(acc.pose()[0], acc.mean(), 1, 0.05), 1)
    acc.select(2)
    both(_predict(acc.pose()[0]), 2)
    both(Drop(1), 2)
    both(_update(acc.pose()[0], acc.mean(), 0, -0.03), 2)
    for h in (0, 2):
        acc.select(h)
        e = ref.slots[h]
        assert e is not None
        np.testing.assert_allclose(acc.mean(), e.mu, atol=1e-5)
        np.testing.assert_allclose(acc.covariance(), e.Sigma, atol=1e-6)
        assert list(acc.ids[:acc.n_features]) == list(e.ids)
    assert acc.live_hypotheses == (0, 2) and ref.slots[1] is None


@pytest.mark.parametrize('backend', BACKENDS)
def test_single_hypothesis_stream_is_unchanged_with_k_slots(backend: str) -> None:
    one = Accelerator(_cfg(backend), MU0, S0, accel_epoch=1)
    many = Accelerator(_cfg(backend), MU0, S0, accel_epoch=1, max_hypotheses=8)
    s1, s8 = _Stream(one), _Stream(many)
    for k in range(4):
        op = _augment(one.pose()[0], (1.0 + k, 2.0 - k), k) if k % 2 == 0 else \
            _predict(one.pose()[0])
        r1, r8 = s1.send(op, read=(0,)), s8.send(op, read=(0,))
        m1, m8 = offload.reply_to_msg(r1), offload.reply_to_msg(r8)
        assert [d.label for d in m1.layout.dim] == [d.label for d in m8.layout.dim]
        assert bytes(m1.data) == bytes(m8.data)
    for got, want in zip(_state(many), _state(one), strict=True):
        np.testing.assert_array_equal(got, want)


# -- errors ----------------------------------------------------------------------------------
def test_errors_are_typed_and_named() -> None:
    acc = Accelerator(_cfg('emulate'), MU0, S0, accel_epoch=1, max_hypotheses=3)
    s = _Stream(acc)
    before = _state(acc)
    r = s.send(Read(), 5)
    assert r.status == Status.REJECTED
    assert r.error == 'hypothesis index must be < 3, not 5'
    assert s.send(Read(), 2).error == 'hypothesis 2 must be live (branched into), not free'
    assert s.send(Branch(1, 2)).error == \
        'src hypothesis 1 must be live (branched into), not free'
    assert s.send(Branch(0, 3)).error == 'dst hypothesis index must be < 3, not 3'
    assert s.send(Branch(0, 1)).ok
    assert s.send(Drop(1), 1).error == \
        'the request must address a hypothesis other than the one it drops, not 1'
    assert s.send(Drop(2)).error == \
        'dropped hypothesis 2 must be live (branched into), not free'
    for got, want in zip(_state(acc), before, strict=True):
        np.testing.assert_array_equal(got, want)
    with pytest.raises(ProtocolError, match='slot must be >= 1, not 0'):
        Drop(0)
    with pytest.raises(ProtocolError, match='dst must differ from src 1, not 1'):
        Branch(1, 1)
    with pytest.raises(ProtocolError, match='hypothesis must be >= 0, not -1'):
        Request(1, 1, Read(), hypothesis=-1)
    with pytest.raises(ConfigError, match=r'max_hypotheses must be an integer >= 1 '
                                          r"\(1 with mapping 'local'\), not 0"):
        Accelerator(_cfg('emulate'), MU0, S0, max_hypotheses=0)
    with pytest.raises(ConfigError, match='max_hypotheses must be an integer'):
        Accelerator(AcceleratorConfig(capacity=6, mapping='local', local_capacity=4),
                    MU0, S0, max_hypotheses=2)
    ref = ReferenceAccelerator(MU0, S0, max_hypotheses=3)
    assert _Stream(ref).send(Read(), 5).error == 'hypothesis index must be < 3, not 5'


# -- timing ----------------------------------------------------------------------------------
@pytest.mark.parametrize('backend', BACKENDS)
def test_branch_is_timed_as_the_block_copy(backend: str) -> None:
    cfg = _cfg(backend)
    acc = Accelerator(cfg, MU0, S0, accel_epoch=1, max_hypotheses=2)
    s = _Stream(acc)
    for i in range(3):
        assert s.send(_augment(acc.pose()[0], (1.0 + i, -2.0 + i), i)).ok
    m = acc.store.dim
    reads0 = acc.store.reads.copy()
    reply = s.send(Branch(0, 1))
    assert reply.ok
    sched = branch_schedule(m)
    rep = time_schedule(sched, cfg)
    readback = time_schedule(read_schedule(m, (), False), cfg)
    assert reply.cycles == rep.cycles + readback.cycles and rep.cycles > 0
    words = m * m + m                                 # Σ and μ, read once and written once
    assert rep.read_bytes == rep.write_bytes == words * cfg.word_bytes
    assert sum(b.read_bytes for b in rep.bank_bytes) == rep.read_bytes
    assert max(b.read_bytes for b in rep.bank_bytes) < rep.read_bytes   # spread over banks
    assert rep.total_flops == 0 and rep.kind == 'branch'
    src_read = acc.store.reads - reads0
    assert int(src_read.sum()) * cfg.word_bytes == rep.read_bytes + readback.read_bytes
    acc.select(1)
    assert int(acc.store.writes.sum()) * cfg.word_bytes == rep.write_bytes
    drop = s.send(Drop(1))
    assert drop.ok and drop.cycles == readback.cycles


# -- checkpoints and the reply cache ---------------------------------------------------------
@pytest.mark.parametrize('backend', BACKENDS)
def test_checkpoint_restores_slot_zero_and_frees_the_others(backend: str,
                                                            tmp_path: Path) -> None:
    cfg = _cfg(backend)
    a = Accelerator(cfg, MU0, S0, accel_epoch=1, max_hypotheses=3,
                    checkpoints=CheckpointDir(tmp_path))
    s = _Stream(a)
    for i in range(2):
        assert s.send(_augment(a.pose()[0], (1.0 + i, 2.0), i)).ok
    assert s.send(Branch(0, 2)).ok
    a.select(2)
    last = s.send(_update(a.pose()[0], a.mean(), 1, 0.04), 2)
    assert last.ok
    a.checkpoint()
    assert a.active_hypothesis == 2                   # the checkpoint did not move it
    a.select(0)
    want = _state(a)
    b = Accelerator(cfg, MU0, S0, accel_epoch=2, max_hypotheses=3,
                    checkpoints=CheckpointDir(tmp_path))
    assert b.restored is not None and b.live_hypotheses == (0,)
    for got, exp in zip(_state(b), want, strict=True):
        np.testing.assert_array_equal(got, exp)
    # the last request is answered again from the saved reply, its hypothesis included
    again = b.handle(Request(s.seq, s.epoch, _update(a.pose()[0], a.mean(), 1, 0.0), (), False,
                             0, 2))
    assert again.status == Status.DUPLICATE            # not the same request: not its reply
    resend = Request(s.seq, s.epoch, Read(), hypothesis=2)
    assert b.handle(resend).status == Status.DUPLICATE
    nxt = b.handle(Request(s.seq + 1, s.epoch, Read(), hypothesis=2))
    assert nxt.status == Status.REJECTED and 'must be live' in nxt.error


def test_resend_of_an_addressed_request_gets_its_reply() -> None:
    acc = Accelerator(_cfg('emulate'), MU0, S0, accel_epoch=1, max_hypotheses=2)
    s = _Stream(acc)
    assert s.send(Branch(0, 1)).ok
    req = Request(s.seq + 1, s.epoch, _predict(MU0), hypothesis=1)
    first = acc.handle(req)
    s.seq += 1
    assert first.ok and first.hypothesis == 1
    assert acc.handle(req) is first and acc.answered_resend
    other = Request(req.seq, req.epoch, req.op, hypothesis=0)
    assert acc.handle(other).status == Status.DUPLICATE


def test_service_reset_frees_every_other_slot() -> None:
    acc = Accelerator(_cfg('emulate'), MU0, S0, accel_epoch=1, max_hypotheses=3)
    s = _Stream(acc)
    assert s.send(_augment(MU0, (1.0, 1.0), 0)).ok
    assert s.send(Branch(0, 1)).ok and s.send(Branch(0, 2), 1).ok
    acc.select(2)
    acc.service_reset()
    assert acc.live_hypotheses == (0,) and acc.active_hypothesis == 0
    assert acc.n_features == 0


# -- the encoding ----------------------------------------------------------------------------
@pytest.mark.parametrize('op', [Branch(0, 3), Branch(5, 1), Drop(2), Read()])
@pytest.mark.parametrize('h', [0, 3])
def test_branch_and_drop_round_trip(op: Operation, h: int) -> None:
    req = Request(seq=4, epoch=2, op=op, read=(1,), marginals=False, stamp_ns=12, hypothesis=h)
    msg = offload.request_to_msg(req)
    labels = [d.label for d in msg.layout.dim]
    assert ('hypothesis' in labels) == (h != 0)
    back = offload.msg_to_request(msg)
    assert back == req or (type(back.op) is type(req.op) and back.hypothesis == h)
    assert (back.seq, back.epoch, back.read, back.stamp_ns, back.hypothesis) == \
        (4, 2, (1,), 12, h)
    for name in ('src', 'dst', 'slot'):
        assert getattr(back.op, name, None) == getattr(op, name, None)


def test_hypothesis_zero_is_encoded_as_before() -> None:
    req = Request(3, 9, Delete(2), (1, 2), True, 55)
    msg = offload.request_to_msg(req)
    assert [d.label for d in msg.layout.dim] == [*offload.REQUEST_FIELDS, 'index']
    reply = Reply(3, 9, 1, Status.OK, n_features=2)
    assert [d.label for d in offload.reply_to_msg(reply).layout.dim] == \
        list(offload.REPLY_FIELDS)
    rep2 = Reply(3, 9, 1, Status.OK, n_features=2, hypothesis=4)
    back = offload.msg_to_reply(offload.reply_to_msg(rep2))
    assert back.hypothesis == 4 and offload.msg_to_reply(offload.reply_to_msg(reply)
                                                         ).hypothesis == 0


def test_background_checkpoints_hold_slot_zero_while_others_work(tmp_path: Path) -> None:
    cfg = _cfg('host', capacity=12)
    a = Accelerator(cfg, MU0, S0, accel_epoch=1, max_hypotheses=3,
                    checkpoints=CheckpointDir(tmp_path), checkpoint_every_ops=4,
                    checkpoint_in_background=True)
    s = _Stream(a)
    for i in range(4):
        assert s.send(_augment(a.pose()[0], (1.0 + i, 2.0 - i), i)).ok
    a.select(0)
    at_start = _state(a)
    a.background_checkpoint()                       # slot 0's snapshot starts
    assert a.checkpoint_in_progress or list(tmp_path.glob('*.ekfckpt'))
    assert s.send(Branch(0, 1)).ok
    a.select(1)
    assert s.send(_update(a.pose()[0], a.mean(), 2, 0.05), 1).ok   # slot 1 works meanwhile
    while a.checkpoint_in_progress:
        a.background_checkpoint()
    assert a.active_hypothesis == 1
    b = Accelerator(cfg, MU0, S0, accel_epoch=2, max_hypotheses=3,
                    checkpoints=CheckpointDir(tmp_path))
    assert b.restored is not None and b.last_applied == 4 and b.live_hypotheses == (0,)
    for got, want in zip(_state(b), at_start, strict=True):
        np.testing.assert_array_equal(got, want)
    # a Branch into slot 0 after a background checkpoint started: the next holds the copy
    for _ in range(4):
        assert s.send(_predict(MU0), 1).ok
    a.background_checkpoint()
    assert s.send(Branch(1, 0), 1).ok
    while a.checkpoint_in_progress:
        a.background_checkpoint()
    a.select(0)
    now = _state(a)
    a.checkpoint()
    c = Accelerator(cfg, MU0, S0, accel_epoch=3, max_hypotheses=3,
                    checkpoints=CheckpointDir(tmp_path))
    for got, want in zip(_state(c), now, strict=True):
        np.testing.assert_array_equal(got, want)
