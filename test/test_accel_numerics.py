"""Float32 numerics of the emulated accelerator: the divider and covariance symmetry."""
from __future__ import annotations

import numpy as np
import pytest

from ekf_fpga_slam.accelerator import backend
from ekf_fpga_slam.accelerator.config import AcceleratorConfig
from ekf_fpga_slam.accelerator.machine import Accelerator
from ekf_fpga_slam.errors import NumericalError
from ekf_fpga_slam.models import innovation, inverse_measurement, measurement_model, motion_model
from ekf_fpga_slam.protocol import Augment, Predict, Update


def test_divider_reads_the_upper_triangle_and_returns_a_symmetric_inverse():
    S = np.array([[2.0, 0.5], [0.5000001, 1.0]], dtype=np.float32)
    inv = backend.invert(S, np.dtype(np.float32))
    assert inv[0, 1] == inv[1, 0]
    sym = np.array([[2.0, 0.5], [0.5, 1.0]])
    np.testing.assert_allclose(inv, np.linalg.inv(sym), rtol=1e-6)
    with pytest.raises(NumericalError, match='S must be positive definite'):
        backend.invert(np.array([[1.0, 2.0], [2.0, 1.0]]), np.dtype(np.float32))


def _run(steps: int, seed: int = 4) -> float:
    """Drive a 20-landmark loop; return the largest relative asymmetry of Σ seen."""
    rng = np.random.default_rng(seed)
    lms = rng.uniform(-6.0, 6.0, size=(20, 2))
    R = np.diag([0.1**2, 0.01**2])
    acc = Accelerator(AcceleratorConfig(capacity=20), np.array([0.0, -4.0, 0.0]),
                      np.eye(3) * 1e-6)
    truth = np.array([0.0, -4.0, 0.0])
    index: dict[int, int] = {}
    worst = 0.0
    for k in range(steps):
        truth = motion_model(truth, 1.0, 0.25, 0.1).mu_v
        mu_v = acc.pose()[0]
        m = motion_model(mu_v, 1.0 + rng.normal(0, 0.05), 0.25 + rng.normal(0, 0.02), 0.1,
                         0.05, 0.02)
        acc.apply(Predict(m.mu_v, m.F, m.Q))
        for j in range(len(lms)):
            zt = measurement_model(truth, lms[j]).z
            if zt[0] > 5.0 or abs(zt[1]) > 1.2:
                continue
            z = zt + rng.normal(0, [0.1, 0.01])
            mu = acc.mean()
            if j not in index:
                inv = inverse_measurement(mu[:3], z)
                index[j] = acc.apply(Augment(j, inv.landmark, inv.Gv, inv.Gz, R)).new_index
                continue
            i = index[j]
            mm = measurement_model(mu[:3], mu[3 + 2 * i:5 + 2 * i])
            acc.apply(Update(i, innovation(z, mm.z), mm.Hv, mm.Hf, R))
        if k % 50 == 49:
            S = acc.covariance()
            worst = max(worst, float(np.abs(S - S.T).max() / np.abs(S).max()))
    return worst


STEPS = 2000


@pytest.fixture(scope='module')
def symmetric_divider_asymmetry() -> float:
    return _run(STEPS)


def test_float32_covariance_asymmetry_stays_at_rounding_level(symmetric_divider_asymmetry):
    assert symmetric_divider_asymmetry < 3e-5


def test_an_asymmetric_divider_lets_asymmetry_grow(monkeypatch: pytest.MonkeyPatch,
                                                   symmetric_divider_asymmetry):
    """The instability the symmetric divider prevents: E ← E + K H E Hᵀ Kᵀ per update."""
    def full(S: np.ndarray, dtype: np.dtype) -> np.ndarray:  # reads S10 as well as S01
        S = np.asarray(S, dtype=dtype)
        a, b, c, d = S[0, 0], S[0, 1], S[1, 0], S[1, 1]
        det = a * d - b * c
        return np.array([[d / det, -b / det], [-c / det, a / det]], dtype=dtype)

    import ekf_fpga_slam.accelerator.machine as machine
    monkeypatch.setattr(backend, 'invert', full)
    monkeypatch.setattr(machine, 'invert', full)
    assert _run(STEPS) > 5 * symmetric_divider_asymmetry
