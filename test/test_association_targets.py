"""Issue 7 targets: robot-centric tentative landmarks, sightings kept across confirmation,
the association cost per frame, and MRCLAM with the ids stripped.

The measured figures (several seeds, the 500-landmark world, MRCLAM robots 1-5, the cost at
1000 and 12,000 landmarks) are in docs/results/association.md, with their commands.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ekf_fpga_slam.bench.association import association_benchmark, association_seconds
from ekf_fpga_slam.errors import ConfigError, StateError
from ekf_fpga_slam.models import (
    SensorPose,
    measurement_model,
    motion_model,
    se2_compose,
    se2_inverse,
)
from ekf_fpga_slam.reference import ReferenceAccelerator
from ekf_fpga_slam.softcore.config import SoftCoreConfig
from ekf_fpga_slam.softcore.core import SoftCore
from ekf_fpga_slam.softcore.landmarks import TentativeSet, compose_jacobians, local_motion

SENSOR = SensorPose(0.2, -0.1, 0.05)


def numeric_jacobian(f, x, eps=1e-6):
    x = np.asarray(x, dtype=float)
    cols = []
    for i in range(x.size):
        d = np.zeros_like(x)
        d[i] = eps
        cols.append((f(x + d) - f(x - d)) / (2 * eps))
    return np.stack(cols, axis=-1)


# -- SE(2) helpers and the robot-centric tentative set ---------------------------------------
@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2 ** 31))
def test_se2_helpers_and_their_jacobians(seed):
    rng = np.random.default_rng(seed)
    a = rng.uniform([-3, -3, -math.pi], [3, 3, math.pi])
    b = rng.uniform([-3, -3, -math.pi], [3, 3, math.pi], (4, 3))
    np.testing.assert_allclose(se2_compose(a, se2_inverse(a)), 0.0, atol=1e-12)
    Ja, Jb = compose_jacobians(a, b)
    for k in range(4):
        num = numeric_jacobian(lambda x, bk=b[k]: se2_compose(x, bk), a)
        np.testing.assert_allclose(Ja[k], num, atol=1e-7)
        np.testing.assert_allclose(Jb, numeric_jacobian(lambda x: se2_compose(a, x), b[k]),
                                   atol=1e-7)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2 ** 31))
def test_tentative_set_follows_the_robot(seed):
    """After prediction steps, a tentative point and a sighting's pose are where the exact
    rigid transform puts them, with the covariance of the linearised odometry noise."""
    rng = np.random.default_rng(seed)
    s = TentativeSet()
    p0 = rng.uniform(-5, 5, 2)
    C0 = np.diag(rng.uniform(0.001, 0.01, 2))
    s.add(p0, C0, frame=1, z=np.array([2.0, 0.3]))
    x = np.zeros(3)                      # the robot pose in the frame of the sighting
    cov_p, cov_d = C0.copy(), np.zeros((3, 3))
    for _ in range(int(rng.integers(1, 6))):
        v, w, dt = rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(0.01, 0.3)
        delta, Q = local_motion(v, w, dt, 0.1, 0.05)
        np.testing.assert_allclose(se2_compose(x, delta), motion_model(x, v, w, dt).mu_v,
                                   atol=1e-12)
        p_before, d_before = s.pos[0].copy(), s.sightings(0)[1][0]

        def point_after(arg, p=p_before):
            e = se2_inverse(arg)
            c, sn = math.cos(e[2]), math.sin(e[2])
            return np.array([e[0] + c * p[0] - sn * p[1], e[1] + sn * p[0] + c * p[1]])

        def pose_after(arg, d=d_before):
            return se2_compose(se2_inverse(arg), d)

        Jp, Jd = numeric_jacobian(point_after, delta), numeric_jacobian(pose_after, delta)
        c, sn = math.cos(-delta[2]), math.sin(-delta[2])
        rot = np.array([[c, -sn], [sn, c]])
        rot3 = np.eye(3)
        rot3[:2, :2] = rot
        cov_p = rot @ cov_p @ rot.T + Jp @ Q @ Jp.T
        cov_d = rot3 @ cov_d @ rot3.T + Jd @ Q @ Jd.T
        s.propagate(delta, Q)
        x = se2_compose(x, delta)
    exact_p = se2_compose(se2_inverse(x), np.array([*p0, 0.0]))[:2]
    np.testing.assert_allclose(s.pos[0], exact_p, atol=1e-9)
    np.testing.assert_allclose(s.cov[0], cov_p, atol=1e-9)
    z, d, P = s.sightings(0)
    np.testing.assert_allclose(z, [[2.0, 0.3]])
    np.testing.assert_allclose(se2_compose(x, d[0])[:2], 0.0, atol=1e-9)
    np.testing.assert_allclose(P[0], cov_d, atol=1e-9)


def test_tentative_sightings_follow_removal():
    s = TentativeSet()
    for k in range(3):
        s.add(np.array([k, 0.0]), np.eye(2), frame=k, z=np.array([1.0 + k, 0.0]))
    s.fuse(2, np.array([2.0, 0.1]), np.eye(2), z=np.array([9.0, 0.0]))
    assert s.n_sightings == 4
    s.remove(np.array([True, False, False]))
    assert len(s) == 2 and s.n_sightings == 3
    np.testing.assert_allclose(s.sightings(0)[0], [[2.0, 0.0]])
    np.testing.assert_allclose(s.sightings(1)[0], [[3.0, 0.0], [9.0, 0.0]])
    with pytest.raises(StateError, match='tentative index must be < 2, not 2'):
        s.sightings(2)


# -- confirmed landmarks keep their first sightings ------------------------------------------
def one_landmark_run(mode, hits, *, defer=True):
    """A robot on an arc sees one landmark ``hits`` times; odometry is exact, so the pose of
    every earlier sighting relative to the robot is known and holding the landmark in the
    soft-core until its k-th sighting must end in the EKF that augmenting at once gives."""
    c = SoftCoreConfig(range_std=0.05, bearing_std=0.01, v_std=0.0, omega_std=0.0,
                       sensor=SENSOR, init_pos_std=0.1, init_yaw_std=0.002,
                       tentative_hits=hits, tentative_mode=mode)
    core = SoftCore(c, epoch=1)
    if not defer:  # the ablation: confirmation without the earlier sightings
        core._deferred_updates = lambda *a: iter(())  # type: ignore[method-assign]
    h = ReferenceAccelerator(c.mu_v0, c.Sigma_vv0)
    lm, pose = np.array([3.0, 1.0]), np.zeros(3)
    rng = np.random.default_rng(0)
    core.on_odom(0, 0.5, 0.2)
    for f in range(1, hits + 1):
        pose = motion_model(pose, 0.5, 0.2, 0.4).mu_v
        z = measurement_model(pose, lm, SENSOR).z + rng.normal(0, [0.05, 0.01])
        core.on_frame(int(f * 4e8), [[z[0] * math.cos(z[1]), z[0] * math.sin(z[1]), 0.0]])
        core.run_with(h)
    return core, h.ekf


@pytest.mark.parametrize('hits', [2, 3])
def test_confirmation_in_the_softcore_loses_no_sighting(hits):
    _, prov = one_landmark_run('provisional', hits)
    core, held = one_landmark_run('softcore', hits)
    assert prov.n_features == held.n_features == 1
    assert core.totals.deferred_updates == hits - 1 and core.last_stats.deferred == hits - 1
    assert core.last_stats.updates == hits - 1 and core.totals.deferred_refused == 0
    # The same posterior up to linearisation (augmenting from a different sighting).
    np.testing.assert_allclose(held.mu, prov.mu, atol=2e-4)
    np.testing.assert_allclose(held.Sigma, prov.Sigma, atol=5e-5)
    _, dropped = one_landmark_run('softcore', hits, defer=False)
    assert np.abs(dropped.mu - prov.mu).max() > 5e-3          # what was lost before
    assert np.abs(dropped.Sigma - prov.Sigma).max() > 5e-4


# -- association cost per frame ----------------------------------------------------------------
def test_association_benchmark_runs_and_checks_its_arguments():
    got = association_benchmark((50, 400), frames=3, in_view=10.0)
    assert set(got) == {50, 400}
    assert all(math.isfinite(v) and v > 0.0 for v in got.values())
    assert association_seconds(60, frames=2, use_jcbb=True, in_view=10.0) > 0.0
    with pytest.raises(ConfigError, match='n_landmarks must be an integer >= 1, not 0'):
        association_seconds(0)
    with pytest.raises(ConfigError, match='frames must be an integer >= 1, not 0'):
        association_seconds(10, frames=0)
    with pytest.raises(ConfigError, match=r'in_view must be finite and > 0, not -1\.0'):
        association_seconds(10, in_view=-1.0)


# -- MRCLAM Dataset 6 with the ids stripped ----------------------------------------------------
@pytest.mark.dataset
def test_mrclam_first_two_minutes_with_ids_stripped(mrclam6: Path, tmp_path: Path):
    """Robot 1's first 120 s: with the ids stripped every mapped landmark is a real one and the
    pose is within 25 % of the known-id run. (Over the whole runs the target is not met:
    docs/results/association.md, MRCLAM.)"""
    from ekf_fpga_slam.bags.mrclam import convert
    from ekf_fpga_slam.bags.storage import params_path, read_params
    from ekf_fpga_slam.bags.streams import read_input_bag
    from ekf_fpga_slam.evaluation.evaluate import evaluate
    from ekf_fpga_slam.evaluation.pipeline import run_pipeline

    ate, maps = {}, {}
    for strip in (False, True):
        bag = tmp_path / f'robot1_{strip}'
        convert(mrclam6, 1, bag, strip_ids=strip, duration=120.0)
        data = read_input_bag(bag)
        assert data.truth is not None
        run = run_pipeline(data, read_params(params_path(bag)))
        rep = evaluate(run.estimates, data.truth, data.truth_map, by_id=not strip).report
        ate[strip], maps[strip] = rep['pose']['ate_rmse_m'], rep['map']
    assert maps[True]['landmarks_matched'] == maps[True]['landmarks_estimated'] >= 2, maps
    assert ate[True] <= 1.25 * ate[False], ate
