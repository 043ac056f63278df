"""One covariance pass per frame on the emulate backend: the frame schedules and their pass.

The same operation streams go through one pass per update (``fuse=1``) and one pass per
frame (``fuse=FRAME_FUSE``); the emulate backend's frame result is the per-update result
bit for bit, both are at float32 rounding from the float64 reference, the literal PEs give
the vectorised frame schedules' bits and bytes, and the offload server's per-input figures
are the timing model's :func:`~ekf_fpga_slam.accelerator.timing.frame_report`.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import per_update
from hypothesis import given, settings
from hypothesis import strategies as st

from ekf_fpga_slam.accelerator.config import AcceleratorConfig
from ekf_fpga_slam.accelerator.emulate import EmulateBackend
from ekf_fpga_slam.accelerator.host import FRAME_FUSE
from ekf_fpga_slam.accelerator.machine import Accelerator
from ekf_fpga_slam.accelerator.pe import chip_inputs, execute
from ekf_fpga_slam.accelerator.schedule import (
    MatOp,
    augment_schedule,
    delete_schedule,
    frame_pass_schedule,
    frame_update_schedule,
)
from ekf_fpga_slam.accelerator.server import OffloadServer
from ekf_fpga_slam.accelerator.store import BankedStore
from ekf_fpga_slam.accelerator.timing import frame_report, time_schedule
from ekf_fpga_slam.bench.scenario import Scenario
from ekf_fpga_slam.errors import ConfigError, StateError
from ekf_fpga_slam.models import inverse_measurement, measurement_model, motion_model
from ekf_fpga_slam.protocol import Augment, Predict, Request, Update

#: float32 rounding, as the host backend's frames are held to (test_frame_fusion)
F32_REL = 64 * float(np.finfo(np.float32).eps)
MU0, S0 = np.array([0.1, -0.2, 0.3]), np.diag([1e-3, 2e-3, 5e-4])
R_MEAS = np.diag([0.02, 0.003])


def _servers(backend: str, capacity: int, sc: Scenario, schedule: str = 'paper'
             ) -> tuple[Accelerator, Accelerator, OffloadServer, OffloadServer]:
    """A per-update and a per-frame accelerator of one backend, each behind a server."""
    cfg = AcceleratorConfig(backend=backend, capacity=capacity, schedule=schedule)
    seq = Accelerator(cfg, sc.ref.mu_v, sc.ref.Sigma[:3, :3], accel_epoch=1)
    fused = Accelerator(cfg, sc.ref.mu_v, sc.ref.Sigma[:3, :3], accel_epoch=1)
    if backend == 'emulate':
        per_update(seq)
        assert fused.backend.frame_updates == FRAME_FUSE         # the default: per frame
    else:
        seq.backend.host.fuse = 1                   # type: ignore[attr-defined]
        assert seq.backend.frame_updates == 1
    return seq, fused, OffloadServer(seq, 14.0), OffloadServer(fused, 14.0)


def _run_frames(backend: str, sc: Scenario, frames: int, capacity: int,
                schedule: str = 'paper') -> tuple[Accelerator, Accelerator, int]:
    """Feed the scenario's frames (one stamp each) to both; check every reply as it comes."""
    seq, fused, s1, s2 = _servers(backend, capacity, sc, schedule)
    scale = 1.0
    n = 0
    for f, ops in enumerate(sc.frames(frames), start=1):
        for op in ops:
            n += 1
            marginals = n % 3 == 0
            read = tuple(range(min(seq.n_features, 3))) if marginals else ()
            if not isinstance(op, Update | Predict):
                read = ()                     # read indices are checked after the op
            req = Request(n, 1, op, read=read, marginals=marginals, stamp_ns=f * 71_000_000)
            a, b = s1.handle(req), s2.handle(req)
            assert a.ok and b.ok, (a.error, b.error)
            if backend == 'emulate':          # bit for bit, reads inside the frame too
                for x, y in ((a.mu_v, b.mu_v), (a.Sigma_vv, b.Sigma_vv), (a.mu_f, b.mu_f),
                             (a.Sigma_vf, b.Sigma_vf), (a.Sigma_ff, b.Sigma_ff)):
                    assert x.tobytes() == y.tobytes(), (f, type(op).__name__)
        scale = max(scale, float(np.abs(sc.ref.Sigma).max()))
        for acc in (seq, fused):
            np.testing.assert_allclose(acc.covariance(), sc.ref.Sigma,
                                       atol=4 * F32_REL * scale)
            np.testing.assert_allclose(acc.mean(), sc.ref.mu, atol=2e-5)
        if backend == 'emulate':
            assert np.array_equal(seq.covariance(), fused.covariance())
            assert np.array_equal(seq.mean(), fused.mean())
        else:
            np.testing.assert_allclose(fused.covariance(), seq.covariance(),
                                       atol=F32_REL * scale, rtol=0)
    s1.close_iteration()
    s2.close_iteration()
    return seq, fused, n


@pytest.mark.parametrize('backend', ['emulate', 'host'])
@pytest.mark.parametrize('schedule', ['paper', 'reuse'])
def test_frames_match_per_update_and_reference(backend: str, schedule: str) -> None:
    sc = Scenario(seed=3, landmarks=40, per_frame=12, delete_every=7)
    seq, fused, _ = _run_frames(backend, sc, 30, 40, schedule)
    if backend == 'emulate':
        assert fused.backend.pending_updates == 0
        assert np.array_equal(seq.store.Sigma, fused.store.Sigma)    # stored bits as well


@settings(max_examples=6, deadline=None)
@given(seed=st.integers(0, 10_000), landmarks=st.integers(5, 40),
       per_frame=st.integers(1, 2 * FRAME_FUSE + 1), delete_every=st.sampled_from([0, 3, 8]),
       landmark_noise=st.sampled_from([0.0, 1e-6]), schedule=st.sampled_from(['paper', 'reuse']))
def test_random_frames_are_the_per_update_result_bit_for_bit(
        seed: int, landmarks: int, per_frame: int, delete_every: int, landmark_noise: float,
        schedule: str) -> None:
    sc = Scenario(seed=seed, landmarks=landmarks, per_frame=per_frame,
                  delete_every=delete_every, landmark_noise=landmark_noise)
    _run_frames('emulate', sc, 12, landmarks, schedule)


def _map(n: int, cfg: AcceleratorConfig, fuse: int = FRAME_FUSE, seed: int = 0,
         hypotheses: int = 1) -> tuple[Accelerator, OffloadServer]:
    acc = Accelerator(cfg, MU0, S0, accel_epoch=1, max_hypotheses=hypotheses)
    if fuse != FRAME_FUSE:
        acc.backend = EmulateBackend(cfg, fuse=fuse)
    server = OffloadServer(acc, cfg.rate_hz)
    rng = np.random.default_rng(seed)
    for k in range(n):
        z = np.array([1.5 + 4.0 * rng.random(), rng.uniform(-3.0, 3.0)])
        inv = inverse_measurement(MU0, z)
        assert server.handle(Request(k + 1, 1, Augment(k, inv.landmark, inv.Gv, inv.Gz,
                                                       R_MEAS), stamp_ns=1)).ok
    server.close_iteration()
    server.take_finished()
    return acc, server


def _frame(acc: Accelerator, server: OffloadServer, k: int, stamp: int,
           rng: np.random.Generator) -> None:
    """A prediction and k updates of features n−1, n−2, … (cycling), one stamp."""
    n = acc.n_features
    seq = acc.last_applied
    mu_v, _ = acc.pose()
    mm = motion_model(mu_v, 0.3, 0.05, 0.1, 0.05, 0.02)
    seq += 1
    assert server.handle(Request(seq, 1, Predict(mm.mu_v, mm.F, mm.Q), stamp_ns=stamp)).ok
    for e in range(k):
        i = n - 1 - e % n
        lm = acc.mean()[3 + 2 * i:5 + 2 * i]
        meas = measurement_model(acc.pose()[0], lm)
        seq += 1
        op = Update(i, rng.normal(0.0, 0.05, 2), meas.Hv, meas.Hf, R_MEAS)
        assert server.handle(Request(seq, 1, op, stamp_ns=stamp)).ok


@pytest.mark.parametrize('k', [1, 4, FRAME_FUSE, 2 * FRAME_FUSE])
@pytest.mark.parametrize('fuse', [1, FRAME_FUSE])
@pytest.mark.parametrize('schedule', ['paper', 'reuse'])
def test_server_frame_figures_are_the_schedules(k: int, fuse: int, schedule: str) -> None:
    """Cycles, FLOPs per key and bytes per bank of an input = frame_report (read-backs and
    the pass included); the frame's (6) FLOPs = k per-update (6) plus the early reads."""
    n = 20
    cfg = AcceleratorConfig(capacity=n, schedule=schedule)
    acc, server = _map(n, cfg, fuse)
    _frame(acc, server, k, 2, np.random.default_rng(1))
    server.close_iteration()
    it = server.take_finished()[-1]
    want = frame_report(n, k, cfg, fuse)
    assert it.cycles == want.cycles
    assert it.emulated_s == pytest.approx(want.time_s)
    assert dict(it.flops) == want.flops
    wb = [b.read_bytes for b in want.bank_bytes], [b.write_bytes for b in want.bank_bytes]
    assert it.bank_read.tolist() == wb[0] and it.bank_written.tolist() == wb[1]
    assert acc.backend.pending_updates == 0
    m = 3 + 2 * n
    per = frame_report(n, k, cfg, 1).flops['6']
    slots = [e % fuse for e in range(k)] if fuse > 1 else [0] * k
    early = sum(8 * u * (m - 3) + (8 * u * (m - 5) if schedule == 'paper' else 0)
                for u in slots)
    assert want.flops['6'] == per + early
    assert want.flops['11'] == frame_report(n, k, cfg, 1).flops['11']


def test_a_frame_moves_fewer_bytes_and_cycles() -> None:
    cfg = AcceleratorConfig()
    seq, fused = frame_report(1000, 8, cfg, 1), frame_report(1000, 8, cfg, FRAME_FUSE)
    assert fused.read_bytes + fused.write_bytes < (seq.read_bytes + seq.write_bytes) / 3
    assert fused.cycles < seq.cycles
    assert fused.total_flops >= seq.total_flops


@pytest.mark.parametrize('arith', [('word', 'word'), ('float64', 'word'),
                                   ('float64', 'float64')])
@pytest.mark.parametrize('schedule', ['paper', 'reuse'])
@pytest.mark.parametrize('pes,buffer,banks', [(4, 8, 4), (3, 2, 2)])
def test_literal_pes_execute_a_frame_bit_for_bit(schedule: str, pes: int, buffer: int,
                                                  banks: int, arith: tuple[str, str]) -> None:
    """Word-by-word PEs on the frame schedules (a feature observed twice in the frame) give
    the vectorised backend's bits, for each PE arithmetic (accumulator, registers); their
    bytes and busy cycles are the timing model's."""
    n = 5
    cfg = AcceleratorConfig(pes=pes, buffer=buffer, banks=banks, schedule=schedule,
                            capacity=n, accumulator=arith[0], registers=arith[1])
    acc, _ = _map(n, cfg)
    lit = BankedStore(cfg, gain_columns=acc.backend.gain_columns)
    assert lit.W.shape[1] == 2 * 2 * FRAME_FUSE            # W' and Bᵀ of every slot
    m = acc.store.dim
    lit.dim = m
    lit.Sigma[:m, :m] = acc.store.Sigma[:m, :m]
    lit.set_robot(acc.store.robot_register())
    lit.mu[:m] = acc.store.mu[:m]
    rng = np.random.default_rng(3)
    for u, i in enumerate((4, 1, 4, 0)):
        lm = acc.mean()[3 + 2 * i:5 + 2 * i]
        meas = measurement_model(acc.pose()[0], lm)
        op = Update(i, rng.normal(0.0, 0.05, 2), meas.Hv, meas.Hf, R_MEAS)
        before, acc_before = lit.traffic(), acc.store.traffic()
        acc.apply(op)
        sched = frame_update_schedule(m, i, buffer, u, schedule)
        chip = chip_inputs(op, lit.reg_dtype)
        chip['zero'] = np.zeros((2, 2 * u), dtype=lit.reg_dtype)
        busy = execute(sched, lit, chip, cfg)
        assert acc.backend.pending_updates == u + 1
        assert np.array_equal(acc.store.Sigma[:m, :m], lit.Sigma[:m, :m]), u
        assert np.array_equal(acc.store.mu[:m], lit.mu[:m]), u
        assert np.array_equal(acc.store.robot_register(), lit.robot_register()), u
        _same_traffic(sched, cfg, lit, before, acc, acc_before, busy)
    before, acc_before = lit.traffic(), acc.store.traffic()
    acc.end_input()
    sched = frame_pass_schedule(m, 4, buffer)
    busy = execute(sched, lit, {}, cfg)
    assert np.array_equal(acc.store.Sigma[:m, :m], lit.Sigma[:m, :m])
    _same_traffic(sched, cfg, lit, before, acc, acc_before, busy)


def _same_traffic(sched, cfg, lit, before, acc, acc_before, busy) -> None:  # type: ignore
    rep = time_schedule(sched, cfg)
    lit_r, lit_w = lit.reads - before[0], lit.writes - before[1]
    assert np.array_equal(lit_r, acc.store.reads - acc_before[0])
    assert np.array_equal(lit_w, acc.store.writes - acc_before[1])
    assert [b.read_bytes for b in rep.bank_bytes] == list(lit_r * cfg.word_bytes)
    assert [b.write_bytes for b in rep.bank_bytes] == list(lit_w * cfg.word_bytes)
    for step, cyc, stp in zip(sched.steps, busy, rep.steps, strict=True):
        if isinstance(step, MatOp):
            assert cyc == stp.compute_cycles


def test_a_refused_update_inside_a_frame_leaves_the_state() -> None:
    n = 6
    cfg = AcceleratorConfig(capacity=n)
    acc, server = _map(n, cfg)
    _frame(acc, server, 3, 2, np.random.default_rng(2))
    assert acc.backend.pending_updates == 3
    before = (acc.covariance().tobytes(), acc.mean().tobytes())
    meas = measurement_model(acc.pose()[0], acc.mean()[5:7])
    bad = Update(1, np.zeros(2), meas.Hv, meas.Hf, -np.eye(2))    # S is not PD
    r = server.handle(Request(acc.last_applied + 1, 1, bad, stamp_ns=2))
    assert not r.ok and 'positive definite' in r.error
    assert (acc.covariance().tobytes(), acc.mean().tobytes()) == before
    assert acc.backend.pending_updates == 3


def test_operations_that_need_the_whole_covariance_run_the_pass_first() -> None:
    n = 6
    cfg = AcceleratorConfig(capacity=n + 1)
    acc, server = _map(n, cfg)
    _frame(acc, server, 3, 2, np.random.default_rng(4))
    want = acc.covariance()
    inv = inverse_measurement(acc.pose()[0], np.array([2.0, 0.4]))
    m = 3 + 2 * n
    res = acc.apply(Augment(99, inv.landmark, inv.Gv, inv.Gz, R_MEAS))
    assert acc.backend.pending_updates == 0
    assert np.array_equal(acc.covariance()[:m, :m], want)
    assert res.report.cycles == (time_schedule(frame_pass_schedule(m, 3, cfg.buffer),
                                               cfg).cycles
                                 + time_schedule(augment_schedule(m, cfg.buffer), cfg).cycles)
    _frame(acc, server, 2, 3, np.random.default_rng(5))
    assert acc.backend.pending_updates == 2
    acc.check_health()                                  # reads Σ whole: after the pass
    assert acc.backend.pending_updates == 0


def test_frame_errors() -> None:
    cfg = AcceleratorConfig(capacity=3)
    with pytest.raises(ConfigError, match=rf'fuse must be an integer in \[1, {FRAME_FUSE}\], '
                                          r'not 0'):
        EmulateBackend(cfg, fuse=0)
    with pytest.raises(StateError, match='the slot must be >= 0, not -1'):
        frame_update_schedule(9, 0, 8, -1)
    with pytest.raises(StateError, match='feature index must be < 3, not 3'):
        frame_update_schedule(9, 3, 8, 0)
    with pytest.raises(StateError, match='a frame pass needs >= 1 pending update, not 0'):
        frame_pass_schedule(9, 0, 8)
    with pytest.raises(ConfigError, match='a frame needs 0 <= k <= n and fuse >= 1'):
        frame_report(2, 3, cfg)
    acc, server = _map(3, cfg)
    _frame(acc, server, 1, 2, np.random.default_rng(0))
    be, store = acc.backend, acc.store
    with pytest.raises(StateError, match='must not run with 1 downdates pending'):
        be.delete(store, delete_schedule(store.dim, 0))
    narrow = BankedStore(cfg)                    # gain banks for one W' only
    narrow.dim = store.dim
    with pytest.raises(StateError, match='the gain banks must hold 4 columns for slot 0, '
                                         'not 2'):
        EmulateBackend(cfg).innovation(narrow, frame_update_schedule(store.dim, 0, 8, 0),
                                       np.ones((2, 5)), np.eye(2))
    assert math.isfinite(float(acc.covariance().sum()))


def test_blocked_frame_pass_is_bit_exact(monkeypatch: pytest.MonkeyPatch) -> None:
    """Row blocks of 5 (a ragged last one) in the pass and in the per-update (6)."""
    from ekf_fpga_slam.accelerator import emulate

    monkeypatch.setattr(emulate, 'MIN_BLOCK_ROWS', 1)
    monkeypatch.setattr(emulate, 'SCRATCH_ELEMENTS', 5 * 19)
    sc = Scenario(seed=8, landmarks=12, per_frame=6)
    seq, fused, _ = _run_frames('emulate', sc, 10, 12)
    be = fused.backend
    assert isinstance(be, EmulateBackend) and be.block_rows(fused.store.dim) < 12
    assert np.array_equal(seq.store.Sigma, fused.store.Sigma)


def test_a_branch_inside_a_frame_copies_the_state_as_it_stands() -> None:
    """The source's pending frame is applied before the copy; both slots then go on alike."""
    from ekf_fpga_slam.protocol import Branch

    cfg = AcceleratorConfig(capacity=6)
    acc, server = _map(6, cfg, hypotheses=2)
    seq_acc, seq_server = _map(6, cfg, fuse=1)
    for a, s in ((acc, server), (seq_acc, seq_server)):
        _frame(a, s, 3, 2, np.random.default_rng(1))
    assert acc.backend.pending_updates == 3
    assert server.handle(Request(acc.last_applied + 1, 1, Branch(0, 1), stamp_ns=2)).ok
    assert acc.backend.pending_updates == 0
    want = seq_acc.covariance()
    assert np.array_equal(acc.covariance(), want)
    acc.select(1)
    assert np.array_equal(acc.covariance(), want) and acc.backend.pending_updates == 0
    acc.select(0)
