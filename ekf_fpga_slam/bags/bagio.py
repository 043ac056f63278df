"""Bag I/O on rosbags: rosbag2 directories with MCAP storage, bare ``.mcap`` files.

No rclpy: messages are serialised to CDR by rosbags with the ``ROS2_JAZZY`` typestore. Messages
are built by :mod:`msg_adapters` (the one place that constructs them; rosbags serialises those
ROS 2 Python messages as they are), except the two whose arrays rosbags needs as numpy
(``PointCloud2``, ``DiagnosticArray``), built here from the typestore's classes.
Three layers, each usable alone:

- raw: :func:`read_bag` yields :class:`BagMessage` (topic, type, log time, message) from a
  rosbag2 directory or a bare ``.mcap``; :func:`write_bag` / :class:`BagWriter` write one.
- messages: builders and parsers for the types the package uses (``Odometry``,
  ``PointCloud2`` from/to numpy structured arrays, ``PoseWithCovarianceStamped``, ``Path``,
  ``DiagnosticArray``).
- streams: :class:`InputBag` (odometry, detection frames, ground truth) and
  :class:`Estimates` (``slam/pose``, ``slam/landmarks``, ``/diagnostics``) with
  ``write_input_bag``/``read_input_bag`` and ``write_estimate_bag``/``read_estimate_bag``.
"""
from __future__ import annotations

import heapq
import itertools
from collections.abc import Collection, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import numpy.typing as npt
import yaml
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore

from ekf_fpga_slam.errors import BagError
from ekf_fpga_slam.models import wrap_angles
from msg_adapters.clouds import cloud_to_array, pack_points
from msg_adapters.errors import FieldError
from msg_adapters.geometry import (
    odom_poses,
    odometry_msg,
    path_from_poses,
    pose_from_msg,
    pose_with_covariance,
    quaternion_to_yaw,
)

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

# -- topic names (interfaces.md) -----------------------------------------------------------
ODOM = 'odom'
LANDMARKS = 'landmarks'
GT_ODOM = 'ground_truth/odom'
GT_LANDMARKS = 'ground_truth/landmarks'
SLAM_POSE = 'slam/pose'
SLAM_PATH = 'slam/path'
SLAM_LANDMARKS = 'slam/landmarks'
DIAGNOSTICS = '/diagnostics'
#: the accelerator's per-iteration timing (DiagnosticArray); older runs have it on
#: /diagnostics, which is read too
TIMING = 'accelerator/timing'

ODOMETRY_T = 'nav_msgs/msg/Odometry'
POINTCLOUD2_T = 'sensor_msgs/msg/PointCloud2'
POSE_COV_T = 'geometry_msgs/msg/PoseWithCovarianceStamped'
PATH_T = 'nav_msgs/msg/Path'
DIAGNOSTIC_ARRAY_T = 'diagnostic_msgs/msg/DiagnosticArray'

#: The params file written into every bag directory this module creates.
PARAMS_FILE = 'params.yaml'

#: PointField datatype → numpy type letter and size.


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


def _norm(topic: str) -> str:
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
    wanted = None if topics is None else {_norm(t) for t in topics}
    if p.is_dir():
        yield from _read_rosbag2(p, wanted)
    else:
        yield from _read_mcap(p, wanted)


def _read_rosbag2(p: Path, wanted: set[str] | None) -> Iterator[BagMessage]:
    from rosbags.highlevel import AnyReader, AnyReaderError
    try:
        with AnyReader([p], default_typestore=typestore()) as reader:
            conns = [c for c in reader.connections if wanted is None or _norm(c.topic) in wanted]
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
                if wanted is not None and _norm(channel.topic) not in wanted:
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
        :param msg: a typestore message or a ROS 2 Python message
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
        self._writer.write(conn, int(stamp_ns), typestore().serialize_cdr(msg, msgtype))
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


# -- message builders and parsers -----------------------------------------------------------
def ns_to_time(ns: int) -> Any:
    """Return a ``builtin_interfaces/msg/Time`` for a stamp in ns.

    :param ns: nanoseconds since the epoch, ≥ 0
    :return: the Time message
    """
    sec, nsec = divmod(int(ns), 1_000_000_000)
    return msg_class('builtin_interfaces/msg/Time')(sec=sec, nanosec=nsec)


def time_to_ns(t: Any) -> int:
    """Return the ns of a ``builtin_interfaces/msg/Time``.

    :param t: the Time message
    :return: nanoseconds
    """
    return int(t.sec) * 1_000_000_000 + int(t.nanosec)


def header(stamp_ns: int, frame_id: str) -> Any:
    """Build a ``std_msgs/msg/Header``.

    :param stamp_ns: stamp [ns]
    :param frame_id: frame
    :return: the Header
    """
    return msg_class('std_msgs/msg/Header')(stamp=ns_to_time(stamp_ns), frame_id=frame_id)


def pointcloud2_msg(stamp_ns: int, frame_id: str, points: np.ndarray[Any, Any]) -> Any:
    """Build a bag's ``sensor_msgs/msg/PointCloud2`` from a 1-D numpy structured array.

    The layout is :func:`msg_adapters.clouds.pack_points`'; the message is the typestore's
    (its ``data`` a numpy array, as rosbags serialises it).

    :param stamp_ns: stamp [ns]
    :param frame_id: frame
    :param points: structured array, fields of int8…float64
    :return: the message
    :raises BagError: if the array is not a 1-D structured array of supported scalars
    """
    try:
        packed = pack_points(points)
    except FieldError as exc:
        raise BagError(str(exc)) from None
    T = typestore().types
    fields = [T['sensor_msgs/msg/PointField'](name=n, offset=o, datatype=d, count=1)
              for n, o, d in packed.fields]
    return T[POINTCLOUD2_T](
        header=header(stamp_ns, frame_id), height=1, width=packed.width, fields=fields,
        is_bigendian=False, point_step=packed.point_step,
        row_step=packed.point_step * packed.width, data=packed.data.copy(), is_dense=True)


def pointcloud2_array(msg: Any) -> np.ndarray[Any, Any]:
    """Return a bag's PointCloud2 points as a 1-D structured array (one field per PointField).

    :param msg: the PointCloud2 message
    :return: structured array of width × height points
    :raises BagError: if the cloud's layout is malformed (see
        :func:`msg_adapters.clouds.cloud_to_array`)
    """
    try:
        return cloud_to_array(msg)
    except FieldError as exc:
        raise BagError(f'PointCloud2 must be well-formed: {exc}') from None


def diagnostic_array_msg(stamp_ns: int,
                         statuses: Sequence[tuple[str, int, str, Mapping[str, str]]]) -> Any:
    """Build a ``diagnostic_msgs/msg/DiagnosticArray``.

    :param stamp_ns: stamp [ns]
    :param statuses: (name, level 0..3, message, key → value) per status
    :return: the message
    """
    T = typestore().types
    kv = T['diagnostic_msgs/msg/KeyValue']
    st = [T['diagnostic_msgs/msg/DiagnosticStatus'](
        level=int(level), name=name, message=message, hardware_id='',
        values=[kv(key=str(k), value=str(v)) for k, v in values.items()])
        for name, level, message, values in statuses]
    return T[DIAGNOSTIC_ARRAY_T](header=header(stamp_ns, ''), status=st)


# -- streams -------------------------------------------------------------------------------
def _empty_f(n: int = 0, *shape: int) -> FloatArray:
    return np.zeros((n, *shape), dtype=np.float64)


@dataclass
class OdomSeries:
    """Odometry inputs: (v, ω) held from each stamp to the next.

    :ivar stamps: (n,) int64 [ns], non-decreasing (equal stamps keep their order)
    :ivar v: (n,) [m/s]
    :ivar omega: (n,) [rad/s]
    """

    stamps: IntArray
    v: FloatArray
    omega: FloatArray

    def __len__(self) -> int:
        """Return the number of samples."""
        return int(self.stamps.size)


@dataclass
class DetectionFrame:
    """One sensor frame of point detections in the sensor frame.

    :ivar stamp_ns: stamp [ns]
    :ivar xy: (k, 2) float64 positions in the sensor frame [m]
    :ivar ids: (k,) int64 landmark ids (−1 unknown)
    :ivar frame_id: the sensor frame name
    """

    stamp_ns: int
    xy: FloatArray
    ids: IntArray
    frame_id: str = 'sensor'

    @property
    def ranges(self) -> FloatArray:
        """Ranges [m] (k,)."""
        return np.asarray(np.hypot(self.xy[:, 0], self.xy[:, 1]), dtype=np.float64)

    @property
    def bearings(self) -> FloatArray:
        """Bearings [rad] (k,), counter-clockwise positive."""
        return np.asarray(np.arctan2(self.xy[:, 1], self.xy[:, 0]), dtype=np.float64)

    @staticmethod
    def from_range_bearing(stamp_ns: int, r: FloatArray, b: FloatArray, ids: IntArray,
                           frame_id: str = 'sensor') -> DetectionFrame:
        """Build a frame from range-bearing measurements.

        :param stamp_ns: stamp [ns]
        :param r: ranges (k,)
        :param b: bearings (k,)
        :param ids: ids (k,)
        :param frame_id: sensor frame
        :return: the frame
        """
        r = np.asarray(r, dtype=np.float64)
        b = np.asarray(b, dtype=np.float64)
        xy = np.stack([r * np.cos(b), r * np.sin(b)], axis=1).reshape(-1, 2)
        return DetectionFrame(int(stamp_ns), xy, np.asarray(ids, dtype=np.int64), frame_id)


@dataclass
class PoseSeries:
    """A stamped pose stream (x, y, yaw), optionally with 3×3 covariances.

    :ivar stamps: (n,) int64 [ns]
    :ivar poses: (n, 3)
    :ivar cov: (n, 3, 3) or None
    """

    stamps: IntArray
    poses: FloatArray
    cov: FloatArray | None = None

    def __len__(self) -> int:
        """Return the number of poses."""
        return int(self.stamps.size)


def interpolate_poses(truth: PoseSeries, stamps: IntArray
                      ) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
    """Interpolate true poses at stamps (linear in x, y and unwrapped yaw).

    :param truth: the true pose stream (stamps non-decreasing)
    :param stamps: (m,) query stamps [ns]
    :return: (m, 3) poses and an (m,) bool mask of stamps within the truth's time span
    :raises BagError: if the truth has fewer than 2 poses
    """
    if len(truth) < 2:
        raise BagError(f'ground truth must hold >= 2 poses, not {len(truth)}')
    t0 = int(truth.stamps[0])
    tt = (truth.stamps - t0).astype(np.float64)
    q = (np.asarray(stamps, dtype=np.int64) - t0).astype(np.float64)
    yaw = np.unwrap(truth.poses[:, 2])
    out = np.stack([np.interp(q, tt, truth.poses[:, 0]), np.interp(q, tt, truth.poses[:, 1]),
                    wrap_angles(np.interp(q, tt, yaw))], axis=1)
    valid = (q >= tt[0]) & (q <= tt[-1])
    return out, valid


@dataclass
class LandmarkMap:
    """Landmark positions in ``map`` with ids and optional 2×2 covariances.

    :ivar ids: (m,) int64
    :ivar xy: (m, 2)
    :ivar cov: (m, 2, 2) or None
    """

    ids: IntArray
    xy: FloatArray
    cov: FloatArray | None = None

    def __len__(self) -> int:
        """Return the number of landmarks."""
        return int(self.ids.size)


@dataclass
class InputBag:
    """What a SLAM input bag holds: the inputs and (optionally) the ground truth.

    :ivar odom: the ``odom`` samples
    :ivar frames: the ``landmarks`` frames, in time order
    :ivar truth: ``ground_truth/odom`` poses (and true v, ω in the bag's twist), or None
    :ivar truth_map: ``ground_truth/landmarks`` (the last message), or None
    """

    odom: OdomSeries
    frames: list[DetectionFrame]
    truth: PoseSeries | None = None
    truth_map: LandmarkMap | None = None


def detection_points(frame: DetectionFrame, with_ids: bool = True) -> np.ndarray[Any, Any]:
    """Return a frame's detections as the ``landmarks`` PointCloud2 structured array.

    :param frame: the frame
    :param with_ids: include the INT32 ``id`` field
    :return: structured array x, y, z (float32) [, id (int32)]
    """
    fields: list[tuple[str, str]] = [('x', '<f4'), ('y', '<f4'), ('z', '<f4')]
    if with_ids:
        fields.append(('id', '<i4'))
    pts = np.zeros(frame.xy.shape[0], dtype=fields)
    pts['x'] = frame.xy[:, 0]
    pts['y'] = frame.xy[:, 1]
    if with_ids:
        pts['id'] = frame.ids
    return pts


def map_points(m: LandmarkMap, z: float = 0.0) -> np.ndarray[Any, Any]:
    """Return a map as a PointCloud2 structured array x y z id [cov_xx cov_xy cov_yy].

    :param m: the map
    :param z: the z to write
    :return: structured array (float32 coordinates, int32 id, float32 covariances)
    """
    fields: list[tuple[str, str]] = [('x', '<f4'), ('y', '<f4'), ('z', '<f4'), ('id', '<i4')]
    if m.cov is not None:
        fields += [('cov_xx', '<f4'), ('cov_xy', '<f4'), ('cov_yy', '<f4')]
    pts = np.zeros(len(m), dtype=fields)
    pts['x'] = m.xy[:, 0]
    pts['y'] = m.xy[:, 1]
    pts['z'] = z
    pts['id'] = m.ids
    if m.cov is not None:
        pts['cov_xx'] = m.cov[:, 0, 0]
        pts['cov_xy'] = m.cov[:, 0, 1]
        pts['cov_yy'] = m.cov[:, 1, 1]
    return pts


def map_from_points(pts: np.ndarray[Any, Any]) -> LandmarkMap:
    """Parse a ``slam/landmarks`` / ``ground_truth/landmarks`` structured array.

    :param pts: structured array with x, y and optional id, cov_xx, cov_xy, cov_yy
    :return: the map (ids −1 when the field is absent; cov None unless all three are present)
    :raises BagError: if x or y is missing
    """
    names = set(pts.dtype.names or ())
    if not {'x', 'y'} <= names:
        raise BagError(f'landmark cloud must have fields x and y, not {sorted(names)!r}')
    n = pts.shape[0]
    ids = (np.asarray(pts['id'], dtype=np.int64) if 'id' in names
           else np.full(n, -1, dtype=np.int64))
    xy = np.stack([np.asarray(pts['x'], dtype=np.float64),
                   np.asarray(pts['y'], dtype=np.float64)], axis=1).reshape(n, 2)
    cov = None
    if {'cov_xx', 'cov_xy', 'cov_yy'} <= names:
        cov = np.empty((n, 2, 2), dtype=np.float64)
        cov[:, 0, 0] = pts['cov_xx']
        cov[:, 0, 1] = cov[:, 1, 0] = pts['cov_xy']
        cov[:, 1, 1] = pts['cov_yy']
    return LandmarkMap(ids, xy, cov)


def frame_from_points(stamp_ns: int, frame_id: str, pts: np.ndarray[Any, Any]) -> DetectionFrame:
    """Parse a ``landmarks`` structured array into a frame.

    :param stamp_ns: stamp [ns]
    :param frame_id: the sensor frame
    :param pts: structured array with x, y [, id]
    :return: the frame (ids −1 when the field is absent)
    """
    m = map_from_points(pts)
    return DetectionFrame(int(stamp_ns), m.xy, m.ids, frame_id)


def input_messages(data: InputBag, *, with_ids: bool = True, sensor_frame: str = 'sensor',
                   truth_twist: OdomSeries | None = None) -> Iterator[tuple[str, int, Any]]:
    """Turn an :class:`InputBag` into the time-ordered (topic, stamp, msg) stream of a bag.

    The ground-truth landmarks are written once, at the first stamp of the bag.

    :param data: the inputs and ground truth
    :param with_ids: write the ``id`` field in ``landmarks``
    :param sensor_frame: ``header.frame_id`` of ``landmarks``
    :param truth_twist: true (v, ω) to put in ``ground_truth/odom``'s twist (same length as
        data.truth), or None for zeros
    :return: the message stream
    """
    odom = data.odom

    def odoms() -> Iterator[tuple[str, int, Any]]:
        poses = odom_poses(odom.stamps, odom.v, odom.omega)   # what a driver publishes
        for s, v, w, p in zip(odom.stamps.tolist(), odom.v.tolist(), odom.omega.tolist(),
                              poses, strict=True):
            yield ODOM, s, odometry_msg(s, v, w, pose=p)

    def frames() -> Iterator[tuple[str, int, Any]]:
        for f in data.frames:
            yield LANDMARKS, f.stamp_ns, pointcloud2_msg(
                f.stamp_ns, f.frame_id or sensor_frame, detection_points(f, with_ids))

    def truth() -> Iterator[tuple[str, int, Any]]:
        t = data.truth
        if t is None:
            return
        tv = truth_twist
        for k, (s, p) in enumerate(zip(t.stamps.tolist(), t.poses.tolist(), strict=True)):
            v = float(tv.v[k]) if tv is not None else 0.0
            w = float(tv.omega[k]) if tv is not None else 0.0
            yield GT_ODOM, s, odometry_msg(s, v, w, 'map', pose=p)

    def truth_map() -> Iterator[tuple[str, int, Any]]:
        if data.truth_map is None:
            return
        firsts = [int(odom.stamps[0])] if len(odom) else []
        if data.frames:
            firsts.append(data.frames[0].stamp_ns)
        if data.truth is not None and len(data.truth):
            firsts.append(int(data.truth.stamps[0]))
        s = min(firsts) if firsts else 0
        yield GT_LANDMARKS, s, pointcloud2_msg(s, 'map', map_points(data.truth_map))

    return merge_streams(truth_map(), truth(), odoms(), frames())


def write_input_bag(path: str | Path, data: InputBag, *,
                    params: Mapping[str, float | int | str | bool] | None = None,
                    with_ids: bool = True, truth_twist: OdomSeries | None = None
                    ) -> dict[str, int]:
    """Write an input bag (``odom``, ``landmarks``, ``ground_truth/*``) and its params file.

    :param path: the rosbag2 directory to create (MCAP storage)
    :param data: the inputs and ground truth
    :param params: node parameters, written to ``path/params.yaml`` when given
    :param with_ids: write the ``id`` field in ``landmarks``
    :param truth_twist: true (v, ω) for ``ground_truth/odom``'s twist, or None
    :return: topic → message count
    :raises BagError: if the path exists
    """
    counts = write_bag(path, input_messages(data, with_ids=with_ids, truth_twist=truth_twist))
    if params is not None:
        write_params(params_path(path), params)
    return counts


def read_input_bag(path: str | Path, *, with_truth: bool = True) -> InputBag:
    """Read ``odom``, ``landmarks`` and (optionally) ``ground_truth/*`` from a bag.

    :param path: rosbag2 directory or ``.mcap``
    :param with_truth: also read the ground truth topics
    :return: the streams (truth None when the bag has none)
    :raises BagError: if the bag lacks ``odom``
    """
    topics = [ODOM, LANDMARKS] + ([GT_ODOM, GT_LANDMARKS] if with_truth else [])
    os_, ov, ow = [], [], []
    frames: list[DetectionFrame] = []
    ts_, tp = [], []
    tmap: LandmarkMap | None = None
    for m in read_bag(path, topics):
        t = _norm(m.topic)
        if t == ODOM:
            os_.append(time_to_ns(m.msg.header.stamp))
            ov.append(float(m.msg.twist.twist.linear.x))
            ow.append(float(m.msg.twist.twist.angular.z))
        elif t == LANDMARKS:
            frames.append(frame_from_points(time_to_ns(m.msg.header.stamp),
                                            str(m.msg.header.frame_id),
                                            pointcloud2_array(m.msg)))
        elif t == GT_ODOM:
            p = m.msg.pose.pose
            ts_.append(time_to_ns(m.msg.header.stamp))
            tp.append((float(p.position.x), float(p.position.y), quaternion_to_yaw(p.orientation)))
        elif t == GT_LANDMARKS:
            tmap = map_from_points(pointcloud2_array(m.msg))
    if not os_:
        raise BagError(f"input bag must have messages on 'odom', {str(path)!r} has none")
    odom = OdomSeries(np.asarray(os_, dtype=np.int64), np.asarray(ov), np.asarray(ow))
    truth = (PoseSeries(np.asarray(ts_, dtype=np.int64), np.asarray(tp).reshape(-1, 3))
             if ts_ else None)
    return InputBag(odom, frames, truth, tmap)


@dataclass
class DiagnosticRecord:
    """One DiagnosticStatus of a ``/diagnostics`` message.

    :ivar stamp_ns: the array's header stamp [ns]
    :ivar name: status name
    :ivar level: 0 OK, 1 WARN, 2 ERROR, 3 STALE
    :ivar message: status message
    :ivar values: key → value
    """

    stamp_ns: int
    name: str
    level: int
    message: str
    values: dict[str, str]


@dataclass
class Estimates:
    """What a recorded run (``replay --record``) or :func:`run_reference` produced.

    :ivar poses: ``slam/pose`` (with covariances)
    :ivar final_map: the last ``slam/landmarks`` message, or None
    :ivar map_stamps: (k,) stamps of every ``slam/landmarks`` message
    :ivar map_sizes: (k,) number of landmarks in each
    :ivar diagnostics: every status of every ``/diagnostics`` message
    """

    poses: PoseSeries
    final_map: LandmarkMap | None = None
    map_stamps: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    map_sizes: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    diagnostics: list[DiagnosticRecord] = field(default_factory=list)


def estimate_messages(est: Estimates, maps: Iterable[tuple[int, LandmarkMap]] = (),
                      path_every: int = 0) -> Iterator[tuple[str, int, Any]]:
    """Turn estimates into the time-ordered stream a recorded run holds.

    :param est: poses and diagnostics (est.final_map is written last unless maps are given)
    :param maps: (stamp, map) for each ``slam/landmarks`` message, in time order
    :param path_every: also write ``slam/path`` every this many poses (0: only at the end)
    :return: the message stream
    """
    P = est.poses
    cov = P.cov if P.cov is not None else np.zeros((len(P), 3, 3))

    def poses() -> Iterator[tuple[str, int, Any]]:
        for k, s in enumerate(P.stamps.tolist()):
            yield SLAM_POSE, s, pose_with_covariance(s, 'map', P.poses[k], cov[k])
            if path_every and (k + 1) % path_every == 0:
                yield SLAM_PATH, s, path_from_poses(s, 'map', P.stamps[:k + 1], P.poses[:k + 1])
        if len(P):
            s = int(P.stamps[-1])
            yield SLAM_PATH, s, path_from_poses(s, 'map', P.stamps, P.poses)

    given = list(maps)
    if not given and est.final_map is not None:
        last = int(P.stamps[-1]) if len(P) else 0
        given = [(last, est.final_map)]

    def lms() -> Iterator[tuple[str, int, Any]]:
        for s, m in given:
            yield SLAM_LANDMARKS, s, pointcloud2_msg(s, 'map', map_points(m))

    def diags() -> Iterator[tuple[str, int, Any]]:
        for s, group in itertools.groupby(est.diagnostics, key=lambda d: d.stamp_ns):
            yield DIAGNOSTICS, s, diagnostic_array_msg(
                s, [(d.name, d.level, d.message, d.values) for d in group])

    return merge_streams(poses(), lms(), diags())


def write_estimate_bag(path: str | Path, est: Estimates,
                       maps: Iterable[tuple[int, LandmarkMap]] = ()) -> dict[str, int]:
    """Write estimates as a recorded run: ``slam/pose``, ``slam/path``, ``slam/landmarks``.

    ``/diagnostics`` too, when est.diagnostics is not empty.

    :param path: the rosbag2 directory to create
    :param est: the estimates
    :param maps: (stamp, map) for every ``slam/landmarks`` message (default: est.final_map)
    :return: topic → message count
    """
    return write_bag(path, estimate_messages(est, maps))


def read_estimate_bag(path: str | Path) -> Estimates:
    """Read ``slam/pose``, ``slam/landmarks``, ``/diagnostics`` and ``accelerator/timing``.

    Only the last map is kept (and every map's stamp and size), so memory stays bounded.

    :param path: rosbag2 directory or ``.mcap``
    :return: the estimates
    :raises BagError: if the bag has no ``slam/pose``
    """
    ps, pp, pc = [], [], []
    final: LandmarkMap | None = None
    mst, msz = [], []
    diags: list[DiagnosticRecord] = []
    for m in read_bag(path, [SLAM_POSE, SLAM_LANDMARKS, DIAGNOSTICS, TIMING]):
        t = _norm(m.topic)
        if t == SLAM_POSE:
            p = m.msg.pose.pose
            ps.append(time_to_ns(m.msg.header.stamp))
            pp.append((float(p.position.x), float(p.position.y), quaternion_to_yaw(p.orientation)))
            pc.append(pose_from_msg(m.msg)[2])
        elif t == SLAM_LANDMARKS:
            final = map_from_points(pointcloud2_array(m.msg))
            mst.append(time_to_ns(m.msg.header.stamp))
            msz.append(len(final))
        elif t in (_norm(DIAGNOSTICS), _norm(TIMING)):
            s = time_to_ns(m.msg.header.stamp)
            if s == 0:
                s = m.log_time_ns
            for st in m.msg.status:
                diags.append(DiagnosticRecord(s, str(st.name), int(st.level), str(st.message),
                                              {str(kv.key): str(kv.value) for kv in st.values}))
    if not ps:
        raise BagError(f"recorded run must have messages on 'slam/pose', {str(path)!r} has none")
    poses = PoseSeries(np.asarray(ps, dtype=np.int64), np.asarray(pp).reshape(-1, 3),
                       np.asarray(pc).reshape(-1, 3, 3))
    return Estimates(poses, final, np.asarray(mst, dtype=np.int64),
                     np.asarray(msz, dtype=np.int64), diags)
