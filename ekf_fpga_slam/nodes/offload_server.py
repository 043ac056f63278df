"""The accelerator side of the offload channel, without rclpy: decode, apply, account.

:class:`OffloadServer` turns request messages into reply messages through an
:class:`~ekf_fpga_slam.accelerator.machine.Accelerator`. The accelerator does the sequence
check (a duplicate is never applied twice, a gap is refused); the server only adds:

* validation of the message (``msg_adapters.offload``): a malformed request is counted and
  answered with ``Status.REJECTED`` when its ``seq``/``epoch`` are readable; the
  accelerator's state is not touched;
* the answer to a resend: when the accelerator reports a request as a duplicate of the last
  one it applied, the original reply is sent again (so a soft-core whose reply was lost
  gets what it needs), still without applying anything;
* per-iteration accounting: an iteration is every operation of one input (same
  ``stamp_ns`` and epoch): emulated cycles and time, host compute time, FLOPs per equation,
  bytes per bank, and the real-time margin at the configured rate.
"""
from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
from std_msgs.msg import Float64MultiArray

from ekf_fpga_slam.accelerator.machine import Accelerator
from ekf_fpga_slam.protocol import Reply, Request, Status
from msg_adapters.errors import AdapterError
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
        :return: key → value (keys documented in docs/ros_interface.md)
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
    last_error: str = ''

    def values(self) -> dict[str, object]:
        """Return the counters as diagnostic key/values.

        :return: key → value
        """
        return {f'requests_{k}' if k != 'last_error' else k: v
                for k, v in self.__dict__.items()}


class OffloadServer:
    """Apply offload request messages to an accelerator, strictly in sequence.

    :param accelerator: the emulated accelerator (it owns the state and the seq check)
    :param rate_hz: the target iteration rate for the real-time margin
    """

    def __init__(self, accelerator: Accelerator, rate_hz: float) -> None:
        """Wrap an accelerator."""
        self.accelerator = accelerator
        self.rate_hz = rate_hz
        self.stats = ServerStats()
        self._last_ok: Reply | None = None
        self._open: Iteration | None = None
        self.finished: list[Iteration] = []
        self.dirty = True

    # -- requests ------------------------------------------------------------------------
    def _state_reply(self, seq: int, epoch: int, status: Status, error: str) -> Reply:
        mu_v, Sigma_vv = self.accelerator.pose()
        return Reply(seq=seq, epoch=epoch, accel_epoch=self.accelerator.accel_epoch,
                     status=status, error=error, n_features=self.accelerator.n_features,
                     mu_v=mu_v, Sigma_vv=Sigma_vv, last_applied=self.accelerator.last_applied)

    def handle_msg(self, msg: object) -> Float64MultiArray | None:
        """Decode, apply and answer one request message.

        :param msg: the ``accelerator/request`` message
        :return: the reply message, or None for a request too broken to answer
        """
        self.stats.received += 1
        try:
            request = msg_to_request(msg, max_index=self.accelerator.config.capacity)
        except AdapterError as exc:
            self.stats.malformed += 1
            self.stats.last_error = str(exc)
            header = request_header(msg)
            if header is None:
                self.stats.unanswerable += 1
                return None
            return reply_to_msg(self._state_reply(header[0], header[1], Status.REJECTED,
                                                  f'malformed request: {exc}'))
        return reply_to_msg(self.handle(request))

    def handle(self, request: Request) -> Reply:
        """Apply one decoded request through the accelerator's sequence check.

        :param request: the request
        :return: the reply
        """
        t0 = time.perf_counter()
        reply = self.accelerator.handle(request)
        host_s = time.perf_counter() - t0
        status = reply.status
        if status == Status.OK:
            self.stats.applied += 1
            self._last_ok = reply
            self.dirty = True
            self._account(request, reply, host_s)
        elif status == Status.DUPLICATE:
            self.stats.duplicates += 1
            last = self._last_ok
            if last is not None and (last.seq, last.epoch) == (request.seq, request.epoch):
                self.stats.resent_replies += 1
                reply = last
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
            self.close_iteration()
            it = self._open = Iteration(request.stamp_ns, request.epoch)
        it.ops[type(request.op).__name__.lower()] += 1
        it.cycles += reply.cycles
        it.emulated_s += reply.emulated_s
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
        it, self._open = self._open, None
        if it is not None:
            self.finished.append(it)
        return it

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
