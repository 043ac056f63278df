"""The vectorised `emulate` backend against literal element-by-element PE execution."""
from __future__ import annotations

import numpy as np
import pytest
from conftest import per_update

from ekf_fpga_slam.accelerator.config import AcceleratorConfig
from ekf_fpga_slam.accelerator.machine import Accelerator
from ekf_fpga_slam.accelerator.pe import ProcessingElement, apply_literal
from ekf_fpga_slam.accelerator.schedule import MatOp
from ekf_fpga_slam.accelerator.store import BankedStore
from ekf_fpga_slam.accelerator.timing import block_slots, time_schedule
from ekf_fpga_slam.errors import StateError
from ekf_fpga_slam.models import inverse_measurement, measurement_model, motion_model
from ekf_fpga_slam.protocol import Augment, Delete, Predict, Read, Reset, Update


def _ops(seed: int, n_land: int, steps: int) -> list:
    """A deterministic mix of every operation, generated from the models."""
    rng = np.random.default_rng(seed)
    lms = rng.uniform(-4, 4, (n_land, 2))
    pose = np.array([0.1, -0.2, 0.3])
    R = np.diag([0.02, 0.003])
    ops: list = []
    known = 0
    for t in range(steps):
        m = motion_model(pose, 0.6, 0.25, 0.1, 0.05, 0.03)
        pose = m.mu_v
        ops.append(Predict(m.mu_v, m.F, m.Q, 1e-4 * (t % 2)))   # landmark noise every 2nd
        if known < n_land:
            z = measurement_model(pose, lms[known]).z
            inv = inverse_measurement(pose, z)
            ops.append(Augment(known, inv.landmark, inv.Gv, inv.Gz, R))
            known += 1
        i = int(rng.integers(known))
        mm = measurement_model(pose, lms[i])
        ops.append(Update(i, rng.normal(0, [0.05, 0.02]), mm.Hv, mm.Hf, R))
        if t == steps - 2 and known > 2:
            ops.append(Delete(1))
            known -= 1
    ops.append(Read())
    return ops


@pytest.mark.parametrize('precision', ['float32', 'float64'])
@pytest.mark.parametrize('schedule', ['paper', 'reuse'])
@pytest.mark.parametrize('pes,buffer,banks', [(4, 8, 4), (3, 2, 2), (1, 16, 5)])
def test_vectorised_equals_literal_bit_for_bit(precision, schedule, pes, buffer, banks):
    cfg = AcceleratorConfig(pes=pes, buffer=buffer, banks=banks, precision=precision,
                            schedule=schedule, capacity=6)
    mu0, S0 = np.array([0.1, -0.2, 0.3]), np.diag([1e-3, 2e-3, 5e-4])
    acc = per_update(Accelerator(cfg, mu0, S0, accel_epoch=0))
    lit = BankedStore(cfg)
    apply_literal(lit, Reset(mu0, S0), cfg)
    for op in _ops(7, 4, 6):
        before = lit.traffic()
        acc_before = acc.store.traffic()
        acc.apply(op)
        sched, busy = apply_literal(lit, op, cfg)
        m = acc.store.dim
        assert lit.dim == m
        assert np.array_equal(acc.store.Sigma[:m, :m], lit.Sigma[:m, :m]), type(op)
        assert np.array_equal(acc.store.mu[:m], lit.mu[:m]), type(op)
        # bytes: literal per-word counts == vectorised store counts == timing model
        rep = time_schedule(sched, cfg)
        lit_r = lit.reads - before[0]
        lit_w = lit.writes - before[1]
        assert np.array_equal(lit_r, acc.store.reads - acc_before[0])
        assert np.array_equal(lit_w, acc.store.writes - acc_before[1])
        wb = cfg.word_bytes
        assert [b.read_bytes for b in rep.bank_bytes] == list(lit_r * wb)
        assert [b.write_bytes for b in rep.bank_bytes] == list(lit_w * wb)
        # PE busy cycles: the literal PEs' scoreboard equals the timing model's closed form
        for step, cyc, st in zip(sched.steps, busy, rep.steps, strict=True):
            if isinstance(step, MatOp):
                assert cyc == st.compute_cycles


def test_pe_rounds_every_product_and_sum_separately():
    pe = ProcessingElement(4, np.dtype('float32'))
    a = np.float32(1 + 2 ** -12)
    # a·a = 1 + 2^-11 + 2^-24: the product rounds (ties-to-even) before the subtraction,
    # which a fused multiply-add would not do.
    out = pe.run('11', [a], [[a, 0, 0]], [np.float32(1), np.float32(0), np.float32(0)])
    exact = np.float64(1) - np.float64(a) * np.float64(a)
    assert out[0] == np.float32(1) - np.float32(np.float64(a) * np.float64(a))
    assert np.float64(out[0]) != exact
    assert len(out) == 3 and pe.slots == block_slots(1, '11', 4, 3)


def test_pe_codes_and_errors():
    pe = ProcessingElement(2, np.dtype('float64'))
    assert pe.run('00', [2.0, 3.0], [[1.0, 2.0], [4.0, 5.0]], None) == [14.0, 19.0]
    assert pe.run('10', [1.0], [[1.0, 2.0]], [10.0, 20.0]) == [11.0, 22.0]
    with pytest.raises(StateError, match='code must be 00 without C'):
        pe.run('01', [1.0], [[1.0]], [0.0])
    with pytest.raises(StateError, match='at most 2 columns wide, not 3'):
        pe.run('00', [1.0], [[1.0, 2.0, 3.0]], None)
