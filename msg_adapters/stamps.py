"""builtin_interfaces/msg/Time ⇄ integer nanoseconds."""
from __future__ import annotations

from builtin_interfaces.msg import Time

from msg_adapters.errors import FieldError, StampFieldError

_NS = 1_000_000_000
_MAX_SEC = 2 ** 31 - 1


def stamp_to_ns(stamp: Time) -> int:
    """Return a stamp as integer nanoseconds.

    :param stamp: the ROS time stamp
    :return: sec * 10⁹ + nanosec
    :raises StampFieldError: if nanosec is out of [0, 10⁹) or sec is negative
    """
    if not 0 <= stamp.nanosec < _NS:
        raise StampFieldError(f'stamp.nanosec must be in [0, {_NS}), not {stamp.nanosec!r}')
    if stamp.sec < 0:
        raise StampFieldError(f'stamp.sec must be >= 0, not {stamp.sec!r}')
    return int(stamp.sec) * _NS + int(stamp.nanosec)


def ns_to_stamp(stamp_ns: int) -> Time:
    """Return integer nanoseconds as a stamp.

    :param stamp_ns: time [ns], ≥ 0
    :return: the ROS time stamp
    :raises FieldError: if stamp_ns is negative or beyond the int32 seconds of Time
    """
    sec, nsec = divmod(int(stamp_ns), _NS)
    if stamp_ns < 0 or sec > _MAX_SEC:
        raise FieldError(f'stamp_ns must be in [0, {(_MAX_SEC + 1) * _NS}), not {stamp_ns!r}')
    return Time(sec=sec, nanosec=nsec)
