"""Checkpoints of the accelerator's state: atomic files with a checked header and payload.

A checkpoint holds what a restarted accelerator needs to carry on exactly where the last
durable state was: the store contents (μ, the active Σ block, the landmark ids,
``n_features``), the sequence state (the soft-core epoch it follows, ``last_applied``,
``map_generation``), the reply of the last applied request (so a resend of that request
is answered with its read blocks after a restart) and the reply cache: the last requests
applied with their replies, so that a soft-core resumed from a session snapshot older than
the checkpoint (both nodes killed at once) is answered the requests it sends again as the
first time, and nothing is applied twice.

File format (version 1), all integers little-endian::

    magic        12 bytes   'EKFSLAMCKPT' and one zero byte
    header_len   uint32     length H of the header
    header       H bytes    UTF-8 JSON object (fields below; may end in spaces)
    header_crc   uint32     zlib.crc32 of the header bytes
    payload      sections in header order (below), then reply (UTF-8 JSON: the last reply
                 and its request, and ``recent``: [request, reply] pairs of the reply
                 cache, in seq order, ending at ``last_applied``; absent: none)

Header fields: ``version``, ``layout`` ('dense' when absent), ``dtype`` ('float32' /
'float64', the precision of Σ), ``capacity`` (of the writer), ``dim`` (m = 3 + 2n),
``n_features``, ``epoch`` (soft-core epoch or null), ``last_applied``, ``map_generation``,
``accel_epoch`` (of the writer), ``serial``, ``created_unix_s``, ``sections`` ([name,
dtype, shape, bytes] each), ``payload_bytes`` and ``payload_crc32`` (zlib.crc32 over the
whole payload).

Layouts (d = 2n; T(d) = d(d+1)/2):

* ``dense`` (emulate and reference backends, whose banked store keeps both triangles of Σ):
  ids int64 (n,), mu dtype (m,), Sigma dtype (m, m) row-major. The restore is
  bit-identical.
* ``packed-lower`` (host backend): ids int64 (n,), mu float64 (m,), Sigma_vv float64
  (3, 3), Sigma_vf dtype (3, d) as stored, F float64 (k, 3, 3) with k ∈ {0, 1} (the
  composed predictions not yet applied to Sigma_vf), L_v float64 (r, 3) and L_f dtype
  (r, d) with r ≤ 8 (the stacked downdates not yet applied), Sigma_ff dtype (T(d),) the
  stored lower triangle of Σ_ff, row-major (row i holds columns 0..i). The state is
  Σ_vf = F·Sigma_vf − L_vᵀL_f and Σ_ff = Sigma_ff − L_fᵀL_f: the deferred work is saved as
  it is (the pass in flight is waited for), so writing a checkpoint does not change the
  run's rounding and a restore into the host backend is bit-identical.

Either layout restores into either backend (the sections each store writes and the four
converters are in :mod:`~ekf_fpga_slam.accelerator.checkpoint_layouts`): a dense file into
the host store takes the lower triangle; a packed file into the banked store gets the
deferred work applied in float64, rounded once, and both triangles written. Σ is streamed in
blocks of ≤ 4 MiB on write and on read (no covariance-sized temporary), and written in one
pass: the header is written first with room for the checksum and rewritten at the end. Files
are named
``checkpoint-<serial:012d>.ekfckpt`` (serial grows by one per checkpoint, across restarts);
they are written to ``.<name>.tmp`` in the same directory, flushed and fsync'ed, then
``os.replace``'d into place and the directory fsync'ed, so a crash leaves either the old set
or the new file complete. The newest ``keep`` files are retained, older ones deleted.

Reading verifies magic, version, layout, header checksum, shapes against the header, the
file size (truncation) and the payload checksum before anything is written to the store; any
failure raises :class:`~ekf_fpga_slam.errors.CheckpointError` saying what must hold and what
was found. This module never imports rclpy.
"""
from __future__ import annotations

import ctypes
import dataclasses
import json
import os
import signal
import struct
import threading
import time
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from ekf_fpga_slam.accelerator.checkpoint_layouts import (
    CHUNK_BYTES,
    F64,
    I64,
    Reader,
    Section,
    dense_sections,
    dense_to_dense,
    dense_to_host,
    packed_sections,
    packed_to_dense,
    packed_to_host,
    read_exact,
    tri,
)
from ekf_fpga_slam.accelerator.config import R_DIM, S_DIM
from ekf_fpga_slam.accelerator.host_kernels import MAX_RANK
from ekf_fpga_slam.accelerator.store import BankedStore
from ekf_fpga_slam.errors import CheckpointError
from ekf_fpga_slam.protocol import (
    Augment,
    Branch,
    Delete,
    Drop,
    Join,
    Operation,
    Predict,
    Read,
    Reply,
    Request,
    Reset,
    Status,
    Update,
)

if TYPE_CHECKING:
    from ekf_fpga_slam.accelerator.host import HostSnapshot, HostStore

MAGIC = b'EKFSLAMCKPT\x00'
VERSION = 1
SUFFIX = '.ekfckpt'
PREFIX = 'checkpoint-'
_U32 = struct.Struct('<I')
_MAX_HEADER = 1 << 20
_CRC_PLACEHOLDER = 0xFFFFFFFF          # the widest crc32: the header's room for the real one
#: payload layouts: 'dense' (banked store: μ and the whole active Σ) and 'packed-lower'
#: (host store: μ and Σ_vv in float64, Σ_vf and the deferred work as stored, the lower
#: triangle of Σ_ff row-packed)
LAYOUTS = ('dense', 'packed-lower')
DENSE, PACKED = LAYOUTS


@dataclass(frozen=True)
class SequenceState:
    """The accelerator's channel state saved with the store.

    :ivar epoch: the soft-core epoch followed (None before the first request)
    :ivar last_applied: highest seq applied in that epoch
    :ivar map_generation: maps cleared by the reset service so far
    :ivar last_reply: the reply of the request ``last_applied`` (None if none)
    :ivar last_request: that request (a resend must equal it to get the reply)
    :ivar recent: the reply cache: (request, reply) of the last requests applied in
        ``epoch``, consecutive seqs ending at ``last_applied`` (empty: none)
    """

    epoch: int | None
    last_applied: int
    map_generation: int = 0
    last_reply: Reply | None = None
    last_request: Request | None = None
    recent: tuple[tuple[Request, Reply], ...] = ()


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
    :ivar layout: the payload layout, 'dense' or 'packed-lower'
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
    layout: str = 'dense'


# -- the reply as JSON ------------------------------------------------------------------------
def reply_to_json(reply: Reply) -> dict[str, Any]:
    """Return a reply as JSON-able values (floats round-trip exactly through repr).

    :param reply: the reply
    :return: field → value
    """
    out: dict[str, Any] = {
        'seq': reply.seq, 'epoch': reply.epoch, 'accel_epoch': reply.accel_epoch,
        'status': int(reply.status), 'error': reply.error, 'n_features': reply.n_features,
        'mu_v': reply.mu_v.tolist(), 'Sigma_vv': reply.Sigma_vv.tolist(),
        'read': list(reply.read), 'ids': list(reply.ids), 'mu_f': reply.mu_f.tolist(),
        'Sigma_vf': reply.Sigma_vf.tolist(), 'Sigma_ff': reply.Sigma_ff.tolist(),
        'new_index': reply.new_index, 'cycles': reply.cycles, 'emulated_s': reply.emulated_s,
        'last_applied': reply.last_applied, 'checkpoint_seq': reply.checkpoint_seq,
        'map_generation': reply.map_generation,
    }
    if reply.hypothesis:                # absent for hypothesis 0: files as they were
        out['hypothesis'] = reply.hypothesis
    return out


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
            checkpoint_seq=int(d['checkpoint_seq']), map_generation=int(d['map_generation']),
            hypothesis=int(d.get('hypothesis', 0)))
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f'the saved reply must have every Reply field, valid; '
                              f'found {exc!r}') from exc


_OPS: dict[str, type[Operation]] = {c.__name__: c for c in
                                    (Predict, Update, Augment, Read, Delete, Reset, Join,
                                     Branch, Drop)}


def request_to_json(request: Request) -> dict[str, Any]:
    """Return a request as JSON-able values.

    :param request: the request
    :return: field → value
    """
    op = request.op
    values = {f.name: (getattr(op, f.name).tolist() if isinstance(getattr(op, f.name),
                                                                   np.ndarray)
                       else getattr(op, f.name)) for f in dataclasses.fields(op)}
    out: dict[str, Any] = {'seq': request.seq, 'epoch': request.epoch,
                           'read': list(request.read),
                           'marginals': request.marginals, 'stamp_ns': request.stamp_ns,
                           'op': type(op).__name__, 'values': values}
    if request.hypothesis:              # absent for hypothesis 0: files as they were
        out['hypothesis'] = request.hypothesis
    return out


def request_from_json(d: dict[str, Any]) -> Request:
    """Rebuild a request from :func:`request_to_json` values.

    :param d: field → value
    :return: the request
    :raises CheckpointError: if a field is missing or invalid
    """
    try:
        cls = _OPS[str(d['op'])]
        values = dict(d['values'])
        if cls is Join:                 # arrays of no landmarks keep their shape
            L = len(values['mu_f'])
            values['mu_f'] = np.array(values['mu_f'], dtype=np.float64).reshape(L, S_DIM)
            values['Jf'] = np.array(values['Jf'], dtype=np.float64).reshape(L, S_DIM, R_DIM)
            values['pairs'] = tuple((int(a), int(b)) for a, b in values['pairs'])
        op = cls(**values)
        return Request(int(d['seq']), int(d['epoch']), op, tuple(int(i) for i in d['read']),
                       bool(d['marginals']), int(d['stamp_ns']), int(d.get('hypothesis', 0)))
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
                     seq: SequenceState, *, serial: int, accel_epoch: int,
                     host: HostStore | HostSnapshot | None = None) -> CheckpointInfo:
    """Write the store and the sequence state atomically to ``path``.

    Σ is streamed in blocks of at most 4 MiB (no covariance-sized temporary) in one pass:
    the checksum is computed on the way and the header, written first with room for it,
    is rewritten at the end.

    :param path: the final file name (its directory must exist)
    :param store: the banked store (μ and Σ are read from it, uncounted; with ``host`` only
        its capacity is used)
    :param ids: landmark ids (capacity,)
    :param seq: the sequence state
    :param serial: the file's serial number
    :param accel_epoch: the writer's accelerator epoch
    :param host: the host backend's store: write the 'packed-lower' layout from it (its
        deferred work is saved as it is, so the checkpoint does not change the run)
    :return: the header written
    :raises CheckpointError: if the file cannot be written
    """
    if host is None:
        layout, dim, n, dt = DENSE, store.dim, store.n_features, np.dtype(store.dtype)
        sections = dense_sections(store, ids)
    else:
        layout, dim, n, dt = PACKED, host.dim, host.n_features, np.dtype(host.dtype)
        sections = packed_sections(host, ids)
    reply_bytes = _reply_section(seq)
    sections.append(Section('reply', 'json', (len(reply_bytes),), len(reply_bytes),
                             [reply_bytes]))
    header: dict[str, Any] = {
        'version': VERSION, 'layout': layout, 'dtype': dt.name,
        'capacity': int(store.config.capacity), 'dim': dim, 'n_features': n,
        'epoch': seq.epoch, 'last_applied': seq.last_applied,
        'map_generation': seq.map_generation, 'accel_epoch': int(accel_epoch),
        'serial': int(serial), 'created_unix_s': time.time(),
        'sections': [[s.name, s.dtype, list(s.shape), s.nbytes] for s in sections],
        'payload_bytes': int(sum(s.nbytes for s in sections)),
        'payload_crc32': _CRC_PLACEHOLDER,
    }
    room = json.dumps(header, sort_keys=True).encode('utf-8')
    tmp = path.with_name(f'.{path.name}.tmp')
    try:
        with open(tmp, 'wb') as f:
            f.write(MAGIC)
            f.write(_U32.pack(len(room)))
            f.write(room)
            f.write(_U32.pack(0))
            crc = 0
            for s in sections:
                got = 0
                for chunk in s.chunks:
                    crc = zlib.crc32(chunk, crc)
                    f.write(chunk)
                    got += len(chunk)
                if got != s.nbytes:
                    raise CheckpointError(f'section {s.name} of {str(path)!r} must be '
                                          f'{s.nbytes} bytes, found {got}')
            header['payload_crc32'] = crc
            head = json.dumps(header, sort_keys=True).encode('utf-8')
            head += b' ' * (len(room) - len(head))       # the crc's digits fit the room
            f.seek(len(MAGIC) + _U32.size)
            f.write(head)
            f.write(_U32.pack(zlib.crc32(head)))
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except (OSError, CheckpointError) as exc:
        try:
            tmp.unlink()
        except OSError:
            pass
        if isinstance(exc, CheckpointError):
            raise
        raise CheckpointError(f'checkpoint {str(path)!r} must be writable, '
                              f'found {exc}') from exc
    _fsync_dir(path.parent)
    return _info(path, header)


def _reply_section(seq: SequenceState) -> bytes:
    """Return the reply section: the last reply and request, and the saved reply cache.

    Each cache entry is encoded by a call of its own and, on a writer thread, the
    interpreter is handed on after each (``time.sleep(0)``), so that the writer never keeps
    the request path waiting for more than one entry (tens of microseconds): the whole
    cache takes tens of milliseconds.
    """
    hand_on = threading.current_thread() is not threading.main_thread()
    head = json.dumps({
        'reply': reply_to_json(seq.last_reply) if seq.last_reply is not None else None,
        'request': request_to_json(seq.last_request) if seq.last_request is not None
        else None})
    recent: list[str] = []
    for q, r in seq.recent:
        recent.append(json.dumps([request_to_json(q), reply_to_json(r)]))
        if hand_on:
            time.sleep(0)
    return f'{head[:-1]}, "recent": [{", ".join(recent)}]}}'.encode()


def _info(path: Path, h: dict[str, Any]) -> CheckpointInfo:
    return CheckpointInfo(path, int(h['serial']), h['epoch'], int(h['last_applied']),
                          int(h['map_generation']), int(h['n_features']), int(h['dim']),
                          str(h['dtype']), int(h['accel_epoch']), h,
                          str(h.get('layout', DENSE)))


def _expected_sections(layout: str, n: int, dt: np.dtype[Any],
                       shapes: dict[str, list[int]]) -> list[tuple[str, str, int]]:
    """Return (name, dtype, bytes) of every section but the reply, for a layout."""
    dim, d, it = R_DIM + S_DIM * n, S_DIM * n, dt.itemsize
    if layout == DENSE:
        return [('ids', 'int64', 8 * n), ('mu', dt.name, it * dim),
                ('Sigma', dt.name, it * dim * dim)]
    k = max(0, (shapes.get('F') or [0])[0])
    r = max(0, (shapes.get('L_v') or [0])[0])
    return [('ids', 'int64', 8 * n), ('mu', 'float64', 8 * dim),
            ('Sigma_vv', 'float64', 8 * R_DIM * R_DIM), ('Sigma_vf', dt.name, it * R_DIM * d),
            ('F', 'float64', 8 * k * R_DIM * R_DIM), ('L_v', 'float64', 8 * r * R_DIM),
            ('L_f', dt.name, it * r * d), ('Sigma_ff', dt.name, it * tri(d))]


def read_header(path: Path) -> tuple[CheckpointInfo, int]:
    """Read and check a checkpoint's header (not its payload).

    :param path: the file
    :return: the header and the payload's offset in the file
    :raises CheckpointError: on a wrong magic, version, layout, header checksum,
        inconsistent shapes or a file size that does not match the header (truncated)
    """
    try:
        size = path.stat().st_size
        with open(path, 'rb') as f:
            magic = f.read(len(MAGIC))
            if magic != MAGIC:
                raise CheckpointError(f'checkpoint {str(path)!r} must start with {MAGIC!r}, '
                                      f'found {magic!r}')
            (hlen,) = _U32.unpack(read_exact(f, 4, path, 'header length'))
            if hlen > _MAX_HEADER:
                raise CheckpointError(f'checkpoint {str(path)!r} header length must be <= '
                                      f'{_MAX_HEADER}, found {hlen}')
            head = read_exact(f, hlen, path, 'header')
            (hcrc,) = _U32.unpack(read_exact(f, 4, path, 'header checksum'))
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
        layout = h.get('layout', DENSE)
        if layout not in LAYOUTS:
            raise CheckpointError(f'checkpoint {str(path)!r} layout must be one of '
                                  f'{LAYOUTS}, found {layout!r}')
        dim, n = int(h['dim']), int(h['n_features'])
        names = [str(s[0]) for s in h['sections']]
        dtypes = [str(s[1]) for s in h['sections']]
        shapes = {str(s[0]): [int(x) for x in s[2]] for s in h['sections']}
        sizes = [int(s[3]) for s in h['sections']]
        dt = np.dtype(h['dtype'])
    except CheckpointError:
        raise
    except (KeyError, TypeError, ValueError, IndexError, UnicodeDecodeError) as exc:
        raise CheckpointError(f'checkpoint {str(path)!r} header must be JSON with every '
                              f'field of version {VERSION}, found {exc!r}') from exc
    if dim != R_DIM + S_DIM * n or n < 0:
        raise CheckpointError(f'checkpoint {str(path)!r} dim must be 3 + 2 n_features = '
                              f'{R_DIM + S_DIM * n}, found {dim}')
    want = _expected_sections(layout, n, dt, shapes)
    expect = [w[2] for w in want]
    if names != [w[0] for w in want] + ['reply'] or sizes[:-1] != expect:
        raise CheckpointError(f'checkpoint {str(path)!r} sections must be '
                              f'{", ".join(w[0] for w in want)}, reply of {expect} + reply '
                              f'bytes, found {names} of {sizes}')
    if dtypes != [w[1] for w in want] + ['json']:
        raise CheckpointError(f'checkpoint {str(path)!r} section dtypes must be '
                              f'{[w[1] for w in want] + ["json"]}, found {dtypes}')
    if layout == PACKED and not (shapes['F'][0] in (0, 1)
                                 and 0 <= shapes['L_v'][0] <= MAX_RANK):
        raise CheckpointError(f'checkpoint {str(path)!r} must hold 0 or 1 F and 0..{MAX_RANK} '
                              f'rows of L_v, found {shapes["F"][0]} and {shapes["L_v"][0]}')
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
            data = f.read(min(left, CHUNK_BYTES))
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


def load_checkpoint(path: Path, store: BankedStore, ids: npt.NDArray[np.int64],
                    host: HostStore | None = None) -> tuple[CheckpointInfo, SequenceState]:
    """Verify a checkpoint, then load it into ``store`` (or ``host``) and ``ids``.

    Either layout loads into either store: a 'dense' file into the host store takes the
    lower triangle of Σ; a 'packed-lower' file into the banked store gets its deferred
    work applied in float64 and both triangles written. Nothing is written to the store
    unless the whole file verifies and fits.

    :param path: the file
    :param store: the destination banked store (same precision, capacity ≥ the saved map);
        with ``host`` it receives the mirrors the host backend keeps (μ, Σ_vv, dim)
    :param ids: the landmark id array (capacity,)
    :param host: the host backend's store, the destination of μ and Σ (None: ``store``)
    :return: the header and the saved sequence state
    :raises CheckpointError: if the file is corrupt or truncated, or of another precision,
        or holds more landmarks than the store's capacity
    """
    info = verify_checkpoint(path)
    dt = np.dtype(store.dtype if host is None else host.dtype)
    if info.dtype != dt.name:
        raise CheckpointError(f'checkpoint {str(path)!r} dtype must be {dt.name} (the '
                              f'configured precision), found {info.dtype}')
    capacity = int(store.config.capacity if host is None else host.capacity)
    if info.n_features > capacity:
        raise CheckpointError(f'checkpoint {str(path)!r} n_features must be <= capacity '
                              f'{capacity}, found {info.n_features}')
    _, offset = read_header(path)
    n, dim, d = info.n_features, info.dim, S_DIM * info.n_features
    try:
        with open(path, 'rb') as f:
            f.seek(offset)
            rd = Reader(f, path)
            ids_new = rd.array('ids', I64, n)
            if info.layout == DENSE:
                mu_new: npt.NDArray[Any] = rd.array('mu', dt, dim)
                if host is None:
                    dense_to_dense(rd, store, dim)
                else:
                    Svv, Svf = dense_to_host(rd, host, n)
                    host.load_state(n, mu_new, Svv, Svf, None, np.zeros((0, R_DIM)),
                                    np.zeros((0, d), dtype=dt))
            else:
                mu_new = rd.array('mu', F64, dim)
                Svv = rd.array('Sigma_vv', F64, R_DIM * R_DIM).reshape(R_DIM, R_DIM)
                Svf = rd.array('Sigma_vf', dt, R_DIM * d).reshape(R_DIM, d)
                k = int(info.header['sections'][4][2][0])
                F = rd.array('F', F64, k * R_DIM * R_DIM).reshape(R_DIM, R_DIM) if k \
                    else None
                r = int(info.header['sections'][5][2][0])
                Lv = rd.array('L_v', F64, r * R_DIM).reshape(r, R_DIM)
                Lf = rd.array('L_f', dt, r * d).reshape(r, d)
                if host is None:
                    packed_to_dense(rd, store, n, Svv, Svf, F, Lv, Lf)
                else:
                    packed_to_host(rd, host, n)
                    host.load_state(n, mu_new, Svv, Svf, F, Lv, Lf)
            rlen = int(info.header['sections'][-1][3])
            raw = json.loads(read_exact(f, rlen, path, 'reply').decode('utf-8'))
    except OSError as exc:
        raise CheckpointError(f'checkpoint {str(path)!r} must be readable, found {exc}') \
            from exc
    if host is not None:                           # the mirrors the host backend keeps
        store.Sigma[:R_DIM, :R_DIM] = host.Svv
        store.mu[:dim, 0] = host.mu[:dim]
    else:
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
    recent = _recent_from_json(path, raw.get('recent', []), h['epoch'], int(h['last_applied']))
    return info, SequenceState(h['epoch'], int(h['last_applied']), int(h['map_generation']),
                               reply, request, recent)


def _recent_from_json(path: Path, raw: object, epoch: int | None, last_applied: int
                      ) -> tuple[tuple[Request, Reply], ...]:
    """Rebuild and check the saved reply cache (consecutive seqs up to ``last_applied``)."""
    if not isinstance(raw, list) or not all(isinstance(e, list) and len(e) == 2 for e in raw):
        raise CheckpointError(f'checkpoint {str(path)!r} reply cache must be a list of '
                              f'[request, reply] pairs, found {str(raw)[:80]}')
    recent = tuple((request_from_json(q), reply_from_json(r)) for q, r in raw)
    first = last_applied - len(recent) + 1
    for k, (q, r) in enumerate(recent):
        if not (q.seq == r.seq == first + k and q.epoch == r.epoch == epoch):
            raise CheckpointError(
                f'checkpoint {str(path)!r} reply cache must hold seqs {first}..{last_applied} '
                f'of epoch {epoch} in order, found request {q.seq} / reply {r.seq} of epoch '
                f'{q.epoch} at position {k}')
    return recent


_PR_SET_PDEATHSIG = 1


def _die_with(parent: int) -> None:
    """In a forked writer: be killed with the parent, so no orphan renames a file later."""
    try:
        ctypes.CDLL('libc.so.6', use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
    except OSError:
        pass
    if os.getppid() != parent:
        os._exit(1)


@dataclasses.dataclass
class _Writer:
    """A checkpoint being written by a forked child (``pid``, ``fd``) or a thread."""

    pid: int | None
    serial: int
    path: Path
    fd: int
    thread: threading.Thread | None = None
    error: list[str] = dataclasses.field(default_factory=list)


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
        self._writer: _Writer | None = None
        for tmp in self.directory.glob(f'.{PREFIX}*{SUFFIX}.tmp'):
            try:
                tmp.unlink()   # a writer killed mid-write: the files it replaces are intact
            except OSError:
                pass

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
              accel_epoch: int, host: HostStore | None = None) -> CheckpointInfo:
        """Write the next checkpoint and delete the ones beyond retention.

        :param store: the store
        :param ids: landmark ids
        :param seq: sequence state
        :param accel_epoch: the writer's accelerator epoch
        :param host: the host backend's store (the state is written from it)
        :return: the new file's header
        :raises CheckpointError: if it cannot be written
        """
        self.finish_write(wait=True)
        serial = self._next_serial
        path = self.directory / checkpoint_name(serial)
        info = write_checkpoint(path, store, ids, seq, serial=serial, accel_epoch=accel_epoch,
                                host=host)
        self._next_serial = serial + 1
        self._commit(info)
        return info

    def _commit(self, info: CheckpointInfo) -> None:
        """Count a written file, retain it and delete the ones beyond retention."""
        self.written += 1
        self.retained = [info, *self.retained][:self.keep]
        for old in list_checkpoints(self.directory)[self.keep:]:
            try:
                old.unlink()
            except OSError:
                pass

    @property
    def writing(self) -> bool:
        """Whether a background write (:meth:`start_write`) is in progress."""
        return self._writer is not None

    def start_write(self, store: BankedStore, ids: npt.NDArray[np.int64], seq: SequenceState,
                    accel_epoch: int, host: HostStore | None = None) -> bool:
        """Start writing the next checkpoint in a forked child, and return at once.

        The child sees the state as it is now (the fork's copy-on-write snapshot, as Redis'
        BGSAVE) and writes it as :meth:`write` does (temporary file, fsync, atomic rename),
        while this process goes on changing its state. The child is killed with this
        process; a write cut short leaves the previous checkpoints valid. The new file
        counts (:attr:`retained`, :meth:`safe_seq`) only once :meth:`finish_write` saw it
        complete. Nothing in the state may be in flight on other threads (the host
        backend's pass: call its ``sync`` first): only the calling thread exists in the
        child.

        :param store: the store
        :param ids: landmark ids
        :param seq: sequence state
        :param accel_epoch: the writer's accelerator epoch
        :param host: the host backend's store
        :return: True when a write started, False while another one is in progress
        :raises CheckpointError: if the child cannot be started
        """
        if self._writer is not None:
            return False
        serial = self._next_serial
        path = self.directory / checkpoint_name(serial)
        parent = os.getpid()
        r, w = os.pipe()
        try:
            pid = os.fork()
        except OSError as exc:
            os.close(r)
            os.close(w)
            raise CheckpointError(f'a checkpoint writer process must start, found {exc}'
                                  ) from exc
        if pid == 0:   # the child: write, report a failure on the pipe, exit at once
            code = 0
            try:
                os.close(r)
                _die_with(parent)
                write_checkpoint(path, store, ids, seq, serial=serial,
                                 accel_epoch=accel_epoch, host=host)
            except BaseException as exc:   # everything must reach the parent
                code = 1
                try:
                    os.write(w, f'{type(exc).__name__}: {exc}'.encode()[:4000])
                except OSError:
                    pass
            finally:
                os._exit(code)
        os.close(w)
        self._writer = _Writer(pid, serial, path, r)
        self._next_serial = serial + 1
        return True

    def start_write_thread(self, store: BankedStore, ids: npt.NDArray[np.int64],
                           seq: SequenceState, accel_epoch: int,
                           snapshot: HostSnapshot) -> bool:
        """Start writing the next checkpoint from a host snapshot on a thread; return at once.

        The snapshot is a copy nobody else writes (:meth:`HostStore.begin_snapshot`), so
        the thread needs no fork and sees no copy-on-write; it writes as :meth:`write` does
        (temporary file, fsync, atomic rename), its blocks paced by ``snapshot.pace``. A
        process killed while it writes leaves the previous checkpoints valid.

        :param store: the store (its capacity is written)
        :param ids: landmark ids at the snapshot (a copy)
        :param seq: sequence state at the snapshot
        :param accel_epoch: the writer's accelerator epoch
        :param snapshot: the host store's snapshot
        :return: True when a write started, False while another one is in progress
        """
        if self._writer is not None:
            return False
        serial = self._next_serial
        path = self.directory / checkpoint_name(serial)
        wr = _Writer(None, serial, path, -1)

        def run() -> None:
            try:
                write_checkpoint(path, store, ids, seq, serial=serial,
                                 accel_epoch=accel_epoch, host=snapshot)
            except BaseException as exc:   # everything must reach the caller
                wr.error.append(f'{type(exc).__name__}: {exc}')

        wr.thread = threading.Thread(target=run, name='checkpoint-writer', daemon=True)
        wr.thread.start()
        self._writer = wr
        self._next_serial = serial + 1
        return True

    def finish_write(self, wait: bool = False) -> CheckpointInfo | None:
        """Collect the background write when it has finished (or wait for it).

        :param wait: block until it finishes
        :return: the new file's header once it is complete, else None (also when none runs)
        :raises CheckpointError: if the writer failed (its error is in the message); the
            previous checkpoints stay valid
        """
        wr = self._writer
        if wr is None:
            return None
        if wr.thread is not None:
            if wr.thread.is_alive() and not wait:
                return None
            wr.thread.join()
            self._writer = None
            if wr.error:
                raise CheckpointError(f'checkpoint {str(wr.path)!r} must be written by its '
                                      f'writer thread, which failed: {wr.error[0]}')
            info = read_header(wr.path)[0]
            self._commit(info)
            return info
        assert wr.pid is not None
        pid, status = os.waitpid(wr.pid, 0 if wait else os.WNOHANG)
        if pid == 0:
            return None
        self._writer = None
        try:
            why = os.read(wr.fd, 65536).decode('utf-8', errors='replace')
        finally:
            os.close(wr.fd)
        code = os.waitstatus_to_exitcode(status)
        if code != 0:
            raise CheckpointError(f'checkpoint {str(wr.path)!r} must be written by its writer '
                                  f'process, which exited with status {code}: '
                                  f'{why or "no message"}')
        info = read_header(wr.path)[0]
        self._commit(info)
        return info

    def restore(self, store: BankedStore, ids: npt.NDArray[np.int64],
                host: HostStore | None = None) -> tuple[CheckpointInfo, SequenceState] | None:
        """Load the newest valid checkpoint; record the refused ones in :attr:`refused`.

        :param store: the destination store
        :param ids: the id array
        :param host: the host backend's store (the state is loaded into it)
        :return: header and sequence state, or None when no valid checkpoint exists
        """
        for p in list_checkpoints(self.directory):
            try:
                out = load_checkpoint(p, store, ids, host)
            except CheckpointError as exc:
                if all(p != q for q, _ in self.refused):
                    self.refused.append((p, str(exc)))
                continue
            self.retained = [i for i in self.retained if i.serial <= out[0].serial]
            if all(i.serial != out[0].serial for i in self.retained):
                self.retained.insert(0, out[0])
            return out
        return None

