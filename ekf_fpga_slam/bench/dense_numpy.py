"""``dense_numpy``: the textbook dense float64 EKF, for comparison with the backends.

``P = F P Fᵀ + Q``, ``P = (I − KH) P`` with full m × m matrices.
"""
from __future__ import annotations

import time

import numpy as np

from ekf_fpga_slam.bench.common import R_MEAS, REPEATS, state_dim


def dense_numpy_iteration(n: int, repeats: int = REPEATS, seed: int = 0) -> float:
    """Median time of one iteration of the plain dense float64 EKF most Python code uses.

    Prediction P = Fx P Fxᵀ + Qx with the full m × m Jacobian, update with a dense H,
    K = P Hᵀ S⁻¹ and P = (I − K H) P.

    :param n: landmarks
    :param repeats: timed iterations
    :param seed: random seed
    :return: seconds
    """
    rng = np.random.default_rng(seed)
    m = state_dim(n)
    A = rng.normal(0.0, 0.01, (m, m))
    P = A @ A.T + np.eye(m) * 0.1
    mu = rng.normal(0.0, 10.0, m)

    def one() -> float:
        nonlocal P, mu
        t0 = time.perf_counter()
        Fx = np.eye(m)
        Fx[0, 2], Fx[1, 2] = 0.01, -0.01
        Qx = np.zeros((m, m))
        Qx[:3, :3] = np.eye(3) * 1e-4
        P = Fx @ P @ Fx.T + Qx
        i = int(rng.integers(n))
        H = np.zeros((2, m))
        H[:, :3] = [[-0.7, -0.7, 0.0], [0.1, -0.1, -1.0]]
        H[:, 3 + 2 * i:5 + 2 * i] = [[0.7, 0.7], [-0.1, 0.1]]
        S = H @ P @ H.T + R_MEAS
        K = P @ H.T @ np.linalg.inv(S)
        mu = mu + K @ rng.normal(0.0, 0.01, 2)
        P = (np.eye(m) - K @ H) @ P
        return time.perf_counter() - t0

    one()
    return float(np.median([one() for _ in range(repeats)]))
