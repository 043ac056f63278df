r"""The soak world in process, for the figures of docs/results/soak.md (a study script).

Usage (the soak bag is made first with the soak test's ``sim`` arguments)::

    .venv/bin/ekf-fpga-slam sim --out /tmp/soak --landmarks 1000 --duration 1200 --seed 8 \
        --rate-hz 5 --odom-hz 20 --in-view 20 --speed 2
    .venv/bin/python tools/soak_study.py /tmp/soak BACKEND PRECISION Q [PER_UPDATE]

BACKEND 'emulate' or 'host', PRECISION 'float32' or 'float64', Q the soft-core's
``landmark_noise_density`` [m²/s]; PER_UPDATE (optional, m²) instead adds that much to every
landmark variance after each update, written straight into the store (the variant the
table of docs/results/soak.md compares with). Prints the mean pose NEES and the whole Σ's smallest
eigenvalue every 100 s of bag time, then the health counters.
"""
from __future__ import annotations

import math
import sys
import time

import numpy as np
from scipy.stats import chi2

from ekf_fpga_slam.accelerator.host import HostBackend
from ekf_fpga_slam.evaluation.pipeline import input_events
from ekf_fpga_slam.evaluation.soak import build, feed
from ekf_fpga_slam.protocol import Reply, Request, Update


def main(bag: str, backend: str, precision: str, q: float, per_update: float) -> None:
    """Run the soak world and print its NEES, λ_min(Σ) and health (see the module docstring).

    :param bag: the soak bag
    :param backend: 'emulate' or 'host'
    :param precision: 'float32' or 'float64'
    :param q: landmark_noise_density [m²/s]
    :param per_update: variance added to every landmark after each update [m²] (0: none)
    """
    data, core, accel = build(bag, backend, precision, q)
    assert data.truth is not None

    def sigma() -> np.ndarray:
        if isinstance(accel.backend, HostBackend):
            return accel.backend.to_dense()
        return np.asarray(accel.store.sigma_view(), dtype=np.float64)

    def handle(req: Request) -> Reply:
        rep = accel.handle(req)
        if per_update > 0 and isinstance(req.op, Update) and backend == 'emulate':
            d = np.arange(3, accel.store.dim)
            S = accel.store.Sigma
            S[d, d] += S.dtype.type(per_update)
        return rep

    t0 = int(data.odom.stamps[0])
    truth_t, truth_p = data.truth.stamps, data.truth.poses
    nees: list[float] = []
    wall, next_check = time.time(), 100.0
    for stamp, kind, k in input_events(data):
        feed(core, data, kind, k, stamp, handle)
        if kind == 0:
            continue
        i = int(np.clip(np.searchsorted(truth_t, stamp), 0, len(truth_t) - 1))
        if truth_t[i] == stamp:
            e = core.mu_v - truth_p[i]
            e[2] = (e[2] + math.pi) % (2 * math.pi) - math.pi
            nees.append(float(e @ np.linalg.solve(core.Sigma_vv, e)))
        t = (stamp - t0) * 1e-9
        if t >= next_check:
            next_check += 100.0
            lam = np.linalg.eigvalsh(sigma())
            print(f't={t:.0f} s  mean NEES {np.mean(nees):.3f}  λ_min(Σ) {lam[0]:.3g}  '
                  f'repairs {accel.health.stats.repairs}  wall {time.time() - wall:.0f} s',
                  flush=True)
    core.run_with(handle)
    arr = np.asarray(nees)
    print(f'end: λ_min(Σ) {np.linalg.eigvalsh(sigma())[0]:.3g}, mean NEES {arr.mean():.3f}, '
          f'{np.mean(arr <= chi2.ppf(0.95, 3)):.1%} below the χ²₃ 95 % bound, '
          f'{len(arr)} samples; health {accel.health.stats}')


if __name__ == '__main__':
    main(sys.argv[1], sys.argv[2], sys.argv[3], float(sys.argv[4]),
         float(sys.argv[5]) if len(sys.argv) > 5 else 0.0)
