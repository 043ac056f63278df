"""Measure the association design goals (the figures in docs/results/association.md).

A study script; run from the repository root:

    .venv/bin/python tools/association_study.py seeds [N]    # small worlds, N seeds (30)
    .venv/bin/python tools/association_study.py big [SEED]   # the 500-landmark world (~10 min)
    .venv/bin/python tools/association_study.py mrclam DATASET_DIR [ROBOTS]  # e.g. 1,2,3,4,5
    .venv/bin/python tools/association_study.py cost         # association s/frame, 1k and 12k

``seeds`` compares, per seed, known ids (clutter dropped) with unknown ids in the default
tentative mode ('softcore') and in 'provisional' mode, and prints the mean ATE, the ratio of
the means to known ids and its 5-95 % bootstrap interval over the seeds.
"""
from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from ekf_fpga_slam.evaluation.softcore_world import ate, config_for, drive, make_world, map_quality

SMALL: dict[str, Any] = dict(n_landmarks=60, size=(24.0, 16.0), duration=80.0, miss=0.1,
                             clutter=0.5, close_pairs=4, close_dist=0.1)
BIG: dict[str, Any] = dict(n_landmarks=500, size=(60.0, 40.0), duration=560.0, miss=0.1,
                           clutter=0.6)


def seeds(n: int) -> None:
    """Known ids against unknown ids (both tentative modes) on n small worlds."""
    modes = {'known': ({}, dict(known_ids=True, drop_clutter=True)),
             'softcore': ({}, {}),
             'provisional': (dict(tentative_mode='provisional'), {})}
    res: dict[str, list[float]] = {m: [] for m in modes}
    for seed in range(1, n + 1):
        kw: dict[str, Any] = dict(SMALL, seed=seed)
        world = make_world(**kw)
        row = []
        for m, (over, how) in modes.items():
            run = drive(world, config_for(kw, **over), **how)
            res[m].append(ate(run))
            q = map_quality(run, world)
            row.append(f'{m} {ate(run):.4f} (unmatched {q.unmatched}/{q.estimates})')
        print(seed, ' | '.join(row), flush=True)
    k = np.asarray(res['known'])
    rng = np.random.default_rng(0)
    idx = rng.integers(0, k.size, (4000, k.size))
    for m, v in res.items():
        a = np.asarray(v)
        boot = a[idx].mean(axis=1) / k[idx].mean(axis=1)
        lo, hi = np.percentile(boot, [5, 95])
        print(f'{m:12s} mean ATE {a.mean():.4f} m (sd {a.std():.4f}), mean / known '
              f'{a.mean() / k.mean():.3f} [{lo:.3f}, {hi:.3f}]')


def big(seed: int) -> None:
    """Known against unknown ids on the 500-landmark world."""
    kw: dict[str, Any] = dict(BIG, seed=seed)
    world = make_world(**kw)
    for name, how in (('known', dict(known_ids=True, drop_clutter=True)), ('softcore', {})):
        t = time.perf_counter()
        run = drive(world, config_for(kw), **how)
        q = map_quality(run, world)
        print(f'{name}: ATE {ate(run):.4f} m, {q}, evaluate-style spurious share '
              f'{q.spurious_share:.4f}, {time.perf_counter() - t:.0f} s', flush=True)
        print('  ', run.core.totals)


def mrclam(dataset: str, robots: list[int]) -> None:
    """MRCLAM robots with their ids and with the ids stripped, through the pipeline."""
    from ekf_fpga_slam.bags.mrclam import convert
    from ekf_fpga_slam.bags.storage import params_path, read_params
    from ekf_fpga_slam.bags.streams import read_input_bag
    from ekf_fpga_slam.evaluation.evaluate import evaluate
    from ekf_fpga_slam.evaluation.pipeline import run_pipeline

    with tempfile.TemporaryDirectory() as tmp:
        for r in robots:
            row: dict[str, object] = {'robot': r}
            for strip in (False, True):
                bag = Path(tmp) / f'robot{r}_{int(strip)}'
                convert(dataset, r, bag, strip_ids=strip)
                data = read_input_bag(bag)
                run = run_pipeline(data, read_params(params_path(bag)))
                assert data.truth is not None
                rep = evaluate(run.estimates, data.truth, data.truth_map, by_id=not strip).report
                row['stripped' if strip else 'known'] = {
                    'ate_m': rep['pose']['ate_rmse_m'],
                    'landmarks': rep['map']['landmarks_estimated'],
                    'matched': rep['map']['landmarks_matched']}
            print(json.dumps(row), flush=True)


def cost() -> None:
    """Association seconds per frame at 1,000 and 12,000 landmarks, NN and JCBB."""
    from ekf_fpga_slam.bench.association import association_benchmark
    for jc in (False, True):
        got = association_benchmark((1000, 12000), frames=200, use_jcbb=jc)
        print('jcbb' if jc else 'nn  ', {n: f'{s * 1e3:.3f} ms' for n, s in got.items()})


if __name__ == '__main__':
    cmd = sys.argv[1] if len(sys.argv) > 1 else 'seeds'
    if cmd == 'seeds':
        seeds(int(sys.argv[2]) if len(sys.argv) > 2 else 30)
    elif cmd == 'big':
        big(int(sys.argv[2]) if len(sys.argv) > 2 else 500)
    elif cmd == 'mrclam':
        mrclam(sys.argv[2], [int(x) for x in (sys.argv[3] if len(sys.argv) > 3
                                               else '1,2,3,4,5').split(',')])
    elif cmd == 'cost':
        cost()
    else:
        raise SystemExit(__doc__)
