"""The soft-core node's input guard, without rclpy: refusal reasons, counters, time jumps.

Every input the node refuses is counted under one *reason* (the keys of
``rejected_inputs_<reason>`` in ``/diagnostics``, see docs/reliability.md):
:func:`input_reason` maps the typed error that refused it to that reason.
:class:`TimeJumpTracker` watches each input stream's stamps: a stamp before the stream's
previous one is refused, unless ``reset_on_time_jump`` is set and it goes back by more than
``time_jump_threshold_s``: that is a clock jump (a bag looping), the start of the stream's next
*timeline*, on which the filter restarts.
"""
from __future__ import annotations

from collections import Counter
from collections.abc import Sequence

from ekf_fpga_slam.errors import ConfigError, EkfSlamError, ModelError, StampOrderError, StateError
from msg_adapters.errors import AdapterError, reason_of

#: The reasons an input can be refused for, in the order /diagnostics lists them.
INPUT_REASONS: tuple[str, ...] = (
    'nonfinite', 'bad_fields', 'bad_layout', 'bad_shape', 'out_of_range', 'bad_stamp',
    'too_many_points', 'stamp_backwards', 'invalid', 'internal_error')


def input_reason(exc: BaseException) -> str:
    """Return the reason an input was refused for.

    :param exc: the exception that refused it (an adapter error, or the soft-core's)
    :return: one of :data:`INPUT_REASONS`
    """
    if isinstance(exc, AdapterError):
        return reason_of(exc)
    if isinstance(exc, StampOrderError):
        return 'stamp_backwards'
    if isinstance(exc, ModelError):
        return 'nonfinite'
    if isinstance(exc, StateError):
        return 'bad_shape'
    if isinstance(exc, EkfSlamError):
        return 'invalid'
    return 'internal_error'


class RejectCounts:
    """Per-reason counters of refused messages.

    :param reasons: the reasons always listed (with 0), in order
    """

    def __init__(self, reasons: Sequence[str]) -> None:
        """Start every counter at 0."""
        self.reasons = tuple(reasons)
        self._counts: Counter[str] = Counter()

    def add(self, reason: str) -> None:
        """Count one refusal.

        :param reason: its reason
        """
        self._counts[reason] += 1

    def __getitem__(self, reason: str) -> int:
        """Return the count of one reason.

        :param reason: the reason
        :return: how many messages were refused for it
        """
        return self._counts[reason]

    @property
    def total(self) -> int:
        """All refusals."""
        return sum(self._counts.values())

    def values(self, prefix: str) -> dict[str, int]:
        """Return the counters as diagnostic key/values ``<prefix>_<reason>``.

        :param prefix: the key prefix
        :return: every listed reason (0 when none), then any other reason counted
        """
        keys = [*self.reasons, *sorted(set(self._counts) - set(self.reasons))]
        return {f'{prefix}_{r}': self._counts[r] for r in keys}


class TimeJumpTracker:
    """Per-stream stamp order: refuse, or start a new timeline, when a stream's clock jumps back.

    A stamp equal to the stream's previous one is a *duplicate* and is admitted (what it
    means is the soft-core's policy: see docs/reliability.md).

    :param streams: the stream names
    :param reset_on_jump: a stamp more than ``threshold_ns`` before the stream's previous one
        starts the stream's next timeline (True) or is refused (False)
    :param threshold_ns: smallest step back that is a clock jump [ns], ≥ 0; a smaller step
        back is always refused
    :raises ConfigError: on no streams or a negative threshold
    """

    def __init__(self, streams: Sequence[str], reset_on_jump: bool,
                 threshold_ns: int = 0) -> None:
        """Start every stream on timeline 0 with no stamp seen."""
        if not streams:
            raise ConfigError('streams must not be empty')
        if threshold_ns < 0:
            raise ConfigError(f'threshold_ns must be >= 0, not {threshold_ns!r}')
        self.threshold_ns = int(threshold_ns)
        self.reset_on_jump = bool(reset_on_jump)
        self._last: dict[str, int | None] = dict.fromkeys(streams, None)
        self._timeline = dict.fromkeys(streams, 0)
        self._newest: dict[int, int] = {}
        self.jumps = 0
        self.joins = 0

    def last_stamp(self, stream: str) -> int | None:
        """Return the last stamp admitted on a stream.

        :param stream: the stream
        :return: its stamp [ns], or None before the first
        """
        return self._last[stream]

    def admit(self, stream: str, stamp_ns: int) -> tuple[int, bool]:
        """Admit one message's stamp (nothing changes when it is refused).

        With ``reset_on_jump``, a stream on an older timeline than another's *joins* the
        newest timeline when its stamp is within ``threshold_ns`` of the newest stamp seen on
        it (the stream did not jump itself: e.g. one stale message on the other topic started
        the new timeline); further from it, its messages stay on their old timeline.

        :param stream: its stream
        :param stamp_ns: its stamp [ns]
        :return: (its timeline, whether the stamp duplicates the stream's previous one)
        :raises ConfigError: for an unknown stream
        :raises StampOrderError: if the stamp is before the stream's previous one, and
            ``reset_on_jump`` is false or the step back is not more than ``threshold_ns``
        """
        if stream not in self._last:
            raise ConfigError(f'stream must be one of {list(self._last)}, not {stream!r}')
        last = self._last[stream]
        timeline = self._timeline[stream]
        top = max(self._timeline.values())
        joined = False
        if self.reset_on_jump and timeline < top:
            ref = self._newest.get(top)
            if ref is not None and abs(stamp_ns - ref) <= self.threshold_ns:
                timeline, last, joined = top, None, True
        if last is not None and stamp_ns < last:
            back = last - stamp_ns
            if not self.reset_on_jump or back <= self.threshold_ns:
                why = ('reset_on_time_jump is false' if not self.reset_on_jump else
                       f'not a clock jump: <= time_jump_threshold_s = '
                       f'{self.threshold_ns * 1e-9} s')
                raise StampOrderError(
                    f'{stream} header.stamp must be >= the previous {stream} stamp {last} ns, '
                    f'not {stamp_ns} ns (back {back * 1e-9:.9f} s; {why})')
            timeline += 1
            self.jumps += 1
        self.joins += joined
        self._timeline[stream] = timeline
        self._last[stream] = stamp_ns
        self._newest[timeline] = max(self._newest.get(timeline, stamp_ns), stamp_ns)
        for old in [t for t in self._newest if t < min(self._timeline.values())]:
            del self._newest[old]
        return timeline, last is not None and stamp_ns == last

    def timeline(self, stream: str) -> int:
        """Return a stream's current timeline.

        :param stream: the stream
        :return: the number of clock jumps it has seen, or the newer timeline it joined
        """
        return self._timeline[stream]
