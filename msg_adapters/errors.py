"""Typed errors of msg_adapters: messages name the field, what must hold and what was given."""
from __future__ import annotations


class AdapterError(ValueError):
    """A ROS message could not be converted: the field named in the message is wrong."""


class FieldError(AdapterError):
    """A message field has the wrong type, shape, datatype or a non-finite value."""


class UnknownOperationError(AdapterError):
    """An offload message carries an operation code this version does not know."""


# -- refusal reasons -------------------------------------------------------------------------
# Each subclass below carries the ``reason`` a node counts it under in /diagnostics
# (``rejected_inputs_<reason>``, ``requests_malformed_<reason>``; docs/reliability.md).
class NonFiniteError(FieldError):
    """A value that must be finite is NaN or ±Inf."""

    reason = 'nonfinite'


class FieldTypeError(FieldError):
    """A field is missing, unknown, repeated, or has the wrong datatype or count."""

    reason = 'bad_fields'


class LayoutError(FieldError):
    """Declared sizes (width, height, point_step, row_step, dim sizes) disagree with the data."""

    reason = 'bad_layout'


class ShapeError(FieldError):
    """A field has the wrong number of elements for its shape."""

    reason = 'bad_shape'


class RangeError(FieldError):
    """A value is outside its allowed range (non-integral or out-of-range integer, speed, id)."""

    reason = 'out_of_range'


class IndexRangeError(RangeError):
    """A feature index is not below the number of slots it must address."""

    reason = 'index_out_of_range'


class StampFieldError(FieldError):
    """A header stamp is malformed (nanosec out of [0, 10⁹), negative sec)."""

    reason = 'bad_stamp'


class TooManyPointsError(FieldError):
    """A cloud holds more points than the node accepts in one frame."""

    reason = 'too_many_points'


def reason_of(exc: BaseException) -> str:
    """Return the diagnostic reason of a refused message.

    :param exc: the exception that refused it
    :return: the ``reason`` of its class (``'unknown_op'`` for
        :class:`UnknownOperationError`, ``'invalid'`` for any other :class:`AdapterError`
        without one, ``'internal_error'`` for an exception that is not an AdapterError)
    """
    if isinstance(exc, UnknownOperationError):
        return 'unknown_op'
    if isinstance(exc, AdapterError):
        return str(getattr(exc, 'reason', 'invalid'))
    return 'internal_error'
