"""The soft-core's processing of one landmark frame.

A frame at t, in this order: predicts to t, reading back the candidate landmarks (``read``,
with ``marginals`` when association needs them); gates the known-id detections and associates
the unknown-id ones; matches the unassociated ones with the tentative landmarks; updates
(one Update per pair, each built from the μ_v and μ_fi of the previous reply: the next pair's
landmark is in the current request's ``read``); augments new landmarks (known unseen ids and
promoted tentative ones, the latter followed by their earlier sightings as updates); deletes
landmarks that keep being predicted in view but are never seen (descending index order,
following the store's swap-last compaction).

:func:`frame_task` runs them on a :class:`~ekf_fpga_slam.softcore.core.SoftCore`, whose
state (pose, landmark table, tentative set, counters) they read and change; the geometry
(:func:`candidates`, :func:`in_view`, :func:`R_candidates`) is pure.
"""
from __future__ import annotations

import math
from collections.abc import Generator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from ekf_fpga_slam.errors import ModelError
from ekf_fpga_slam.models import (
    SensorPose,
    innovation,
    inverse_measurement,
    measurement_model,
    observability_constrained_H,
    se2_compose,
)
from ekf_fpga_slam.protocol import Augment, Delete, Predict, Read, Reply, Request, Status, Update
from ekf_fpga_slam.softcore.association import (
    Association,
    associate,
    innovation_covariances,
    mahalanobis,
    nearest_neighbour,
    predict_measurements,
    repeated_ids,
)
from ekf_fpga_slam.softcore.channel import APPLIED, Task
from ekf_fpga_slam.softcore.config import TWO_PI, SoftCoreConfig
from ekf_fpga_slam.softcore.landmarks import LandmarkTable, compose_jacobians
from ekf_fpga_slam.softcore.local_maps import join_task
from ekf_fpga_slam.softcore.records import AssociationPair, FrameStats

if TYPE_CHECKING:
    from ekf_fpga_slam.softcore.core import SoftCore

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]
Sightings = tuple[Array, Array, Array]   # TentativeSet.sightings: z, relative pose, its Σ
Pair = tuple[int, int, float]            # (detection, feature index, d²)


@dataclass(frozen=True)
class Frame:
    """A queued landmark frame.

    :ivar stamp_ns: its stamp [ns]
    :ivar z: detections (k, 2): range, bearing
    :ivar ids: their ids (k,), −1 unknown
    :ivar valid: which detections are usable (range ≈ 0 is not) (k,)
    """

    stamp_ns: int
    z: Array
    ids: IntArray
    valid: BoolArray


@dataclass
class FrameCount:
    """What one frame did so far (folded into :class:`FrameStats` and ``Totals``)."""

    associated: int = 0
    updates: int = 0
    rejected: int = 0
    new: int = 0
    created: int = 0
    expired: int = 0
    deleted: int = 0
    failed: int = 0
    deferred: int = 0
    deferred_refused: int = 0


@dataclass
class Matches:
    """The frame's association result.

    :ivar pairs: detections paired with a mapped landmark, known ids first
    :ivar new_obs: unknown-id detections beyond the new-landmark threshold of every candidate
    :ivar seen: which candidates something compatible was observed of
    :ivar cand_means: the candidates' means read back (m, 2)
    :ivar jcbb: whether JCBB decided the association
    :ivar nodes: JCBB search nodes expanded
    """

    pairs: list[Pair]
    new_obs: list[int] = field(default_factory=list)
    seen: BoolArray = field(default_factory=lambda: np.zeros(0, dtype=np.bool_))
    cand_means: Array = field(default_factory=lambda: np.zeros((0, 2)))
    jcbb: bool = False
    nodes: int = 0



# -- geometry -------------------------------------------------------------------------
def sensor_frame(s: SensorPose, mu_v: Array) -> tuple[Array, float]:
    """Return the sensor's position and heading in ``map`` at robot pose ``mu_v``.

    :param s: the sensor's pose in the robot frame
    :param mu_v: the robot pose (3,)
    :return: position (2,) and heading [rad]
    """
    c, si = math.cos(float(mu_v[2])), math.sin(float(mu_v[2]))
    pos = np.array([mu_v[0] + c * s.x - si * s.y, mu_v[1] + si * s.x + c * s.y])
    return pos, float(mu_v[2]) + s.yaw

def candidates(cfg: SoftCoreConfig, table: LandmarkTable, mu_v: Array, Sigma_vv: Array,
               fr: Frame) -> IntArray:
    """Return the landmarks whose stored mean may fall in the sensor's range and field of view.

    :param cfg: the configuration (sensor, range, field of view, margin)
    :param table: the landmarks
    :param mu_v: the predicted robot pose (3,)
    :param Sigma_vv: its covariance (3, 3)
    :param fr: the frame (its detections may reach beyond the nominal range and field of view)
    :return: feature indices (m,)
    """
    if len(table) == 0:
        return np.zeros(0, dtype=np.int64)
    zr = fr.z[fr.valid]
    reach = max(cfg.max_range, float(zr[:, 0].max()) if zr.size else 0.0)
    pos_std = math.sqrt(max(float(Sigma_vv[0, 0] + Sigma_vv[1, 1]), 0.0))
    yaw_std = math.sqrt(max(float(Sigma_vv[2, 2]), 0.0))
    margin = cfg.view_margin + 3.0 * pos_std
    if math.isfinite(reach):
        margin += 3.0 * yaw_std * reach
    centre, heading = sensor_frame(cfg.sensor, mu_v)
    idx = table.grid.query_disc(centre, reach + margin)
    half = max(cfg.fov / 2.0, float(np.abs(zr[:, 1]).max()) if zr.size else 0.0)
    if idx.size == 0 or half + 3.0 * yaw_std >= math.pi:
        return idx
    d = table.means[idx] - centre
    r = np.hypot(d[:, 0], d[:, 1])
    b = np.abs((np.arctan2(d[:, 1], d[:, 0]) - heading + math.pi) % TWO_PI - math.pi)
    slack = np.arcsin(np.minimum(1.0, margin / np.maximum(r, 1e-9))) + 3.0 * yaw_std
    return idx[b <= half + slack]

def R_candidates(cfg: SoftCoreConfig, mu_v: Array, means: Array) -> Array:
    """Return R at each candidate's predicted range, for gating.

    :param cfg: the configuration (sensor, noise)
    :param mu_v: the robot pose (3,)
    :param means: the candidates' means (m, 2)
    :return: R (m, 2, 2)
    """
    centre, _ = sensor_frame(cfg.sensor, mu_v)
    d = means - centre
    return cfg.R_at(np.hypot(d[:, 0], d[:, 1]))

def in_view(cfg: SoftCoreConfig, mu_v: Array, means: Array) -> BoolArray:
    """Return which landmarks are predicted well inside the range and field of view.

    :param cfg: the configuration (sensor, range, field of view, margin)
    :param mu_v: the robot pose (3,)
    :param means: the landmarks' means (m, 2)
    :return: (m,)
    """
    if not math.isfinite(cfg.max_range) or means.shape[0] == 0:
        return np.zeros(means.shape[0], dtype=np.bool_)
    centre, heading = sensor_frame(cfg.sensor, mu_v)
    d = means - centre
    r = np.hypot(d[:, 0], d[:, 1])
    inside = (r <= cfg.max_range - cfg.view_margin) & (r > cfg.view_margin)
    if cfg.fov < TWO_PI:
        b = np.abs((np.arctan2(d[:, 1], d[:, 0]) - heading + math.pi) % TWO_PI - math.pi)
        slack = np.arcsin(np.minimum(1.0, cfg.view_margin / np.maximum(r, 1e-9)))
        inside &= b <= cfg.fov / 2.0 - slack
    return np.asarray(inside, dtype=np.bool_)

# -- the frame task -------------------------------------------------------------------
def frame_task(core: SoftCore, fr: Frame) -> Task:
    """Process one frame (see the module docstring).

    :param core: the soft-core whose state the frame updates
    :param fr: the frame
    :return: the task: yields the requests, is sent their replies
    """
    cfg = core.config
    cnt = FrameCount()
    core._frame_no += 1
    core.totals.frames += 1
    stamp = fr.stamp_ns
    core._propagate(stamp)
    mu_pred, Sigma_pred = core._mu_v.copy(), core._Sigma_vv.copy()
    predict = core._take_predict()

    known_obs, new_known, claimed = _known_ids(core, fr, cnt)
    unknown = np.flatnonzero(fr.valid & (fr.ids < 0))
    need_cands = unknown.size > 0 or (
        cfg.delete_misses > 0 and math.isfinite(cfg.max_range) and len(core.table) > 0
        and (cfg.delete_known or bool(np.any(core.table.ids < 0))))
    cand = candidates(cfg, core.table, mu_pred, Sigma_pred, fr) if need_cands else \
        np.zeros(0, dtype=np.int64)
    read = tuple(sorted(set(cand.tolist()) | claimed))
    gate_known = bool(known_obs) and math.isfinite(core._known_gate)
    marginals = (unknown.size > 0 and cand.size > 0) or gate_known
    reply = yield from _read_back(core, predict, stamp, read, marginals, cnt)
    fetched = reply is not None or not read  # False: the read-back failed
    if reply is None or not reply.read:
        cand = np.zeros(0, dtype=np.int64)

    if gate_known and reply is not None and reply.Sigma_vf.shape[0]:
        known_obs = _gate_known(core, fr, known_obs, reply, cnt)
    mu_v = core._mu_v
    m = _associate(core, fr, known_obs, unknown, cand, claimed, reply, fetched, cnt)
    promote = _tentative_step(core, fr, m.new_obs, cnt)
    to_delete = _deletions_due(core, m, cand, reply, mu_v, cnt)
    core.last_pairs = _pair_markers(core, fr, m.pairs, mu_v)

    yield from _updates(core, fr, m.pairs, cnt)
    yield from _augments(core, fr, new_known, promote, cnt)
    yield from _deletions(core, to_delete, stamp, cnt)
    if core.local is not None:
        yield from join_task(core, stamp)

    core._estimate(stamp, True)
    _add_totals(core, cnt)
    core.last_stats = FrameStats(
        stamp, fr.z.shape[0], int(np.count_nonzero(fr.ids >= 0)), int(cand.size),
        cnt.associated, cnt.updates, cnt.rejected, cnt.new, cnt.created, cnt.expired,
        len(core.tentative), cnt.deleted, cnt.failed, m.jcbb, m.nodes, len(core.table),
        cnt.deferred)

def _known_ids(core: SoftCore, fr: Frame, cnt: FrameCount
               ) -> tuple[list[tuple[int, int]], list[tuple[int, int]], set[int]]:
    """Sort the known-id detections into mapped and new; count invalid and repeated ones.

    :return: (detection, index) pairs to update, (detection, id) pairs to augment, and
        the indices claimed by the former
    """
    valid = fr.valid
    cnt.rejected += int((~valid).sum())
    repeated = valid & repeated_ids(fr.ids)     # every detection of a repeated id: refused
    cnt.rejected += int(repeated.sum())
    known_obs: list[tuple[int, int]] = []       # (obs, index) to update
    new_known: list[tuple[int, int]] = []       # (obs, id) to augment
    claimed: set[int] = set()
    for j in np.flatnonzero(valid & ~repeated & (fr.ids >= 0)).tolist():
        lid = int(fr.ids[j])
        idx = core.table.index_of(lid)
        if idx is None:
            new_known.append((j, lid))
        else:
            known_obs.append((j, idx))
            claimed.add(idx)
    return known_obs, new_known, claimed

def _read_back(core: SoftCore, predict: Predict | None, stamp: int,
               read: tuple[int, ...], marginals: bool, cnt: FrameCount
               ) -> Generator[Request, Reply, Reply | None]:
    """Send the pending prediction (or a Read) that reads back ``read``.

    :return: the applied reply carrying the read-back, or None (nothing applied)
    """
    reply: Reply | None = None
    if predict is not None:
        reply = yield core._channel.request(predict, stamp, read, marginals)
        if reply.status not in APPLIED:
            cnt.failed += 1
            core._predict_failed(reply)
            reply = None
    if reply is None and read:
        reply = yield core._channel.request(Read(), stamp, read, marginals)
        if reply.status not in APPLIED:
            cnt.failed += 1
            reply = None
    return reply

def _gate_known(core: SoftCore, fr: Frame, known_obs: list[tuple[int, int]], reply: Reply,
                cnt: FrameCount) -> list[tuple[int, int]]:
    """Keep the known-id detections inside the innovation gate of their landmark."""
    cfg = core.config
    kj = np.array([j for j, _ in known_obs], dtype=np.int64)
    kpos = np.searchsorted(np.asarray(reply.read, dtype=np.int64),
                           np.array([i for _, i in known_obs], dtype=np.int64))
    pred = predict_measurements(core._mu_v, reply.mu_f[kpos], cfg.sensor)
    S = innovation_covariances(pred, core._Sigma_vv, reply.Sigma_vf[kpos],
                               reply.Sigma_ff[kpos], cfg.R_at(pred.z[:, 0]))
    _, d2 = mahalanobis(fr.z[kj], pred.z, S, pred.valid)
    keep = np.diagonal(d2) <= core._known_gate
    cnt.rejected += int((~keep).sum())
    core.totals.known_gated += int((~keep).sum())
    return [o for o, ok in zip(known_obs, keep.tolist(), strict=True) if ok]

def _associate(core: SoftCore, fr: Frame, known_obs: list[tuple[int, int]],
               unknown: IntArray, cand: IntArray, claimed: set[int], reply: Reply | None,
               fetched: bool, cnt: FrameCount) -> Matches:
    """Associate the unknown-id detections with the candidates read back.

    :param fetched: False when the read-back failed: no detection is then taken as new
    :return: the pairs (known ids first), the new detections and the candidates seen
    """
    cfg = core.config
    m = Matches([(j, i, 0.0) for j, i in known_obs])
    mu_v = core._mu_v
    claimed_arr = np.fromiter(claimed, np.int64, len(claimed))
    m.seen = np.isin(cand, claimed_arr)
    pos = np.zeros(0, dtype=np.int64)
    if reply is not None and cand.size:
        pos = np.searchsorted(np.asarray(reply.read, dtype=np.int64), cand)
        m.cand_means = reply.mu_f[pos]
    if not unknown.size:
        return m
    assoc: Association | None = None
    if reply is not None and cand.size and reply.Sigma_vf.shape[0]:
        cmu = m.cand_means
        decide = core.association_hook or associate
        assoc, d2, m.jcbb = decide(
            fr.z[unknown], mu_v, core._Sigma_vv, cmu, reply.Sigma_vf[pos],
            reply.Sigma_ff[pos], R_candidates(cfg, mu_v, cmu), cfg.sensor, ~m.seen,
            gate_confidence=cfg.gate_confidence, use_jcbb=cfg.use_jcbb,
            jcbb_max_nodes=cfg.jcbb_max_nodes, ambiguity_margin=cfg.ambiguity_margin)
        m.nodes = assoc.nodes
        m.seen |= np.any(d2 <= core._new_gate, axis=0)
    for u, j in enumerate(unknown.tolist()):
        if not fetched:
            cnt.rejected += 1  # no marginals to associate with: never guess "new"
        elif assoc is not None and assoc.assignment[u] >= 0:
            a = int(assoc.assignment[u])
            m.pairs.append((j, int(cand[a]), float(assoc.d2[u])))
            cnt.associated += 1
        elif assoc is None or assoc.min_d2[u] > core._new_gate:
            m.new_obs.append(j)
        else:
            cnt.rejected += 1
    return m

def _deletions_due(core: SoftCore, m: Matches, cand: IntArray, reply: Reply | None,
                   mu_v: Array, cnt: FrameCount) -> list[int]:
    """Count sightings and misses; return the landmarks to delete, highest index first.

    Deleted are those predicted in view and missed ``delete_misses`` frames running and,
    with provisional tentatives, those unconfirmed at the end of their window.
    """
    cfg = core.config
    obs_idx = np.array([i for _, i, _ in m.pairs], dtype=np.int64)
    core.table.hits[obs_idx] += 1
    to_delete: list[int] = []
    if reply is not None and cand.size:
        misses = core.table.misses
        m.seen |= np.isin(cand, obs_idx)
        misses[cand[m.seen]] = 0
        missed = cand[in_view(cfg, mu_v, m.cand_means) & ~m.seen]
        misses[missed] += 1
        if cfg.delete_misses > 0:
            gone = missed[misses[missed] >= cfg.delete_misses]
            if not cfg.delete_known:
                gone = gone[core.table.ids[gone] < 0]
            to_delete = gone.tolist()
    if cfg.tentative_mode == 'provisional' and cfg.tentative_hits > 1 and len(core.table):
        tab = core.table
        unconfirmed = (tab.ids < 0) & (tab.hits < cfg.tentative_hits) & (
            core._frame_no - tab.born + 1 >= cfg.tentative_window)
        expired = np.flatnonzero(unconfirmed)
        cnt.expired += int(expired.size)
        to_delete.extend(expired.tolist())
    return sorted(set(to_delete), reverse=True)

def _pair_markers(core: SoftCore, fr: Frame, pairs: list[Pair], mu_v: Array
                  ) -> tuple[AssociationPair, ...]:
    """Return the pairs as markers: where each detection puts its landmark."""
    out: list[AssociationPair] = []
    for j, i, d2v in pairs:
        obs_xy = inverse_measurement(mu_v, fr.z[j], core.config.sensor).landmark
        lm = core._fresh.get(i, core.table.means[i])
        out.append(AssociationPair(j, i, int(core.table.ids[i]), d2v,
                                   (float(obs_xy[0]), float(obs_xy[1])),
                                   (float(lm[0]), float(lm[1]))))
    return tuple(out)

def _updates(core: SoftCore, fr: Frame, pairs: list[Pair], cnt: FrameCount) -> Task:
    """One Update per pair, each from the previous reply's μ_v and μ_fi."""
    cfg = core.config
    stamp = fr.stamp_ns
    for n, (j, i, _) in enumerate(pairs):
        mu_f = core._fresh.get(i)
        if mu_f is None:
            r = yield core._channel.request(Read(), stamp, (i,))
            if r.status not in APPLIED:
                cnt.failed += 1
                continue
            mu_f = core._fresh[i]
        try:
            mm = measurement_model(core._mu_v, mu_f, cfg.sensor)
        except ModelError:
            cnt.rejected += 1
            continue
        nxt = (pairs[n + 1][1],) if n + 1 < len(pairs) else ()
        nu_j = innovation(fr.z[j], mm.z)
        R_j = cfg.R_at(mm.z[0])
        Hv, Hf = mm.Hv, mm.Hf
        if cfg.first_estimate_jacobians:
            first = core.table.first
            if math.hypot(*(mu_f - first[i])) > cfg.fej_max_shift:
                first[i] = mu_f                  # re-linearise at the current mean
            try:
                fe = measurement_model(core._lin, first[i], cfg.sensor)
                Hv, Hf = fe.Hv, fe.Hf
            except ModelError:
                pass  # the first estimate sits on the sensor: the latest one is used
        elif cfg.constrained:
            anchor = core.table.first
            if math.hypot(*(mu_f - anchor[i])) > cfg.fej_max_shift:
                anchor[i] = mu_f                 # re-linearise at the current mean
            Hv, Hf = observability_constrained_H(Hv, Hf, core._lin, anchor[i])
        r = yield core._channel.request(Update(i, nu_j, Hv, Hf, R_j), stamp, nxt)
        if r.status in APPLIED:
            cnt.updates += 1
        else:
            cnt.failed += 1

def _augments(core: SoftCore, fr: Frame, new_known: list[tuple[int, int]],
              promote: list[tuple[int, int, Sightings | None]], cnt: FrameCount) -> Task:
    """Augment known unseen ids, then confirmed tentative landmarks.

    Each is initialised from this frame's sighting; a confirmed landmark's earlier
    sightings then update it (:meth:`_deferred_updates`).
    """
    cfg = core.config
    stamp = fr.stamp_ns
    no_sightings: Sightings | None = None
    for j, lid, seen in [*((j, lid, no_sightings) for j, lid in new_known), *promote]:
        inv = inverse_measurement(core._mu_v, fr.z[j], cfg.sensor)
        n_now = len(core.table)
        deferred = seen is not None and seen[0].shape[0] > 0
        R_j = cfg.R_at(fr.z[j, 0])
        r = yield core._channel.request(Augment(lid, inv.landmark, inv.Gv, inv.Gz, R_j),
                                        stamp, (n_now,) if deferred else (), deferred)
        if r.status in APPLIED:
            core.table.append(inv.landmark, lid, core._frame_no)
            if cfg.constrained:
                # the augmentation's G_v (at μ_v) carries the robot's basis at the predicted
                # pose to the landmark's at this anchor: G_v N_v(x̂⁻) = N_f(anchor)
                core.table.first[n_now] = inv.landmark + (core._lin[:2] - core._mu_v[:2])
            cnt.new += 1
            if deferred and seen is not None:
                yield from core._deferred_updates(n_now, seen, r, stamp, cnt)
        elif r.status == Status.CAPACITY:
            core.totals.capacity_refused += 1   # the store is full: drop, keep tracking
        else:
            cnt.failed += 1

def _deletions(core: SoftCore, to_delete: list[int], stamp: int, cnt: FrameCount) -> Task:
    """Delete, highest index first: the store's swap-last leaves the others in place."""
    for i in to_delete:
        r = yield core._channel.request(Delete(i), stamp)
        if r.status in APPLIED:
            core.table.swap_remove(i)
            core._fresh = {}
            cnt.deleted += 1
        else:
            cnt.failed += 1

def _add_totals(core: SoftCore, cnt: FrameCount) -> None:
    t = core.totals
    t.updates += cnt.updates
    t.associated += cnt.associated
    t.rejected += cnt.rejected
    t.new_landmarks += cnt.new
    t.deleted += cnt.deleted
    t.failed_ops += cnt.failed
    t.deferred_updates += cnt.deferred
    t.deferred_refused += cnt.deferred_refused

def deferred_updates(core: SoftCore, i: int, seen: Sightings, reply: Reply, stamp: int,
                      cnt: FrameCount) -> Task:
    """Apply the earlier sightings of landmark ``i``, just augmented, as updates.

    Sighting s was taken from the pose x_s = x_v ⊕ d_s, d_s its pose relative to the
    current robot frame by odometry alone (:class:`TentativeSet`), with covariance P_s.
    It is predicted as γ(x_v ⊕ d_s, f_i), so H_v = ∂γ/∂x_s · ∂(x_v ⊕ d_s)/∂x_v, and the
    odometry noise of d_s is added to the measurement noise:
    R_s = R + J P_s Jᵀ with J = ∂γ/∂x_s · ∂(x_v ⊕ d_s)/∂d_s. A sighting outside the χ²
    gate of the landmark it confirmed is not applied.

    :param core: the soft-core
    :param i: the landmark's feature index
    :param seen: its earlier sightings (:meth:`TentativeSet.sightings`)
    :param reply: the reply to its Augment (reading ``i`` back with its marginals)
    :param stamp: the frame's stamp [ns]
    :param cnt: the frame's counters
    :return: the task: yields the Updates, is sent their replies
    """
    cfg = core.config
    zs, poses, covs = seen
    mu_f = reply.mu_f[0]
    Svf, Sff = reply.Sigma_vf[0], reply.Sigma_ff[0]
    todo = zs.shape[0]
    for q in range(todo):
        x_v = core._mu_v
        x_s = se2_compose(x_v, poses[q])
        try:
            mm = measurement_model(x_s, mu_f, cfg.sensor)
        except ModelError:
            cnt.deferred_refused += 1
            continue
        Ja, Jb = compose_jacobians(x_v, poses[q:q + 1])
        Hv = mm.Hv @ Ja[0]
        HJ = mm.Hv @ Jb
        R_s = cfg.R_at(mm.z[0]) + HJ @ covs[q] @ HJ.T
        R_s = 0.5 * (R_s + R_s.T)
        nu = innovation(zs[q], mm.z)
        B = Hv @ Svf @ mm.Hf.T
        S = Hv @ core._Sigma_vv @ Hv.T + B + B.T + mm.Hf @ Sff @ mm.Hf.T + R_s
        try:
            d2 = float(nu @ np.linalg.solve(S, nu))
        except np.linalg.LinAlgError:
            d2 = math.inf
        if not d2 <= core._gate:
            cnt.deferred_refused += 1
            continue
        more = q + 1 < todo
        Hf = mm.Hf
        if cfg.constrained:
            Hv, Hf = observability_constrained_H(Hv, Hf, core._lin, core.table.first[i])
        r = yield core._channel.request(Update(i, nu, Hv, Hf, R_s), stamp,
                                        (i,) if more else (), more)
        if r.status not in APPLIED:
            cnt.failed += 1
            return
        cnt.updates += 1
        cnt.deferred += 1
        if more:
            mu_f, Svf, Sff = r.mu_f[0], r.Sigma_vf[0], r.Sigma_ff[0]

def _tentative_step(core: SoftCore, fr: Frame, new_obs: list[int], cnt: FrameCount
                    ) -> list[tuple[int, int, Sightings | None]]:
    """Match new sightings with tentative landmarks; return the detections to augment.

    Sightings and tentative landmarks are compared in the robot frame, where their only
    relative error is the measurement noise and the odometry between them (the robot's
    absolute uncertainty is common to both). Each detection to augment comes with the
    earlier sightings of its tentative landmark (None when there are none).
    """
    cfg = core.config
    promote: list[tuple[int, int, Sightings | None]] = []
    if new_obs:
        if cfg.tentative_hits == 1 or cfg.tentative_mode == 'provisional':
            promote = [(j, -1, None) for j in new_obs]
            cnt.created += len(new_obs) if cfg.tentative_hits > 1 else 0
        else:
            origin = np.zeros(3)
            P = np.empty((len(new_obs), 2))
            C = np.empty((len(new_obs), 2, 2))
            for q, j in enumerate(new_obs):
                inv = inverse_measurement(origin, fr.z[j], cfg.sensor)
                P[q] = inv.landmark
                C[q] = inv.Gz @ cfg.R_at(fr.z[j, 0]) @ inv.Gz.T
            d2 = core.tentative.distances(P, C)
            match = nearest_neighbour(d2, core._gate).assignment
            done = np.zeros(len(core.tentative), dtype=np.bool_)
            for q, j in enumerate(new_obs):
                a = int(match[q])
                if a >= 0:
                    if core.tentative.hits[a] + 1 >= cfg.tentative_hits:
                        done[a] = True
                        promote.append((j, -1, core.tentative.sightings(a)))
                    core.tentative.fuse(a, P[q], C[q], fr.z[j])
                else:
                    core.tentative.add(P[q], C[q], core._frame_no, fr.z[j])
                    done = np.append(done, False)
                    cnt.created += 1
            core.tentative.remove(done)
    old = (core._frame_no - core.tentative.first + 1) >= cfg.tentative_window
    cnt.expired += core.tentative.remove(old & (core.tentative.hits < cfg.tentative_hits))
    return promote
