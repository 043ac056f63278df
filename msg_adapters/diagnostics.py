"""``diagnostic_msgs/DiagnosticArray`` builders and readers (key/value health records)."""
from __future__ import annotations

from collections.abc import Iterable, Mapping

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

from msg_adapters.errors import FieldError
from msg_adapters.stamps import ns_to_stamp

OK = DiagnosticStatus.OK
WARN = DiagnosticStatus.WARN
ERROR = DiagnosticStatus.ERROR
STALE = DiagnosticStatus.STALE


def _text(value: object) -> str:
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, float):
        return repr(value)
    return str(value)


def status(name: str, hardware_id: str, level: bytes, message: str,
           values: Mapping[str, object]) -> DiagnosticStatus:
    """Build one DiagnosticStatus; values become KeyValue strings (floats via repr, exact).

    :param name: status name, e.g. ``accelerator_node: timing``
    :param hardware_id: the device (e.g. the emulated accelerator's description)
    :param level: OK, WARN, ERROR or STALE
    :param message: a short summary
    :param values: key → value
    :return: the status
    :raises FieldError: if level is not one of the four levels
    """
    if level not in (OK, WARN, ERROR, STALE):
        raise FieldError(f'level must be one of OK, WARN, ERROR, STALE, not {level!r}')
    return DiagnosticStatus(level=level, name=name, message=message, hardware_id=hardware_id,
                            values=[KeyValue(key=k, value=_text(v)) for k, v in values.items()])


def array(stamp_ns: int, statuses: Iterable[DiagnosticStatus]) -> DiagnosticArray:
    """Build a DiagnosticArray.

    :param stamp_ns: stamp [ns]
    :param statuses: the statuses
    :return: the array
    """
    msg = DiagnosticArray()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.status = list(statuses)
    return msg


def values(st: DiagnosticStatus) -> dict[str, str]:
    """Return a status' key → value map.

    :param st: the status
    :return: its values
    """
    return {kv.key: kv.value for kv in st.values}
