"""Typed errors of msg_adapters: messages name the field, what must hold and what was given."""
from __future__ import annotations


class AdapterError(ValueError):
    """A ROS message could not be converted: the field named in the message is wrong."""


class FieldError(AdapterError):
    """A message field has the wrong type, shape, datatype or a non-finite value."""


class UnknownOperationError(AdapterError):
    """An offload message carries an operation code this version does not know."""
