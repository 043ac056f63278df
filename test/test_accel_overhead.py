"""The emulator's fast paths (memoised schedules, traffic and reports) change no figure."""
from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest
from conftest import per_update
from hypothesis import given, settings
from hypothesis import strategies as st
from test_accel_pe import _ops

from ekf_fpga_slam.accelerator import emulate
from ekf_fpga_slam.accelerator.backend import charge
from ekf_fpga_slam.accelerator.config import AcceleratorConfig
from ekf_fpga_slam.accelerator.machine import Accelerator
from ekf_fpga_slam.accelerator.pe import apply_literal, schedule_for
from ekf_fpga_slam.accelerator.schedule import (
    Schedule,
    augment_schedule,
    delete_schedule,
    predict_schedule,
    read_schedule,
    reset_schedule,
    update_schedule,
)
from ekf_fpga_slam.accelerator.store import BankedStore, BankMap, Ref, idx, is_frozen
from ekf_fpga_slam.accelerator.timing import step_refs, time_schedule, timing_key
from ekf_fpga_slam.errors import CapacityError, StateError
from ekf_fpga_slam.protocol import Augment, Delete, Predict, Read, Reset, Update

CONFIGS = {
    'a': AcceleratorConfig(capacity=0),
    'b': AcceleratorConfig(pes=3, buffer=2, banks=2, schedule='reuse', capacity=0),
    'c': AcceleratorConfig(pes=1, buffer=16, banks=5, precision='float64', capacity=0),
}

#: figures of the timing model before the fast paths existed (m = 203, i.e. n = 100):
#: (config, schedule, cycles, FLOPs, read bytes per bank, write bytes per bank); config b's
#: update (j = 2 < L_add = 3) since counts the ADD stalls of each block exactly
#: (``timing.block_slots``, checked by executing the schedule in test_accel_checks.py)
BEFORE = [
    ('a', 'predict', 541, 3099, (608, 620, 620, 588), (1220, 1220, 1220, 1188)),
    ('a', 'update0', 28490, 174227, (44080, 43256, 65980, 65928),
     (42024, 41220, 42032, 42000)),
    ('a', 'update37', 28490, 174227, (44028, 43276, 66024, 65916),
     (42024, 41220, 42032, 42000)),
    ('a', 'augment', 455, 2078, (608, 620, 620, 588), (844, 812, 792, 824)),
    ('a', 'delete', 406, 0, (776, 812, 836, 800), (828, 788, 788, 820)),
    ('a', 'read', 14, 0, (56, 44, 52, 40), (0, 0, 0, 0)),
    ('a', 'reset', 6, 0, (0, 0, 0, 0), (24, 12, 12, 0)),
    ('b', 'update99', 65668, 170573, (169716, 168892), (84048, 83228)),
    ('b', 'delete', 808, 0, (1616, 1608), (1616, 1608)),
    ('c', 'predict', 2248, 3099, (896, 1024, 1112, 984, 856),
     (1880, 1984, 2072, 1944, 1816)),
    ('c', 'update37', 92812, 174227, (70624, 69160, 93808, 93656, 69016),
     (67488, 65984, 67696, 67568, 65816)),
    ('c', 'update99', 92812, 174227, (70520, 69272, 93952, 93632, 68888),
     (67488, 65984, 67696, 67568, 65816)),
    ('c', 'read', 18, 0, (144, 56, 72, 48, 64), (0, 0, 0, 0, 0)),
]


def _named(name: str, cfg: AcceleratorConfig, m: int = 203) -> Schedule:
    j = cfg.buffer
    if name.startswith('update'):
        return update_schedule(m, int(name[6:]), j, cfg.schedule)
    return {'predict': lambda: predict_schedule(m, j),
            'augment': lambda: augment_schedule(m, j),
            'delete': lambda: delete_schedule(m, 10),
            'read': lambda: read_schedule(m, (3, 20, 99), True),
            'reset': reset_schedule}[name]()


def _fresh(sched: Schedule) -> Schedule:
    """A deep copy over writable index arrays and without a key: nothing is memoised."""
    out = dataclasses.replace(copy.deepcopy(sched), key=None)
    assert all(not is_frozen(r) for s in out.steps for r in step_refs(s))
    return out


@pytest.mark.parametrize('cfg,name,cycles,flops,reads,writes', BEFORE)
def test_reports_equal_the_figures_before_the_fast_paths(cfg, name, cycles, flops, reads,
                                                         writes):
    config = CONFIGS[cfg]
    for sched in (_named(name, config), _fresh(_named(name, config))):
        for _ in range(2):                      # the second call is a memo hit
            rep = time_schedule(sched, config)
            assert (rep.cycles, rep.total_flops) == (cycles, flops)
            assert tuple(b.read_bytes for b in rep.bank_bytes) == reads
            assert tuple(b.write_bytes for b in rep.bank_bytes) == writes


@settings(max_examples=40, deadline=None)
@given(cfg=st.sampled_from(sorted(CONFIGS)), n=st.integers(1, 300), data=st.data())
def test_memoised_reports_equal_uncached(cfg, n, data):
    config = CONFIGS[cfg]
    j, m = config.buffer, 3 + 2 * n
    i = data.draw(st.integers(0, n - 1))
    k = data.draw(st.lists(st.integers(0, n - 1), max_size=5))
    scheds = [predict_schedule(m, j), update_schedule(m, i, j, config.schedule),
              augment_schedule(m, j), delete_schedule(m, i), reset_schedule(),
              read_schedule(m, tuple(k), data.draw(st.booleans()))]
    for sched in scheds:
        assert time_schedule(sched, config) == time_schedule(_fresh(sched), config,
                                                             memo=False)
    # the update's memo is shared by every i of one placement class: each must agree
    i2 = data.draw(st.integers(0, n - 1))
    u2 = update_schedule(m, i2, j, config.schedule)
    assert time_schedule(u2, config) == time_schedule(_fresh(u2), config, memo=False)


def test_update_placement_class():
    cfg = CONFIGS['c']                            # j = 16, B = 5: period 80 words = 40 i
    u = update_schedule(403, 3, cfg.buffer)
    same = update_schedule(403, 43, cfg.buffer)
    other = update_schedule(403, 4, cfg.buffer)
    assert timing_key(u.key, cfg) == timing_key(same.key, cfg)
    assert timing_key(u.key, cfg) != timing_key(other.key, cfg)
    assert time_schedule(_fresh(u), cfg) == time_schedule(_fresh(same), cfg)
    assert time_schedule(_fresh(u), cfg) != time_schedule(_fresh(other), cfg)


@pytest.mark.parametrize('backend,precision', [('emulate', 'float32'),
                                               ('reference', 'float64')])
def test_store_counters_equal_uncached_reports(backend, precision):
    cfg = AcceleratorConfig(capacity=12, backend=backend, precision=precision)
    acc = per_update(Accelerator(cfg, np.array([0.1, -0.2, 0.3]),
                                 np.diag([1e-3, 2e-3, 5e-4]), accel_epoch=0))
    for op in _ops(3, 10, 14):
        fresh = _fresh(schedule_for(op, acc.store.dim, cfg))
        r0, w0 = acc.store.traffic()
        res = acc.apply(op)
        rep = time_schedule(fresh, cfg, memo=False)
        assert res.report == rep, type(op)
        wb = cfg.word_bytes
        assert [b.read_bytes for b in rep.bank_bytes] == list((acc.store.reads - r0) * wb)
        assert [b.write_bytes for b in rep.bank_bytes] == list((acc.store.writes - w0) * wb)


def test_blocked_equation_6_is_bit_exact(monkeypatch):
    # blocks of 5 rows: (6) runs over several blocks and a ragged last one
    monkeypatch.setattr(emulate, 'MIN_BLOCK_ROWS', 1)
    monkeypatch.setattr(emulate, 'SCRATCH_ELEMENTS', 5 * 19)
    cfg = AcceleratorConfig(capacity=8)
    mu0, S0 = np.array([0.1, -0.2, 0.3]), np.diag([1e-3, 2e-3, 5e-4])
    acc = per_update(Accelerator(cfg, mu0, S0, accel_epoch=0))
    lit = BankedStore(cfg)
    apply_literal(lit, Reset(mu0, S0), cfg)
    seen = False
    for op in _ops(11, 8, 9):
        acc.apply(op)
        apply_literal(lit, op, cfg)
        m = acc.store.dim
        assert isinstance(acc.backend, emulate.EmulateBackend)
        seen |= isinstance(op, Update) and acc.backend.block_rows(m) < m
        assert np.array_equal(acc.store.Sigma[:m, :m], lit.Sigma[:m, :m]), type(op)
        assert np.array_equal(acc.store.mu[:m], lit.mu[:m]), type(op)
    assert seen


def test_block_rows_bounds():
    be = emulate.EmulateBackend(AcceleratorConfig(capacity=1800))
    for m in (1, 5, 83, 3603):
        rows = be.block_rows(m)
        assert 1 <= rows <= m and rows * m <= be._scratch.size
    assert be.block_rows(3603) * 3603 <= max(emulate.SCRATCH_ELEMENTS,
                                             emulate.MIN_BLOCK_ROWS * 3603)


def test_cached_schedules_are_shared_and_read_only():
    a, b = update_schedule(23, 4, 8), update_schedule(23, 4, 8)
    assert a is b and a.key == ('update', 23, 4, 8, 'paper', 3, 2)
    for step in a.steps:
        for ref in step_refs(step):
            assert is_frozen(ref)
            with pytest.raises(ValueError, match='read-only'):
                ref.rows[0] = 1
    assert read_schedule(23, (1, 2), True) is read_schedule(23, np.array([1, 2]), True)
    big = tuple(range(70))
    assert read_schedule(143, big, False).key is None    # large reads are not cached
    with pytest.raises(StateError, match='feature index must be < 10, not 10'):
        read_schedule(23, (1, 10), False)
    with pytest.raises(StateError, match='feature index must be < 10, not 10'):
        update_schedule(23, 10, 8)


def test_writable_refs_are_recounted_and_checked():
    st_ = BankedStore(AcceleratorConfig(capacity=3))
    ref = Ref('sigma', idx(0, 2), idx(0, 3))
    st_.count(ref)
    first = st_.reads.copy()
    ref.rows[:] = [4, 5]                       # a writable Ref may change: not memoised
    st_.count(ref)
    expect = first + BankMap(4, 8).words('sigma', np.array([4, 5]), idx(0, 3))
    assert np.array_equal(st_.reads, expect)
    ref.rows[:] = [8, 9]
    with pytest.raises(CapacityError, match=r'sigma row addresses must be in \[0, 9\), '
                                            r'not 8\.\.9'):
        st_.count(ref)
    # a read-only view of a writable array is not frozen either: its base may change
    base = idx(0, 2)
    view = base[:]
    view.flags.writeable = False
    vref = Ref('sigma', view, idx(0, 3))
    assert not is_frozen(vref)
    st_.count(vref)
    base[:] = [8, 9]
    with pytest.raises(CapacityError, match=r'sigma row addresses must be in \[0, 9\)'):
        st_.count(vref)
    # a step over an out-of-range operand is rejected before anything is counted
    before = st_.traffic()
    with pytest.raises(CapacityError, match=r'sigma column addresses must be in \[0, 9\), '
                                            r'not 3\.\.12'):
        charge(st_, predict_schedule(13, 8).steps)
    assert all(np.array_equal(x, y) for x, y in zip(before, st_.traffic(), strict=True))


def test_read_copies_and_slices():
    st_ = BankedStore(AcceleratorConfig(capacity=3, precision='float64'))
    st_.Sigma[:] = np.arange(81.0).reshape(9, 9)
    sched = read_schedule(9, (1,), True)
    vals = [st_.read(r) for r in sched.steps[0].src]
    vals[1][0, 0] = -1.0                                 # a copy, not a view of Σ
    assert st_.Sigma[0, 0] == 0.0
    assert np.array_equal(vals[3], st_.Sigma[np.ix_(idx(0, 3), np.array([5, 6]))])
    assert np.array_equal(vals[4][:, 0], st_.Sigma[[5, 5, 6, 6], [5, 6, 5, 6]])
    t = st_.read(Ref('sigma', idx(2, 4), idx(0, 3)).T)
    assert np.array_equal(t, st_.Sigma[2:4, 0:3].T)


def test_ops_cover_every_kind():
    kinds = {type(op) for op in _ops(3, 10, 14)}
    assert {Predict, Update, Augment, Delete, Read} <= kinds


def test_overhead_measurements_run_and_validate(capsys):
    from ekf_fpga_slam.bench import overhead
    from ekf_fpga_slam.errors import ConfigError
    small = overhead.small_map_overhead(n=3, ops=6, batches=2)
    it = overhead.iteration_time(n=12, reps=2)
    for rep in (small, it):
        assert all(np.isfinite(v) and v >= 0 for v in rep.values())
    assert set(small) == {'n', 'predict_s', 'update_read_s', 'predict_wall_s',
                          'update_read_wall_s'}
    assert it['iteration_s'] >= it['predict_s'] and it['n'] == 12
    acc = Accelerator(AcceleratorConfig(capacity=9), np.zeros(3), np.eye(3) * 1e-3,
                      accel_epoch=0)
    overhead.fill_store(acc, 9)
    assert acc.n_features == 9
    np.linalg.cholesky(acc.covariance())                # positive definite
    with pytest.raises(ConfigError, match='n must be <= capacity 9, not 10'):
        overhead.fill_store(acc, 10)
    with pytest.raises(ConfigError, match='ops must be >= 4, not 3'):
        overhead.small_map_overhead(n=2, ops=3, batches=4)
    with pytest.raises(ConfigError, match='n must be >= 1, not 0'):
        overhead.iteration_time(n=0)
    assert overhead.main(['--small', '2', '--ops', '10', '--features', '5']) == 0
    assert '"iteration"' in capsys.readouterr().out


def test_derived_schedule_is_not_timed_from_the_memo():
    cfg = CONFIGS['a']
    full = update_schedule(203, 5, cfg.buffer)
    time_schedule(full, cfg)
    only6 = dataclasses.replace(full, steps=tuple(s for s in full.steps if s.eq == '6'))
    assert time_schedule(only6, cfg) == time_schedule(_fresh(only6), cfg, memo=False)
    assert time_schedule(only6, cfg).cycles < time_schedule(full, cfg).cycles


@settings(max_examples=150, deadline=None)
@given(a=st.integers(0, 500), n=st.integers(0, 300), banks=st.integers(1, 7),
       block=st.integers(1, 17))
def test_range_histograms_are_the_counted_ones(a, n, banks, block):
    from ekf_fpga_slam.accelerator.store import frozen_range, index_facts, range_hist
    x = idx(a, a + n)
    for div in (1, block):
        ref = np.bincount((x // div) % banks, minlength=banks)
        assert np.array_equal(range_hist(a, a + n, banks, div), ref)
    facts = index_facts(frozen_range(a, a + n))
    assert facts is not None and facts.span == (a, a + n)
    assert (facts.lo, facts.hi) == (a, a + n - 1)


@settings(max_examples=150, deadline=None)
@given(rows=st.lists(st.integers(0, 400), max_size=40), cols=st.lists(st.integers(0, 400),
       max_size=40), banks=st.integers(1, 7), block=st.integers(1, 17),
       freeze_rows=st.booleans(), ranged=st.booleans())
def test_sigma_words_are_the_words_one_by_one(rows, cols, banks, block, freeze_rows, ranged):
    """The memoised histograms and the circulant product give every word's own bank."""
    from ekf_fpga_slam.accelerator.store import freeze, frozen_range
    r = np.array(rows, dtype=np.int64)
    if ranged and rows:
        r = frozen_range(min(rows), min(rows) + len(rows))
    elif freeze_rows:
        r = freeze(r.copy())
    c = freeze(np.array(cols, dtype=np.int64))
    bm = BankMap(banks, block)
    rr, cc = np.meshgrid(r, c, indexing='ij')
    one_by_one = bm.pair_words('sigma', rr.ravel(), cc.ravel()) if r.size and c.size \
        else np.zeros(banks, dtype=np.int64)
    assert np.array_equal(bm.words('sigma', r, c), one_by_one)
    assert np.array_equal(bm.words('sigma', r, c), one_by_one)     # memoised: the same


def test_frozen_bounds_are_checked_from_the_facts():
    from ekf_fpga_slam.accelerator.store import freeze, frozen_range
    st_ = BankedStore(AcceleratorConfig(capacity=3))
    st_.count(Ref('sigma', frozen_range(0, 9), frozen_range(0, 9)))
    with pytest.raises(CapacityError, match=r'sigma row addresses must be in \[0, 9\), '
                                            r'not 2\.\.9'):
        st_.count(Ref('sigma', frozen_range(2, 10), frozen_range(0, 3)))
    with pytest.raises(CapacityError, match=r'sigma column addresses must be in \[0, 9\), '
                                            r'not 0\.\.11'):
        st_.count(Ref('sigma', frozen_range(0, 3), freeze(np.array([11, 0, 4]))))
