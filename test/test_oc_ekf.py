"""The observability-constrained EKF (OC-EKF): its Jacobians and the filter it makes.

Global translation and rotation of the robot and the map together are unobservable; the
OC-EKF's motion Jacobian carries the basis N of those directions from one predicted pose to
the next and every update's Jacobian H satisfies H N = 0.
"""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from ekf_fpga_slam.accelerator.machine import Accelerator
from ekf_fpga_slam.bags.sim import SimConfig, simulate
from ekf_fpga_slam.errors import ConfigError
from ekf_fpga_slam.evaluation.evaluate import evaluate
from ekf_fpga_slam.evaluation.offline import run_reference
from ekf_fpga_slam.evaluation.pipeline import (
    drive,
    feed_input,
    initial_pose,
    input_events,
    run_pipeline,
)
from ekf_fpga_slam.models import (
    SensorPose,
    measurement_model,
    observability_constrained_H,
    unobservable_basis,
)
from ekf_fpga_slam.parameters import Values, accelerator_config, softcore_config
from ekf_fpga_slam.protocol import Augment, Join, Predict, Reply, Request, Reset, Status, Update
from ekf_fpga_slam.softcore.config import SoftCoreConfig
from ekf_fpga_slam.softcore.core import SoftCore

BASE = dict(range_std=0.05, bearing_std=0.01, v_std=0.05, omega_std=0.02)
OC = {'observability_constrained': True}


def _Nv(p: np.ndarray) -> np.ndarray:
    """The robot rows of the basis at pose p (rotation about the origin)."""
    return np.array([[1.0, 0.0, -p[1]], [0.0, 1.0, p[0]], [0.0, 0.0, 1.0]])


def _Nf(a: np.ndarray) -> np.ndarray:
    """A landmark's rows of the same basis."""
    return np.array([[1.0, 0.0, -a[1]], [0.0, 1.0, a[0]]])


coord = st.floats(-50.0, 50.0)


@settings(max_examples=200, deadline=None)
@given(x=coord, y=coord, th=st.floats(-math.pi, math.pi), r=st.floats(0.5, 30.0),
       b=st.floats(-math.pi, math.pi), sx=st.floats(-0.5, 0.5), sy=st.floats(-0.5, 0.5),
       syaw=st.floats(-1.0, 1.0), dp=st.lists(st.floats(-2.0, 2.0), min_size=5, max_size=5))
def test_the_projected_jacobians_leave_the_basis_unobserved(
        x: float, y: float, th: float, r: float, b: float, sx: float, sy: float, syaw: float,
        dp: list[float]) -> None:
    sensor = SensorPose(sx, sy, syaw)
    pose = np.array([x, y, th])
    lm = pose[:2] + r * np.array([math.cos(th + b), math.sin(th + b)])
    mm = measurement_model(pose, lm, sensor)
    lin, anchor = pose + np.array(dp[:3]), lm + np.array(dp[3:])
    Hv, Hf = observability_constrained_H(mm.Hv, mm.Hf, lin, anchor)
    scale = np.abs(np.hstack([mm.Hv, mm.Hf])).max() * (1.0 + np.abs(lin).max() +
                                                       np.abs(anchor).max())
    # H* N = 0 to rounding, N in either form (about the origin, about the robot)
    np.testing.assert_allclose(Hv @ _Nv(lin) + Hf @ _Nf(anchor), 0.0, atol=1e-12 * scale)
    np.testing.assert_allclose(np.hstack([Hv, Hf]) @ unobservable_basis(lin, anchor), 0.0,
                               atol=1e-12 * scale)
    # the least change: H − H* lies in the span of N (rows), and projecting again is a no-op
    N = unobservable_basis(lin, anchor)
    D = np.hstack([mm.Hv - Hv, mm.Hf - Hf])
    np.testing.assert_allclose(D @ N @ np.linalg.solve(N.T @ N, N.T), D, atol=1e-10 * scale)
    Hv2, Hf2 = observability_constrained_H(Hv, Hf, lin, anchor)
    np.testing.assert_allclose(np.hstack([Hv2, Hf2]), np.hstack([Hv, Hf]), atol=1e-12 * scale)
    # at the estimates themselves the textbook H already has H N = 0: unchanged
    Hv0, Hf0 = observability_constrained_H(mm.Hv, mm.Hf, pose, lm)
    np.testing.assert_allclose(np.hstack([Hv0, Hf0]), np.hstack([mm.Hv, mm.Hf]),
                               atol=1e-12 * scale)


def test_first_estimates_take_the_place_of_the_default_linearisation() -> None:
    assert SoftCoreConfig(**BASE).observability_constrained      # the default
    w = simulate(SimConfig(landmarks=15, duration=8, seed=4))
    fej = {'first_estimate_jacobians': True}
    both = run_reference(w.to_input_bag(), {**w.params(), **fej})
    alone = run_reference(w.to_input_bag(), {**w.params(), **fej,
                                             'observability_constrained': False})
    assert np.array_equal(both.ekf.Sigma, alone.ekf.Sigma)
    assert np.array_equal(both.ekf.mu, alone.ekf.mu)
    with pytest.raises(ConfigError, match=r"observability_constrained must be a bool, not 1"):
        SoftCoreConfig(**BASE, observability_constrained=1)  # type: ignore[arg-type]


def _constraint_residuals(params: dict[str, object], data: object) -> dict[str, float]:
    """Drive the soft-core over the float64 accelerator; return the largest |F N − N'|, |H N| and
    |G_v N_v − N_f| (relative) over every Predict, Update and Augment it sent."""
    cfg = Values({**params, 'precision': 'float64'})
    config = softcore_config(cfg)
    core = SoftCore(config)
    acc = Accelerator(accelerator_config(cfg), *initial_pose(cfg))
    worst = {'F': 0.0, 'H': 0.0, 'G': 0.0, 'updates': 0.0, 'joins': 0.0}
    prev = [np.array(config.mu_v0)]

    def rel(a: np.ndarray, b: np.ndarray) -> float:
        return float(np.abs(a - b).max() / (1.0 + np.abs(b).max()))

    def handle(req: Request) -> Reply:
        op = req.op
        if isinstance(op, Reset):  # a local map starts at its origin
            prev[0] = np.zeros(3) if config.local_maps is not None else np.array(op.mu_v)
        elif isinstance(op, Predict):
            worst['F'] = max(worst['F'], rel(op.F @ _Nv(prev[0]), _Nv(op.mu_v)))
            prev[0] = np.array(op.mu_v)
        elif isinstance(op, Update):
            a = core.table.first[op.index]
            HN = op.Hv @ _Nv(core._lin) + op.Hf @ _Nf(a)
            worst['H'] = max(worst['H'], rel(HN, np.zeros_like(HN)) /
                             (1.0 + float(np.abs(core._lin).max() + np.abs(a).max())))
            worst['updates'] += 1
        elif isinstance(op, Augment):
            a = op.mu_f + core._lin[:2] - core._mu_v[:2]
            worst['G'] = max(worst['G'], rel(op.Gv @ _Nv(core._lin), _Nf(a)))
        reply = acc.handle(req)
        if isinstance(op, Join) and reply.status == Status.OK:
            prev[0] = np.zeros(3)              # the next local map starts at its origin
            worst['joins'] += 1
        return reply
    drive(core, handle, data)  # type: ignore[arg-type]
    return worst


WORLD = SimConfig(landmarks=30, duration=20, seed=4)


@pytest.mark.parametrize(('world', 'extra'), [
    (WORLD, {}), (replace(WORLD, unknown_ids=True, clutter=0.5), {}),
    (replace(WORLD, unknown_ids=True, clutter=0.5),
     {'tentative_mode': 'provisional', 'delete_misses': 3}),
    (WORLD, {'max_predict_period': 0.0}),
    (SimConfig(landmarks=80, duration=20, seed=3, speed=2.0),
     {'mapping': 'local', 'local_map_landmarks': 12, 'capacity': 100})])
def test_every_jacobian_sent_keeps_the_unobservable_directions(
        world: SimConfig, extra: dict[str, object]) -> None:
    w = simulate(world)
    params = {**w.params(), **extra}
    oc = _constraint_residuals({**params, **OC}, w.to_input_bag())
    assert oc['updates'] > 50
    assert (oc['joins'] > 0) == ('mapping' in extra)
    assert oc['F'] < 1e-12 and oc['H'] < 1e-12 and oc['G'] < 1e-12
    # the textbook filter's H does not keep them: the test can tell the two apart
    plain = _constraint_residuals({**params, 'observability_constrained': False},
                                  w.to_input_bag())
    assert plain['H'] > 1e-6


@pytest.mark.parametrize('backend', ['emulate', 'host'])
@pytest.mark.parametrize('unknown', [False, True])
def test_pipeline_equals_the_float64_reference(backend: str, unknown: bool) -> None:
    w = simulate(SimConfig(landmarks=25, duration=20, seed=2, unknown_ids=unknown))
    params = {**w.params(), **OC}
    ref = run_reference(w.to_input_bag(), params)
    run = run_pipeline(w.to_input_bag(), params, precision='float64', backend=backend)
    np.testing.assert_allclose(run.estimates.poses.poses[-1], ref.ekf.mu[:3], atol=1e-7)
    np.testing.assert_allclose(run.estimates.poses.cov[-1], ref.ekf.Sigma[:3, :3], atol=1e-9)
    a, b = run.estimates.final_map, ref.estimates.final_map
    assert len(a) == len(b)
    np.testing.assert_allclose(np.sort(a.xy, axis=0), np.sort(b.xy, axis=0), atol=1e-7)
    # a filter of its own: not the textbook one, nor FEJ
    for other in ({'observability_constrained': False}, {'first_estimate_jacobians': True}):
        o = run_reference(w.to_input_bag(), {**w.params(), **other})
        assert not np.allclose(o.ekf.Sigma[:3, :3], ref.ekf.Sigma[:3, :3], rtol=1e-6)


@pytest.mark.parametrize('unknown', [False, True])
def test_noise_free_data_give_the_truth(unknown: bool) -> None:
    # odometry without noise, detections to 1e-9 (the simulator's least noise)
    w = simulate(SimConfig(landmarks=30, duration=20, seed=5, unknown_ids=unknown,
                           range_std=1e-9, bearing_std=1e-9, v_std=0.0, omega_std=0.0,
                           sensor_x=0.2, sensor_yaw=0.1))
    params = {**w.params(), 'range_std': 0.05, 'bearing_std': 0.01, 'v_std': 0.05,
              'omega_std': 0.02, 'init_pos_std': 0.0, 'init_yaw_std': 0.0, **OC}
    data = w.to_input_bag()
    ref = run_reference(data, params)
    assert data.truth is not None and data.truth_map is not None
    np.testing.assert_allclose(ref.estimates.poses.poses[-1], data.truth.poses[-1],
                               atol=1e-8)
    rep = evaluate(ref.estimates, data.truth, data.truth_map, by_id=not unknown).report
    assert rep['map']['landmark_rmse_m'] < 1e-8
    assert ref.updates > 100
    # the ATE is the evaluation's floor (truth interpolated between its samples): the
    # textbook filter's, to rounding
    plain = run_reference(data, {**params, 'observability_constrained': False})
    ate = evaluate(plain.estimates, data.truth, data.truth_map,
                   by_id=not unknown).report['pose']['ate_rmse_m']
    assert rep['pose']['ate_rmse_m'] == pytest.approx(ate, abs=1e-9)


@settings(max_examples=5, deadline=None)
@given(seed=st.integers(0, 10_000), landmarks=st.integers(15, 40),
       unknown=st.booleans())
@example(seed=1663, landmarks=25, unknown=False)
def test_the_nees_of_random_small_worlds_is_sane(seed: int, landmarks: int,
                                                 unknown: bool) -> None:
    w = simulate(SimConfig(landmarks=landmarks, duration=20, seed=seed, unknown_ids=unknown))
    data = w.to_input_bag()
    assert data.truth is not None
    run = run_reference(data, {**w.params(), **OC})
    pose = evaluate(run.estimates, data.truth, data.truth_map, by_id=not unknown).report['pose']
    # some 20 s worlds leave every linearisation overconfident (seed 1663: share 0.29 with
    # OC, 0.37 textbook, 0.28 FEJ): the bound says "not broken", the tables say how good
    assert pose['nees_share_in_95'] >= 0.25, pose
    assert pose['nees_mean'] < 10.0, pose
    assert pose['ate_rmse_m'] < 0.5, pose


@pytest.mark.parametrize('mapping', ['global', 'local'])
def test_a_core_resumed_from_its_snapshot_keeps_the_linearisation(mapping: str) -> None:
    # the anchors and the last predicted pose are in the snapshot: a core resumed from it
    # mid-run sends what the undisturbed one sends, to the bit
    w = simulate(SimConfig(landmarks=30, duration=20, seed=6, unknown_ids=True))
    data = w.to_input_bag()
    params = {**w.params(), **OC, 'mapping': mapping, 'local_map_landmarks': 8,
              'precision': 'float64'}
    cfg = Values(params)
    events = input_events(data)

    def feed(core: SoftCore, acc: Accelerator, todo: list[tuple[int, int, int]]) -> None:
        for stamp, kind, k in todo:
            feed_input(core, data, kind, k, stamp)
            while (req := core.next_request()) is not None:
                core.on_reply(acc.handle(req))

    clean_core = SoftCore(softcore_config(cfg))
    clean_acc = Accelerator(accelerator_config(cfg), *initial_pose(cfg))
    feed(clean_core, clean_acc, events)
    core = SoftCore(softcore_config(cfg))
    acc = Accelerator(accelerator_config(cfg), *initial_pose(cfg))
    half = len(events) // 2
    feed(core, acc, events[:half])
    assert len(core.table) > 0
    resumed = SoftCore.from_snapshot(core.snapshot(), softcore_config(cfg))
    np.testing.assert_array_equal(resumed.table.first, core.table.first)
    np.testing.assert_array_equal(resumed._lin, core._lin)
    feed(resumed, acc, events[half:])
    np.testing.assert_array_equal(acc.mean(), clean_acc.mean())
    np.testing.assert_array_equal(acc.covariance(), clean_acc.covariance())
