"""Planar poses ⇄ geometry/nav messages, and the map → odom transform as a pure function.

A planar pose is (x, y, yaw). In a 6×6 ROS pose covariance (x, y, z, roll, pitch, yaw,
row-major) the planar 3×3 block sits at indices (0, 1, 5).
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt
from geometry_msgs.msg import (
    Pose,
    PoseStamped,
    PoseWithCovarianceStamped,
    Quaternion,
    TransformStamped,
)
from nav_msgs.msg import Odometry, Path

from ekf_fpga_slam.models import (
    motion_model,
    quaternion_yaw,
    se2_compose,
    se2_inverse,
    wrap_angle,
)
from msg_adapters.errors import FieldError, NonFiniteError, RangeError
from msg_adapters.stamps import ns_to_stamp, stamp_to_ns

Array = npt.NDArray[np.float64]

#: Indices of (x, y, yaw) in a 6×6 ROS pose covariance.
PLANAR = (0, 1, 5)
_IDX = np.ix_(PLANAR, PLANAR)


def yaw_to_quaternion(yaw: float) -> Quaternion:
    """Return the rotation about z by ``yaw``.

    :param yaw: angle [rad]
    :return: the unit quaternion
    """
    return Quaternion(x=0.0, y=0.0, z=math.sin(0.5 * yaw), w=math.cos(0.5 * yaw))


def quaternion_to_yaw(q: Any) -> float:
    """Return the yaw of a quaternion (its rotation about z, REP-103).

    Exact for any non-zero quaternion, normalised or not: yaw = atan2(2(wz + xy),
    w² + x² − y² − z²).

    :param q: an object with ``x``, ``y``, ``z``, ``w`` (a ROS or a bag message's quaternion)
    :return: yaw in [−π, π)
    :raises FieldError: if the quaternion is zero or not finite
    """
    x, y, z, w = float(q.x), float(q.y), float(q.z), float(q.w)
    if not all(math.isfinite(v) for v in (x, y, z, w)) or not any((x, y, z, w)):
        raise FieldError(f'orientation must be a finite non-zero quaternion, not '
                         f'{(x, y, z, w)!r}')
    return quaternion_yaw(x, y, z, w)


def _pose(x: float, y: float, yaw: float) -> Pose:
    p = Pose()
    p.position.x, p.position.y, p.position.z = float(x), float(y), 0.0
    p.orientation = yaw_to_quaternion(float(yaw))
    return p


def pose_stamped(stamp_ns: int, frame_id: str, mu_v: Sequence[float] | Array) -> PoseStamped:
    """Build a PoseStamped from a planar pose.

    :param stamp_ns: stamp [ns]
    :param frame_id: frame
    :param mu_v: (x, y, yaw)
    :return: the message
    """
    msg = PoseStamped()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame_id
    msg.pose = _pose(mu_v[0], mu_v[1], mu_v[2])
    return msg


def planar_pose_arrays(mu_v: Array, Sigma_vv: Array) -> tuple[Array, Array]:
    """Return a planar pose and its covariance as float64 arrays, checking their shapes.

    :param mu_v: (x, y, yaw)
    :param Sigma_vv: its 3×3 covariance
    :return: mu (3,), cov (3, 3)
    :raises FieldError: if the shapes are wrong
    """
    mu = np.asarray(mu_v, dtype=np.float64)
    cov = np.asarray(Sigma_vv, dtype=np.float64)
    if mu.shape != (3,) or cov.shape != (3, 3):
        raise FieldError(f'mu_v and Sigma_vv must have shapes (3,), (3, 3), '
                         f'not {mu.shape}, {cov.shape}')
    return mu, cov


def pose_with_covariance(stamp_ns: int, frame_id: str, mu_v: Array,
                         Sigma_vv: Array) -> PoseWithCovarianceStamped:
    """Build the ``slam/pose`` message.

    :param stamp_ns: stamp [ns]
    :param frame_id: the map frame
    :param mu_v: (x, y, yaw)
    :param Sigma_vv: its 3×3 covariance
    :return: the message (z, roll and pitch variances 0)
    :raises FieldError: if the shapes are wrong
    """
    mu, cov = planar_pose_arrays(mu_v, Sigma_vv)
    msg = PoseWithCovarianceStamped()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame_id
    msg.pose.pose = _pose(mu[0], mu[1], mu[2])
    full = np.zeros((6, 6))
    full[_IDX] = cov
    msg.pose.covariance = full.ravel()
    return msg


def pose_from_msg(msg: PoseWithCovarianceStamped) -> tuple[int, Array, Array]:
    """Read a planar pose and covariance back.

    :param msg: a PoseWithCovarianceStamped
    :return: stamp [ns], (x, y, yaw), 3×3 covariance
    :raises FieldError: if the orientation is not a valid quaternion
    """
    p = msg.pose.pose
    mu = np.array([p.position.x, p.position.y, quaternion_to_yaw(p.orientation)])
    cov = np.asarray(msg.pose.covariance, dtype=np.float64).reshape(6, 6)[_IDX]
    return stamp_to_ns(msg.header.stamp), mu, cov


def append_path(path: Path, stamp_ns: int, mu_v: Sequence[float] | Array,
                max_length: int = 0) -> None:
    """Append a pose to a Path in place (dropping the oldest beyond ``max_length``).

    :param path: the path message (its header.frame_id is used for the pose)
    :param stamp_ns: stamp [ns]
    :param mu_v: (x, y, yaw)
    :param max_length: keep at most this many poses (0: unbounded)
    """
    path.poses.append(pose_stamped(stamp_ns, path.header.frame_id, mu_v))
    if max_length and len(path.poses) > max_length:
        del path.poses[:len(path.poses) - max_length]
    path.header.stamp = ns_to_stamp(stamp_ns)


def path_from_poses(stamp_ns: int, frame_id: str, stamps: Sequence[int] | npt.NDArray[np.int64],
                    poses: Array) -> Path:
    """Build a Path of planar poses.

    :param stamp_ns: the path's stamp [ns]
    :param frame_id: frame of the path and of every pose
    :param stamps: (n,) pose stamps [ns]
    :param poses: (n, 3) poses (x, y, yaw)
    :return: the message
    :raises FieldError: if the lengths differ
    """
    if len(stamps) != len(poses):
        raise FieldError(f'stamps and poses must have one length, not {len(stamps)} and '
                         f'{len(poses)}')
    msg = Path()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame_id
    msg.poses = [pose_stamped(int(s), frame_id, q) for s, q in zip(stamps, poses, strict=True)]
    return msg


def odometry_input(msg: Odometry, max_speed: float = math.inf,
                   max_yaw_rate: float = math.inf) -> tuple[int, float, float]:
    """Read the velocity input of an ``odom`` message.

    :param msg: the odometry message
    :param max_speed: refuse |v| above this [m/s]
    :param max_yaw_rate: refuse |ω| above this [rad/s]
    :return: stamp [ns], v = twist.twist.linear.x [m/s], ω = twist.twist.angular.z [rad/s]
    :raises NonFiniteError: if v or ω is not finite
    :raises RangeError: if |v| > ``max_speed`` or |ω| > ``max_yaw_rate``
    :raises StampFieldError: if the header stamp is malformed
    :raises FieldError: if ``msg`` is not an Odometry
    """
    if not isinstance(msg, Odometry):
        raise FieldError(f'odom must be a nav_msgs/msg/Odometry, not {type(msg).__name__}')
    v = float(msg.twist.twist.linear.x)
    w = float(msg.twist.twist.angular.z)
    if not math.isfinite(v):
        raise NonFiniteError(f'odom twist.twist.linear.x must be finite, not {v!r}')
    if not math.isfinite(w):
        raise NonFiniteError(f'odom twist.twist.angular.z must be finite, not {w!r}')
    if abs(v) > max_speed:
        raise RangeError(f'odom twist.twist.linear.x must be within +-max_speed = '
                         f'{max_speed} m/s, not {v!r}')
    if abs(w) > max_yaw_rate:
        raise RangeError(f'odom twist.twist.angular.z must be within +-max_yaw_rate = '
                         f'{max_yaw_rate} rad/s, not {w!r}')
    return stamp_to_ns(msg.header.stamp), v, w


def odometry_msg(stamp_ns: int, v: float, omega: float, frame_id: str = 'odom',
                 child_frame_id: str = 'base_link', *,
                 pose: Sequence[float] | Array = (0.0, 0.0, 0.0),
                 pose_cov: Array | None = None) -> Odometry:
    """Build an ``nav_msgs/msg/Odometry`` (the ``odom`` input, or a ground-truth sample).

    :param stamp_ns: stamp [ns]
    :param v: twist.twist.linear.x [m/s]
    :param omega: twist.twist.angular.z [rad/s]
    :param frame_id: the pose's frame
    :param child_frame_id: robot base frame (the twist's frame)
    :param pose: the base pose (x, y, yaw) in ``frame_id``
    :param pose_cov: its 3×3 covariance, or None for zeros
    :return: the message
    """
    msg = Odometry()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame_id
    msg.child_frame_id = child_frame_id
    msg.pose.pose = _pose(pose[0], pose[1], pose[2])
    if pose_cov is not None:
        full = np.zeros((6, 6))
        full[_IDX] = np.asarray(pose_cov, dtype=np.float64).reshape(3, 3)
        msg.pose.covariance = full.ravel()
    msg.twist.twist.linear.x = float(v)
    msg.twist.twist.angular.z = float(omega)
    return msg


# -- planar transforms -------------------------------------------------------------------
def map_to_odom(map_base: Sequence[float] | Array, odom_base: Sequence[float] | Array) -> Array:
    """Return the map → odom transform T_map_odom = T_map_base ∘ T_odom_base⁻¹.

    :param map_base: the robot base pose in ``map`` (the SLAM estimate)
    :param odom_base: the robot base pose in ``odom`` (dead-reckoned odometry)
    :return: (x, y, yaw) of ``odom`` in ``map``
    """
    out = se2_compose(np.asarray(map_base, dtype=np.float64),
                      se2_inverse(np.asarray(odom_base, dtype=np.float64)))
    out[2] = wrap_angle(float(out[2]))
    return out


def dead_reckon(odom_base: Array, v: float, omega: float, dt: float) -> Array:
    """Advance the odometry-frame pose by (v, ω) held over dt (noise-free velocity model).

    :param odom_base: base pose in ``odom`` (x, y, yaw)
    :param v: linear velocity [m/s]
    :param omega: angular velocity [rad/s]
    :param dt: interval [s], ≥ 0
    :return: the new base pose in ``odom``
    """
    return motion_model(odom_base, v, omega, dt).mu_v


def transform_stamped(stamp_ns: int, parent: str, child: str,
                      pose: Sequence[float] | Array) -> TransformStamped:
    """Build a TransformStamped from a planar transform.

    :param stamp_ns: stamp [ns]
    :param parent: parent frame (header.frame_id)
    :param child: child frame
    :param pose: (x, y, yaw) of child in parent
    :return: the message
    """
    msg = TransformStamped()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = parent
    msg.child_frame_id = child
    msg.transform.translation.x = float(pose[0])
    msg.transform.translation.y = float(pose[1])
    msg.transform.rotation = yaw_to_quaternion(float(pose[2]))
    return msg


def tf_entries(msg: Any) -> list[tuple[str, str, int, Array, Array]]:
    """Read the transforms of a ``tf2_msgs/TFMessage`` (/tf, /tf_static).

    :param msg: the message (any object with ``transforms`` of TransformStamped)
    :return: (parent, child, stamp [ns], translation (3,), rotation (x, y, z, w)) of each
    :raises StampFieldError: if a stamp is invalid
    """
    out = []
    for t in msg.transforms:
        tr, q = t.transform.translation, t.transform.rotation
        out.append((t.header.frame_id, t.child_frame_id, stamp_to_ns(t.header.stamp),
                    np.array([tr.x, tr.y, tr.z], dtype=np.float64),
                    np.array([q.x, q.y, q.z, q.w], dtype=np.float64)))
    return out


#: Where the base pose in ``odom`` comes from (``odom_source``): the Odometry messages'
#: ``pose`` (what the robot's driver publishes, and its odom → base transform), or the
#: integral of their ``twist`` (for drivers that leave ``pose`` empty).
ODOM_SOURCES = ('message', 'twist')


def odometry_pose(msg: Odometry) -> Array:
    """Read the base pose of an ``odom`` message (``pose.pose``, in ``header.frame_id``).

    :param msg: the odometry message
    :return: (x, y, yaw)
    :raises NonFiniteError: if the position is not finite
    :raises FieldError: if the orientation is not a valid quaternion
    """
    p = msg.pose.pose
    x, y = float(p.position.x), float(p.position.y)
    if not (math.isfinite(x) and math.isfinite(y)):
        raise NonFiniteError(f'odom pose.pose.position must be finite, not ({x!r}, {y!r})')
    return np.array([x, y, quaternion_to_yaw(p.orientation)])


class OdomFrame:
    """The ``odom`` frame: the robot base pose in ``odom`` at any stamp, from the odom inputs.

    Samples are queued as they arrive (:meth:`add`) and consumed in stamp order by
    :meth:`pose_at`. At a sample's stamp the pose is the sample's: the message's ``pose``
    (``source='message'``, the driver's odom → base) or the twists integrated so far
    (``source='twist'``, each (v, ω) held from its stamp to the next). Between samples the pose
    is the last sample's advanced by its twist held: the motion model's own assumption, so
    map → odom computed with it composes with odom → base to exactly the estimate.
    """

    def __init__(self, source: str = 'message') -> None:
        """Start before any sample, at the origin of ``odom``.

        :param source: one of :data:`ODOM_SOURCES`
        :raises RangeError: if ``source`` is not one of them
        """
        if source not in ODOM_SOURCES:
            raise RangeError(f'odom_source must be one of {ODOM_SOURCES}, not {source!r}')
        self._source = source
        self._pending: list[tuple[int, float, float, Array | None]] = []
        self._next = 0
        self._pose = np.zeros(3)
        self._t: int | None = None
        self._u = (0.0, 0.0)

    def add(self, stamp_ns: int, v: float, omega: float, pose: Array | None = None) -> None:
        """Queue an odometry sample.

        :param stamp_ns: its stamp [ns]
        :param v: linear velocity [m/s]
        :param omega: angular velocity [rad/s]
        :param pose: the message's base pose in ``odom`` (used with ``source='message'``)
        :raises RangeError: if ``source='message'`` and ``pose`` is None
        """
        if self._source == 'message' and pose is None:
            raise RangeError("odom_source 'message' needs each sample's pose, not None")
        self._pending.append((int(stamp_ns), float(v), float(omega),
                              None if pose is None else np.asarray(pose, dtype=np.float64)))

    def _held(self, stamp_ns: int) -> Array:
        if self._t is None or stamp_ns <= self._t:
            return self._pose.copy()
        v, w = self._u
        return dead_reckon(self._pose, v, w, (stamp_ns - self._t) * 1e-9)

    def pose_at(self, stamp_ns: int) -> Array:
        """Return the base pose in ``odom`` at ``stamp_ns`` (stamps must not go back).

        :param stamp_ns: the stamp [ns]
        :return: (x, y, yaw) in ``odom``
        """
        while self._next < len(self._pending) and self._pending[self._next][0] <= stamp_ns:
            t, v, w, pose = self._pending[self._next]
            self._pose = pose.copy() if self._source == 'message' and pose is not None \
                else self._held(t)
            self._t = t if self._t is None else max(self._t, t)
            self._u = (v, w)
            self._next += 1
        if self._next > 1024:
            del self._pending[:self._next]
            self._next = 0
        return self._held(stamp_ns)


def odom_poses(stamps: Sequence[int] | npt.NDArray[np.int64], v: Sequence[float] | Array,
               omega: Sequence[float] | Array) -> Array:
    """Dead-reckon the odom poses of a twist series (what a driver puts in ``Odometry.pose``).

    :param stamps: sample stamps [ns], non-decreasing
    :param v: linear velocities [m/s]
    :param omega: angular velocities [rad/s]
    :return: (N, 3) poses in ``odom``, starting at the origin
    """
    frame = OdomFrame('twist')
    out = np.zeros((len(stamps), 3))
    for k, (s, vk, wk) in enumerate(zip(stamps, v, omega, strict=True)):
        frame.add(int(s), float(vk), float(wk))
        out[k] = frame.pose_at(int(s))
    return out


#: CDR encapsulation header, little endian (what rmw writes before the payload)
_CDR_LE = b'\x00\x01\x00\x00'


class PathBuffer:
    """The ``slam/path`` poses, kept as arrays and serialised to CDR bytes in one pass.

    A ``nav_msgs/Path`` of k poses costs k PoseStamped objects to build and k Python
    conversions to serialise on every publish; this keeps (stamp, x, y, yaw) in arrays
    and writes the message's CDR bytes (byte for byte what ``rclpy`` serialises for
    :meth:`to_msg`, checked by the tests) with numpy, for ``Publisher.publish(bytes)``.

    :param frame_id: frame of the path and of every pose
    :param max_length: keep at most this many poses, the oldest dropped (0: all)
    :raises FieldError: if max_length is negative
    """

    def __init__(self, frame_id: str, max_length: int = 0) -> None:
        """Start empty."""
        if max_length < 0:
            raise FieldError(f'max_length must be >= 0, not {max_length!r}')
        self.frame_id = str(frame_id)
        self.max_length = int(max_length)
        cap = 2 * self.max_length if self.max_length else 1024
        self._stamps = np.zeros(cap, dtype=np.int64)
        self._poses = np.zeros((cap, 3))
        self._a = self._b = 0
        self.stamp_ns = 0

    def __len__(self) -> int:
        """Return the number of poses held."""
        return self._b - self._a

    def clear(self) -> None:
        """Drop every pose."""
        self._a = self._b = 0

    def extend(self, stamps: Sequence[int] | npt.NDArray[np.int64],
               poses: Sequence[Sequence[float]] | Array) -> None:
        """Append poses in order, as :meth:`append` one by one would (e.g. a restored path).

        :param stamps: stamps [ns], (k,)
        :param poses: poses (x, y, yaw), (k, 3)
        :raises FieldError: if the shapes disagree or a stamp is outside what a ROS Time holds
        """
        st = np.asarray(stamps, dtype=np.int64).reshape(-1)
        po = np.asarray(poses, dtype=float)
        if po.shape != (st.size, 3):
            raise FieldError(f'poses must have the shape ({st.size}, 3) of the stamps, not '
                             f'{po.shape}')
        if st.size == 0:
            return
        ns_to_stamp(int(st.min()))                           # validates the range
        ns_to_stamp(int(st.max()))
        old_s, old_p = self.arrays()
        all_s, all_p = np.concatenate([old_s, st]), np.concatenate([old_p, po])
        if self.max_length:
            all_s, all_p = all_s[-self.max_length:], all_p[-self.max_length:]
        n = all_s.size
        cap = max(2 * self.max_length if self.max_length else 2 * n, n, 1024)
        self._stamps = np.zeros(cap, dtype=np.int64)
        self._poses = np.zeros((cap, 3))
        self._stamps[:n], self._poses[:n] = all_s, all_p
        self._a, self._b = 0, n
        self.stamp_ns = int(st[-1])

    def append(self, stamp_ns: int, mu_v: Sequence[float] | Array) -> None:
        """Append a pose (and stamp the path with it), dropping the oldest beyond max_length.

        :param stamp_ns: stamp [ns]
        :param mu_v: (x, y, yaw)
        :raises FieldError: if the stamp is outside what a ROS Time holds
        """
        ns_to_stamp(stamp_ns)                                # validates the range
        if self._b == self._stamps.size:
            n = len(self)
            if self.max_length and n < self._stamps.size // 2 + 1:
                self._stamps[:n] = self._stamps[self._a:self._b]     # slide back, O(1) amortised
                self._poses[:n] = self._poses[self._a:self._b]
            else:
                self._stamps = np.concatenate([self._stamps[self._a:self._b],
                                               np.zeros(max(n, 1), dtype=np.int64)])
                self._poses = np.concatenate([self._poses[self._a:self._b],
                                              np.zeros((max(n, 1), 3))])
            self._a, self._b = 0, n
        self._stamps[self._b] = int(stamp_ns)
        self._poses[self._b] = (float(mu_v[0]), float(mu_v[1]), float(mu_v[2]))
        self._b += 1
        if self.max_length and len(self) > self.max_length:
            self._a = self._b - self.max_length
        self.stamp_ns = int(stamp_ns)

    def arrays(self) -> tuple[npt.NDArray[np.int64], Array]:
        """Return copies of the stamps (k,) and poses (k, 3) held.

        :return: stamps [ns], poses (x, y, yaw)
        """
        return self._stamps[self._a:self._b].copy(), self._poses[self._a:self._b].copy()

    def to_msg(self) -> Path:
        """Return the path as a message.

        :return: the ``nav_msgs/Path``
        """
        stamps, poses = self.arrays()
        return path_from_poses(self.stamp_ns, self.frame_id, stamps, poses)

    def to_cdr(self) -> bytes:
        """Return the CDR bytes of :meth:`to_msg` (little endian, with encapsulation header).

        :return: the serialised message
        """
        frame = self.frame_id.encode() + b'\0'
        L = len(frame)
        sec, nsec = divmod(self.stamp_ns, 1_000_000_000)
        head = bytearray(np.array([sec, nsec, L], dtype='<u4').tobytes() + frame)
        head += b'\0' * (-len(head) % 4)
        k = len(self)
        head += np.array([k], dtype='<u4').tobytes()
        if k == 0:
            return _CDR_LE + bytes(head)
        # a record: sec, nanosec, frame_id (length, bytes), padding to 8, 7 doubles; the
        # first starts at len(head) (4-aligned), every later one 8-aligned
        stamps, poses = self._stamps[self._a:self._b], self._poses[self._a:self._b]
        half = 0.5 * poses[:, 2]
        values = np.zeros((k, 7))
        values[:, 0:2] = poses[:, 0:2]
        values[:, 5] = np.sin(half)
        values[:, 6] = np.cos(half)
        secs, nsecs = np.divmod(stamps, 1_000_000_000)
        out = [_CDR_LE, bytes(head)]
        for start, rows in ((len(head), slice(0, 1)), (0, slice(1, k))):
            pad = -(start + 12 + L) % 8
            size = 12 + L + pad + 56
            dt = np.dtype({'names': ['sec', 'nsec', 'len', 'frame', 'd'],
                           'formats': ['<i4', '<u4', '<u4', f'S{L}', ('<f8', (7,))],
                           'offsets': [0, 4, 8, 12, 12 + L + pad], 'itemsize': size})
            rec = np.zeros(rows.stop - rows.start if rows.stop > rows.start else 0, dtype=dt)
            rec['sec'] = secs[rows]
            rec['nsec'] = nsecs[rows]
            rec['len'] = L
            rec['frame'] = frame
            rec['d'] = values[rows]
            out.append(rec.tobytes())
        return b''.join(out)
