"""Timing model, store and reports: Table 2, Eq. (17), capacity, accel-report, paper."""
from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from ekf_fpga_slam.accelerator.config import AcceleratorConfig, TimingParams
from ekf_fpga_slam.accelerator.schedule import MatOp, predict_schedule, update_schedule
from ekf_fpga_slam.accelerator.store import BankedStore, BankMap, Ref, idx
from ekf_fpga_slam.accelerator.timing import (
    iteration_report,
    max_features_at_rate,
    time_schedule,
)
from ekf_fpga_slam.cli import main
from ekf_fpga_slam.errors import CapacityError, ConfigError, StateError
from ekf_fpga_slam.paper import (
    EQ17_J,
    EQ17_N,
    TABLE2,
    TABLE2_N,
    eq6_bytes,
    eq17_bytes,
    fitted_coefficients,
    flops_at,
)

BASE = AcceleratorConfig(capacity=0)
#: equations whose constant the schedule reproduces (see paper.md for (12) and the total)
MATCHED = ('3', '4', '5', '6', '11')


def test_table2_coefficients_from_the_counters():
    fit = fitted_coefficients(BASE)
    for n in TABLE2_N:                      # the counters are exactly these polynomials
        f = flops_at(n, BASE)
        for k, (a, b, c) in fit.items():
            assert f[k] == a * n * n + b * n + c, (k, n)
    for k, (a, b, c) in TABLE2.items():
        if k in ('2', '10'):                # the soft-core's equations
            assert fit[k] == (0, 0, 0)
            continue
        assert fit[k][:2] == (a, b), k      # n² and n coefficients exactly
        if k in MATCHED:
            assert abs(fit[k][2] - c) <= 10, k
    # the known gap, pinned: (12)'s constant is Σ̄Hᵀ's 18·3 and the total follows from it
    assert fit['12'][2] == 54
    assert fit['total'] == (16, 170, 326)


def test_reuse_schedule_saves_the_36n_of_12():
    reuse = replace(BASE, schedule='reuse')
    fp, fr = fitted_coefficients(BASE), fitted_coefficients(reuse)
    assert fr['12'] == (0, 0, 0)
    assert fp['total'][1] - fr['total'][1] == 36
    assert iteration_report(500, reuse).cycles < iteration_report(500, BASE).cycles


@pytest.mark.parametrize('n', EQ17_N)
@pytest.mark.parametrize('j', EQ17_J)
def test_eq17_bytes_of_equation_6(n, j):
    """The timing model's bytes of (6) against Eq. (17), to 1e-3.

    Seen to fail: ``a_per_block=False`` on the step Σ −= W'B in ``schedule.py`` (W' rows
    fetched once, not once per block: the m²s/j term drops, −50 % at j = 1); and, at 1e-3
    but not at the former 5 %, ``matop_words`` reading W' twice for B = S⁻¹W'ᵀ (+0.14 % at
    n = 500, j = 8).
    """
    got = eq6_bytes(n, replace(BASE, buffer=j))
    assert abs(got / eq17_bytes(n, j) - 1.0) < 1e-3


def test_cycles_compute_and_memory_bounds():
    rep = iteration_report(1000, BASE)
    # (6) dominates: 16n² FLOPs at 8 FLOP/cycle is a lower bound of the PE work
    assert rep.compute_cycles >= 16 * 1000 ** 2 // 8
    assert rep.cycles >= max(rep.compute_cycles, rep.memory_cycles) > 0
    assert rep.fifo_flushes == sum(isinstance(s, MatOp) for s in
                                   predict_schedule(2003, 8).steps
                                   + update_schedule(2003, 999, 8).steps)
    assert rep.time_s == pytest.approx(rep.cycles / 70e6)
    slow = replace(BASE, timing=TimingParams(loop_idle=0.0))
    assert iteration_report(1000, slow).cycles < rep.cycles
    more = replace(BASE, pes=8)
    assert iteration_report(1000, more).compute_cycles < rep.compute_cycles


def test_max_features_is_the_largest_fitting_n():
    n = max_features_at_rate(BASE, 14.0)
    assert iteration_report(n, BASE).time_s <= 1 / 14
    assert iteration_report(n + 1, BASE).time_s > 1 / 14
    assert max_features_at_rate(replace(BASE, clock_mhz=140.0), 14.0) > n


def test_bank_placement_spreads_rows_and_columns():
    bm = BankMap(4, 8)
    row = bm.words('sigma', idx(5, 6), idx(0, 64))
    col = bm.words('sigma', idx(0, 64), idx(5, 6))
    assert list(row) == [16] * 4 and list(col) == [16] * 4
    assert list(bm.words('mu', idx(0, 10), idx(0, 1))) == [10, 0, 0, 0]
    assert list(bm.words('w', idx(0, 10), idx(0, 2))) == [0, 0, 10, 10]
    pairs = Ref('sigma', np.array([0, 1, 9]), np.array([0, 8, 0]), pairs=True)
    assert list(bm.ref_words(pairs)) == [1, 1, 1, 0]   # banks 0, 2, 1


def test_store_counts_and_capacity():
    cfg = AcceleratorConfig(capacity=3)
    st = BankedStore(cfg)
    assert st.Sigma.shape == (9, 9) and st.Sigma.dtype == np.float32
    st.write(Ref('sigma', idx(0, 2), idx(0, 3)), np.ones((2, 3)))
    assert int(st.writes.sum()) == 6
    st.read(Ref('sigma', idx(0, 2), idx(0, 3)), times=2)
    assert int(st.reads.sum()) == 12
    st.require(9)
    with pytest.raises(CapacityError, match='landmarks must be <= capacity 3, not 4'):
        st.require(11)
    with pytest.raises(CapacityError, match=r'sigma row addresses must be in \[0, 9\)'):
        st.count(Ref('sigma', idx(8, 10), idx(0, 1)))
    with pytest.raises(StateError, match=r'values must have shape \(2, 3\)'):
        st.write(Ref('sigma', idx(0, 2), idx(0, 3)), np.ones((3, 2)))
    small = AcceleratorConfig(capacity=3, bank_words=20)
    st2 = BankedStore(small)
    with pytest.raises(CapacityError, match=r'bank \d must hold <= 20 words'):
        st2.require(9)


def test_large_store_is_lazy():
    st = BankedStore(AcceleratorConfig(capacity=12000))
    assert st.Sigma.shape == (24003, 24003) and st.Sigma.flags['C_CONTIGUOUS']


@pytest.mark.parametrize('field,value,match', [
    ('pes', 0, 'pes must be an integer >= 1, not 0'),
    ('buffer', 2.5, 'buffer must be an integer'),
    ('clock_mhz', -1.0, 'clock_mhz must be a finite number > 0'),
    ('precision', 'float16', 'precision must be one of'),
    ('schedule', 'fast', 'schedule must be one of'),
    ('backend', 'gpu', 'backend must be one of'),
    ('capacity', -1, 'capacity must be an integer >= 0'),
])
def test_config_validation(field, value, match):
    with pytest.raises(ConfigError, match=match):
        AcceleratorConfig(**{field: value})
    with pytest.raises(ConfigError, match="backend 'reference' needs precision 'float64'"):
        AcceleratorConfig(backend='reference')


def test_timing_counts_equal_store_counts_at_scale():
    cfg = AcceleratorConfig(capacity=60)
    st = BankedStore(cfg)
    from ekf_fpga_slam.accelerator.backend import charge
    sched = update_schedule(103, 17, cfg.buffer)
    charge(st, sched.steps)
    rep = time_schedule(sched, cfg)
    assert [b.read_bytes for b in rep.bank_bytes] == list(st.reads * 4)
    assert [b.write_bytes for b in rep.bank_bytes] == list(st.writes * 4)


def test_accel_report_cli_json(capsys):
    assert main(['accel-report', '--features', '1800', '--json']) == 0
    rep = json.loads(capsys.readouterr().out)
    for key in ('features', 'state_dim', 'flops', 'bank_bytes', 'bandwidth_bytes_per_s',
                'cycles', 'time_s', 'max_features_at_rate'):
        assert key in rep
    assert rep['state_dim'] == 3603
    assert set(TABLE2) <= set(rep['flops'])
    assert rep['flops']['6'] == 16 * 1800 ** 2 + 60 * 1800 + 54
    assert len(rep['bank_bytes']) == 4
    total = sum(b['read'] + b['write'] for b in rep['bank_bytes'])
    assert rep['bandwidth_bytes_per_s'] == pytest.approx(total * 14.0)
    assert rep['time_s'] == pytest.approx(rep['cycles'] / 70e6)
    assert main(['accel-report', '--features', '100', '--pes', '2', '--banks', '2',
                 '--state-size', '3', '--schedule', 'reuse']) == 0
    assert 'max features' in capsys.readouterr().out


def test_paper_command_writes_tables_and_figures(tmp_path, capsys):
    assert main(['paper', '--out', str(tmp_path), '--no-host']) == 0
    md = (tmp_path / 'paper.md').read_text()
    assert '16n² + 60n + 54' in md and 'Eq. (17)' in md
    assert '## Table 6 / Fig. 5' in md and '| Pentium M 1.6 GHz (paper) | 31.100 | 572 |' in md
    assert 'host backend' not in md                     # --no-host: nothing measured
    for name in ('fig2_bandwidth_eq6.png', 'fig3_bandwidth_state_size.png',
                 'fig4_pe_frequency.png', 'fig5_power.png'):
        assert (tmp_path / name).stat().st_size > 1000
