"""Raw (serialized CDR) bag reading and MCAP recording, for replay.

Replay never deserializes what it plays or records: it moves CDR bytes between the bag and
DDS, so a message arrives at the nodes exactly as it was stored and is recorded exactly as
the nodes published it. Pure: rosbags only, no rclpy.
"""
from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Literal

from rosbags.interfaces import Connection
from rosbags.rosbag2 import Reader, StoragePlugin, Writer

from ekf_fpga_slam.bags.storage import typestore
from ekf_fpga_slam.errors import BagError


@dataclass(frozen=True)
class RawMessage:
    """One stored message.

    :ivar topic: topic name as stored
    :ivar msgtype: e.g. ``nav_msgs/msg/Odometry``
    :ivar log_time_ns: the bag's timestamp [ns]
    :ivar data: serialized CDR bytes
    """

    topic: str
    msgtype: str
    log_time_ns: int
    data: bytes


def _open_reader(path: Path) -> Reader:
    if not path.exists():
        raise BagError(f'bag must be a rosbag2 directory or an .mcap file, {str(path)!r} does '
                       'not exist')
    if path.is_file() and path.suffix != '.mcap':
        raise BagError(f'bag file must end in .mcap, not {path.suffix!r} ({str(path)!r})')
    try:
        reader = Reader(path)
        reader.open()
    except Exception as exc:  # rosbags raises several unrelated types for a bad bag
        raise BagError(f'cannot read bag {str(path)!r}: {exc}') from exc
    return reader


def header_stamp_ns(data: bytes) -> int | None:
    """Return the header stamp of a CDR message whose first field is a std_msgs/Header.

    :param data: serialized CDR bytes (4-byte encapsulation, then ``stamp.sec`` int32 and
        ``stamp.nanosec`` uint32)
    :return: sec * 10⁹ + nanosec [ns], or None when ``data`` is too short
    """
    if len(data) < 12:
        return None
    order: Literal['little', 'big'] = 'little' if data[1] & 1 else 'big'
    sec = int.from_bytes(data[4:8], order, signed=True)
    return sec * 1_000_000_000 + int.from_bytes(data[8:12], order)


def read_raw(path: Path, topics: Iterable[str]) -> Iterator[RawMessage]:
    """Yield the messages of ``topics`` in the bag's time order, as CDR bytes.

    :param path: rosbag2 directory or .mcap file
    :param topics: topic names to read (others are skipped)
    :return: an iterator of messages
    :raises BagError: if the bag cannot be read or lacks every one of ``topics``
    """
    wanted = set(topics)
    reader = _open_reader(path)
    try:
        conns = [c for c in reader.connections if c.topic in wanted]
        if not conns:
            have = sorted({c.topic for c in reader.connections})
            raise BagError(f'bag {str(path)!r} must hold at least one of {sorted(wanted)}, '
                           f'it has {have}')
        for conn, t, data in reader.messages(connections=conns):
            yield RawMessage(conn.topic, conn.msgtype, int(t), bytes(data))
    finally:
        reader.close()


class RawRecorder:
    """Write CDR messages into a new rosbag2 directory with MCAP storage.

    :param path: output directory; must not exist yet
    :raises BagError: if ``path`` exists
    """

    def __init__(self, path: Path) -> None:
        """Create the writer (the directory appears on :meth:`open`)."""
        if path.exists():
            raise BagError(f'output bag must not exist yet, {str(path)!r} does')
        self.path = path
        self._writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
        self._conns: dict[str, Connection] = {}
        self.counts: dict[str, int] = {}

    def open(self) -> RawRecorder:
        """Open the bag for writing.

        :return: self
        """
        self._writer.open()
        return self

    def add_topic(self, topic: str, msgtype: str) -> None:
        """Declare a topic before writing to it.

        :param topic: topic name
        :param msgtype: e.g. ``geometry_msgs/msg/PoseWithCovarianceStamped``
        """
        self._conns[topic] = self._writer.add_connection(topic, msgtype, typestore=typestore())
        self.counts[topic] = 0

    def write(self, topic: str, log_time_ns: int, data: bytes) -> None:
        """Append one message.

        :param topic: a declared topic
        :param log_time_ns: timestamp [ns]
        :param data: CDR bytes
        :raises BagError: if the topic was not declared
        """
        conn = self._conns.get(topic)
        if conn is None:
            raise BagError(f'topic must be declared with add_topic first, not {topic!r}')
        self._writer.write(conn, log_time_ns, data)
        self.counts[topic] += 1

    def close(self) -> None:
        """Finish the bag (writes metadata.yaml)."""
        self._writer.close()

    def __enter__(self) -> RawRecorder:
        """Open on entering a with block."""
        return self.open()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        """Close on leaving a with block."""
        self.close()
