"""Host-time figures of the emulated accelerator (issue 6): per-operation overhead, iteration.

Two measurements of host time (never of the emulated cycles), each as CPU time of this
process (``time.process_time``: what the emulator costs, little distorted by other load on a
shared machine) and as wall time:

- :func:`small_map_overhead`: what one request costs in :meth:`Accelerator.handle` at a small
  map (default 40 landmarks): a Predict, and an Update that reads its landmark back with
  marginals (what the soft-core sends). Best mean over batches.
- :func:`iteration_time`: one Predict plus one Update through :meth:`Accelerator.apply` at
  paper scale (default 1,800 landmarks), on a store filled directly with a positive definite
  Σ (augmenting 1,800 landmarks one by one would only slow the set-up). Best of ``reps``.

Run ``python -m ekf_fpga_slam.bench.overhead [--features N] [--backend NAME]``; it
prints both as JSON. Speed targets belong to ``make bench``, not to unit tests.
"""
from __future__ import annotations

import argparse
import json
import time
from collections.abc import Sequence

import numpy as np

from ekf_fpga_slam.accelerator.config import R_DIM, S_DIM, AcceleratorConfig
from ekf_fpga_slam.accelerator.machine import Accelerator
from ekf_fpga_slam.errors import ConfigError
from ekf_fpga_slam.models import inverse_measurement, measurement_model, motion_model
from ekf_fpga_slam.protocol import Augment, Predict, Request, Update

#: measurement noise of the synthetic observations (range [m], bearing [rad])
_R = np.diag([0.05 ** 2, 0.01 ** 2])


def _check(name: str, value: int, minimum: int) -> None:
    if value < minimum:
        raise ConfigError(f'{name} must be >= {minimum}, not {value!r}')


def small_map_overhead(n: int = 40, ops: int = 2000, batches: int = 5,
                       backend: str = 'emulate', seed: int = 1) -> dict[str, float]:
    """Measure the host time of one request in ``Accelerator.handle`` at n landmarks.

    :param n: landmarks (augmented through the protocol first)
    :param ops: requests of each kind, split into ``batches``
    :param batches: the figure is the best batch's mean
    :param backend: the functional backend
    :param seed: random seed of the landmarks and innovations
    :return: ``predict_s`` and ``update_read_s`` (CPU seconds per request), the same as
        wall time (``*_wall_s``), n
    :raises ConfigError: if n < 1, ops < batches or batches < 1
    """
    _check('n', n, 1)
    _check('batches', batches, 1)
    _check('ops', ops, batches)
    rng = np.random.default_rng(seed)
    pose = np.array([0.0, 0.0, 0.1])
    cfg = AcceleratorConfig(backend=backend, capacity=max(n, 1),
                            precision='float64' if backend == 'reference' else 'float32')
    acc = Accelerator(cfg, pose, np.diag([1e-3, 1e-3, 1e-3]), accel_epoch=0)
    lms = rng.uniform(-10.0, 10.0, (n, 2))
    seq = 0

    def send(req_op: Predict | Update | Augment, read: tuple[int, ...] = (),
             marginals: bool = False) -> None:
        nonlocal seq
        seq += 1
        acc.handle(Request(seq, 1, req_op, read, marginals))

    for i in range(n):
        inv = inverse_measurement(pose, measurement_model(pose, lms[i]).z)
        send(Augment(i, inv.landmark, inv.Gv, inv.Gz, _R))
    mo = motion_model(pose, 0.0, 0.0, 0.1, 0.01, 0.005)   # stays put: Σ stays well-posed
    pred = Predict(mo.mu_v, mo.F, mo.Q)
    models = [measurement_model(pose, lms[i]) for i in range(n)]
    per = ops // batches
    best = {'predict_s': float('inf'), 'update_read_s': float('inf'),
            'predict_wall_s': float('inf'), 'update_read_wall_s': float('inf')}

    def keep(name: str, c0: float, w0: float) -> None:
        best[name + '_s'] = min(best[name + '_s'], (time.process_time() - c0) / per)
        best[name + '_wall_s'] = min(best[name + '_wall_s'],
                                     (time.perf_counter() - w0) / per)

    for _ in range(batches):
        c0, w0 = time.process_time(), time.perf_counter()
        for _ in range(per):
            send(pred)
        keep('predict', c0, w0)
        picks = [int(i) for i in rng.integers(0, n, per)]
        ups = [Update(i, rng.normal(0.0, [0.01, 0.002]), models[i].Hv, models[i].Hf, _R)
               for i in picks]
        c0, w0 = time.process_time(), time.perf_counter()
        for i, up in zip(picks, ups, strict=True):
            send(up, (i,), True)
        keep('update_read', c0, w0)
    return {'n': float(n), **best}


def fill_store(acc: Accelerator, n: int, seed: int = 0) -> None:
    """Load n landmarks straight into the store: Σ = GGᵀ + 0.01·I, written in row blocks.

    :param acc: the accelerator (its capacity must hold n)
    :param n: landmarks
    :param seed: random seed
    :raises ConfigError: if n exceeds the capacity
    """
    if n > acc.config.capacity:
        raise ConfigError(f'n must be <= capacity {acc.config.capacity}, not {n!r}')
    st = acc.store
    m = R_DIM + S_DIM * n
    rng = np.random.default_rng(seed)
    G = (rng.standard_normal((m, 6)) * 0.05).astype(st.dtype)
    S = st.Sigma
    rows = max(1, (1 << 18) // max(m, 1))
    for r0 in range(0, m, rows):
        r1 = min(m, r0 + rows)
        np.matmul(G[r0:r1], G.T, out=S[r0:r1, :m])
    diag = np.arange(m)
    S[diag, diag] += st.dtype.type(0.01)
    st.mu[:m, 0] = rng.uniform(-10.0, 10.0, m).astype(st.dtype)
    st.mu[:R_DIM, 0] = 0.0
    st.dim = m


def iteration_time(n: int = 1800, reps: int = 5, backend: str = 'emulate',
                   seed: int = 0) -> dict[str, float]:
    """Measure one Predict + one Update (``Accelerator.apply``) at n landmarks.

    :param n: landmarks
    :param reps: repetitions (each updates a random landmark)
    :param backend: the functional backend
    :param seed: random seed
    :return: best ``predict_s``, ``update_s``, ``iteration_s`` (CPU time), the best and
        median iteration in wall time
    :raises ConfigError: if n < 1 or reps < 1
    """
    _check('n', n, 1)
    _check('reps', reps, 1)
    cfg = AcceleratorConfig(backend=backend, capacity=n,
                            precision='float64' if backend == 'reference' else 'float32')
    acc = Accelerator(cfg, np.zeros(3), np.diag([1e-3, 1e-3, 1e-3]), accel_epoch=0)
    fill_store(acc, n, seed)
    rng = np.random.default_rng(seed + 1)
    mo = motion_model(np.zeros(3), 0.5, 0.1, 0.1, 0.05, 0.02)
    tp: list[float] = []
    tu: list[float] = []
    wall: list[float] = []
    for _ in range(reps):
        i = int(rng.integers(n))
        k = R_DIM + S_DIM * i
        mm = measurement_model(mo.mu_v, acc.store.mu[k:k + S_DIM, 0].astype(np.float64))
        w0, c0 = time.perf_counter(), time.process_time()
        acc.apply(Predict(mo.mu_v, mo.F, mo.Q))
        c1 = time.process_time()
        acc.apply(Update(i, np.array([0.01, 0.001]), mm.Hv, mm.Hf, _R))
        c2 = time.process_time()
        wall.append(time.perf_counter() - w0)
        tp.append(c1 - c0)
        tu.append(c2 - c1)
    it = np.add(tp, tu)
    return {'n': float(n), 'predict_s': min(tp), 'update_s': min(tu),
            'iteration_s': float(it.min()), 'iteration_wall_s': min(wall),
            'iteration_wall_median_s': float(np.median(wall))}


def main(argv: Sequence[str] | None = None) -> int:
    """Print both measurements as JSON.

    :param argv: command-line arguments (default: sys.argv)
    :return: exit status 0
    """
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    ap.add_argument('--small', type=int, default=40, help='landmarks of the overhead run')
    ap.add_argument('--ops', type=int, default=2000, help='requests of each kind')
    ap.add_argument('--features', type=int, default=1800, help='landmarks of the iteration')
    ap.add_argument('--backend', default='emulate')
    args = ap.parse_args(argv)
    out = {'overhead': small_map_overhead(args.small, args.ops, backend=args.backend),
           'iteration': iteration_time(args.features, backend=args.backend)}
    print(json.dumps(out, indent=2))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
