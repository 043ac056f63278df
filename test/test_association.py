"""Association primitives: spatial index, vectorised models, gates, NN, JCBB."""
from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ekf_fpga_slam.errors import ConfigError, StateError
from ekf_fpga_slam.models import SensorPose, measurement_model
from ekf_fpga_slam.softcore.association import (
    chi2_gate,
    innovation_covariances,
    jcbb,
    mahalanobis,
    nearest_neighbour,
    predict_measurements,
)
from ekf_fpga_slam.softcore.landmarks import LandmarkTable, TentativeSet
from ekf_fpga_slam.softcore.spatial import GridIndex

R = np.diag([0.05 ** 2, 0.01 ** 2])


# -- spatial index -------------------------------------------------------------------------
@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2 ** 31), st.integers(1, 80), st.floats(0.3, 5.0))
def test_grid_query_equals_brute_force_through_moves_and_deletes(seed, n, cell):
    rng = np.random.default_rng(seed)
    g = GridIndex(cell)
    pts = rng.uniform(-10, 10, (n, 2))
    for p in pts:
        g.append(p)
    pts = list(pts)
    for _ in range(3):
        idx = rng.choice(len(pts), size=min(5, len(pts)), replace=False)
        new = rng.uniform(-10, 10, (idx.size, 2))
        g.move(idx, new)
        for i, p in zip(idx, new, strict=True):
            pts[i] = p
        if len(pts) > 1:
            i = int(rng.integers(len(pts)))
            last = g.swap_remove(i)
            assert last == len(pts) - 1
            pts[i] = pts[last]
            pts.pop()
        c, r = rng.uniform(-10, 10, 2), float(rng.uniform(0, 8))
        arr = np.asarray(pts)
        want = np.flatnonzero(np.hypot(*(arr - c).T) <= r)
        np.testing.assert_array_equal(g.query_disc(c, r), want)
        np.testing.assert_allclose(g.points, arr)
    np.testing.assert_array_equal(g.query_disc(np.zeros(2), math.inf), np.arange(len(pts)))


def test_grid_errors():
    with pytest.raises(ConfigError, match=r'grid cell must be finite and > 0, not 0\.0'):
        GridIndex(0.0)
    g = GridIndex(1.0)
    with pytest.raises(StateError, match='landmark index must be < 0, not 0'):
        g.swap_remove(0)
    g.append(np.zeros(2))
    with pytest.raises(StateError, match='query radius must be >= 0'):
        g.query_disc(np.zeros(2), -1.0)
    with pytest.raises(StateError, match=r'landmark position must be finite of shape \(2,\)'):
        g.append(np.array([np.nan, 0.0]))


def test_landmark_table_id_map_follows_compaction():
    t = LandmarkTable(2.0)
    for k, lid in enumerate([5, -1, 7, -1]):
        assert t.append(np.array([k, 0.0]), lid) == k
    with pytest.raises(StateError, match='landmark id must be new, not 7'):
        t.append(np.zeros(2), 7)
    t.misses[3] = 4
    assert t.swap_remove(0) == 3
    assert t.index_of(5) is None and t.index_of(7) == 2
    assert list(t.ids) == [-1, -1, 7] and t.misses[0] == 4
    np.testing.assert_allclose(t.means[0], [3.0, 0.0])
    t.swap_remove(2)
    assert t.index_of(7) is None and len(t) == 2


def test_tentative_fusion_shrinks_covariance():
    s = TentativeSet()
    s.add(np.array([1.0, 1.0]), np.eye(2) * 0.04, frame=3)
    s.fuse(0, np.array([1.2, 1.0]), np.eye(2) * 0.04)
    np.testing.assert_allclose(s.pos[0], [1.1, 1.0])
    np.testing.assert_allclose(s.cov[0], np.eye(2) * 0.02)
    assert s.hits[0] == 2 and s.first[0] == 3
    d2 = s.distances(np.array([[1.1, 1.3]]), np.eye(2)[None] * 0.01)
    np.testing.assert_allclose(d2, [[0.09 / 0.03]])


# -- vectorised models and gates -------------------------------------------------------------
@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2 ** 31))
def test_predict_measurements_matches_models(seed):
    rng = np.random.default_rng(seed)
    mu_v = rng.uniform([-5, -5, -math.pi], [5, 5, math.pi])
    sensor = SensorPose(*rng.uniform(-0.3, 0.3, 3))
    lm = rng.uniform(-10, 10, (6, 2))
    p = predict_measurements(mu_v, lm, sensor)
    for i in range(6):
        m = measurement_model(mu_v, lm[i], sensor)
        np.testing.assert_allclose(p.z[i], m.z, atol=1e-12)
        np.testing.assert_allclose(p.Hv[i], m.Hv, atol=1e-12)
        np.testing.assert_allclose(p.Hf[i], m.Hf, atol=1e-12)
    assert p.valid.all()


def random_joint(rng, m):
    A = rng.normal(size=(3 + 2 * m, 3 + 2 * m)) * 0.1
    return A @ A.T + 0.01 * np.eye(3 + 2 * m)


def test_innovation_covariance_equals_dense_H_sigma_Ht():
    rng = np.random.default_rng(1)
    m = 4
    P = random_joint(rng, m)
    mu_v = np.array([0.5, -0.2, 0.3])
    lm = rng.uniform(2, 6, (m, 2))
    pred = predict_measurements(mu_v, lm, SensorPose())
    Svf = np.stack([P[:3, 3 + 2 * a:5 + 2 * a] for a in range(m)])
    Sff = np.stack([P[3 + 2 * a:5 + 2 * a, 3 + 2 * a:5 + 2 * a] for a in range(m)])
    S = innovation_covariances(pred, P[:3, :3], Svf, Sff, R)
    for a in range(m):
        H = np.zeros((2, 3 + 2 * m))
        H[:, :3] = pred.Hv[a]
        H[:, 3 + 2 * a:5 + 2 * a] = pred.Hf[a]
        np.testing.assert_allclose(S[a], H @ P @ H.T + R, atol=1e-12)
    with pytest.raises(StateError, match=r'marginal blocks must have shapes \(4, 3, 2\)'):
        innovation_covariances(pred, P[:3, :3], Svf[:2], Sff, R)


def test_mahalanobis_wraps_the_bearing():
    S = np.array([[[0.01, 0.0], [0.0, 0.0004]]])
    z_pred = np.array([[3.0, math.pi - 0.01]])
    nu, d2 = mahalanobis(np.array([[3.0, -math.pi + 0.01]]), z_pred, S)
    np.testing.assert_allclose(nu[0, 0], [0.0, 0.02], atol=1e-12)
    np.testing.assert_allclose(d2, [[1.0]])
    assert chi2_gate(0.99) == pytest.approx(9.2103, abs=1e-4)
    with pytest.raises(ConfigError, match=r'gate confidence must be in \(0, 1\), not 1.5'):
        chi2_gate(1.5)


def test_nearest_neighbour_mutual_exclusion_and_ambiguity():
    d2 = np.array([[1.0, 2.0], [0.5, 8.0], [20.0, 30.0]])
    a = nearest_neighbour(d2, 9.21)
    assert a.assignment.tolist() == [1, 0, -1]
    np.testing.assert_allclose(a.min_d2, [1.0, 0.5, 20.0])
    b = nearest_neighbour(d2, 9.21, usable=np.array([True, False]))
    assert b.assignment.tolist() == [-1, 0, -1]     # landmark 1 is not usable
    np.testing.assert_allclose(b.min_d2, a.min_d2)   # but still counts for min_d2
    # Observation 1 is the clear best of landmark 0 only by 0.5: refused with a margin of 1.
    c = nearest_neighbour(d2, 9.21, ambiguity_margin=1.0)
    assert c.assignment.tolist() == [-1, -1, -1]
    d = nearest_neighbour(np.array([[0.1, 6.0]]), 9.21, ambiguity_margin=math.inf)
    assert d.assignment.tolist() == [-1]
    e = nearest_neighbour(np.array([[0.1, 60.0]]), 9.21, ambiguity_margin=math.inf)
    assert e.assignment.tolist() == [0]
    with pytest.raises(ConfigError, match='ambiguity_margin must be >= 0'):
        nearest_neighbour(d2, 9.21, ambiguity_margin=-1.0)


# -- JCBB ---------------------------------------------------------------------------------
def ring_case(n=5, spacing=0.1, yaw_err=0.1, yaw_std=0.1):
    """Landmarks on an arc; the robot's yaw is off by one spacing: NN shifts every pair."""
    r = 4.0
    ang = spacing * np.arange(n)
    lm = np.stack([r * np.cos(ang), r * np.sin(ang)], 1)
    mu_v = np.zeros(3)
    Svv = np.diag([1e-6, 1e-6, yaw_std ** 2])
    Svf = np.zeros((n, 3, 2))
    Sff = np.tile(np.eye(2) * 1e-6, (n, 1, 1))
    pred = predict_measurements(mu_v, lm, SensorPose())
    S = innovation_covariances(pred, Svv, Svf, Sff, R)
    # The true robot yaw is −yaw_err: every landmark appears yaw_err further left.
    z = np.stack([np.full(n, r), ang + yaw_err], 1)
    nu, d2 = mahalanobis(z, pred.z, S)
    return nu, d2, pred, Svv, Svf, Sff


def test_jcbb_beats_nearest_neighbour_under_a_common_yaw_error():
    nu, d2, pred, Svv, Svf, Sff = ring_case()
    nn = nearest_neighbour(d2, chi2_gate(0.99))
    assert nn.assignment.tolist()[:4] == [1, 2, 3, 4]      # every pair shifted by one
    jc = jcbb(nu, d2, pred, Svv, Svf, Sff, R, 0.99)
    assert jc.assignment.tolist() == [0, 1, 2, 3, 4] and jc.complete
    assert jc.joint_d2 < chi2_gate(0.99, 10)


def dense_joint_d2(pairs, nu, pred, Svv, Svf, Sff):
    """Joint d² with the full joint covariance, Σ_fafb = Σ_fav Σ_vv⁻¹ Σ_vfb for a ≠ b."""
    m = Svf.shape[0]
    P = np.zeros((3 + 2 * m, 3 + 2 * m))
    P[:3, :3] = Svv
    inv = np.linalg.inv(Svv)
    for a in range(m):
        sa = slice(3 + 2 * a, 5 + 2 * a)
        P[:3, sa] = Svf[a]
        P[sa, :3] = Svf[a].T
        for b in range(m):
            sb = slice(3 + 2 * b, 5 + 2 * b)
            P[sa, sb] = Sff[a] if a == b else Svf[a].T @ inv @ Svf[b]
    H = np.zeros((2 * len(pairs), 3 + 2 * m))
    v = np.zeros(2 * len(pairs))
    for q, (j, a) in enumerate(pairs):
        H[2 * q:2 * q + 2, :3] = pred.Hv[a]
        H[2 * q:2 * q + 2, 3 + 2 * a:5 + 2 * a] = pred.Hf[a]
        v[2 * q:2 * q + 2] = nu[j, a]
    S = H @ P @ H.T + np.kron(np.eye(len(pairs)), R)
    return float(v @ np.linalg.solve(S, v))


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2 ** 31))
def test_jcbb_finds_the_largest_jointly_compatible_hypothesis(seed):
    rng = np.random.default_rng(seed)
    m, k = 4, 3
    P = random_joint(rng, m) * 0.5
    Svv = P[:3, :3]
    Svf = np.stack([P[:3, 3 + 2 * a:5 + 2 * a] for a in range(m)])
    Sff = np.stack([P[3 + 2 * a:5 + 2 * a, 3 + 2 * a:5 + 2 * a] for a in range(m)])
    lm = rng.uniform(1.0, 2.5, (m, 2))
    pred = predict_measurements(np.zeros(3), lm, SensorPose())
    S = innovation_covariances(pred, Svv, Svf, Sff, R)
    z = pred.z[rng.choice(m, k, replace=False)] + rng.normal(0, 0.15, (k, 2))
    nu, d2 = mahalanobis(z, pred.z, S)
    res = jcbb(nu, d2, pred, Svv, Svf, Sff, R, 0.99)
    gate = chi2_gate(0.99)
    best = (0, 0.0)
    order = sorted(range(k), key=lambda j: int(np.count_nonzero(d2[j] <= gate)))
    for hyp in itertools.product(range(-1, m), repeat=k):
        used = [a for a in hyp if a >= 0]
        if len(set(used)) != len(used) or any(a >= 0 and d2[j, a] > gate
                                              for j, a in enumerate(hyp)):
            continue
        # JCBB grows a hypothesis observation by observation, the most constrained first,
        # and prunes it as soon as its joint d² leaves the χ² gate of its size: a hypothesis
        # is found when each of its prefixes in that order is jointly compatible (a subset
        # can fail its smaller gate while the whole passes: then JCBB never reaches it).
        pairs = sorted(((j, a) for j, a in enumerate(hyp) if a >= 0),
                       key=lambda p: order.index(p[0]))
        jd = 0.0
        for n in range(1, len(pairs) + 1):
            jd = dense_joint_d2(pairs[:n], nu, pred, Svv, Svf, Sff)
            if jd > chi2_gate(0.99, 2 * n):
                break
        else:
            n = 0
        if n:
            continue
        if len(pairs) > best[0] or (len(pairs) == best[0] and jd < best[1]):
            best = (len(pairs), jd)
    got = [(j, int(a)) for j, a in enumerate(res.assignment) if a >= 0]
    assert len(got) == best[0]
    if got:
        np.testing.assert_allclose(res.joint_d2, dense_joint_d2(got, nu, pred, Svv, Svf, Sff),
                                   rtol=1e-6, atol=1e-9)


def test_jcbb_budget_is_reported():
    nu, d2, pred, Svv, Svf, Sff = ring_case(n=8, yaw_std=0.3)
    res = jcbb(nu, d2, pred, Svv, Svf, Sff, R, 0.99, max_nodes=12)
    assert not res.complete and res.nodes == 13
    with pytest.raises(ConfigError, match='jcbb max_nodes must be >= 1, not 0'):
        jcbb(nu, d2, pred, Svv, Svf, Sff, R, 0.99, max_nodes=0)
