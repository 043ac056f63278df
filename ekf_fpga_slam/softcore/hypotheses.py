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
"""
from __future__ import annotations

import math
import pickle
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any, Protocol, TypeVar

import numpy as np
import numpy.typing as npt

from ekf_fpga_slam.errors import ConfigError, StateError
from ekf_fpga_slam.models import SensorPose
from ekf_fpga_slam.protocol import Branch, Drop, Operation, Reply, Request
from ekf_fpga_slam.softcore.association import (
    Association,
    associate,
    chi2_gate,
    innovation_covariances,
    predict_measurements,
)
from ekf_fpga_slam.softcore.config import SoftCoreConfig
from ekf_fpga_slam.softcore.core import SoftCore
from ekf_fpga_slam.softcore.records import Estimate, Totals

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

#: hypotheses agree (and are merged) when their positions and landmark means differ by at
#: most this [m] ...
MERGE_POS_M = 0.05
#: ... and their headings by at most this [rad]
MERGE_YAW_RAD = 0.01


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
    ratio: float = 100.0
    prune: float = 1e-3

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
    _snapshot: bytes | None = None
    #: waiting at its frame's association for the branching decision
    _paused: bool = False
    #: the frame's requests (with their replies) sent before its association
    _prefix: list[tuple[Request, Reply]] = field(default_factory=list)
    _recording: bool = False
    #: a child's requests still answered from its parent's prefix
    _replay: deque[tuple[Request, Reply]] = field(default_factory=deque)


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
                 usable: BoolArray | None, ratio: float, limit: int) -> list[_Alternative]:
    """Return the assignments within ``ratio`` of ``base`` that differ from it, most likely first.

    Per detection, its second option: another gated usable candidate not taken by another
    detection, a new landmark instead of its pairing, or the best free candidate when it is
    unpaired. Each ambiguous detection's second option alone, and (with two or more) all of
    them together, are offered; the joint one counts as within ``ratio`` when its log-ratio per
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
    :return: the alternatives
    """
    k = d2.shape[0]
    if limit < 1 or k == 0:
        return []
    ok = d2 <= gate
    if usable is not None:
        ok &= usable[None, :]
    a0 = base.assignment
    taken = set(a0[a0 >= 0].tolist())
    log_r = math.log(ratio)
    changes: list[tuple[int, int, float]] = []   # (detection, its new candidate or −1, Δll)
    for j in range(k):
        cur = int(a0[j])
        here = float(L[j, cur]) if cur >= 0 else float(unpaired[j])
        opts: list[tuple[float, int]] = []
        if cur >= 0:
            opts.append((float(unpaired[j]), -1))
        for c in np.flatnonzero(ok[j]).tolist():
            if c != cur and c not in taken:
                opts.append((float(L[j, c]), int(c)))
        if not opts:
            continue
        best_ll, best_a = max(opts)
        if here - best_ll < log_r:
            changes.append((j, best_a, here - best_ll))
    if not changes:
        return []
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
        used = a[a >= 0]
        if used.size != np.unique(used).size:
            continue    # two detections on one landmark
        ll = frame_ll(a, L, unpaired)
        if (base_ll - ll) / len(group) >= log_r:
            continue
        chosen = np.where(a >= 0, d2[np.arange(k), np.maximum(a, 0)], np.inf)
        min_d2 = np.where(new, np.inf, base.min_d2)
        out.append(_Alternative(Association(a, chosen, min_d2, float(chosen[a >= 0].sum())),
                                ll))
    out.sort(key=lambda x: -x.ll)
    return out[:limit]


def _terms(z: Array, mu_v: Array, Sigma_vv: Array, mu_f: Array, Sigma_vf: Array,
           Sigma_ff: Array, R: Array, sensor: SensorPose) -> Array:
    pred = predict_measurements(mu_v, mu_f, sensor)
    return innovation_covariances(pred, Sigma_vv, Sigma_vf, Sigma_ff, R)


AssociateFn = Callable[..., tuple[Association, Array, bool]]


class HypothesisManager:
    """k hypotheses on one accelerator's k slots, driven as one soft-core (module docstring).

    The first hypothesis' soft-core is made here from ``softcore`` with a one-operation
    replay log: soft-cores are copied every frame that may branch, and in process an
    accelerator never restarts, so the log would only be copied. Its start-up request (the
    Reset of slot 0) is answered here, so a driver counts every request but that one.

    :param softcore: the soft-core configuration
    :param accelerator: the accelerator, at its reset state, with at least
        ``config.max_hypotheses`` hypothesis slots
    :param config: the multi-hypothesis settings
    :param epoch: the soft-cores' epoch, and the manager's towards the accelerator (default:
        from the clock)
    :raises ConfigError: if config is not a :class:`MultiConfig`, or the accelerator has
        fewer slots
    """

    def __init__(self, softcore: SoftCoreConfig, accelerator: Backend, config: MultiConfig,
                 epoch: int | None = None) -> None:
        """Start with one hypothesis, in slot 0."""
        if not isinstance(config, MultiConfig):
            raise ConfigError(f'config must be a MultiConfig, not {config!r}')
        slots = int(getattr(accelerator, 'max_hypotheses', 1))
        if slots < config.max_hypotheses:
            raise ConfigError(f'the accelerator must have >= {config.max_hypotheses} '
                              f'hypothesis slots (max_hypotheses), not {slots}')
        core = SoftCore(replace(softcore, replay_log_limit=1), epoch)
        self.accelerator = accelerator
        self.config = config
        self.stats = MultiStats()
        self._epoch = core.epoch
        self._seq = 0
        self._gate = chi2_gate(core.config.gate_confidence, 2)
        self._next_uid = 1
        first = Hypothesis(core)
        self.hypotheses: list[Hypothesis] = [first]
        #: the manager's own operations (Branch, Drop) to send, with the slot addressed
        self._own: deque[tuple[Operation, int]] = deque()
        #: the request in flight as sent, and whose it is (None: the manager's) with the
        #: soft-core's own request
        self._wire: Request | None = None
        self._sender: tuple[Hypothesis, Request] | None = None
        self._frame: tuple[int, Array, IntArray | None] | None = None
        #: the stamp of the last input: the manager's own requests belong to it (the
        #: accelerator's per-input accounting groups by stamp)
        self._stamp_ns = 0
        self._may_branch = False
        self._best_uid = first.uid
        while (req := self.next_request()) is not None:   # the start-up Reset: a soft-core
            self.on_reply(accelerator.handle(req))       # is copied only idle
        first.core.association_hook = self._scoring_hook(first)

    # -- scoring ----------------------------------------------------------------------
    def _scoring_hook(self, h: Hypothesis) -> AssociateFn:
        cfg = self.config

        def hook(z: Array, mu_v: Array, Sigma_vv: Array, mu_f: Array, Sigma_vf: Array,
                 Sigma_ff: Array, R: Array, sensor: SensorPose,
                 usable: BoolArray | None = None, **kw: Any
                 ) -> tuple[Association, Array, bool]:
            assoc, d2, jc = associate(z, mu_v, Sigma_vv, mu_f, Sigma_vf, Sigma_ff, R, sensor,
                                      usable, **kw)
            if cfg.max_hypotheses == 1:
                return assoc, d2, jc    # one hypothesis: its score decides nothing
            S = _terms(z, mu_v, Sigma_vv, mu_f, Sigma_vf, Sigma_ff, R, sensor)
            L, unpaired = frame_terms(d2, S, self._gate)
            h._frame_ll = frame_ll(assoc.assignment, L, unpaired)
            h._alternatives = alternatives(assoc, d2, L, unpaired, self._gate, usable,
                                           cfg.ratio, cfg.max_hypotheses - 1)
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
        return max(self.hypotheses, key=lambda h: h.score)

    @property
    def totals(self) -> Totals:
        """The best hypothesis' soft-core counters."""
        return self.best.core.totals

    def _settled(self) -> None:
        if self._frame is not None:
            raise StateError('the frame in progress must be settled (next_request() returned '
                             'None) before the next input, not still running')

    def on_odom(self, stamp_ns: int, v: float, omega: float) -> None:
        """Queue an odometry sample on every hypothesis (``SoftCore.on_odom``).

        :raises StateError: if the last frame is not settled yet
        """
        self._settled()
        for h in self.hypotheses:
            h.core.on_odom(stamp_ns, v, omega)
        self._stamp_ns = int(stamp_ns)

    def on_frame(self, stamp_ns: int, xyz: npt.ArrayLike, ids: npt.ArrayLike | None = None
                 ) -> None:
        """Queue a frame on every hypothesis; a soft-core is copied first if it may branch.

        :param stamp_ns: its stamp [ns]
        :param xyz: detections (k, 3)
        :param ids: their ids (k,), −1 unknown
        :raises StateError: if the last frame is not settled yet
        """
        self._settled()
        self._stamp_ns = int(stamp_ns)
        xyz_a = np.asarray(xyz, dtype=np.float64)
        ids_a = None if ids is None else np.asarray(ids)
        self._may_branch = self.config.max_hypotheses > 1 and (
            ids_a is None or bool(np.any(ids_a < 0)))
        for h in self.hypotheses:
            h._frame_ll = 0.0
            h._alternatives = []
            h._prefix = []
            h._recording = self._may_branch
            if self._may_branch:
                hook, h.core.association_hook = h.core.association_hook, None
                try:
                    h._snapshot = h.core.snapshot()
                finally:
                    h.core.association_hook = hook
            h.core.on_frame(stamp_ns, xyz_a, ids_a)
        self._frame = (stamp_ns, xyz_a, ids_a)

    def flush(self) -> None:
        """Send every hypothesis' composed odometry (``SoftCore.flush``).

        :raises StateError: if the last frame is not settled yet
        """
        self._settled()
        for h in self.hypotheses:
            h.core.flush()

    def next_request(self) -> Request | None:
        """Return the next request to send to the accelerator (then :meth:`on_reply`).

        The manager's own Branch and Drop requests come first, then the hypotheses', each
        renumbered in the manager's sequence and addressed to its slot. A child's requests of
        its frame before its association are answered here with its parent's replies (its
        slot already holds their outcome) and never sent. A frame is decided (when every
        hypothesis reached its association) and settled (merged, slots freed) before None is
        returned.

        :return: the request, or None when every hypothesis is idle
        :raises StateError: if a child's request differs from its parent's
        """
        while True:
            if self._own:
                op, slot = self._own.popleft()
                self._seq += 1
                self._sender = None
                self._wire = Request(self._seq, self._epoch, op, stamp_ns=self._stamp_ns,
                                     hypothesis=slot)
                return self._wire
            sent = False
            for h in self.hypotheses:
                if h._paused:
                    continue
                req = h.core.next_request()
                if req is None:
                    continue
                if h._replay:
                    self._answer_locally(h, req)
                    sent = True
                    break
                self._seq += 1
                self._sender = (h, req)
                self._wire = _renumbered(req, seq=self._seq, epoch=self._epoch,
                                         hypothesis=h.slot)
                return self._wire
            if sent:
                continue
            if any(h._paused for h in self.hypotheses):
                self._decide()
                continue
            if not self._settle():
                return None

    @staticmethod
    def _answer_locally(h: Hypothesis, request: Request) -> None:
        """Answer a child's request with its parent's reply to the same request."""
        old, reply = h._replay.popleft()
        if old.seq != request.seq or type(old.op) is not type(request.op) \
                or old.read != request.read:
            raise StateError(f"a branched soft-core must repeat its parent's request "
                             f'{old.seq} ({type(old.op).__name__}), not {request.seq} '
                             f'({type(request.op).__name__})')
        h.core.on_reply(_renumbered(reply, cycles=0, emulated_s=0.0))

    def handle(self, request: Request) -> Reply:
        """Send a request to the accelerator (what an in-process driver calls).

        :param request: the last request :meth:`next_request` returned
        :return: the accelerator's reply
        """
        return self.accelerator.handle(request)

    def on_reply(self, reply: Reply) -> bool:
        """Consume the accelerator's reply to the request in flight.

        A hypothesis' reply is renumbered back and given to its soft-core
        (``SoftCore.on_reply``); a reply to another request (another seq or epoch) is ignored.

        :param reply: the reply
        :return: True when consumed, False when ignored
        :raises StateError: if one of the manager's own operations was not applied
        """
        wire = self._wire
        if wire is None or reply.seq != wire.seq or reply.epoch != wire.epoch:
            return False
        self._wire = None
        if self._sender is None:
            if not reply.ok:
                raise StateError(f'the accelerator must apply {wire.op!r} (hypothesis '
                                 f'{wire.hypothesis}), not answer {reply.status.name}: '
                                 f'{reply.error}')
            return True
        h, req = self._sender
        out = _renumbered(reply, seq=req.seq, epoch=req.epoch, last_applied=req.seq,
                          checkpoint_seq=0, hypothesis=0)
        if h._recording:
            h._prefix.append((req, out))
        return h.core.on_reply(out)

    def take_estimates(self) -> list[Estimate]:
        """Return the best hypothesis' estimates since the last call (the others' are dropped).

        :return: the estimates
        """
        best = self.best
        out: list[Estimate] = []
        for h in self.hypotheses:
            got = h.core.take_estimates()
            if h is best:
                out = got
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
                'store_copies': str(st.copies), 'slots_freed': str(st.drops)}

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
        for parent, alt in children:
            if any(parent is g for g in gone) and parent.slot not in inherited:
                slot = parent.slot            # the parent is dropped: its slot, no copy
                inherited.add(slot)
            else:
                slot = reusable.pop(0)
                self._own.append((Branch(parent.slot, slot), parent.slot))
                self.stats.copies += 1
            made.append(self._child(parent, alt, slot))
        self.stats.branches += len(made)
        hyps = alive + made
        taken = {h.slot for h in hyps}
        self._release([h.slot for h in gone if h.slot not in taken], hyps)
        self.hypotheses = hyps

    def _child(self, parent: Hypothesis, alt: _Alternative, slot: int) -> Hypothesis:
        """Make a child of ``parent`` with assignment ``alt`` in ``slot``, its frame queued."""
        assert parent._snapshot is not None and self._frame is not None
        core = pickle.loads(parent._snapshot)     # SoftCore.snapshot() of the same config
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
            h._snapshot = None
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


def _renumbered(msg: _Msg, **fields: int | float) -> _Msg:
    """Return a shallow copy of a validated request or reply with other header values.

    The arrays are shared (neither is ever written after construction); the values are the
    manager's own sequence numbers and slot indices (valid by construction), so nothing is
    validated again.
    """
    out = object.__new__(type(msg))
    out.__dict__.update(msg.__dict__, **fields)
    return out


def _agree(a: Hypothesis, b: Hypothesis) -> bool:
    """Whether two hypotheses hold the same map and pose (within the merge tolerances)."""
    ca, cb = a.core, b.core
    if ca.n_features != cb.n_features or len(ca.tentative) != len(cb.tentative):
        return False
    d = ca.mu_v - cb.mu_v
    if math.hypot(float(d[0]), float(d[1])) > MERGE_POS_M or \
            abs((float(d[2]) + math.pi) % (2.0 * math.pi) - math.pi) > MERGE_YAW_RAD:
        return False
    if ca.n_features == 0:
        return True
    return bool(np.max(np.abs(ca.landmark_means - cb.landmark_means)) <= MERGE_POS_M)
