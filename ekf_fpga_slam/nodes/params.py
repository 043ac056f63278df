"""The nodes' side of the parameter table: ROS descriptors, declaration and reading.

The table itself is :mod:`ekf_fpga_slam.parameters` (one row per parameter, no ROS). Every
node reads ONE params file (``/**:`` → ``ros__parameters:``) and declares only the rows that
name it; rclpy ignores overrides for parameters a node does not declare, so the file may hold
every node's parameters.

Declared values are checked twice: by the ROS descriptor (``FloatingPointRange`` /
``IntegerRange``, ``read_only``) and by the ``on_set_parameters`` callback
(:func:`check_parameters`), which also checks string choices and lets a float parameter be
written as an integer (``0`` for ``0.0``). A refused value makes the node's construction fail
with :class:`rclpy.exceptions.InvalidParameterValueException` naming the parameter, the range
and the value. Parameters are read on ``configure`` (:func:`read`): changing a writable one at
run time takes effect at the next configure (``cleanup`` → ``configure``).
"""
from __future__ import annotations

from collections.abc import Iterable
from typing import TYPE_CHECKING, Any

from ekf_fpga_slam.errors import ConfigError
from ekf_fpga_slam.parameters import SPEC_BY_NAME, Param, Values, specs_for

if TYPE_CHECKING:
    from rclpy.node import Node
    from rclpy.parameter import Parameter


def descriptor(spec: Param[bool] | Param[int] | Param[float] | Param[str]) -> Any:
    """Return the rcl_interfaces ParameterDescriptor of a row.

    :param spec: the parameter
    :return: a ParameterDescriptor with range, description (with the unit) and read_only
    """
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
    text = f'{spec.description} [{spec.unit}]' if spec.unit else spec.description
    d = ParameterDescriptor(description=text, read_only=spec.read_only)
    if spec.choices:
        d.additional_constraints = 'one of: ' + ', '.join(spec.choices)
    if isinstance(spec.default, float):
        # Accept an integer in a params file for a float parameter; the callback converts.
        d.dynamic_typing = True
        if spec.low is not None and spec.high is not None:
            d.floating_point_range = [FloatingPointRange(
                from_value=float(spec.low), to_value=float(spec.high), step=0.0)]
    elif isinstance(spec.default, int) and not isinstance(spec.default, bool):
        if spec.low is not None and spec.high is not None:
            d.integer_range = [IntegerRange(from_value=int(spec.low), to_value=int(spec.high),
                                            step=1)]
    return d


def check_parameters(params: Iterable[Parameter]) -> Any:
    """Check our parameters against their rows (the ``on_set_parameters`` callback).

    :param params: the parameters being set
    :return: a SetParametersResult, unsuccessful with the reason on the first bad value
    """
    from rcl_interfaces.msg import SetParametersResult
    for p in params:
        spec = SPEC_BY_NAME.get(p.name)
        if spec is None:
            continue
        try:
            spec.check(p.value)
        except ConfigError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
    return SetParametersResult(successful=True)


def declare(node: Node, role: str) -> None:
    """Declare a node's parameters (with descriptors) and install the checking callback.

    :param node: the rclpy node
    :param role: ``SOFTCORE``, ``ACCELERATOR`` or ``EXTRACTOR`` (ekf_fpga_slam.parameters)
    :raises rclpy.exceptions.InvalidParameterValueException: if an override is refused
    :raises rclpy.exceptions.InvalidParameterTypeException: on an override of a wrong type
    """
    node.add_on_set_parameters_callback(check_parameters)
    for spec in specs_for(role):
        node.declare_parameter(spec.name, spec.default, descriptor(spec))


def read(node: Node, role: str, changes: dict[str, object] | None = None) -> Values:
    """Read a node's declared parameter values.

    :param node: the rclpy node
    :param role: ``SOFTCORE``, ``ACCELERATOR`` or ``EXTRACTOR``
    :param changes: name → value about to be set (in an ``on_set_parameters`` callback),
        read in place of the node's current values
    :return: the checked values
    :raises ConfigError: if a value does not fit its row
    """
    changes = changes or {}
    return Values({s.name: changes.get(s.name, node.get_parameter(s.name).value)
                   for s in specs_for(role)}, role)
