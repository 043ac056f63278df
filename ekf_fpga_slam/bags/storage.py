"""Bag storage on rosbags: rosbag2 directories with MCAP storage, bare ``.mcap`` files.

No rclpy: messages are serialised to CDR by rosbags with the ``ROS2_JAZZY`` typestore.
:func:`read_bag` yields :class:`BagMessage` (topic, type, log time, typestore message) from a
rosbag2 directory or a bare ``.mcap``; :func:`write_bag` / :class:`BagWriter` write one from
the ROS 2 Python messages that :mod:`msg_adapters` builds (or typestore messages), converted
to the typestore's classes on writing (:func:`to_typestore`). The params file that travels
with a bag (``params.yaml``) is read and written here too.
"""
from __future__ import annotations

import array
import heapq
import importlib
from collections.abc import Collection, Iterable, Iterator, Mapping
from dataclasses import dataclass
from functools import cache, lru_cache
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import yaml
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore

from ekf_fpga_slam.errors import BagError

#: The params file written into every bag directory this package creates.
PARAMS_FILE = 'params.yaml'

@lru_cache(maxsize=1)
def typestore() -> Typestore:
    """Return the ROS 2 Jazzy typestore (cached).

    :return: the typestore
    """
    return get_typestore(Stores.ROS2_JAZZY)


def msg_class(msgtype: str) -> Any:
    """Return the typestore class of a message type.

    :param msgtype: e.g. ``'nav_msgs/msg/Odometry'``
    :return: the class
    :raises BagError: if the type is not in the Jazzy typestore
    """
    try:
        return typestore().types[msgtype]
    except KeyError:
        raise BagError(f'message type must be a ROS 2 Jazzy type, not {msgtype!r}') from None


def msgtype_of(msg: Any) -> str:
    """Return a message's type name, for a typestore message or a ROS 2 Python message.

    :param msg: the message
    :return: e.g. ``'nav_msgs/msg/Odometry'``
    :raises BagError: if the object is neither
    """
    name = getattr(msg, '__msgtype__', None)
    if name is not None:
        return str(name)
    module = type(msg).__module__.split('.')
    if len(module) >= 2 and module[1] in ('msg', 'srv', 'action'):
        return f'{module[0]}/{module[1]}/{type(msg).__name__}'
    raise BagError(f'message must be a ROS 2 or typestore message, not {type(msg).__name__}')


# -- raw reading and writing ---------------------------------------------------------------
@dataclass(frozen=True)
class BagMessage:
    """One deserialised message of a bag.

    :ivar topic: topic name as recorded
    :ivar msgtype: e.g. ``'nav_msgs/msg/Odometry'``
    :ivar log_time_ns: the bag's receive/log time [ns]
    :ivar msg: the typestore message object
    """

    topic: str
    msgtype: str
    log_time_ns: int
    msg: Any



#: numpy type of each ROS 2 primitive in a numeric array field.
_NUMPY: dict[str, type[np.generic]] = {
    'boolean': np.bool_, 'octet': np.uint8, 'char': np.uint8,
    'float': np.float32, 'double': np.float64,
    'int8': np.int8, 'uint8': np.uint8, 'int16': np.int16, 'uint16': np.uint16,
    'int32': np.int32, 'uint32': np.uint32, 'int64': np.int64, 'uint64': np.uint64,
}


def to_typestore(msg: Any) -> Any:
    """Return a message in a form rosbags serialises.

    rosbags serialises ROS 2 Python messages as they are, except numeric sequences (which
    rclpy holds as ``array.array``) and ``byte`` scalars (``bytes``): a message with such a
    field, anywhere in it (``PointCloud2``, ``LaserScan``, ``DiagnosticArray``), is converted
    field by field to the typestore's class. Typestore messages, and the others, are returned
    as they are.

    :param msg: a ROS 2 Python message or a typestore message
    :return: the message to serialise
    :raises BagError: if the message is neither, or its type is not a ROS 2 Jazzy type
    """
    if getattr(msg, '__msgtype__', None) is not None:
        return msg
    msgtype = msgtype_of(msg)
    return _convert(msg, msgtype) if _needs_conversion(msgtype) else msg


def _split(ftype: str) -> tuple[str, bool, bool]:
    """Return a ROS 2 IDL field type's element type, whether it is an array, a sequence."""
    if ftype.startswith('sequence<'):
        return ftype[len('sequence<'):-1].split(',')[0].strip(), True, True
    if ftype.endswith(']'):
        return ftype[:ftype.index('[')], True, False
    return ftype, False, False


def _nested(base: str) -> str:
    pkg, name = base.split('/')
    return f'{pkg}/msg/{name}'


@cache
def _needs_conversion(msgtype: str) -> bool:
    """Whether a ROS 2 Python message type has a field rosbags cannot serialise as it is."""
    pkg, sub, name = msgtype.split('/')
    cls = getattr(importlib.import_module(f'{pkg}.{sub}'), name)
    for ftype in cls.get_fields_and_field_types().values():
        base, _, seq = _split(ftype)
        if '/' in base:
            if _needs_conversion(_nested(base)):
                return True
        elif base in _NUMPY and (seq or base in ('octet', 'char')):
            return True
    return False


def _convert(msg: Any, msgtype: str) -> Any:
    cls = msg_class(msgtype)
    return cls(**{name: _field(getattr(msg, name), ftype)
                  for name, ftype in msg.get_fields_and_field_types().items()})


def _field(value: Any, ftype: str) -> Any:
    """Convert one field's value, of ROS 2 IDL type ``ftype`` (e.g. ``sequence<uint8>``)."""
    base, many, _ = _split(ftype)
    if '/' in base:
        nested = _nested(base)
        return [_convert(v, nested) for v in value] if many else _convert(value, nested)
    dtype = _NUMPY.get(base)
    if dtype is None:
        return list(value) if many else value   # strings
    if many:
        if base == 'octet' and not isinstance(value, array.array | np.ndarray):
            return np.frombuffer(b''.join(value), dtype=np.uint8)
        return np.asarray(value, dtype=dtype)
    if isinstance(value, bytes):
        return value[0]
    if isinstance(value, str):
        return ord(value)
    return value


def norm_topic(topic: str) -> str:
    """Return a topic name without its leading ``/`` (bags record either form).

    :param topic: the topic name
    :return: the name without leading slashes
    """
    return topic.lstrip('/')


def bag_topics(path: str | Path) -> dict[str, tuple[str, int]]:
    """List a bag's topics.

    :param path: rosbag2 directory or ``.mcap`` file
    :return: topic → (message type, message count)
    :raises BagError: if the bag is missing or unreadable
    """
    p = _check_path(path)
    if p.is_dir():
        from rosbags.highlevel import AnyReader
        try:
            with AnyReader([p], default_typestore=typestore()) as reader:
                out: dict[str, tuple[str, int]] = {}
                for c in reader.connections:
                    t, n = out.get(c.topic, (c.msgtype, 0))
                    out[c.topic] = (t, n + c.msgcount)
                return out
        except Exception as exc:
            raise BagError(f'bag must be a readable rosbag2 directory, not {str(p)!r}: '
                           f'{exc}') from exc
    from mcap.reader import make_reader
    with p.open('rb') as f:
        summary = make_reader(f).get_summary()
    if summary is None:
        raise BagError(f'.mcap file must have a summary section, not {str(p)!r} without one')
    counts = summary.statistics.channel_message_counts if summary.statistics else {}
    out = {}
    for cid, ch in summary.channels.items():
        schema = summary.schemas.get(ch.schema_id)
        out[ch.topic] = (schema.name if schema else '', counts.get(cid, 0))
    return out


def _check_path(path: str | Path) -> Path:
    p = Path(path)
    if p.is_dir():
        if not (p / 'metadata.yaml').is_file():
            raise BagError(f'a rosbag2 directory must hold metadata.yaml, {str(p)!r} does not')
        return p
    if p.is_file():
        if p.suffix != '.mcap':
            raise BagError(f'a bag must be a rosbag2 directory or a .mcap file, not {str(p)!r}')
        return p
    raise BagError(f'bag must exist, {str(p)!r} does not')


def read_bag(path: str | Path, topics: Collection[str] | None = None) -> Iterator[BagMessage]:
    """Read a bag's messages in log-time order.

    Topic names match with or without the leading ``/``.

    :param path: rosbag2 directory (any storage rosbags reads) or bare ``.mcap`` file
    :param topics: only these topics (default: all)
    :return: an iterator of messages
    :raises BagError: if the bag is missing or unreadable
    """
    p = _check_path(path)
    wanted = None if topics is None else {norm_topic(t) for t in topics}
    if p.is_dir():
        yield from _read_rosbag2(p, wanted)
    else:
        yield from _read_mcap(p, wanted)


def _read_rosbag2(p: Path, wanted: set[str] | None) -> Iterator[BagMessage]:
    from rosbags.highlevel import AnyReader, AnyReaderError
    try:
        with AnyReader([p], default_typestore=typestore()) as reader:
            conns = [c for c in reader.connections
                     if wanted is None or norm_topic(c.topic) in wanted]
            if not conns:
                return
            for conn, stamp, raw in reader.messages(connections=conns):
                yield BagMessage(conn.topic, conn.msgtype, int(stamp),
                                 reader.deserialize(raw, conn.msgtype))
    except (AnyReaderError, OSError) as exc:
        raise BagError(f'bag must be a readable rosbag2 directory, not {str(p)!r}: '
                       f'{exc}') from exc


def _read_mcap(p: Path, wanted: set[str] | None) -> Iterator[BagMessage]:
    from mcap.exceptions import McapError
    from mcap.reader import make_reader
    ts = typestore()
    try:
        with p.open('rb') as f:
            reader = make_reader(f)
            for schema, channel, message in reader.iter_messages():
                if wanted is not None and norm_topic(channel.topic) not in wanted:
                    continue
                if schema is None or channel.message_encoding != 'cdr':
                    raise BagError(f'topic {channel.topic!r} must carry CDR messages with a '
                                   f'schema, not encoding {channel.message_encoding!r}')
                if schema.name not in ts.types:
                    raise BagError(f'topic {channel.topic!r} must carry a ROS 2 Jazzy type, '
                                   f'not {schema.name!r}')
                yield BagMessage(channel.topic, schema.name, int(message.log_time),
                                 ts.deserialize_cdr(message.data, schema.name))
    except McapError as exc:
        raise BagError(f'.mcap file must be readable, {str(p)!r} is not: {exc}') from exc


class BagWriter:
    """Stream messages into a new rosbag2 directory with MCAP storage (zstd chunks).

    Use as a context manager; topics are registered on first use from the message's type
    (:func:`msgtype_of`).

    :param path: the bag directory to create (must not exist)
    :param compress: zstd-compress the MCAP chunks
    """

    def __init__(self, path: str | Path, *, compress: bool = True) -> None:
        """Prepare the writer (nothing is created before :meth:`open`)."""
        self.path = Path(path)
        if self.path.exists():
            raise BagError(f'output bag must not exist yet, {str(self.path)!r} does')
        self._writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
        if compress:
            self._writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        self._conns: dict[tuple[str, str], Any] = {}
        self.counts: dict[str, int] = {}
        self._open = False

    def open(self) -> BagWriter:
        """Create the directory and open the storage.

        :return: self
        """
        self._writer.open()
        self._open = True
        return self

    def __enter__(self) -> BagWriter:
        """Open the bag."""
        return self.open()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        """Close the bag (also on error, so that what was written stays readable)."""
        self.close()

    def write(self, topic: str, stamp_ns: int, msg: Any) -> None:
        """Serialise and write one message.

        :param topic: topic name
        :param stamp_ns: log time [ns], ≥ 0
        :param msg: a typestore message or a ROS 2 Python message (:func:`to_typestore`)
        :raises BagError: if the bag is not open or the stamp is negative
        """
        if not self._open:
            raise BagError(f'bag {str(self.path)!r} must be open to write to it')
        if stamp_ns < 0:
            raise BagError(f'log time must be >= 0 ns, not {stamp_ns!r}')
        msgtype = msgtype_of(msg)
        key = (topic, msgtype)
        conn = self._conns.get(key)
        if conn is None:
            conn = self._writer.add_connection(topic, msgtype, typestore=typestore())
            self._conns[key] = conn
        self._writer.write(conn, int(stamp_ns),
                           typestore().serialize_cdr(to_typestore(msg), msgtype))
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def close(self) -> None:
        """Close the storage and write ``metadata.yaml`` (idempotent)."""
        if self._open:
            self._writer.close()
            self._open = False


def write_bag(path: str | Path, messages: Iterable[tuple[str, int, Any]], *,
              compress: bool = True) -> dict[str, int]:
    """Write (topic, log time [ns], message) triples, in the given order, into a new bag.

    :param path: the rosbag2 directory to create (MCAP storage)
    :param messages: the messages, in log-time order
    :param compress: zstd-compress the MCAP chunks
    :return: topic → message count
    :raises BagError: if the path exists
    """
    with BagWriter(path, compress=compress) as w:
        for topic, stamp, msg in messages:
            w.write(topic, stamp, msg)
    return dict(w.counts)


def merge_streams(*streams: Iterable[tuple[str, int, Any]]) -> Iterator[tuple[str, int, Any]]:
    """Merge per-topic streams, each in time order, into one time-ordered stream.

    Equal stamps keep the order of the streams as given, and each stream's own order.

    :param streams: iterables of (topic, stamp_ns, msg)
    :return: the merged iterator
    """
    def tagged(k: int, st: Iterable[tuple[str, int, Any]]
               ) -> Iterator[tuple[int, int, int, tuple[str, int, Any]]]:
        for i, s in enumerate(st):
            yield s[1], k, i, s

    for _, _, _, s in heapq.merge(*(tagged(k, st) for k, st in enumerate(streams))):
        yield s


# -- params files ----------------------------------------------------------------------------
def write_params(path: str | Path, params: Mapping[str, float | int | str | bool]) -> Path:
    """Write a ROS 2 params YAML (``/**:`` → ``ros__parameters:``).

    :param path: the file to write
    :param params: parameter name → value
    :return: the path
    """
    p = Path(path)
    clean = {k: (float(v) if isinstance(v, float | np.floating) else v) for k, v in params.items()}
    p.write_text(yaml.safe_dump({'/**': {'ros__parameters': clean}}, sort_keys=False))
    return p


def read_params(path: str | Path) -> dict[str, Any]:
    """Read the ``/**`` parameters of a ROS 2 params YAML.

    :param path: the file
    :return: parameter name → value
    :raises BagError: if the file is missing or not a params file
    """
    p = Path(path)
    if not p.is_file():
        raise BagError(f'params file must exist, {str(p)!r} does not')
    doc = yaml.safe_load(p.read_text())
    try:
        out: dict[str, Any] = dict(doc['/**']['ros__parameters'])
    except (TypeError, KeyError) as exc:
        raise BagError(f"params file must hold '/**: ros__parameters:', {str(p)!r} does "
                       'not') from exc
    return out


def params_path(bag: str | Path) -> Path:
    """Return where the params file of a bag lives (inside a rosbag2 directory).

    :param bag: a rosbag2 directory or ``.mcap`` file
    :return: ``BAG/params.yaml`` for a directory, ``FILE.params.yaml`` beside an ``.mcap``
    """
    p = Path(bag)
    if p.suffix == '.mcap':
        return p.with_suffix('.params.yaml')
    return p / PARAMS_FILE


