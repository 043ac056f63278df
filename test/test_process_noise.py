"""Process noise as integrated densities: one odometry sample's noise enters once.

However frames split an odometry interval, the filter's Σ_vv must be the same: Q(dt) is the
integral of white densities on (v, ω) along the arc, so F₂F₁ = F and
Q(0, T) = F₂ Q(0, t) F₂ᵀ + Q(t, T).
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import quad_vec

from ekf_fpga_slam.accelerator.config import AcceleratorConfig
from ekf_fpga_slam.accelerator.machine import Accelerator
from ekf_fpga_slam.bags.streams import DetectionFrame, InputBag, OdomSeries
from ekf_fpga_slam.errors import ModelError
from ekf_fpga_slam.evaluation.offline import run_reference
from ekf_fpga_slam.models import (
    OdometryNoise,
    OdometryPeriod,
    motion_model,
    odometry_periods,
    process_noise,
)
from ekf_fpga_slam.softcore.config import SoftCoreConfig
from ekf_fpga_slam.softcore.core import SoftCore

NOISE = OdometryNoise(v_std=0.1, omega_std=0.05, v_density=0.02, omega_density=0.01,
                      v_density_per_v=0.05, omega_density_per_omega=0.04)


def _direct(theta: float, v: float, w: float, dt: float, qv: float, qw: float) -> np.ndarray:
    """The defining integral by adaptive quadrature, positions in closed form."""
    def pos(t: float) -> np.ndarray:
        # sin φ/φ and (1 − cos φ)/φ = 2 sin²(φ/2)/φ without cancellation at small φ = ω t
        phi = w * t
        s1 = float(np.sinc(phi / math.pi))
        c1 = 0.5 * phi * float(np.sinc(phi / (2.0 * math.pi))) ** 2
        return v * t * np.array([math.cos(theta) * s1 - math.sin(theta) * c1,
                                 math.sin(theta) * s1 + math.cos(theta) * c1])
    end = pos(dt)

    def f(t: float) -> np.ndarray:
        th, p = theta + w * t, pos(t)
        a = np.array([math.cos(th), math.sin(th), 0.0])
        b = np.array([-(end[1] - p[1]), end[0] - p[0], 1.0])
        return qv * np.outer(a, a) + qw * np.outer(b, b)
    return np.asarray(quad_vec(f, 0.0, dt, epsabs=1e-16, epsrel=1e-13)[0])


@settings(max_examples=30, deadline=None)
@given(st.floats(-3.0, 3.0), st.floats(-2.0, 2.0), st.floats(-4.0, 4.0), st.floats(0.0, 2.0))
def test_quadrature_is_the_integral(theta: float, v: float, w: float, dt: float) -> None:
    Q = process_noise(theta, v, w, dt, 0.01, 0.004)
    np.testing.assert_allclose(Q, _direct(theta, v, w, dt, 0.01, 0.004), rtol=1e-10,
                               atol=1e-14)
    assert np.all(np.linalg.eigvalsh(Q) >= -1e-15)


@settings(max_examples=60, deadline=None)
@given(st.floats(-3.0, 3.0), st.floats(-2.0, 2.0), st.floats(-3.0, 3.0),
       st.floats(1e-3, 1.0), st.lists(st.floats(0.0, 1.0), min_size=1, max_size=5))
def test_splitting_an_interval_keeps_its_noise(theta: float, v: float, w: float, T: float,
                                               cuts: list[float]) -> None:
    mu = np.array([0.5, -1.0, theta])
    one = NOISE.motion(mu, v, w, T, 0.02)
    x, F, P = mu, np.eye(3), np.zeros((3, 3))
    t = 0.0
    for c in [*sorted(cuts), 1.0]:
        part = NOISE.motion(x, v, w, c * T - t, 0.02)
        x, F, P = part.mu_v, part.F @ F, part.F @ P @ part.F.T + part.Q
        t = c * T
    np.testing.assert_allclose(x[:2], one.mu_v[:2], atol=1e-12)
    np.testing.assert_allclose(F, one.F, atol=1e-12)
    np.testing.assert_allclose(P, one.Q, rtol=1e-9, atol=1e-15)


@pytest.mark.parametrize('w', [1e-14, 1e-9, 1e-6, 1e-4, 1e-3])
def test_smooth_as_omega_goes_to_zero(w: float) -> None:
    straight = process_noise(0.4, 1.5, 0.0, 0.7, 0.01, 0.004)
    np.testing.assert_allclose(process_noise(0.4, 1.5, w, 0.7, 0.01, 0.004), straight,
                               rtol=2e-3 * w / 1e-3 + 1e-12, atol=1e-15)


def test_densities_and_one_sample() -> None:
    qv, qw = NOISE.densities(2.0, -1.0, 0.02)
    assert qv == pytest.approx(0.1 ** 2 * 0.02 + 0.02 ** 2 + (0.05 * 2.0) ** 2)
    assert qw == pytest.approx(0.05 ** 2 * 0.02 + 0.01 ** 2 + 0.04 ** 2)
    # one sample held over one period: Σ_θθ = ω_std² T², the distance's variance v_std² T²
    m = OdometryNoise(0.1, 0.05).motion(np.zeros(3), 0.0, 0.0, 0.02, 0.02)
    assert m.Q[2, 2] == pytest.approx(0.05 ** 2 * 0.02 ** 2)
    assert m.Q[0, 0] == pytest.approx(0.1 ** 2 * 0.02 ** 2)
    np.testing.assert_array_equal(m.mu_v, motion_model(np.zeros(3), 0.0, 0.0, 0.02).mu_v)
    assert np.all(OdometryNoise(0.1, 0.05).motion(np.zeros(3), 1.0, 1.0, 0.0, 0.02).Q == 0.0)


def test_bad_values_are_refused() -> None:
    with pytest.raises(ModelError, match=r'dt must be >= 0, not -0\.1'):
        process_noise(0.0, 1.0, 0.0, -0.1, 0.0, 0.0)
    with pytest.raises(ModelError, match=r'q_v and q_omega must be >= 0, not -1\.0, 0\.0'):
        process_noise(0.0, 1.0, 0.0, 0.1, -1.0, 0.0)
    with pytest.raises(ModelError, match=r'must be finite, not nan'):
        process_noise(0.0, float('nan'), 0.0, 0.1, 0.0, 0.0)
    with pytest.raises(ModelError, match=r'period must be finite and >= 0, not -0\.01'):
        NOISE.densities(1.0, 1.0, -0.01)
    with pytest.raises(ModelError, match=r'window must be an integer >= 1, not 0'):
        OdometryPeriod(0)


def test_period_is_a_median_of_positive_intervals() -> None:
    p = OdometryPeriod(window=3)
    assert p.period(0.5) == 0.5
    for t in (0, 10, 10, 20, 20, 50, 60):                  # ms; repeats are not intervals
        p.observe(t * 1_000_000)
    assert p.period(0.5) == pytest.approx(0.010)          # median of 10, 30, 10 ms
    p.reset()
    assert p.period(0.25) == 0.25
    s = np.array([0, 10, 10, 20, 60], dtype=np.int64) * 1_000_000
    np.testing.assert_allclose(odometry_periods(s), [0.010, 0.010, 0.010, 0.010])
    np.testing.assert_allclose(odometry_periods(s[2:]), [0.010, 0.010])


def _odometry(n: int = 60) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(7)
    dt = rng.choice([10, 11, 20, 30], n) * 1_000_000
    stamps = np.cumsum(np.r_[0, dt[:-1]]).astype(np.int64)
    return stamps, rng.uniform(0.1, 1.0, n), rng.uniform(-1.0, 1.0, n)


def _softcore_Sigma(frames: list[int]) -> np.ndarray:
    cfg = SoftCoreConfig(range_std=0.1, bearing_std=0.01, v_std=0.1, omega_std=0.05,
                         v_density=0.01, omega_density_per_omega=0.02)
    core = SoftCore(cfg, epoch=1)
    acc = Accelerator(AcceleratorConfig(capacity=4, precision='float64'),
                      cfg.mu_v0, cfg.Sigma_vv0)
    stamps, v, w = _odometry()
    events = sorted([(int(t), 0, k) for k, t in enumerate(stamps)] +
                    [(t, 1, 0) for t in frames])
    for t, kind, k in events:
        if kind == 0:
            core.on_odom(t, float(v[k]), float(w[k]))
        else:
            core.on_frame(t, np.zeros((0, 3)))
        core.run_with(acc.handle)
    return core.Sigma_vv


def test_empty_frames_leave_the_softcore_covariance_unchanged() -> None:
    stamps, _, _ = _odometry()
    rng = np.random.default_rng(8)
    # (before the first interval ends no period is known: that interval is not split)
    frames = sorted(rng.integers(int(stamps[1]) + 1, int(stamps[-1]), 40).tolist())
    plain, split = _softcore_Sigma([]), _softcore_Sigma(frames)
    np.testing.assert_allclose(split, plain, rtol=1e-10, atol=1e-15)
    assert plain[2, 2] > 1e-6


def test_empty_frames_leave_the_reference_covariance_unchanged() -> None:
    stamps, v, w = _odometry()
    odom = OdomSeries(stamps, v, w)
    rng = np.random.default_rng(9)
    cuts = sorted(rng.integers(int(stamps[1]) + 1, int(stamps[-1]), 40).tolist())
    empty = [DetectionFrame(int(t), np.zeros((0, 2)), np.zeros(0, dtype=np.int64), 'camera')
             for t in cuts]
    params = {'range_std': 0.1, 'bearing_std': 0.01, 'v_std': 0.1, 'omega_std': 0.05}
    a = run_reference(InputBag(odom, [], None, None), params).ekf.Sigma
    b = run_reference(InputBag(odom, empty, None, None), params).ekf.Sigma
    np.testing.assert_allclose(b, a, rtol=1e-10, atol=1e-15)
