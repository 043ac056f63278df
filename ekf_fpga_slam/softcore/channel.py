"""The soft-core's exactly-once offload channel to the accelerator.

One :class:`~ekf_fpga_slam.protocol.Request` is in flight at a time. Every request consumed
is logged with its outcome until a checkpoint of the accelerator covers it, so that an
accelerator restarted from an older checkpoint (an OUT_OF_ORDER reply) is re-sent exactly
the operations it lost, in seq order. Replies of another session (epoch), late duplicates and
answers to earlier sends are ignored; a reply that contradicts the request in flight twice
stops sending until :meth:`OffloadChannel.resync` starts a new session.
"""
from __future__ import annotations

import pickle
import time
from collections import deque
from collections.abc import Generator
from typing import Any, Literal

from ekf_fpga_slam.errors import ConfigError, DesyncError, ProtocolError
from ekf_fpga_slam.protocol import (
    Augment,
    Delete,
    Join,
    Operation,
    Reply,
    Request,
    Reset,
    Status,
)
from ekf_fpga_slam.softcore.records import Totals

APPLIED = (Status.OK,)

ReplyKind = Literal['ignored', 'task', 'replay', 'recovery', 'map_reset']

Task = Generator[Request, Reply, None]   # yields requests, is sent their replies


def _clock_epoch() -> int:
    return time.time_ns() // 1_000_000 % (2 ** 31)


class OffloadChannel:
    """Sequence numbers, the request in flight, the replay log and the reply checks.

    The methods that count take the owner's :class:`Totals` (requests, replies, ignored
    replies, accelerator restarts, replayed operations, replay mismatches, forgotten log
    entries, resyncs): the channel holds no counters of its own, so its state is only the
    session's.

    :param epoch: the session's id, carried by every request (default: from the clock)
    :param log_limit: operations kept while the accelerator reports no checkpoint
        (``SoftCoreConfig.replay_log_limit``)
    :raises ConfigError: if ``epoch`` is not an integer >= 0
    """

    def __init__(self, epoch: int | None, log_limit: int) -> None:
        """Start a session with nothing sent."""
        if epoch is None:
            epoch = _clock_epoch()
        if isinstance(epoch, bool) or not isinstance(epoch, int) or epoch < 0:
            raise ConfigError(f'epoch must be an integer >= 0, not {epoch!r}')
        self.epoch = epoch
        self._log_limit = log_limit
        self._seq = 0
        # the request in flight, the consumed requests not yet in a checkpoint (with their
        # outcome), and what must be re-sent after a restart
        self.inflight: Request | None = None
        self._log: deque[tuple[Request, Status]] = deque()
        self._log_floor = 0          # seqs <= this were forgotten (limit), never re-sendable
        self._checkpointed = False   # a reply of this epoch reported a checkpoint
        self.desync = ''             # why sending stopped until resync() (a DesyncError)
        self._contradictions = 0     # refused replies to the request in flight
        self._replay: deque[tuple[Request, Status]] = deque()
        self.accel_epoch: int | None = None
        self._generation: int | None = None

    # -- pickling (the soft-core's session snapshot) ---------------------------------------
    def __getstate__(self) -> dict[str, Any]:
        """Return the state to pickle, the log's entries as their own pickles in one blob.

        Each entry is pickled once, when a snapshot first finds it in the log (entries are
        immutable; the log grows at its end and is trimmed at its start), so a snapshot
        costs the entries logged since the last one, not the whole log (thousands of
        operations while a checkpoint of a large map is written).
        """
        state = dict(vars(self))
        seqs: deque[int] = state.pop('_log_seqs', deque())
        blobs: deque[bytes] = state.pop('_log_blobs', deque())
        log = self._log
        first = log[0][0].seq if log else None
        while seqs and first is not None and seqs[0] < first:
            seqs.popleft()
            blobs.popleft()
        k = len(seqs)
        if k and (first is None or k > len(log) or seqs[0] != first
                  or seqs[-1] != log[k - 1][0].seq):
            seqs.clear()                                 # the log was cleared or rebuilt
            blobs.clear()
            k = 0
        for i in range(k, len(log)):
            seqs.append(log[i][0].seq)
            blobs.append(pickle.dumps(log[i], protocol=pickle.HIGHEST_PROTOCOL))
        self.__dict__['_log_seqs'], self.__dict__['_log_blobs'] = seqs, blobs
        state['_log'] = (list(map(len, blobs)), b''.join(blobs))
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        """Restore the state pickled by :meth:`__getstate__`."""
        state = dict(state)
        sizes, blob = state['_log']
        view = memoryview(blob)
        log: deque[tuple[Request, Status]] = deque()
        at = 0
        for n in sizes:
            log.append(pickle.loads(view[at:at + n]))
            at += n
        state['_log'] = log
        self.__dict__.update(state)

    # -- state ----------------------------------------------------------------------------
    @property
    def idle(self) -> bool:
        """Whether nothing is in flight and nothing awaits re-sending."""
        return not self._replay and self.inflight is None

    @property
    def log_length(self) -> int:
        """Operations kept for re-sending (not yet covered by a confirmed checkpoint)."""
        return len(self._log)

    @property
    def replaying(self) -> int:
        """Operations still to re-send after an accelerator restart."""
        return len(self._replay)

    # -- sending --------------------------------------------------------------------------
    def request(self, op: Operation, stamp_ns: int, read: tuple[int, ...] = (),
                marginals: bool = False) -> Request:
        """Return a new request of this session (the next seq), not yet sent.

        :param op: the operation
        :param stamp_ns: the input stamp it belongs to [ns]
        :param read: feature indices to read back with the reply
        :param marginals: whether the reply carries their marginal blocks
        :return: the request
        """
        self._seq += 1
        return Request(self._seq, self.epoch, op, read, marginals, stamp_ns)

    def take_replay(self, totals: Totals) -> Request | None:
        """Return the next operation to re-send after a restart (None: none).

        :param totals: counts it in ``replayed_ops``
        :return: the request to send
        """
        if not self._replay:
            return None
        totals.replayed_ops += 1
        return self._replay[0][0]

    @property
    def blocked(self) -> bool:
        """Whether nothing may be sent: a request is in flight, or the channel desynchronised."""
        return self.inflight is not None or bool(self.desync)

    def send(self, req: Request, totals: Totals) -> Request:
        """Put ``req`` in flight and return it.

        :param req: the request (a new one, or the replay's next)
        :param totals: counts it in ``requests``
        :return: ``req``
        """
        self.inflight = req
        self._contradictions = 0
        totals.requests += 1
        return req

    # -- receiving ------------------------------------------------------------------------
    def receive(self, reply: Reply, n_features: int | None, totals: Totals) -> ReplyKind:
        """Check and consume the reply to the request in flight.

        'task': a new request's outcome (logged), for the caller to apply; 'map_reset': the
        accelerator's map was reset under the caller (its ``map_generation`` changed); the
        others ('ignored', 'replay', 'recovery') need nothing from the caller.

        :param reply: the accelerator's reply
        :param n_features: the caller's feature count, to check the reply's against (None:
            not known yet, not checked)
        :param totals: the counters
        :return: the reply's kind ('task' and 'map_reset' answer the request that was in
            flight)
        :raises ProtocolError: if the reply answers a request not sent, or is the first to
            contradict the request in flight: nothing changes, the request stays in flight
        :raises DesyncError: if a second reply contradicts the request in flight, or the
            operations a restarted accelerator needs are no longer in the log
        """
        req = self.inflight
        if reply.epoch != self.epoch or (reply.seq <= self._seq and (
                req is None or reply.seq != req.seq)):
            totals.ignored_replies += 1
            return 'ignored'
        if req is None or reply.seq != req.seq:
            raise ProtocolError(f'reply seq must answer the request sent '
                                f'({req.seq if req is not None else "none"}), '
                                f'not {reply.seq}')
        try:
            self._precheck(req, reply, n_features)
        except ProtocolError as exc:
            self._contradictions += 1
            if self._contradictions < 2:
                raise   # refused, the request stays in flight: a right answer may follow
            raise self.desynchronise(req, reply, exc) from exc
        try:
            return self._consume(req, reply, totals)
        except ProtocolError as exc:
            raise self.desynchronise(req, reply, exc) from exc

    def _is_replay(self, req: Request) -> bool:
        return bool(self._replay) and req is self._replay[0][0]

    def _is_map_reset(self, reply: Reply) -> bool:
        return self._generation is not None and reply.map_generation != self._generation

    def _precheck(self, req: Request, reply: Reply, n_features: int | None) -> None:
        """Check the reply to ``req`` against it before anything changes."""
        if reply.status == Status.DUPLICATE:
            ahead = '' if reply.last_applied < req.seq else (
                f'; the accelerator has applied this session up to seq {reply.last_applied} '
                f'and keeps no reply to request {req.seq} (as for a soft-core resumed from a '
                f"snapshot older than the replies the accelerator's checkpoint holds): "
                f're-synchronising from its state applies the inputs of seqs {req.seq}..'
                f'{reply.last_applied} again')
            raise ProtocolError(f'reply to request {req.seq} must carry its outcome, not '
                                f'DUPLICATE: {reply.error}{ahead}')
        if reply.status in APPLIED and not self._is_replay(req) and \
                not self._is_map_reset(reply):
            self._check_reply(req, reply, n_features)

    @staticmethod
    def _check_reply(req: Request, reply: Reply, n: int | None) -> None:
        if tuple(reply.read) != tuple(req.read):
            raise ProtocolError(f'reply read must be {req.read!r}, not {reply.read!r}')
        if req.marginals and req.read and reply.Sigma_vf.shape[0] != len(req.read):
            raise ProtocolError(f'reply must carry {len(req.read)} marginal blocks, '
                                f'not {reply.Sigma_vf.shape[0]}')
        if n is None:
            return
        expect = {Augment: n + 1, Delete: n - 1, Reset: 0, Join: 0}.get(type(req.op), n)
        if reply.n_features != expect:
            raise ProtocolError(f'reply n_features must be {expect} after {type(req.op).__name__}'
                                f', not {reply.n_features}')
        if isinstance(req.op, Augment) and reply.new_index != n:
            raise ProtocolError(f'reply new_index must be {n}, not {reply.new_index}')

    def desynchronise(self, req: Request, reply: Reply, exc: ProtocolError) -> DesyncError:
        """Stop sending until :meth:`resync`; return the error that says why.

        :param req: the request in flight
        :param reply: the reply that contradicts it
        :param exc: what was wrong
        :return: the error to raise
        """
        self.inflight = None
        self.desync = (f'request {req.seq} (epoch {self.epoch}, {type(req.op).__name__}) '
                       f'answered {reply.status.name} by accelerator epoch '
                       f'{reply.accel_epoch} (last_applied {reply.last_applied}, '
                       f'{self._contradictions} contradicting replies): {exc}')
        return DesyncError(self.desync)

    def _consume(self, req: Request, reply: Reply, totals: Totals) -> ReplyKind:
        replay = self._is_replay(req)
        reset = self._is_map_reset(reply)
        totals.replies += 1
        if self.accel_epoch is not None and reply.accel_epoch != self.accel_epoch:
            totals.accel_restarts += 1
        self.accel_epoch = reply.accel_epoch
        self.inflight = None
        if reply.checkpoint_seq > 0:
            self._checkpointed = True
        if reply.status == Status.OUT_OF_ORDER:
            self._plan_replay(reply)
            return 'recovery'
        self._trim(reply.checkpoint_seq)
        self._generation = reply.map_generation
        if reset:
            return 'map_reset'
        if replay:
            _, status = self._replay.popleft()
            if reply.status != status:
                totals.replay_mismatches += 1
            return 'replay'
        self._log_append(req, reply.status, totals)
        return 'task'

    # -- the log --------------------------------------------------------------------------
    def _log_append(self, req: Request, status: Status, totals: Totals) -> None:
        self._log.append((req, status))
        if self._checkpointed:
            return   # trimmed only by checkpoint_seq: the log always reaches back to it
        while len(self._log) > self._log_limit:
            self._log_floor = self._log.popleft()[0].seq
            totals.log_forgotten += 1

    def _trim(self, checkpoint_seq: int) -> None:
        log = self._log
        while log and log[0][0].seq <= checkpoint_seq:
            log.popleft()

    def _plan_replay(self, reply: Reply) -> None:
        """Queue every consumed operation after the accelerator's ``last_applied``."""
        last = reply.last_applied
        first = self._log[0][0].seq if self._log else None
        if last < self._log_floor or (first is not None and last + 1 < first):
            have = f'{first}..{self._log[-1][0].seq}' if self._log else 'nothing'
            raise ProtocolError(
                f'the accelerator restarted with seq {last} applied (error: {reply.error}); '
                f're-sending needs the log to hold seq {last + 1} on, it holds {have}')
        self._replay = deque(e for e in self._log if e[0].seq > last)

    def forget(self) -> None:
        """Drop the log and the replay after the accelerator's map was reset.

        Nothing sent so far can be re-sent any more.
        """
        self._replay.clear()
        self._log.clear()
        self._log_floor = self._seq

    def resync(self, totals: Totals, epoch: int | None = None) -> int:
        """Start a new session: a new epoch from seq 1, nothing in flight, logged or to replay.

        :param totals: counts it in ``resyncs``
        :param epoch: the new session's id (default: from the clock, never the current one)
        :return: the new epoch
        :raises ConfigError: if ``epoch`` is not an integer >= 0 or is the current epoch
        """
        if epoch is None:
            epoch = _clock_epoch()
            if epoch == self.epoch:
                epoch = (epoch + 1) % (2 ** 31)
        if isinstance(epoch, bool) or not isinstance(epoch, int) or epoch < 0 \
                or epoch == self.epoch:
            raise ConfigError(f'epoch must be an integer >= 0 other than {self.epoch}, '
                              f'not {epoch!r}')
        totals.resyncs += 1
        self.epoch = epoch
        self._seq = 0
        self.desync = ''
        self._contradictions = 0
        self.inflight = None
        self._replay.clear()
        self._log.clear()
        self._log_floor = 0
        self._checkpointed = False
        self._generation = None
        return epoch
