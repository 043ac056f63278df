"""Checks of the emulator against independent counts: PE slots, bit-exactness at m > 64 and
after a deletion, reply read-backs in the cycles, on-chip capacity, the power model.

Each test's docstring says which deliberate break of the code it was seen to fail on.
"""
from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from conftest import per_update

from ekf_fpga_slam.accelerator.config import PAPER_ONCHIP_BITS, AcceleratorConfig, PowerParams
from ekf_fpga_slam.accelerator.machine import Accelerator
from ekf_fpga_slam.accelerator.pe import ProcessingElement, apply_literal, execute
from ekf_fpga_slam.accelerator.power import (
    PAPER_FEATURES,
    PAPER_POWER_W,
    TABLE6,
    calibrate_static,
    energy,
    iteration_energy,
)
from ekf_fpga_slam.accelerator.schedule import (
    MatOp,
    augment_schedule,
    predict_schedule,
    read_schedule,
    update_schedule,
)
from ekf_fpga_slam.accelerator.store import BankedStore
from ekf_fpga_slam.accelerator.timing import (
    iteration_report,
    max_features_onchip,
    onchip_bits_needed,
    register_words,
    time_schedule,
)
from ekf_fpga_slam.cli import main
from ekf_fpga_slam.errors import ConfigError
from ekf_fpga_slam.models import inverse_measurement, measurement_model, motion_model
from ekf_fpga_slam.protocol import Augment, Delete, Predict, Request, Reset, Update

BASE = AcceleratorConfig(capacity=0)
MU0, S0 = np.array([0.1, -0.2, 0.3]), np.diag([1e-3, 2e-3, 5e-4])
R_MEAS = np.diag([0.02, 0.003])


# -- PE slots, counted by executing the schedule ------------------------------------------------
@pytest.mark.parametrize('code,M,j,expected', [
    ('11', 4, 2, 2 + 3 * 3),      # rows 1..3 wait L_add = 3 for their own column's sum
    ('10', 1, 2, 2),              # one row onto C: no wait
    ('00', 3, 2, 2 + 2 + 3),      # row 1 adds onto row 0's products as they arrive
    ('00', 1, 1, 1),
    ('10', 5, 8, 5 * 8),          # j ≥ L_add: the accumulators hide the latency
])
def test_pe_issue_cycles_by_hand(code, M, j, expected):
    """The PE's scoreboard count against slots worked out by hand (L_mult = L_add = 3).

    Seen to fail: removing the stall ``t = max(t, ready[col] - lm)`` from
    ``ProcessingElement.run`` gives 8 instead of 11 for the first case.
    """
    pe = ProcessingElement(j, np.dtype('float64'), add_latency=3, mult_latency=3)
    c = None if code == '00' else [1.0] * min(j, 2)
    pe.run(code, [1.0] * M, [[1.0] * min(j, 2) for _ in range(M)], c)
    assert pe.slots == expected


@pytest.mark.parametrize('pes,buffer,banks', [(4, 8, 4), (3, 2, 2), (2, 1, 3), (5, 3, 4)])
@pytest.mark.parametrize('schedule', ['paper', 'reuse'])
def test_pe_slots_executed_word_by_word_equal_timing_model(pes, buffer, banks, schedule):
    """Every MatOp's busiest-PE issue cycles, executed element by element, equal the timing
    model's compute cycles, for each schedule of an iteration at m = 71 (> 64, and not a
    multiple of j or of P·j).

    Seen to fail: (a) restoring the former closed form ``inner · max(j, L_add)`` in
    ``timing.block_slots`` (for j = 2 < L_add); (b) ``nblk // P`` instead of
    ``ceil(nblk / P)`` in ``timing._time_schedule``; (c) ``ProcessingElement.run``
    streaming only the block's w real columns (no dummy columns).
    """
    cfg = AcceleratorConfig(pes=pes, buffer=buffer, banks=banks, schedule=schedule,
                            capacity=40, precision='float64')
    m, i = 71, 17
    rng = np.random.default_rng(3)
    chip = {'F': rng.normal(size=(3, 3)), 'Q': np.eye(3), 'mu_v': np.zeros((3, 1)),
            'Qf': np.array([[1e-4]]), 'H': rng.normal(size=(2, 5)), 'R': np.eye(2),
            'nu': np.ones((2, 1)), 'Gv': rng.normal(size=(2, 3)),
            'Gz': rng.normal(size=(2, 2)), 'mu_f': np.ones((2, 1))}
    for sched in (predict_schedule(m, buffer, landmark_noise=True),
                  update_schedule(m, i, buffer, schedule), augment_schedule(m, buffer)):
        store = BankedStore(cfg)
        store.require(m + 2)
        a = rng.normal(size=(m, m))
        store.Sigma[:m, :m] = a @ a.T + m * np.eye(m)
        store.dim = m
        busy = execute(sched, store, {k: v.copy() for k, v in chip.items()}, cfg)
        rep = time_schedule(sched, cfg, memo=False)
        mat = [(c, st) for s, c, st in zip(sched.steps, busy, rep.steps, strict=True)
               if isinstance(s, MatOp)]
        assert mat
        for cyc, st in mat:
            assert cyc == st.compute_cycles, (sched.kind, st.label)


# -- bit-exact at m > 64 and after a deletion ----------------------------------------------------
def _grow(cfg: AcceleratorConfig, n: int, seed: int) -> tuple[Accelerator, BankedStore,
                                                               list, np.ndarray]:
    rng = np.random.default_rng(seed)
    lms = rng.uniform(-6, 6, (n, 2))
    acc = per_update(Accelerator(cfg, MU0, S0, accel_epoch=0))
    lit = BankedStore(cfg)
    apply_literal(lit, Reset(MU0, S0), cfg)
    pose = MU0.copy()
    ops: list = []
    for k in range(n):
        if k % 4 == 0:
            mm = motion_model(pose, 0.5, 0.2, 0.1, 0.05, 0.03)
            pose = mm.mu_v
            ops.append(Predict(mm.mu_v, mm.F, mm.Q, 1e-4))
        inv = inverse_measurement(pose, measurement_model(pose, lms[k]).z)
        ops.append(Augment(k, inv.landmark, inv.Gv, inv.Gz, R_MEAS))
    return acc, lit, ops, pose


def _update(pose: np.ndarray, acc: Accelerator, i: int, rng: np.random.Generator) -> Update:
    lm = acc.mean()[3 + 2 * i:5 + 2 * i]
    mm = measurement_model(pose, lm)
    return Update(i, rng.normal(0, [0.05, 0.02]), mm.Hv, mm.Hf, R_MEAS)


def _same(acc: Accelerator, lit: BankedStore, what: str) -> None:
    m = acc.store.dim
    assert lit.dim == m, what
    assert np.array_equal(acc.store.Sigma[:m, :m], lit.Sigma[:m, :m]), what
    assert np.array_equal(acc.store.mu[:m], lit.mu[:m]), what
    assert np.array_equal(acc.store.robot_register(), lit.robot_register()), what


#: (accumulator, registers): the paper's PEs, wide accumulators, both wide
ARITHMETIC = [('word', 'word'), ('float64', 'word'), ('word', 'float64'),
              ('float64', 'float64')]


@pytest.mark.parametrize('arith', ARITHMETIC)
@pytest.mark.parametrize('schedule', ['paper', 'reuse'])
def test_bit_exact_beyond_64_states_and_after_a_deletion(schedule, arith):
    """The emulate backend against literal word-by-word PE execution, float32, at m = 73 > 64
    (35 landmarks): predictions and updates on the full map, then a landmark in the middle
    deleted (the last one moves into its slot) and updates of the moved landmark and of its
    neighbours, then a new landmark in the freed slot. Bytes per bank agree too.

    Seen to fail: (a) ``EmulateBackend.correct`` subtracting the two rank-1 terms of (6)
    in reverse order (``reversed(range(S_DIM))``: rounding differs at the first update);
    (b) ``Backend.delete`` skipping its copies (fails at the deletion); (c) with a wide
    accumulator, the frame pass of the vectorised backend subtracting in float32.
    """
    cfg = AcceleratorConfig(precision='float32', schedule=schedule, capacity=40,
                            accumulator=arith[0], registers=arith[1])
    rng = np.random.default_rng(11)
    acc, lit, ops, pose = _grow(cfg, 35, 5)
    for op in ops:
        acc.apply(op)
        apply_literal(lit, op, cfg)
    _same(acc, lit, 'grown')
    assert acc.store.dim == 73
    tail: list = []
    for i in (0, 20, 34):
        tail.append(_update(pose, acc, i, rng))
    for op in tail:
        acc.apply(op)
        apply_literal(lit, op, cfg)
        _same(acc, lit, f'update {op.index}')
    acc.apply(Delete(9))
    apply_literal(lit, Delete(9), cfg)
    _same(acc, lit, 'delete 9')
    assert acc.store.dim == 71 > 64
    for i in (9, 8, 10, 33):                       # 9 now holds what was landmark 34
        op = _update(pose, acc, i, rng)
        before, acc_before = lit.traffic(), acc.store.traffic()
        acc.apply(op)
        apply_literal(lit, op, cfg)
        _same(acc, lit, f'update {i} after the deletion')
        assert np.array_equal(lit.reads - before[0], acc.store.reads - acc_before[0])
        assert np.array_equal(lit.writes - before[1], acc.store.writes - acc_before[1])
    inv = inverse_measurement(pose, measurement_model(pose, np.array([1.0, 2.0])).z)
    op = Augment(99, inv.landmark, inv.Gv, inv.Gz, R_MEAS)
    acc.apply(op)
    apply_literal(lit, op, cfg)
    _same(acc, lit, 'augment after the deletion')


# -- the reply's read-back in the cycles ---------------------------------------------------------
def test_reply_read_back_is_in_the_cycles():
    """A reply's cycles are the operation's plus its read-back's, and the read-back's are
    the busiest bank's words of that read, counted here word by word by executing the read
    schedule literally; the iteration report (machine and timing model alike) holds both
    read-backs (prediction and update).

    Seen to fail: ``Accelerator._reply`` reporting ``result.report.cycles`` (the read-back
    left out, as before: 146 against 166); ``timing.iteration_report`` without the update's
    read-back.
    """
    cfg = AcceleratorConfig(capacity=12)
    acc = per_update(Accelerator(cfg, MU0, S0, accel_epoch=1))
    rng = np.random.default_rng(2)
    seq = 0
    pose = MU0
    for k in range(10):
        inv = inverse_measurement(pose, np.array([2.0 + 0.1 * k, 0.3 * k - 1.0]))
        seq += 1
        assert acc.handle(Request(seq, 1, Augment(k, inv.landmark, inv.Gv, inv.Gz,
                                                  R_MEAS))).ok
    m = acc.store.dim
    mm = motion_model(pose, 0.4, 0.1, 0.1, 0.05, 0.02)
    read = (1, 4, 7)
    for op, marg in ((Predict(mm.mu_v, mm.F, mm.Q), True),
                     (_update(mm.mu_v, acc, 4, rng), False)):
        seq += 1
        op_cycles = time_schedule(
            predict_schedule(m, cfg.buffer) if isinstance(op, Predict)
            else update_schedule(m, 4, cfg.buffer), cfg).cycles
        reply = acc.handle(Request(seq, 1, op, read=read, marginals=marg))
        assert reply.ok
        lit = BankedStore(cfg)
        lit.require(m)
        lit.dim = m
        execute(read_schedule(m, read, marg), lit, {}, cfg)
        words = int(lit.reads.max())
        assert words > 0 and int(lit.writes.sum()) == 0
        assert reply.cycles == op_cycles + words
        assert reply.emulated_s == pytest.approx(reply.cycles / cfg.clock_hz)
    gap = acc.handle(Request(seq + 2, 1, Predict(mm.mu_v, mm.F, mm.Q), read=read))
    assert not gap.ok                         # refused: only the read-back of the pose
    assert gap.cycles == time_schedule(read_schedule(m, (), False), cfg).cycles > 0
    it = acc.iteration_report()
    pose_words = 12                                        # μ_v (3) and Σ_vv (9)
    assert it is not None and it.cycles > pose_words
    n = 10
    model = iteration_report(n, cfg)
    bare = (time_schedule(predict_schedule(3 + 2 * n, cfg.buffer), cfg).cycles
            + time_schedule(update_schedule(3 + 2 * n, n - 1, cfg.buffer), cfg).cycles)
    lit = BankedStore(cfg)
    lit.require(3 + 2 * n)
    lit.dim = 3 + 2 * n
    execute(read_schedule(3 + 2 * n, (), False), lit, {}, cfg)
    assert int(lit.reads.sum()) == pose_words
    assert model.cycles == bare + 2 * int(lit.reads.max())


# -- on-chip capacity of the B and Y registers ---------------------------------------------------
def test_onchip_registers_against_table5():
    """Y = HΣ̄ and B = S⁻¹W'ᵀ are s × m words each; with the update's other registers
    (H 2×5, R, S, S⁻¹ 2×2, ν, t 2×1: 26 words) and the 4 PE buffers of 8 words, the
    update needs (4m + 58) · 32 bits, so the paper's 12,608 bits hold m ≤ 84: 40 features.

    Seen to fail: ``register_words`` skipping a MatOp's outputs (B vanishes, Y shrinks to
    the columns S = R + YHᵀ reads: 58 words instead of 146).
    """
    regs = register_words(update_schedule(73, 12, 8))
    assert regs['Y'] == regs['B'] == 2 * 73
    for n in (1, 40, 41, 1800):
        m = 3 + 2 * n
        assert onchip_bits_needed(n, BASE) == (4 * m + 26 + 4 * 8) * 32
    assert onchip_bits_needed(40, BASE) <= PAPER_ONCHIP_BITS < onchip_bits_needed(41, BASE)
    assert max_features_onchip(BASE) == 40
    assert max_features_onchip(replace(BASE, onchip_bits=4_520_448)) == (
        (4_520_448 // 32 - 58) // 4 - 3) // 2
    with pytest.raises(ConfigError, match='features must be >= 1, not 0'):
        onchip_bits_needed(0, BASE)
    with pytest.raises(ConfigError, match='onchip_bits must be an integer >= 1, not 0'):
        AcceleratorConfig(onchip_bits=0)


def test_accel_report_energy_and_onchip_keys(capsys):
    """accel-report carries energy per iteration, power per feature and the on-chip check.

    Seen to fail: ``power.report_energy`` given ``rep.read_bytes`` only (the writes' energy
    dropped: 133 mJ against 156 mJ).
    """
    assert main(['accel-report', '--features', '1800', '--json']) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep['max_features_onchip'] == 40 and rep['onchip_bits'] == PAPER_ONCHIP_BITS
    assert rep['onchip_fits'] is False and rep['onchip_bits_needed'] == (4 * 3603 + 58) * 32
    p = PowerParams()
    want = (p.static_w * rep['time_s'] + p.flop_j * rep['flops']['total']
            + p.byte_j * rep['bytes_per_iteration'])            # 120 ms > 1/14 s: no idle
    assert rep['energy_per_iteration_j'] == pytest.approx(want, rel=1e-12)
    assert rep['power_w'] == pytest.approx(want / rep['time_s'])
    assert rep['mw_per_feature'] == pytest.approx(1e3 * rep['power_w'] / 1800)
    assert main(['accel-report', '--features', '40']) == 0
    out = capsys.readouterr().out
    assert 'mW per feature' in out and 'largest map that fits: 40 features' in out


# -- the power model: Table 6 --------------------------------------------------------------------
def test_power_model_reproduces_table6_at_the_paper_operating_point():
    """At 70 MHz, 4 PEs, 1800 features, 14 Hz the model gives the paper's 1.3 W and 0.7 mW
    per feature within 5 %, and the energy per feature against the Pentium M and the ARM9
    (1.3 % and 12.3 %, Section 1) within 5 % too; the default static power is the
    calibration's (so a change of the timing model that moves the figures fails here).

    Seen to fail: ``PowerParams.byte_j`` doubled (1.73 W against 1.3 W).
    """
    e = iteration_energy(PAPER_FEATURES, BASE)
    fpga_w, fpga_n, fpga_mw = TABLE6['FPGA']
    assert e.power_w == pytest.approx(fpga_w, rel=0.05)
    assert e.mw_per_feature == pytest.approx(fpga_mw, rel=0.05)
    assert e.mw_per_feature == pytest.approx(1e3 * PAPER_POWER_W / fpga_n, rel=0.05)
    assert e.mw_per_feature / TABLE6['Pentium M 1.6 GHz'][2] == pytest.approx(0.013, rel=0.05)
    assert e.mw_per_feature / TABLE6['ARM920T 200 MHz'][2] == pytest.approx(0.123, rel=0.05)
    assert calibrate_static(BASE) == pytest.approx(BASE.power.static_w, abs=1e-3)
    for name, (w, n, mw) in TABLE6.items():         # the paper's own rows are consistent
        assert 1e3 * w / n == pytest.approx(mw, rel=0.05), name


def test_energy_arithmetic():
    """Static power over max(t, 1/u), plus FLOPs and bytes, worked out by hand.

    Seen to fail: ``power.energy`` charging the static power over the busy time t only.
    """
    p = PowerParams(static_w=0.5, flop_j=1e-10, byte_j=4e-10)
    fits = energy(100, 0.01, 10 ** 6, 10 ** 6, 20.0, p)        # 10 ms of a 50 ms period
    assert fits.energy_j == pytest.approx(0.5 * 0.05 + 1e-4 + 4e-4)
    assert fits.power_w == pytest.approx(fits.energy_j / 0.05)
    assert fits.mw_per_feature == pytest.approx(1e3 * fits.power_w / 100)
    late = energy(100, 0.2, 0, 0, 20.0, p)                      # does not fit: back to back
    assert late.period_s == 0.2 and late.power_w == pytest.approx(0.5)
    assert energy(0, 0.0, 0, 0, 1.0, p).mw_per_feature == 0.0
    with pytest.raises(ConfigError, match=r'rate_hz must be > 0, not 0\.0'):
        energy(1, 0.0, 0, 0, 0.0, p)
    with pytest.raises(ConfigError, match=r'byte_j must be a finite number >= 0, not -1\.0'):
        PowerParams(byte_j=-1.0)
    with pytest.raises(ConfigError, match=r'dynamic power must be <= 1\.3 W'):
        calibrate_static(replace(BASE, power=PowerParams(byte_j=1e-6)))


def test_iteration_accounting_carries_the_read_backs_and_their_energy():
    """The accelerator node's per-iteration figures (the offload server sums the replies'
    cycles and the last reports' bytes; the node applies ``power.energy`` to them) equal the
    machine's iteration report, read-backs included, and its energy.

    Seen to fail: ``Accelerator._reply`` adding the read-back to the reply's cycles but not
    to ``last_report`` (the server's bytes then lack both read-backs: 192 bytes short).
    """
    from ekf_fpga_slam.accelerator.server import OffloadServer

    cfg = AcceleratorConfig(capacity=8)
    acc = per_update(Accelerator(cfg, MU0, S0, accel_epoch=1))
    server = OffloadServer(acc, cfg.rate_hz)
    rng = np.random.default_rng(4)
    for k in range(6):
        inv = inverse_measurement(MU0, np.array([2.0 + 0.2 * k, 0.4 * k - 1.0]))
        assert server.handle(Request(k + 1, 1, Augment(k, inv.landmark, inv.Gv, inv.Gz,
                                                       R_MEAS), stamp_ns=1)).ok
    mm = motion_model(MU0, 0.4, 0.1, 0.1, 0.05, 0.02)
    assert server.handle(Request(7, 1, Predict(mm.mu_v, mm.F, mm.Q), read=(2, 3),
                                 marginals=True, stamp_ns=2)).ok
    assert server.handle(Request(8, 1, _update(mm.mu_v, acc, 3, rng), stamp_ns=2)).ok
    server.close_iteration()
    it = server.take_finished()[-1]
    rep = acc.iteration_report()
    assert rep is not None and it.cycles == rep.cycles
    total = int(it.bank_read.sum() + it.bank_written.sum())
    assert total == rep.read_bytes + rep.write_bytes
    assert it.flops == {k: v for k, v in rep.flops.items()}
    node = energy(it.n_features, it.emulated_s, int(sum(it.flops.values())), total,
                  cfg.rate_hz, cfg.power)
    want = iteration_energy(6, cfg)      # same map size; the reads differ: close, not equal
    assert node.energy_j == pytest.approx(want.energy_j, rel=1e-3)
    assert node.mw_per_feature == pytest.approx(1e3 * node.energy_j * cfg.rate_hz / 6)


def test_host_row_is_measured_with_the_stated_power():
    """The host backend's row of Table 6: measured CPU time per iteration, its largest map
    (here capped by a small search limit) and power per feature from the assumed power.

    Seen to fail: ``HostRow.mw_per_feature`` dividing the power per core instead of the
    package's (half the value on 2 cores).
    """
    from ekf_fpga_slam.paper import HOST_CORE_W, measure_host

    # a median of five: one iteration's CPU time can spike far past 1/14 s on a loaded machine
    # (a CI run measured 97 ms at n = 18 once), the median of five at n <= 24 stays near 2 ms
    row = measure_host(6.0, limit=24, grid=(8,), repeats=5, tolerance=0.5)
    assert row.max_features == 24 and 'capped at the benchmark capacity 24' in row.note
    assert row.package_w == 6.0 and set(row.cpu_s) >= {8, 24}
    assert all(t > 0.0 for t in row.cpu_s.values())
    assert row.mw_per_feature == pytest.approx(1e3 * 6.0 / 24)
    assert row.energy_j(8) == pytest.approx(row.cpu_s[8] * row.core_w)
    default = measure_host(None, limit=4, grid=(2,), repeats=1, tolerance=0.5)
    assert default.core_w == pytest.approx(HOST_CORE_W)


# -- wider arithmetic in the timing model ----------------------------------------------------------
def test_float64_registers_double_the_words_of_mu_and_wide_arithmetic_the_onchip_bits():
    """With ``registers: float64`` each element of μ takes two float32 bank words (bank 0):
    an update's bank-0 traffic grows by exactly the μ words its schedule moves, the other
    banks' not at all, and the literal executor's counts agree; the on-chip bits count the
    registers in float64 and, with ``accumulator: float64``, the PE buffers too.

    Seen to fail: ``BankMap.words`` without ``mu_width`` (no change in bank 0);
    ``onchip_bits_needed`` with ``config.word_bytes`` for every word.
    """
    m, i = 41, 7
    word = AcceleratorConfig(capacity=20)
    wide = replace(word, registers='float64')
    sched = update_schedule(m, i, word.buffer, word.schedule)
    mu_words = sum(ref.rows.size for op in sched.steps
                   for ref in ((op.a, op.b, op.c, *op.outs) if isinstance(op, MatOp)
                               else (*op.src, *op.dst))
                   if ref is not None and ref.space == 'mu')
    assert mu_words == 2 * m + 2               # (5) reads and writes μ, the wrap θ
    a, b = time_schedule(sched, word), time_schedule(sched, wide)
    extra = [(y.read_bytes + y.write_bytes) - (x.read_bytes + x.write_bytes)
             for x, y in zip(a.bank_bytes, b.bank_bytes, strict=True)]
    assert extra == [mu_words * word.word_bytes, 0, 0, 0]
    assert b.cycles >= a.cycles
    lit = BankedStore(wide)
    lit.require(m)
    lit.dim = m
    rng = np.random.default_rng(1)
    q = rng.normal(size=(m, m))
    lit.Sigma[:m, :m] = q @ q.T + m * np.eye(m)
    lit.set_robot(lit.Sigma[:3, :3].astype(np.float64))
    chip = {'H': rng.normal(size=(2, 5)), 'R': np.eye(2), 'nu': np.ones((2, 1))}
    execute(sched, lit, chip, wide)
    assert [int(r + w) * 4 for r, w in zip(lit.reads, lit.writes, strict=True)] == [
        x.read_bytes + x.write_bytes for x in b.bank_bytes]
    n = 30
    bits = {c: onchip_bits_needed(n, replace(word, accumulator=c[0], registers=c[1]))
            for c in (('word', 'word'), ('float64', 'word'), ('float64', 'float64'))}
    pe_bits = word.pes * word.buffer * 32
    assert bits[('float64', 'word')] == bits[('word', 'word')] + pe_bits
    assert bits[('float64', 'float64')] == 2 * bits[('word', 'word')] + (9 + 3 * 32) * 64


def test_the_robot_register_file_follows_branches_and_yields_to_the_banks():
    """With ``registers: float64`` a Branch copies Σ_vv's register (both slots then run the
    same operations to the same bits, and keep Σ_vv beyond float32), the gain's robot rows
    are kept beyond float32 too, and when something writes the banks' words of either
    directly the register yields to them.

    Seen to fail: ``copy_slot`` without the register (slot 1 starts from the rounded
    words); ``BankedStore.robot_register`` without its check against the banks.
    """
    from ekf_fpga_slam.protocol import Branch
    cfg = AcceleratorConfig(capacity=6, registers='float64', accumulator='float64')
    acc = Accelerator(cfg, MU0, S0, accel_epoch=0, max_hypotheses=2)
    _, _, ops, pose = _grow(cfg, 4, 2)
    for op in ops:
        acc.apply(op)
    vv = acc.store.robot_register()
    assert vv.dtype == np.float64 and not np.array_equal(vv, vv.astype(np.float32))
    acc.apply(Branch(0, 1))
    rng = np.random.default_rng(4)
    up = _update(pose, acc, 2, rng)
    mm = motion_model(pose, 0.5, 0.1, 0.1, 0.05, 0.03)
    for slot in (0, 1):
        acc.select(slot)
        acc.apply(Predict(mm.mu_v, mm.F, mm.Q))
        acc.apply(up)
        acc.end_input()
    acc.select(0)
    a, mu_a = acc.store.robot_register().copy(), acc.mean()
    acc.select(1)
    assert np.array_equal(acc.store.robot_register(), a)
    assert np.array_equal(acc.mean(), mu_a)
    g = acc.store.gain_register()                # the robot rows of the last gain W'
    assert g.dtype == np.float64 and not np.array_equal(g, g.astype(np.float32))
    acc.store.Sigma[:3, :3] = np.diag([1.0, 2.0, 3.0])       # e.g. a repair of the block
    assert np.array_equal(acc.store.robot_register(), np.diag([1.0, 2.0, 3.0]))
    acc.store.W[:3] = 0.0
    assert not acc.store.gain_register().any()
