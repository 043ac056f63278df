"""The soft-core's models: Jacobians against central differences, limits, errors."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ekf_fpga_slam.errors import ModelError
from ekf_fpga_slam.models import (
    SensorPose,
    _sinc_terms,
    angle_diff,
    innovation,
    inverse_measurement,
    measurement_model,
    motion_model,
    wrap_angle,
)

coord = st.floats(-20.0, 20.0)
heading = st.floats(-math.pi, math.pi)
small = st.floats(-0.5, 0.5)


def numeric_jacobian(f, x: np.ndarray, eps: float = 1e-6,
                     wrap_rows: tuple[int, ...] = ()) -> np.ndarray:
    cols = []
    for k in range(x.size):
        d = np.zeros_like(x)
        d[k] = eps
        diff = f(x + d) - f(x - d)
        for r in wrap_rows:
            diff[r] = wrap_angle(diff[r])
        cols.append(diff / (2 * eps))
    return np.stack(cols, axis=1)


@settings(max_examples=200, deadline=None)
@given(coord, coord, heading, st.floats(-2.0, 2.0), st.floats(-2.0, 2.0), st.floats(0.0, 1.0))
def test_motion_jacobians_match_central_differences(x, y, th, v, w, dt):
    mu = np.array([x, y, th])
    m = motion_model(mu, v, w, dt)
    Fn = numeric_jacobian(lambda s: motion_model(s, v, w, dt).mu_v, mu, wrap_rows=(2,))
    Gn = numeric_jacobian(lambda u: motion_model(mu, u[0], u[1], dt).mu_v,
                          np.array([v, w]), wrap_rows=(2,))
    np.testing.assert_allclose(m.F, Fn, atol=1e-6)
    np.testing.assert_allclose(m.G, Gn, atol=1e-6)


@settings(max_examples=100, deadline=None)
@given(heading, st.floats(-2.0, 2.0), st.floats(0.01, 1.0), st.floats(-1e-5, 1e-5))
def test_motion_is_continuous_as_omega_goes_to_zero(th, v, dt, w):
    mu = np.array([1.0, -2.0, th])
    straight = np.array([1.0 + v * dt * math.cos(th), -2.0 + v * dt * math.sin(th)])
    m = motion_model(mu, v, w, dt)
    np.testing.assert_allclose(m.mu_v[:2], straight, atol=1e-5 * abs(v) * dt * dt + 1e-12)


@pytest.mark.parametrize('phi', [1e-5, -5e-5, 0.99e-4])
def test_series_branch_matches_closed_form(phi):
    s, c = math.sin(phi), math.cos(phi)
    closed = (s / phi, (1 - c) / phi, (phi * c - s) / phi**2, (phi * s - (1 - c)) / phi**2)
    np.testing.assert_allclose(_sinc_terms(phi), closed, rtol=1e-6, atol=1e-9)


def test_motion_arc_matches_closed_form():
    m = motion_model(np.array([0.0, 0.0, 0.0]), 1.0, math.pi / 2, 1.0)
    r = 1.0 / (math.pi / 2)
    np.testing.assert_allclose(m.mu_v, [r, r, math.pi / 2], atol=1e-12)


def test_motion_zero_dt_is_identity_without_noise():
    mu = np.array([1.0, 2.0, 3.0])
    m = motion_model(mu, 1.5, 0.7, 0.0, v_std=0.1, omega_std=0.1)
    np.testing.assert_array_equal(m.mu_v, [1.0, 2.0, wrap_angle(3.0)])
    np.testing.assert_array_equal(m.F, np.eye(3))
    np.testing.assert_array_equal(m.Q, np.zeros((3, 3)))


def test_motion_noise_is_g_m_gt():
    m = motion_model(np.zeros(3), 1.0, 0.3, 0.2, v_std=0.1, omega_std=0.05)
    np.testing.assert_allclose(m.Q, m.G @ np.diag([0.01, 0.0025]) @ m.G.T)
    assert np.all(np.linalg.eigvalsh(m.Q) >= -1e-15)


@pytest.mark.parametrize(('kwargs', 'match'), [
    ({'dt': -0.1}, r'dt must be >= 0, not -0\.1'),
    ({'dt': float('nan')}, r'v, omega and dt must be finite, not nan'),
    ({'dt': 0.1, 'v_std': -1.0}, r'v_std and omega_std must be >= 0'),
])
def test_motion_rejects_bad_input(kwargs, match):
    with pytest.raises(ModelError, match=match):
        motion_model(np.zeros(3), 1.0, 0.0, **kwargs)


sensors = st.builds(SensorPose, st.floats(-0.5, 0.5), st.floats(-0.5, 0.5), heading)


@settings(max_examples=200, deadline=None)
@given(coord, coord, heading, coord, coord, sensors)
def test_measurement_jacobians_match_central_differences(x, y, th, lx, ly, sensor):
    mu = np.array([x, y, th])
    lm = np.array([lx, ly])
    xs = x + math.cos(th) * sensor.x - math.sin(th) * sensor.y
    ys = y + math.sin(th) * sensor.x + math.cos(th) * sensor.y
    if math.hypot(lx - xs, ly - ys) < 0.5:
        return
    m = measurement_model(mu, lm, sensor)
    Hv = numeric_jacobian(lambda s: measurement_model(s, lm, sensor).z, mu, wrap_rows=(1,))
    Hf = numeric_jacobian(lambda f: measurement_model(mu, f, sensor).z, lm, wrap_rows=(1,))
    np.testing.assert_allclose(m.Hv, Hv, atol=1e-5)
    np.testing.assert_allclose(m.Hf, Hf, atol=1e-5)


@settings(max_examples=200, deadline=None)
@given(coord, coord, heading, st.floats(0.3, 30.0), heading, sensors)
def test_inverse_measurement_inverts_and_its_jacobians_match(x, y, th, r, b, sensor):
    mu = np.array([x, y, th])
    z = np.array([r, b])
    inv = inverse_measurement(mu, z, sensor)
    back = measurement_model(mu, inv.landmark, sensor).z
    np.testing.assert_allclose(innovation(back, z), [0.0, 0.0], atol=1e-9)
    Gv = numeric_jacobian(lambda s: inverse_measurement(s, z, sensor).landmark, mu)
    Gz = numeric_jacobian(lambda q: inverse_measurement(mu, q, sensor).landmark, z)
    np.testing.assert_allclose(inv.Gv, Gv, atol=1e-5)
    np.testing.assert_allclose(inv.Gz, Gz, atol=1e-5)


def test_measurement_matches_dataset_convention():
    # bearing = atan2(l_y − y, l_x − x) − θ, counter-clockwise positive
    m = measurement_model(np.array([1.0, 1.0, math.pi / 2]), np.array([0.0, 1.0]))
    np.testing.assert_allclose(m.z, [1.0, math.pi / 2])


def test_measurement_rejects_landmark_at_sensor():
    with pytest.raises(ModelError, match='landmark must not coincide with the sensor'):
        measurement_model(np.zeros(3), np.zeros(2))


def test_inverse_rejects_negative_range():
    with pytest.raises(ModelError, match=r'range must be >= 0, not -1\.0'):
        inverse_measurement(np.zeros(3), np.array([-1.0, 0.0]))


@given(st.floats(-100, 100), st.floats(-100, 100))
def test_angle_diff_is_wrap_safe(a, b):
    d = angle_diff(a, b)
    assert -math.pi <= d < math.pi
    assert math.isclose(math.cos(d), math.cos(a - b), abs_tol=1e-9)
    assert math.isclose(math.sin(d), math.sin(a - b), abs_tol=1e-9)


def test_innovation_across_the_branch_cut():
    nu = innovation(np.array([5.0, math.pi - 0.01]), np.array([5.0, -math.pi + 0.01]))
    np.testing.assert_allclose(nu, [0.0, -0.02], atol=1e-12)
