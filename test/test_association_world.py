"""Robustness of association on synthetic worlds: unknown ids, clutter, misses, close pairs.

The small worlds run in make test; the 500-landmark target run is ``slow`` (--run-slow).
ATE is compared as the mean over seeds: a single trajectory's ATE varies by a factor of two
between noise realisations, so a per-run ratio would test luck, not association.
"""
from __future__ import annotations

import numpy as np
import pytest

from ekf_fpga_slam.evaluation.softcore_world import ate, config_for, drive, make_world, map_quality
from ekf_fpga_slam.reference import ReferenceAccelerator
from ekf_fpga_slam.softcore.core import SoftCore

SMALL = dict(n_landmarks=60, size=(24.0, 16.0), duration=80.0, miss=0.1, clutter=0.5,
             close_pairs=4, close_dist=0.1)


def clutter_fraction(world):
    frames = [ev for ev in world.events if ev[0] == 'frame']
    total = sum(len(ev[4]) for ev in frames)
    return sum(int((ev[4] < 0).sum()) for ev in frames) / max(total, 1)


@pytest.mark.parametrize('use_jcbb', [False, True])
def test_small_worlds_no_duplicates_and_ate_close_to_known_ids(use_jcbb):
    """Unknown ids with clutter, misses and close pairs: a clean map, and the pose as good.

    The default tentative mode ('softcore': held in the soft-core until the 2nd sighting,
    whose earlier sightings then update the filter) is the one measured for ATE; 'provisional'
    is checked for a clean map. Spurious estimates are counted as ``evaluate`` counts them.
    """
    known, unknown = [], []
    for seed in (1, 2, 3):
        kw = dict(SMALL, seed=seed)
        world = make_world(**kw)
        assert 0.03 < clutter_fraction(world) < 0.12
        config = config_for(kw, use_jcbb=use_jcbb)
        ref = drive(world, config, known_ids=True, drop_clutter=True)
        run = drive(world, config)
        q = map_quality(run, world)
        qk = map_quality(ref, world)
        # JCBB once left an estimate between the two landmarks of a close pair (0.1 m apart,
        # < 3σ of the sensor), within 3σ of both: allowed on close pairs only, and reported.
        assert q.duplicated <= (SMALL['close_pairs'] if use_jcbb else 0), q
        assert q.mapped >= min(0.9 * q.true_observed, qk.mapped - 2), (q, qk)
        assert q.unmatched <= qk.unmatched + max(1, 0.02 * q.estimates), (q, qk)
        assert run.core.totals.associated > 0.8 * ref.core.totals.updates
        assert run.core.totals.deferred_updates >= 0.8 * run.core.totals.new_landmarks
        if use_jcbb:
            assert run.core.totals.frames > 0 and run.core.last_stats.jcbb_nodes >= 0
        else:
            prov = drive(world, config_for(kw, tentative_mode='provisional'))
            qp = map_quality(prov, world)
            assert qp.duplicated == 0, qp
            assert qp.unmatched <= qk.unmatched + max(3, 0.05 * qp.estimates), qp
        known.append(ate(ref))
        unknown.append(ate(run))
    assert np.mean(unknown) <= 1.25 * np.mean(known), (known, unknown)


def test_clutter_never_enters_the_map_without_confirmation():
    # Pure clutter, a fresh random point every frame: nothing is ever confirmed.
    kw = dict(n_landmarks=0, size=(20.0, 10.0), duration=20.0, clutter=2.0, seed=9)
    world = make_world(**kw)
    run = drive(world, config_for(kw, tentative_hits=3, tentative_window=4))
    assert run.core.n_features == 0
    s = run.core.totals
    assert s.new_landmarks == 0 and s.rejected + s.associated == 0
    assert len(run.core.tentative) <= 2.0 * 4 * 3


def test_stats_account_for_every_detection():
    kw = dict(SMALL, seed=4, duration=30.0)
    world = make_world(**kw)
    config = config_for(kw)
    core = SoftCore(config, epoch=1)
    h = ReferenceAccelerator(config.mu_v0, config.Sigma_vv0, dense=False)
    for ev in world.events:
        if ev[0] == 'odom':
            core.on_odom(*ev[1:])
            continue
        core.on_frame(ev[1], ev[2], ev[3])
        core.run_with(h)
        s = core.last_stats
        # Every detection is associated, rejected, or a sighting of a new landmark: the
        # sightings start tentative landmarks or confirm them (then augmented).
        sightings = s.observations - s.associated - s.rejected
        assert sightings >= s.tentative_created + s.new_landmarks
        assert s.tentative == len(core.tentative)
        assert s.updates == s.associated + s.deferred
        assert s.n_features == core.n_features
        assert len(core.last_pairs) == s.associated
        for p in core.last_pairs:
            assert p.d2 <= 9.22
            assert np.hypot(p.observed[0] - p.landmark[0], p.observed[1] - p.landmark[1]) < 1.0


@pytest.mark.slow
def test_target_500_landmarks_unknown_ids_clutter_misses():
    """The association design goal in the default mode: ≥ 95 % mapped, ≤ 2 % spurious (counted as
    ``evaluate`` counts them), ATE within 25 % of known ids (docs/results/association.md)."""
    kw = dict(n_landmarks=500, size=(60.0, 40.0), duration=560.0, miss=0.1, clutter=0.6,
              seed=500)
    world = make_world(**kw)
    frac = clutter_fraction(world)
    config = config_for(kw)
    ref = drive(world, config, known_ids=True, drop_clutter=True)
    run = drive(world, config)
    q = map_quality(run, world)
    print(f'\nclutter {frac:.3f} known ATE {ate(ref):.4f} unknown ATE {ate(run):.4f} {q}')
    print(run.core.totals)
    assert 0.04 < frac < 0.07
    assert q.mapped >= 0.95 * q.true_observed
    assert q.unmatched <= 0.02 * q.estimates
    assert q.spurious <= 0.02 * q.estimates
    assert q.duplicated <= 2        # measured: 1 (in the 2 % above, as evaluate counts it)
    assert ate(run) <= 1.25 * ate(ref)
