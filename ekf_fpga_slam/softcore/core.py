"""The soft-core's pure logic: a driver-agnostic state machine over the offload protocol.

The soft-core is the paper's embedded processor. It takes odometry and landmark frames, runs
the motion model α and the measurement model γ (:mod:`ekf_fpga_slam.models`), associates
observations with landmarks (:mod:`ekf_fpga_slam.softcore.association`) and sends the
accelerator one :class:`~ekf_fpga_slam.protocol.Request` at a time, consuming each
:class:`~ekf_fpga_slam.protocol.Reply` before the next. It never holds the covariance: only
what the replies give it (μ_v, Σ_vv, the μ_fi and marginal blocks it asked for), its id → index
map, tentative landmarks, the queued inputs and the one request awaiting its reply.

Driving it::

    core.on_odom(stamp_ns, v, omega)          # queue inputs (stamps must not go back)
    core.on_frame(stamp_ns, xyz, ids)
    while (req := core.next_request()) is not None:
        core.on_reply(accelerator.handle(req))  # or publish req, call on_reply when it comes

Semantics. Odometry k holds (v, ω) from its stamp to the next odometry stamp: every later input
first predicts over the time elapsed since the last prediction with the held (v, ω)
(Thrun's velocity model; the odometry noise carried as densities on (v, ω) and Q their
integral over the predicted interval, so a sample's noise does not depend on how frames
split its interval: :class:`~ekf_fpga_slam.models.OdometryNoise`); dt = 0 predicts
nothing. A frame then runs the steps of :mod:`ekf_fpga_slam.softcore.frame`. Requests go
through the exactly-once channel of :mod:`ekf_fpga_slam.softcore.channel`; the configuration
is :mod:`ekf_fpga_slam.softcore.config`, what the soft-core reports
:mod:`ekf_fpga_slam.softcore.records`.
"""
from __future__ import annotations

import enum
import math
import pickle
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import numpy.typing as npt

from ekf_fpga_slam.errors import (
    ConfigError,
    ModelError,
    ProtocolError,
    StampOrderError,
    StateError,
)
from ekf_fpga_slam.models import (
    MotionResult,
    OdometryPeriod,
    first_estimate_F,
)
from ekf_fpga_slam.protocol import (
    Predict,
    Read,
    Reply,
    Request,
    Reset,
    all_finite,
)
from ekf_fpga_slam.softcore.association import Association, chi2_gate
from ekf_fpga_slam.softcore.channel import APPLIED, OffloadChannel, Task
from ekf_fpga_slam.softcore.config import SoftCoreConfig
from ekf_fpga_slam.softcore.frame import Frame, FrameCount, Sightings, deferred_updates, frame_task
from ekf_fpga_slam.softcore.landmarks import LandmarkTable, TentativeSet
from ekf_fpga_slam.softcore.local_maps import LocalMapState
from ekf_fpga_slam.softcore.records import AssociationPair, Estimate, FrameStats, Totals

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


@dataclass
class _PendingPredict:
    """Odometry composed locally and not yet sent: F, Q and Qf of the whole stretch."""

    start_ns: int
    F: Array
    Q: Array
    Qf: float


@dataclass(frozen=True)
class _Odom:
    stamp_ns: int
    v: float
    omega: float



@dataclass(frozen=True)
class _Restart:
    """Queue marker of :meth:`SoftCore.restart` (not an input)."""


@dataclass(frozen=True)
class _Flush:
    """Queue marker of :meth:`SoftCore.flush` (not an input)."""



#: types whose instances :meth:`SoftCore.copy` shares (immutable)
_ATOMIC: frozenset[type] = frozenset({int, float, complex, str, bytes, bool, type(None), range})
#: per type met by :func:`_copy`: whether its instances are values (shared)
_VALUE_TYPES: dict[type, bool] = {}


def _is_value(t: type) -> bool:
    """Whether a copy shares instances of ``t``: frozen dataclasses, enums, numpy scalars.

    A frozen dataclass is taken as never written after construction (the configuration, the
    protocol's requests, which copy their arrays when built, and the records).
    """
    v = _VALUE_TYPES.get(t)
    if v is None:
        params = getattr(t, '__dataclass_params__', None)
        v = _VALUE_TYPES[t] = bool(params is not None and params.frozen) or \
            issubclass(t, enum.Enum | np.generic)
    return v


def _copy(o: Any, memo: dict[int, Any]) -> Any:
    """Return a deep copy of ``o`` as unpickling its pickle would give it, values shared.

    Arrays are copied (C order unless Fortran-contiguous, as pickle stores them), lists,
    tuples, dicts, deques, sets and plain objects (through ``__dict__``) copied member by
    member; an object reached twice is copied once (``memo``: id → copy).

    :param o: the object
    :param memo: copies made so far
    :return: the copy
    :raises TypeError: on an object of another kind (a function, a generator)
    """
    t = type(o)
    if t in _ATOMIC:
        return o
    i = id(o)
    c = memo.get(i)
    if c is not None:
        return c
    if t is np.ndarray:
        c = o.copy(order='A')
    elif t is dict:
        if _ATOMIC.issuperset(map(type, o.values())):
            c = o.copy()
        else:
            c = memo[i] = {}
            for k, v in o.items():
                c[k] = _copy(v, memo)
            return c
    elif t is list or t is deque:
        if _ATOMIC.issuperset(map(type, o)):
            c = o.copy()
        else:
            c = memo[i] = deque(maxlen=o.maxlen) if t is deque else []
            c.extend([_copy(x, memo) for x in o])
            return c
    elif t is tuple:
        if _ATOMIC.issuperset(map(type, o)):
            return o
        items = [_copy(x, memo) for x in o]
        c = o if all(a is b for a, b in zip(items, o, strict=True)) else tuple(items)
    elif t is set or t is frozenset:
        c = o.copy()                # members are hashable: values
    elif _is_value(t):
        return o
    elif hasattr(o, '__dict__') and not callable(o) and not isinstance(o, np.ndarray):
        c = memo[i] = object.__new__(t)
        d = o.__dict__
        c.__dict__.update(d if _ATOMIC.issuperset(map(type, d.values())) else
                          _copy_members(d, memo))
        return c
    else:
        raise TypeError(f'a soft-core copy must hold arrays, containers, values and plain '
                        f'objects, not {t.__name__}')
    memo[i] = c
    return c


def _copy_members(d: dict[str, Any], memo: dict[int, Any]) -> dict[str, Any]:
    """Return a copy of an object's ``__dict__`` (:func:`_copy` of each member, arrays inline)."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        t = type(v)
        if t in _ATOMIC:
            out[k] = v
        elif t is np.ndarray:
            c = memo.get(id(v))
            if c is None:
                c = memo[id(v)] = v.copy(order='A')
            out[k] = c
        else:
            out[k] = _copy(v, memo)
    return out


def _as_stamp(stamp_ns: object) -> int:
    if isinstance(stamp_ns, bool) or not isinstance(stamp_ns, int | np.integer):
        raise StateError(f'stamp_ns must be an integer, not {stamp_ns!r}')
    if int(stamp_ns) < 0:
        raise StateError(f'stamp_ns must be >= 0, not {stamp_ns!r}')
    return int(stamp_ns)


class SoftCore:
    """The soft-core state machine (see the module docstring).

    :param config: the configuration
    :param epoch: this session's id, carried by every request (default: from the clock)
    """

    def __init__(self, config: SoftCoreConfig, epoch: int | None = None) -> None:
        """Start idle, with the reset (or resume) sequence as the first task."""
        if not isinstance(config, SoftCoreConfig):
            raise ConfigError(f'config must be a SoftCoreConfig, not {config!r}')
        self.totals = Totals()
        self._channel = OffloadChannel(epoch, config.replay_log_limit)
        self.config = config
        self.processed = 0
        self.table = LandmarkTable(config.cell)
        self.tentative = TentativeSet()
        self._gate = chi2_gate(config.gate_confidence, 2)
        self._new_gate = chi2_gate(config.new_landmark_confidence, 2)
        self._odometry_noise = config.odometry_noise
        self._period = OdometryPeriod()
        self._known_gate = chi2_gate(config.known_gate_confidence, 2) \
            if config.known_gate_confidence > 0.0 else math.inf
        self._mu_v = config.mu_v0
        self._lin = config.mu_v0      # the last predicted pose (first-estimate Jacobians)
        self._Sigma_vv = config.Sigma_vv0
        self._stamp_ns = 0
        self._last_input: int | None = None
        self._t_pred: int | None = None
        self._u = (0.0, 0.0)
        self._frame_no = 0
        self._queue: deque[_Odom | Frame | _Restart | _Flush] = deque()
        self._markers_queued = 0
        self.restarts = 0
        self._task: Task | None = (self._resume_task() if config.start == 'resume'
                                   else self._reset_task())
        self._task_counts = False
        self._outstanding: Request | None = None   # the task's request, not yet answered
        self.last_reply_kind = ''
        self._primed = False
        self._synced = config.start != 'resume'
        self._fresh: dict[int, Array] = {}
        self.last_stats: FrameStats | None = None
        self.last_pairs: tuple[AssociationPair, ...] = ()
        self._pending: _PendingPredict | None = None
        self._estimates: deque[Estimate] = deque()
        #: decides each frame's unknown-id association in place of
        #: :func:`~ekf_fpga_slam.softcore.association.associate` (same arguments and result),
        #: or None; the multi-hypothesis manager (:mod:`~ekf_fpga_slam.softcore.hypotheses`)
        #: scores and branches through it
        self.association_hook: Callable[..., tuple[Association, Array, bool]] | None = None
        #: the global map's record with local maps (``config.local_maps``), else None
        self.local = None if config.local_maps is None else \
            LocalMapState(config.local_maps, config.mu_v0, config.Sigma_vv0)
        #: called each time an input is fully processed, between two inputs (when
        #: :meth:`snapshot` may be taken); None: nothing is called
        self.on_input_done: Callable[[], None] | None = None

    # -- inputs ---------------------------------------------------------------------------
    def _check_stamp(self, stamp_ns: object) -> int:
        s = _as_stamp(stamp_ns)
        if self._last_input is not None and s < self._last_input:
            raise StampOrderError(f'stamp_ns must be >= the last input stamp '
                                  f'{self._last_input}, not {s}')
        return s

    def on_odom(self, stamp_ns: int, v: float, omega: float) -> None:
        """Queue an odometry sample: (v, ω) is held from ``stamp_ns`` to the next one.

        :param stamp_ns: its stamp [ns], not before the last input's
        :param v: linear velocity [m/s]
        :param omega: angular velocity [rad/s]
        :raises StampOrderError: if the stamp goes back in time (nothing is queued)
        :raises ModelError: if v or ω is not finite
        """
        s = self._check_stamp(stamp_ns)
        vf, wf = float(v), float(omega)
        if not (math.isfinite(vf) and math.isfinite(wf)):
            raise ModelError(f'v and omega must be finite, not {v!r}, {omega!r}')
        self._queue.append(_Odom(s, vf, wf))
        self._last_input = s

    def on_frame(self, stamp_ns: int, xyz: npt.ArrayLike, ids: npt.ArrayLike | None = None
                 ) -> None:
        """Queue a frame of point detections in the sensor frame.

        range = hypot(x, y), bearing = atan2(y, x); z is ignored.

        :param stamp_ns: its stamp [ns], not before the last input's
        :param xyz: detections (k, 3) (or (k, 2))
        :param ids: their ids (k,), ≥ 0 known, −1 unknown; None: all unknown
        :raises StampOrderError: if the stamp goes back in time (nothing is queued)
        :raises StateError: on wrong shapes or ids below −1
        :raises ModelError: if a coordinate is not finite
        """
        s = self._check_stamp(stamp_ns)
        try:
            p = np.asarray(xyz, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise StateError(f'xyz must be numeric of shape (k, 3), not {xyz!r}') from exc
        if p.size == 0:
            p = p.reshape(0, 3)
        if p.ndim != 2 or p.shape[1] not in (2, 3):
            raise StateError(f'xyz must have shape (k, 3), not {p.shape}')
        k = p.shape[0]
        if not np.all(np.isfinite(p[:, :2])):
            raise ModelError(f'detections must be finite, not {p.tolist()!r}')
        if ids is None:
            idv = np.full(k, -1, dtype=np.int64)
        else:
            raw = np.asarray(ids)
            if raw.size == 0:
                raw = raw.reshape(0).astype(np.int64)
            if raw.shape != (k,) or not np.issubdtype(raw.dtype, np.integer):
                raise StateError(f'ids must be integers of shape ({k},), not {raw.dtype} '
                                 f'{raw.shape}')
            idv = raw.astype(np.int64)
            if k and int(idv.min()) < -1:
                raise StateError(f'ids must be >= -1, not {idv.tolist()!r}')
        z = np.empty((k, 2))
        z[:, 0] = np.hypot(p[:, 0], p[:, 1])
        z[:, 1] = np.arctan2(p[:, 1], p[:, 0])
        self._queue.append(Frame(s, z, idv, z[:, 0] > 1e-6))
        self._last_input = s

    def restart(self) -> None:
        """Restart the filter after a clock jump (e.g. a bag looping), in input order.

        The inputs queued so far are processed first; then the accelerator is sent a Reset to
        the initial pose, the landmark maps (table and tentative set) are cleared and the
        motion model forgets its held (v, ω) and prediction time, exactly as at start-up.
        Inputs queued after this call may start again from any stamp. :attr:`restarts`
        counts the restarts done.
        """
        self._queue.append(_Restart())
        self._markers_queued += 1
        self._last_input = None

    def flush(self) -> None:
        """Send the odometry composed since the last prediction, after the queued inputs.

        Epoch prediction holds the motion since the last frame in the soft-core (its pose
        estimates include it) until the next frame or ``max_predict_period`` of stamps; a
        driver calls this at the end of its inputs, so that the accelerator's state catches
        up. The nodes never call it on a pause of wall time: the requests would then depend
        on timing, and a resumed soft-core could not send the same ones again.
        """
        self._queue.append(_Flush())
        self._markers_queued += 1

    @property
    def motion_pending(self) -> bool:
        """Whether composed odometry awaits its Predict (see :meth:`flush`)."""
        return self._pending is not None

    def drop_oldest(self) -> bool:
        """Drop the oldest queued input not yet started (a bounded queue, drop-oldest).

        It counts as processed (a player's flow control goes on) and in ``dropped_inputs``;
        the input in progress and restart and flush markers are never dropped.

        :return: whether an input was dropped
        """
        for k, item in enumerate(self._queue):
            if not isinstance(item, _Restart | _Flush):
                del self._queue[k]
                self.processed += 1
                self.totals.dropped_inputs += 1
                return True
        return False

    # -- the driver interface -------------------------------------------------------------
    @property
    def epoch(self) -> int:
        """Return the session's id, carried by every request (:meth:`resync` starts a new one)."""
        return self._channel.epoch

    @property
    def outstanding(self) -> Request | None:
        """The request awaiting its reply (to re-send after a timeout), or None."""
        return self._channel.inflight

    @property
    def queued(self) -> int:
        """Inputs queued and not yet fully processed (including the one in progress)."""
        return len(self._queue) - self._markers_queued + (
            1 if self._task is not None and self._task_counts else 0)

    @property
    def idle(self) -> bool:
        """Whether every queued input is processed and nothing awaits a reply."""
        return (self._task is None and not self._queue and self._outstanding is None
                and self._channel.idle)

    @property
    def log_length(self) -> int:
        """Operations kept for re-sending (not yet covered by a confirmed checkpoint)."""
        return self._channel.log_length

    @property
    def desynchronised(self) -> str:
        """Why the soft-core stopped sending until :meth:`resync` ('' when it did not)."""
        return self._channel.desync

    @property
    def replaying(self) -> int:
        """Operations still to re-send after an accelerator restart."""
        return self._channel.replaying

    @property
    def accel_epoch(self) -> int | None:
        """The accelerator epoch of the last reply consumed (None before the first)."""
        return self._channel.accel_epoch

    def next_request(self) -> Request | None:
        """Return the next request to send, or None while waiting for a reply or idle.

        After an accelerator restart the operations it lost are returned first (in seq
        order), then the operation that was in flight, then new ones.

        :return: the request; each is returned once (see :attr:`outstanding` to re-send)
        """
        channel = self._channel
        if channel.blocked:
            return None
        req = channel.take_replay(self.totals)
        if req is None:
            if self._outstanding is None:
                self._advance(None)
            if self._outstanding is None:
                return None
            req = self._outstanding
        return channel.send(req, self.totals)

    def on_reply(self, reply: Reply) -> bool:
        """Consume the reply to the request in flight and drive the next step.

        Replies of another soft-core epoch and replies to any request sent before other than
        the one in flight (late duplicates, answers to resends, answers that a restart made
        stale) are ignored and counted in ``ignored_replies``.
        An OUT_OF_ORDER reply to the request in flight means the accelerator lost
        operations (it restarted from an older checkpoint): every logged operation after its
        ``last_applied`` is re-sent, then the request in flight. A change of
        ``map_generation`` means the accelerator's map was reset under the soft-core: its
        own map is cleared and the input in progress is abandoned (counted as processed).
        :attr:`last_reply_kind` says what the reply was: 'ignored', 'task', 'replay',
        'recovery' or 'map_reset'.

        :param reply: the accelerator's reply
        :return: True when consumed, False when ignored
        :raises ProtocolError: if the reply answers a request not sent, or is the first
            to contradict the request in flight (DUPLICATE, read list, marginals, feature
            count): nothing changes and the request stays in flight
        :raises DesyncError: if a second reply contradicts the request in flight (a resend
            was answered the same way), a Reset was not applied, or the operations a
            restarted accelerator needs are no longer in the log: nothing more is sent until
            :meth:`resync`
        """
        req = self._channel.inflight
        kind = self._channel.receive(reply, len(self.table) if self._synced else None,
                                     self.totals)
        if kind in ('task', 'map_reset'):
            assert req is not None
            try:
                if kind == 'task':
                    self._apply(req, reply)
                else:
                    self._map_reset(reply)
                    self.last_reply_kind = kind
            except ProtocolError as exc:
                raise self._channel.desynchronise(req, reply, exc) from exc
        else:
            self.last_reply_kind = kind
        return kind != 'ignored'

    def _apply(self, req: Request, reply: Reply) -> None:
        """Take the outcome of the task's request and drive the task on."""
        self._outstanding = None
        if reply.status in APPLIED:
            self._mu_v = reply.mu_v.copy()
            self._Sigma_vv = reply.Sigma_vv.copy()
            if isinstance(req.op, Predict | Reset) or not self._synced:
                self._lin = self._mu_v
            self._stamp_ns = req.stamp_ns
            self._fresh = {i: reply.mu_f[r].copy() for r, i in enumerate(reply.read)}
            inside = [r for r, i in enumerate(reply.read) if i < len(self.table)]
            if inside and self._synced and not isinstance(req.op, Reset):
                self.table.set_means(tuple(reply.read[r] for r in inside), reply.mu_f[inside])
        self.last_reply_kind = 'task'
        self._advance(reply)

    def resync(self, epoch: int | None = None) -> int:
        """Re-synchronise from the accelerator's state after a :class:`DesyncError`.

        A new session starts (a new epoch, which the accelerator accepts from seq 1): its
        first requests read the accelerator's pose and every landmark, and the landmark
        table is rebuilt from them, as ``start='resume'`` does. The input in progress is
        abandoned (counted as processed), the log, the replay and the tentative landmarks
        are dropped; queued inputs are processed afterwards. Counted in ``resyncs``.

        :param epoch: the new session's id (default: from the clock, never the current one)
        :return: the new epoch
        :raises ConfigError: if ``epoch`` is not an integer >= 0 or is the current epoch
        """
        epoch = self._channel.resync(self.totals, epoch)
        if self._task is not None:
            self._task.close()
            if self._task_counts:
                self.processed += 1
        self._task = self._resume_task(self._stamp_ns)
        self._task_counts = False
        self._primed = False
        self._outstanding = None
        self._synced = False
        self.tentative.clear()
        self._fresh = {}
        self._pending = None    # the accelerator's pose read back replaces the composed motion
        self.last_pairs = ()
        return epoch

    def _map_reset(self, reply: Reply) -> None:
        """Follow the accelerator whose map its reset service cleared."""
        self.totals.map_resets += 1
        self._channel.forget()
        if self._task is not None:
            self._task.close()
            if self._task_counts:
                self.processed += 1
        self._task = None
        self._outstanding = None
        self.table.clear()
        self.tentative.clear()
        self._fresh = {}
        self._pending = None
        self._mu_v = reply.mu_v.copy()
        self._lin = self._mu_v
        self._Sigma_vv = reply.Sigma_vv.copy()
        self._synced = True
        self._advance(None)

    def run_with(self, handle: Callable[[Request], Reply]) -> None:
        """Drain every queued input through ``handle`` (in-process driver).

        :param handle: sends a request and returns its reply (e.g. ``Accelerator.handle``)
        """
        while (req := self.next_request()) is not None:
            self.on_reply(handle(req))

    def _advance(self, reply: Reply | None) -> None:
        """Feed ``reply`` to the current task, starting queued tasks until one yields."""
        while True:
            if self._task is None:
                if not self._queue:
                    return
                item = self._queue.popleft()
                if isinstance(item, _Restart | _Flush):
                    self._markers_queued -= 1
                    self._task = (self._restart_task() if isinstance(item, _Restart)
                                  else self._flush_task())
                    self._task_counts = False
                else:
                    self._task = self._odom_task(item) if isinstance(item, _Odom) \
                        else frame_task(self, item)
                    self._task_counts = True
                self._primed = False
            try:
                if self._primed:
                    assert reply is not None
                    req = self._task.send(reply)
                else:
                    self._primed = True
                    req = next(self._task)
            except StopIteration:
                self._task = None
                reply = None
                if self._task_counts:
                    self.processed += 1
                    if self.on_input_done is not None:
                        self.on_input_done()
                continue
            except BaseException:
                self._task = None
                raise
            self._outstanding = req
            return

    # -- crash recovery -------------------------------------------------------------------
    @property
    def between_inputs(self) -> bool:
        """Whether no input is in progress and nothing is in flight (:meth:`snapshot` may run)."""
        return (self._task is None and self._outstanding is None and self._channel.idle
                and not self._channel.desync)

    def snapshot(self) -> bytes:
        """Return the soft-core's whole state between two inputs, for :meth:`from_snapshot`.

        Everything the next input's processing depends on is in it: the pose, the landmark
        table, the tentative set, the held twist and the composed prediction, the offload
        session (epoch, seq, the log of operations a checkpoint does not cover yet) and the
        counters. The queued inputs are not: they follow the snapshot. Restored, the core
        sends the same requests, with the same seqs, for the same inputs (so an accelerator
        that already applied some of them answers them from its reply cache).

        :return: the serialised state (pickle: a private file format of this version)
        :raises StateError: if an input is in progress or a request in flight
        """
        if not self.between_inputs:
            raise StateError('snapshot must be taken between inputs, not with an input in '
                             'progress or a request in flight')
        kept = (self._queue, self._markers_queued, self._last_input, self._estimates,
                self.on_input_done)
        self._queue, self._markers_queued, self._last_input = deque(), 0, None
        self._estimates, self.on_input_done = deque(), None
        try:
            return pickle.dumps(self, protocol=pickle.HIGHEST_PROTOCOL)
        finally:
            (self._queue, self._markers_queued, self._last_input, self._estimates,
             self.on_input_done) = kept

    def copy(self) -> SoftCore:
        """Return an independent copy of the soft-core between two inputs, without serialising.

        The copy holds what :meth:`from_snapshot` of :meth:`snapshot` would (nothing queued,
        no estimates pending, ``on_input_done`` None) and ``association_hook`` None: arrays,
        containers and objects are copied, values (numbers, strings, enums and frozen
        dataclasses: the configuration, the logged requests, the records) shared.

        :return: the copy
        :raises StateError: if an input is in progress or a request in flight
        """
        if not self.between_inputs:
            raise StateError('copy must be taken between inputs, not with an input in '
                             'progress or a request in flight')
        fresh: dict[str, Any] = {'_queue': deque(), '_markers_queued': 0,
                                 '_last_input': None, '_estimates': deque(),
                                 'on_input_done': None, 'association_hook': None}
        d = self.__dict__
        members = _copy_members({k: v for k, v in d.items() if k not in fresh}, {})
        out = object.__new__(SoftCore)
        out.__dict__.update({k: fresh[k] if k in fresh else members[k] for k in d})
        return out

    @staticmethod
    def from_snapshot(data: bytes, config: SoftCoreConfig) -> SoftCore:
        """Rebuild a soft-core from :meth:`snapshot` (a crashed session, resumed).

        :param data: the snapshot
        :param config: the configuration it must have been taken with
        :return: the soft-core, between inputs, nothing queued
        :raises StateError: if ``data`` is not a snapshot or was taken with another
            configuration
        """
        try:
            core = pickle.loads(data)
        except Exception as exc:  # any unpickling failure: a torn or foreign file
            raise StateError(f'snapshot must be a soft-core snapshot, not unreadable '
                             f'({type(exc).__name__}: {exc})') from exc
        if not isinstance(core, SoftCore):
            raise StateError(f'snapshot must hold a SoftCore, not {type(core).__name__}')
        if pickle.dumps(core.config) != pickle.dumps(config):
            raise StateError('snapshot must be taken with the same configuration, not '
                             'another one (a parameter changed)')
        return core

    # -- accessors ------------------------------------------------------------------------
    @property
    def mu_v(self) -> Array:
        """The robot pose from the last applied reply (3,)."""
        return self._mu_v.copy()

    @property
    def Sigma_vv(self) -> Array:
        """The robot covariance from the last applied reply (3, 3)."""
        return self._Sigma_vv.copy()

    @property
    def stamp_ns(self) -> int:
        """The input stamp of the last applied reply [ns]."""
        return self._stamp_ns

    @property
    def n_features(self) -> int:
        """Landmarks in the accelerator's state (as the soft-core tracks them)."""
        return len(self.table)

    @property
    def landmark_means(self) -> Array:
        """The last returned mean of every landmark (n, 2) (a copy)."""
        return np.array(self.table.means)

    @property
    def landmark_ids(self) -> IntArray:
        """External ids of the landmarks (n,), −1 when found by association (a copy)."""
        return np.array(self.table.ids)

    # -- tasks ----------------------------------------------------------------------------
    def _reset_task(self) -> Task:
        reply = yield self._channel.request(Reset(self.config.mu_v0, self.config.Sigma_vv0), 0)
        if reply.status not in APPLIED:
            raise ProtocolError(f'Reset must be applied, not answered {reply.status.name}: '
                                f'{reply.error}')
        self.table.clear()
        self.tentative.clear()
        if self.local is not None:
            self.local.reset(self.config.mu_v0, self.config.Sigma_vv0)

    def _restart_task(self) -> Task:
        yield from self._reset_task()
        self._pending = None
        self._t_pred = None
        self._u = (0.0, 0.0)
        self._period.reset()
        self._frame_no = 0
        self._fresh = {}
        self._synced = True
        self.last_pairs = ()
        self.restarts += 1

    def _resume_task(self, stamp_ns: int = 0) -> Task:
        reply = yield self._channel.request(Read(), stamp_ns)
        if reply.status not in APPLIED:
            raise ProtocolError(f'Read must be applied to resume, not answered '
                                f'{reply.status.name}: {reply.error}')
        n = reply.n_features
        self.table.clear()
        if n:
            reply = yield self._channel.request(Read(), stamp_ns, tuple(range(n)))
            if reply.status not in APPLIED:
                raise ProtocolError(f'Read must be applied to resume, not answered '
                                    f'{reply.status.name}: {reply.error}')
            for i in range(n):
                lid = int(reply.ids[i])
                if lid >= 0 and self.table.index_of(lid) is not None:
                    lid = -1  # a repeated id cannot be told apart: keep it as unknown
                self.table.append(reply.mu_f[i], lid)
        self._synced = True

    def _propagate(self, stamp_ns: int) -> MotionResult | None:
        """Predict locally from the last prediction time to ``stamp_ns`` with the held (v, ω).

        μ_v and Σ_vv are propagated here (Σ_vv ← F Σ_vv Fᵀ + Q) and the step is composed into
        the pending prediction (:meth:`_take_predict` sends it). The process noise is the
        odometry densities' integral over the interval
        (:meth:`~ekf_fpga_slam.models.OdometryNoise.motion`) at the odometry period T̄ of the
        samples before the held one, so one sample's noise enters once however many frames
        split its interval (before any period is known, T̄ is this interval's length).

        :param stamp_ns: predict to this stamp [ns]
        :return: the motion model's result, or None when no time passed
        """
        t0, self._t_pred = self._t_pred, stamp_ns
        if t0 is None or stamp_ns == t0:
            return None
        v, w = self._u
        dt = (stamp_ns - t0) * 1e-9
        period = self._period.period(dt)
        m = self._odometry_noise.motion(self._mu_v, v, w, dt, period)
        lin = self._lin
        if (self.config.first_estimate_jacobians or self.config.observability_constrained) \
                and math.hypot(*(self._mu_v[:2] - lin[:2])) <= self.config.fej_max_shift:
            m = replace(m, F=first_estimate_F(m.F, m.mu_v, lin))
        if len(self.tentative):  # robot-centric tentative landmarks follow the robot
            local = self._odometry_noise.motion(np.zeros(3), v, w, dt, period)
            self.tentative.propagate(local.mu_v, local.Q)
        qf = self.config.landmark_noise_density * dt
        p = self._pending
        if p is None:
            self._pending = _PendingPredict(t0, m.F.copy(), m.Q.copy(), qf)
        else:
            p.F = m.F @ p.F
            p.Q = m.F @ p.Q @ m.F.T + m.Q
            p.Qf += qf
        self._mu_v = m.mu_v
        self._Sigma_vv = m.F @ self._Sigma_vv @ m.F.T + m.Q
        self._lin = m.mu_v
        self._stamp_ns = stamp_ns
        return m

    def _take_predict(self) -> Predict | None:
        """Return the pending composed prediction (and forget it), or None."""
        p, self._pending = self._pending, None
        if p is None:
            return None
        return Predict(self._mu_v.copy(), p.F, 0.5 * (p.Q + p.Q.T), p.Qf)

    def _predict_failed(self, reply: Reply) -> None:
        """Follow the accelerator's pose after a prediction it did not apply."""
        if reply.mu_v.shape == (3,) and reply.Sigma_vv.shape == (3, 3) and \
                all_finite(reply.mu_v) and all_finite(reply.Sigma_vv):
            self._mu_v = reply.mu_v.copy()
            self._Sigma_vv = reply.Sigma_vv.copy()
            self._lin = self._mu_v

    def _estimate(self, stamp_ns: int, frame: bool) -> None:
        mu, S = (self._mu_v, self._Sigma_vv) if self.local is None else \
            self.local.pose(self._mu_v, self._Sigma_vv)
        self._estimates.append(Estimate(stamp_ns, mu.copy(), S.copy(), frame))

    def take_estimates(self) -> list[Estimate]:
        """Return the pose estimates of the inputs processed since the last call, in order.

        One per input: after an odometry sample (propagated locally, with no round trip
        unless the composed prediction is due) and after a frame (its updates applied).

        :return: the estimates
        """
        out = list(self._estimates)
        self._estimates.clear()
        return out

    def _flush_task(self) -> Task:
        op = self._take_predict()
        if op is not None:
            reply = yield self._channel.request(op, self._stamp_ns)
            if reply.status not in APPLIED:
                self.totals.failed_ops += 1
                self._predict_failed(reply)

    def _odom_task(self, od: _Odom) -> Task:
        self.totals.odometry += 1
        self._propagate(od.stamp_ns)
        p = self._pending
        if p is not None and od.stamp_ns - p.start_ns >= self.config.max_predict_period * 1e9:
            op = self._take_predict()
            assert op is not None
            reply = yield self._channel.request(op, od.stamp_ns)
            if reply.status not in APPLIED:
                self.totals.failed_ops += 1
                self._predict_failed(reply)
        self._u = (od.v, od.omega)
        self._period.observe(od.stamp_ns)
        self._estimate(od.stamp_ns, False)

    def _deferred_updates(self, i: int, seen: Sightings, reply: Reply, stamp: int,
                          cnt: FrameCount) -> Task:
        """Apply landmark ``i``'s earlier sightings as updates (:func:`deferred_updates`)."""
        return deferred_updates(self, i, seen, reply, stamp, cnt)
