"""The offload channel's encoding: protocol values ⇄ ``std_msgs/msg/Float64MultiArray``.

Each ``layout.dim`` entry is one named field: ``label`` is the field name, ``size`` its
element count and ``stride`` equals ``size``; ``data`` is the concatenation of the fields in
``dim`` order (``layout.data_offset`` is 0). Matrices are row-major. Integers travel as
float64 and are exact below 2**53; a time stamp travels as ``stamp_sec`` and
``stamp_nanosec`` so that Unix-epoch nanoseconds stay exact. The reply's error text travels
as its UTF-8 bytes, one byte per element of the field ``error``.

A :class:`~ekf_fpga_slam.protocol.Request` carries the fields ``op`` (an
:class:`~ekf_fpga_slam.protocol.OpCode`), ``seq``, ``epoch``, ``stamp_sec``,
``stamp_nanosec``, ``marginals`` (0/1), ``read`` (k indices), followed by the operation's
own fields (see :data:`OP_FIELDS`), then ``hypothesis`` (the hypothesis slot addressed)
only when it is not 0 (:data:`OPTIONAL_REQUEST_FIELDS`), so a single-hypothesis request is
encoded exactly as before hypothesis slots existed. A
:class:`~ekf_fpga_slam.protocol.Reply` carries the fields of :data:`REPLY_FIELDS`, then
those of :data:`SPARSE_REPLY_FIELDS` when not 0. A decoder takes the fields of
:data:`OPTIONAL_REPLY_FIELDS` as 0 when they are absent; of a request, those of
:data:`OPTIONAL_OP_FIELDS` and :data:`OPTIONAL_REQUEST_FIELDS` with their defaults.

Decoding validates everything (labels known and not repeated, sizes matching the data and
the operation's shapes, integers integral and in range, values finite, a known operation)
and raises :class:`~msg_adapters.errors.FieldError` or
:class:`~msg_adapters.errors.UnknownOperationError` naming the field.
"""
from __future__ import annotations

import array
import math
from collections.abc import Mapping

import numpy as np
import numpy.typing as npt
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from ekf_fpga_slam.errors import ProtocolError
from ekf_fpga_slam.protocol import (
    Augment,
    Branch,
    Delete,
    Drop,
    Join,
    OpCode,
    Operation,
    Predict,
    Read,
    Reply,
    Request,
    Reset,
    Status,
    Update,
)
from msg_adapters.cdr import float64_multiarray_cdr
from msg_adapters.errors import (
    FieldError,
    FieldTypeError,
    IndexRangeError,
    LayoutError,
    NonFiniteError,
    RangeError,
    ShapeError,
    UnknownOperationError,
)

Array = npt.NDArray[np.float64]

#: Largest magnitude an integer field may have: float64 represents integers exactly below it.
MAX_EXACT_INT = 2 ** 53

#: Fields every request carries, before the operation's own fields.
REQUEST_FIELDS: tuple[str, ...] = (
    'op', 'seq', 'epoch', 'stamp_sec', 'stamp_nanosec', 'marginals', 'read')

#: The operation-specific fields and their element counts (None: integer scalar; 0: as
#: many as the operation holds, a Join's per-landmark fields and its index pairs).
OP_FIELDS: dict[OpCode, tuple[tuple[str, int | None], ...]] = {
    OpCode.PREDICT: (('mu_v', 3), ('F', 9), ('Q', 9), ('Qf', 1)),
    OpCode.UPDATE: (('index', None), ('nu', 2), ('Hv', 6), ('Hf', 4), ('R', 4)),
    OpCode.AUGMENT: (('landmark_id', None), ('mu_f', 2), ('Gv', 6), ('Gz', 4), ('R', 4)),
    OpCode.READ: (),
    OpCode.DELETE: (('index', None),),
    OpCode.RESET: (('mu_v', 3), ('Sigma_vv', 9)),
    OpCode.JOIN: (('mu_b', 3), ('Jb', 9), ('Jr', 9), ('mu_f', 0), ('Jf', 0), ('Rot', 4),
                  ('pairs', 0)),
    OpCode.BRANCH: (('src', None), ('dst', None)),
    OpCode.DROP: (('slot', None),),
}

#: Request fields an encoder writes only when they differ from their default (so that the
#: single-hypothesis stream is what it was before they existed), last, and a decoder takes
#: as the default when absent.
OPTIONAL_REQUEST_FIELDS: dict[str, int] = {'hypothesis': 0}

#: Operation fields a decoder accepts as absent (an older encoder), with their value then.
OPTIONAL_OP_FIELDS: dict[str, float] = {'Qf': 0.0}

#: Fields of a reply, in order.
REPLY_FIELDS: tuple[str, ...] = (
    'seq', 'epoch', 'accel_epoch', 'status', 'n_features', 'new_index', 'cycles',
    'last_applied', 'emulated_s', 'error', 'mu_v', 'Sigma_vv', 'read', 'ids', 'mu_f',
    'Sigma_vf', 'Sigma_ff', 'checkpoint_seq', 'map_generation')

#: Reply fields a decoder accepts as absent (an older encoder), with their value then.
OPTIONAL_REPLY_FIELDS: dict[str, int] = {'checkpoint_seq': 0, 'map_generation': 0,
                                         'hypothesis': 0}

#: Reply fields an encoder writes only when they differ from their default, last.
SPARSE_REPLY_FIELDS: tuple[str, ...] = ('hypothesis',)

_NS = 1_000_000_000


# -- building messages ---------------------------------------------------------------------
def _pack(fields: list[tuple[str, Array]]) -> Float64MultiArray:
    """Concatenate named 1-D float64 arrays into one self-describing message."""
    msg = Float64MultiArray()
    msg.layout.data_offset = 0
    msg.layout.dim = [MultiArrayDimension(label=name, size=int(a.size), stride=int(a.size))
                      for name, a in fields]
    data = np.concatenate([a.ravel() for _, a in fields]) if fields else np.zeros(0)
    msg.data = array.array('d', np.ascontiguousarray(data, dtype=np.float64).tobytes())
    return msg


def _scalar(value: float) -> Array:
    return np.array([value], dtype=np.float64)


def _ints(values: tuple[int, ...]) -> Array:
    return np.asarray(values, dtype=np.float64).reshape(-1)


def request_to_msg(request: Request) -> Float64MultiArray:
    """Encode a request.

    :param request: the protocol request (already validated on construction)
    :return: the message
    :raises FieldError: if the stamp is too large to encode
    """
    return _pack(_request_fields(request))


def request_to_cdr(request: Request) -> bytes:
    """Encode a request as the CDR bytes of :func:`request_to_msg` (to publish as is).

    :param request: the protocol request (already validated on construction)
    :return: the serialised message
    :raises FieldError: if the stamp is too large to encode
    """
    return float64_multiarray_cdr(_request_fields(request))


def _request_fields(request: Request) -> list[tuple[str, Array]]:
    """Return a request's named fields, in order."""
    sec, nsec = divmod(request.stamp_ns, _NS)
    if sec >= MAX_EXACT_INT:
        raise FieldError(f'stamp_ns must be < {MAX_EXACT_INT * _NS}, not {request.stamp_ns!r}')
    op = request.op
    fields: list[tuple[str, Array]] = [
        ('op', _scalar(int(op.code))),
        ('seq', _scalar(request.seq)),
        ('epoch', _scalar(request.epoch)),
        ('stamp_sec', _scalar(sec)),
        ('stamp_nanosec', _scalar(nsec)),
        ('marginals', _scalar(1.0 if request.marginals else 0.0)),
        ('read', _ints(request.read)),
    ]
    for name, size in OP_FIELDS[op.code]:
        value = getattr(op, name)
        fields.append((name, _scalar(value) if size is None else np.asarray(value).ravel()))
    for name, default in OPTIONAL_REQUEST_FIELDS.items():
        if getattr(request, name) != default:
            fields.append((name, _scalar(getattr(request, name))))
    return fields


def reply_to_msg(reply: Reply) -> Float64MultiArray:
    """Encode a reply.

    :param reply: the protocol reply
    :return: the message
    """
    return _pack(_reply_fields(reply))


def reply_to_cdr(reply: Reply) -> bytes:
    """Encode a reply as the CDR bytes of :func:`reply_to_msg` (to publish as is).

    :param reply: the protocol reply
    :return: the serialised message
    """
    return float64_multiarray_cdr(_reply_fields(reply))


def _reply_fields(reply: Reply) -> list[tuple[str, Array]]:
    """Return a reply's named fields, in order."""
    err = np.frombuffer(reply.error.encode('utf-8'), dtype=np.uint8).astype(np.float64)
    fields: list[tuple[str, Array]] = [
        ('seq', _scalar(reply.seq)),
        ('epoch', _scalar(reply.epoch)),
        ('accel_epoch', _scalar(reply.accel_epoch)),
        ('status', _scalar(int(reply.status))),
        ('n_features', _scalar(reply.n_features)),
        ('new_index', _scalar(reply.new_index)),
        ('cycles', _scalar(reply.cycles)),
        ('last_applied', _scalar(reply.last_applied)),
        ('emulated_s', _scalar(reply.emulated_s)),
        ('error', err),
        ('mu_v', reply.mu_v.ravel()),
        ('Sigma_vv', reply.Sigma_vv.ravel()),
        ('read', _ints(reply.read)),
        ('ids', _ints(reply.ids)),
        ('mu_f', reply.mu_f.ravel()),
        ('Sigma_vf', reply.Sigma_vf.ravel()),
        ('Sigma_ff', reply.Sigma_ff.ravel()),
        ('checkpoint_seq', _scalar(reply.checkpoint_seq)),
        ('map_generation', _scalar(reply.map_generation)),
    ]
    fields.extend((name, _scalar(getattr(reply, name))) for name in SPARSE_REPLY_FIELDS
                  if getattr(reply, name) != OPTIONAL_REPLY_FIELDS[name])
    return fields


# -- reading messages ----------------------------------------------------------------------
class _Fields:
    """The named fields of a Float64MultiArray, validated against its data."""

    def __init__(self, msg: object, what: str) -> None:
        if not isinstance(msg, Float64MultiArray):
            raise FieldError(f'{what} must be a std_msgs/msg/Float64MultiArray, '
                             f'not {type(msg).__name__}')
        if msg.layout.data_offset != 0:
            raise LayoutError(f'layout.data_offset must be 0, not {msg.layout.data_offset!r}')
        data = np.frombuffer(msg.data, dtype=np.float64) if len(msg.data) else np.zeros(0)
        self.what = what
        self.slices: dict[str, Array] = {}
        start = 0
        for dim in msg.layout.dim:
            label = dim.label
            if label in self.slices:
                raise FieldTypeError(f'{what} field labels must be unique, {label!r} repeats')
            if dim.stride != dim.size:
                raise LayoutError(f'{what} field {label!r} stride must equal its size '
                                  f'{dim.size}, not {dim.stride}')
            self.slices[label] = data[start:start + dim.size]
            start += dim.size
        if start != data.size:
            raise LayoutError(f'{what} data must hold the sum of layout.dim sizes = {start} '
                             f'elements, not {data.size}')
        self.all_finite = bool(np.isfinite(data).all())

    def check_labels(self, allowed: set[str]) -> None:
        extra = sorted(set(self.slices) - allowed)
        if extra:
            raise FieldTypeError(f'{self.what} fields must be among {sorted(allowed)}, '
                             f'not {extra!r}')

    def raw(self, name: str) -> Array:
        try:
            return self.slices[name]
        except KeyError:
            raise FieldTypeError(f'{self.what} must have the field {name!r}; it has '
                             f'{list(self.slices)}') from None

    def floats(self, name: str, shape: tuple[int, ...]) -> Array:
        a = self.raw(name)
        size = math.prod(shape)
        if a.size != size:
            raise ShapeError(f'{self.what} field {name!r} must have {size} elements '
                             f'(shape {shape}), not {a.size}')
        if not self.all_finite and not np.all(np.isfinite(a)):
            raise NonFiniteError(f'{self.what} field {name!r} must be finite, '
                                 f'not {a.tolist()!r}')
        return a.reshape(shape).copy()

    def ints(self, name: str, *, minimum: int = 0) -> tuple[int, ...]:
        a = self.raw(name)
        if a.size <= 16:  # header fields: plain Python is faster than numpy on a few values
            vals = a.tolist()
            integral = all(math.isfinite(v) and v == math.floor(v) for v in vals)
            in_range = integral and all(minimum <= v < MAX_EXACT_INT for v in vals)
        else:
            integral = bool(np.all(np.isfinite(a)) and np.all(a == np.round(a)))
            in_range = integral and bool(a.min() >= minimum and a.max() < MAX_EXACT_INT)
            vals = a.tolist()
        if not integral:
            raise RangeError(f'{self.what} field {name!r} must hold integers, '
                             f'not {a.tolist()!r}')
        if not in_range:
            raise RangeError(f'{self.what} field {name!r} must hold integers in '
                             f'[{minimum}, 2**53), not {a.tolist()!r}')
        return tuple(int(v) for v in vals)

    def int(self, name: str, *, minimum: int = 0) -> int:
        values = self.ints(name, minimum=minimum)
        if len(values) != 1:
            raise ShapeError(f'{self.what} field {name!r} must have 1 element, '
                             f'not {len(values)}')
        return values[0]


def _op_code(fields: _Fields) -> OpCode:
    code = fields.int('op', minimum=-MAX_EXACT_INT + 1)
    try:
        return OpCode(code)
    except ValueError:
        known = ', '.join(f'{c.value} ({c.name})' for c in OpCode)
        raise UnknownOperationError(f'request field \'op\' must be one of {known}, '
                                    f'not {code!r}') from None


def _operation(code: OpCode, f: _Fields) -> Operation:
    if code is OpCode.PREDICT:
        qf = float(f.floats('Qf', (1,))[0]) if 'Qf' in f.slices else OPTIONAL_OP_FIELDS['Qf']
        return Predict(f.floats('mu_v', (3,)), f.floats('F', (3, 3)), f.floats('Q', (3, 3)),
                       qf)
    if code is OpCode.UPDATE:
        return Update(f.int('index'), f.floats('nu', (2,)), f.floats('Hv', (2, 3)),
                      f.floats('Hf', (2, 2)), f.floats('R', (2, 2)))
    if code is OpCode.AUGMENT:
        return Augment(f.int('landmark_id', minimum=-1), f.floats('mu_f', (2,)),
                       f.floats('Gv', (2, 3)), f.floats('Gz', (2, 2)), f.floats('R', (2, 2)))
    if code is OpCode.DELETE:
        return Delete(f.int('index'))
    if code is OpCode.RESET:
        return Reset(f.floats('mu_v', (3,)), f.floats('Sigma_vv', (3, 3)))
    if code is OpCode.BRANCH:
        return Branch(f.int('src'), f.int('dst'))
    if code is OpCode.DROP:
        return Drop(f.int('slot'))
    if code is OpCode.JOIN:
        n = f.raw('mu_f').size // 2
        pairs = f.ints('pairs')
        if len(pairs) % 2:
            raise ShapeError(f"request field 'pairs' must hold (global, local) pairs, "
                             f'not {len(pairs)} values')
        return Join(f.floats('mu_b', (3,)), f.floats('Jb', (3, 3)), f.floats('Jr', (3, 3)),
                    f.floats('mu_f', (n, 2)), f.floats('Jf', (n, 2, 3)), f.floats('Rot', (2, 2)),
                    tuple(zip(pairs[0::2], pairs[1::2], strict=True)))
    return Read()


def request_header(msg: object) -> tuple[int, int] | None:
    """Read only ``(seq, epoch)`` from a request, for answering a malformed one.

    :param msg: a message that should be a request
    :return: ``(seq, epoch)`` when both fields are readable, else None
    """
    try:
        f = _Fields(msg, 'request')
        return f.int('seq'), f.int('epoch')
    except FieldError:
        return None


def msg_to_request(msg: object, *, max_index: int | None = None) -> Request:
    """Decode and validate a request.

    :param msg: a ``Float64MultiArray`` built by :func:`request_to_msg`
    :param max_index: when given, feature indices (``index``, ``read``) must be below it
    :return: the request
    :raises FieldError: naming the field that is missing, mis-sized, non-integral,
        non-finite or out of range
    :raises UnknownOperationError: if ``op`` is not a known :class:`OpCode`
    """
    f = _Fields(msg, 'request')
    code = _op_code(f)
    own = OP_FIELDS[code]
    f.check_labels(set(REQUEST_FIELDS) | set(OPTIONAL_REQUEST_FIELDS)
                   | {name for name, _ in own})
    seq = f.int('seq', minimum=1)
    epoch = f.int('epoch')
    sec = f.int('stamp_sec')
    nsec = f.int('stamp_nanosec')
    if nsec >= _NS:
        raise RangeError(f"request field 'stamp_nanosec' must be < {_NS}, not {nsec!r}")
    marginals = f.int('marginals')
    if marginals > 1:
        raise RangeError(f"request field 'marginals' must be 0 or 1, not {marginals!r}")
    read = f.ints('read')
    hypothesis = f.int('hypothesis') if 'hypothesis' in f.slices \
        else OPTIONAL_REQUEST_FIELDS['hypothesis']
    try:
        op = _operation(code, f)
        if max_index is not None:
            index = getattr(op, 'index', None)
            if index is not None and index >= max_index:
                raise IndexRangeError(f"request field 'index' must be < {max_index}, "
                                 f'not {index!r}')
            bad = [i for i in read if i >= max_index]
            if bad:
                raise IndexRangeError(f"request field 'read' must hold indices < {max_index}, "
                                 f'not {bad!r}')
        return Request(seq=seq, epoch=epoch, op=op, read=read, marginals=bool(marginals),
                       stamp_ns=sec * _NS + nsec, hypothesis=hypothesis)
    except ProtocolError as exc:
        raise FieldError(f'request {exc}') from exc


def msg_to_reply(msg: object) -> Reply:
    """Decode and validate a reply.

    :param msg: a ``Float64MultiArray`` built by :func:`reply_to_msg`
    :return: the reply
    :raises FieldError: naming the field that is missing, mis-sized or invalid
    """
    f = _Fields(msg, 'reply')
    f.check_labels(set(REPLY_FIELDS) | set(SPARSE_REPLY_FIELDS))
    status_code = f.int('status')
    try:
        status = Status(status_code)
    except ValueError:
        raise RangeError(f"reply field 'status' must be one of {[s.value for s in Status]}, "
                         f'not {status_code!r}') from None
    err_bytes = f.ints('error')
    if any(b > 255 for b in err_bytes):
        raise RangeError(f"reply field 'error' must hold bytes 0..255, not {err_bytes!r}")
    try:
        error = bytes(err_bytes).decode('utf-8')
    except UnicodeDecodeError as exc:
        raise FieldError(f"reply field 'error' must be UTF-8, not {bytes(err_bytes)!r}") from exc
    read = f.ints('read')
    k = len(read)
    ids = f.ints('ids', minimum=-1)
    if len(ids) != k:
        raise ShapeError(f"reply field 'ids' must have {k} elements (one per read index), "
                         f'not {len(ids)}')
    extra = {name: f.int(name) if name in f.slices else default
             for name, default in OPTIONAL_REPLY_FIELDS.items()}
    kk = f.raw('Sigma_vf').size // 6
    if kk not in (0, k):
        raise ShapeError(f"reply field 'Sigma_vf' must have 0 or {6 * k} elements, "
                         f"not {f.raw('Sigma_vf').size}")
    try:
        return Reply(
            seq=f.int('seq'), epoch=f.int('epoch'), accel_epoch=f.int('accel_epoch'),
            status=status, error=error, n_features=f.int('n_features'),
            mu_v=f.floats('mu_v', (3,)), Sigma_vv=f.floats('Sigma_vv', (3, 3)),
            read=read, ids=ids, mu_f=f.floats('mu_f', (k, 2)),
            Sigma_vf=f.floats('Sigma_vf', (kk, 3, 2)),
            Sigma_ff=f.floats('Sigma_ff', (kk, 2, 2)),
            new_index=f.int('new_index', minimum=-1), cycles=f.int('cycles'),
            emulated_s=float(f.floats('emulated_s', (1,))[0]),
            last_applied=f.int('last_applied'), checkpoint_seq=extra['checkpoint_seq'],
            map_generation=extra['map_generation'], hypothesis=extra['hypothesis'])
    except ProtocolError as exc:
        raise FieldError(f'reply {exc}') from exc


def field_sizes(msg: Float64MultiArray) -> Mapping[str, int]:
    """Return the field name → element count map of an offload message (for logging).

    :param msg: an offload message
    :return: label → size
    """
    return {d.label: int(d.size) for d in msg.layout.dim}
