"""The outputs published at input rate, written as CDR bytes without building messages.

``Publisher.publish(bytes)`` sends a serialised message as it is. Building a message object
and letting ``rclpy`` convert it costs one Python object per nested field and one
conversion per field; the writers here produce the same bytes (little-endian CDR with its
encapsulation header, byte for byte what ``rclpy.serialization.serialize_message`` gives for
the message the matching builder in :mod:`msg_adapters.geometry` or
:mod:`msg_adapters.offload` returns, checked by the tests) from plain values.

Alignment is CDR's: a primitive of size s starts at a multiple of s counted from the start of
the payload (after the 4-byte encapsulation header); a string is its length (uint32,
counting the terminating NUL), its UTF-8 bytes and the NUL.
"""
from __future__ import annotations

import struct
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import numpy.typing as npt

from msg_adapters.errors import FieldError
from msg_adapters.geometry import (
    _CDR_LE,
    planar_pose_arrays,
    transform_stamped,
    yaw_to_quaternion,
)
from msg_adapters.stamps import ns_to_stamp

Array = npt.NDArray[np.float64]

_U32 = struct.Struct('<I')
_STAMP = struct.Struct('<iI')
#: slam/pose after its header: position (3), orientation (4), covariance (36)
_POSE_COV = struct.Struct('<43d')
#: a transform: translation (3), rotation (4)
_TRANSFORM = struct.Struct('<7d')


class CdrWriter:
    """Append CDR fields to a buffer, aligned from the payload's start."""

    __slots__ = ('buf',)

    def __init__(self) -> None:
        """Start an empty payload."""
        self.buf = bytearray()

    def align(self, size: int) -> None:
        """Pad with zeros to a multiple of ``size``.

        :param size: the alignment [bytes]
        """
        pad = -len(self.buf) % size
        if pad:
            self.buf += bytes(pad)

    def u32(self, value: int) -> None:
        """Append a uint32.

        :param value: the value
        """
        self.align(4)
        self.buf += _U32.pack(value)

    def string(self, text: str) -> None:
        """Append a string (UTF-8).

        :param text: the text
        """
        raw = text.encode('utf-8')
        self.u32(len(raw) + 1)
        self.buf += raw
        self.buf += b'\0'

    def header(self, stamp_ns: int, frame_id: str) -> None:
        """Append a std_msgs/Header.

        :param stamp_ns: stamp [ns]
        :param frame_id: frame
        :raises FieldError: if the stamp is outside what a ROS Time holds
        """
        t = ns_to_stamp(stamp_ns)
        self.align(4)
        self.buf += _STAMP.pack(t.sec, t.nanosec)
        self.string(frame_id)

    def packed(self, st: struct.Struct, *values: float) -> None:
        """Append doubles laid out by ``st``, aligned to 8.

        :param st: the layout (``<Nd``)
        :param values: the values
        """
        self.align(8)
        self.buf += st.pack(*values)

    def doubles(self, values: Array) -> None:
        """Append a sequence<float64>: its length, then the values aligned to 8.

        :param values: 1-D values
        """
        self.u32(int(values.size))
        self.align(8)               # as Fast-CDR does, even for an empty sequence
        self.buf += np.ascontiguousarray(values, dtype='<f8').tobytes()

    def bytes(self) -> bytes:
        """Return the message: encapsulation header and payload.

        :return: the serialised message
        """
        return _CDR_LE + bytes(self.buf)


def pose_with_covariance_cdr(stamp_ns: int, frame_id: str, mu_v: Array,
                             Sigma_vv: Array) -> bytes:
    """Return the CDR bytes of :func:`msg_adapters.geometry.pose_with_covariance`.

    :param stamp_ns: stamp [ns]
    :param frame_id: the map frame
    :param mu_v: (x, y, yaw)
    :param Sigma_vv: its 3×3 covariance
    :return: the serialised ``geometry_msgs/PoseWithCovarianceStamped``
    :raises FieldError: if the shapes are wrong or the stamp is out of range
    """
    mu, cov = planar_pose_arrays(mu_v, Sigma_vv)
    q = yaw_to_quaternion(float(mu[2]))
    (a, b, c), (d, e, f), (g, h, i) = cov.tolist()
    z = 0.0
    w = CdrWriter()
    w.header(stamp_ns, frame_id)
    # the 6×6 covariance, rows and columns (x, y, z, roll, pitch, yaw): the planar block
    # at (0, 1, 5), zeros elsewhere
    w.packed(_POSE_COV, float(mu[0]), float(mu[1]), z, q.x, q.y, q.z, q.w,
             a, b, z, z, z, c,
             d, e, z, z, z, f,
             z, z, z, z, z, z,
             z, z, z, z, z, z,
             z, z, z, z, z, z,
             g, h, z, z, z, i)
    return w.bytes()


class PlanarTransform(NamedTuple):
    """A planar transform with its stamp and frames (a ``TransformStamped``'s values).

    :ivar stamp_ns: stamp [ns]
    :ivar parent: parent frame (header.frame_id)
    :ivar child: child frame
    :ivar pose: (x, y, yaw) of child in parent
    """

    stamp_ns: int
    parent: str
    child: str
    pose: tuple[float, float, float]

    def to_msg(self) -> object:
        """Return it as a ``geometry_msgs/TransformStamped``.

        :return: the message (:func:`msg_adapters.geometry.transform_stamped`)
        """
        return transform_stamped(self.stamp_ns, self.parent, self.child, self.pose)

    def write(self, w: CdrWriter) -> None:
        """Append it to a CDR payload as a TransformStamped.

        :param w: the writer
        :raises FieldError: if the stamp is outside what a ROS Time holds
        """
        q = yaw_to_quaternion(float(self.pose[2]))
        w.header(self.stamp_ns, self.parent)
        w.string(self.child)
        w.packed(_TRANSFORM, float(self.pose[0]), float(self.pose[1]), 0.0,
                 q.x, q.y, q.z, q.w)

    def cdr(self) -> bytes:
        """Return the CDR bytes of :meth:`to_msg`.

        :return: the serialised ``geometry_msgs/TransformStamped``
        """
        w = CdrWriter()
        self.write(w)
        return w.bytes()


def tf_message_cdr(transforms: Sequence[PlanarTransform]) -> bytes:
    """Return the CDR bytes of a ``tf2_msgs/TFMessage`` holding these transforms.

    :param transforms: the transforms, in order
    :return: the serialised message
    """
    w = CdrWriter()
    w.u32(len(transforms))
    for t in transforms:
        t.write(w)
    return w.bytes()


def uint64_cdr(value: int) -> bytes:
    """Return the CDR bytes of a ``std_msgs/UInt64``.

    :param value: the value, in [0, 2**64)
    :return: the serialised message
    :raises FieldError: if the value is out of range
    """
    if not 0 <= value < 2 ** 64:
        raise FieldError(f'value must be in [0, 2**64), not {value!r}')
    return _CDR_LE + struct.pack('<Q', value)


def float64_multiarray_cdr(fields: Sequence[tuple[str, Array]]) -> bytes:
    """Return the CDR bytes of a ``std_msgs/Float64MultiArray`` of named 1-D fields.

    Each field is one ``layout.dim`` entry (label, size, stride = size), ``data_offset`` 0
    and ``data`` the concatenation (:mod:`msg_adapters.offload`'s layout).

    :param fields: (label, values) in order
    :return: the serialised message
    """
    w = CdrWriter()
    w.u32(len(fields))
    for name, a in fields:
        w.string(name)
        w.align(4)
        w.buf += struct.pack('<II', int(a.size), int(a.size))
    w.u32(0)
    data = np.concatenate([a.ravel() for _, a in fields]) if fields else np.zeros(0)
    w.doubles(data)
    return w.bytes()
