"""The accelerator side of the offload channel, without rclpy: decode, apply, account.

:class:`OffloadServer` turns request messages into reply messages through an
:class:`~ekf_fpga_slam.accelerator.machine.Accelerator`. The accelerator does the sequence
check (a duplicate is never applied twice, a gap is refused); the server only adds:

* validation of the message (``msg_adapters.offload``): a malformed request is counted and
  answered with ``Status.REJECTED`` when its ``seq``/``epoch`` are readable; the
  accelerator's state is not touched;
* counting resends: the accelerator answers a resend of the last applied request with its
  original reply (read blocks included, nothing applied); older resends get DUPLICATE;
* pause: while paused, requests are queued unanswered and applied in order on resume;
* per-iteration accounting: an iteration is every operation of one input (same
  ``stamp_ns`` and epoch): emulated cycles and time, host compute time, FLOPs per equation,
  bytes per bank, and the real-time margin at the configured rate.
"""
from __future__ import annotations

import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from ekf_fpga_slam.accelerator.machine import Accelerator
from ekf_fpga_slam.protocol import Join, Reply, Request, Status
from msg_adapters.errors import AdapterError, reason_of
from msg_adapters.offload import msg_to_request, reply_to_msg, request_header


@dataclass
class Iteration:
    """The accelerator's work for one input (all operations with one stamp).

    :ivar stamp_ns: the input's stamp
    :ivar epoch: the soft-core epoch
    :ivar ops: operation name → count
    :ivar cycles: emulated cycles
    :ivar emulated_s: emulated time [s]
    :ivar host_s: host compute time of ``Accelerator.handle`` [s]
    :ivar flops: FLOPs per equation key
    :ivar bank_read: bytes read per bank
    :ivar bank_written: bytes written per bank
    :ivar n_features: landmarks after the iteration
    :ivar join_cycles: of ``cycles``, those of Join operations (``mapping: local``)
    :ivar join_emulated_s: of ``emulated_s``, that of Join operations [s]
    """

    stamp_ns: int
    epoch: int
    ops: Counter[str] = field(default_factory=Counter)
    cycles: int = 0
    emulated_s: float = 0.0
    host_s: float = 0.0
    flops: Counter[str] = field(default_factory=Counter)
    bank_read: npt.NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    bank_written: npt.NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    n_features: int = 0
    join_cycles: int = 0
    join_emulated_s: float = 0.0

    def add_traffic(self, read: npt.ArrayLike, written: npt.ArrayLike) -> None:
        """Accumulate bytes per bank.

        :param read: bytes read per bank
        :param written: bytes written per bank
        """
        r = np.asarray(read, dtype=np.int64)
        w = np.asarray(written, dtype=np.int64)
        if self.bank_read.size == 0:
            self.bank_read = np.zeros_like(r)
            self.bank_written = np.zeros_like(w)
        self.bank_read = self.bank_read + r
        self.bank_written = self.bank_written + w

    def values(self, rate_hz: float) -> dict[str, object]:
        """Return the iteration as diagnostic key/values.

        :param rate_hz: the target iteration rate
        :return: key → value (keys documented in docs/interface.md)
        """
        budget = 1.0 / rate_hz
        out: dict[str, object] = {
            'stamp_ns': self.stamp_ns,
            'n_features': self.n_features,
            'ops': ' '.join(f'{k}={v}' for k, v in sorted(self.ops.items())),
            'emulated_cycles': self.cycles,
            'emulated_time_s': self.emulated_s,
            'host_time_s': self.host_s,
            'budget_s': budget,
            'realtime_margin_s': budget - self.emulated_s,
            'host_realtime_margin_s': budget - self.host_s,
            'join_cycles': self.join_cycles,
            'join_emulated_time_s': self.join_emulated_s,
        }
        for key in sorted(self.flops, key=_flops_order):
            out[f'flops_eq{key}' if key[:1].isdigit() else f'flops_{key}'] = self.flops[key]
        out['flops_total'] = int(sum(self.flops.values()))
        for b in range(self.bank_read.size):
            out[f'bank{b}_read_bytes'] = int(self.bank_read[b])
            out[f'bank{b}_written_bytes'] = int(self.bank_written[b])
        return out


def _flops_order(key: str) -> tuple[int, str]:
    return (int(key), '') if key.isdigit() else (10 ** 6, key)


#: Reasons a malformed request is counted under (``requests_malformed_<reason>``).
MALFORMED_REASONS: tuple[str, ...] = (
    'unknown_op', 'bad_fields', 'bad_layout', 'bad_shape', 'nonfinite', 'out_of_range',
    'index_out_of_range', 'invalid')


@dataclass
class ServerStats:
    """Counters of the offload channel (accelerator side)."""

    received: int = 0
    applied: int = 0
    duplicates: int = 0
    resent_replies: int = 0
    out_of_order: int = 0
    rejected: int = 0
    capacity: int = 0
    malformed: int = 0
    unanswerable: int = 0
    dropped_while_paused: int = 0
    last_error: str = ''
    malformed_by_reason: Counter[str] = field(default_factory=Counter)

    def values(self) -> dict[str, object]:
        """Return the counters as diagnostic key/values.

        :return: key → value (``requests_malformed_<reason>`` for every reason)
        """
        out: dict[str, object] = {f'requests_{k}' if k != 'last_error' else k: v
                                  for k, v in self.__dict__.items()
                                  if k != 'malformed_by_reason'}
        by = self.malformed_by_reason
        for r in [*MALFORMED_REASONS, *sorted(set(by) - set(MALFORMED_REASONS))]:
            out[f'requests_malformed_{r}'] = by[r]
        return out


class OffloadServer:
    """Apply offload request messages to an accelerator, strictly in sequence.

    :param accelerator: the emulated accelerator (it owns the state and the seq check)
    :param rate_hz: the target iteration rate for the real-time margin
    :param max_held: requests queued at most while paused (the oldest are dropped beyond)
    :param encode_reply: how :meth:`handle_msg` encodes a reply: the message
        (:func:`~msg_adapters.offload.reply_to_msg`) or its CDR bytes
        (:func:`~msg_adapters.offload.reply_to_cdr`, what the node publishes)
    """

    def __init__(self, accelerator: Accelerator, rate_hz: float, max_held: int = 10_000,
                 encode_reply: Callable[[Reply], Any] = reply_to_msg) -> None:
        """Wrap an accelerator."""
        self.accelerator = accelerator
        self.encode_reply = encode_reply
        self.rate_hz = rate_hz
        self.stats = ServerStats()
        self._last_ok: Reply | None = None
        self._open: Iteration | None = None
        self.finished: list[Iteration] = []
        self.dirty = True
        self._paused = False
        self._held: deque[object] = deque(maxlen=max_held)
        #: the input stamp of the last applied request (0 before any): the data time of the
        #: state, which the map and markers carry
        self.state_stamp_ns = 0

    # -- requests ------------------------------------------------------------------------
    def _state_reply(self, seq: int, epoch: int, status: Status, error: str) -> Reply:
        mu_v, Sigma_vv = self.accelerator.pose()
        return Reply(seq=seq, epoch=epoch, accel_epoch=self.accelerator.accel_epoch,
                     status=status, error=error, n_features=self.accelerator.n_features,
                     mu_v=mu_v, Sigma_vv=Sigma_vv, last_applied=self.accelerator.last_applied)

    # -- pause ---------------------------------------------------------------------------
    @property
    def paused(self) -> bool:
        """Whether requests are queued instead of applied."""
        return self._paused

    @property
    def held(self) -> int:
        """Requests queued while paused."""
        return len(self._held)

    def pause(self) -> None:
        """Stop applying requests: queue them (unanswered) until :meth:`resume`."""
        self._paused = True

    def resume(self) -> list[Any]:
        """Apply the queued requests in arrival order and return their replies.

        :return: the encoded replies (the unanswerable ones left out)
        """
        self._paused = False
        out: list[Any] = []
        while self._held:
            reply = self.handle_msg(self._held.popleft())
            if reply is not None:
                out.append(reply)
        return out

    def handle_msg(self, msg: object) -> Any:
        """Decode, apply and answer one request message (queue it while paused).

        :param msg: the ``accelerator/request`` message
        :return: the reply, encoded by ``encode_reply``, or None for a request too broken to
            answer or held
        """
        if self._paused:
            if len(self._held) == self._held.maxlen:
                self.stats.dropped_while_paused += 1   # the soft-core re-sends on timeout
            self._held.append(msg)
            return None
        self.stats.received += 1
        try:
            request = msg_to_request(msg, max_index=self.accelerator.config.capacity)
        except AdapterError as exc:
            self.stats.malformed += 1
            self.stats.malformed_by_reason[reason_of(exc)] += 1
            self.stats.last_error = str(exc)
            header = request_header(msg)
            if header is None:
                self.stats.unanswerable += 1
                return None
            return self.encode_reply(self._state_reply(header[0], header[1], Status.REJECTED,
                                                       f'malformed request: {exc}'))
        return self.encode_reply(self.handle(request))

    def handle(self, request: Request) -> Reply:
        """Apply one decoded request through the accelerator's sequence check.

        :param request: the request
        :return: the reply
        """
        it = self._open
        new_input = it is not None and (it.stamp_ns, it.epoch) != (request.stamp_ns,
                                                                    request.epoch)
        t0 = time.perf_counter()
        reply = self.accelerator.handle(request)
        host_s = time.perf_counter() - t0
        status = reply.status
        if self.accelerator.answered_resend:
            # a resend of the last applied request: its original reply, nothing applied
            self.stats.duplicates += 1
            self.stats.resent_replies += 1
            return reply
        if status == Status.OK:
            if it is not None and new_input:
                # the last input has ended: its pass is its own. Only an applied request
                # ends it, so a refused one leaves the state bit for bit as it was.
                self._end_input(it)
            self.stats.applied += 1
            self._last_ok = reply
            self.dirty = True
            if request.stamp_ns > 0:
                self.state_stamp_ns = request.stamp_ns
            self._account(request, reply, host_s)
        elif status == Status.DUPLICATE:
            self.stats.duplicates += 1
        elif status == Status.OUT_OF_ORDER:
            self.stats.out_of_order += 1
        elif status == Status.CAPACITY:
            self.stats.capacity += 1
        else:
            self.stats.rejected += 1
        if status not in (Status.OK, Status.DUPLICATE):
            self.stats.last_error = reply.error
        return reply

    # -- iterations ----------------------------------------------------------------------
    def _account(self, request: Request, reply: Reply, host_s: float) -> None:
        it = self._open
        if it is None or (it.stamp_ns, it.epoch) != (request.stamp_ns, request.epoch):
            self._close(wait=False)                # handle() ended that input before this
            it = self._open = Iteration(request.stamp_ns, request.epoch)
        it.ops[type(request.op).__name__.lower()] += 1
        it.cycles += reply.cycles
        it.emulated_s += reply.emulated_s
        if isinstance(request.op, Join):
            it.join_cycles += reply.cycles
            it.join_emulated_s += reply.emulated_s
        it.host_s += host_s
        it.n_features = reply.n_features
        report = self.accelerator.last_report
        if report is not None:
            it.flops.update({str(k): int(v) for k, v in report.flops.items()})
            it.add_traffic([b.read_bytes for b in report.bank_bytes],
                           [b.write_bytes for b in report.bank_bytes])

    def close_iteration(self) -> Iteration | None:
        """Close the open iteration (it then appears in :attr:`finished`).

        :return: the closed iteration, or None if none was open
        """
        return self._close(wait=True)

    def _close(self, wait: bool) -> Iteration | None:
        it, self._open = self._open, None
        if it is not None:
            if wait:
                self._end_input(it)
            self.finished.append(it)
        return it

    def _end_input(self, it: Iteration) -> None:
        """End an input: its stacked downdates in one pass (emulated and host time in ``it``).

        The emulate backend's pass (:meth:`Accelerator.end_input`) is a schedule: its
        cycles, FLOPs and bytes join the input's; the host backend's is host time only.
        """
        t0 = time.perf_counter()
        report = self.accelerator.end_input()
        if report is not None:
            it.cycles += report.cycles
            it.emulated_s += report.time_s
            it.flops.update({str(k): int(v) for k, v in report.flops.items()})
            it.add_traffic([b.read_bytes for b in report.bank_bytes],
                           [b.write_bytes for b in report.bank_bytes])
        it.host_s += time.perf_counter() - t0 + self._wait_for_pass()

    def _wait_for_pass(self) -> float:
        """End the input for the host backend: apply its stacked downdates, wait for the pass.

        The host backend defers the downdates of an input's updates and applies them in one
        pass (up to ``fuse`` updates per pass); the input ends when a request of another
        stamp is applied or the iteration is closed, so an input costs one pass, not one
        per update.

        :return: the seconds taken (0 for the other backends), counted in ``host_time_s``
        """
        from ekf_fpga_slam.accelerator.host import HostBackend
        backend = self.accelerator.backend
        if not isinstance(backend, HostBackend):
            return 0.0
        t0 = time.perf_counter()
        backend.flush()
        return time.perf_counter() - t0

    def take_finished(self) -> list[Iteration]:
        """Return and forget the iterations closed since the last call.

        :return: closed iterations, oldest first
        """
        out, self.finished = self.finished, []
        return out

    @property
    def has_open_iteration(self) -> bool:
        """Whether operations are being accumulated into an iteration."""
        return self._open is not None
