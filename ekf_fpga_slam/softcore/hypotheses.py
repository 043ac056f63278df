"""Multi-hypothesis association: several full EKF states kept through ambiguous frames.

A :class:`HypothesisManager` holds k hypotheses, each a soft-core (its association state:
landmark table, tentative set, pose) and a hypothesis slot of ONE accelerator (a full EKF
state, μ, Σ and ids, in the accelerator's k banked stores: ``Request.hypothesis``, the
``Branch`` and ``Drop`` operations). Every input goes to every hypothesis. Each hypothesis
decides its frames' unknown-id association as the single-hypothesis soft-core does
(:func:`~ekf_fpga_slam.softcore.association.associate`, through
``SoftCore.association_hook``) and is scored by the frame's log-likelihood:

* a detection j paired with landmark a: log N(ν; 0, S_a) = −½ d²_ja − ½ log det(2π S_a);
* a detection not paired (a new landmark, a tentative one or refused): the same at the gate's
  edge, −½ χ²₂(gate) − ½ log det(2π S*) with S* the innovation covariance of its nearest
  candidate: a new landmark is as likely as a pairing at the gate's edge (the new-landmark
  prior).

A frame is ambiguous for a hypothesis when a detection has a second option (another gated
candidate, a new landmark instead of a pairing, or a pairing instead of none) whose
likelihood is within a factor ``ratio`` of the chosen one. Every hypothesis pauses at its
frame's association (after the frame's prediction and read-back, before its updates), so
that when all have reached it the frame's likelihoods are known: the candidates (each
hypothesis with its own assignment, and each alternative: every ambiguous detection's second
option on its own, and all of them together) less likely than ``prune`` × the best are
dropped, and beyond ``max_hypotheses`` the least likely. A kept alternative becomes a child:
its slot is a ``Branch`` of its parent's slot at that point (or the parent's own slot when the
parent is dropped: no copy), and its soft-core is a copy of the parent's taken before the
frame, which processes the frame again with the alternative assignment (the requests the
parent sent before its association are answered from the parent's replies, without the
accelerator: its slot already holds their outcome). After the frame, hypotheses that agree
with a better one (same landmark count, poses and landmark means within
:data:`MERGE_POS_M` / :data:`MERGE_YAW_RAD`) are merged into it; the slot of every dropped
hypothesis is freed (``Drop``). Slot 0 is never freed: when its hypothesis goes, the best
one is copied into it. The published pose and map are the best hypothesis's.

The manager has the soft-core's driver interface (``on_odom``, ``on_frame``, ``flush``,
``next_request``, ``on_reply``, ``take_estimates``): the requests it returns are the
accelerator's, each hypothesis' addressed to its slot and renumbered in the manager's own
sequence (one epoch for the accelerator; each soft-core keeps its own numbering), and the
replies it takes are the accelerator's, so :func:`~ekf_fpga_slam.evaluation.pipeline.drive`
runs it over the accelerator as it runs one soft-core (:meth:`HypothesisManager.handle` is
the accelerator's ``handle``). The manager's own Branch and Drop requests go the same way, so
the replies' emulated time sums the work of every hypothesis' store, the copies included.

Over a link (``softcore_node``, ``association: multi``) the manager also has the rest of the
soft-core's node interface: inputs are queued and processed one at a time (``queued``,
``drop_oldest``, ``restart``, ``idle``), the request in flight is re-sent by the node
(``outstanding``; the accelerator answers a resend from its reply cache), each input's
estimates are the best hypothesis' once the input is settled, and between inputs
:meth:`HypothesisManager.snapshot` holds every hypothesis' soft-core snapshot with the
bookkeeping, so a killed soft-core resumes (:meth:`HypothesisManager.from_snapshot`) and sends
the same requests with the same seqs. The manager logs the requests the accelerator's
checkpoints do not cover yet: a restarted accelerator (OUT_OF_ORDER; its checkpoints hold
slot 0 only, the other slots are lost) is re-sent those that rebuild the hypotheses whose
state descends from slot 0 at its checkpoint, the others are dropped (and the most likely
survivor is copied into slot 0 when slot 0's was dropped). What cannot be rebuilt that way
collapses the manager to its best hypothesis in slot 0, re-synchronised from the
accelerator's state (``SoftCore.resync``): a restart no logged request can rebuild a
hypothesis after, the reset service, a desynchronised reply.
:attr:`HypothesisManager.last_collapse` says what happened.
"""
from __future__ import annotations

import math
import pickle
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from operator import attrgetter
from typing import Any, Protocol, TypeVar

import numpy as np
import numpy.typing as npt

from ekf_fpga_slam.errors import ConfigError, DesyncError, ProtocolError, StateError
from ekf_fpga_slam.models import SensorPose
from ekf_fpga_slam.parameters import P
from ekf_fpga_slam.protocol import Branch, Drop, Operation, Read, Reply, Request, Status
from ekf_fpga_slam.softcore.association import (
    Association,
    associate,
    associate_predicted,
    chi2_gate,
    innovation_covariances,
    predict_measurements,
)
from ekf_fpga_slam.softcore.config import SoftCoreConfig
from ekf_fpga_slam.softcore.core import SoftCore
from ekf_fpga_slam.softcore.records import Estimate, FrameStats, Totals

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

#: hypotheses agree (and are merged) when their positions and landmark means differ by at
#: most this [m] ...
MERGE_POS_M = 0.05
#: ... and their headings by at most this [rad]
MERGE_YAW_RAD = 0.01
#: the format tag of :meth:`HypothesisManager.snapshot`
_SNAPSHOT_FORMAT = 'ekf_fpga_slam hypotheses snapshot 1'


class Backend(Protocol):
    """What the hypotheses' accelerator must offer: hypothesis slots, answering requests."""

    @property
    def max_hypotheses(self) -> int:
        """Its hypothesis slots."""

    def handle(self, request: Request) -> Reply:
        """Answer one request (addressed to ``request.hypothesis``)."""


@dataclass(frozen=True)
class MultiConfig:
    """The multi-hypothesis settings.

    :ivar max_hypotheses: hypotheses kept at most, ≥ 1 (1: single hypothesis)
    :ivar ratio: a frame branches when a second option's likelihood is within this factor of
        the chosen one's, > 1
    :ivar prune: a hypothesis less likely than this × the best one is dropped, in (0, 1)
    """

    max_hypotheses: int = 4
    ratio: float = P.mh_ratio.default
    prune: float = P.mh_prune.default

    def __post_init__(self) -> None:
        """Validate.

        :raises ConfigError: naming the first field out of range
        """
        if isinstance(self.max_hypotheses, bool) or not isinstance(self.max_hypotheses, int) \
                or self.max_hypotheses < 1:
            raise ConfigError(f'max_hypotheses must be an integer >= 1, not '
                              f'{self.max_hypotheses!r}')
        if not (isinstance(self.ratio, int | float) and math.isfinite(self.ratio)
                and self.ratio > 1.0):
            raise ConfigError(f'ratio must be a finite number > 1, not {self.ratio!r}')
        if not (isinstance(self.prune, int | float) and 0.0 < self.prune < 1.0):
            raise ConfigError(f'prune must be in (0, 1), not {self.prune!r}')


@dataclass
class MultiStats:
    """What the manager did, for diagnostics.

    :ivar frames: frames processed
    :ivar ambiguous: frames in which some hypothesis had an ambiguous detection
    :ivar branches: hypotheses created by branching
    :ivar prunes: hypotheses dropped below ``prune`` × the best likelihood
    :ivar merges: hypotheses dropped as agreeing with a more likely one
    :ivar capped: hypotheses dropped beyond ``max_hypotheses`` (or not created for it)
    :ivar max_alive: most hypotheses alive after a frame
    :ivar switches: frames after which a different hypothesis became the best
    :ivar copies: Branch operations sent (store copies)
    :ivar drops: Drop operations sent (slots freed)
    :ivar collapses: times the manager fell back to its best hypothesis alone (an
        accelerator restart or reset, a re-synchronisation, a filter restart)
    :ivar bookkeeping_s: host time spent deciding, settling and copying soft-cores [s]
    """

    frames: int = 0
    ambiguous: int = 0
    branches: int = 0
    prunes: int = 0
    merges: int = 0
    capped: int = 0
    max_alive: int = 1
    switches: int = 0
    copies: int = 0
    drops: int = 0
    collapses: int = 0
    bookkeeping_s: float = 0.0


@dataclass(frozen=True)
class _Alternative:
    assoc: Association
    ll: float          # the frame's log-likelihood with this assignment


@dataclass
class Hypothesis:
    """One hypothesis: a soft-core, its accelerator slot and its score.

    :ivar core: the soft-core
    :ivar slot: its hypothesis slot on the accelerator
    :ivar score: accumulated log-likelihood (relative: the best is 0 after each frame)
    :ivar uid: a number unique within the manager
    :ivar parent: the uid of the hypothesis it branched from (−1: the first)
    """

    core: SoftCore
    slot: int = 0
    score: float = 0.0
    uid: int = 0
    parent: int = -1
    _frame_ll: float = 0.0
    _alternatives: list[_Alternative] = field(default_factory=list)
    #: its soft-core as the frame found it (``SoftCore.copy``), the children's start
    _before: SoftCore | None = None
    #: waiting at its frame's association for the branching decision
    _paused: bool = False
    #: the frame's requests (with their replies) sent before its association
    _prefix: list[tuple[Request, Reply]] = field(default_factory=list)
    _recording: bool = False
    #: a child's requests still answered from its parent's prefix
    _replay: deque[tuple[Request, Reply]] = field(default_factory=deque)
    #: its soft-core's next_request returned None and no input or reply reached it since
    #: (it has nothing to send: not asked again)
    _idle: bool = False


def _logdet_2pi(S: Array) -> Array:
    a, b, c = S[:, 0, 0], S[:, 0, 1], S[:, 1, 1]
    det = np.maximum(a * c - b * b, 1e-300)
    return np.asarray(np.log(det) + 2.0 * math.log(2.0 * math.pi), dtype=np.float64)


def frame_terms(d2: Array, S: Array, gate: float) -> tuple[Array, Array]:
    """Return the log-likelihood of every pairing and of leaving each detection unpaired.

    :param d2: squared distances (k, m) (inf: not a candidate)
    :param S: the candidates' innovation covariances (m, 2, 2)
    :param gate: the χ² gate
    :return: L (k, m) = −½ d² − ½ log det(2π S_a) (−inf where d² is inf), and the unpaired
        term (k,) = −½ gate − ½ log det(2π S*) with S* its nearest candidate's covariance
    """
    ld = _logdet_2pi(S) if S.shape[0] else np.zeros(0)
    L = -0.5 * d2 - 0.5 * ld[None, :]
    k, m = d2.shape
    if m == 0:
        return L, np.full(k, -0.5 * gate)
    near = np.argmin(d2, axis=1)
    return np.asarray(L, dtype=np.float64), np.asarray(-0.5 * gate - 0.5 * ld[near],
                                                       dtype=np.float64)


def frame_ll(assignment: IntArray, L: Array, unpaired: Array) -> float:
    """Return a frame's log-likelihood under one assignment (see :func:`frame_terms`).

    :param assignment: candidate per detection, −1 unpaired (k,)
    :param L: pairing terms (k, m)
    :param unpaired: unpaired terms (k,)
    :return: the sum over the detections
    """
    paired = assignment >= 0
    rows = np.flatnonzero(paired)
    return float(L[rows, assignment[paired]].sum() + unpaired[~paired].sum())


def alternatives(base: Association, d2: Array, L: Array, unpaired: Array, gate: float,
                 usable: BoolArray | None, ratio: float, limit: int,
                 base_ll: float | None = None) -> list[_Alternative]:
    """Return the assignments within ``ratio`` of ``base`` that differ from it, most likely first.

    Per detection, its second option: another gated usable candidate not taken by another
    detection, a new landmark instead of its pairing, or the best free candidate when it is
    unpaired (of equally likely options the highest candidate index, a new landmark last).
    Each ambiguous detection's second option alone, and (with two or more) all of them
    together, are offered; the joint one counts as within ``ratio`` when its log-ratio per
    changed detection is. A detection made new gets ``min_d2`` inf (the soft-core then starts
    a landmark from it).

    :param base: the chosen association
    :param d2: squared distances (k, m)
    :param L: pairing terms (k, m) (:func:`frame_terms`)
    :param unpaired: unpaired terms (k,)
    :param gate: the χ² gate
    :param usable: candidates that may be assigned (m,)
    :param ratio: likelihood ratio of an ambiguity, > 1
    :param limit: alternatives returned at most
    :param base_ll: ``frame_ll(base.assignment, L, unpaired)`` when known
    :return: the alternatives
    """
    k, m = d2.shape
    if limit < 1 or k == 0:
        return []
    a0 = base.assignment
    rows = np.arange(k)
    free = d2 <= gate                     # gated usable candidates no detection took
    if usable is not None:
        free &= usable[None, :]
    free[:, a0[a0 >= 0]] = False
    has: list[bool] = np.any(free, axis=1).tolist()
    top_ll: list[float] = []
    top_c: list[int] = []
    here_pair: list[float] = []
    if m:                                 # (none: every detection unpaired, without options)
        Lf = np.where(free, L, -np.inf)
        top = m - 1 - np.argmax(Lf[:, ::-1], axis=1)  # the last of equal maxima
        top_ll, top_c = Lf[rows, top].tolist(), top.tolist()
        here_pair = L[rows, np.maximum(a0, 0)].tolist()
    un: list[float] = unpaired.tolist()
    log_r = math.log(ratio)
    changes: list[tuple[int, int, float]] = []   # (detection, its new candidate or −1, Δll)
    for j, cur in enumerate(a0.tolist()):
        opts: list[tuple[float, int]] = []
        if cur >= 0:
            here = here_pair[j]
            opts.append((un[j], -1))
        else:
            here = un[j]
        if has[j]:
            opts.append((top_ll[j], top_c[j]))
        if not opts:
            continue
        best_ll, best_a = max(opts)
        if here - best_ll < log_r:
            changes.append((j, best_a, here - best_ll))
    if not changes:
        return []
    if base_ll is None:
        base_ll = frame_ll(a0, L, unpaired)
    sets = [[c] for c in changes]
    if len(changes) > 1:
        sets.append(changes)
    out: list[_Alternative] = []
    for group in sets:
        a = a0.copy()
        new = np.zeros(k, dtype=np.bool_)
        for j, c, _ in group:
            a[j] = c
            new[j] = c < 0
        used = [c for c in a.tolist() if c >= 0]
        if len(used) != len(set(used)):
            continue        # two detections on one landmark
        paired = a >= 0
        ll = frame_ll(a, L, unpaired)
        if (base_ll - ll) / len(group) >= log_r:
            continue
        chosen = np.where(paired, d2[rows, np.maximum(a, 0)], np.inf)
        min_d2 = np.where(new, np.inf, base.min_d2)
        out.append(_Alternative(Association(a, chosen, min_d2, float(chosen[paired].sum())),
                                ll))
    out.sort(key=lambda x: -x.ll)
    return out[:limit]


AssociateFn = Callable[..., tuple[Association, Array, bool]]


class HypothesisManager:
    """k hypotheses on one accelerator's k slots, driven as one soft-core (module docstring).

    The first hypothesis' soft-core is made here from ``softcore`` with a one-operation
    replay log: soft-cores are copied every frame that may branch, and the manager does not
    re-send from soft-core logs (a restarted accelerator collapses it, see
    :meth:`on_reply`). In process (``accelerator`` given) its start-up request (the Reset of
    slot 0) is answered here, so a driver counts every request but that one; over a link
    (``accelerator`` None) it is the first request :meth:`next_request` returns.

    :param softcore: the soft-core configuration
    :param accelerator: the accelerator, at its reset state, with at least
        ``config.max_hypotheses`` hypothesis slots; None: over a link (the accelerator's
        refusal of a slot out of range is a :class:`ConfigError` of :meth:`on_reply`)
    :param config: the multi-hypothesis settings
    :param epoch: the soft-cores' epoch, and the manager's towards the accelerator (default:
        from the clock)
    :param select_best: end every input with the best hypothesis' slot the accelerator's
        active one (a Read addressed to it when the last request addressed another), so the
        accelerator's map (``slam/landmarks``, ``save_map``) is the best hypothesis'
    :raises ConfigError: if config is not a :class:`MultiConfig`, or the accelerator has
        fewer slots
    """

    def __init__(self, softcore: SoftCoreConfig, accelerator: Backend | None,
                 config: MultiConfig, epoch: int | None = None,
                 select_best: bool = False) -> None:
        """Start with one hypothesis, in slot 0."""
        if not isinstance(config, MultiConfig):
            raise ConfigError(f'config must be a MultiConfig, not {config!r}')
        if accelerator is not None:
            slots = int(getattr(accelerator, 'max_hypotheses', 1))
            if slots < config.max_hypotheses:
                raise ConfigError(f'the accelerator must have >= {config.max_hypotheses} '
                                  f'hypothesis slots (max_hypotheses), not {slots}')
        sc = replace(softcore, replay_log_limit=1)
        core = SoftCore(sc, epoch)
        #: requests kept for re-sending while the accelerator reports no checkpoint
        self.log_limit = softcore.replay_log_limit
        self._log: deque[tuple[Request, Status]] = deque()
        #: seqs <= this cannot be re-sent (forgotten beyond the limit); 1 when the epoch
        #: does not start with a Reset (its first requests read a state no log rebuilds)
        self._log_floor = 1 if softcore.start == 'resume' else 0
        self._checkpointed = False
        self.accelerator = accelerator
        self.config = config
        #: the soft-cores' configuration (``SoftCore.config`` of each hypothesis)
        self.softcore_config = sc
        self.select_best = bool(select_best)
        self.stats = MultiStats()
        #: requests sent to the accelerator (``totals.requests``)
        self.requests_sent = 0
        self._epoch = core.epoch
        self._seq = 0
        self._gate = chi2_gate(core.config.gate_confidence, 2)
        self._next_uid = 1
        first = Hypothesis(core)
        self.hypotheses: list[Hypothesis] = [first]
        self._best_uid = first.uid
        self._init_link()
        if accelerator is not None:
            while (req := self.next_request()) is not None:   # the start-up Reset: a
                self.on_reply(accelerator.handle(req))       # soft-core is copied only idle
        first.core.association_hook = self._scoring_hook(first)

    def _init_link(self) -> None:
        """Set the state that is not in a snapshot: nothing queued, in flight or in progress."""
        #: inputs processed (or dropped), as ``SoftCore.processed``
        self.processed = getattr(self, 'processed', 0)
        #: what the last reply was, as ``SoftCore.last_reply_kind`` ('collapse': the manager
        #: fell back to its best hypothesis, :attr:`last_collapse` says why)
        self.last_reply_kind = ''
        #: why the manager last collapsed to its best hypothesis ('' : never)
        self.last_collapse = ''
        #: called each time an input is fully processed, between two inputs
        self.on_input_done: Callable[[], None] | None = None
        #: validates inputs as a soft-core does before they are queued (never driven)
        self._probe = SoftCore(self.softcore_config, 0)
        #: inputs queued, not yet started: ('odom'|'frame'|'flush'|'restart', args)
        self._inputs: deque[tuple[str, tuple[Any, ...]]] = deque()
        self._current: tuple[str, tuple[Any, ...]] | None = None
        self._out: list[Estimate] = []
        #: the manager's own operations (Branch, Drop, Read) to send, with the slot addressed
        self._own: deque[tuple[Operation, int]] = deque()
        #: the request in flight as sent, and whose it is (None: the manager's) with the
        #: soft-core's own request
        self._wire: Request | None = None
        self._sender: tuple[Hypothesis, Request] | None = None
        self._frame: tuple[int, Array, IntArray | None] | None = None
        #: the stamp of the last input: the manager's own requests belong to it (the
        #: accelerator's per-input accounting groups by stamp)
        self._stamp_ns = getattr(self, '_stamp_ns', 0)
        self._may_branch = False
        self._last_slot = 0
        self._generation: int | None = getattr(self, '_generation', None)
        self._accel_epoch: int | None = getattr(self, '_accel_epoch', None)
        #: the slots the accelerator confirmed live (slot 0 always)
        self._live: set[int] = getattr(self, '_live', {0})
        #: logged requests to re-send after an accelerator restart (their logged status,
        #: None: the request that was in flight, with its sender)
        self._replay: deque[tuple[Request, Status | None,
                                  tuple[Hypothesis, Request] | None]] = deque()
        self._wire_replay: Status | None = None

    # -- scoring ----------------------------------------------------------------------
    def _scoring_hook(self, h: Hypothesis) -> AssociateFn:
        cfg = self.config

        def hook(z: Array, mu_v: Array, Sigma_vv: Array, mu_f: Array, Sigma_vf: Array,
                 Sigma_ff: Array, R: Array, sensor: SensorPose,
                 usable: BoolArray | None = None, **kw: Any
                 ) -> tuple[Association, Array, bool]:
            if cfg.max_hypotheses == 1:    # one hypothesis: its score decides nothing
                return associate(z, mu_v, Sigma_vv, mu_f, Sigma_vf, Sigma_ff, R, sensor,
                                 usable, **kw)
            pred = predict_measurements(mu_v, mu_f, sensor)      # associate's own terms,
            S = innovation_covariances(pred, Sigma_vv, Sigma_vf, Sigma_ff, R)  # kept here
            assoc, d2, jc = associate_predicted(z, pred, S, Sigma_vv, Sigma_vf, Sigma_ff, R,
                                                usable, **kw)
            L, unpaired = frame_terms(d2, S, self._gate)
            h._frame_ll = frame_ll(assoc.assignment, L, unpaired)
            h._alternatives = alternatives(assoc, d2, L, unpaired, self._gate, usable,
                                           cfg.ratio, cfg.max_hypotheses - 1, h._frame_ll)
            if self._may_branch and h._recording:
                h._recording = False
                h._paused = True        # until every hypothesis' frame likelihood is known
            return assoc, d2, jc
        return hook

    @staticmethod
    def _forced_hook(alt: _Alternative) -> AssociateFn:
        def hook(z: Array, mu_v: Array, Sigma_vv: Array, mu_f: Array, Sigma_vf: Array,
                 Sigma_ff: Array, R: Array, sensor: SensorPose,
                 usable: BoolArray | None = None, **kw: Any
                 ) -> tuple[Association, Array, bool]:
            _, d2, jc = associate(z, mu_v, Sigma_vv, mu_f, Sigma_vf, Sigma_ff, R, sensor,
                                  usable, **kw)
            return alt.assoc, d2, jc
        return hook

    # -- the driver interface ---------------------------------------------------------
    @property
    def best(self) -> Hypothesis:
        """The most likely hypothesis (its pose and map are the published ones)."""
        return max(self.hypotheses, key=_SCORE)

    @property
    def totals(self) -> Totals:
        """The best hypothesis' soft-core counters, ``requests`` the manager's (all sent)."""
        t = self.best.core.totals
        t.requests = self.requests_sent
        return t

    @property
    def epoch(self) -> int:
        """The manager's session id towards the accelerator (:meth:`resync` starts another)."""
        return self._epoch

    @property
    def outstanding(self) -> Request | None:
        """The request awaiting its reply (to re-send after a timeout), or None."""
        return self._wire

    @property
    def queued(self) -> int:
        """Inputs queued and not yet fully processed (including the one in progress)."""
        n = sum(1 for kind, _ in self._inputs if kind in ('odom', 'frame'))
        cur = self._current
        return n + (1 if cur is not None and cur[0] in ('odom', 'frame') else 0)

    @property
    def idle(self) -> bool:
        """Whether every queued input is processed and nothing awaits a reply."""
        return (self._current is None and not self._inputs and self._wire is None
                and not self._own and not self._replay)

    @property
    def between_inputs(self) -> bool:
        """Whether no input is in progress and nothing is in flight (:meth:`snapshot` may run)."""
        return (self._current is None and self._wire is None and not self._own
                and not self._replay
                and all(h.core.between_inputs for h in self.hypotheses))

    @property
    def motion_pending(self) -> bool:
        """Whether composed odometry awaits its Predict (``SoftCore.flush``)."""
        return any(h.core.motion_pending for h in self.hypotheses)

    @property
    def restarts(self) -> int:
        """Filter restarts done (``SoftCore.restarts``)."""
        return self.best.core.restarts

    @property
    def n_features(self) -> int:
        """The best hypothesis' landmark count."""
        return self.best.core.n_features

    @property
    def last_stats(self) -> FrameStats | None:
        """The best hypothesis' last frame's statistics."""
        return self.best.core.last_stats

    @property
    def accel_epoch(self) -> int | None:
        """The accelerator epoch of the last reply consumed (None before the first)."""
        return self._accel_epoch

    @property
    def log_length(self) -> int:
        """Requests kept for re-sending (not yet covered by a confirmed checkpoint)."""
        return len(self._log)

    @property
    def replaying(self) -> int:
        """Requests still to re-send after an accelerator restart."""
        return len(self._replay)

    @property
    def desynchronised(self) -> str:
        """Why a soft-core stopped sending until :meth:`resync` ('' when none did)."""
        return next((h.core.desynchronised for h in self.hypotheses
                     if h.core.desynchronised), '')

    def on_odom(self, stamp_ns: int, v: float, omega: float) -> None:
        """Queue an odometry sample for every hypothesis (``SoftCore.on_odom``).

        :raises StampOrderError: if the stamp goes back in time (nothing is queued)
        :raises ModelError: if v or ω is not finite
        """
        self._probe.on_odom(stamp_ns, v, omega)
        self._probe.drop_oldest()
        self._inputs.append(('odom', (int(stamp_ns), float(v), float(omega))))

    def on_frame(self, stamp_ns: int, xyz: npt.ArrayLike, ids: npt.ArrayLike | None = None
                 ) -> None:
        """Queue a frame for every hypothesis (``SoftCore.on_frame``).

        :param stamp_ns: its stamp [ns]
        :param xyz: detections (k, 3)
        :param ids: their ids (k,), −1 unknown
        :raises StampOrderError: if the stamp goes back in time (nothing is queued)
        :raises StateError: on wrong shapes or ids below −1
        :raises ModelError: if a coordinate is not finite
        """
        self._probe.on_frame(stamp_ns, xyz, ids)
        self._probe.drop_oldest()
        xyz_a = np.asarray(xyz, dtype=np.float64)
        ids_a = None if ids is None else np.asarray(ids)
        self._inputs.append(('frame', (int(stamp_ns), xyz_a, ids_a)))

    def flush(self) -> None:
        """Send every hypothesis' composed odometry after the queued inputs (``SoftCore.flush``)."""
        self._inputs.append(('flush', ()))

    def restart(self) -> None:
        """Restart the filter after the queued inputs (``SoftCore.restart``).

        The manager first collapses to its best hypothesis (every hypothesis would restart
        from the same initial pose), moved into slot 0.
        """
        self._probe.restart()
        self._probe.drop_oldest()
        self._inputs.append(('restart', ()))

    def drop_oldest(self) -> bool:
        """Drop the oldest queued input not yet started (``SoftCore.drop_oldest``).

        :return: whether an input was dropped
        """
        for k, (kind, _) in enumerate(self._inputs):
            if kind in ('odom', 'frame'):
                del self._inputs[k]
                self.processed += 1
                self.best.core.totals.dropped_inputs += 1
                return True
        return False

    def _start(self, kind: str, args: tuple[Any, ...]) -> None:
        """Hand one queued input to every hypothesis (a frame: copied first if it may branch)."""
        self._current = (kind, args)
        if kind == 'odom':
            self._stamp_ns = args[0]
            for h in self.hypotheses:
                h._idle = False
                h.core.on_odom(*args)
        elif kind == 'frame':
            self._start_frame(*args)
        elif kind == 'flush':
            for h in self.hypotheses:
                h._idle = False
                h.core.flush()
        else:
            self._collapse('the filter restarts (a clock jump back)', live=True)
            self.hypotheses[0]._idle = False
            self.hypotheses[0].core.restart()

    def _start_frame(self, stamp_ns: int, xyz_a: Array, ids_a: IntArray | None) -> None:
        self._stamp_ns = int(stamp_ns)
        self._may_branch = self.config.max_hypotheses > 1 and (
            ids_a is None or bool(np.any(ids_a < 0)))
        t0 = time.perf_counter()
        for h in self.hypotheses:
            h._frame_ll = 0.0
            h._alternatives = []
            h._prefix = []
            h._recording = self._may_branch
            if self._may_branch:
                h._before = h.core.copy()
            h._idle = False
            h.core.on_frame(stamp_ns, xyz_a, ids_a)
        self.stats.bookkeeping_s += time.perf_counter() - t0
        self._frame = (stamp_ns, xyz_a, ids_a)

    def _finish_input(self) -> None:
        """End the input in progress: keep the best hypothesis' estimates of it."""
        assert self._current is not None
        best = self.best
        for h in self.hypotheses:
            got = h.core.take_estimates()
            if h is best:
                self._out.extend(got)
        counts = self._current[0] in ('odom', 'frame')
        self._current = None
        if counts:
            self.processed += 1
            if self.on_input_done is not None:
                self.on_input_done()

    def next_request(self) -> Request | None:
        """Return the next request to send to the accelerator (then :meth:`on_reply`).

        The manager's own Branch, Drop and Read requests come first, then the hypotheses',
        each renumbered in the manager's sequence and addressed to its slot. A child's
        requests of its frame before its association are answered here with its parent's
        replies (its slot already holds their outcome) and never sent. A frame is decided
        (when every hypothesis reached its association) and settled (merged, slots freed)
        before the next queued input starts; None is returned when every input is done.

        :return: the request, or None while one is in flight or when idle
        :raises StateError: if a child's request differs from its parent's
        """
        if self._wire is not None:
            return None
        if self._replay:
            logged, status, sender = self._replay.popleft()
            self._seq += 1
            self.requests_sent += 1
            self._sender, self._wire_replay = sender, status
            self._wire = _renumbered(logged, seq=self._seq)
            self._last_slot = logged.hypothesis
            if status is not None:
                self.best.core.totals.replayed_ops += 1
            return self._wire
        while True:
            if self._own:
                op, slot = self._own.popleft()
                self._seq += 1
                self.requests_sent += 1
                self._sender = None
                self._wire = Request(self._seq, self._epoch, op, stamp_ns=self._stamp_ns,
                                     hypothesis=slot)
                self._last_slot = slot
                return self._wire
            sent = False
            for h in self.hypotheses:
                if h._paused or h._idle:
                    continue
                req = h.core.next_request()
                if req is None:
                    h._idle = True
                    continue
                if h._replay:
                    self._answer_locally(h, req)
                    sent = True
                    break
                self._seq += 1
                self.requests_sent += 1
                self._sender = (h, req)
                self._wire = _renumbered(req, seq=self._seq, epoch=self._epoch,
                                         hypothesis=h.slot)
                self._last_slot = h.slot
                return self._wire
            if sent:
                continue
            if any(h._paused for h in self.hypotheses):
                self._timed(self._decide)
                continue
            if self._frame is not None:
                self._timed(self._settle)
                continue
            if self._current is not None:
                best = self.best.slot
                if self.select_best and self._last_slot != best:
                    self._own.append((Read(), best))
                    continue
                self._finish_input()
                continue
            if self._inputs:
                self._start(*self._inputs.popleft())
                continue
            return None

    def _timed(self, step: Callable[[], object]) -> None:
        t0 = time.perf_counter()
        step()
        self.stats.bookkeeping_s += time.perf_counter() - t0

    @staticmethod
    def _answer_locally(h: Hypothesis, request: Request) -> None:
        """Answer a child's request with its parent's reply to the same request."""
        old, reply = h._replay.popleft()
        if old.seq != request.seq or type(old.op) is not type(request.op) \
                or old.read != request.read:
            raise StateError(f"a branched soft-core must repeat its parent's request "
                             f'{old.seq} ({type(old.op).__name__}), not {request.seq} '
                             f'({type(request.op).__name__})')
        h._idle = False
        h.core.on_reply(_renumbered(reply, cycles=0, emulated_s=0.0))

    def handle(self, request: Request) -> Reply:
        """Send a request to the accelerator (what an in-process driver calls).

        :param request: the last request :meth:`next_request` returned
        :return: the accelerator's reply
        :raises StateError: over a link (no accelerator in process)
        """
        if self.accelerator is None:
            raise StateError('handle needs the accelerator in process, not None (over a '
                             'link the node sends the requests)')
        return self.accelerator.handle(request)

    def run_with(self, handle: Callable[[Request], Reply]) -> None:
        """Drain every queued input through ``handle`` (``SoftCore.run_with``).

        :param handle: sends a request and returns its reply
        """
        while (req := self.next_request()) is not None:
            self.on_reply(handle(req))

    def on_reply(self, reply: Reply) -> bool:
        """Consume the accelerator's reply to the request in flight.

        A hypothesis' reply is renumbered back and given to its soft-core
        (``SoftCore.on_reply``); a reply to another request (another seq or epoch) is
        ignored. OUT_OF_ORDER (a restarted accelerator: its other slots are lost) and a new
        ``map_generation`` (its reset service) collapse the manager to its best hypothesis
        in slot 0, re-synchronised from the accelerator's state (:attr:`last_reply_kind`
        'collapse', :attr:`last_collapse` says why).

        :param reply: the reply
        :return: True when consumed, False when ignored
        :raises ConfigError: if the accelerator refused one of the manager's own operations
            (it has fewer hypothesis slots than ``max_hypotheses``)
        :raises ProtocolError: if the soft-core refused the reply (the request stays in
            flight, to re-send)
        :raises DesyncError: if the soft-core stopped sending (then :meth:`resync`)
        """
        wire = self._wire
        if wire is None or reply.seq != wire.seq or reply.epoch != wire.epoch:
            self.last_reply_kind = 'ignored'
            return False
        self._accel_epoch = reply.accel_epoch
        if reply.status == Status.OUT_OF_ORDER:
            self._wire = None
            self._recover(wire, reply)
            return True
        if reply.checkpoint_seq > 0:
            self._checkpointed = True
            self._trim(reply.checkpoint_seq)     # (logged seqs are >= 1)
        if self._generation is not None and reply.map_generation != self._generation:
            self._wire = None
            self._generation = reply.map_generation
            self._log.clear()               # nothing before the reset can be re-sent
            self._log_floor = self._seq
            self._collapse(f'the accelerator map was reset (map_generation '
                           f'{reply.map_generation})', live=False)
            self._resync_best(new_epoch=False)
            return True
        self._generation = reply.map_generation
        if self._wire_replay is not None:           # a logged request, re-sent
            if reply.status == Status.DUPLICATE:
                raise ProtocolError(f'reply to re-sent request {wire.seq} must carry its '
                                    f'outcome, not DUPLICATE: {reply.error}')
            if reply.status != self._wire_replay:
                self.best.core.totals.replay_mismatches += 1
            self._wire_replay = None
            self._wire = None
            self._log_append(wire, reply.status)
            self.last_reply_kind = 'replay'
            return True
        if self._sender is None:
            if reply.status == Status.DUPLICATE:
                raise ProtocolError(f'reply to request {wire.seq} must carry its outcome, '
                                    f'not DUPLICATE: {reply.error}')   # stays in flight
            if not reply.ok:
                self._wire = None
                raise ConfigError(
                    f'the accelerator must apply {wire.op!r} (hypothesis {wire.hypothesis}): '
                    f'it must hold max_hypotheses >= {self.config.max_hypotheses} hypothesis '
                    f'slots, not answer {reply.status.name}: {reply.error}')
            if isinstance(wire.op, Branch):
                self._live.add(wire.op.dst)
            elif isinstance(wire.op, Drop):
                self._live.discard(wire.op.slot)
            self._wire = None
            if not isinstance(wire.op, Read):
                self._log_append(wire, reply.status)
            self.last_reply_kind = 'task'
            return True
        h, req = self._sender
        out = _renumbered(reply, seq=req.seq, epoch=req.epoch, last_applied=req.seq,
                          checkpoint_seq=0, hypothesis=0)
        h._idle = False
        try:
            consumed = h.core.on_reply(out)
        except DesyncError:
            self._wire = None
            raise
        except ProtocolError:
            raise           # the request stays in flight: a right answer may follow
        self._wire = None
        if consumed:
            self._log_append(wire, reply.status)
        if h._recording:
            h._prefix.append((req, out))
        self.last_reply_kind = h.core.last_reply_kind
        return consumed

    # -- the log and an accelerator restart ----------------------------------------------
    def _log_append(self, req: Request, status: Status) -> None:
        self._log.append((req, status))
        if self._checkpointed:
            return      # trimmed only by checkpoint_seq: the log reaches back to it
        while len(self._log) > self.log_limit:
            self._log_floor = self._log.popleft()[0].seq
            self.best.core.totals.log_forgotten += 1

    def _trim(self, checkpoint_seq: int) -> None:
        log = self._log
        while log and log[0][0].seq <= checkpoint_seq:
            log.popleft()

    def _recover(self, wire: Request, reply: Reply) -> None:
        """Rebuild what a restarted accelerator lost from the log, else collapse.

        The accelerator holds slot 0 as of ``reply.last_applied``, every other slot free.
        The logged requests after it are followed slot by slot: those addressed to a slot
        whose state is known (slot 0, or one branched from a known one) are re-sent in
        order, a Branch from an unknown slot makes its destination unknown. The hypotheses
        whose slot ends known are kept (the request in flight is re-sent after the log's
        when its hypothesis is one), the others dropped; when slot 0's is dropped the most
        likely survivor is copied into it. With no survivor, or a log that does not reach
        back to ``last_applied``, the manager collapses (:meth:`_collapse`) and
        re-synchronises its best hypothesis from slot 0.
        """
        last = reply.last_applied
        log = self._log
        first = log[0][0].seq if log else None
        why = (f'the accelerator (epoch {reply.accel_epoch}) restarted with seq {last} '
               f'applied; its checkpoints hold slot 0 only')
        own = list(self._own)
        if self._sender is None and self._wire_replay is None:
            own.insert(0, (wire.op, wire.hypothesis))
        if self._replay or self._wire_replay is not None or last < self._log_floor \
                or last > self._seq or (first is not None and last + 1 < first):
            return self._restart_collapse(why + ' and the log cannot rebuild its slots')
        known = {0}
        plan: list[tuple[Request, Status | None, tuple[Hypothesis, Request] | None]] = []

        def follow(op: Operation, slot: int) -> bool:
            if isinstance(op, Branch):
                if op.src in known:
                    known.add(op.dst)
                    return True
                known.discard(op.dst)
                return False
            if isinstance(op, Drop):
                if op.slot in known:
                    known.discard(op.slot)
                    return True
                return False
            return slot in known

        for req, status in log:
            if req.seq > last and follow(req.op, req.hypothesis):
                plan.append((req, status, None))
        if self._sender is not None and self._wire_replay is None:
            if follow(wire.op, wire.hypothesis):
                plan.append((wire, None, self._sender))
        kept_own = [(op, slot) for op, slot in own if follow(op, slot)]
        n = len(self.hypotheses)
        survivors = [h for h in self.hypotheses if h.slot in known]
        if not survivors:
            return self._restart_collapse(why + '; no hypothesis descends from its slot 0')
        self.hypotheses = survivors
        self._own = deque(kept_own)
        self._replay = deque(plan)      # logged again as they are answered, renumbered
        self._log = deque(e for e in log if e[0].seq <= last)
        self._sender, self._wire_replay = None, None
        self._seq = last
        self._live = known | {0}
        self.last_reply_kind = 'recovery'
        self.last_collapse = (f'{why}: re-sending {len(plan)} logged requests, '
                              f'{len(survivors)} of {n} hypothes{"is" if n == 1 else "es"} '
                              f'rebuilt')
        if all(h.slot != 0 for h in survivors):
            best = max(survivors, key=lambda h: h.score + h._frame_ll)
            self._release([0], survivors)
            self.last_collapse += f', the best one (uid {best.uid}) copied into slot 0'
        if len(survivors) < n:
            self.stats.collapses += 1
        return None

    def _restart_collapse(self, why: str) -> None:
        self._replay.clear()
        self._wire_replay = None
        self._collapse(why, live=False)
        self._resync_best()

    def take_estimates(self) -> list[Estimate]:
        """Return the best hypothesis' estimates of the inputs settled since the last call.

        :return: the estimates (the others' are dropped)
        """
        out, self._out = self._out, []
        return out

    def values(self) -> dict[str, str]:
        """Return the counters and scores as diagnostic key-values."""
        st = self.stats
        ranked = sorted(self.hypotheses, key=lambda h: -h.score)
        return {'hypotheses': str(len(self.hypotheses)),
                'scores': ' '.join(f'{h.score:.2f}' for h in ranked),
                'slots': ' '.join(str(h.slot) for h in ranked),
                'frames': str(st.frames), 'ambiguous_frames': str(st.ambiguous),
                'branches': str(st.branches), 'prunes': str(st.prunes),
                'merges': str(st.merges), 'capped': str(st.capped),
                'max_alive': str(st.max_alive), 'best_switches': str(st.switches),
                'store_copies': str(st.copies), 'slots_freed': str(st.drops),
                'collapses': str(st.collapses), 'bookkeeping_s': f'{st.bookkeeping_s:.6f}'}

    # -- falling back to one hypothesis ---------------------------------------------------
    def _collapse(self, why: str, live: bool) -> None:
        """Keep the best hypothesis alone, in slot 0; drop the frame in progress.

        :param why: what happened (in :attr:`last_collapse`)
        :param live: whether the other slots are still live on the accelerator (then the
            best one is copied into slot 0 and the others dropped), else they are lost
        """
        cands = [h for h in self.hypotheses if not live or h.slot in self._live]
        best = max(cands or self.hypotheses, key=lambda h: h.score)
        n = len(self.hypotheses)
        self._own.clear()
        self._replay.clear()
        self._sender, self._wire_replay = None, None
        if self._frame is not None or (self._current is not None and
                                       self._current[0] in ('odom', 'frame')):
            self.processed += 1               # the input in progress is abandoned
        self._current = None
        self._frame = None
        for h in self.hypotheses:
            h._paused = h._recording = False
            h._alternatives, h._prefix, h._before = [], [], None
            h._replay.clear()
            h._frame_ll = 0.0
            h.core.take_estimates()
        if live:
            self._release(sorted(s for s in self._live if s != best.slot), [best])
        else:
            self._live = {0}
            best.slot = 0
        best.score = 0.0
        best.core.association_hook = self._scoring_hook(best)
        self.hypotheses = [best]
        self._best_uid = best.uid
        self.stats.collapses += 1
        self.last_reply_kind = 'collapse'
        self.last_collapse = (f'{why}: {n} hypothes{"is" if n == 1 else "es"} collapsed to '
                              f'the best one (uid {best.uid}) in slot 0')

    def _resync_best(self, new_epoch: bool = True) -> None:
        """Re-synchronise the one hypothesis from the accelerator's slot 0."""
        if new_epoch:
            self._new_epoch()
        self.hypotheses[0]._idle = False
        self.hypotheses[0].core.resync()
        self.last_collapse += (', re-synchronised from the accelerator\'s state (the inputs '
                               'since its state are not in the estimate)')

    def _new_epoch(self, epoch: int | None = None) -> int:
        if epoch is None:
            epoch = (time.time_ns() // 1_000_000) % (2 ** 31)
            if epoch == self._epoch:
                epoch = (epoch + 1) % (2 ** 31)
        if isinstance(epoch, bool) or not isinstance(epoch, int) or epoch < 0 \
                or epoch == self._epoch:
            raise ConfigError(f'epoch must be an integer >= 0 other than {self._epoch}, '
                              f'not {epoch!r}')
        self._epoch, self._seq = epoch, 0
        self._generation = None
        self._log.clear()                # the new epoch starts with reads: see _log_floor
        self._log_floor, self._checkpointed = 1, False
        return epoch

    def resync(self, epoch: int | None = None) -> int:
        """Re-synchronise after a :class:`DesyncError` (``SoftCore.resync``).

        The manager collapses to its best hypothesis (copied into slot 0, the other slots
        dropped) and starts a new epoch towards the accelerator; that soft-core re-reads the
        accelerator's pose and landmarks. The input in progress is abandoned.

        :param epoch: the new epoch (default: from the clock, never the current one)
        :return: the new epoch
        :raises ConfigError: if ``epoch`` is not an integer >= 0 or is the current epoch
        """
        self._wire = None
        epoch = self._new_epoch(epoch)
        self._collapse('a reply contradicted the request in flight twice', live=True)
        self.hypotheses[0]._idle = False
        self.hypotheses[0].core.resync()
        self.last_collapse += ', re-synchronised from the accelerator\'s state'
        return epoch

    # -- crash recovery -----------------------------------------------------------------
    def snapshot(self) -> bytes:
        """Return the manager's whole state between two inputs, for :meth:`from_snapshot`.

        Every hypothesis' soft-core snapshot (``SoftCore.snapshot``) with its slot, score
        and lineage, the counters, the epoch and seq towards the accelerator and the slots
        it holds live. Restored, the manager sends the same requests with the same seqs for
        the same inputs (an accelerator that applied some answers them from its reply
        cache, and its slots are those the requests make them).

        :return: the serialised state (pickle: a private file format of this version)
        :raises StateError: if an input is in progress or a request in flight
        """
        if not self.between_inputs:
            raise StateError('snapshot must be taken between inputs, not with an input in '
                             'progress or a request in flight')
        cores = []
        for h in self.hypotheses:
            hook, h.core.association_hook = h.core.association_hook, None
            try:
                cores.append(h.core.snapshot())
            finally:
                h.core.association_hook = hook
        return pickle.dumps({
            'format': _SNAPSHOT_FORMAT, 'config': self.config, 'cores': cores,
            'hypotheses': [(h.slot, h.score, h.uid, h.parent) for h in self.hypotheses],
            'stats': self.stats, 'requests': self.requests_sent, 'epoch': self._epoch,
            'seq': self._seq, 'next_uid': self._next_uid, 'best_uid': self._best_uid,
            'processed': self.processed, 'stamp_ns': self._stamp_ns,
            'generation': self._generation, 'accel_epoch': self._accel_epoch,
            'live': sorted(self._live), 'last_slot': self._last_slot,
            'log': list(self._log), 'log_floor': self._log_floor,
            'checkpointed': self._checkpointed, 'log_limit': self.log_limit},
            protocol=pickle.HIGHEST_PROTOCOL)

    @classmethod
    def from_snapshot(cls, data: bytes, softcore: SoftCoreConfig, config: MultiConfig,
                      select_best: bool = False) -> HypothesisManager:
        """Rebuild a manager from :meth:`snapshot` (a crashed soft-core node, resumed).

        :param data: the snapshot
        :param softcore: the soft-core configuration it must have been taken with
        :param config: the multi-hypothesis settings it must have been taken with
        :param select_best: as for the constructor
        :return: the manager, between inputs, nothing queued, over a link
        :raises StateError: if ``data`` is not a manager's snapshot or was taken with
            another configuration
        """
        try:
            doc = pickle.loads(data)
        except Exception as exc:  # any unpickling failure: a torn or foreign file
            raise StateError(f'snapshot must be a multi-hypothesis snapshot, not unreadable '
                             f'({type(exc).__name__}: {exc})') from exc
        if not isinstance(doc, dict) or doc.get('format') != _SNAPSHOT_FORMAT:
            raise StateError(f'snapshot must be a multi-hypothesis snapshot '
                             f'({_SNAPSHOT_FORMAT!r}), not {type(doc).__name__} (a '
                             f'single-hypothesis session?)')
        if doc['config'] != config:
            raise StateError(f'snapshot must be taken with the same multi-hypothesis '
                             f'settings, not {doc["config"]!r} (now {config!r})')
        self = cls.__new__(cls)
        self.accelerator = None
        self.config = config
        self.softcore_config = replace(softcore, replay_log_limit=1)
        self.select_best = bool(select_best)
        self.stats = doc['stats']
        self.requests_sent = doc['requests']
        self._epoch, self._seq = doc['epoch'], doc['seq']
        self._gate = chi2_gate(self.softcore_config.gate_confidence, 2)
        self._next_uid, self._best_uid = doc['next_uid'], doc['best_uid']
        self.processed, self._stamp_ns = doc['processed'], doc['stamp_ns']
        self._generation, self._accel_epoch = doc['generation'], doc['accel_epoch']
        self._live = set(doc['live'])
        self._log = deque(doc['log'])
        self._log_floor, self._checkpointed = doc['log_floor'], doc['checkpointed']
        self.log_limit = doc['log_limit']
        self.hypotheses = []
        for blob, (slot, score, uid, parent) in zip(doc['cores'], doc['hypotheses'],
                                                     strict=True):
            h = Hypothesis(SoftCore.from_snapshot(blob, self.softcore_config), slot, score,
                           uid, parent)
            h.core.association_hook = self._scoring_hook(h)
            self.hypotheses.append(h)
        self._init_link()
        self._last_slot = doc['last_slot']      # whether the next input ends with a Read
        return self

    # -- deciding and settling a frame --------------------------------------------------
    def _decide(self) -> None:
        """Every hypothesis reached its association: choose the frame's hypotheses.

        Candidates are the hypotheses (with their own assignment) and their alternatives,
        scored by their accumulated likelihood with this frame's; those below ``prune`` × the
        best and beyond ``max_hypotheses`` are dropped. Children get their slots (their
        dropped parent's, else a free one through a Branch), dropped parents' slots are
        freed, and the kept hypotheses go on.
        """
        cfg = self.config
        parents = self.hypotheses
        for h in parents:
            h._paused = False
            h._recording = False
        offers = [(h.score + a.ll, h, a) for h in parents for a in h._alternatives]
        if not offers:
            return
        self.stats.ambiguous += 1
        cands: list[tuple[float, Hypothesis, _Alternative | None]] = [
            (h.score + h._frame_ll, h, None) for h in parents]
        cands.extend(offers)
        cands.sort(key=lambda c: -c[0])       # stable: a parent before its equal child
        floor = cands[0][0] + math.log(cfg.prune)
        kept: list[tuple[float, Hypothesis, _Alternative | None]] = []
        for c in cands:
            if c[0] < floor:
                if c[2] is None:
                    self.stats.prunes += 1
            elif len(kept) >= cfg.max_hypotheses:
                self.stats.capped += 1
            else:
                kept.append(c)
        alive = [h for _, h, a in kept if a is None]
        gone = [h for h in parents if all(h is not k for k in alive)]
        children = [(h, a) for _, h, a in kept if a is not None]
        used = {h.slot for h in parents}
        inherited: set[int] = set()
        sources = {id(h) for h, _ in children}
        reusable = sorted(set(range(cfg.max_hypotheses)) - used) + sorted(
            h.slot for h in gone if id(h) not in sources)
        reusable.sort(key=lambda s: s != 0)   # slot 0 first: it must stay live
        made: list[Hypothesis] = []
        left = {id(h): 0 for h, _ in children}      # children still to make, per parent
        for parent, _ in children:
            left[id(parent)] += 1
        for parent, alt in children:
            if any(parent is g for g in gone) and parent.slot not in inherited:
                slot = parent.slot            # the parent is dropped: its slot, no copy
                inherited.add(slot)
            else:
                slot = reusable.pop(0)
                self._own.append((Branch(parent.slot, slot), parent.slot))
                self.stats.copies += 1
            left[id(parent)] -= 1
            made.append(self._child(parent, alt, slot, last=not left[id(parent)]))
        self.stats.branches += len(made)
        hyps = alive + made
        taken = {h.slot for h in hyps}
        self._release([h.slot for h in gone if h.slot not in taken], hyps)
        self.hypotheses = hyps

    def _child(self, parent: Hypothesis, alt: _Alternative, slot: int, last: bool = False
               ) -> Hypothesis:
        """Make a child of ``parent`` with assignment ``alt`` in ``slot``, its frame queued.

        Its soft-core is a copy of the parent's before the frame (``last``: the parent's
        last child this frame takes that copy itself).
        """
        before = parent._before
        assert before is not None and self._frame is not None
        if last:
            core, parent._before = before, None
        else:
            core = before.copy()
        child = Hypothesis(core, slot, parent.score, self._next_uid, parent.uid)
        self._next_uid += 1
        child._frame_ll = alt.ll
        child._replay = deque(parent._prefix)
        core.association_hook = self._forced_hook(alt)
        core.on_frame(*self._frame)
        return child

    def _release(self, slots: list[int], kept: list[Hypothesis]) -> None:
        """Queue the Drops of ``slots``; keep slot 0 live (the best kept one moves into it)."""
        if 0 in slots:
            slots = [s for s in slots if s != 0]
            if all(h.slot != 0 for h in kept):
                best = max(kept, key=lambda h: h.score + h._frame_ll)
                self._own.append((Branch(best.slot, 0), best.slot))
                self.stats.copies += 1
                slots.append(best.slot)
                best.slot = 0
        for s in slots:
            self._own.append((Drop(s), 0))
            self.stats.drops += 1

    def _settle(self) -> bool:
        """Score the frame, merge and cap; return whether Drops were queued."""
        if self._frame is None:
            return False
        for h in self.hypotheses:
            h.score += h._frame_ll
            h._frame_ll = 0.0
            h._alternatives = []
            h._before = None
            h._prefix = []
            h._replay.clear()
            h.core.association_hook = self._scoring_hook(h)
        self._frame = None
        self.stats.frames += 1
        self._reduce()
        return bool(self._own)

    def _reduce(self) -> None:
        """Drop the unlikely, the agreeing and those beyond the cap; rescale the scores."""
        cfg = self.config
        hs = sorted(self.hypotheses, key=lambda h: -h.score)
        top = hs[0].score
        kept: list[Hypothesis] = []
        gone: list[Hypothesis] = []
        for h in hs:
            if h.score - top < math.log(cfg.prune):
                self.stats.prunes += 1
            elif any(_agree(h, k) for k in kept):
                self.stats.merges += 1
            elif len(kept) >= cfg.max_hypotheses:
                self.stats.capped += 1
            else:
                kept.append(h)
                continue
            gone.append(h)
        for h in kept:
            h.score -= top
        self._release([h.slot for h in gone], kept)
        self.hypotheses = kept
        self.stats.max_alive = max(self.stats.max_alive, len(kept))
        if kept[0].uid != self._best_uid:
            self.stats.switches += 1
            self._best_uid = kept[0].uid


_Msg = TypeVar('_Msg', Request, Reply)
#: a hypothesis' score (the key of :attr:`HypothesisManager.best`)
_SCORE = attrgetter('score')


def _renumbered(msg: _Msg, **fields: int | float) -> _Msg:
    """Return a shallow copy of a validated request or reply with other header values.

    The arrays are shared (neither is ever written after construction); the values are the
    manager's own sequence numbers and slot indices (valid by construction), so nothing is
    validated again.
    """
    out = object.__new__(type(msg))
    d = out.__dict__
    d.update(msg.__dict__)
    d.update(fields)
    return out


def _agree(a: Hypothesis, b: Hypothesis) -> bool:
    """Whether two hypotheses hold the same map and pose (within the merge tolerances)."""
    ca, cb = a.core, b.core
    if len(ca.table) != len(cb.table) or len(ca.tentative) != len(cb.tentative):
        return False
    d = ca.mu_v - cb.mu_v
    if math.hypot(float(d[0]), float(d[1])) > MERGE_POS_M or \
            abs((float(d[2]) + math.pi) % (2.0 * math.pi) - math.pi) > MERGE_YAW_RAD:
        return False
    if len(ca.table) == 0:
        return True
    return bool(np.max(np.abs(ca.table.means - cb.table.means)) <= MERGE_POS_M)
