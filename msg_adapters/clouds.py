"""PointCloud2 ⇄ numpy: landmark detections in, the landmark map out.

Everything goes through numpy structured arrays (``np.frombuffer`` on the message's bytes
and ``ndarray.tobytes`` back): no per-point Python.
"""
from __future__ import annotations

import array
import math
from collections.abc import Collection, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from sensor_msgs.msg import PointCloud2, PointField

from msg_adapters.errors import (
    FieldError,
    FieldTypeError,
    LayoutError,
    NonFiniteError,
    RangeError,
    TooManyPointsError,
)
from msg_adapters.stamps import ns_to_stamp, stamp_to_ns

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

#: PointField datatype → numpy type (little-endian; byte order is applied per message).
_DTYPES: dict[int, str] = {
    PointField.INT8: 'i1', PointField.UINT8: 'u1', PointField.INT16: 'i2',
    PointField.UINT16: 'u2', PointField.INT32: 'i4', PointField.UINT32: 'u4',
    PointField.FLOAT32: 'f4', PointField.FLOAT64: 'f8',
}
_NAMES: dict[int, str] = {
    PointField.INT8: 'INT8', PointField.UINT8: 'UINT8', PointField.INT16: 'INT16',
    PointField.UINT16: 'UINT16', PointField.INT32: 'INT32', PointField.UINT32: 'UINT32',
    PointField.FLOAT32: 'FLOAT32', PointField.FLOAT64: 'FLOAT64',
}
_CODES: dict[str, int] = {v: k for k, v in _DTYPES.items()}

#: The map cloud's fields, in order (x y z id cov_xx cov_xy cov_yy).
MAP_DTYPE = np.dtype([('x', '<f4'), ('y', '<f4'), ('z', '<f4'), ('id', '<i4'),
                      ('cov_xx', '<f4'), ('cov_xy', '<f4'), ('cov_yy', '<f4')])

#: What a PointCloud2, ROS or deserialised from a bag, has for :func:`cloud_to_array`.
_CLOUD_ATTRS = ('width', 'height', 'fields', 'point_step', 'row_step', 'is_bigendian', 'data')

#: The detection cloud's fields (x y z id).
DETECTION_DTYPE = np.dtype([('x', '<f4'), ('y', '<f4'), ('z', '<f4'), ('id', '<i4')])


def cloud_to_array(msg: PointCloud2, names: Collection[str] | None = None,
                   max_points: int | None = None) -> np.ndarray:
    """View a PointCloud2's points as a 1-D numpy structured array (a copy, native order).

    The layout is checked before any point is read: field names unique, each used field of a
    known datatype with count 1 and inside ``point_step``; ``point_step`` ≥ 1 when there are
    points, ``row_step`` ≥ ``width * point_step`` and ``data`` exactly ``row_step * height``
    bytes long.

    :param msg: the cloud (a ROS message, or a bag's deserialised one: any object with the
        PointCloud2 fields)
    :param names: read only these fields (others are skipped unchecked); None: all fields
    :param max_points: refuse a cloud with more than this many points (``width * height``)
    :return: one record per point with the cloud's named fields
    :raises TooManyPointsError: if ``width * height`` exceeds ``max_points``
    :raises FieldTypeError: on a repeated field name, an unknown datatype or a count ≠ 1
    :raises LayoutError: on a field not fitting ``point_step``, ``point_step`` 0,
        ``row_step`` below ``width * point_step`` or ``data`` not ``row_step * height`` bytes
    :raises FieldError: if ``msg`` is not a PointCloud2
    """
    if not all(hasattr(msg, a) for a in _CLOUD_ATTRS):
        raise FieldError(f'cloud must be a sensor_msgs/msg/PointCloud2, not {type(msg).__name__}')
    n_w, n_h = int(msg.width), int(msg.height)
    n = n_w * n_h
    if max_points is not None and n > max_points:
        raise TooManyPointsError(f'cloud width * height must be <= max_points_per_frame = '
                                 f'{max_points}, not {n_w} * {n_h} = {n}')
    all_names = [f.name for f in msg.fields]
    if len(set(all_names)) != len(all_names):
        repeated = sorted({x for x in all_names if all_names.count(x) > 1})
        raise FieldTypeError(f'cloud field names must be unique, not repeated {repeated!r}')
    point_step, row_step = int(msg.point_step), int(msg.row_step)
    order = '>' if msg.is_bigendian else '<'
    used: list[str] = []
    formats: list[str] = []
    offsets: list[int] = []
    for f in msg.fields:
        if names is not None and f.name not in names:
            continue
        if f.datatype not in _DTYPES:
            raise FieldTypeError(f'field {f.name!r} datatype must be one of {sorted(_DTYPES)}, '
                                 f'not {f.datatype!r}')
        if f.count != 1:
            raise FieldTypeError(f'field {f.name!r} count must be 1, not {f.count!r}')
        size = np.dtype(_DTYPES[f.datatype]).itemsize
        if f.offset + size > point_step:
            raise LayoutError(f'field {f.name!r} must fit in point_step = {point_step}, '
                              f'its offset is {f.offset} and size {size}')
        used.append(f.name)
        formats.append(order + _DTYPES[f.datatype])
        offsets.append(int(f.offset))
    if n > 0 and point_step < 1:
        raise LayoutError(f'point_step must be >= 1 for {n} points, not {point_step}')
    if row_step < n_w * point_step:
        raise LayoutError(f'row_step must be >= width * point_step = {n_w * point_step}, '
                          f'not {row_step}')
    n_bytes = len(msg.data)
    if n_bytes != row_step * n_h:
        raise LayoutError(f'data must hold row_step * height = {row_step * n_h} bytes, '
                          f'not {n_bytes}')
    native = np.dtype({'names': used, 'formats': [np.dtype(f).newbyteorder('=')
                                                  for f in formats]})
    if n == 0:
        return np.zeros(0, dtype=native)
    raw = np.frombuffer(msg.data, dtype=np.uint8)
    rows = raw.reshape(n_h, row_step)[:, :n_w * point_step]
    dtype = np.dtype({'names': used, 'formats': formats, 'offsets': offsets,
                      'itemsize': point_step})
    points = np.ascontiguousarray(rows).view(dtype).reshape(n)
    out = np.empty(n, dtype=native)
    for name in used:
        out[name] = points[name]
    return out


@dataclass(frozen=True)
class PackedPoints:
    """A structured array laid out as a little-endian, dense PointCloud2 row.

    :ivar fields: (name, offset, PointField datatype) per field, count 1 each
    :ivar point_step: bytes per point
    :ivar width: number of points
    :ivar data: the points' bytes (width · point_step)
    """

    fields: tuple[tuple[str, int, int], ...]
    point_step: int
    width: int
    data: npt.NDArray[np.uint8]


def pack_points(points: np.ndarray) -> PackedPoints:
    """Lay out a structured array as PointCloud2 data, with no per-point Python.

    :param points: 1-D structured array of numeric scalar fields
    :return: the fields, point step and bytes (little-endian, fields packed in order)
    :raises FieldError: if it is not a 1-D structured array or a field's type has no
        PointField datatype
    """
    if points.dtype.names is None or points.ndim != 1:
        raise FieldError(f'points must be a 1-D structured array, not {points.dtype!r} '
                         f'of shape {points.shape}')
    le = points.dtype.newbyteorder('<')
    packed = np.dtype({'names': list(le.names or ()), 'formats': [le[n] for n in le.names or ()]})
    data = np.empty(points.shape[0], dtype=packed)
    fields: list[tuple[str, int, int]] = []
    layout: Mapping[str, tuple[Any, ...]] = packed.fields or {}
    for name in packed.names or ():
        code = _CODES.get(packed[name].str[1:])
        if code is None or packed[name].shape:
            raise FieldError(f'field {name!r} must be a numeric scalar with a PointField '
                             f'datatype, not {packed[name]!r}')
        data[name] = points[name]
        fields.append((name, int(layout[name][1]), code))
    return PackedPoints(tuple(fields), packed.itemsize, int(points.shape[0]),
                        np.frombuffer(data.tobytes(), dtype=np.uint8))


def array_to_cloud(points: np.ndarray, stamp_ns: int, frame_id: str) -> PointCloud2:
    """Build an unorganised (height 1) PointCloud2 from a structured array.

    :param points: 1-D structured array of numeric scalar fields
    :param stamp_ns: header stamp [ns]
    :param frame_id: header frame
    :return: the cloud (little-endian, dense)
    :raises FieldError: if a field's type has no PointField datatype
    """
    packed = pack_points(points)
    msg = PointCloud2()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame_id
    msg.height = 1
    msg.width = packed.width
    msg.fields = [PointField(name=n, offset=o, datatype=d, count=1) for n, o, d in packed.fields]
    msg.is_bigendian = False
    msg.point_step = packed.point_step
    msg.row_step = packed.point_step * packed.width
    msg.is_dense = True
    msg.data = array.array('B', packed.data.tobytes())
    return msg


@dataclass(frozen=True)
class Detections:
    """One sensor frame of point-landmark detections.

    :ivar stamp_ns: header stamp [ns]
    :ivar frame_id: the sensor frame
    :ivar xyz: points in the sensor frame (k, 3), float64
    :ivar ids: landmark identities (k,), −1 unknown
    """

    stamp_ns: int
    frame_id: str
    xyz: Array
    ids: IntArray


def _require(msg: PointCloud2, name: str, datatypes: tuple[int, ...]) -> PointField | None:
    for f in msg.fields:
        if f.name == name:
            if f.datatype not in datatypes:
                want = ' or '.join(_NAMES[d] for d in datatypes)
                raise FieldTypeError(f'landmarks field {name!r} must be {want}, '
                                     f'not {_NAMES.get(f.datatype, f.datatype)!r}')
            return f
    return None


def detections_from_cloud(msg: PointCloud2, max_points: int | None = None,
                          max_range: float = math.inf) -> Detections:
    """Read one landmark frame: FLOAT32 ``x``, ``y``, ``z`` and the optional INT32 ``id``.

    Other fields are ignored (not even their datatype is checked).

    :param msg: the ``landmarks`` cloud
    :param max_points: refuse a frame with more points than this (None: no limit)
    :param max_range: refuse a frame with a point farther than this from the sensor [m]
    :return: the detections (ids all −1 when the cloud has no ``id`` field)
    :raises FieldTypeError: if x, y or z is missing or not FLOAT32, or ``id`` is not INT32
    :raises NonFiniteError: if a coordinate (x, y or z) is NaN or ±Inf
    :raises RangeError: if an id is below −1 or a point is beyond ``max_range``
    :raises TooManyPointsError: if the frame holds more than ``max_points`` points
    :raises LayoutError: if the cloud's sizes disagree with its data (see
        :func:`cloud_to_array`)
    :raises StampFieldError: if the header stamp is malformed
    """
    if not isinstance(msg, PointCloud2):
        raise FieldError(f'landmarks must be a sensor_msgs/msg/PointCloud2, '
                         f'not {type(msg).__name__}')
    for name in ('x', 'y', 'z'):
        if _require(msg, name, (PointField.FLOAT32,)) is None:
            raise FieldTypeError(f'landmarks must have a FLOAT32 field {name!r}, it has '
                                 f'{[f.name for f in msg.fields]}')
    has_id = _require(msg, 'id', (PointField.INT32,)) is not None
    stamp_ns = stamp_to_ns(msg.header.stamp)
    wanted = ('x', 'y', 'z', 'id') if has_id else ('x', 'y', 'z')
    points = cloud_to_array(msg, wanted, max_points)
    xyz = np.stack([points['x'], points['y'], points['z']], axis=1).astype(np.float64)
    bad = np.flatnonzero(~np.all(np.isfinite(xyz), axis=1))
    if bad.size:
        raise NonFiniteError(f'landmarks points must be finite, not at indices '
                             f'{bad[:10].tolist()} (first: {xyz[bad[0]].tolist()!r})')
    if xyz.size and math.isfinite(max_range):
        dist = np.sqrt(np.einsum('ij,ij->i', xyz, xyz))
        far = np.flatnonzero(dist > max_range)
        if far.size:
            raise RangeError(f'landmarks points must be within max_point_range = {max_range} m '
                             f'of the sensor, not {float(dist[far[0]])!r} m at indices '
                             f'{far[:10].tolist()}')
    ids = (points['id'].astype(np.int64) if has_id
           else np.full(points.shape[0], -1, dtype=np.int64))
    if ids.size and ids.min() < -1:
        raise RangeError(f'landmarks field \'id\' must be >= -1, not {int(ids.min())}')
    return Detections(stamp_ns, msg.header.frame_id, xyz, ids)


def detections_to_cloud(stamp_ns: int, frame_id: str, xyz: Array,
                        ids: IntArray | None = None) -> PointCloud2:
    """Build a ``landmarks`` cloud (x y z and, when given, id).

    :param stamp_ns: header stamp [ns]
    :param frame_id: the sensor frame
    :param xyz: points (k, 3) or (k, 2) (z = 0)
    :param ids: identities (k,), −1 unknown; omitted → no ``id`` field
    :return: the cloud
    :raises FieldError: on mismatched shapes
    """
    pts = np.asarray(xyz, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] not in (2, 3):
        raise FieldError(f'xyz must have shape (k, 2) or (k, 3), not {pts.shape}')
    k = pts.shape[0]
    dtype = DETECTION_DTYPE if ids is not None else np.dtype(DETECTION_DTYPE.descr[:3])
    out = np.zeros(k, dtype=dtype)
    out['x'], out['y'] = pts[:, 0], pts[:, 1]
    if pts.shape[1] == 3:
        out['z'] = pts[:, 2]
    if ids is not None:
        ida = np.asarray(ids).reshape(-1)
        if ida.shape != (k,):
            raise FieldError(f'ids must have shape ({k},), not {ida.shape}')
        out['id'] = ida
    return array_to_cloud(out, stamp_ns, frame_id)


def map_to_cloud(stamp_ns: int, frame_id: str, ids: npt.ArrayLike, xy: npt.ArrayLike,
                 cov: npt.ArrayLike) -> PointCloud2:
    """Build the ``slam/landmarks`` cloud: x y z id cov_xx cov_xy cov_yy.

    :param stamp_ns: header stamp [ns]
    :param frame_id: the map frame
    :param ids: landmark ids (n,)
    :param xy: landmark positions (n, 2)
    :param cov: their 2×2 marginal covariances (n, 2, 2)
    :return: the cloud (FLOAT32 except INT32 id, z = 0)
    :raises FieldError: on mismatched shapes
    """
    ida = np.asarray(ids).reshape(-1)
    n = ida.shape[0]
    xya = np.asarray(xy)
    cva = np.asarray(cov)
    if xya.shape != (n, 2):
        raise FieldError(f'xy must have shape ({n}, 2), not {xya.shape}')
    if cva.shape != (n, 2, 2):
        raise FieldError(f'cov must have shape ({n}, 2, 2), not {cva.shape}')
    out = np.zeros(n, dtype=MAP_DTYPE)
    out['x'] = xya[:, 0]
    out['y'] = xya[:, 1]
    out['id'] = ida
    out['cov_xx'] = cva[:, 0, 0]
    out['cov_xy'] = cva[:, 0, 1]
    out['cov_yy'] = cva[:, 1, 1]
    return array_to_cloud(out, stamp_ns, frame_id)


def map_from_cloud(msg: PointCloud2) -> tuple[IntArray, Array, Array]:
    """Read a ``slam/landmarks`` cloud back.

    :param msg: the map cloud
    :return: ids (n,), xy (n, 2), cov (n, 2, 2) float64
    :raises FieldError: if a map field is missing
    """
    points = cloud_to_array(msg)
    have = set(points.dtype.names or ())
    missing = [n for n in MAP_DTYPE.names or () if n not in have]
    if missing:
        raise FieldError(f'map cloud must have the fields {list(MAP_DTYPE.names or ())}, '
                         f'missing {missing}')
    xy = np.stack([points['x'], points['y']], axis=1).astype(np.float64)
    cov = np.empty((points.shape[0], 2, 2))
    cov[:, 0, 0] = points['cov_xx']
    cov[:, 0, 1] = cov[:, 1, 0] = points['cov_xy']
    cov[:, 1, 1] = points['cov_yy']
    return points['id'].astype(np.int64), xy, cov
