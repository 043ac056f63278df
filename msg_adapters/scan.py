"""sensor_msgs/LaserScan ⇄ numpy: the scan front-end's input.

:func:`scan_from_msg` reads a ROS message or a bag's deserialised one (any object with the
LaserScan fields; its arrays may be ``array.array`` or numpy) and checks it before use;
:func:`scan_to_msg` builds one (tests, simulators, converters).
"""
from __future__ import annotations

import array
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from sensor_msgs.msg import LaserScan

from msg_adapters.errors import FieldError, NonFiniteError, RangeError, ShapeError
from msg_adapters.stamps import ns_to_stamp, stamp_to_ns

Array = npt.NDArray[np.float64]

#: What a LaserScan, ROS or deserialised from a bag, has for :func:`scan_from_msg`.
_SCAN_ATTRS = ('header', 'angle_min', 'angle_max', 'angle_increment', 'range_min',
               'range_max', 'ranges', 'intensities')


@dataclass(frozen=True)
class Scan:
    """One checked laser scan.

    :ivar stamp_ns: header stamp [ns]
    :ivar frame_id: the laser's frame
    :ivar angle_min: bearing of the first beam [rad]
    :ivar angle_increment: bearing step [rad], non-zero
    :ivar ranges: (n,) float64 [m]; NaN and ±inf kept as given (REP 117: no measurement,
        too close, no return)
    :ivar range_min: shortest valid range [m]
    :ivar range_max: longest valid range [m]
    :ivar intensities: (n,) float64, or None when the message has none
    """

    stamp_ns: int
    frame_id: str
    angle_min: float
    angle_increment: float
    ranges: Array
    range_min: float
    range_max: float
    intensities: Array | None


def scan_from_msg(msg: Any) -> Scan:
    """Read and check a LaserScan.

    Checked: the angles and range limits finite, ``angle_increment`` non-zero,
    0 ≤ ``range_min`` < ``range_max``, ``angle_min + (n − 1)·angle_increment`` within half an
    increment of ``angle_max`` for the n ranges (a driver's off-by-one, n and n − 1 beams
    over the same span, is refused with both counts named), no range below zero other than
    −inf, ``intensities`` empty or as long as ``ranges`` and finite.

    :param msg: the ``scan`` message
    :return: the scan
    :raises FieldError: if ``msg`` is not a LaserScan
    :raises NonFiniteError: on a non-finite angle, range limit or intensity
    :raises RangeError: on a zero increment, bad range limits or a negative finite range
    :raises ShapeError: when the number of ranges disagrees with the angles, or intensities
        with the ranges
    :raises StampFieldError: if the header stamp is malformed
    """
    if not all(hasattr(msg, a) for a in _SCAN_ATTRS):
        raise FieldError(f'scan must be a sensor_msgs/msg/LaserScan, not {type(msg).__name__}')
    a0, a1, inc = float(msg.angle_min), float(msg.angle_max), float(msg.angle_increment)
    rmin, rmax = float(msg.range_min), float(msg.range_max)
    for name, v in (('angle_min', a0), ('angle_max', a1), ('angle_increment', inc),
                    ('range_min', rmin), ('range_max', rmax)):
        if not math.isfinite(v):
            raise NonFiniteError(f'scan {name} must be finite, not {v!r}')
    if inc == 0.0:
        raise RangeError('scan angle_increment must be non-zero, not 0.0')
    if not 0.0 <= rmin < rmax:
        raise RangeError(f'scan range limits must satisfy 0 <= range_min < range_max, not '
                         f'range_min = {rmin!r}, range_max = {rmax!r}')
    ranges = np.asarray(msg.ranges, dtype=np.float64).reshape(-1)
    n = ranges.size
    expected = round((a1 - a0) / inc) + 1
    if n == 0 or abs(a0 + (n - 1) * inc - a1) > 0.5 * abs(inc) + 1e-9:
        raise ShapeError(f'scan must hold (angle_max - angle_min) / angle_increment + 1 = '
                         f'{expected} ranges for angles [{a0!r}, {a1!r}] step {inc!r}, '
                         f'not {n}')
    with np.errstate(invalid='ignore'):
        neg = np.flatnonzero(np.isfinite(ranges) & (ranges < 0.0))
    if neg.size:
        raise RangeError(f'scan ranges must be >= 0 (or NaN/±inf), not '
                         f'{float(ranges[neg[0]])!r} at indices {neg[:10].tolist()}')
    inten: Array | None = np.asarray(msg.intensities, dtype=np.float64).reshape(-1)
    assert inten is not None
    if inten.size == 0:
        inten = None
    elif inten.size != n:
        raise ShapeError(f'scan intensities must be empty or hold {n} values like ranges, '
                         f'not {inten.size}')
    elif not np.all(np.isfinite(inten)):
        bad = np.flatnonzero(~np.isfinite(inten))
        raise NonFiniteError(f'scan intensities must be finite, not at indices '
                             f'{bad[:10].tolist()}')
    return Scan(stamp_to_ns(msg.header.stamp), str(msg.header.frame_id), a0, inc, ranges,
                rmin, rmax, inten)


def scan_to_msg(stamp_ns: int, frame_id: str, angle_min: float, angle_increment: float,
                ranges: npt.ArrayLike, range_min: float, range_max: float,
                intensities: npt.ArrayLike | None = None, *, scan_time: float = 0.0,
                time_increment: float = 0.0) -> LaserScan:
    """Build a LaserScan (``angle_max`` from the number of ranges).

    :param stamp_ns: header stamp [ns]
    :param frame_id: the laser's frame
    :param angle_min: bearing of the first beam [rad]
    :param angle_increment: bearing step [rad]
    :param ranges: (n,) ranges [m] (NaN/inf allowed)
    :param range_min: shortest valid range [m]
    :param range_max: longest valid range [m]
    :param intensities: (n,) or None (empty field)
    :param scan_time: time between scans [s]
    :param time_increment: time between beams [s]
    :return: the message
    :raises FieldError: if intensities are not as long as ranges
    """
    r = np.asarray(ranges, dtype=np.float32).reshape(-1)
    msg = LaserScan()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame_id
    msg.angle_min = float(angle_min)
    msg.angle_increment = float(angle_increment)
    msg.angle_max = float(angle_min + (r.size - 1) * angle_increment)
    msg.range_min, msg.range_max = float(range_min), float(range_max)
    msg.scan_time, msg.time_increment = float(scan_time), float(time_increment)
    msg.ranges = array.array('f', r.tobytes())
    if intensities is not None:
        i = np.asarray(intensities, dtype=np.float32).reshape(-1)
        if i.size != r.size:
            raise FieldError(f'intensities must hold {r.size} values like ranges, not {i.size}')
        msg.intensities = array.array('f', i.tobytes())
    return msg
