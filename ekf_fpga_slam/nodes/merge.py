"""Merge input streams into one stamp-ordered stream (no rclpy).

DDS keeps the order within one topic but not across topics: an ``odom`` message and a
``landmarks`` frame published in stamp order may be delivered the other way round. The
soft-core needs one time-ordered stream, so :class:`StampMerger` holds each message until
it is known to be the earliest: a queued message is released when every other stream
either has a message queued (necessarily not earlier) or has already delivered one with a
stamp at or after it (its watermark). A stream that stays silent would hold the others
forever, so a message that has waited ``timeout_s`` (wall clock) is released anyway, once
every stream it waits for has been silent that long too: a stream still delivering (a
backlog drained one message at a time, with stamps still before the held one) is catching
up, and releasing early would refuse the rest of its backlog as out of order. Equal
stamps keep their arrival order.

Time jumps: every message carries a ``timeline`` (0 unless given), the number of times its
stream's clock has jumped back. Messages are ordered by (timeline, stamp), so after a bag
loops, the messages of the old timeline that are still held (or still in flight on the other
topic) are released before any message of the new one.
"""
from __future__ import annotations

import heapq
import itertools
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Generic, TypeVar

from ekf_fpga_slam.errors import ConfigError

T = TypeVar('T')


@dataclass(order=True)
class _Entry(Generic[T]):
    timeline: int
    stamp_ns: int
    order: int
    stream: str = field(compare=False)
    arrived_s: float = field(compare=False)
    item: T = field(compare=False)


class StampMerger(Generic[T]):
    """A k-way merge of time-stamped streams with watermarks and a wait limit.

    :param streams: the stream names
    :param timeout_s: release a message after it has waited this long [s], > 0
    :raises ConfigError: on no streams or a timeout ≤ 0
    """

    def __init__(self, streams: Sequence[str], timeout_s: float) -> None:
        """Start with empty queues and no watermarks."""
        if not streams:
            raise ConfigError('streams must not be empty')
        if not timeout_s > 0.0:
            raise ConfigError(f'timeout_s must be > 0, not {timeout_s!r}')
        self.timeout_s = float(timeout_s)
        self._heap: list[_Entry[T]] = []
        self._queued = dict.fromkeys(streams, 0)
        self._watermark: dict[str, tuple[int, int] | None] = dict.fromkeys(streams, None)
        self._arrived: dict[str, float] = {}
        self._order = itertools.count()
        self.released_by_timeout = 0

    def __len__(self) -> int:
        """Return the number of messages held."""
        return len(self._heap)

    def push(self, stream: str, stamp_ns: int, item: T, now_s: float,
             timeline: int = 0) -> None:
        """Queue a message.

        :param stream: its stream
        :param stamp_ns: its stamp [ns]
        :param item: the payload
        :param now_s: the current wall-clock time [s]
        :param timeline: its stream's time-jump count (ordered before the stamp)
        :raises ConfigError: for an unknown stream
        """
        if stream not in self._queued:
            raise ConfigError(f'stream must be one of {list(self._queued)}, not {stream!r}')
        key = (int(timeline), int(stamp_ns))
        heapq.heappush(self._heap, _Entry(key[0], key[1], next(self._order), stream, now_s,
                                          item))
        self._queued[stream] += 1
        self._arrived[stream] = now_s
        mark = self._watermark[stream]
        if mark is None or key > mark:
            self._watermark[stream] = key

    def _safe(self, head: _Entry[T]) -> bool:
        for name, count in self._queued.items():
            if name == head.stream or count > 0:
                continue  # a queued message of another stream is not earlier than head
            mark = self._watermark[name]
            if mark is None or mark < (head.timeline, head.stamp_ns):
                return False
        return True

    def _silent(self, head: _Entry[T], now_s: float) -> bool:
        """Whether every stream ``head`` waits for has delivered nothing for ``timeout_s``."""
        for name, count in self._queued.items():
            if name == head.stream or count > 0:
                continue
            mark = self._watermark[name]
            if mark is None or mark < (head.timeline, head.stamp_ns):
                last = self._arrived.get(name)
                if last is not None and now_s - last < self.timeout_s:
                    return False
        return True

    def pop_ready(self, now_s: float) -> list[tuple[str, int, T]]:
        """Release every message known to be next, and those that waited too long.

        A message not known to be next is released when it has waited ``timeout_s`` and
        every stream it waits for has been silent for ``timeout_s``.

        :param now_s: the current wall-clock time [s]
        :return: (stream, stamp_ns, item) in stamp order
        """
        out: list[tuple[str, int, T]] = []
        while self._heap:
            head = self._heap[0]
            if not self._safe(head):
                if now_s - head.arrived_s < self.timeout_s or not self._silent(head, now_s):
                    break
                self.released_by_timeout += 1
            heapq.heappop(self._heap)
            self._queued[head.stream] -= 1
            out.append((head.stream, head.stamp_ns, head.item))
        return out

    def pop_oldest(self) -> tuple[str, int, T] | None:
        """Release the earliest message held, whatever the other streams hold.

        :return: (stream, stamp_ns, item), or None when nothing is held
        """
        if not self._heap:
            return None
        e = heapq.heappop(self._heap)
        self._queued[e.stream] -= 1
        return e.stream, e.stamp_ns, e.item

    def flush(self) -> list[tuple[str, int, T]]:
        """Release everything held, in stamp order.

        :return: (stream, stamp_ns, item)
        """
        out = []
        while self._heap:
            e = heapq.heappop(self._heap)
            self._queued[e.stream] -= 1
            out.append((e.stream, e.stamp_ns, e.item))
        return out
