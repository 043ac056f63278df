"""Multi-hypothesis association: several full EKF states kept through ambiguous frames.

A :class:`HypothesisManager` holds k hypotheses, each a soft-core (its association state:
landmark table, tentative set, pose) with its own accelerator (its own μ, Σ). Every input
goes to every hypothesis. Each hypothesis decides its frames' unknown-id association as the
single-hypothesis soft-core does (:func:`~ekf_fpga_slam.softcore.association.associate`,
through ``SoftCore.association_hook``) and is scored by the frame's log-likelihood:

* a detection j paired with landmark a: log N(ν; 0, S_a) = −½ d²_ja − ½ log det(2π S_a);
* a detection not paired (a new landmark, a tentative one or refused): the same at the gate's
  edge, −½ χ²₂(gate) − ½ log det(2π S*) with S* the innovation covariance of its nearest
  candidate: a new landmark is as likely as a pairing at the gate's edge (the new-landmark
  prior).

A frame is ambiguous for a hypothesis when a detection has a second option (another gated
candidate, a new landmark instead of a pairing, or a pairing instead of none) whose
likelihood is within a factor ``ratio`` of the chosen one. It then branches: copies of the
hypothesis taken before the frame process the frame again with an alternative assignment
(each detection's second option on its own, and all of them together), each child scored
with its own assignment. After every frame the hypotheses whose likelihood is below
``prune`` × the best one's are dropped, those that agree with a better one (same landmark
count, poses and landmark means within :data:`MERGE_POS_M` / :data:`MERGE_YAW_RAD`) are
merged into it (dropped), and beyond ``max_hypotheses`` the least likely are dropped. The
published pose and map are the best hypothesis's.

The manager has the soft-core's driver interface (``on_odom``, ``on_frame``, ``flush``,
``next_request``, ``on_reply``, ``take_estimates``) plus :meth:`HypothesisManager.handle`, which
answers a request with the accelerator of the hypothesis that sent it, so
:func:`~ekf_fpga_slam.evaluation.pipeline.drive` runs it as it runs one soft-core; the
replies' emulated time then sums the work of every hypothesis' store (k banked stores).
"""
from __future__ import annotations

import copy
import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from ekf_fpga_slam.errors import ConfigError, StateError
from ekf_fpga_slam.models import SensorPose
from ekf_fpga_slam.protocol import Reply, Request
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
    """What a hypothesis' accelerator must offer: answer one request."""

    def handle(self, request: Request) -> Reply:
        """Answer one request."""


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
    """

    frames: int = 0
    ambiguous: int = 0
    branches: int = 0
    prunes: int = 0
    merges: int = 0
    capped: int = 0
    max_alive: int = 1
    switches: int = 0


@dataclass(frozen=True)
class _Alternative:
    assoc: Association
    ll: float          # the frame's log-likelihood with this assignment


@dataclass
class Hypothesis:
    """One hypothesis: a soft-core, its accelerator and its score.

    :ivar core: the soft-core
    :ivar backend: its accelerator
    :ivar score: accumulated log-likelihood (relative: the best is 0 after each frame)
    :ivar uid: a number unique within the manager
    :ivar parent: the uid of the hypothesis it branched from (−1: the first)
    """

    core: SoftCore
    backend: Backend
    score: float = 0.0
    uid: int = 0
    parent: int = -1
    _frame_ll: float = 0.0
    _alternatives: list[_Alternative] = field(default_factory=list)
    _snapshot: tuple[SoftCore, Backend] | None = None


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
    """k (soft-core, accelerator) hypotheses driven as one soft-core (module docstring).

    The first hypothesis' soft-core is made here from ``softcore`` with a one-operation
    replay log: hypotheses are copied every frame, and in process an accelerator never
    restarts, so the log would only be copied. Its start-up request (the Reset) is answered
    here, so a driver counts every request but that one.

    :param softcore: the soft-core configuration
    :param backend: the first hypothesis' accelerator (at its reset state)
    :param config: the multi-hypothesis settings
    :param epoch: the soft-cores' epoch (default: from the clock)
    :raises ConfigError: if config is not a :class:`MultiConfig`
    """

    def __init__(self, softcore: SoftCoreConfig, backend: Backend, config: MultiConfig,
                 epoch: int | None = None) -> None:
        """Start with one hypothesis."""
        if not isinstance(config, MultiConfig):
            raise ConfigError(f'config must be a MultiConfig, not {config!r}')
        core = SoftCore(replace(softcore, replay_log_limit=1), epoch)
        core.run_with(backend.handle)   # the start-up Reset: a soft-core is copied only idle
        self.config = config
        self.stats = MultiStats()
        self._gate = chi2_gate(core.config.gate_confidence, 2)
        self._next_uid = 1
        first = Hypothesis(core, backend)
        first.core.association_hook = self._scoring_hook(first)
        self.hypotheses: list[Hypothesis] = [first]
        self._children: list[Hypothesis] = []
        self._cur: Hypothesis | None = None
        self._frame: tuple[int, Array, IntArray | None] | None = None
        self._branched = False
        self._best_uid = first.uid

    # -- scoring ----------------------------------------------------------------------
    def _scoring_hook(self, h: Hypothesis) -> AssociateFn:
        cfg = self.config

        def hook(z: Array, mu_v: Array, Sigma_vv: Array, mu_f: Array, Sigma_vf: Array,
                 Sigma_ff: Array, R: Array, sensor: SensorPose,
                 usable: BoolArray | None = None, **kw: Any
                 ) -> tuple[Association, Array, bool]:
            assoc, d2, jc = associate(z, mu_v, Sigma_vv, mu_f, Sigma_vf, Sigma_ff, R, sensor,
                                      usable, **kw)
            S = _terms(z, mu_v, Sigma_vv, mu_f, Sigma_vf, Sigma_ff, R, sensor)
            L, unpaired = frame_terms(d2, S, self._gate)
            h._frame_ll = frame_ll(assoc.assignment, L, unpaired)
            if cfg.max_hypotheses > 1:
                h._alternatives = alternatives(assoc, d2, L, unpaired, self._gate, usable,
                                               cfg.ratio, cfg.max_hypotheses - 1)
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

    def on_frame(self, stamp_ns: int, xyz: npt.ArrayLike, ids: npt.ArrayLike | None = None
                 ) -> None:
        """Queue a frame on every hypothesis, each copied first in case it branches.

        :param stamp_ns: its stamp [ns]
        :param xyz: detections (k, 3)
        :param ids: their ids (k,), −1 unknown
        :raises StateError: if the last frame is not settled yet
        """
        self._settled()
        xyz_a = np.asarray(xyz, dtype=np.float64)
        ids_a = None if ids is None else np.asarray(ids)
        branch = self.config.max_hypotheses > 1 and (
            ids_a is None or bool(np.any(ids_a < 0)))
        for h in self.hypotheses:
            h._frame_ll = 0.0
            h._alternatives = []
            if branch:
                hook, h.core.association_hook = h.core.association_hook, None
                h._snapshot = copy.deepcopy((h.core, h.backend))
                h.core.association_hook = hook
            h.core.on_frame(stamp_ns, xyz_a, ids_a)
        self._frame = (stamp_ns, xyz_a, ids_a)
        self._branched = False

    def flush(self) -> None:
        """Send every hypothesis' composed odometry (``SoftCore.flush``).

        :raises StateError: if the last frame is not settled yet
        """
        self._settled()
        for h in self.hypotheses:
            h.core.flush()

    def next_request(self) -> Request | None:
        """Return the next request of some hypothesis (then :meth:`handle`, :meth:`on_reply`).

        A frame is settled (branches created and run, hypotheses pruned, merged and capped)
        before None is returned.

        :return: the request, or None when every hypothesis is idle
        """
        while True:
            for h in (*self.hypotheses, *self._children):
                req = h.core.next_request()
                if req is not None:
                    self._cur = h
                    return req
            if not self._settle():
                return None

    def handle(self, request: Request) -> Reply:
        """Answer a request with the accelerator of the hypothesis that sent it.

        :param request: the last request :meth:`next_request` returned
        :return: its reply
        """
        assert self._cur is not None
        return self._cur.backend.handle(request)

    def on_reply(self, reply: Reply) -> bool:
        """Give the reply to the hypothesis that sent the request (``SoftCore.on_reply``)."""
        assert self._cur is not None
        return self._cur.core.on_reply(reply)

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
        return {'hypotheses': str(len(self.hypotheses)),
                'scores': ' '.join(f'{h.score:.2f}' for h in
                                   sorted(self.hypotheses, key=lambda h: -h.score)),
                'frames': str(st.frames), 'ambiguous_frames': str(st.ambiguous),
                'branches': str(st.branches), 'prunes': str(st.prunes),
                'merges': str(st.merges), 'capped': str(st.capped),
                'max_alive': str(st.max_alive), 'best_switches': str(st.switches)}

    # -- settling a frame -------------------------------------------------------------
    def _settle(self) -> bool:
        """Branch (once per frame), then prune, merge and cap; return whether work was added."""
        if self._frame is None:
            return False
        if not self._branched:
            self._branched = True
            if self._branch():
                return True
        for c in self._children:
            c.core.association_hook = self._scoring_hook(c)
        self.hypotheses.extend(self._children)
        self._children = []
        for h in self.hypotheses:
            h.score += h._frame_ll
            h._frame_ll = 0.0
            h._alternatives = []
            h._snapshot = None
        self._frame = None
        self._reduce()
        return False

    def _branch(self) -> bool:
        """Create the children worth keeping; return whether any was created."""
        cfg = self.config
        offers: list[tuple[float, Hypothesis, _Alternative]] = []
        for h in self.hypotheses:
            offers.extend((h.score + a.ll, h, a) for a in h._alternatives)
        self.stats.frames += 1
        if not offers:
            return False
        self.stats.ambiguous += 1
        scores = sorted((h.score + h._frame_ll for h in self.hypotheses), reverse=True)
        best = scores[0]
        floor = best + math.log(cfg.prune)
        offers.sort(key=lambda o: -o[0])
        room = cfg.max_hypotheses - len(self.hypotheses)
        made = 0
        for s, h, alt in offers:
            if s < floor:
                break
            if made >= max(room, 0):
                # a child would only be kept by displacing a weaker parent
                worst = min(scores) if scores else -math.inf
                if s <= worst:
                    self.stats.capped += 1
                    continue
            assert h._snapshot is not None
            core, backend = copy.deepcopy(h._snapshot)
            child = Hypothesis(core, backend, h.score, self._next_uid, h.uid)
            self._next_uid += 1
            child._frame_ll = alt.ll
            core.association_hook = self._forced_hook(alt)
            assert self._frame is not None
            core.on_frame(*self._frame)
            self._children.append(child)
            scores.append(s)
            scores.sort(reverse=True)
            scores = scores[:cfg.max_hypotheses]
            made += 1
        self.stats.branches += made
        return made > 0

    def _reduce(self) -> None:
        """Drop the unlikely, the agreeing and those beyond the cap; rescale the scores."""
        cfg = self.config
        hs = sorted(self.hypotheses, key=lambda h: -h.score)
        top = hs[0].score
        kept: list[Hypothesis] = []
        for h in hs:
            if h.score - top < math.log(cfg.prune):
                self.stats.prunes += 1
            elif any(_agree(h, k) for k in kept):
                self.stats.merges += 1
            elif len(kept) >= cfg.max_hypotheses:
                self.stats.capped += 1
            else:
                kept.append(h)
        for h in kept:
            h.score -= top
        self.hypotheses = kept
        self.stats.max_alive = max(self.stats.max_alive, len(kept))
        if kept[0].uid != self._best_uid:
            self.stats.switches += 1
            self._best_uid = kept[0].uid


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
