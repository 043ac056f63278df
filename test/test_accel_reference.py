"""Every accelerator backend against ReferenceEkf (float64) on the same operations."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ekf_fpga_slam.accelerator.config import AcceleratorConfig
from ekf_fpga_slam.accelerator.machine import Accelerator
from ekf_fpga_slam.models import (
    inverse_measurement,
    measurement_model,
    motion_model,
    wrap_angles,
)
from ekf_fpga_slam.protocol import Augment, Delete, Predict, Update
from ekf_fpga_slam.reference import ReferenceEkf

#: (backend, precision, schedule, accumulator, registers) → relative tolerance
IMPLEMENTATIONS = {
    ('emulate', 'float32', 'paper', 'word', 'word'): 2e-4,
    ('emulate', 'float32', 'reuse', 'word', 'word'): 2e-4,
    ('emulate', 'float32', 'paper', 'float64', 'word'): 2e-4,
    ('emulate', 'float32', 'paper', 'word', 'float64'): 2e-4,
    ('emulate', 'float32', 'paper', 'float64', 'float64'): 2e-4,
    ('emulate', 'float32', 'reuse', 'float64', 'float64'): 2e-4,
    ('emulate', 'float64', 'paper', 'word', 'word'): 1e-9,
    ('reference', 'float64', 'paper', 'word', 'word'): 1e-9,
}
IDS = ['-'.join(k) for k in IMPLEMENTATIONS]
#: the 1000-step run: every float32 PE arithmetic and float64 matmul
LONG = [k for k in IMPLEMENTATIONS if k[:2] != ('emulate', 'float64')]


def _config(impl: tuple[str, ...], capacity: int) -> AcceleratorConfig:
    backend, precision, schedule, accumulator, registers = impl
    return AcceleratorConfig(backend=backend, precision=precision, schedule=schedule,
                             accumulator=accumulator, registers=registers, capacity=capacity)


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-300))


def _compare(acc: Accelerator, ref: ReferenceEkf, tol: float) -> tuple[float, float]:
    C = acc.covariance()
    mu = acc.mean()
    d = mu - ref.mu
    d[2] = wrap_angles(np.array([d[2]]))[0]
    e_mu = float(np.abs(d).max() / max(np.abs(ref.mu).max(), 1.0))
    e_S = _rel(C, ref.Sigma)
    assert e_S < tol and e_mu < tol, (e_S, e_mu)
    assert _rel(C, C.T) < tol
    assert np.linalg.eigvalsh(0.5 * (C + C.T)).min() > 0
    return e_S, e_mu


def _run(acc: Accelerator, ref: ReferenceEkf, rng: np.random.Generator, lms: np.ndarray,
         steps: int, tol: float, check_every: int) -> tuple[float, float]:
    R = np.diag([0.05 ** 2, 0.01 ** 2])
    truth = ref.mu_v
    worst = (0.0, 0.0)
    for t in range(steps):
        v, w = 0.4 + 0.1 * np.sin(t / 17), 0.3 + 0.05 * np.cos(t / 23)
        truth = motion_model(truth, v, w, 0.1).mu_v
        m = motion_model(ref.mu[:3], v + rng.normal(0, 0.02), w + rng.normal(0, 0.01), 0.1,
                         0.02, 0.01)
        op = Predict(m.mu_v, m.F, m.Q)
        ref.apply(op)
        acc.apply(op)
        for li in range(len(lms)):
            ztrue = measurement_model(truth, lms[li]).z
            if ztrue[0] > 4.0 or abs(ztrue[1]) > 1.2:
                continue
            z = ztrue + rng.normal(0, [0.05, 0.01])
            if li not in ref.ids:
                inv = inverse_measurement(ref.mu[:3], z)
                op2 = Augment(li, inv.landmark, inv.Gv, inv.Gz, R)
            else:
                i = ref.ids.index(li)
                mm = measurement_model(ref.mu[:3], ref.landmark(i))
                nu = z - mm.z
                nu[1] = wrap_angles(np.array([nu[1]]))[0]
                op2 = Update(i, nu, mm.Hv, mm.Hf, R)
            ref.apply(op2)
            acc.apply(op2)
        if t % check_every == check_every - 1:
            e = _compare(acc, ref, tol)
            worst = (max(worst[0], e[0]), max(worst[1], e[1]))
    return worst


@pytest.mark.parametrize('impl', LONG, ids=['-'.join(k) for k in LONG])
def test_thousand_step_synthetic_run(impl):
    e_S, e_mu = _thousand_steps(impl)
    print(f'{impl}: max relative error Sigma {e_S:.2e}, mu {e_mu:.2e}')


def _thousand_steps(impl: tuple[str, ...]) -> tuple[float, float]:
    rng = np.random.default_rng(3)
    lms = rng.uniform(-3, 3, (12, 2)) + np.array([0.0, 1.3])   # around the driven loop
    mu0, S0 = np.zeros(3), np.diag([1e-4, 1e-4, 1e-5])
    acc = Accelerator(_config(impl, 12), mu0, S0, accel_epoch=0)
    ref = ReferenceEkf(mu0, S0)
    e_S, e_mu = _run(acc, ref, rng, lms, 1000, IMPLEMENTATIONS[impl], 100)
    assert acc.n_features == len(ref.ids) >= 6
    assert list(acc.ids[:acc.n_features]) == ref.ids
    return e_S, e_mu


@pytest.mark.parametrize('impl', list(IMPLEMENTATIONS), ids=IDS)
@settings(max_examples=15, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2 ** 31), n=st.integers(1, 9), steps=st.integers(1, 12),
       spread=st.floats(1.0, 20.0), sigma=st.floats(1e-4, 1e-1))
def test_random_sequences(impl, seed, n, steps, spread, sigma):
    rng = np.random.default_rng(seed)
    mu0 = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-3, 3)])
    S0 = np.diag([sigma, sigma, sigma / 10])
    acc = Accelerator(_config(impl, n), mu0, S0, accel_epoch=0)
    ref = ReferenceEkf(mu0, S0)
    R = np.diag([sigma, sigma / 10])
    for _ in range(n):
        ang = rng.uniform(-np.pi, np.pi)
        z = np.array([rng.uniform(0.5, spread), ang])
        inv = inverse_measurement(ref.mu[:3], z)
        op = Augment(-1, inv.landmark, inv.Gv, inv.Gz, R)
        ref.apply(op)
        acc.apply(op)
    for _ in range(steps):
        m = motion_model(ref.mu[:3], rng.uniform(0, 1), rng.uniform(-1, 1), 0.1, 0.05, 0.05)
        op = Predict(m.mu_v, m.F, m.Q)
        ref.apply(op)
        acc.apply(op)
        i = int(rng.integers(ref.n_features))
        mm = measurement_model(ref.mu[:3], ref.landmark(i))
        up = Update(i, rng.normal(0, np.sqrt(np.diag(R))), mm.Hv, mm.Hf, R)
        ref.apply(up)
        acc.apply(up)
    if ref.n_features > 1:
        d = Delete(int(rng.integers(ref.n_features)))
        ref.apply(d)
        acc.apply(d)
    _compare(acc, ref, 50 * IMPLEMENTATIONS[impl])


def test_wide_arithmetic_is_closer_to_float64_than_the_paper_pes():
    """On the 1000-step run, float32 banks with float64 accumulators and registers stay
    closer to ReferenceEkf than the paper's float32 PEs (Σ and μ), and float64
    accumulators alone bring Σ closer too."""
    word = _thousand_steps(('emulate', 'float32', 'paper', 'word', 'word'))
    acc = _thousand_steps(('emulate', 'float32', 'paper', 'float64', 'word'))
    both = _thousand_steps(('emulate', 'float32', 'paper', 'float64', 'float64'))
    print(f'word {word}, accumulator {acc}, both {both}')
    assert both[0] < word[0] and both[1] < word[1]
    assert acc[0] < word[0]
