"""Local maps in process: the study against one global map, and the cost of frames and joins.

Every run goes through the product's one driver, :func:`~ekf_fpga_slam.evaluation.pipeline.
run_pipeline` (SoftCore and the Accelerator, ``mapping: local`` or ``global``); the float64
rows use the host backend in float64. :func:`main` is the study behind
docs/results/local_maps.md.
"""
from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from ekf_fpga_slam.accelerator.machine import Accelerator
from ekf_fpga_slam.models import R_DIM, S_DIM
from ekf_fpga_slam.protocol import Augment
from ekf_fpga_slam.softcore.local_maps import LocalMapper

#: closing rules of the study: (local_map_landmarks, local_map_distance [m])
CLOSINGS: tuple[tuple[int, float], ...] = ((15, 0.0), (30, 0.0), (60, 0.0), (0, 15.0),
                                           (0, 30.0))


def study_row(world: str, data: Any, params: dict[str, Any], engine: str,
              closing: tuple[int, float] | None) -> dict[str, Any]:
    """Run one engine on one world and evaluate it against the truth.

    :param world: the world's label
    :param data: its inputs with truth (InputBag)
    :param params: its params
    :param engine: 'reference' (host backend in float64), 'emulate' or 'host' (float32)
    :param closing: (landmarks, distance) of local maps, None: one global map
    :return: the row (ATE, landmark RMSE, NEES share, wall time)
    """
    from ekf_fpga_slam.evaluation.evaluate import evaluate
    from ekf_fpga_slam.evaluation.pipeline import run_pipeline

    t = time.perf_counter()
    n_true = len(data.truth_map) if data.truth_map is not None else 2000
    backend = {'reference': ('host', 'float64')}.get(engine, (engine, 'float32'))
    extra: dict[str, Any] = {'mapping': 'global'}
    if closing is not None:
        extra = {'mapping': 'local', 'local_map_landmarks': closing[0],
                 'local_map_distance': closing[1]}
    run = run_pipeline(data, params, backend=backend[0], precision=backend[1],
                       capacity=n_true + 64, **extra)
    rep = evaluate(run.estimates, data.truth, data.truth_map, by_id=True).report
    p = rep['pose']
    return {'world': world, 'engine': engine, 'closing': closing, 'ate_m': p['ate_rmse_m'],
            'landmark_rmse_m': rep['map']['landmark_rmse_m'] if rep.get('map') else None,
            'nees_share': p['nees_share_in_95'], 's': round(time.perf_counter() - t, 1)}


def frame_and_join_cost(n_global: int, n_local: int, fused: int, updates: int = 10,
                        host: bool = True) -> dict[str, Any]:
    """Return the accelerator's cost of local maps at a global map size.

    Per frame (one prediction and ``updates`` updates on a local map of ``n_local``
    landmarks) and per join (the join schedule, ``fused`` fuse schedules and deletions),
    emulated cycles from the timing model at the paper's configuration; with ``host``, the
    host backend's measured wall time of one join into a global map of ``n_global``
    random landmarks (float32; its covariance triangle is 8·n² bytes).

    :param n_global: landmarks of the global map
    :param n_local: landmarks of the local map
    :param fused: landmarks of the local map also in the global map
    :param updates: updates per frame
    :param host: also time the host backend
    :return: cycles per frame and per join, the join's FLOPs, host seconds per join
    """
    from ekf_fpga_slam.accelerator.config import AcceleratorConfig
    from ekf_fpga_slam.accelerator.schedule import predict_schedule, update_schedule
    from ekf_fpga_slam.accelerator.timing import join_report, time_schedule

    cfg = AcceleratorConfig(capacity=n_global + n_local + 2)
    mL, mG = R_DIM + S_DIM * n_local, R_DIM + S_DIM * n_global
    frame = time_schedule(predict_schedule(mL, cfg.buffer), cfg).cycles + updates * \
        time_schedule(update_schedule(mL, 0, cfg.buffer), cfg).cycles
    join = join_report(n_global, n_local, fused, cfg)
    out: dict[str, Any] = {
        'n_global': n_global, 'n_local': n_local, 'fused': fused,
        'frame_cycles': frame, 'frame_s': frame / cfg.clock_hz,
        'join_cycles': join.cycles, 'join_s': join.time_s,
        'join_flops': join.total_flops}
    if host:
        import ekf_fpga_slam.accelerator.host  # noqa: F401  (registers the backend)

        hcfg = AcceleratorConfig(backend='host', mapping='local', capacity=n_global + n_local,
                                 local_capacity=n_local + 1)
        acc = Accelerator(hcfg, np.zeros(R_DIM), np.eye(R_DIM) * 1e-4)
        rng = np.random.default_rng(0)
        from ekf_fpga_slam.accelerator.host import HostBackend

        g = acc.global_backend
        assert isinstance(g, HostBackend) and acc.global_store is not None
        host_store = g.host
        pts = rng.uniform(-100, 100, (n_global, 2))
        vf = rng.normal(0, 1e-3, (R_DIM, S_DIM * n_global))
        host_store.n_features = n_global
        host_store.mu[R_DIM:R_DIM + S_DIM * n_global] = pts.reshape(-1)
        host_store.Svf[:, :S_DIM * n_global] = vf
        diag = np.arange(S_DIM * n_global)
        host_store.ff[host_store.layout.row_offset[diag] + diag] = 1.0
        acc.global_ids[:n_global] = np.arange(n_global)
        acc.global_store.dim = mG
        for i in range(n_local):
            lid = i if i < fused else n_global + i
            acc.apply(Augment(lid, rng.uniform(-5, 5, 2), np.c_[np.eye(2), np.zeros(2)],
                              np.eye(2), np.eye(2) * 0.01))
        mu = acc.mean()
        op = LocalMapper.join_op(np.zeros(R_DIM), mu[:R_DIM],
                                 mu[R_DIM:].reshape(n_local, S_DIM), acc.ids[:n_local],
                                 acc.global_ids[:n_global])
        t = time.perf_counter()
        acc.apply(op)
        host_store.flush()
        host_store.sync()
        out['host_join_s'] = time.perf_counter() - t
    return out


def _fmt(v: Any) -> str:
    if v is None:
        return '—'
    if isinstance(v, float):
        return f'{v:.3g}' if abs(v) < 100 else f'{v:.0f}'
    return str(v)


def markdown(rows: list[dict[str, Any]]) -> str:
    """Return the study's table.

    :param rows: rows of :func:`study_row`
    :return: markdown
    """
    out = ['| world | engine | closing (landmarks, m) | ATE [m] | landmark RMSE [m] | '
           'pose NEES share in χ²₃ 95 % | wall [s] |', '|---|---|---|---|---|---|---|']
    for r in rows:
        c = 'global map' if r['closing'] is None else \
            f"{r['closing'][0] or '—'}, {r['closing'][1] or '—'}"
        out.append(f"| {r['world']} | {r['engine']} | {c} | {_fmt(r['ate_m'])} | "
                   f"{_fmt(r['landmark_rmse_m'])} | {_fmt(r['nees_share'])} | {r['s']} |")
    return '\n'.join(out) + '\n'


def main(argv: list[str] | None = None) -> int:
    """Run the study: every world × engine × closing rule, one JSON line per row.

    :param argv: ``--durations``, ``--seeds``, ``--landmarks``, ``--speed``, ``--engines``,
        ``--closings`` (``N,D`` each), ``--global`` (also one global map), ``--out``
    :return: 0
    """
    ap = argparse.ArgumentParser(prog='python -m ekf_fpga_slam.evaluation.local_maps')
    ap.add_argument('--durations', type=float, nargs='+', default=[200.0, 335.0])
    ap.add_argument('--seeds', type=int, nargs='+', default=[0, 1])
    ap.add_argument('--landmarks', type=int, default=2000)
    ap.add_argument('--speed', type=float, default=5.0)
    ap.add_argument('--engines', nargs='+', default=['reference'])
    ap.add_argument('--closings', nargs='+', default=[f'{n},{d:g}' for n, d in CLOSINGS])
    ap.add_argument('--global', dest='with_global', action='store_true')
    ap.add_argument('--out', type=Path, default=None)
    a = ap.parse_args(argv)
    from ekf_fpga_slam.bags.sim import SimConfig, simulate

    closings = [(int(c.split(',')[0]), float(c.split(',')[1])) for c in a.closings]
    rows = []
    for dur in a.durations:
        for seed in a.seeds:
            w = simulate(SimConfig(landmarks=a.landmarks, duration=dur, seed=seed,
                                   speed=a.speed))
            data, params = w.to_input_bag(), w.params()
            name = f'{a.landmarks} landmarks, {dur:g} s, seed {seed}'
            todo: list[tuple[str, tuple[int, float] | None]] = \
                [(e, None) for e in a.engines] if a.with_global else []
            todo += [(e, c) for e in a.engines for c in closings]
            for engine, closing in todo:
                row = study_row(name, data, params, engine, closing)
                rows.append(row)
                print(json.dumps(row), flush=True)
    if a.out is not None:
        commit = subprocess.run(['git', 'rev-parse', '--short', 'HEAD'], capture_output=True,
                                text=True, check=False).stdout.strip()
        a.out.write_text(f'commit {commit}, `{" ".join(sys.argv)}`, '
                         f'{platform.machine()} {platform.processor()}\n\n' + markdown(rows))
    return 0


if __name__ == '__main__':
    sys.exit(main())
