"""Checkpoints of the accelerator's state: atomic files with a checked header and payload.

A checkpoint holds what a restarted accelerator needs to carry on exactly where the last
durable state was: the store contents (μ, the active Σ block, the landmark ids,
``n_features``), the sequence state (the soft-core epoch it follows, ``last_applied``,
``map_generation``) and the reply of the last applied request (so a resend of that request
is answered with its read blocks after a restart).

File format (version 1), all integers little-endian::

    magic        12 bytes   'EKFSLAMCKPT' and one zero byte
    header_len   uint32     length H of the header
    header       H bytes    UTF-8 JSON object (fields below)
    header_crc   uint32     zlib.crc32 of the header bytes
    payload      sections in header order: ids int64 (n,), mu (m,), Sigma (m, m) row-major,
                 reply (UTF-8 JSON: the last reply and its request)

Header fields: ``version``, ``dtype`` ('float32'/'float64'), ``capacity`` (of the writer),
``dim`` (m = 3 + 2n), ``n_features``, ``epoch`` (soft-core epoch or null),
``last_applied``, ``map_generation``, ``accel_epoch`` (of the writer), ``serial``,
``created_unix_s``, ``sections`` ([name, dtype, shape, bytes] each), ``payload_bytes`` and
``payload_crc32`` (zlib.crc32 over the whole payload).

The store keeps both triangles of Σ (the emulate and reference backends compute both), so
the whole active block is saved: a restore is bit-identical. Files are named
``checkpoint-<serial:012d>.ekfckpt`` (serial grows by one per checkpoint, across restarts);
they are written to ``.<name>.tmp`` in the same directory, flushed and fsync'ed, then
``os.replace``'d into place and the directory fsync'ed, so a crash leaves either the old set
or the new file complete. The newest ``keep`` files are retained, older ones deleted.

Reading verifies magic, version, header checksum, shapes against the header, the file size
(truncation) and the payload checksum before anything is written to the store; any failure
raises :class:`~ekf_fpga_slam.errors.CheckpointError` saying what must hold and what was
found. This module never imports rclpy.
"""
from __future__ import annotations

import dataclasses
import json
import os
import struct
import time
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import numpy.typing as npt

from ekf_fpga_slam.accelerator.config import R_DIM, S_DIM
from ekf_fpga_slam.accelerator.store import BankedStore
from ekf_fpga_slam.errors import CheckpointError
from ekf_fpga_slam.protocol import (
    Augment,
    Delete,
    Operation,
    Predict,
    Read,
    Reply,
    Request,
    Reset,
    Status,
    Update,
)

MAGIC = b'EKFSLAMCKPT\x00'
VERSION = 1
SUFFIX = '.ekfckpt'
PREFIX = 'checkpoint-'
_U32 = struct.Struct('<I')
_MAX_HEADER = 1 << 20
_CHUNK_BYTES = 4 << 20


@dataclass(frozen=True)
class SequenceState:
    """The accelerator's channel state saved with the store.

    :ivar epoch: the soft-core epoch followed (None before the first request)
    :ivar last_applied: highest seq applied in that epoch
    :ivar map_generation: maps cleared by the reset service so far
    :ivar last_reply: the reply of the request ``last_applied`` (None if none)
    :ivar last_request: that request (a resend must equal it to get the reply)
    """

    epoch: int | None
    last_applied: int
    map_generation: int = 0
    last_reply: Reply | None = None
    last_request: Request | None = None


@dataclass(frozen=True)
class CheckpointInfo:
    """What a checkpoint file's (verified) header says.

    :ivar path: the file
    :ivar serial: its serial number
    :ivar epoch: soft-core epoch (None: no request seen)
    :ivar last_applied: highest seq applied in that epoch
    :ivar map_generation: reset-service generation
    :ivar n_features: landmarks
    :ivar dim: state dimension
    :ivar dtype: word type
    :ivar accel_epoch: the writer's accelerator epoch
    :ivar header: the whole header
    """

    path: Path
    serial: int
    epoch: int | None
    last_applied: int
    map_generation: int
    n_features: int
    dim: int
    dtype: str
    accel_epoch: int
    header: dict[str, Any] = field(repr=False, compare=False)


# -- the reply as JSON ------------------------------------------------------------------------
def reply_to_json(reply: Reply) -> dict[str, Any]:
    """Return a reply as JSON-able values (floats round-trip exactly through repr).

    :param reply: the reply
    :return: field → value
    """
    return {
        'seq': reply.seq, 'epoch': reply.epoch, 'accel_epoch': reply.accel_epoch,
        'status': int(reply.status), 'error': reply.error, 'n_features': reply.n_features,
        'mu_v': reply.mu_v.tolist(), 'Sigma_vv': reply.Sigma_vv.tolist(),
        'read': list(reply.read), 'ids': list(reply.ids), 'mu_f': reply.mu_f.tolist(),
        'Sigma_vf': reply.Sigma_vf.tolist(), 'Sigma_ff': reply.Sigma_ff.tolist(),
        'new_index': reply.new_index, 'cycles': reply.cycles, 'emulated_s': reply.emulated_s,
        'last_applied': reply.last_applied, 'checkpoint_seq': reply.checkpoint_seq,
        'map_generation': reply.map_generation,
    }


def reply_from_json(d: dict[str, Any]) -> Reply:
    """Rebuild a reply from :func:`reply_to_json` values.

    :param d: field → value
    :return: the reply
    :raises CheckpointError: if a field is missing or invalid
    """
    try:
        k = len(d['read'])
        kk = len(d['Sigma_vf'])
        return Reply(
            seq=int(d['seq']), epoch=int(d['epoch']), accel_epoch=int(d['accel_epoch']),
            status=Status(int(d['status'])), error=str(d['error']),
            n_features=int(d['n_features']), mu_v=np.array(d['mu_v'], dtype=np.float64),
            Sigma_vv=np.array(d['Sigma_vv'], dtype=np.float64),
            read=tuple(int(i) for i in d['read']), ids=tuple(int(i) for i in d['ids']),
            mu_f=np.array(d['mu_f'], dtype=np.float64).reshape(k, S_DIM),
            Sigma_vf=np.array(d['Sigma_vf'], dtype=np.float64).reshape(kk, R_DIM, S_DIM),
            Sigma_ff=np.array(d['Sigma_ff'], dtype=np.float64).reshape(kk, S_DIM, S_DIM),
            new_index=int(d['new_index']), cycles=int(d['cycles']),
            emulated_s=float(d['emulated_s']), last_applied=int(d['last_applied']),
            checkpoint_seq=int(d['checkpoint_seq']), map_generation=int(d['map_generation']))
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f'the saved reply must have every Reply field, valid; '
                              f'found {exc!r}') from exc


_OPS: dict[str, type[Operation]] = {c.__name__: c for c in
                                    (Predict, Update, Augment, Read, Delete, Reset)}


def request_to_json(request: Request) -> dict[str, Any]:
    """Return a request as JSON-able values.

    :param request: the request
    :return: field → value
    """
    op = request.op
    values = {f.name: (getattr(op, f.name).tolist() if isinstance(getattr(op, f.name),
                                                                   np.ndarray)
                       else getattr(op, f.name)) for f in dataclasses.fields(op)}
    return {'seq': request.seq, 'epoch': request.epoch, 'read': list(request.read),
            'marginals': request.marginals, 'stamp_ns': request.stamp_ns,
            'op': type(op).__name__, 'values': values}


def request_from_json(d: dict[str, Any]) -> Request:
    """Rebuild a request from :func:`request_to_json` values.

    :param d: field → value
    :return: the request
    :raises CheckpointError: if a field is missing or invalid
    """
    try:
        op = _OPS[str(d['op'])](**d['values'])
        return Request(int(d['seq']), int(d['epoch']), op, tuple(int(i) for i in d['read']),
                       bool(d['marginals']), int(d['stamp_ns']))
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f'the saved request must have every Request field, valid; '
                              f'found {exc!r}') from exc


# -- files ------------------------------------------------------------------------------------
def checkpoint_name(serial: int) -> str:
    """Return the file name of checkpoint ``serial``.

    :param serial: serial number ≥ 0
    :return: ``checkpoint-<serial:012d>.ekfckpt``
    """
    return f'{PREFIX}{serial:012d}{SUFFIX}'


def _serial_of(path: Path) -> int | None:
    name = path.name
    if not (name.startswith(PREFIX) and name.endswith(SUFFIX)):
        return None
    core = name[len(PREFIX):-len(SUFFIX)]
    return int(core) if core.isdigit() else None


def list_checkpoints(directory: Path) -> list[Path]:
    """Return the checkpoint files of a directory, newest (highest serial) first.

    :param directory: the checkpoint directory (need not exist)
    :return: paths
    """
    if not directory.is_dir():
        return []
    found = [(s, p) for p in directory.iterdir() if (s := _serial_of(p)) is not None]
    return [p for _, p in sorted(found, key=lambda sp: sp[0], reverse=True)]


def _row_chunks(dim: int, itemsize: int) -> Iterator[tuple[int, int]]:
    rows = max(1, _CHUNK_BYTES // max(1, dim * itemsize))
    for r0 in range(0, dim, rows):
        yield r0, min(dim, r0 + rows)


def _fsync_dir(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_checkpoint(path: Path, store: BankedStore, ids: npt.NDArray[np.int64],
                     seq: SequenceState, *, serial: int, accel_epoch: int) -> CheckpointInfo:
    """Write the store and the sequence state atomically to ``path``.

    Σ is streamed in row blocks (no covariance-sized temporary); the checksum is computed
    on the way.

    :param path: the final file name (its directory must exist)
    :param store: the store (μ and Σ are read from it, uncounted)
    :param ids: landmark ids (capacity,)
    :param seq: the sequence state
    :param serial: the file's serial number
    :param accel_epoch: the writer's accelerator epoch
    :return: the header written
    :raises CheckpointError: if the file cannot be written
    """
    dim, n = store.dim, store.n_features
    dt = np.dtype(store.dtype)
    reply_bytes = json.dumps({
        'reply': reply_to_json(seq.last_reply) if seq.last_reply is not None else None,
        'request': request_to_json(seq.last_request) if seq.last_request is not None
        else None}).encode('utf-8')
    sections: list[list[Any]] = [
        ['ids', 'int64', [n], 8 * n],
        ['mu', dt.name, [dim], dt.itemsize * dim],
        ['Sigma', dt.name, [dim, dim], dt.itemsize * dim * dim],
        ['reply', 'json', [len(reply_bytes)], len(reply_bytes)],
    ]
    ids_bytes = np.ascontiguousarray(ids[:n], dtype='<i8').tobytes()
    mu_bytes = np.ascontiguousarray(store.mu[:dim, 0], dtype=dt.newbyteorder('<')).tobytes()
    crc = zlib.crc32(ids_bytes)
    crc = zlib.crc32(mu_bytes, crc)
    S = store.Sigma
    for r0, r1 in _row_chunks(dim, dt.itemsize):
        crc = zlib.crc32(np.ascontiguousarray(S[r0:r1, :dim], dtype=dt.newbyteorder('<'))
                         .tobytes(), crc)
    crc = zlib.crc32(reply_bytes, crc)
    header: dict[str, Any] = {
        'version': VERSION, 'dtype': dt.name, 'capacity': int(store.config.capacity),
        'dim': dim, 'n_features': n, 'epoch': seq.epoch, 'last_applied': seq.last_applied,
        'map_generation': seq.map_generation, 'accel_epoch': int(accel_epoch),
        'serial': int(serial), 'created_unix_s': time.time(), 'sections': sections,
        'payload_bytes': int(sum(s[3] for s in sections)), 'payload_crc32': crc,
    }
    head = json.dumps(header, sort_keys=True).encode('utf-8')
    tmp = path.with_name(f'.{path.name}.tmp')
    try:
        with open(tmp, 'wb') as f:
            f.write(MAGIC)
            f.write(_U32.pack(len(head)))
            f.write(head)
            f.write(_U32.pack(zlib.crc32(head)))
            f.write(ids_bytes)
            f.write(mu_bytes)
            for r0, r1 in _row_chunks(dim, dt.itemsize):
                f.write(np.ascontiguousarray(S[r0:r1, :dim], dtype=dt.newbyteorder('<'))
                        .tobytes())
            f.write(reply_bytes)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        try:
            tmp.unlink()
        except OSError:
            pass
        raise CheckpointError(f'checkpoint {str(path)!r} must be writable, '
                              f'found {exc}') from exc
    _fsync_dir(path.parent)
    return _info(path, header)


def _info(path: Path, h: dict[str, Any]) -> CheckpointInfo:
    return CheckpointInfo(path, int(h['serial']), h['epoch'], int(h['last_applied']),
                          int(h['map_generation']), int(h['n_features']), int(h['dim']),
                          str(h['dtype']), int(h['accel_epoch']), h)


def _read_exact(f: BinaryIO, n: int, path: Path, what: str) -> bytes:
    data = f.read(n)
    if len(data) != n:
        raise CheckpointError(f'checkpoint {str(path)!r} must hold {n} bytes of {what}, '
                              f'found {len(data)} (truncated)')
    return data


def read_header(path: Path) -> tuple[CheckpointInfo, int]:
    """Read and check a checkpoint's header (not its payload).

    :param path: the file
    :return: the header and the payload's offset in the file
    :raises CheckpointError: on a wrong magic, version, header checksum, inconsistent
        shapes or a file size that does not match the header (truncated)
    """
    try:
        size = path.stat().st_size
        with open(path, 'rb') as f:
            magic = f.read(len(MAGIC))
            if magic != MAGIC:
                raise CheckpointError(f'checkpoint {str(path)!r} must start with {MAGIC!r}, '
                                      f'found {magic!r}')
            (hlen,) = _U32.unpack(_read_exact(f, 4, path, 'header length'))
            if hlen > _MAX_HEADER:
                raise CheckpointError(f'checkpoint {str(path)!r} header length must be <= '
                                      f'{_MAX_HEADER}, found {hlen}')
            head = _read_exact(f, hlen, path, 'header')
            (hcrc,) = _U32.unpack(_read_exact(f, 4, path, 'header checksum'))
    except OSError as exc:
        raise CheckpointError(f'checkpoint {str(path)!r} must be readable, found {exc}') \
            from exc
    if zlib.crc32(head) != hcrc:
        raise CheckpointError(f'checkpoint {str(path)!r} header crc32 must be {hcrc:#010x}, '
                              f'found {zlib.crc32(head):#010x} (corrupt header)')
    try:
        h = json.loads(head.decode('utf-8'))
        if h['version'] != VERSION:
            raise CheckpointError(f'checkpoint {str(path)!r} version must be {VERSION}, '
                                  f'found {h["version"]!r}')
        dim, n = int(h['dim']), int(h['n_features'])
        names = [s[0] for s in h['sections']]
        sizes = [int(s[3]) for s in h['sections']]
        itemsize = np.dtype(h['dtype']).itemsize
    except CheckpointError:
        raise
    except (KeyError, TypeError, ValueError, IndexError, UnicodeDecodeError) as exc:
        raise CheckpointError(f'checkpoint {str(path)!r} header must be JSON with every '
                              f'field of version {VERSION}, found {exc!r}') from exc
    if dim != R_DIM + S_DIM * n or n < 0:
        raise CheckpointError(f'checkpoint {str(path)!r} dim must be 3 + 2 n_features = '
                              f'{R_DIM + S_DIM * n}, found {dim}')
    expect = [8 * n, itemsize * dim, itemsize * dim * dim]
    if names[:3] != ['ids', 'mu', 'Sigma'] or sizes[:3] != expect or len(names) != 4:
        raise CheckpointError(f'checkpoint {str(path)!r} sections must be ids, mu, Sigma, '
                              f'reply of {expect} + reply bytes, found {names} of {sizes}')
    offset = len(MAGIC) + 8 + hlen
    if sum(sizes) != int(h['payload_bytes']) or size != offset + sum(sizes):
        raise CheckpointError(f'checkpoint {str(path)!r} must be {offset + sum(sizes)} bytes '
                              f'long, found {size} (truncated or padded)')
    return _info(path, h), offset


def _payload_chunks(path: Path, offset: int, info: CheckpointInfo) -> Iterator[bytes]:
    with open(path, 'rb') as f:
        f.seek(offset)
        left = int(info.header['payload_bytes'])
        while left:
            data = f.read(min(left, _CHUNK_BYTES))
            if not data:
                raise CheckpointError(f'checkpoint {str(path)!r} payload must hold '
                                      f'{info.header["payload_bytes"]} bytes, found '
                                      f'{int(info.header["payload_bytes"]) - left} (truncated)')
            left -= len(data)
            yield data


def verify_checkpoint(path: Path) -> CheckpointInfo:
    """Check a checkpoint completely (header and payload checksum), without loading it.

    :param path: the file
    :return: its header
    :raises CheckpointError: on any mismatch (see :func:`read_header`) or a payload whose
        crc32 differs from the header's
    """
    info, offset = read_header(path)
    crc = 0
    try:
        for data in _payload_chunks(path, offset, info):
            crc = zlib.crc32(data, crc)
    except OSError as exc:
        raise CheckpointError(f'checkpoint {str(path)!r} must be readable, found {exc}') \
            from exc
    want = int(info.header['payload_crc32'])
    if crc != want:
        raise CheckpointError(f'checkpoint {str(path)!r} payload crc32 must be {want:#010x}, '
                              f'found {crc:#010x} (corrupt payload)')
    return info


def load_checkpoint(path: Path, store: BankedStore, ids: npt.NDArray[np.int64]
                    ) -> tuple[CheckpointInfo, SequenceState]:
    """Verify a checkpoint, then load it into ``store`` and ``ids``.

    Nothing is written to the store unless the whole file verifies and fits.

    :param path: the file
    :param store: the destination store (same precision, capacity ≥ the saved map)
    :param ids: the landmark id array (capacity,)
    :return: the header and the saved sequence state
    :raises CheckpointError: if the file is corrupt or truncated, or of another precision,
        or holds more landmarks than the store's capacity
    """
    info = verify_checkpoint(path)
    dt = np.dtype(store.dtype)
    if info.dtype != dt.name:
        raise CheckpointError(f'checkpoint {str(path)!r} dtype must be {dt.name} (the '
                              f'configured precision), found {info.dtype}')
    if info.n_features > store.config.capacity:
        raise CheckpointError(f'checkpoint {str(path)!r} n_features must be <= capacity '
                              f'{store.config.capacity}, found {info.n_features}')
    _, offset = read_header(path)
    n, dim = info.n_features, info.dim
    wire = dt.newbyteorder('<')
    try:
        with open(path, 'rb') as f:
            f.seek(offset)
            ids_new = np.frombuffer(_read_exact(f, 8 * n, path, 'ids'), dtype='<i8')
            mu_new = np.frombuffer(_read_exact(f, dt.itemsize * dim, path, 'mu'), dtype=wire)
            S = store.Sigma
            for r0, r1 in _row_chunks(dim, dt.itemsize):
                blk = _read_exact(f, dt.itemsize * dim * (r1 - r0), path, 'Sigma')
                S[r0:r1, :dim] = np.frombuffer(blk, dtype=wire).reshape(r1 - r0, dim)
            rlen = int(info.header['sections'][3][3])
            raw = json.loads(_read_exact(f, rlen, path, 'reply').decode('utf-8'))
    except OSError as exc:
        raise CheckpointError(f'checkpoint {str(path)!r} must be readable, found {exc}') \
            from exc
    store.mu[:dim, 0] = mu_new
    store.dim = dim
    ids[:] = -1
    ids[:n] = ids_new
    if not isinstance(raw, dict):
        raise CheckpointError(f'checkpoint {str(path)!r} reply section must be a JSON object, '
                              f'found {type(raw).__name__}')
    reply = reply_from_json(raw['reply']) if raw.get('reply') is not None else None
    request = request_from_json(raw['request']) if raw.get('request') is not None else None
    h = info.header
    return info, SequenceState(h['epoch'], int(h['last_applied']), int(h['map_generation']),
                               reply, request)


class CheckpointDir:
    """A directory of numbered checkpoints with retention.

    :param directory: where the files live (created if missing)
    :param keep: how many of the newest files to retain, ≥ 1
    :raises CheckpointError: if keep < 1 or the directory cannot be created
    """

    def __init__(self, directory: Path | str, keep: int = 3) -> None:
        """Scan the directory's existing checkpoint headers."""
        if isinstance(keep, bool) or not isinstance(keep, int) or keep < 1:
            raise CheckpointError(f'keep must be an integer >= 1, not {keep!r}')
        self.directory = Path(directory)
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise CheckpointError(f'checkpoint directory {str(self.directory)!r} must be '
                                  f'creatable, found {exc}') from exc
        self.keep = keep
        self.written = 0
        self.refused: list[tuple[Path, str]] = []
        self.retained: list[CheckpointInfo] = []
        for p in list_checkpoints(self.directory)[:keep]:
            try:
                self.retained.append(read_header(p)[0])
            except CheckpointError as exc:
                self.refused.append((p, str(exc)))
        files = list_checkpoints(self.directory)
        self._next_serial = (max(_serial_of(p) or 0 for p in files) + 1) if files else 1

    def safe_seq(self, epoch: int | None) -> int:
        """Return the seq up to which every retained checkpoint covers ``epoch``.

        A restore falls back to older files when newer ones are corrupt, so the soft-core
        may only forget what even the oldest retained checkpoint holds.

        :param epoch: the soft-core epoch
        :return: the smallest last_applied over the retained files (0 if one is of another
            epoch or none exists)
        """
        if not self.retained or any(i.epoch != epoch for i in self.retained):
            return 0
        return min(i.last_applied for i in self.retained)

    def write(self, store: BankedStore, ids: npt.NDArray[np.int64], seq: SequenceState,
              accel_epoch: int) -> CheckpointInfo:
        """Write the next checkpoint and delete the ones beyond retention.

        :param store: the store
        :param ids: landmark ids
        :param seq: sequence state
        :param accel_epoch: the writer's accelerator epoch
        :return: the new file's header
        :raises CheckpointError: if it cannot be written
        """
        serial = self._next_serial
        path = self.directory / checkpoint_name(serial)
        info = write_checkpoint(path, store, ids, seq, serial=serial, accel_epoch=accel_epoch)
        self._next_serial = serial + 1
        self.written += 1
        self.retained = [info, *self.retained][:self.keep]
        for old in list_checkpoints(self.directory)[self.keep:]:
            try:
                old.unlink()
            except OSError:
                pass
        return info

    def restore(self, store: BankedStore, ids: npt.NDArray[np.int64]
                ) -> tuple[CheckpointInfo, SequenceState] | None:
        """Load the newest valid checkpoint; record the refused ones in :attr:`refused`.

        :param store: the destination store
        :param ids: the id array
        :return: header and sequence state, or None when no valid checkpoint exists
        """
        for p in list_checkpoints(self.directory):
            try:
                out = load_checkpoint(p, store, ids)
            except CheckpointError as exc:
                if all(p != q for q, _ in self.refused):
                    self.refused.append((p, str(exc)))
                continue
            self.retained = [i for i in self.retained if i.serial <= out[0].serial]
            if all(i.serial != out[0].serial for i in self.retained):
                self.retained.insert(0, out[0])
            return out
        return None

