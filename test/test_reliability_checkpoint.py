"""Checkpoints: atomic files, corruption and truncation refused, fallback, exact restore."""
from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest

from ekf_fpga_slam.accelerator.checkpoint import (
    MAGIC,
    CheckpointDir,
    list_checkpoints,
    load_checkpoint,
    read_header,
    verify_checkpoint,
)
from ekf_fpga_slam.accelerator.config import AcceleratorConfig
from ekf_fpga_slam.accelerator.machine import Accelerator
from ekf_fpga_slam.errors import CheckpointError, ConfigError
from ekf_fpga_slam.protocol import Augment, Predict, Read, Request, Status, Update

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
    import zlib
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


def test_host_backend_refuses_checkpoints(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="checkpoints need the 'emulate' or 'reference' "
                                          "backend"):
        Accelerator(AcceleratorConfig(capacity=4, backend='host'), MU0, S0,
                    checkpoints=CheckpointDir(tmp_path))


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
