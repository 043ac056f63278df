"""Checkpoints: atomic files, corruption and truncation refused, fallback, exact restore."""
from __future__ import annotations

import json
import struct
import zlib
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from ekf_fpga_slam.accelerator.checkpoint import (
    MAGIC,
    CheckpointDir,
    SequenceState,
    list_checkpoints,
    load_checkpoint,
    read_header,
    reply_to_json,
    verify_checkpoint,
    write_checkpoint,
)
from ekf_fpga_slam.accelerator.config import AcceleratorConfig
from ekf_fpga_slam.accelerator.host import HostBackend, HostStore
from ekf_fpga_slam.accelerator.host_kernels import MAX_RANK
from ekf_fpga_slam.accelerator.machine import Accelerator
from ekf_fpga_slam.accelerator.store import BankedStore
from ekf_fpga_slam.errors import CheckpointError, StateError
from ekf_fpga_slam.protocol import (
    Augment,
    Delete,
    Predict,
    Read,
    Reply,
    Request,
    Status,
    Update,
)

CFG = AcceleratorConfig(capacity=10)
MU0 = np.array([0.5, -0.3, 0.2])
S0 = np.diag([1e-4, 1e-4, 1e-5])
R = np.diag([0.01, 0.0004])


def _ops() -> list:
    ops: list = []
    for k, xy in enumerate([(2.0, 1.0), (-1.0, 3.0), (0.5, -2.0)]):
        ops.append(Augment(10 + k, xy, np.array([[1, 0, -0.5], [0, 1, 0.8]]),
                           np.array([[0.9, -0.4], [0.4, 0.9]]), R))
    F = np.array([[1, 0, -0.01], [0, 1, 0.02], [0, 0, 1]])
    for k in range(6):
        ops.append(Predict(MU0 + 0.01 * k, F, np.diag([1e-4, 1e-4, 1e-5])))
        ops.append(Update(k % 3, [0.01, -0.002], np.array([[-0.8, -0.5, 0], [0.2, -0.3, -1]]),
                          np.array([[0.8, 0.5], [-0.2, 0.3]]), R))
    return ops


def _drive(acc: Accelerator, ops: list, epoch: int = 7, start: int = 1) -> list:
    return [acc.handle(Request(start + i, epoch, op, read=(0,) if i > 3 else ()))
            for i, op in enumerate(ops)]


def test_checkpoint_restores_bit_identically_and_answers_the_last_resend(tmp_path: Path
                                                                        ) -> None:
    ops = _ops()
    a = Accelerator(CFG, MU0, S0, accel_epoch=1, checkpoints=CheckpointDir(tmp_path),
                    checkpoint_every_ops=4)
    replies = _drive(a, ops)
    assert all(r.ok for r in replies)
    info = a.checkpoint()
    assert info is not None and info.last_applied == len(ops) and info.epoch == 7
    b = Accelerator(CFG, MU0, S0, accel_epoch=2, checkpoints=CheckpointDir(tmp_path))
    assert b.restored is not None and b.restored.serial == info.serial
    np.testing.assert_array_equal(b.mean(), a.mean())
    np.testing.assert_array_equal(b.covariance(), a.covariance())
    assert b.ids.tolist() == a.ids.tolist() and b.last_applied == len(ops) and b.epoch == 7
    # the resend of the last request gets its reply, read blocks included
    last = Request(len(ops), 7, ops[-1], read=(0,))
    again = b.handle(last)
    assert b.answered_resend and again.ok and again.read == (0,)
    np.testing.assert_array_equal(again.mu_f, replies[-1].mu_f)
    # the next request goes on in sequence; the checkpoint_seq lets the soft-core trim
    nxt = b.handle(Request(len(ops) + 1, 7, Read()))
    assert nxt.ok and nxt.accel_epoch == 2 and nxt.checkpoint_seq >= 4
    # retention: only the newest 3 files are kept
    assert len(list_checkpoints(tmp_path)) == 3


def test_a_restored_accelerator_answers_older_resends_from_the_saved_reply_cache(
        tmp_path: Path) -> None:
    """Both nodes killed at once: a soft-core resumed from a snapshot older than the
    checkpoint sends again requests the checkpoint covers; they are answered as the first
    time, read blocks included, and nothing is applied twice."""
    ops = _ops()
    a = Accelerator(CFG, MU0, S0, accel_epoch=1, checkpoints=CheckpointDir(tmp_path))
    replies = _drive(a, ops)
    info = a.checkpoint()
    assert info is not None
    b = Accelerator(CFG, MU0, S0, accel_epoch=2, checkpoints=CheckpointDir(tmp_path))
    mean, cov = b.mean(), b.covariance()
    for i in (0, 4, len(ops) - 2):                        # every one the cache holds
        again = b.handle(Request(1 + i, 7, ops[i], read=(0,) if i > 3 else ()))
        assert b.answered_resend and reply_to_json(again) == reply_to_json(replies[i])
    np.testing.assert_array_equal(b.mean(), mean)         # nothing applied again
    np.testing.assert_array_equal(b.covariance(), cov)
    other = b.handle(Request(3, 7, Read()))               # seq 3, but another request
    assert other.status == Status.DUPLICATE and not b.answered_resend
    assert b.handle(Request(len(ops) + 1, 7, Read())).ok


def test_a_checkpoint_saves_only_the_newest_part_of_the_reply_cache(tmp_path: Path) -> None:
    from ekf_fpga_slam.accelerator.machine import CHECKPOINT_REPLIES
    a = Accelerator(CFG, MU0, S0, accel_epoch=1)
    n = CHECKPOINT_REPLIES + 5
    for s in range(1, n + 1):
        a.handle(Request(s, 7, Read()))
    seq = a.sequence_state()
    assert len(seq.recent) == CHECKPOINT_REPLIES and seq.recent[-1][0].seq == n
    assert seq.recent[0][0].seq == n - CHECKPOINT_REPLIES + 1


def test_no_replies_are_saved_while_another_hypothesis_slot_is_live() -> None:
    from ekf_fpga_slam.protocol import Branch, Drop
    a = Accelerator(CFG, MU0, S0, accel_epoch=1, max_hypotheses=2)
    a.handle(Request(1, 7, Read()))
    assert len(a.sequence_state().recent) == 1
    a.handle(Request(2, 7, Branch(0, 1)))
    assert a.sequence_state().recent == ()      # slot 1 would be lost with the restore
    a.handle(Request(3, 7, Drop(1)))
    assert [q.seq for q, _ in a.sequence_state().recent] == [1, 2, 3]


def test_a_reply_cache_that_is_not_consecutive_is_refused(tmp_path: Path) -> None:
    from ekf_fpga_slam.protocol import Join
    a = Accelerator(CFG, MU0, S0, accel_epoch=1)
    for s in (1, 2):
        a.handle(Request(s, 7, Read()))
    seq = a.sequence_state()
    join = Request(9, 7, Join(MU0, np.eye(3), np.eye(3), np.zeros((0, 2)),
                              np.zeros((0, 2, 3)), np.eye(2)))
    store = BankedStore(CFG)
    ids = np.full(CFG.capacity, -1, dtype=np.int64)
    bad = SequenceState(7, 2, 0, seq.last_reply, seq.last_request,
                        (seq.recent[0], (join, seq.recent[1][1])))
    path = tmp_path / 'c.ekfckpt'
    write_checkpoint(path, store, ids, bad, serial=1, accel_epoch=1)
    with pytest.raises(CheckpointError, match=r'reply cache must hold seqs 1\.\.2 of epoch 7 '
                       r'in order, found request 9 / reply 2 of epoch 7 at position 1'):
        load_checkpoint(path, store, ids)
    good = SequenceState(9, 1, 0, None, None, ((Request(1, 9, join.op),
                                                 Reply(1, 9, 1, Status.OK)),))
    write_checkpoint(path, store, ids, good, serial=2, accel_epoch=1)
    (q, r), = load_checkpoint(path, store, ids)[1].recent       # a Join of no landmarks
    assert q.op.mu_f.shape == (0, 2) and q.op.Jf.shape == (0, 2, 3) and r.seq == 1


def _one_checkpoint(tmp_path: Path) -> tuple[Accelerator, Path]:
    a = Accelerator(CFG, MU0, S0, accel_epoch=1, checkpoints=CheckpointDir(tmp_path))
    _drive(a, _ops())
    info = a.checkpoint()
    assert info is not None
    return a, info.path


def test_corrupt_payload_is_refused_with_a_typed_error(tmp_path: Path) -> None:
    _, path = _one_checkpoint(tmp_path)
    data = bytearray(path.read_bytes())
    data[-40] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=r'payload crc32 must be 0x[0-9a-f]{8}, found '
                                              r'0x[0-9a-f]{8} \(corrupt payload\)'):
        verify_checkpoint(path)


def test_truncated_file_and_bad_magic_and_bad_header_are_refused(tmp_path: Path) -> None:
    _, path = _one_checkpoint(tmp_path)
    raw = path.read_bytes()
    path.write_bytes(raw[:-100])
    with pytest.raises(CheckpointError, match=r'must be \d+ bytes long, found \d+ \(truncated'):
        read_header(path)
    path.write_bytes(b'NOTACHECKPT!' + raw[12:])
    with pytest.raises(CheckpointError, match="must start with b'EKFSLAMCKPT"):
        read_header(path)
    (hlen,) = struct.unpack('<I', raw[12:16])
    bad = bytearray(raw)
    bad[20] ^= 0x01
    path.write_bytes(bytes(bad))
    with pytest.raises(CheckpointError, match=r'header crc32 must be .* \(corrupt header\)'):
        read_header(path)
    # a well-formed header of another version
    h = json.loads(raw[16:16 + hlen])
    h['version'] = 99
    head = json.dumps(h).encode()
    path.write_bytes(MAGIC + struct.pack('<I', len(head)) + head
                     + struct.pack('<I', zlib.crc32(head)) + raw[16 + hlen + 4:])
    with pytest.raises(CheckpointError, match='version must be 1, found 99'):
        read_header(path)


def test_restore_falls_back_to_the_next_older_valid_checkpoint(tmp_path: Path) -> None:
    ops = _ops()
    a = Accelerator(CFG, MU0, S0, accel_epoch=1, checkpoints=CheckpointDir(tmp_path))
    _drive(a, ops[:5])
    older = a.checkpoint()
    mean_older, cov_older = a.mean(), a.covariance()
    _drive(a, ops[5:], start=6)
    newer = a.checkpoint()
    assert older is not None and newer is not None
    newer.path.write_bytes(newer.path.read_bytes()[:-7])       # torn write of the newest
    d = CheckpointDir(tmp_path)
    b = Accelerator(CFG, MU0, S0, accel_epoch=2, checkpoints=d)
    assert b.restored is not None and b.restored.serial == older.serial
    assert [p for p, _ in d.refused] == [newer.path]
    assert 'truncated' in d.refused[0][1]
    assert b.last_applied == 5
    np.testing.assert_array_equal(b.mean(), mean_older)
    np.testing.assert_array_equal(b.covariance(), cov_older)
    # the soft-core's resend of seq 7 is a gap: it learns last_applied = 5
    gap = b.handle(Request(7, 7, Read()))
    assert gap.status == Status.OUT_OF_ORDER and gap.last_applied == 5


def test_checkpoint_of_another_precision_or_too_many_landmarks_is_refused(tmp_path: Path
                                                                          ) -> None:
    _, path = _one_checkpoint(tmp_path)
    small = Accelerator(AcceleratorConfig(capacity=2), MU0, S0)
    with pytest.raises(CheckpointError, match='n_features must be <= capacity 2, found 3'):
        load_checkpoint(path, small.store, small.ids)
    f64 = Accelerator(AcceleratorConfig(capacity=10, precision='float64'), MU0, S0)
    with pytest.raises(CheckpointError, match=r'dtype must be float64 .* found float32'):
        load_checkpoint(path, f64.store, f64.ids)
    np.testing.assert_array_equal(f64.mean(), MU0)          # untouched


def test_no_temporary_files_are_left_and_keep_is_validated(tmp_path: Path) -> None:
    _one_checkpoint(tmp_path)
    assert not [p for p in tmp_path.iterdir() if p.name.endswith('.tmp')]
    with pytest.raises(CheckpointError, match='keep must be an integer >= 1, not 0'):
        CheckpointDir(tmp_path, keep=0)


def test_service_reset_bumps_the_generation_and_refuses_the_next_request(tmp_path: Path
                                                                         ) -> None:
    a = Accelerator(CFG, MU0, S0, checkpoints=CheckpointDir(tmp_path))
    _drive(a, _ops())
    assert a.n_features == 3
    a.service_reset()
    assert a.n_features == 0 and a.map_generation == 1
    r = a.handle(Request(len(_ops()) + 1, 7, Read()))
    assert r.status == Status.REJECTED and r.map_generation == 1
    assert 'map reset by the reset service' in r.error
    assert a.handle(Request(len(_ops()) + 2, 7, Read())).ok
    b = Accelerator(CFG, MU0, S0, checkpoints=CheckpointDir(tmp_path))
    assert b.n_features == 0 and b.map_generation == 1     # the reset was checkpointed


# -- the host backend (packed-lower layout) ----------------------------------------------------
BACKENDS = ('emulate', 'host')


def _cfg(backend: str, capacity: int = 10) -> AcceleratorConfig:
    return AcceleratorConfig(capacity=capacity, backend=backend)


def _host(acc: Accelerator) -> HostStore:
    assert isinstance(acc.backend, HostBackend)
    return acc.backend.host


def _assert_same_state(a: Accelerator, b: Accelerator) -> None:
    """μ, Σ, ids equal bit for bit; for the host backend also its stored words and pending
    work (μ and Σ_vv in float64, Σ_vf and the triangle in float32)."""
    np.testing.assert_array_equal(b.mean(), a.mean())
    np.testing.assert_array_equal(b.covariance(), a.covariance())
    assert b.ids.tolist() == a.ids.tolist() and b.n_features == a.n_features
    if a.backend.name == 'host':
        ha, hb = _host(a), _host(b)
        d = 2 * ha.n_features
        np.testing.assert_array_equal(hb.mu[:ha.dim], ha.mu[:ha.dim])
        np.testing.assert_array_equal(hb.Svv, ha.Svv)
        np.testing.assert_array_equal(hb.Svf[:, :d], ha.Svf[:, :d])
        np.testing.assert_array_equal(hb.triangle_rows(0, d), ha.triangle_rows(0, d))
        for x, y in zip(ha.pending_state(), hb.pending_state(), strict=True):
            np.testing.assert_array_equal(np.asarray(y), np.asarray(x))


@pytest.mark.parametrize('backend', BACKENDS)
def test_round_trip_is_bit_identical_per_backend(tmp_path: Path, backend: str) -> None:
    a = Accelerator(_cfg(backend), MU0, S0, accel_epoch=1, checkpoints=CheckpointDir(tmp_path))
    _drive(a, _ops()[:-1])                  # ends on a prediction: host Σ_vf ← FΣ_vf pending
    info = a.checkpoint()
    assert info is not None
    assert info.layout == ('packed-lower' if backend == 'host' else 'dense')
    if backend == 'host':
        assert _host(a).pending_state()[0] is not None        # the F was saved, not applied
    b = Accelerator(_cfg(backend), MU0, S0, accel_epoch=2, checkpoints=CheckpointDir(tmp_path))
    assert b.restored is not None and b.restored.serial == info.serial
    _assert_same_state(a, b)
    assert b.last_applied == a.last_applied and b.epoch == a.epoch
    pa, pb = a.pose(), b.pose()
    np.testing.assert_array_equal(pb[0], pa[0])
    np.testing.assert_array_equal(pb[1], pa[1])
    # writing the checkpoint did not change the run: it goes on like one never checkpointed
    c = Accelerator(_cfg(backend), MU0, S0, accel_epoch=1)
    _drive(c, _ops())
    _drive(a, _ops()[-1:], start=len(_ops()))
    _drive(b, _ops()[-1:], start=len(_ops()))
    _assert_same_state(c, a)
    _assert_same_state(c, b)


@pytest.mark.parametrize('backend', BACKENDS)
@pytest.mark.parametrize('crash_after', [5, 10, 14])
def test_a_crash_and_restart_ends_equal_to_an_uninterrupted_run(tmp_path: Path, backend: str,
                                                                crash_after: int) -> None:
    ops = _ops()
    whole = Accelerator(_cfg(backend), MU0, S0, accel_epoch=1)
    _drive(whole, ops)
    a = Accelerator(_cfg(backend), MU0, S0, accel_epoch=1, checkpoints=CheckpointDir(tmp_path),
                    checkpoint_every_ops=4)
    _drive(a, ops[:crash_after])
    del a                                        # the process dies: its state is lost
    b = Accelerator(_cfg(backend), MU0, S0, accel_epoch=2, checkpoints=CheckpointDir(tmp_path),
                    checkpoint_every_ops=4)
    done = b.last_applied
    assert done == 4 * (crash_after // 4) and b.restored is not None
    # the soft-core re-sends what the checkpoint does not hold
    replies = _drive(b, ops[done:], start=done + 1)
    assert all(r.ok for r in replies)
    _assert_same_state(whole, b)


@pytest.mark.parametrize(('writer', 'reader'), [('emulate', 'host'), ('host', 'emulate')])
def test_a_checkpoint_restores_into_the_other_backend(tmp_path: Path, writer: str,
                                                      reader: str) -> None:
    a = Accelerator(_cfg(writer), MU0, S0, accel_epoch=1, checkpoints=CheckpointDir(tmp_path))
    _drive(a, _ops()[:-1])
    a.checkpoint()
    b = Accelerator(_cfg(reader), MU0, S0, accel_epoch=2, checkpoints=CheckpointDir(tmp_path))
    assert b.restored is not None and b.last_applied == a.last_applied
    assert b.ids.tolist() == a.ids.tolist()
    np.testing.assert_array_equal(b.mean(), a.mean())         # float32 words both ways
    S = a.covariance()
    if writer == 'emulate':    # the host store keeps the lower triangle
        want = np.tril(S) + np.tril(S, -1).T
    else:                      # the deferred work applied, rounded once to float32
        want = S.astype(np.float32).astype(np.float64)
    np.testing.assert_array_equal(b.covariance(), want)
    # and it goes on: the next operation agrees with the writer's to float32 accuracy
    _drive(a, _ops()[-1:], start=len(_ops()))
    _drive(b, _ops()[-1:], start=len(_ops()))
    np.testing.assert_allclose(b.covariance(), a.covariance(), rtol=1e-4, atol=1e-9)
    np.testing.assert_allclose(b.mean(), a.mean(), rtol=1e-5, atol=1e-7)


def _host_checkpoint(tmp_path: Path) -> Path:
    a = Accelerator(_cfg('host'), MU0, S0, accel_epoch=1, checkpoints=CheckpointDir(tmp_path))
    _drive(a, _ops())
    info = a.checkpoint()
    assert info is not None and info.layout == 'packed-lower'
    return info.path


def test_a_corrupt_or_truncated_host_checkpoint_is_refused(tmp_path: Path) -> None:
    path = _host_checkpoint(tmp_path)
    raw = path.read_bytes()
    info, offset = read_header(path)
    names = [s[0] for s in info.header['sections']]
    assert names == ['ids', 'mu', 'Sigma_vv', 'Sigma_vf', 'F', 'L_v', 'L_f', 'Sigma_ff',
                     'reply']
    # a flipped bit inside the packed triangle
    ff_at = offset + sum(int(s[3]) for s in info.header['sections'][:7])
    bad = bytearray(raw)
    bad[ff_at + 5] ^= 0x10
    path.write_bytes(bytes(bad))
    with pytest.raises(CheckpointError, match=r'payload crc32 must be 0x[0-9a-f]{8}, found '
                                              r'0x[0-9a-f]{8} \(corrupt payload\)'):
        verify_checkpoint(path)
    b = Accelerator(_cfg('host'), MU0, S0, checkpoints=(d := CheckpointDir(tmp_path)))
    assert b.restored is None and b.n_features == 0 and 'corrupt payload' in d.refused[0][1]
    path.write_bytes(raw[:-50])
    with pytest.raises(CheckpointError, match=r'must be \d+ bytes long, found \d+ \(truncated'):
        load_checkpoint(path, b.store, b.ids, _host(b))
    np.testing.assert_array_equal(b.mean(), MU0.astype(np.float32))        # untouched


def _rewrite_header(path: Path, edit: Callable[[dict], None]) -> None:
    raw = path.read_bytes()
    (hlen,) = struct.unpack('<I', raw[12:16])
    h = json.loads(raw[16:16 + hlen])
    edit(h)
    head = json.dumps(h).encode()
    path.write_bytes(MAGIC + struct.pack('<I', len(head)) + head
                     + struct.pack('<I', zlib.crc32(head)) + raw[16 + hlen + 4:])


def test_a_host_checkpoint_with_a_bad_layout_or_shapes_is_refused(tmp_path: Path) -> None:
    path = _host_checkpoint(tmp_path)
    raw = path.read_bytes()
    _rewrite_header(path, lambda h: h.update(layout='tiled'))
    with pytest.raises(CheckpointError, match=r"layout must be one of \('dense', "
                                              r"'packed-lower'\), found 'tiled'"):
        read_header(path)
    path.write_bytes(raw)
    _rewrite_header(path, lambda h: h.update(layout='dense'))   # sections do not fit 'dense'
    with pytest.raises(CheckpointError, match=r'sections must be ids, mu, Sigma, reply of '
                                              r'\[\d+, \d+, \d+\] \+ reply bytes, found'):
        read_header(path)
    path.write_bytes(raw)

    def two_fs(h: dict) -> None:
        h['sections'][4][2] = [2, 3, 3]
        h['sections'][4][3] = 144
        h['payload_bytes'] += 144
    _rewrite_header(path, two_fs)
    with pytest.raises(CheckpointError, match=rf'must hold 0 or 1 F and 0\.\.{MAX_RANK} rows '
                                              r'of L_v, found 2 and \d+'):
        read_header(path)
    path.write_bytes(raw)
    f64 = Accelerator(AcceleratorConfig(capacity=10, precision='float64', backend='host'),
                      MU0, S0)
    with pytest.raises(CheckpointError, match=r'dtype must be float64 .* found float32'):
        load_checkpoint(path, f64.store, f64.ids, _host(f64))
    small = Accelerator(_cfg('host', capacity=2), MU0, S0)
    with pytest.raises(CheckpointError, match='n_features must be <= capacity 2, found 3'):
        load_checkpoint(path, small.store, small.ids, _host(small))


def test_host_store_checkpoint_saves_pending_downdates_exactly(tmp_path: Path) -> None:
    """With fused downdates (fuse > 1) L_v, L_f are pending between operations too."""
    cfg = _cfg('host', capacity=40)
    rng = np.random.default_rng(3)

    def store(fuse: int) -> HostStore:
        return HostStore(40, 'float32', fuse=fuse, mu_v=MU0, Sigma_vv=S0, panel_rows=4)

    def ops(k: int) -> list:
        out: list = []
        for i in range(k):
            xy = rng.normal(size=2) * 3
            out.append(Augment(i, xy, np.array([[1, 0, -0.5], [0, 1, 0.8]]),
                               np.array([[0.9, -0.4], [0.4, 0.9]]), R))
        F = np.array([[1, 0, -0.01], [0, 1, 0.02], [0, 0, 1]])
        for i in range(2 * k):
            out.append(Update(i % k, rng.normal(size=2) * 0.01,
                              np.array([[-0.8, -0.5, 0], [0.2, -0.3, -1]]),
                              np.array([[0.8, 0.5], [-0.2, 0.3]]), R))
            if i % 3 == 0:
                out.append(Predict(MU0 + 0.01 * i, F, np.diag([1e-4, 1e-4, 1e-5])))
        return out

    seq_ops = ops(13)                        # d = 26 over 7 panels of 4 rows
    a = store(4)
    cut = 0
    for cut, op in enumerate(seq_ops, 1):     # stop where both kinds of work are pending
        a.apply(op)
        if cut > 20 and a.pending_state()[0] is not None and a.pending_rank > 0:
            break
    F, Lv, _ = a.pending_state()
    assert F is not None and Lv.shape[0] > 0 and cut < len(seq_ops)
    ids = np.arange(40, dtype=np.int64)
    path = tmp_path / 'x.ekfckpt'
    banked = BankedStore(cfg)
    info = write_checkpoint(path, banked, ids, SequenceState(1, cut), serial=1, accel_epoch=1)
    assert info.layout == 'dense'            # without a host store: the banked store
    info = write_checkpoint(path, banked, ids, SequenceState(1, cut), serial=1, accel_epoch=1,
                            host=a)
    assert info.header['sections'][5][2] == list(Lv.shape)
    dense_a = a.to_dense()
    b = store(4)
    load_checkpoint(path, BankedStore(cfg), np.full(40, -1, dtype=np.int64), b)
    for x, y in zip(a.pending_state(), b.pending_state(), strict=True):
        np.testing.assert_array_equal(np.asarray(y), np.asarray(x))
    np.testing.assert_array_equal(b.to_dense(), dense_a)
    for op in seq_ops[cut:]:
        a.apply(op)
        b.apply(op)
    np.testing.assert_array_equal(b.to_dense(), a.to_dense())
    np.testing.assert_array_equal(b.mean(), a.mean())
    # into the banked store: the pending work applied, both triangles
    emu = BankedStore(cfg)
    load_checkpoint(path, emu, np.full(40, -1, dtype=np.int64))
    np.testing.assert_array_equal(emu.sigma_view().astype(np.float64),
                                  dense_a.astype(np.float32).astype(np.float64))


def test_host_triangle_rows_round_trip_over_panel_boundaries() -> None:
    a = HostStore(20, 'float32', panel_rows=3)
    d = 2 * 20
    vals = np.arange(d * (d + 1) // 2, dtype=np.float32)
    for a0, a1 in [(0, 1), (1, 7), (7, 7), (7, 40)]:
        a.load_triangle_rows(a0, a1, vals[a0 * (a0 + 1) // 2:a1 * (a1 + 1) // 2])
    np.testing.assert_array_equal(a.triangle_rows(0, d), vals)
    i, j = 9, 4                                   # element (9, 4) is word T(9) + 4
    assert a.ff[a.layout.row_offset[i] + j] == vals[i * (i + 1) // 2 + j]
    with pytest.raises(StateError, match=r'triangle rows 0\.\.2 must hold 3 values, not 2'):
        a.load_triangle_rows(0, 2, vals[:2])
    with pytest.raises(StateError, match=r'triangle rows must satisfy 0 <= a0 <= a1 <= 40, '
                                         r'not 3\.\.41'):
        a.triangle_rows(3, 41)


@pytest.mark.parametrize('backend', ['emulate', 'host'])
def test_a_background_checkpoint_holds_the_state_at_its_start(tmp_path: Path,
                                                              backend: str) -> None:
    cfg = AcceleratorConfig(capacity=10, backend=backend)
    ops = _ops()
    a = Accelerator(cfg, MU0, S0, accel_epoch=1, checkpoints=CheckpointDir(tmp_path),
                    checkpoint_every_ops=5, checkpoint_in_background=True)
    _drive(a, ops[:5])
    assert not list_checkpoints(tmp_path)           # handle writes nothing itself
    assert a.checkpoint_due() and a.background_checkpoint() is None
    assert a.checkpoints is not None and a.checkpoints.writing
    at_fork = a.mean(), a.covariance(), a.ids.copy()
    _drive(a, ops[5:], start=6)                     # the parent goes on meanwhile
    assert a.handle(Request(len(ops) + 1, 7, Read())).checkpoint_seq == 0
    info = a.checkpoints.finish_write(wait=True)
    assert info is not None and info.last_applied == 5 and not a.checkpoints.writing
    b = Accelerator(cfg, MU0, S0, accel_epoch=2, checkpoints=CheckpointDir(tmp_path))
    assert b.restored is not None and b.last_applied == 5
    np.testing.assert_array_equal(b.mean(), at_fork[0])
    np.testing.assert_array_equal(b.covariance(), at_fork[1])
    assert b.ids.tolist() == at_fork[2].tolist()
    # collected through the accelerator, the next replies carry the covered seq
    c = Accelerator(cfg, MU0, S0, accel_epoch=3, checkpoints=CheckpointDir(tmp_path / 'c'),
                    checkpoint_every_ops=3, checkpoint_in_background=True)
    _drive(c, ops[:3])
    c.background_checkpoint()
    assert c.checkpoints is not None
    while c.checkpoints.writing:
        c.background_checkpoint()
    assert c.handle(Request(4, 7, Read())).checkpoint_seq == 3


def test_a_writer_killed_mid_write_leaves_the_previous_checkpoint_valid(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import os
    import signal
    import time

    from ekf_fpga_slam.accelerator import checkpoint as ckmod
    real = ckmod.write_checkpoint
    a = Accelerator(CFG, MU0, S0, accel_epoch=1, checkpoints=CheckpointDir(tmp_path),
                    checkpoint_every_ops=4, checkpoint_in_background=True)
    ops = _ops()
    _drive(a, ops[:4])
    first = a.checkpoint()                          # synchronous: the valid one
    assert first is not None
    _drive(a, ops[4:], start=5)

    def slow(path: Path, *args: object, **kw: object) -> object:
        path.with_name(f'.{path.name}.tmp').write_bytes(b'half')   # mid-write
        time.sleep(30)
        return real(path, *args, **kw)  # type: ignore[arg-type]
    monkeypatch.setattr(ckmod, 'write_checkpoint', slow)   # in the forked writer too
    ck = a.checkpoints
    assert ck is not None and a.background_checkpoint() is None and ck.writing
    assert ck._writer is not None
    os.kill(ck._writer.pid, signal.SIGKILL)
    with pytest.raises(CheckpointError, match=r'must be written by its writer process, which '
                                              r'exited with status -9'):
        ck.finish_write(wait=True)
    assert [p.name for p in list_checkpoints(tmp_path)] == [first.path.name]
    b = Accelerator(CFG, MU0, S0, accel_epoch=2, checkpoints=CheckpointDir(tmp_path))
    assert b.restored is not None and b.restored.serial == first.serial
    assert not list(tmp_path.glob('.*.tmp'))        # a leftover temporary is removed


def _random_ops(rng: np.random.Generator, count: int, max_landmarks: int) -> list:
    """Augments (up to max_landmarks), predictions (some with landmark noise), updates and
    a few deletions: every way the host store's triangle changes."""
    ops: list = []
    n = 0
    F = np.array([[1, 0, -0.01], [0, 1, 0.02], [0, 0, 1]])
    Hv = np.array([[-0.8, -0.5, 0], [0.2, -0.3, -1]])
    Hf = np.array([[0.8, 0.5], [-0.2, 0.3]])
    for _ in range(count):
        u = rng.random()
        if n < 2 or (u < 0.35 and n < max_landmarks):
            ops.append(Augment(-1, rng.normal(0.0, 5.0, 2), np.array([[1, 0, -0.5],
                                                                      [0, 1, 0.8]]),
                               np.array([[0.9, -0.4], [0.4, 0.9]]), R))
            n += 1
        elif u < 0.55:
            ops.append(Predict(MU0 + rng.normal(0.0, 0.01, 3), F, np.diag([1e-4, 1e-4, 1e-5]),
                               1e-6 if rng.random() < 0.3 else 0.0))
        elif u < 0.97:
            ops.append(Update(int(rng.integers(n)), rng.normal(0.0, 0.01, 2), Hv, Hf, R))
        else:
            ops.append(Delete(int(rng.integers(n))))
            n -= 1
    return ops


@pytest.mark.parametrize('step_bytes', [1, 1 << 30])
@pytest.mark.parametrize('seed', range(3))
def test_a_host_snapshot_checkpoint_restores_the_state_at_its_seq(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, seed: int, step_bytes: int) -> None:
    """The host backend's checkpoints come from a snapshot copied between requests
    (step_bytes 1: a panel per call, so passes and diagonal additions land between the
    copies and are rolled forward by the writer) while the store goes on; each one restores
    the state of its seq bit for bit (checked against a twin without checkpoints),
    whatever ran meanwhile: frames of several updates, landmark noise on the diagonal,
    deletions (which give a snapshot up).

    Seen to fail: with the roll-forward applying a logged pass to one panel too many, and
    without the diagonal additions logged.
    """
    from ekf_fpga_slam.accelerator import machine as mmod
    monkeypatch.setattr(mmod, 'SNAPSHOT_STEP_BYTES', step_bytes)
    monkeypatch.setattr(mmod, 'SNAPSHOT_PACE', 0.0)
    kw = HostStore.__init__.__kwdefaults__
    assert kw is not None
    monkeypatch.setitem(kw, 'panel_rows', 8)       # 25 panels at 100 landmarks
    cfg = AcceleratorConfig(capacity=110, backend='host')
    rng = np.random.default_rng(seed)
    a = Accelerator(cfg, MU0, S0, accel_epoch=1, checkpoints=CheckpointDir(tmp_path / 'a',
                                                                           keep=1),
                    checkpoint_every_ops=9, checkpoint_in_background=True)
    twin = Accelerator(cfg, MU0, S0, accel_epoch=1)
    states = {}
    checked = []
    for seq, op in enumerate(_random_ops(rng, 500, 100), start=1):
        for acc in (a, twin):
            assert acc.handle(Request(seq, 7, op)).status == Status.OK
        if rng.random() < 0.3:                       # a frame ends
            for acc in (a, twin):
                assert isinstance(acc.backend, HostBackend)
                acc.backend.host.flush()
        states[seq] = twin.mean(), twin.covariance()
        info = a.background_checkpoint()
        if info is None:
            continue
        copy = tmp_path / f'r{len(checked)}'
        copy.mkdir()
        (copy / info.path.name).write_bytes(info.path.read_bytes())
        b = Accelerator(cfg, MU0, S0, accel_epoch=2, checkpoints=CheckpointDir(copy))
        assert b.restored is not None and b.last_applied == info.last_applied
        mean, cov = states[info.last_applied]
        np.testing.assert_array_equal(b.mean(), mean)
        np.testing.assert_array_equal(b.covariance(), cov)
        checked.append(info.last_applied)
    host = a.backend.host if isinstance(a.backend, HostBackend) else None
    assert host is not None and host.passes > 20
    assert host.snapshots_aborted >= 1 or step_bytes > 1     # copied at once: none to abort
    assert len(checked) >= 10, checked


def test_a_failed_snapshot_writer_leaves_the_last_checkpoint_and_frees_the_snapshot(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from ekf_fpga_slam.accelerator import checkpoint as ckmod
    real = ckmod.write_checkpoint
    cfg = AcceleratorConfig(capacity=10, backend='host')
    a = Accelerator(cfg, MU0, S0, accel_epoch=1, checkpoints=CheckpointDir(tmp_path),
                    checkpoint_every_ops=4, checkpoint_in_background=True)
    ops = _ops()
    _drive(a, ops[:4])
    first = a.checkpoint()                          # synchronous: the valid one
    assert first is not None
    _drive(a, ops[4:8], start=5)

    def broken(path: Path, *args: object, **kw: object) -> object:
        path.with_name(f'.{path.name}.tmp').write_bytes(b'half')
        raise OSError('disk full')
    monkeypatch.setattr(ckmod, 'write_checkpoint', broken)
    ck = a.checkpoints
    assert ck is not None and a.background_checkpoint() is None and ck.writing
    assert ck._writer is not None and ck._writer.thread is not None   # no fork on host
    with pytest.raises(CheckpointError, match=r'must be written by its writer thread, which '
                                              r'failed: OSError: disk full'):
        a.finish_background_checkpoint()
    assert [p.name for p in list_checkpoints(tmp_path)] == [first.path.name]
    monkeypatch.setattr(ckmod, 'write_checkpoint', real)
    _drive(a, ops[8:], start=9)
    info = a.checkpoint()                           # the snapshot buffer was given back
    assert info is not None and info.last_applied == len(ops)
    b = Accelerator(cfg, MU0, S0, accel_epoch=2, checkpoints=CheckpointDir(tmp_path))
    np.testing.assert_array_equal(b.covariance(), a.covariance())
    host = a.backend.host if isinstance(a.backend, HostBackend) else None
    assert host is not None
    with pytest.raises(StateError, match='a snapshot must be begun when none is in progress'):
        host.begin_snapshot()
        host.begin_snapshot()


def test_without_room_for_a_snapshot_buffer_the_host_checkpoints_by_fork(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from ekf_fpga_slam.accelerator import host as hostmod
    from ekf_fpga_slam.errors import CapacityError

    def refuse(*args: object, **kw: object) -> object:
        raise OSError(12, 'Cannot allocate memory')
    monkeypatch.setattr(hostmod.mmap, 'mmap', refuse)
    cfg = AcceleratorConfig(capacity=10, backend='host')
    with pytest.raises(CapacityError, match=r'a snapshot buffer of .* GiB must be mappable '
                                            r'for checkpoints in the background, not: '):
        HostStore(10).enable_snapshots()
    a = Accelerator(cfg, MU0, S0, accel_epoch=1, checkpoints=CheckpointDir(tmp_path),
                    checkpoint_every_ops=4, checkpoint_in_background=True)
    assert 'must be mappable' in a.snapshot_unavailable
    _drive(a, _ops()[:4])
    assert a.background_checkpoint() is None
    ck = a.checkpoints
    assert ck is not None and ck._writer is not None and ck._writer.pid is not None  # forked
    info = a.finish_background_checkpoint()
    assert info is not None and info.last_applied == 4
