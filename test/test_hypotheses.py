"""The multi-hypothesis manager (softcore/hypotheses.py) against the single soft-core."""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ekf_fpga_slam.accelerator.config import AcceleratorConfig
from ekf_fpga_slam.accelerator.machine import Accelerator
from ekf_fpga_slam.errors import ConfigError, StampOrderError, StateError
from ekf_fpga_slam.evaluation.softcore_world import config_for, make_world
from ekf_fpga_slam.protocol import Branch, Drop, Reply, Request, Status
from ekf_fpga_slam.reference import ReferenceAccelerator
from ekf_fpga_slam.softcore.association import Association, chi2_gate, nearest_neighbour
from ekf_fpga_slam.softcore.core import SoftCore
from ekf_fpga_slam.softcore.hypotheses import (
    HypothesisManager,
    MultiConfig,
    alternatives,
    frame_ll,
    frame_terms,
)

WORLD: dict[str, Any] = dict(n_landmarks=40, size=(16.0, 10.0), duration=12.0, miss=0.1,
                             clutter=0.5, close_pairs=4, close_dist=0.1, seed=3)


class _Ref:
    """A reference accelerator that does not keep its request log (copied every frame)."""

    def __init__(self, ref: ReferenceAccelerator) -> None:
        self.ref = ref
        self.max_hypotheses = ref.max_hypotheses

    def handle(self, request: Request) -> Reply:
        out = self.ref.handle(request)
        self.ref.requests.clear()
        return out


def _run(driver: SoftCore | HypothesisManager, handle: Any, world: Any
         ) -> list[np.ndarray]:
    poses = []
    for ev in world.events:
        if ev[0] == 'odom':
            driver.on_odom(ev[1], ev[2], ev[3])
        else:
            driver.on_frame(ev[1], ev[2], ev[3])
        while (req := driver.next_request()) is not None:
            driver.on_reply(handle(req))
        poses.extend(e.mu_v for e in driver.take_estimates())
    return poses


def test_config_errors() -> None:
    with pytest.raises(ConfigError, match='max_hypotheses must be an integer >= 1, not 0'):
        MultiConfig(max_hypotheses=0)
    with pytest.raises(ConfigError, match=r'ratio must be a finite number > 1, not 1\.0'):
        MultiConfig(ratio=1.0)
    with pytest.raises(ConfigError, match=r'prune must be in \(0, 1\), not 1\.0'):
        MultiConfig(prune=1.0)


def test_terms_and_likelihood() -> None:
    gate = chi2_gate(0.99)
    S = np.array([np.eye(2), 4.0 * np.eye(2)])
    d2 = np.array([[1.0, 2.0], [np.inf, 3.0]])
    L, unpaired = frame_terms(d2, S, gate)
    ld = np.log(np.linalg.det(2.0 * math.pi * S))
    assert L[0, 1] == pytest.approx(-1.0 - 0.5 * ld[1])
    assert L[1, 0] == -np.inf
    assert unpaired[1] == pytest.approx(-0.5 * gate - 0.5 * ld[1])   # nearest: candidate 1
    assert frame_ll(np.array([0, -1]), L, unpaired) == pytest.approx(L[0, 0] + unpaired[1])


def test_alternatives_offer_the_second_candidate_and_a_new_landmark() -> None:
    gate = chi2_gate(0.99)
    S = np.array([np.eye(2), np.eye(2), np.eye(2)])
    # detection 0 between candidates 0 and 1; detection 1 near candidate 2 only but not
    # clearly (d² = 7 of a gate of 9.2); detection 2 far from everything
    d2 = np.array([[1.0, 1.5, 50.0], [50.0, 50.0, 7.0], [60.0, 60.0, 60.0]])
    base = Association(np.array([0, 2, -1]), np.array([1.0, 7.0, np.inf]),
                       d2.min(axis=1), 8.0)
    L, unpaired = frame_terms(d2, S, gate)
    alts = alternatives(base, d2, L, unpaired, gate, None, 10.0, 8)
    got = {tuple(a.assoc.assignment.tolist()) for a in alts}
    assert (1, 2, -1) in got            # detection 0 to its second candidate
    assert (0, -1, -1) in got           # detection 1 as a new landmark
    new = next(a for a in alts if tuple(a.assoc.assignment.tolist()) == (0, -1, -1))
    assert math.isinf(new.assoc.min_d2[1]) and new.assoc.min_d2[0] == 1.0
    assert [a.ll for a in alts] == sorted((a.ll for a in alts), reverse=True)
    # a clear frame has no alternative
    clear = np.array([[0.1, 60.0], [60.0, 0.2]])
    b2 = Association(np.array([0, 1]), np.array([0.1, 0.2]), clear.min(axis=1), 0.3)
    L2, u2 = frame_terms(clear, S[:2], gate)
    assert alternatives(b2, clear, L2, u2, gate, None, 10.0, 8) == []


def _second_options(base: Association, d2: np.ndarray, L: np.ndarray, unpaired: np.ndarray,
                    gate: float, usable: np.ndarray | None, ratio: float
                    ) -> list[tuple[int, int]]:
    """The rule of alternatives() option by option: (detection, its second option or −1)."""
    ok = d2 <= gate
    if usable is not None:
        ok &= usable[None, :]
    a0 = base.assignment
    taken = set(a0[a0 >= 0].tolist())
    out = []
    for j in range(d2.shape[0]):
        cur = int(a0[j])
        here = float(L[j, cur]) if cur >= 0 else float(unpaired[j])
        opts = [(float(unpaired[j]), -1)] if cur >= 0 else []
        opts += [(float(L[j, c]), c) for c in np.flatnonzero(ok[j]).tolist()
                 if c != cur and c not in taken]
        if opts and here - max(opts)[0] < math.log(ratio):
            out.append((j, max(opts)[1]))
    return out


@settings(max_examples=200, deadline=None)
@given(k=st.integers(1, 6), m=st.integers(0, 6), seed=st.integers(0, 2 ** 31 - 1),
       ties=st.booleans(), some_unusable=st.booleans())
def test_alternatives_follow_the_option_by_option_rule(k: int, m: int, seed: int, ties: bool,
                                                       some_unusable: bool) -> None:
    """Each ambiguous detection's best other option alone, and all of them together, each
    scored by frame_ll; equal options resolved to the highest candidate, a new landmark
    last (coarse d² values make ties)."""
    rng = np.random.default_rng(seed)
    gate = chi2_gate(0.99)
    d2 = rng.uniform(0.0, 14.0, (k, m))
    if ties:
        d2 = np.round(d2)
    d2[rng.random((k, m)) < 0.2] = np.inf
    S = np.tile(np.eye(2), (m, 1, 1)) * (1.0 if ties else rng.uniform(0.5, 2.0, (m, 1, 1)))
    usable = rng.random(m) < 0.7 if some_unusable else None
    base = nearest_neighbour(d2, gate, usable)
    L, unpaired = frame_terms(d2, S, gate)
    got = alternatives(base, d2, L, unpaired, gate, usable, 10.0, 8)
    changes = _second_options(base, d2, L, unpaired, gate, usable, 10.0)
    expect = []
    for group in [[c] for c in changes] + ([changes] if len(changes) > 1 else []):
        a = base.assignment.copy()
        for j, c in group:
            a[j] = c
        used = a[a >= 0].tolist()
        ll = frame_ll(a, L, unpaired)
        if len(used) == len(set(used)) and \
                (frame_ll(base.assignment, L, unpaired) - ll) / len(group) < math.log(10.0):
            expect.append((ll, a.tolist(), [j for j, c in group if c < 0]))
    expect.sort(key=lambda e: -e[0])
    assert [(x.ll, x.assoc.assignment.tolist()) for x in got] == [e[:2] for e in expect]
    for x, (_, a, new) in zip(got, expect, strict=True):
        rows = np.arange(k)
        chosen = np.where(np.array(a) >= 0, d2[rows, np.maximum(a, 0)], np.inf)
        np.testing.assert_array_equal(x.assoc.d2, chosen)
        assert np.isinf(x.assoc.min_d2[new]).all()
        keep = np.setdiff1d(rows, new)
        np.testing.assert_array_equal(x.assoc.min_d2[keep], base.min_d2[keep])


def _accelerator(kind: str, cfg: Any, k: int) -> Any:
    if kind == 'reference':
        return _Ref(ReferenceAccelerator(cfg.mu_v0, cfg.Sigma_vv0, max_hypotheses=k))
    return Accelerator(AcceleratorConfig(capacity=160, backend=kind), cfg.mu_v0, cfg.Sigma_vv0,
                       accel_epoch=1, max_hypotheses=k)


KINDS = ['reference', 'emulate', 'host']


@pytest.mark.parametrize('kind', KINDS)
def test_one_hypothesis_is_the_single_soft_core(kind: str) -> None:
    world = make_world(**WORLD)
    cfg = config_for(WORLD)
    core = SoftCore(cfg, epoch=1)
    single = _run(core, _accelerator(kind, cfg, 1).handle, world)
    mgr = HypothesisManager(cfg, _accelerator(kind, cfg, 1), MultiConfig(max_hypotheses=1),
                            epoch=1)
    multi = _run(mgr, mgr.handle, world)
    assert len(multi) == len(single)
    np.testing.assert_array_equal(np.array(multi), np.array(single))
    assert mgr.stats.branches == 0 and len(mgr.hypotheses) == 1


@pytest.mark.parametrize('kind', KINDS)
def test_branches_stay_within_the_cap_and_publish_the_best(kind: str) -> None:
    world = make_world(**WORLD)
    cfg = config_for(WORLD)
    acc = _accelerator(kind, cfg, 3)
    mgr = HypothesisManager(cfg, acc, MultiConfig(max_hypotheses=3, ratio=10.0), epoch=1)
    poses = _run(mgr, mgr.handle, world)
    n_inputs = sum(1 for _ in world.events)
    assert len(poses) == n_inputs
    st = mgr.stats
    assert st.branches > 0 and st.ambiguous > 0 and st.copies > 0 and st.drops > 0
    assert 1 <= len(mgr.hypotheses) <= 3 and st.max_alive <= 3
    best = mgr.best
    assert best.score == 0.0 and all(h.score <= 0.0 for h in mgr.hypotheses)
    np.testing.assert_array_equal(poses[-1], best.core.mu_v)
    truth = world.truth[max(world.truth)]
    assert math.hypot(*(best.core.mu_v[:2] - truth[:2])) < 0.5
    v = mgr.values()
    assert v['hypotheses'] == str(len(mgr.hypotheses)) and int(v['branches']) == st.branches
    # every hypothesis' soft-core follows its own slot of the one accelerator
    mgr.flush()                   # the odometry composed since the last frame
    while (req := mgr.next_request()) is not None:
        mgr.on_reply(mgr.handle(req))
    slots = sorted(h.slot for h in mgr.hypotheses)
    assert len(set(slots)) == len(slots) and 0 in slots
    if isinstance(acc, Accelerator):
        assert acc.live_hypotheses == tuple(slots)
        for h in mgr.hypotheses:
            acc.select(h.slot)
            np.testing.assert_allclose(acc.pose()[0], h.core.mu_v, rtol=0, atol=1e-12)
            assert acc.n_features == h.core.n_features
    else:
        live = [i for i, e in enumerate(acc.ref.slots) if e is not None]
        assert live == slots
        for h in mgr.hypotheses:
            e = acc.ref.slots[h.slot]
            np.testing.assert_allclose(e.mu_v, h.core.mu_v, rtol=0, atol=1e-12)
            assert e.n_features == h.core.n_features


def test_the_accelerator_must_have_the_slots() -> None:
    cfg = config_for(WORLD)
    with pytest.raises(ConfigError, match='the accelerator must have >= 4 hypothesis slots '
                                          r'\(max_hypotheses\), not 2'):
        HypothesisManager(cfg, _accelerator('reference', cfg, 2), MultiConfig(max_hypotheses=4))


def test_inputs_are_queued_and_checked_as_a_soft_core_does() -> None:
    world = make_world(**WORLD)
    cfg = config_for(WORLD)
    mgr = HypothesisManager(cfg, _accelerator('reference', cfg, 2),
                            MultiConfig(max_hypotheses=2), epoch=1)
    ev = next(e for e in world.events if e[0] == 'frame')
    mgr.on_frame(ev[1], ev[2], ev[3])
    mgr.on_odom(ev[1], 0.0, 0.0)            # queued behind the frame
    assert mgr.queued == 2 and not mgr.idle
    with pytest.raises(StampOrderError, match='must be >= the last input stamp'):
        mgr.on_odom(ev[1] - 1, 0.0, 0.0)
    with pytest.raises(StateError, match=r'xyz must have shape \(k, 3\)'):
        mgr.on_frame(ev[1], np.zeros(3))
    assert mgr.queued == 2                   # nothing queued by a refused input
    mgr.run_with(mgr.handle)
    assert mgr.idle and mgr.queued == 0 and mgr.processed == 2
    assert [e.stamp_ns for e in mgr.take_estimates()] == [ev[1], ev[1]]
    for e in world.events:
        if e[0] == 'frame' and e[1] > ev[1]:
            mgr.on_frame(e[1], e[2], e[3])
            break
    req = mgr.next_request()
    assert req is not None and mgr.outstanding is req and mgr.next_request() is None
    with pytest.raises(StateError, match='snapshot must be taken between inputs'):
        mgr.snapshot()
    mgr.on_reply(mgr.handle(req))
    mgr.run_with(mgr.handle)
    assert mgr.processed == 3 and len(mgr.take_estimates()) == 1
    with pytest.raises(ConfigError, match='config must be a MultiConfig'):
        HypothesisManager(cfg, _accelerator('reference', cfg, 2),
                          4)  # type: ignore[arg-type]


@pytest.mark.parametrize('backend', ['emulate', 'host'])
def test_the_pipeline_runs_the_hypotheses_on_one_accelerator(backend: str) -> None:
    from ekf_fpga_slam.bags.sim import SimConfig, simulate
    from ekf_fpga_slam.evaluation.pipeline import run_pipeline

    w = simulate(SimConfig(landmarks=20, duration=8.0, seed=3, unknown_ids=True))
    data = w.to_input_bag()
    params = {**w.params(), 'capacity': 60, 'backend': backend}
    single = run_pipeline(data, params)
    one = run_pipeline(data, params, multi=MultiConfig(max_hypotheses=1))
    np.testing.assert_array_equal(one.estimates.poses.poses, single.estimates.poses.poses)
    np.testing.assert_array_equal(one.estimates.final_map.xy, single.estimates.final_map.xy)
    # the same work but the start-up Reset, which the manager answers before the drive
    assert one.ops == single.ops - 1
    assert 0.0 < single.emulated_s - one.emulated_s < 1e-6
    four = run_pipeline(data, params, multi=MultiConfig(max_hypotheses=4, ratio=10.0))
    rec = four.estimates.diagnostics[-1]
    assert rec.name == 'pipeline: hypotheses' and int(rec.values['frames']) == len(data.frames)
    assert len(four.estimates.poses.stamps) == len(single.estimates.poses.stamps)
    assert four.emulated_s >= single.emulated_s


def test_one_sequence_reaches_the_accelerator() -> None:
    world = make_world(**WORLD)
    cfg = config_for(WORLD)
    ref = _accelerator('reference', cfg, 3)
    seen: list[tuple[Request, Reply]] = []

    class _Log:
        max_hypotheses = 3

        def handle(self, request: Request) -> Reply:
            reply = ref.handle(request)
            seen.append((request, reply))
            return reply

    mgr = HypothesisManager(cfg, _Log(), MultiConfig(max_hypotheses=3, ratio=10.0), epoch=5)
    _run(mgr, mgr.handle, world)
    assert [r.seq for r, _ in seen] == list(range(1, len(seen) + 1))
    assert {r.epoch for r, _ in seen} == {5}
    assert all(rep.status == Status.OK for _, rep in seen)
    assert all(0 <= r.hypothesis < 3 for r, _ in seen)
    ops = [type(r.op) for r, _ in seen]
    assert ops.count(Branch) == mgr.stats.copies > 0 and ops.count(Drop) == mgr.stats.drops
    assert all(r.op.slot != 0 for r, _ in seen if isinstance(r.op, Drop))
    # the manager's own requests belong to the input they follow (per-input accounting)
    for i, (r, _) in enumerate(seen):
        if isinstance(r.op, Branch | Drop):
            assert r.stamp_ns == seen[i - 1][0].stamp_ns > 0
    # a reply that answers nothing in flight is ignored
    stale = seen[-1][1]
    assert not mgr.on_reply(stale)


# -- over a link: what softcore_node relies on ------------------------------------------------
def _drive_until(mgr: HypothesisManager, acc: Any, events: Any, stop: Any) -> int:
    """Feed inputs, each run to its end, until ``stop()``; return the inputs fed."""
    for n, ev in enumerate(events):
        if ev[0] == 'odom':
            mgr.on_odom(ev[1], ev[2], ev[3])
        else:
            mgr.on_frame(ev[1], ev[2], ev[3])
        mgr.run_with(acc.handle)
        if stop():
            return n + 1
    return len(events)


def test_over_a_link_the_manager_is_the_in_process_one_and_resumes_from_snapshots() -> None:
    import random

    from ekf_fpga_slam.softcore.local_maps import published_map
    world = make_world(**WORLD)
    cfg = config_for(WORLD)
    mc = MultiConfig(max_hypotheses=3, ratio=10.0)
    clean_acc = _accelerator('emulate', cfg, 3)
    clean = HypothesisManager(cfg, clean_acc, mc, epoch=1)
    want = _run(clean, clean.handle, world)
    assert clean.stats.branches > 0
    rng = random.Random(4)
    acc = _accelerator('emulate', cfg, 3)
    snap: list[tuple[bytes, int, int]] = []

    def watch(m: HypothesisManager) -> HypothesisManager:
        def take() -> None:
            if rng.random() < 0.3:
                snap[:] = [(m.snapshot(), m.processed, len(m.hypotheses))]
        m.on_input_done = take
        return m

    # select_best: each input ends addressing the best slot (extra Reads, the same estimates)
    mgr = watch(HypothesisManager(cfg, None, mc, epoch=1, select_best=True))
    events = world.events
    poses: list[np.ndarray] = []
    i = 0
    alive_at_kill: list[int] = []
    while i < len(events):
        ev = events[i]
        i += 1
        if ev[0] == 'odom':
            mgr.on_odom(ev[1], ev[2], ev[3])
        else:
            mgr.on_frame(ev[1], ev[2], ev[3])
        killed = False
        while (req := mgr.next_request()) is not None:
            reply = acc.handle(req)
            if snap and rng.random() < 0.02:          # killed: the reply is lost with it
                data, n, alive = snap[0]
                mgr = watch(HypothesisManager.from_snapshot(data, cfg, mc, select_best=True))
                alive_at_kill.append(alive)
                del poses[n:]
                i = n
                killed = True
                break
            mgr.on_reply(reply)
        if not killed:
            poses.extend(e.mu_v for e in mgr.take_estimates())
    assert len(alive_at_kill) >= 3 and max(alive_at_kill) > 1
    np.testing.assert_array_equal(np.array(poses), np.array(want))
    assert mgr.stats.branches == clean.stats.branches and mgr.stats.collapses == 0
    assert acc.active_hypothesis == mgr.best.slot
    clean_acc.select(clean.best.slot)
    for a, b in zip(published_map(acc), published_map(clean_acc), strict=True):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(StateError, match='must be a multi-hypothesis snapshot, not unreadable'):
        HypothesisManager.from_snapshot(b'x', cfg, mc)
    single = SoftCore(cfg)
    single.run_with(_accelerator('emulate', cfg, 1).handle)
    with pytest.raises(StateError, match=r'not SoftCore \(a single-hypothesis session'):
        HypothesisManager.from_snapshot(single.snapshot(), cfg, mc)
    with pytest.raises(StateError, match='same multi-hypothesis settings'):
        HypothesisManager.from_snapshot(mgr.snapshot(), cfg, MultiConfig(max_hypotheses=2))


def test_a_resync_and_a_map_reset_collapse_to_the_best_hypothesis_in_slot_0() -> None:
    world = make_world(**WORLD)
    cfg = config_for(WORLD)
    acc = _accelerator('emulate', cfg, 3)
    mgr = HypothesisManager(cfg, acc, MultiConfig(max_hypotheses=3, ratio=10.0), epoch=1)
    n = _drive_until(mgr, acc, world.events, lambda: len(mgr.hypotheses) > 1)
    assert len(mgr.hypotheses) > 1 and mgr.idle
    best = mgr.best.uid
    old = mgr.epoch
    assert mgr.resync() != old and mgr.last_reply_kind == 'collapse'
    assert [h.uid for h in mgr.hypotheses] == [best] and mgr.hypotheses[0].slot == 0
    req = mgr.next_request()
    assert req is not None and req.seq == 1 and req.epoch == mgr.epoch
    mgr.on_reply(acc.handle(req))
    mgr.run_with(acc.handle)
    assert acc.live_hypotheses == (0,) and mgr.stats.collapses == 1
    assert mgr.totals.resyncs == 1
    assert 'contradicted the request in flight twice' in mgr.last_collapse
    events = world.events[n:]
    k = _drive_until(mgr, acc, events, lambda: len(mgr.hypotheses) > 1)
    assert len(mgr.hypotheses) > 1           # branched again: now the map is reset
    acc.service_reset()
    _drive_until(mgr, acc, events[k:k + 5], lambda: False)
    assert mgr.stats.collapses == 2 and 'accelerator map was reset' in mgr.last_collapse
    assert mgr.processed == n + k + 5 and mgr.idle


def test_a_duplicate_reply_leaves_the_request_in_flight_for_its_resend() -> None:
    from ekf_fpga_slam.errors import ProtocolError
    from ekf_fpga_slam.softcore.hypotheses import _renumbered
    world = make_world(**WORLD)
    cfg = config_for(WORLD)
    acc = _accelerator('emulate', cfg, 2)
    mgr = HypothesisManager(cfg, acc, MultiConfig(max_hypotheses=2), epoch=1)
    req = None
    for ev in world.events:
        (mgr.on_odom if ev[0] == 'odom' else mgr.on_frame)(ev[1], ev[2], ev[3])
        if (req := mgr.next_request()) is not None:
            break
    assert req is not None
    done = mgr.processed
    reply = acc.handle(req)
    with pytest.raises(ProtocolError, match='not DUPLICATE'):
        mgr.on_reply(_renumbered(reply, status=Status.DUPLICATE))
    assert mgr.outstanding is req
    assert mgr.on_reply(acc.handle(req))         # the resend, answered from the cache
    assert acc.answered_resend and mgr.outstanding is None
    mgr.run_with(acc.handle)
    assert mgr.processed == done + 1


def test_a_filter_restart_collapses_then_runs_from_the_initial_pose() -> None:
    world = make_world(**WORLD)
    cfg = config_for(WORLD)
    acc = _accelerator('emulate', cfg, 3)
    mgr = HypothesisManager(cfg, acc, MultiConfig(max_hypotheses=3, ratio=10.0), epoch=1)
    n = _drive_until(mgr, acc, world.events, lambda: len(mgr.hypotheses) > 1)
    mgr.take_estimates()
    mgr.restart()                  # a clock jump back: the inputs start again
    assert mgr.queued == 0
    _drive_until(mgr, acc, world.events[:n], lambda: False)
    assert mgr.restarts == 1 and mgr.stats.collapses == 1
    assert 'the filter restarts' in mgr.last_collapse and mgr.processed == 2 * n
    fresh_acc = _accelerator('emulate', cfg, 3)
    fresh = HypothesisManager(cfg, fresh_acc, MultiConfig(max_hypotheses=3, ratio=10.0),
                              epoch=1)
    _drive_until(fresh, fresh_acc, world.events[:n], lambda: False)
    np.testing.assert_array_equal(mgr.take_estimates()[-1].mu_v,
                                  fresh.take_estimates()[-1].mu_v)


@pytest.fixture(scope='module')
def undisturbed() -> list[np.ndarray]:
    """The poses of WORLD with three hypotheses (ratio 10), in process."""
    cfg = config_for(WORLD)
    clean = HypothesisManager(cfg, _accelerator('emulate', cfg, 3),
                              MultiConfig(max_hypotheses=3, ratio=10.0), epoch=1)
    return _run(clean, clean.handle, make_world(**WORLD))


@pytest.mark.parametrize(('at', 'rebuilt'), [(500, '3 of 3 hypotheses rebuilt'),
                                             (900, 'no hypothesis descends')])
def test_a_restarted_accelerator_is_re_sent_what_rebuilds_the_hypotheses_of_slot_0(
        tmp_path: Path, undisturbed: list[np.ndarray], at: int, rebuilt: str) -> None:
    """Checkpoints hold slot 0 only: the logged requests after the restored one rebuild the
    hypotheses that descend from it (all of them at request 500: the run is undisturbed);
    with none (900) the manager collapses and re-syncs, the input in progress abandoned."""
    from ekf_fpga_slam.accelerator.machine import open_checkpoints
    world = make_world(**WORLD)
    cfg = config_for(WORLD)

    def accelerator() -> Accelerator:
        return Accelerator(AcceleratorConfig(capacity=160, backend='emulate'), cfg.mu_v0,
                           cfg.Sigma_vv0, max_hypotheses=3, checkpoint_every_ops=40,
                           checkpoints=open_checkpoints(tmp_path, 3))

    acc = accelerator()
    mgr = HypothesisManager(cfg, None, MultiConfig(max_hypotheses=3, ratio=10.0), epoch=1)
    poses: list[np.ndarray] = []
    sent = 0
    for ev in world.events:
        (mgr.on_odom if ev[0] == 'odom' else mgr.on_frame)(ev[1], ev[2], ev[3])
        while (req := mgr.next_request()) is not None:
            reply = acc.handle(req)
            sent += 1
            if sent == at:                  # it restarts: the reply is lost, the resend
                alive = len(mgr.hypotheses)  # is out of order
                acc = accelerator()
                assert acc.restored is not None and acc.last_applied < req.seq
                reply = acc.handle(req)
                assert reply.status == Status.OUT_OF_ORDER and mgr.on_reply(reply)
                assert alive > 1 and rebuilt in mgr.last_collapse, mgr.last_collapse
                continue
            mgr.on_reply(reply)
        poses.extend(e.mu_v for e in mgr.take_estimates())
    assert mgr.totals.replay_mismatches == 0
    if 'descends' in rebuilt:
        assert mgr.stats.collapses == 1 and mgr.totals.resyncs == 1
        assert len(poses) == len(undisturbed) - 1
    else:
        assert mgr.stats.collapses == 0 and mgr.totals.replayed_ops > 0
        np.testing.assert_array_equal(np.array(poses), np.array(undisturbed))
