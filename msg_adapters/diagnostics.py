"""``diagnostic_msgs/DiagnosticArray`` builders and readers (key/value health records)."""
from __future__ import annotations

from collections.abc import Iterable, Mapping

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

from msg_adapters.cdr import CdrWriter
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
    _check_level(level)
    return DiagnosticStatus(level=level, name=name, message=message, hardware_id=hardware_id,
                            values=[KeyValue(key=k, value=_text(v)) for k, v in values.items()])


def _check_level(level: bytes) -> None:
    if level not in (OK, WARN, ERROR, STALE):
        raise FieldError(f'level must be one of OK, WARN, ERROR, STALE, not {level!r}')


#: one status' arguments of :func:`status`: name, hardware_id, level, message, values
StatusArgs = tuple[str, str, bytes, str, Mapping[str, object]]


def array_cdr(stamp_ns: int, statuses: Iterable[StatusArgs]) -> bytes:
    """Return the CDR bytes of ``array(stamp_ns, [status(*a) for a in statuses])``.

    Written without building the messages (``Publisher.publish(bytes)``).

    :param stamp_ns: stamp [ns]
    :param statuses: each status' arguments of :func:`status`
    :return: the serialised ``diagnostic_msgs/DiagnosticArray``
    :raises FieldError: if a level is not one of the four levels
    """
    items = list(statuses)
    w = CdrWriter()
    w.header(stamp_ns, '')
    w.u32(len(items))
    for name, hardware_id, level, message, values in items:
        _check_level(level)
        w.buf += level
        w.string(name)
        w.string(message)
        w.string(hardware_id)
        w.u32(len(values))
        for k, v in values.items():
            w.string(k)
            w.string(_text(v))
    return w.bytes()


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
