"""The `Accelerator`: the EKF state machine that owns the filter state.

It applies the offload protocol's operations (ekf_fpga_slam.protocol) to the
:class:`~ekf_fpga_slam.accelerator.store.BankedStore`: it validates an operation completely
(index range, capacity, finiteness in the configured precision, S positive definite) before
anything of the state is written, builds its :class:`~ekf_fpga_slam.accelerator.schedule.
Schedule`, lets the functional backend compute the results and the timing model time the
same schedule. :meth:`Accelerator.handle` adds the channel's sequencing on top: every
operation is applied exactly once (a resend of the last applied request is answered with
its original reply, read blocks included; older resends get a DUPLICATE reply the
soft-core ignores; a gap is refused as OUT_OF_ORDER with ``last_applied`` so the soft-core
can re-send what is missing). Optionally it checkpoints its state
(:mod:`~ekf_fpga_slam.accelerator.checkpoint`) every K operations and restores the newest
valid checkpoint on start, and checks the covariance's numerical health
(:mod:`~ekf_fpga_slam.accelerator.health`) every K operations.

This is what ``accelerator_node`` and the soft-core call; it never imports rclpy.
"""
from __future__ import annotations

import dataclasses
import math
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from ekf_fpga_slam.accelerator.backend import Backend, charge, invert, make_backend
from ekf_fpga_slam.accelerator.checkpoint import (
    CheckpointDir,
    CheckpointInfo,
    SequenceState,
    list_checkpoints,
    load_checkpoint,
    read_header,
)
from ekf_fpga_slam.accelerator.config import R_DIM, S_DIM, AcceleratorConfig
from ekf_fpga_slam.accelerator.health import (
    HealthConfig,
    HealthMonitor,
    HealthReport,
    correction_excess,
)
from ekf_fpga_slam.accelerator.schedule import (
    Schedule,
    augment_schedule,
    branch_schedule,
    delete_schedule,
    drop_schedule,
    frame_update_schedule,
    fuse_schedule,
    join_registers,
    join_schedule,
    local_read_schedule,
    predict_schedule,
    read_schedule,
    reset_schedule,
    update_schedule,
)
from ekf_fpga_slam.accelerator.slots import Slot, copy_slot
from ekf_fpga_slam.accelerator.store import BankedStore, FloatArray, idx
from ekf_fpga_slam.accelerator.timing import OpReport, time_schedule, with_readback
from ekf_fpga_slam.errors import (
    CapacityError,
    CheckpointError,
    ConfigError,
    EkfSlamError,
    NumericalError,
    StateError,
)
from ekf_fpga_slam.protocol import (
    Array,
    Augment,
    Branch,
    Delete,
    Drop,
    Join,
    Operation,
    Predict,
    Read,
    Reply,
    Request,
    Reset,
    Status,
    Update,
    all_finite,
)

if TYPE_CHECKING:
    from ekf_fpga_slam.accelerator.host import HostStore


@dataclass(frozen=True)
class OpResult:
    """The outcome of one applied operation.

    :ivar kind: 'predict', 'update', 'augment', 'read', 'delete', 'reset', 'join', 'branch'
        or 'drop'
    :ivar report: its cycles, time, FLOPs and bank traffic
    :ivar new_index: the new landmark's index for Augment, −1 otherwise
    :ivar n_features: landmarks after the operation
    """

    kind: str
    report: OpReport
    new_index: int = -1
    n_features: int = 0


def _check_pd(name: str, M: Array) -> None:
    if not np.allclose(M, M.T, rtol=1e-6, atol=1e-12 * max(1.0, float(np.abs(M).max()))):
        raise NumericalError(f'{name} must be symmetric, not {M.tolist()!r}')
    try:
        np.linalg.cholesky(0.5 * (M + M.T))
    except np.linalg.LinAlgError as exc:
        raise NumericalError(f'{name} must be positive definite, not {M.tolist()!r}') from exc


def _check_psd(name: str, M: Array) -> None:
    if not np.allclose(M, M.T, rtol=1e-6, atol=1e-12 * max(1.0, float(np.abs(M).max()))):
        raise NumericalError(f'{name} must be symmetric, not {M.tolist()!r}')
    w = np.linalg.eigvalsh(0.5 * (M + M.T))
    if float(w.min()) < -1e-9 * max(1.0, float(np.abs(w).max())):
        raise NumericalError(f'{name} must be positive semi-definite, not {M.tolist()!r}')



#: requests (with their replies) an accelerator remembers for a resumed soft-core: its
#: session snapshot is at most this many operations old (softcore_node snapshots well
#: within it), so the operations it sends again were all answered and are answered again
REPLY_CACHE = 2048
#: the last requests of the reply cache a checkpoint saves with their replies: twice the
#: soft-core's snapshot bound (a quarter of REPLY_CACHE requests), so a soft-core resumed
#: from its snapshot meets, in an accelerator restored from a newer checkpoint, the answers
#: to every request it sends again (both nodes killed at once)
CHECKPOINT_REPLIES = REPLY_CACHE // 2
#: bytes of the host store's triangle a snapshot copies between two requests
SNAPSHOT_STEP_BYTES = 16 << 20
#: the host snapshot's writer thread sleeps this many times as long as it works
SNAPSHOT_PACE = 3.0
#: snapshots given up in a row (a deletion moved rows) before one is written by a fork
SNAPSHOT_ABORTS = 3

def _row_norm(M: npt.ArrayLike) -> float:
    """Return the ∞-norm (largest absolute row sum) of a small matrix, in float64."""
    return float(np.abs(np.asarray(M, dtype=np.float64)).sum(axis=1).max())


def same_request(a: Request, b: Request | None) -> bool:
    """Whether ``b`` is a resend of ``a``: same seq, epoch, stamp, read list and operation.

    :param a: a request
    :param b: another request (None: never the same)
    :return: True when every field is equal (arrays element-wise)
    """
    if b is None or (a.seq, a.epoch, a.stamp_ns, a.read, a.marginals, a.hypothesis) != (
            b.seq, b.epoch, b.stamp_ns, b.read, b.marginals, b.hypothesis) \
            or type(a.op) is not type(b.op):
        return False
    for f in dataclasses.fields(a.op):
        x, y = getattr(a.op, f.name), getattr(b.op, f.name)
        if isinstance(x, np.ndarray):
            if not np.array_equal(x, y):
                return False
        elif x != y:
            return False
    return True


class Accelerator:
    """The emulated FPGA EKF accelerator.

    :param config: the accelerator configuration
    :param mu_v: initial pose (3,)
    :param Sigma_vv: initial pose covariance (3, 3), symmetric positive definite
    :param accel_epoch: this accelerator's epoch (default: derived from the clock, so a
        restarted accelerator answers with a new one)
    :param checkpoints: where to checkpoint (None: never); the newest valid checkpoint
        there is restored now (refused files are listed in ``checkpoints.refused``)
    :param checkpoint_every_ops: checkpoint after every this many sequenced requests
        (0: only when :meth:`checkpoint` is called)
    :param checkpoint_in_background: :meth:`handle` writes no checkpoint itself; the driver
        calls :meth:`background_checkpoint` after sending each reply, which writes the due
        ones from a forked child (off the request path)
    :param health: numerical health checks (None: the defaults of HealthConfig)
    :param max_hypotheses: hypothesis slots k (multi-hypothesis association, ``mapping:
        global`` only): every request addresses one (``Request.hypothesis``, 0 by default)
    :raises ConfigError: if the backend cannot be loaded, or max_hypotheses is not an
        integer >= 1 (1 with local maps)
    :raises NumericalError: if Sigma_vv is not positive definite

    Hypothesis slots: slot 0 is the store made here and is always live; ``Branch(src,
    dst)`` copies a live slot into another (allocating its store on first use), ``Drop``
    frees a slot other than 0. ``store``, ``backend`` and ``ids`` are the *active* slot's:
    the one the last request addressed (:meth:`select` changes it), so the read methods
    (:meth:`pose`, :meth:`landmarks`, :meth:`covariance`, ...) read that hypothesis.
    Checkpoints hold slot 0 only: a restart restores slot 0 (exactly as with one
    hypothesis) and every other slot is free, so a request addressing one is REJECTED
    until it is branched into again. The health monitor and the ``last_*`` reports are
    shared by the slots.

    With ``config.mapping == 'local'`` the per-frame operations (``store``, ``backend``,
    ``ids``) work on the open local map, of at most ``config.local_capacity`` landmarks,
    which starts at the robot pose with zero covariance in its own frame; the global map
    (``global_store``, ``global_backend``, ``global_ids``: the base pose x_b and
    ``config.capacity`` landmarks) changes only by :class:`~ekf_fpga_slam.protocol.Join`
    and Reset.
    """

    def __init__(self, config: AcceleratorConfig, mu_v: Array, Sigma_vv: Array, *,
                 accel_epoch: int | None = None, checkpoints: CheckpointDir | None = None,
                 checkpoint_every_ops: int = 0, health: HealthConfig | None = None,
                 checkpoint_in_background: bool = False, max_hypotheses: int = 1) -> None:
        """Allocate the store, load the initial pose, restore a checkpoint if any."""
        self.config = config
        self.local = config.mapping == 'local'
        if isinstance(max_hypotheses, bool) or not isinstance(max_hypotheses, int) \
                or max_hypotheses < 1 or (self.local and max_hypotheses != 1):
            raise ConfigError(f'max_hypotheses must be an integer >= 1 (1 with mapping '
                              f"'local'), not {max_hypotheses!r}")
        #: with ``mapping: local``, the global map's checkpoints (``global/`` below the
        #: local map's); a restore takes the newest local file with a global file of the
        #: same sequence state
        self.global_checkpoints = None if checkpoints is None or not self.local else \
            CheckpointDir(checkpoints.directory / 'global', checkpoints.keep)
        frame = dataclasses.replace(config, capacity=config.local_capacity) if self.local \
            else config
        self.backend = make_backend(frame)
        self.store = BankedStore(frame, dense=self.backend.dense_store,
                                 gain_columns=self.backend.gain_columns)
        self.ids: npt.NDArray[np.int64] = np.full(frame.capacity, -1, dtype=np.int64)
        #: the hypothesis slots (None: free); slot 0 is the store above
        self._slots: list[Slot | None] = [None] * max_hypotheses
        self._slots[0] = Slot(self.store, self.backend, self.ids)
        #: stores allocated for slots since freed, kept for reuse (slot → its store)
        self._spare: dict[int, Slot] = {}
        self._active = 0
        #: the global map (``mapping: local``; None otherwise): its store holds
        #: ``capacity`` landmarks and, while joining, the local map below them
        self.global_store: BankedStore | None = None
        self.global_backend: Backend | None = None
        self.global_ids: npt.NDArray[np.int64] = np.zeros(0, dtype=np.int64)
        if self.local:
            joined = dataclasses.replace(
                config, capacity=config.capacity + config.local_capacity + 2)
            self.global_backend = make_backend(joined)
            self.global_store = BankedStore(joined, dense=self.global_backend.dense_store,
                                            gain_columns=self.global_backend.gain_columns)
            self.global_ids = np.full(joined.capacity, -1, dtype=np.int64)
        #: joins applied, landmarks fused by them, fusions skipped (S not positive definite)
        self.joins = 0
        self.fused = 0
        self.unfused = 0
        self._accel_epoch = time.time_ns() // 1_000_000 & 0x7FFFFFFF if accel_epoch is None \
            else int(accel_epoch)
        self._epoch: int | None = None
        self._last = 0
        self._last_reply: Reply | None = None
        self._last_request: Request | None = None
        #: the last REPLY_CACHE requests of the current epoch with their replies (seq order)
        self._recent: deque[tuple[Request, Reply]] = deque(maxlen=REPLY_CACHE)
        self._generation = 0
        self._reset_notice = False
        self._init = (np.array(mu_v, dtype=np.float64), np.array(Sigma_vv, dtype=np.float64))
        if isinstance(checkpoint_every_ops, bool) or not isinstance(checkpoint_every_ops, int) \
                or checkpoint_every_ops < 0:
            raise ConfigError(f'checkpoint_every_ops must be an integer >= 0, '
                              f'not {checkpoint_every_ops!r}')
        self.checkpoints = checkpoints
        self.checkpoint_every_ops = checkpoint_every_ops
        self.checkpoint_in_background = bool(checkpoint_in_background)
        self._since_checkpoint = 0
        self._checkpoint_seq = 0
        self.last_checkpoint_s = time.monotonic()
        self._snap_pending = False        # a host snapshot is being copied
        #: why checkpoints are not taken from a host snapshot ('' when they are)
        self.snapshot_unavailable = ''
        self._snap_aborts = 0
        if checkpoints is not None and self.checkpoint_in_background:
            self.prepare_background_checkpoints()
        self.health = HealthMonitor(health)
        self.capacity_refused = 0
        #: whether the last :meth:`handle` answered a resend with the stored reply
        self.answered_resend = False
        self.restored: CheckpointInfo | None = None
        self._vf_bound: float | None = None
        #: a frame pass run outside an operation (health check, checkpoint), whose report
        #: the next applied operation carries
        self._carried: OpReport | None = None
        self.last_report: OpReport | None = None
        self.last_predict: OpReport | None = None
        self.last_update: OpReport | None = None
        self.apply(Reset(mu_v, Sigma_vv))
        if checkpoints is not None:
            self._restore(checkpoints)

    def _host_store(self) -> HostStore | None:
        """Return the host backend's store (None for the backends on the banked store)."""
        if self.backend.name != 'host':
            return None
        from ekf_fpga_slam.accelerator.host import HostBackend
        return self.backend.host if isinstance(self.backend, HostBackend) else None

    def _checkpoint_host(self) -> HostStore | None:
        """Return hypothesis slot 0's host store (what checkpoints hold; None off host)."""
        from ekf_fpga_slam.accelerator.host import HostBackend
        s = self._slots[0]
        return s.backend.host if s is not None and isinstance(s.backend, HostBackend) \
            else None

    def _global_host_store(self) -> HostStore | None:
        """Return the global map's host store (None unless local maps on the host)."""
        from ekf_fpga_slam.accelerator.host import HostBackend
        gb = self.global_backend
        return gb.host if isinstance(gb, HostBackend) else None

    def _restore_pair(self, checkpoints: CheckpointDir) -> tuple[CheckpointInfo,
                                                                  SequenceState] | None:
        """Restore the newest local checkpoint that has a global one of its sequence state."""
        gck, gs = self.global_checkpoints, self.global_store
        assert gck is not None and gs is not None
        globals_: dict[tuple[int | None, int, int], Path] = {}
        for p in list_checkpoints(gck.directory):
            try:
                h = read_header(p)[0]
            except CheckpointError:
                continue
            globals_.setdefault((h.epoch, h.last_applied, h.map_generation), p)
        for p in list_checkpoints(checkpoints.directory):
            try:
                h = read_header(p)[0]
                gp = globals_.get((h.epoch, h.last_applied, h.map_generation))
                if gp is None:
                    continue
                load_checkpoint(gp, gs, self.global_ids, self._global_host_store())
                return load_checkpoint(p, self.store, self.ids, self._host_store())
            except CheckpointError as exc:
                checkpoints.refused.append((p, str(exc)))
        self.apply(Reset(*self._init))       # nothing (or half of a pair) was loaded
        return None

    def _restore(self, checkpoints: CheckpointDir) -> None:
        out = self._restore_pair(checkpoints) if self.global_checkpoints is not None else \
            checkpoints.restore(self.store, self.ids, self._host_store())
        if out is None:
            return
        info, seq = out
        self.restored = info
        self._epoch, self._last, self._generation = seq.epoch, seq.last_applied, \
            seq.map_generation
        self._last_reply = seq.last_reply
        self._last_request = seq.last_request
        self._recent = deque(seq.recent, maxlen=REPLY_CACHE)
        self._checkpoint_seq = self._safe_seq()

    def _safe_seq(self) -> int:
        """Return the seq every retained checkpoint (both maps' with local maps) covers."""
        assert self.checkpoints is not None
        seq = self.checkpoints.safe_seq(self._epoch)
        if self.global_checkpoints is not None:
            seq = min(seq, self.global_checkpoints.safe_seq(self._epoch))
        return seq

    # -- hypothesis slots ---------------------------------------------------------------------
    @property
    def max_hypotheses(self) -> int:
        """Hypothesis slots k."""
        return len(self._slots)

    @property
    def active_hypothesis(self) -> int:
        """The slot ``store``, ``backend``, ``ids`` and the read methods address."""
        return self._active

    @property
    def live_hypotheses(self) -> tuple[int, ...]:
        """The live slots, ascending (0 is always one)."""
        return tuple(h for h, s in enumerate(self._slots) if s is not None)

    def _check_slot(self, name: str, h: int, live: bool = True) -> None:
        """Refuse a slot index out of range (or free, when ``live``).

        :raises StateError: naming the field
        """
        k = len(self._slots)
        if isinstance(h, bool) or not isinstance(h, int) or not 0 <= h < k:
            raise StateError(f'{name} index must be < {k}, not {h!r}')
        if live and self._slots[h] is None:
            raise StateError(f'{name} {h} must be live (branched into), not free')

    def select(self, h: int) -> None:
        """Make slot ``h`` the active one (``store``, ``backend``, ``ids``, the reads).

        :param h: a live slot
        :raises StateError: if h is out of range or free
        """
        self._check_slot('hypothesis', h)
        if h == self._active:
            return
        cur = self._slots[self._active]
        if cur is not None:
            cur.vf_bound = self._vf_bound
        nxt = self._slots[h]
        assert nxt is not None
        self.store, self.backend, self.ids = nxt.store, nxt.backend, nxt.ids
        self._vf_bound = nxt.vf_bound
        self._active = h

    def _slot(self, h: int) -> Slot:
        """Return live slot ``h`` with the active slot's carried bound saved."""
        s = self._slots[h]
        assert s is not None
        if h == self._active:
            s.vf_bound = self._vf_bound
        return s

    def _branch(self, op: Branch) -> OpResult:
        """Copy slot ``op.src`` into ``op.dst`` (validated before anything is written)."""
        self._check_slot('src hypothesis', op.src)
        self._check_slot('dst hypothesis', op.dst, live=False)
        src = self._slot(op.src)
        done = src.backend.frame_pass(src.store)      # the copy takes the source's Σ whole
        if done is not None:
            self._carry(time_schedule(done, self.config))
        if op.dst == 0 and self._snap_pending:
            self._abort_snapshot()            # slot 0's snapshot is being copied: given up
        dst = self._slots[op.dst] or self._spare.pop(op.dst, None)
        if dst is None:
            backend = make_backend(self.config)
            dst = Slot(BankedStore(self.config, dense=backend.dense_store,
                                   gain_columns=backend.gain_columns), backend,
                       np.full(self.config.capacity, -1, dtype=np.int64))
        sched = branch_schedule(src.store.dim)
        dst.backend.discard_frame()                   # its state is replaced whole
        copy_slot(src, dst, sched)
        self._slots[op.dst] = dst
        if op.dst == self._active:
            self._vf_bound = dst.vf_bound
        report = time_schedule(sched, self.config)
        self.last_report = report
        return OpResult('branch', report, -1, self.n_features)

    def _drop(self, op: Drop) -> OpResult:
        """Free slot ``op.slot`` (never 0, never the active one)."""
        self._check_slot('dropped hypothesis', op.slot)
        if op.slot == self._active:
            raise StateError(f'the request must address a hypothesis other than the one it '
                             f'drops, not {op.slot}')
        dropped = self._slots[op.slot]
        assert dropped is not None
        self._slots[op.slot] = None
        self._spare[op.slot] = dropped
        sched = drop_schedule()
        report = time_schedule(sched, self.config)
        self.last_report = report
        return OpResult('drop', report, -1, self.n_features)

    def _free_others(self) -> None:
        """Free every slot but 0 and make 0 the active one (a restore, a service reset)."""
        self.select(0)
        for h in range(1, len(self._slots)):
            s = self._slots[h]
            if s is not None:
                self._spare[h] = s
                self._slots[h] = None

    # -- state ------------------------------------------------------------------------------
    @property
    def n_features(self) -> int:
        """Landmarks in the state."""
        return self.store.n_features

    @property
    def accel_epoch(self) -> int:
        """The accelerator's epoch."""
        return self._accel_epoch

    @property
    def last_applied(self) -> int:
        """Highest sequence number handled in the current soft-core epoch."""
        return self._last

    @property
    def epoch(self) -> int | None:
        """The soft-core epoch currently followed (None before the first request)."""
        return self._epoch

    @property
    def map_generation(self) -> int:
        """How many times :meth:`service_reset` cleared the map."""
        return self._generation

    @property
    def checkpoint_seq(self) -> int:
        """Seq (of the current epoch) that every retained checkpoint covers (0: none)."""
        return self._checkpoint_seq

    @property
    def health_ok(self) -> bool:
        """Whether the covariance never needed a repair and never was found non-finite."""
        return self.health.stats.problems == 0

    def pose(self) -> tuple[Array, Array]:
        """Read μ_v and Σ_vv (counted as 'read' traffic).

        :return: mu_v (3,), Sigma_vv (3, 3), float64
        """
        values = self.backend.read(self.store, read_schedule(self.store.dim, (), False))
        return (values[0][:, 0].astype(np.float64), values[1].astype(np.float64))

    def landmarks(self) -> tuple[npt.NDArray[np.int64], Array, Array]:
        """Read every landmark's mean and 2 × 2 marginal, vectorised (for the map topic).

        :return: ids (n,), xy (n, 2), cov (n, 2, 2), float64
        """
        n = self.n_features
        f = idx(0, n)
        values = self.backend.read(self.store, read_schedule(self.store.dim, f, True))
        if n == 0:
            return (np.zeros(0, dtype=np.int64), np.zeros((0, 2)), np.zeros((0, 2, 2)))
        xy = values[2][:, 0].reshape(n, S_DIM).astype(np.float64)
        cov = values[4][:, 0].reshape(n, S_DIM, S_DIM).astype(np.float64)
        return self.ids[:n].copy(), xy, cov

    def landmark_blocks(self, features: tuple[int, ...], marginals: bool) -> tuple[
            Array, Array, Array, OpReport]:
        """Read μ_fi (and Σ_vfi, Σ_fifi) of the listed features.

        :param features: feature indices
        :param marginals: also read Σ_vfi and Σ_fifi
        :return: mu_f (k, 2), Sigma_vf (k or 0, 3, 2), Sigma_ff (k or 0, 2, 2), the report
        :raises StateError: if an index is out of range
        """
        _, _, mu_f, vf, ff, rep = self.read_back(features, marginals)
        return mu_f, vf, ff, rep

    def read_back(self, features: tuple[int, ...], marginals: bool) -> tuple[
            Array, Array, Array, Array, Array, OpReport]:
        """Read what a reply carries, with one read schedule: μ_v, Σ_vv and the features'.

        :param features: feature indices
        :param marginals: also read Σ_vfi and Σ_fifi
        :return: mu_v (3,), Sigma_vv (3, 3), mu_f (k, 2), Sigma_vf (k or 0, 3, 2),
            Sigma_ff (k or 0, 2, 2), the read schedule's report
        :raises StateError: if an index is out of range
        """
        k = len(features)
        sched = read_schedule(self.store.dim, features, marginals)
        values = self.backend.read(self.store, sched)
        rep = time_schedule(sched, self.config)
        mu_v = values[0][:, 0].astype(np.float64)
        Svv = values[1].astype(np.float64)
        if k == 0:
            return mu_v, Svv, np.zeros((0, 2)), np.zeros((0, 3, 2)), np.zeros((0, 2, 2)), rep
        mu_f = values[2][:, 0].reshape(k, S_DIM).astype(np.float64)
        if not marginals:
            return mu_v, Svv, mu_f, np.zeros((0, 3, 2)), np.zeros((0, 2, 2)), rep
        vf = values[3].astype(np.float64).reshape(R_DIM, k, S_DIM).transpose(1, 0, 2)
        ff = values[4][:, 0].reshape(k, S_DIM, S_DIM).astype(np.float64)
        return mu_v, Svv, mu_f, np.ascontiguousarray(vf), ff, rep

    def covariance(self) -> Array:
        """Return a float64 copy of the active Σ (tests and small maps only: O(m²)).

        :return: Σ (m, m)
        """
        to_dense = getattr(self.backend, 'to_dense', None)
        if to_dense is not None:  # the host backend keeps Σ outside the banked store
            dense: Array = to_dense()
            return dense
        return self.backend.current_sigma(self.store).astype(np.float64)

    def mean(self) -> Array:
        """Return a float64 copy of μ.

        :return: μ (m,)
        """
        return self.store.mu[:self.store.dim, 0].astype(np.float64)

    # -- reports ----------------------------------------------------------------------------
    def iteration_report(self) -> OpReport | None:
        """Return the last prediction and the last update together (None until both ran).

        :return: the combined report
        """
        if self.last_predict is None or self.last_update is None:
            return None
        return OpReport.combine('iteration', [self.last_predict, self.last_update],
                                self.config.clock_hz)

    def real_time_margin_s(self) -> float | None:
        """1 / rate_hz minus the emulated time of the last prediction + update.

        :return: the margin [s] (negative: the iteration does not fit), None if unknown
        """
        it = self.iteration_report()
        return None if it is None else 1.0 / self.config.rate_hz - it.time_s

    # -- operations -------------------------------------------------------------------------
    def _cast(self, name: str, value: Array) -> FloatArray:
        out = self.backend.cast(value)
        if not all_finite(out):
            raise NumericalError(f'{name} must be finite in {self.config.precision}, '
                                 f'not {np.asarray(value).tolist()!r}')
        return out

    def _n_after(self, op: Operation) -> int:
        n = self.n_features
        if isinstance(op, Augment):
            return n + 1
        if isinstance(op, Delete):
            return n - 1
        if isinstance(op, Reset | Join):
            return 0
        if isinstance(op, Branch) and op.dst == self._active and 0 <= op.src < len(
                self._slots) and self._slots[op.src] is not None:
            return self._slot(op.src).store.n_features
        return n

    def _landmark_variance_bound(self) -> float:
        """Return the largest landmark variance (bounds every |Σ_fifj| of a PSD Σ).

        Read exactly (an O(m) pass over the diagonal, host-side bookkeeping, not counted as
        emulated traffic) after construction, a restore or a reset; then carried: an update
        only lowers variances, an augment adds its new landmark's.
        """
        if self._vf_bound is None:
            v = 0.0
            marginals = getattr(self.backend, 'marginals', None)
            if marginals is not None:  # the host backend keeps Σ_ff outside the banked store
                ff = np.asarray(marginals())
                if ff.size:
                    v = float(np.abs(ff[:, [0, 1], [0, 1]]).max())
            elif self.store.dim > R_DIM:
                v = float(np.abs(np.diagonal(self.store.sigma_view())[R_DIM:]).max())
            self._vf_bound = v
        return self._vf_bound

    def _check_fits(self, name: str, bound: float) -> None:
        """Refuse an operation whose result could overflow the configured precision.

        :param name: what the bound is for
        :param bound: an upper bound on the magnitude of the words the op would write
        :raises NumericalError: if the bound exceeds finfo(dtype).max / 16
        """
        limit = float(np.finfo(self.store.dtype).max) / 16.0
        if not bound < limit:
            raise NumericalError(f'{name} must stay below {limit:.3g} in '
                                 f'{self.config.precision}, but could reach {bound:.3g}')

    def _guard(self, op: Operation, Sinv: FloatArray | None = None) -> float | None:
        """Refuse an op whose words could overflow (|Σ_ij| ≤ the larger variance, Σ PSD).

        :return: the landmark variance bound after the op (None: unchanged)
        """
        Svv = np.asarray(self.store.robot_block(), dtype=np.float64)
        vf = self._landmark_variance_bound()
        v = max(float(np.abs(np.diagonal(Svv)).max()), vf)
        if isinstance(op, Predict):
            F = np.asarray(op.F, dtype=np.float64)
            after = F @ Svv @ F.T + op.Q
            self._check_fits('the predicted covariance',
                             max(float(np.abs(after).max()), _row_norm(F) * v, vf + op.Qf))
            if op.Qf > 0.0:
                return vf + op.Qf
        elif isinstance(op, Augment):
            Gv = np.asarray(op.Gv, dtype=np.float64)
            Sll = Gv @ Svv @ Gv.T + op.Gz @ op.R @ op.Gz.T
            self._check_fits('the new landmark covariance',
                             max(float(np.abs(Sll).max()), _row_norm(Gv) * v))
            return max(vf, float(np.abs(np.diagonal(Sll)).max()))
        elif isinstance(op, Update) and Sinv is not None:
            # Σ − W S Wᵀ with both terms PSD keeps every word ≤ 2v; only the intermediate
            # W' = Σ̄Hᵀ, B = S⁻¹W'ᵀ and the mean correction can overflow.
            w = _row_norm(np.hstack([op.Hv, op.Hf])) * v
            b = _row_norm(np.asarray(Sinv, dtype=np.float64)) * w
            self._check_fits("the gain W' = Σ̄Hᵀ and S⁻¹W'ᵀ", max(w, b))
            self._check_fits('the mean correction', 2.0 * b * float(np.abs(op.nu).max()))
        return None

    def _where(self, op: Update) -> str:
        return f'update of landmark {op.index} (request {self._last + 1})'

    def _indefinite_S(self, op: Update, S: FloatArray) -> None:
        """Record a breakdown when S is not positive definite although R is."""
        try:
            np.linalg.cholesky(np.asarray(op.R, dtype=np.float64))
        except np.linalg.LinAlgError:
            return                                  # bad input, not a broken state
        self.health.breakdown(f'{self._where(op)}: S = HΣHᵀ + R must be positive definite '
                              f'with R positive definite, it is '
                              f'{np.asarray(S, dtype=np.float64).tolist()!r}')

    def _check_correction(self, op: Update, Sinv: FloatArray, nu: FloatArray,
                          mu_before: Array, Svv_before: Array) -> None:
        """Check the update's robot correction against its innovation (health.py)."""
        nu64 = np.asarray(nu, dtype=np.float64)
        nis = float(nu64 @ np.asarray(Sinv, dtype=np.float64) @ nu64)
        after = self.store.mu[:R_DIM, 0].astype(np.float64)
        delta = after - mu_before
        delta[2] = math.remainder(float(delta[2]), math.tau)
        eps = float(np.finfo(self.store.dtype).eps)
        slack = 4.0 * eps * np.maximum(np.abs(after), np.abs(mu_before))
        ratio = correction_excess(nis, delta, Svv_before, slack)
        self.health.check_update(nis, ratio, self._where(op))

    @property
    def broken_down(self) -> bool:
        """Whether a breakdown was found (see health.py): the state is not an estimate."""
        return self.health.stats.breakdowns > 0

    def apply(self, op: Operation) -> OpResult:
        """Apply one operation fully, or raise and leave the state exactly as it was.

        :param op: Predict, Update, Augment, Read, Delete, Reset, Join, Branch or Drop (on
            the active hypothesis slot)
        :return: the result and its report
        :raises StateError: if a feature index is out of range
        :raises CapacityError: if an Augment exceeds the store
        :raises NumericalError: if S (or an input) is not positive definite / finite
        """
        store, be, m = self.store, self.backend, self.store.dim
        new_index = -1
        bound: float | None = None
        sched: Schedule
        passes: list[OpReport | None] = []
        if not (isinstance(op, Update | Read | Reset | Branch | Drop)
                or (isinstance(op, Predict) and op.Qf == 0.0)):
            self._pass_outside()      # the frame's pass first: the op needs the whole Σ_ff
        if isinstance(op, Join | Branch | Drop):
            res = self._join(op) if isinstance(op, Join) else self._branch(op) \
                if isinstance(op, Branch) else self._drop(op)
            self.last_report = self._with_passes(res.report, passes)
            return dataclasses.replace(res, report=self.last_report)
        if isinstance(op, Predict):
            _check_psd('Q', op.Q)
            mu_v, F, Q = self._cast('mu_v', op.mu_v), self._cast('F', op.F), \
                self._cast('Q', op.Q)
            bound = self._guard(op)
            sched = predict_schedule(m, self.config.buffer, landmark_noise=op.Qf > 0.0)
            be.predict(store, sched, mu_v, F, Q, self._cast('Qf', np.array([[op.Qf]])))
        elif isinstance(op, Update):
            sched = update_schedule(m, op.index, self.config.buffer, self.config.schedule) \
                if be.frame_updates == 1 else frame_update_schedule(
                    m, op.index, self.config.buffer, be.pending_updates, self.config.schedule)
            H = self._cast('H', np.hstack([op.Hv, op.Hf]))
            R = self._cast('R', op.R)
            nu = self._cast('nu', op.nu)
            S = be.innovation(store, sched, H, R)
            try:
                Sinv = invert(S, be.reg_dtype)    # raises before anything is written
            except NumericalError:
                self._indefinite_S(op, S)
                raise
            bound = self._guard(op, Sinv)
            prior = (store.mu[:R_DIM, 0].astype(np.float64),
                     store.robot_block().astype(np.float64))
            be.correct(store, sched, H, Sinv, nu)
            self._check_correction(op, Sinv, nu, *prior)
            if be.pending_updates >= be.frame_updates:
                passes.append(self.end_input())       # the slots are full: the pass now
        elif isinstance(op, Augment):
            _check_psd('R', op.R)
            store.require(m + S_DIM)
            mu_f, Gv, Gz, R = (self._cast(nm, v) for nm, v in
                               (('mu_f', op.mu_f), ('Gv', op.Gv), ('Gz', op.Gz),
                                ('R', op.R)))
            bound = self._guard(op)
            sched = augment_schedule(m, self.config.buffer)
            new_index = self.n_features
            be.augment(store, sched, mu_f, Gv, Gz, R)
            self.ids[new_index] = op.landmark_id
        elif isinstance(op, Delete):
            sched = delete_schedule(m, op.index)
            last = self.n_features - 1
            be.delete(store, sched)
            self.ids[op.index] = self.ids[last]
            self.ids[last] = -1
        elif isinstance(op, Reset):
            _check_pd('Sigma_vv', op.Sigma_vv)
            mu_v, Svv = self._cast('mu_v', op.mu_v), self._cast('Sigma_vv', op.Sigma_vv)
            sched = reset_schedule()
            if self.global_store is not None and self.global_backend is not None:
                self.global_backend.reset(self.global_store, sched, mu_v, Svv)
                self.global_ids[:] = -1
                mu_v, Svv = (self.backend.cast(np.zeros(s)) for s in ((R_DIM,), (R_DIM, R_DIM)))
            be.reset(store, sched, mu_v, Svv)
            self.ids[:] = -1
        elif isinstance(op, Read):
            sched = read_schedule(m, (), False)
            be.read(store, sched)
        else:
            raise StateError(f'op must be an Operation, not {op!r}')
        if sched.kind == 'reset':
            self._vf_bound = None
        elif bound is not None:
            self._vf_bound = bound
        report = self._with_passes(time_schedule(sched, self.config), passes)
        self.last_report = report
        if sched.kind == 'predict':
            self.last_predict = report
        elif sched.kind == 'update':
            self.last_update = report
        return OpResult(sched.kind, report, new_index, self.n_features)

    def end_input(self) -> OpReport | None:
        """Apply the downdates the backend stacked for this input: one covariance pass.

        The emulate backend runs (6) of a frame's updates on Σ_ff in one pass
        (:func:`~.schedule.frame_pass_schedule`); the offload server calls this when an
        input ends, :meth:`apply` before an operation that needs the whole Σ_ff or when the
        backend's slots are full. The represented state does not change (bit for bit).

        :return: the pass's report, None when nothing was pending
        """
        sched = self.backend.frame_pass(self.store)
        return None if sched is None else time_schedule(sched, self.config)

    def _with_passes(self, report: OpReport, passes: list[OpReport | None]) -> OpReport:
        """Add the frame passes an operation ran (and the carried ones) to its report."""
        parts = [p for p in (self._carried, *passes) if p is not None]
        self._carried = None
        if not parts:
            return report
        return OpReport.combine(report.kind, [*parts, report], self.config.clock_hz)

    def _pass_outside(self) -> None:
        """Run the pending pass before Σ_ff is needed whole; the next applied op carries it."""
        rep = self.end_input()
        if rep is not None:
            self._carry(rep)

    def _carry(self, rep: OpReport) -> None:
        """Keep a pass's report for the next applied operation's."""
        self._carried = rep if self._carried is None else OpReport.combine(
            'frame', [self._carried, rep], self.config.clock_hz)

    def _join(self, op: Join) -> OpResult:
        """Join the local map into the global map, then restart the local map empty.

        Validated before anything is written (local size, pair indices, capacity, finite
        registers); the report combines reading the local map, the join schedule, one
        fuse schedule per pair and the deletions of the duplicates.
        """
        gs, gb = self.global_store, self.global_backend
        if gs is None or gb is None:
            raise StateError("join needs mapping 'local', not 'global'")
        L, nG = self.n_features, gs.n_features
        if op.n_local != L:
            raise StateError(f'join must carry the local map of {L} landmarks, '
                             f'not {op.n_local}')
        bad = [g for g, _ in op.pairs if g >= nG]
        if bad:
            raise StateError(f'join pairs must name global landmarks < {nG}, not {bad[0]!r}')
        joined = nG + L - len(op.pairs)
        if joined > self.config.capacity:
            raise CapacityError(f'global landmarks must be <= capacity '
                                f'{self.config.capacity}, not {joined}')
        mG, mL = gs.dim, self.store.dim
        gs.require(mG + S_DIM * L + R_DIM)
        cfg, dt = self.config, self.store.dtype
        read = local_read_schedule(mL)
        regs = join_registers(np.concatenate([op.mu_b, op.mu_f.reshape(-1)]), op.Jb, op.Jr,
                              op.Jf, op.Rot, self.covariance(), dt)
        for name, v in regs.items():
            if not np.all(np.isfinite(v)):
                raise NumericalError(f'join register {name} must be finite in '
                                     f'{cfg.precision}, not {v.tolist()!r}')
        charge(self.store, read.steps)
        sched = join_schedule(mG, L, cfg.buffer)
        gb.join(gs, sched, regs)
        self.global_ids[nG:nG + L] = self.ids[:L]
        reports = [time_schedule(read, cfg), time_schedule(sched, cfg)]
        H = self._cast('H', np.hstack([np.eye(S_DIM), -np.eye(S_DIM)]))
        R0 = self._cast('R', np.zeros((S_DIM, S_DIM)))
        fused: list[int] = []
        for g, i in op.pairs:
            fs = fuse_schedule(gs.dim, g, nG + i, cfg.buffer, cfg.schedule)
            nu = gb.fuse_nu(gs, fs, H)
            S = gb.innovation(gs, fs, H, R0)
            try:
                Sinv = invert(S, gb.reg_dtype)
            except NumericalError:
                gb.discard()
                self.unfused += 1
                continue
            gb.correct(gs, fs, H, Sinv, nu)
            reports.append(time_schedule(fs, cfg))
            fused.append(i)
        for i in sorted(fused, reverse=True):
            ds = delete_schedule(gs.dim, nG + i)
            last = gs.n_features - 1
            gb.delete(gs, ds)
            self.global_ids[nG + i] = self.global_ids[last]
            self.global_ids[last] = -1
            reports.append(time_schedule(ds, cfg))
        zero = self.backend.cast(np.zeros((R_DIM, R_DIM)))
        rs = reset_schedule()
        self.backend.reset(self.store, rs, zero[:, 0], zero)
        self.ids[:] = -1
        self._vf_bound = None
        reports.append(time_schedule(rs, cfg))
        self.joins += 1
        self.fused += len(fused)
        report = OpReport.combine('join', reports, cfg.clock_hz)
        self.last_report = report
        return OpResult('join', report, -1, 0)

    @property
    def global_store_features(self) -> int:
        """Landmarks of the global map (0 with ``mapping: global``)."""
        return 0 if self.global_store is None else self.global_store.n_features

    def global_pose(self) -> tuple[Array, Array]:
        """Return the global map's base pose x_b and Σ_bb (``mapping: local``).

        :return: mu (3,), Sigma (3, 3), float64
        :raises StateError: with ``mapping: global``
        """
        gs, gb = self.global_store, self.global_backend
        if gs is None or gb is None:
            raise StateError("global_pose needs mapping 'local', not 'global'")
        values = gb.read(gs, read_schedule(gs.dim, (), False))
        return values[0][:, 0].astype(np.float64), values[1].astype(np.float64)

    def global_landmarks(self) -> tuple[npt.NDArray[np.int64], Array, Array]:
        """Return the global map's landmarks and 2 × 2 marginals (``mapping: local``).

        :return: ids (n,), xy (n, 2), cov (n, 2, 2), float64
        :raises StateError: with ``mapping: global``
        """
        gs, gb = self.global_store, self.global_backend
        if gs is None or gb is None:
            raise StateError("global_landmarks needs mapping 'local', not 'global'")
        n = gs.n_features
        if n == 0:
            return (np.zeros(0, dtype=np.int64), np.zeros((0, 2)), np.zeros((0, 2, 2)))
        values = gb.read(gs, read_schedule(gs.dim, idx(0, n), True))
        return (self.global_ids[:n].copy(),
                values[2][:, 0].reshape(n, S_DIM).astype(np.float64),
                values[4][:, 0].reshape(n, S_DIM, S_DIM).astype(np.float64))

    def global_covariance(self) -> Array:
        """Return a float64 copy of the global map's Σ (tests and small maps only).

        :return: Σ (m, m)
        :raises StateError: with ``mapping: global``
        """
        gs, gb = self.global_store, self.global_backend
        if gs is None or gb is None:
            raise StateError("global_covariance needs mapping 'local', not 'global'")
        to_dense = getattr(gb, 'to_dense', None)
        if to_dense is not None:
            dense: Array = to_dense()
            return dense
        return gs.sigma_view().astype(np.float64)

    def global_mean(self) -> Array:
        """Return a float64 copy of the global map's μ.

        :return: μ (m,)
        :raises StateError: with ``mapping: global``
        """
        if self.global_store is None:
            raise StateError("global_mean needs mapping 'local', not 'global'")
        return self.global_store.mu[:self.global_store.dim, 0].astype(np.float64)

    def handle(self, request: Request) -> Reply:
        """Apply a request in sequence and answer it.

        Within one soft-core epoch only seq == last_applied + 1 is applied; a request of a
        new epoch with seq 1 restarts the count. A resend of seq == last_applied is answered
        with the reply it got (read blocks included), without applying anything, and so is
        a resend of one of the last :data:`REPLY_CACHE` (a resumed soft-core's, see
        :meth:`_cached_reply`); older resends, or ones that differ → DUPLICATE (no read
        blocks); a
        gap → OUT_OF_ORDER with ``last_applied`` (0 for an epoch not followed) so the
        soft-core re-sends what is missing. An invalid operation → REJECTED (CAPACITY when
        the store is full) with the error text and the state untouched. A rejected request
        still consumes its sequence number (its outcome is final). After the
        :meth:`service_reset`, the next request is refused (REJECTED, seq consumed) with
        the new ``map_generation``, so the soft-core clears its map before going on.

        :param request: the request
        :return: the reply
        """
        if request.epoch == self._epoch and request.seq == self._last \
                and self._last_reply is not None and self._last_reply.seq == request.seq \
                and self._last_reply.epoch == request.epoch \
                and same_request(request, self._last_request):
            self.answered_resend = True
            return self._last_reply
        cached = self._cached_reply(request)
        if cached is not None:
            self.answered_resend = True
            return cached
        self.answered_resend = False
        if request.epoch != self._epoch:
            if request.seq != 1:
                return self._reply(request, Status.OUT_OF_ORDER,
                                   f'seq must be 1 for a new epoch {request.epoch}, '
                                   f'not {request.seq}')
            self._epoch, self._last = request.epoch, 0
            self._checkpoint_seq = 0
            self._recent.clear()
        if request.seq <= self._last:
            return self._reply(request, Status.DUPLICATE,
                               f'seq must be > {self._last}, not {request.seq} (duplicate)')
        if request.seq != self._last + 1:
            return self._reply(request, Status.OUT_OF_ORDER,
                               f'seq must be {self._last + 1}, not {request.seq}')
        result: OpResult | None = None
        if self._reset_notice:
            self._reset_notice = False
            status, error = Status.REJECTED, (
                f'map reset by the reset service (map_generation {self._generation}): the '
                f'soft-core must clear its map; request {request.seq} not applied')
        else:
            try:
                self.select(request.hypothesis)
                n_after = self._n_after(request.op)
                bad = [i for i in request.read if i >= n_after]
                if bad:
                    raise StateError(f'read index must be < {n_after}, not {bad[0]!r}')
                result = self.apply(request.op)
                status, error = Status.OK, ''
            except CapacityError as exc:
                self.capacity_refused += 1
                status, error = Status.CAPACITY, str(exc)
            except EkfSlamError as exc:
                status, error = Status.REJECTED, str(exc)
        self._last = request.seq
        if result is not None and self.health.due(request.seq):
            self.check_health()
        reply = self._reply(request, status, error, result)
        self._last_reply = reply
        self._last_request = request
        self._recent.append((request, reply))
        self._since_checkpoint += 1
        if self.checkpoints is not None and self.checkpoint_every_ops \
                and not self.checkpoint_in_background \
                and self._since_checkpoint >= self.checkpoint_every_ops:
            self.checkpoint()
            reply = self._last_reply
        return reply

    def _cached_reply(self, request: Request) -> Reply | None:
        """Return the reply an earlier request of this epoch got, if ``request`` repeats it.

        A soft-core resumed from its snapshot after a crash sends again, with the same seqs,
        the requests of the input it was in: those the accelerator applied before the crash
        are answered from here, as they were the first time, and applied once. A restored
        accelerator starts with the newest :data:`CHECKPOINT_REPLIES` of its checkpoint, so
        the same holds when both were killed and its checkpoint is newer than the snapshot.
        """
        recent = self._recent
        if request.epoch != self._epoch or not recent or request.seq >= self._last:
            return None
        k = request.seq - recent[0][0].seq
        if not 0 <= k < len(recent):
            return None
        old, reply = recent[k]
        return reply if same_request(request, old) else None

    # -- reliability ------------------------------------------------------------------------
    def check_health(self, *, sweep: bool | None = None) -> HealthReport:
        """Check (and repair) the covariance's diagonal blocks now (see health.py).

        :param sweep: force or skip the whole-matrix symmetry sweep (None: on schedule)
        :return: the report
        """
        self._pass_outside()
        return self.backend.check_health(self.store, self.health, sweep=sweep)

    def sequence_state(self) -> SequenceState:
        """Return the channel state a checkpoint saves.

        :return: epoch, last_applied, map_generation, the last reply and the newest
            :data:`CHECKPOINT_REPLIES` entries of the reply cache (none while a hypothesis
            slot other than 0 is live: a checkpoint holds slot 0 only, and the cached
            replies would answer for slots a restored accelerator has lost)
        """
        recent = tuple(self._recent) if self.live_hypotheses == (0,) else ()
        keep = recent[max(len(recent) - CHECKPOINT_REPLIES, 0):]
        return SequenceState(self._epoch, self._last, self._generation, self._last_reply,
                             self._last_request, keep)

    def checkpoint(self) -> CheckpointInfo | None:
        """Write a checkpoint now (when a checkpoint directory is configured).

        The reply of the last request is updated to carry the new ``checkpoint_seq``.

        :return: the new file's header, or None without a checkpoint directory
        :raises CheckpointError: if the file cannot be written
        """
        if self.checkpoints is None:
            return None
        self._collect(wait=True)
        active = self._active
        self.select(0)                  # checkpoints hold hypothesis slot 0
        try:
            return self._checkpoint_now()
        finally:
            self.select(active)

    def _checkpoint_now(self) -> CheckpointInfo:
        """Write the checkpoint of the active slot (0) now."""
        assert self.checkpoints is not None
        self._pass_outside()
        if self.global_checkpoints is not None and self.global_store is not None:
            self.global_checkpoints.write(self.global_store, self.global_ids,
                                          self.sequence_state(), self._accel_epoch,
                                          self._global_host_store())
        info = self.checkpoints.write(self.store, self.ids, self.sequence_state(),
                                      self._accel_epoch, self._host_store())
        self._since_checkpoint = 0
        self.last_checkpoint_s = time.monotonic()
        self._covered()
        return info

    def _covered(self) -> None:
        """Carry the seq the retained checkpoints cover in the replies from now on."""
        assert self.checkpoints is not None
        self._checkpoint_seq = self._safe_seq()
        if self._last_reply is not None:
            self._last_reply = dataclasses.replace(self._last_reply,
                                                   checkpoint_seq=self._checkpoint_seq)

    def _collect(self, wait: bool = False) -> CheckpointInfo | None:
        """Collect a finished background write (see :meth:`background_checkpoint`).

        With ``wait``, a host snapshot still being copied is given up (its operations count
        as not checkpointed again) and a write in progress is waited for.
        """
        ck, gck = self.checkpoints, self.global_checkpoints
        if wait and self._snap_pending:
            self._abort_snapshot()
        if gck is not None and gck.writing:
            gck.finish_write(wait=wait)
        if ck is None or not ck.writing:
            return None
        host = self._checkpoint_host()
        try:
            info = ck.finish_write(wait=wait)
        finally:
            if host is not None and not ck.writing:
                host.release_snapshot()      # no writer reads its buffer any more
        if info is not None:
            self._covered()
        return info

    def _abort_snapshot(self) -> None:
        """Give up the host snapshot being copied (the checkpoint stays due)."""
        host, pending = self._checkpoint_host(), self._snap_pending
        self._snap_pending = False
        if pending:
            self._snap_aborts += 1
            if host is not None:
                host.abort_snapshot()

    def _snapshot_step(self) -> None:
        """Copy more of the host snapshot; start its writer thread once it is complete."""
        host, ck, slot0 = self._checkpoint_host(), self.checkpoints, self._slots[0]
        assert host is not None and self._snap_pending and ck is not None and slot0 is not None
        if not host.snapshot_in_progress:
            self._abort_snapshot()           # the store gave it up (rows moved)
            return
        snap = host.snapshot_step(SNAPSHOT_STEP_BYTES, SNAPSHOT_PACE)
        if snap is None:
            return
        # the instant of the snapshot: now, between two requests
        self._snap_pending = False
        self._snap_aborts = 0
        self._since_checkpoint = 0
        self.last_checkpoint_s = time.monotonic()
        ck.start_write_thread(slot0.store, slot0.ids.copy(), self.sequence_state(),
                              self._accel_epoch, snap)

    def prepare_background_checkpoints(self) -> None:
        """Keep the host store's snapshot buffer mapped as the map grows (one map only).

        Called at construction when checkpoints are written in the background; a driver
        that configures them later calls it itself.
        """
        host = self._checkpoint_host()
        if host is not None and self.global_store is None:
            try:
                host.enable_snapshots()
            except CapacityError as exc:    # the forked writer does without the buffer
                self.snapshot_unavailable = str(exc)

    @property
    def checkpoint_in_progress(self) -> bool:
        """Whether a background checkpoint is being copied or written."""
        ck = self.checkpoints
        return self._snap_pending or (ck is not None and ck.writing)

    def finish_background_checkpoint(self) -> CheckpointInfo | None:
        """Wait for a background write in progress (e.g. before shutting down).

        :return: its header, or None when none was running
        :raises CheckpointError: if the writer failed
        """
        return self._collect(wait=True)

    def checkpoint_due(self, period_s: float = 0.0, now_s: float | None = None) -> bool:
        """Return whether a checkpoint is due.

        Due after ``checkpoint_every_ops`` requests, or ``period_s`` with requests handled,
        since the last one.

        :param period_s: the period [s] (≤ 0: never by time)
        :param now_s: the monotonic time (default: now)
        :return: whether one is due (False without a checkpoint directory)
        """
        if self.checkpoints is None or self._since_checkpoint == 0:
            return False
        if self.checkpoint_every_ops and self._since_checkpoint >= self.checkpoint_every_ops:
            return True
        now = time.monotonic() if now_s is None else now_s
        return period_s > 0 and now - self.last_checkpoint_s >= period_s

    def background_checkpoint(self, period_s: float = 0.0) -> CheckpointInfo | None:
        """Collect a finished background write, and start the next one when it is due.

        Call it between requests. On the host backend (one map) the state is snapshotted
        in the store (:meth:`HostStore.begin_snapshot`: the triangle copied
        ``SNAPSHOT_STEP_BYTES`` per call while the passes go on and are logged, the rest of
        the state taken when the last step is done) and written by a paced thread, which
        first brings the early panels to that instant from the log. Otherwise, and after
        ``SNAPSHOT_ABORTS`` snapshots in a row were given up, the write runs in a forked
        child on a copy-on-write image of the process (:meth:`CheckpointDir.start_write`).
        Either way no request waits for the file; the soft-core may forget the operations
        a checkpoint covers (``checkpoint_seq``) once it is complete. A due checkpoint
        waits while the previous one is still being copied or written.

        :param period_s: also due after this long with requests handled [s] (≤ 0: by
            count only)
        :return: the header of a write completed since the last call, else None
        :raises CheckpointError: if the finished writer failed, or no writer can start
        """
        info = self._collect()
        if self._snap_pending:
            self._snapshot_step()
            return info
        ck, gck = self.checkpoints, self.global_checkpoints
        if ck is None or ck.writing or (gck is not None and gck.writing) \
                or not self.checkpoint_due(period_s):
            return info
        active = self._active
        self.select(0)                  # checkpoints hold hypothesis slot 0
        try:
            self._start_background(ck, gck)
        finally:
            self.select(active)
        return info

    def _start_background(self, ck: CheckpointDir, gck: CheckpointDir | None) -> None:
        """Start the background write of the active slot (0)."""
        self._pass_outside()
        host = self._host_store()
        if host is not None and self.global_store is None and not self.snapshot_unavailable \
                and self._snap_aborts < SNAPSHOT_ABORTS:
            host.begin_snapshot()
            self._snap_pending = True
            self._snapshot_step()             # a small map is copied at once
            return
        self._snap_aborts = 0
        if host is not None:
            host.sync()   # the pass in flight runs on threads the child would not have
        if gck is not None and self.global_store is not None:   # the same instant's state
            ghost = self._global_host_store()
            if ghost is not None:
                ghost.sync()
            gck.start_write(self.global_store, self.global_ids, self.sequence_state(),
                            self._accel_epoch, ghost)
        ck.start_write(self.store, self.ids, self.sequence_state(), self._accel_epoch, host)
        self._since_checkpoint = 0
        self.last_checkpoint_s = time.monotonic()

    @property
    def uncheckpointed_ops(self) -> int:
        """Sequenced requests handled since the last checkpoint."""
        return self._since_checkpoint

    def maybe_checkpoint(self, period_s: float, now_s: float | None = None) -> bool:
        """Checkpoint when requests were handled and ``period_s`` passed since the last one.

        :param period_s: the period [s] (≤ 0: never by time)
        :param now_s: the monotonic time (default: now)
        :return: whether a checkpoint was written
        :raises CheckpointError: if the file cannot be written
        """
        now = time.monotonic() if now_s is None else now_s
        if self.checkpoints is None or period_s <= 0 or self._since_checkpoint == 0 \
                or now - self.last_checkpoint_s < period_s:
            return False
        if self.checkpoint_in_background:
            self.background_checkpoint(period_s)
            return self.checkpoint_in_progress
        self.checkpoint()
        return True

    def service_reset(self) -> None:
        """Clear the map and restart from the initial pose (the node's ``reset`` service).

        The sequence state is kept; ``map_generation`` grows and the next request is refused
        so the soft-core learns of the reset (see :meth:`handle`). A checkpoint is written
        at once when checkpoints are configured, so a restart cannot bring the old map back.

        :raises CheckpointError: if that checkpoint cannot be written

        Every hypothesis slot but 0 is freed; slot 0 restarts from the initial pose.
        """
        self._free_others()
        self.apply(Reset(*self._init))
        self._generation += 1
        self._reset_notice = True
        if self.checkpoints is not None:
            self.checkpoint()

    def _reply(self, request: Request, status: Status, error: str,
               result: OpResult | None = None) -> Reply:
        read: tuple[int, ...] = request.read if result is not None else ()
        mu_v, Svv, mu_f, vf, ff, readback = self.read_back(read, request.marginals)
        if result is not None and result.kind == 'join':
            mu_v, Svv = self.global_pose()      # the new base x_b (the local pose is 0)
        report = readback
        if result is not None:          # the reply's read-back is part of the op's work
            report = with_readback(result.report, readback, self.config.clock_hz)
            if self.last_report is result.report:
                self.last_report = report
            if self.last_predict is result.report:
                self.last_predict = report
            if self.last_update is result.report:
                self.last_update = report
        ours = request.epoch == self._epoch
        return Reply(
            seq=request.seq, epoch=request.epoch, accel_epoch=self._accel_epoch,
            status=status, error=error, n_features=self.n_features, mu_v=mu_v,
            Sigma_vv=Svv, read=read, ids=tuple(int(self.ids[i]) for i in read),
            mu_f=mu_f, Sigma_vf=vf, Sigma_ff=ff,
            new_index=result.new_index if result is not None else -1,
            cycles=report.cycles, emulated_s=report.time_s,
            last_applied=self._last if ours else 0,
            checkpoint_seq=self._checkpoint_seq if ours else 0,
            map_generation=self._generation, hypothesis=self._active)


def open_checkpoints(directory: str | Path, keep: int = 3) -> CheckpointDir | None:
    """Return the checkpoint directory of a parameter value ('' = checkpoints off).

    :param directory: path, or '' for none
    :param keep: files retained
    :return: the directory, or None
    :raises CheckpointError: if it cannot be created
    """
    if not str(directory):
        return None
    return CheckpointDir(Path(directory), keep)


__all__ = ['Accelerator', 'CheckpointError', 'OpResult', 'open_checkpoints']
