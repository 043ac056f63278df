"""A TF buffer without ROS: the /tf and /tf_static transforms, chained and interpolated.

What tf2's ``BufferCore`` does for the soft-core node where ``tf2_ros`` is not importable
(the PyPI environment), in plain numpy: each transform parent → child is kept with a bounded
history (``cache_s`` of stamps behind its newest; a static transform holds one value for all
time), :meth:`TfBuffer.lookup` chains the transforms through the frame tree and interpolates
each at the stamp (linear in translation, slerp in rotation). A lookup it cannot answer
raises a typed error naming the frames and stamps (:class:`~ekf_fpga_slam.errors.
UnknownFrameError`, :class:`~ekf_fpga_slam.errors.ExtrapolationError`); a refused transform
(non-finite, a zero quaternion, a second parent, a loop) leaves the buffer as it was.
"""
from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from ekf_fpga_slam.errors import ExtrapolationError, TransformError, UnknownFrameError
from ekf_fpga_slam.models import quaternion_tilt, quaternion_yaw

Array = npt.NDArray[np.float64]

#: tf2's default cache length [s]
DEFAULT_CACHE_S = 10.0


def quat_multiply(a: Array, b: Array) -> Array:
    """Return the Hamilton product a·b of quaternions (x, y, z, w).

    :param a: quaternion (4,)
    :param b: quaternion (4,)
    :return: a·b (4,)
    """
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz])


def quat_rotate(q: Array, v: Array) -> Array:
    """Rotate a vector by a unit quaternion.

    :param q: unit quaternion (x, y, z, w)
    :param v: vector (3,)
    :return: q v q⁻¹ (3,)
    """
    u, w = q[:3], q[3]
    t = 2.0 * np.cross(u, v)
    out: Array = v + w * t + np.cross(u, t)
    return out


def slerp(a: Array, b: Array, f: float) -> Array:
    """Interpolate unit quaternions a (f = 0) to b (f = 1) along the shorter arc.

    :param a: unit quaternion (4,)
    :param b: unit quaternion (4,)
    :param f: fraction in [0, 1]
    :return: the unit quaternion at f
    """
    d = float(np.dot(a, b))
    if d < 0.0:
        b, d = -b, -d
    if d > 1.0 - 1e-12:
        q = a + f * (b - a)
    else:
        theta = math.acos(min(d, 1.0))
        s = math.sin(theta)
        q = (math.sin((1.0 - f) * theta) / s) * a + (math.sin(f * theta) / s) * b
    out: Array = q / np.linalg.norm(q)
    return out


@dataclass(frozen=True)
class Transform:
    """A rigid transform: the child frame's pose in the parent frame.

    :ivar translation: (x, y, z) [m]
    :ivar rotation: unit quaternion (x, y, z, w)
    """

    translation: Array = field(default_factory=lambda: np.zeros(3))
    rotation: Array = field(default_factory=lambda: np.array([0.0, 0.0, 0.0, 1.0]))

    def __mul__(self, other: Transform) -> Transform:
        """Return self ∘ other (other expressed in self's child frame, taken to its parent)."""
        return Transform(self.translation + quat_rotate(self.rotation, other.translation),
                         quat_multiply(self.rotation, other.rotation))

    def inverse(self) -> Transform:
        """Return the inverse transform (the parent's pose in the child frame)."""
        q = self.rotation * np.array([-1.0, -1.0, -1.0, 1.0])
        return Transform(-quat_rotate(q, self.translation), q)

    def planar(self) -> Array:
        """Return (x, y, yaw): the translation's x, y and the rotation's yaw about z.

        :return: (3,) array
        """
        return np.array([self.translation[0], self.translation[1],
                         quaternion_yaw(*(float(v) for v in self.rotation))])

    def tilt(self) -> float:
        """Return the angle between the rotation's z axis and the parent's (0 when planar).

        :return: [rad]
        """
        return quaternion_tilt(*(float(v) for v in self.rotation))

    @staticmethod
    def from_planar(x: float, y: float, yaw: float) -> Transform:
        """Build the transform of a planar pose.

        :param x: [m]
        :param y: [m]
        :param yaw: rotation about z [rad]
        :return: the transform
        """
        return Transform(np.array([x, y, 0.0]),
                         np.array([0.0, 0.0, math.sin(0.5 * yaw), math.cos(0.5 * yaw)]))


def _interpolate(a: Transform, b: Transform, f: float) -> Transform:
    return Transform(a.translation + f * (b.translation - a.translation),
                     slerp(a.rotation, b.rotation, f))


class _History:
    """One parent → child transform: a static value, or samples sorted by stamp."""

    def __init__(self, static: bool) -> None:
        self.static = static
        self.stamps: list[int] = []
        self.values: list[Transform] = []

    def insert(self, stamp_ns: int, value: Transform, cache_ns: int) -> bool:
        if self.static:
            self.stamps, self.values = [stamp_ns], [value]
            return True
        if self.stamps and stamp_ns < self.stamps[-1] - cache_ns:
            return False                     # older than the cache keeps: dropped, as tf2
        i = bisect.bisect_left(self.stamps, stamp_ns)
        if i < len(self.stamps) and self.stamps[i] == stamp_ns:
            self.values[i] = value           # the same stamp again: the latest value wins
        else:
            self.stamps.insert(i, stamp_ns)
            self.values.insert(i, value)
        cut = bisect.bisect_left(self.stamps, self.stamps[-1] - cache_ns)
        if cut:
            del self.stamps[:cut], self.values[:cut]
        return True

    def at(self, stamp_ns: int, parent: str, child: str) -> Transform:
        if self.static:
            return self.values[0]
        s = self.stamps
        i = bisect.bisect_left(s, stamp_ns)
        if i < len(s) and s[i] == stamp_ns:
            return self.values[i]
        if i == 0 or i == len(s):
            raise ExtrapolationError(
                f'{parent!r} -> {child!r} at {stamp_ns} ns would be extrapolation into the '
                f'{"past" if i == 0 else "future"}: it is known from {s[0]} to {s[-1]} ns')
        f = (stamp_ns - s[i - 1]) / (s[i] - s[i - 1])
        return _interpolate(self.values[i - 1], self.values[i], f)


class TfBuffer:
    """The frame tree of /tf and /tf_static, each transform with a bounded history.

    :param cache_s: how far behind a transform's newest stamp its samples are kept [s]
    :raises TransformError: if cache_s is not positive and finite
    """

    def __init__(self, cache_s: float = DEFAULT_CACHE_S) -> None:
        """Start empty."""
        if not (math.isfinite(cache_s) and cache_s > 0.0):
            raise TransformError(f'cache_s must be positive and finite, not {cache_s!r}')
        self._cache_ns = round(cache_s * 1e9)
        self._parent: dict[str, str] = {}
        self._edges: dict[str, _History] = {}      # by child frame

    @property
    def frames(self) -> set[str]:
        """Every frame a transform has named."""
        return set(self._parent) | set(self._parent.values())

    def set_transform(self, parent: str, child: str, stamp_ns: int, translation: Array,
                      rotation: Array, static: bool = False) -> bool:
        """Add one transform: ``child``'s pose in ``parent`` at ``stamp_ns``.

        :param parent: the parent frame (``header.frame_id``)
        :param child: the child frame (``child_frame_id``)
        :param stamp_ns: its stamp [ns] (ignored for look-ups when static)
        :param translation: (x, y, z) [m]
        :param rotation: quaternion (x, y, z, w), normalised here
        :param static: from /tf_static: one value for all time
        :return: False when it is older than the cache keeps (dropped, as tf2 does)
        :raises TransformError: if a frame name is empty, parent is child, a value is not
            finite, the quaternion is zero, child already has another parent, or the
            transform would close a loop (the buffer is then unchanged)
        """
        t = np.asarray(translation, dtype=np.float64).reshape(3)
        q = np.asarray(rotation, dtype=np.float64).reshape(4)
        if not parent or not child:
            raise TransformError(f'frame names must not be empty, not {parent!r} -> {child!r}')
        if parent == child:
            raise TransformError(f'a transform must join two frames, not {parent!r} to itself')
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(q))):
            raise TransformError(f'{parent!r} -> {child!r} must be finite, not translation '
                                 f'{t.tolist()} rotation {q.tolist()}')
        norm = float(np.linalg.norm(q))
        if norm < 1e-9:
            raise TransformError(f'{parent!r} -> {child!r} rotation must be a non-zero '
                                 f'quaternion, not {q.tolist()}')
        known = self._parent.get(child)
        if known is not None and known != parent:
            raise TransformError(f'frame {child!r} already has parent {known!r}: a transform '
                                 f'from {parent!r} would give it two')
        if known is None:
            f: str | None = parent
            while f is not None:
                if f == child:
                    raise TransformError(f'{parent!r} -> {child!r} would close a loop: '
                                         f'{parent!r} descends from {child!r}')
                f = self._parent.get(f)
        hist = self._edges.get(child)
        if hist is None or hist.static != static:
            hist = _History(static)
        accepted = hist.insert(int(stamp_ns), Transform(t, q / norm), self._cache_ns)
        self._parent[child] = parent
        self._edges[child] = hist
        return accepted

    def clear_moving(self) -> None:
        """Forget every transform not from /tf_static (after the clock jumped back)."""
        for child in [c for c, h in self._edges.items() if not h.static]:
            del self._edges[child], self._parent[child]

    def _ancestry(self, frame: str) -> list[str]:
        chain = [frame]
        while chain[-1] in self._parent:
            chain.append(self._parent[chain[-1]])
        return chain

    def _chain(self, target: str, source: str) -> tuple[list[str], list[str]]:
        for f in (target, source):
            if f not in self.frames:
                raise UnknownFrameError(f'frame {f!r} must be in the transform tree; it has '
                                        f'{sorted(self.frames)}')
        up_s, up_t = self._ancestry(source), self._ancestry(target)
        common = next((f for f in up_s if f in set(up_t)), None)
        if common is None:
            raise UnknownFrameError(f'frames {target!r} and {source!r} must be in one tree: '
                                    f'their roots are {up_t[-1]!r} and {up_s[-1]!r}')
        return up_t[:up_t.index(common)], up_s[:up_s.index(common)]

    def latest_common_stamp(self, target: str, source: str) -> int | None:
        """Return the newest stamp at which every moving transform of the chain is known.

        :param target: the frame to express the pose in
        :param source: the frame whose pose is wanted
        :return: the stamp [ns], or None when the chain is static (any stamp answers)
        :raises UnknownFrameError: if a frame is unknown or the two are not connected
        """
        if target == source:
            return None
        down_t, down_s = self._chain(target, source)
        last = [self._edges[c].stamps[-1] for c in down_t + down_s if not self._edges[c].static]
        return min(last) if last else None

    def lookup(self, target: str, source: str, stamp_ns: int | None = None) -> Transform:
        """Return ``source``'s pose in ``target`` at ``stamp_ns`` (tf2's lookupTransform).

        :param target: the frame to express the pose in
        :param source: the frame whose pose is wanted
        :param stamp_ns: the stamp [ns]; None: the latest common stamp of the chain
        :return: T_target_source
        :raises UnknownFrameError: if a frame is unknown or the two are not connected
        :raises ExtrapolationError: if a transform of the chain is not known at the stamp
        """
        if target == source:
            return Transform()
        down_t, down_s = self._chain(target, source)
        if stamp_ns is None:
            stamp_ns = self.latest_common_stamp(target, source) or 0

        def up_to_common(children: list[str]) -> Transform:
            out = Transform()
            for c in children:           # child → ... → the common ancestor
                out = self._edges[c].at(stamp_ns, self._parent[c], c) * out
            return out
        return up_to_common(down_t).inverse() * up_to_common(down_s)
