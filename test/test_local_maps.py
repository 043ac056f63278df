"""Local maps: the textbook join, the accelerator's Join on every backend, PE bit-exactness."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import ekf_fpga_slam.accelerator.host  # noqa: F401  (registers the host backend)
from ekf_fpga_slam.accelerator.config import AcceleratorConfig
from ekf_fpga_slam.accelerator.machine import Accelerator
from ekf_fpga_slam.accelerator.pe import execute
from ekf_fpga_slam.accelerator.schedule import (
    MatOp,
    frame_pass_schedule,
    fuse_schedule,
    join_registers,
    join_schedule,
)
from ekf_fpga_slam.accelerator.store import BankedStore
from ekf_fpga_slam.accelerator.timing import OpReport, join_report, time_schedule
from ekf_fpga_slam.bags.sim import SimConfig, simulate
from ekf_fpga_slam.errors import CapacityError, ConfigError, ProtocolError, StateError
from ekf_fpga_slam.evaluation.evaluate import evaluate
from ekf_fpga_slam.models import se2_compose
from ekf_fpga_slam.protocol import Augment, Join, Predict, Update
from ekf_fpga_slam.reference import ReferenceEkf, reference_join
from ekf_fpga_slam.softcore.local_maps import LocalMapper

MU0, S0 = np.array([1.0, 2.0, 0.3]), np.diag([0.01, 0.02, 0.005])


def _spd(rng: np.random.Generator, n: int) -> np.ndarray:
    A = rng.normal(size=(n, n)) * 0.2
    return A @ A.T + 0.05 * np.eye(n)


def _fill(rng: np.random.Generator, targets: list, ids: list[int]) -> ReferenceEkf:
    """Build a local map from the origin (zero covariance) on every target and a reference."""
    loc = ReferenceEkf(np.zeros(3), np.zeros((3, 3)))
    ops: list = [Predict(np.array([0.4, 0.1, 0.2]), np.eye(3) + rng.normal(size=(3, 3)) * 0.05,
                         _spd(rng, 3) * 0.1)]
    for lid in ids:
        ops.append(Augment(lid, rng.normal(size=2) * 3, rng.normal(size=(2, 3)),
                           np.eye(2) + rng.normal(size=(2, 2)) * 0.1, np.eye(2) * 0.05))
    if ids:
        ops.append(Update(0, rng.normal(size=2) * 0.05, rng.normal(size=(2, 3)),
                          rng.normal(size=(2, 2)), np.eye(2) * 0.1))
    for op in ops:
        loc.apply(op)
        for t in targets:
            t.apply(op)
    return loc


def _join_op(mu_b: np.ndarray, loc: ReferenceEkf, global_ids: list[int]) -> Join:
    n = loc.n_features
    return LocalMapper.join_op(mu_b, loc.mu[:3], loc.mu[3:].reshape(n, 2),
                               np.asarray(loc.ids), np.asarray(global_ids, dtype=np.int64))


def _local(backend: str, precision: str, capacity: int = 20) -> Accelerator:
    cfg = AcceleratorConfig(backend=backend, precision=precision, mapping='local',
                            capacity=capacity, local_capacity=10)
    return Accelerator(cfg, MU0, S0, accel_epoch=0)


def test_reference_join_is_the_linearised_composition():
    """No pairs: Σ' = J diag(Σ_G, Σ_L) Jᵀ with J by central differences of the composition."""
    rng = np.random.default_rng(1)
    mG = np.r_[MU0, rng.normal(size=4)]
    mL = rng.normal(size=3 + 6)
    SG, SL = _spd(rng, mG.size), _spd(rng, mL.size)

    def f(z: np.ndarray) -> np.ndarray:
        b, r, lm = z[:3], z[mG.size:mG.size + 3], z[mG.size + 3:].reshape(-1, 2)
        pts = se2_compose(b, np.c_[lm, np.zeros(len(lm))])[:, :2].reshape(-1)
        return np.r_[se2_compose(b, r), z[3:mG.size], pts]

    z0 = np.r_[mG, mL]
    J = np.column_stack([(f(z0 + e) - f(z0 - e)) / 2e-6 for e in np.eye(z0.size) * 1e-6])
    P = np.block([[SG, np.zeros((SG.shape[0], SL.shape[0]))],
                  [np.zeros((SL.shape[0], SG.shape[0])), SL]])
    mu, Sigma, ids = reference_join(mG, SG, [7, 8], mL, SL, [1, 2, 3], [])
    assert ids == [7, 8, 1, 2, 3]
    np.testing.assert_allclose(mu, f(z0), atol=1e-12)
    np.testing.assert_allclose(Sigma, J @ P @ J.T, atol=1e-7)


def test_reference_join_fuses_pairs_by_conditioning():
    """A pair is the Gaussian conditioned on g − n = 0, then the duplicate deleted."""
    rng = np.random.default_rng(2)
    mG, mL = np.r_[MU0, rng.normal(size=4)], rng.normal(size=3 + 4)
    SG, SL = _spd(rng, mG.size), _spd(rng, mL.size)
    mu0, S_0, _ = reference_join(mG, SG, [7, 8], mL, SL, [8, 9], [])
    mu, Sigma, ids = reference_join(mG, SG, [7, 8], mL, SL, [8, 9], [(1, 0)])
    H = np.zeros((2, mu0.size))
    H[:, 5:7], H[:, 7:9] = np.eye(2), -np.eye(2)
    K = S_0 @ H.T @ np.linalg.inv(H @ S_0 @ H.T)
    post_mu, post_S = mu0 - K @ (H @ mu0), S_0 - K @ H @ S_0
    keep = [0, 1, 2, 3, 4, 5, 6, 9, 10]          # the duplicate (7, 8) removed: 9 moves in
    assert ids == [7, 8, 9]
    np.testing.assert_allclose(mu, post_mu[keep], atol=1e-12)
    np.testing.assert_allclose(Sigma, post_S[np.ix_(keep, keep)], atol=1e-12)


@pytest.mark.parametrize('backend,precision,tol', [
    ('emulate', 'float64', 1e-12), ('reference', 'float64', 1e-12), ('host', 'float64', 1e-12),
    ('emulate', 'float32', 2e-5), ('host', 'float32', 2e-5)])
def test_join_on_the_accelerator_equals_the_reference(backend, precision, tol):
    rng = np.random.default_rng(3)
    acc = _local(backend, precision)
    G = (MU0.copy(), S0.copy(), [])
    for ids in ([0, 1, 2], [2, 3, 1, 4], [5], []):
        loc = _fill(rng, [acc], ids)
        loc.mu, loc.Sigma = acc.mean(), acc.covariance()   # the accelerator's own rounding
        op = _join_op(acc.global_pose()[0], loc, list(acc.global_ids[:acc.global_store_features]))
        res = acc.apply(op)
        where = {lid: g for g, lid in enumerate(G[2])}
        pairs = [(where[lid], i) for i, lid in enumerate(loc.ids) if lid in where]
        assert list(op.pairs) == pairs
        G = reference_join(G[0], G[1], G[2], loc.mu, loc.Sigma, loc.ids, pairs)
        assert res.kind == 'join' and acc.n_features == 0
        np.testing.assert_array_equal(acc.mean(), np.zeros(3))
        np.testing.assert_array_equal(acc.covariance(), np.zeros((3, 3)))
        assert acc.global_ids[:len(G[2])].tolist() == G[2]
        scale = max(1.0, float(np.abs(G[1]).max()))
        np.testing.assert_allclose(acc.global_mean(), G[0], atol=tol * 10)
        np.testing.assert_allclose(acc.global_covariance(), G[1], atol=tol * scale)
    assert acc.joins == 4 and acc.fused == 2 and acc.unfused == 0
    ids, xy, cov = acc.global_landmarks()
    assert ids.tolist() == G[2] and xy.shape == (6, 2) and cov.shape == (6, 2, 2)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 4), st.integers(0, 4), st.integers(0, 4), st.integers(0, 10_000))
def test_join_random_small_maps(n_global, n_local, n_shared, seed):
    """Random global and local maps, random shared ids: emulate float64 = the reference."""
    rng = np.random.default_rng(seed)
    acc = _local('emulate', 'float64')
    first = _fill(rng, [acc], list(range(n_global)))
    first.mu, first.Sigma = acc.mean(), acc.covariance()
    acc.apply(_join_op(MU0, first, []))
    G = reference_join(MU0, S0, [], first.mu, first.Sigma, first.ids, [])
    shared = list(rng.permutation(n_global)[:min(n_shared, n_global, n_local)])
    ids = [int(x) for x in shared] + list(range(100, 100 + n_local - len(shared)))
    loc = _fill(rng, [acc], [int(x) for x in rng.permutation(ids)])
    loc.mu, loc.Sigma = acc.mean(), acc.covariance()
    op = _join_op(acc.global_pose()[0], loc, G[2])
    acc.apply(op)
    G = reference_join(G[0], G[1], G[2], loc.mu, loc.Sigma, loc.ids, list(op.pairs))
    assert acc.global_ids[:len(G[2])].tolist() == G[2]
    np.testing.assert_allclose(acc.global_mean(), G[0], atol=1e-10)
    np.testing.assert_allclose(acc.global_covariance(), G[1], atol=1e-10)


@pytest.mark.parametrize('precision', ['float32', 'float64'])
@pytest.mark.parametrize('pes,buffer,banks', [(4, 8, 4), (3, 2, 2)])
def test_join_and_fuse_bit_exact_to_the_pes(precision, pes, buffer, banks):
    """The vectorised join and fuse equal literal PE execution bit for bit; bytes = timing."""
    cfg = AcceleratorConfig(pes=pes, buffer=buffer, banks=banks, precision=precision,
                            capacity=12)
    rng = np.random.default_rng(4)
    vec, lit = BankedStore(cfg), BankedStore(cfg)
    m, L = 3 + 2 * 3, 3
    S = _spd(rng, m).astype(cfg.dtype)
    for st_ in (vec, lit):
        st_.dim = m
        st_.Sigma[:m, :m] = S
        st_.mu[:m, 0] = rng.normal(size=m).astype(cfg.dtype) if st_ is vec else vec.mu[:m, 0]
    loc = ReferenceEkf(np.zeros(3), np.zeros((3, 3)))
    loc.mu, loc.Sigma = rng.normal(size=3 + 2 * L), _spd(rng, 3 + 2 * L)
    loc.ids = [0, 11, 12]
    op = _join_op(vec.mu[:3, 0].astype(np.float64), loc, [10, 0, 5])
    regs = join_registers(np.r_[op.mu_b, op.mu_f.reshape(-1)], op.Jb, op.Jr, op.Jf, op.Rot,
                          loc.Sigma, cfg.dtype)
    sched = join_schedule(m, L, cfg.buffer)
    be = Accelerator(cfg, MU0, S0).backend
    be.join(vec, sched, dict(regs))
    busy = execute(sched, lit, dict(regs), cfg)
    md = sched.new_dim
    assert vec.dim == lit.dim == md
    assert np.array_equal(vec.Sigma[:md, :md], lit.Sigma[:md, :md])
    assert np.array_equal(vec.mu[:md], lit.mu[:md])
    rep = time_schedule(sched, cfg)
    assert np.array_equal(vec.reads, lit.reads) and np.array_equal(vec.writes, lit.writes)
    assert [b.read_bytes for b in rep.bank_bytes] == list(lit.reads * cfg.word_bytes)
    assert [b.write_bytes for b in rep.bank_bytes] == list(lit.writes * cfg.word_bytes)
    for step, cyc, s_ in zip(sched.steps, busy, rep.steps, strict=True):
        if isinstance(step, MatOp):
            assert cyc == s_.compute_cycles
    assert rep.flops['join'] > 0 and rep.cycles > 0
    # fuse local landmark 0 (id 0) into global landmark 1
    fs = fuse_schedule(md, 1, 3, cfg.buffer)
    H = np.hstack([np.eye(2), -np.eye(2)]).astype(cfg.dtype)
    R0 = np.zeros((2, 2), dtype=cfg.dtype)
    nu = be.fuse_nu(vec, fs, H)
    from ekf_fpga_slam.accelerator.backend import invert
    be.correct(vec, fs, H, invert(be.innovation(vec, fs, H, R0), cfg.dtype), nu)
    execute(fs, lit, {'H': H, 'R': R0, 'zero': np.zeros((2, 1), dtype=cfg.dtype)}, cfg)
    assert np.array_equal(vec.Sigma[:md, :md], lit.Sigma[:md, :md])
    assert np.array_equal(vec.mu[:md], lit.mu[:md])
    assert np.array_equal(vec.reads, lit.reads) and np.array_equal(vec.writes, lit.writes)
    assert time_schedule(fs, cfg).flops['fuse'] > 0
    # the fused pair agrees to rounding: h = f_g − f_n ≈ 0
    np.testing.assert_allclose(vec.mu[5:7, 0], vec.mu[9:11, 0],
                               atol=1e-5 if precision == 'float32' else 1e-12)


def test_join_cost_is_linear_in_the_global_map():
    """Without pairs a join's words and FLOPs grow as O(m·L), not O(m²)."""
    cfg = AcceleratorConfig(capacity=5000)
    small = time_schedule(join_schedule(3 + 2 * 1000, 20, cfg.buffer), cfg)
    large = time_schedule(join_schedule(3 + 2 * 4000, 20, cfg.buffer), cfg)
    assert large.flops['join'] < 4.5 * small.flops['join']
    assert sum(b.read_bytes for b in large.bank_bytes) < \
        4.5 * sum(b.read_bytes for b in small.bank_bytes)


@pytest.mark.parametrize('backend', ['emulate', 'host'])
@pytest.mark.parametrize('n_global,n_local,fused', [(3, 4, 0), (3, 4, 2), (5, 3, 3)])
def test_join_report_is_what_the_join_costs(backend, n_global, n_local, fused):
    """accel-report's join figures (timing model alone) = the report of an applied Join."""
    rng = np.random.default_rng(7)
    acc = _local(backend, 'float64')
    first = _fill(rng, [acc], list(range(n_global)))
    first.mu, first.Sigma = acc.mean(), acc.covariance()
    acc.apply(_join_op(MU0, first, []))
    ids = list(range(fused)) + list(range(100, 100 + n_local - fused))  # shared ones first
    loc = _fill(rng, [acc], ids)
    u, m_local = acc.backend.pending_updates, acc.store.dim
    res = acc.apply(_join_op(acc.global_pose()[0], loc,
                             list(acc.global_ids[:acc.global_store_features])))
    assert acc.fused == fused
    want = join_report(n_global, n_local, fused, acc.config)
    if u:                                 # the local map's frame pass comes first (emulate)
        want = OpReport.combine('join', [time_schedule(frame_pass_schedule(
            m_local, u, acc.config.buffer), acc.config), want], acc.config.clock_hz)
    assert (res.report.cycles, res.report.flops, res.report.bank_bytes) == \
        (want.cycles, want.flops, want.bank_bytes)
    assert want.flops['fuse'] > 0 if fused else want.flops['fuse'] == 0


def test_join_report_errors():
    cfg = AcceleratorConfig(capacity=0)
    with pytest.raises(ConfigError, match=r'fused <= min\(n_global, n_local\).*fused=5'):
        join_report(3, 4, 5, cfg)
    with pytest.raises(ConfigError, match='n_global=-1'):
        join_report(-1, 4, 0, cfg)


def test_join_errors_leave_the_state_untouched():
    acc = _local('emulate', 'float64')
    loc = _fill(np.random.default_rng(5), [acc], [0, 1])
    before = acc.covariance(), acc.global_covariance()
    with pytest.raises(StateError, match='join must carry the local map of 2 landmarks, not 1'):
        acc.apply(LocalMapper.join_op(MU0, loc.mu[:3], loc.mu[3:5].reshape(1, 2),
                                      np.array([0]), np.zeros(0, dtype=np.int64)))
    bad = dataclasses.replace(_join_op(MU0, loc, []), pairs=((0, 1),))
    with pytest.raises(StateError, match='join pairs must name global landmarks < 0, not 0'):
        acc.apply(bad)
    np.testing.assert_array_equal(acc.covariance(), before[0])
    np.testing.assert_array_equal(acc.global_covariance(), before[1])
    glob = Accelerator(AcceleratorConfig(capacity=4), MU0, S0)
    with pytest.raises(StateError, match="join needs mapping 'local', not 'global'"):
        glob.apply(_join_op(MU0, ReferenceEkf(np.zeros(3), np.zeros((3, 3))), []))
    with pytest.raises(StateError, match="global_pose needs mapping 'local'"):
        glob.global_pose()


def test_join_refuses_a_full_global_map():
    acc = _local('emulate', 'float64', capacity=2)
    loc = _fill(np.random.default_rng(6), [acc], [0, 1, 2])
    with pytest.raises(CapacityError, match='global landmarks must be <= capacity 2, not 3'):
        acc.apply(_join_op(MU0, loc, []))
    assert acc.n_features == 3 and acc.global_store_features == 0


def test_join_protocol_and_config_validation():
    z = np.zeros
    with pytest.raises(ProtocolError, match='pairs must name each index once'):
        Join(z(3), np.eye(3), np.eye(3), z((2, 2)), z((2, 2, 3)), np.eye(2), ((0, 0), (1, 0)))
    with pytest.raises(ProtocolError, match='pairs must name each index once and local '
                                            'indices < 2'):
        Join(z(3), np.eye(3), np.eye(3), z((2, 2)), z((2, 2, 3)), np.eye(2), ((0, 2),))
    with pytest.raises(ProtocolError, match=r'Jf must have shape \(2, 2, 3\)'):
        Join(z(3), np.eye(3), np.eye(3), z((2, 2)), z((1, 2, 3)), np.eye(2))
    with pytest.raises(ConfigError, match="mapping must be one of"):
        AcceleratorConfig(mapping='tiles')
    with pytest.raises(ConfigError, match='local_map_landmarks or local_map_distance must be'):
        LocalMapper(0, 0.0)
    with pytest.raises(ConfigError, match='local_map_distance must be finite and >= 0'):
        LocalMapper(10, -1.0)


def test_local_mode_end_to_end_backends_agree_in_float64():
    """A synthetic world, mapping: local through SoftCore: the emulated PEs and the host
    backend give the same local maps in float64, each landmark once, and an ATE within
    reach of one global map's."""
    from ekf_fpga_slam.evaluation.pipeline import run_pipeline

    w = simulate(SimConfig(landmarks=80, duration=20.0, seed=3, speed=2.0))
    data, params = w.to_input_bag(), w.params()
    local = {'capacity': 100, 'mapping': 'local', 'local_map_landmarks': 12,
             'precision': 'float64'}
    emu = run_pipeline(data, params, backend='emulate', **local)
    host = run_pipeline(data, params, backend='host', **local)
    assert emu.estimates.poses.stamps.size == host.estimates.poses.stamps.size
    np.testing.assert_allclose(emu.estimates.poses.poses, host.estimates.poses.poses,
                               atol=1e-8)
    np.testing.assert_allclose(emu.estimates.poses.cov, host.estimates.poses.cov, atol=1e-10)
    a, r = emu.estimates.final_map, host.estimates.final_map
    assert sorted(a.ids.tolist()) == sorted(r.ids.tolist())
    assert len(set(a.ids.tolist())) == len(a)              # each landmark once
    rep = evaluate(emu.estimates, data.truth, data.truth_map, by_id=True).report
    glob = evaluate(run_pipeline(data, params, capacity=100, precision='float64').estimates,
                    data.truth, data.truth_map, by_id=True).report
    assert rep['pose']['ate_rmse_m'] < 2.0 * glob['pose']['ate_rmse_m'] + 0.1


def test_join_through_the_channel_and_the_message_adapters():
    """A Join request survives encoding; its reply carries the new base pose."""
    from ekf_fpga_slam.protocol import Request
    from msg_adapters.offload import msg_to_reply, msg_to_request, reply_to_msg, request_to_msg

    acc = _local('emulate', 'float64')
    loc = _fill(np.random.default_rng(7), [acc], [0, 1])
    loc.mu, loc.Sigma = acc.mean(), acc.covariance()
    acc.apply(_join_op(MU0, loc, []))
    loc = _fill(np.random.default_rng(8), [acc], [1, 5])
    loc.mu, loc.Sigma = acc.mean(), acc.covariance()
    op = _join_op(acc.global_pose()[0], loc, [0, 1])
    assert op.pairs == ((1, 0),)
    req = msg_to_request(request_to_msg(Request(seq=1, epoch=3, op=op)))
    assert isinstance(req.op, Join) and req.op.pairs == op.pairs
    np.testing.assert_array_equal(req.op.Jf, op.Jf)
    reply = msg_to_reply(reply_to_msg(acc.handle(req)))
    assert reply.ok and reply.n_features == 0
    np.testing.assert_allclose(reply.mu_v, acc.global_pose()[0])
    np.testing.assert_allclose(reply.Sigma_vv, acc.global_pose()[1])
    assert acc.global_ids[:3].tolist() == [0, 1, 5]
    empty = Join(np.zeros(3), np.eye(3), np.eye(3), np.zeros((0, 2)), np.zeros((0, 2, 3)),
                 np.eye(2))
    assert msg_to_request(request_to_msg(Request(seq=2, epoch=3, op=empty))).op.n_local == 0


def test_join_cost_on_the_timing_topic():
    """The per-input timing (accelerator/timing) names the part of its cycles a Join took."""
    from ekf_fpga_slam.accelerator.server import OffloadServer
    from ekf_fpga_slam.protocol import Request

    acc = _local('emulate', 'float64')
    server = OffloadServer(acc, rate_hz=14.0)
    loc = _fill(np.random.default_rng(7), [acc], [0, 1])
    loc.mu, loc.Sigma = acc.mean(), acc.covariance()
    pred = Predict(np.array([0.1, 0.0, 0.0]), np.eye(3), np.eye(3) * 1e-4)
    r1 = server.handle(Request(seq=1, epoch=3, op=pred, stamp_ns=10))
    r2 = server.handle(Request(seq=2, epoch=3, op=_join_op(MU0, loc, []), stamp_ns=10))
    it = server.close_iteration()
    assert it is not None and r1.ok and r2.ok
    v = it.values(14.0)
    assert v['ops'] == 'join=1 predict=1'
    assert v['join_cycles'] == r2.cycles > 0 and v['emulated_cycles'] == r1.cycles + r2.cycles
    assert v['join_emulated_time_s'] == pytest.approx(r2.emulated_s)
    assert v['flops_join'] > 0


@pytest.mark.parametrize('backend', ['emulate', 'host'])
def test_softcore_local_mode_end_to_end(backend):
    """SoftCore + Accelerator in process, mapping: local, float32: the float64 run's estimate."""
    from ekf_fpga_slam.evaluation.pipeline import run_pipeline

    w = simulate(SimConfig(landmarks=80, duration=20.0, seed=3, speed=2.0))
    data, params = w.to_input_bag(), w.params()
    run = run_pipeline(data, params, capacity=100, mapping='local', local_map_landmarks=12,
                       backend=backend)
    ref = run_pipeline(data, params, capacity=100, mapping='local', local_map_landmarks=12,
                       backend='host', precision='float64')
    got = evaluate(run.estimates, data.truth, data.truth_map, by_id=True).report
    want = evaluate(ref.estimates, data.truth, data.truth_map, by_id=True).report
    assert got['pose']['ate_rmse_m'] == pytest.approx(want['pose']['ate_rmse_m'], rel=1e-3)
    assert got['pose']['nees_share_in_95'] == pytest.approx(
        want['pose']['nees_share_in_95'], abs=0.01)
    m = run.estimates.final_map
    assert len(set(m.ids.tolist())) == len(m) == len(ref.estimates.final_map)
    assert got['map']['landmark_rmse_m'] == pytest.approx(want['map']['landmark_rmse_m'],
                                                          rel=1e-3)
    assert run.totals['failed_ops'] == 0


def test_softcore_local_mode_config():
    from ekf_fpga_slam.parameters import Values, accelerator_config, softcore_config
    from ekf_fpga_slam.softcore.config import SoftCoreConfig

    base = {'range_std': 0.1, 'bearing_std': 0.01, 'v_std': 0.1, 'omega_std': 0.05}
    cfg = Values({**base, 'mapping': 'local', 'local_map_distance': 20.0})
    assert softcore_config(cfg).local_maps == LocalMapper(60, 20.0)
    acc = accelerator_config(cfg)
    assert acc.mapping == 'local' and acc.local_capacity == 124
    assert softcore_config(Values(base)).local_maps is None
    with pytest.raises(ConfigError, match="mapping must be one of"):
        Values({**base, 'mapping': 'tiles'})
    with pytest.raises(ConfigError, match='local_map_landmarks or local_map_distance'):
        softcore_config(Values({**base, 'mapping': 'local', 'local_map_landmarks': 0}))
    with pytest.raises(ConfigError, match="start must be 'reset' with local maps"):
        SoftCoreConfig(**base, local_maps=LocalMapper(10, 0.0), start='resume')


def _recorded_run(backend: str) -> tuple[Accelerator, list]:
    """Drive a local-mode accelerator through frames and joins; return it and its ops."""
    from ekf_fpga_slam.protocol import Request

    rng = np.random.default_rng(9)
    acc = _local(backend, 'float32')
    ops: list = []

    def send(op: object) -> None:
        ops.append(op)
        assert acc.handle(Request(len(ops), 7, op)).ok

    for ids in ([0, 1, 2], [2, 3], [3, 4, 0]):
        send(Predict(np.array([0.4, 0.1, 0.2]), np.eye(3), np.eye(3) * 1e-3))
        for lid in ids:
            send(Augment(lid, rng.normal(size=2) * 3, rng.normal(size=(2, 3)),
                         np.eye(2), np.eye(2) * 0.05))
        send(Update(0, rng.normal(size=2) * 0.05, rng.normal(size=(2, 3)),
                    rng.normal(size=(2, 2)), np.eye(2) * 0.1))
        n = acc.n_features
        mu = acc.mean()
        send(LocalMapper.join_op(acc.global_pose()[0], mu[:3], mu[3:].reshape(n, 2),
                                 acc.ids[:n], acc.global_ids[:acc.global_store_features]))
    send(Predict(np.array([0.2, 0.0, 0.1]), np.eye(3), np.eye(3) * 1e-3))
    return acc, ops


def _same_local_state(a: Accelerator, b: Accelerator) -> None:
    np.testing.assert_array_equal(a.mean(), b.mean())
    np.testing.assert_array_equal(a.covariance(), b.covariance())
    np.testing.assert_array_equal(a.global_mean(), b.global_mean())
    np.testing.assert_array_equal(a.global_covariance(), b.global_covariance())
    assert a.global_ids.tolist() == b.global_ids.tolist()


@pytest.mark.parametrize('backend', ['emulate', 'host'])
@pytest.mark.parametrize('crash_after', [6, 13, 19])
def test_local_mode_crash_and_restart_ends_equal_to_an_uninterrupted_run(tmp_path, backend,
                                                                         crash_after):
    """Both maps are checkpointed; a restart replays the lost operations (joins included)."""
    from ekf_fpga_slam.accelerator.checkpoint import CheckpointDir
    from ekf_fpga_slam.protocol import Request

    whole, ops = _recorded_run(backend)
    cfg = whole.config
    a = Accelerator(cfg, MU0, S0, accel_epoch=1, checkpoints=CheckpointDir(tmp_path),
                    checkpoint_every_ops=4)
    for k, op in enumerate(ops[:crash_after]):
        assert a.handle(Request(k + 1, 7, op)).ok
    del a
    b = Accelerator(cfg, MU0, S0, accel_epoch=2, checkpoints=CheckpointDir(tmp_path),
                    checkpoint_every_ops=4)
    done = b.last_applied
    assert done == 4 * (crash_after // 4) and b.restored is not None
    for k, op in enumerate(ops[done:], start=done):
        assert b.handle(Request(k + 1, 7, op)).ok
    _same_local_state(whole, b)
    assert (tmp_path / 'global').is_dir()


def test_local_mode_restore_needs_both_maps(tmp_path):
    """A local checkpoint without its global one is passed over for an older pair."""
    from ekf_fpga_slam.accelerator.checkpoint import CheckpointDir, list_checkpoints
    from ekf_fpga_slam.protocol import Request

    _, ops = _recorded_run('emulate')
    cfg = _local('emulate', 'float32').config
    a = Accelerator(cfg, MU0, S0, accel_epoch=1, checkpoints=CheckpointDir(tmp_path))
    for k, op in enumerate(ops[:8]):
        a.handle(Request(k + 1, 7, op))
    older = a.checkpoint()
    for k, op in enumerate(ops[8:12], start=8):
        a.handle(Request(k + 1, 7, op))
    a.checkpoint()
    list_checkpoints(tmp_path / 'global')[0].unlink()      # the newest global file is lost
    b = Accelerator(cfg, MU0, S0, accel_epoch=2, checkpoints=CheckpointDir(tmp_path))
    assert older is not None and b.restored is not None
    assert b.restored.serial == older.serial and b.last_applied == 8
