"""Measure the association design goals (the figures in docs/results/association.md).

A study script; run from the repository root:

    .venv/bin/python tools/association_study.py seeds [N]    # small worlds, N seeds (30)
    .venv/bin/python tools/association_study.py big [SEED]   # the 500-landmark world (~10 min)
    .venv/bin/python tools/association_study.py mrclam DATASET_DIR [ROBOTS]  # e.g. 1,2,3,4,5
    .venv/bin/python tools/association_study.py cost         # association s/frame, 1k and 12k
    .venv/bin/python tools/association_study.py sweep-seeds N VARIANTS     # e.g. 10 defaults,nn
    .venv/bin/python tools/association_study.py sweep-mrclam DATASET_DIR ROBOTS VARIANTS [SECONDS]

``sweep-seeds`` and ``sweep-mrclam`` run named association settings (:data:`VARIANTS`,
parameter overrides) on the small worlds and on MRCLAM with the ids stripped (the known-id
run once per robot, with the defaults), one JSON line per run; ``sweep-mrclam`` keeps the
converted bags in ``$ASSOC_BAGS`` (default a temporary directory) and takes an optional
duration to cut the runs (see :func:`sweep_mrclam` for ``$ASSOC_CAPACITY`` and
``$ASSOC_SKIP_KNOWN``).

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
from ekf_fpga_slam.softcore.hypotheses import MultiConfig

SMALL: dict[str, Any] = dict(n_landmarks=60, size=(24.0, 16.0), duration=80.0, miss=0.1,
                             clutter=0.5, close_pairs=4, close_dist=0.1)
BIG: dict[str, Any] = dict(n_landmarks=500, size=(60.0, 40.0), duration=560.0, miss=0.1,
                           clutter=0.6)


#: named association settings (parameter overrides) the sweeps compare
VARIANTS: dict[str, dict[str, Any]] = {
    'defaults': {},
    'nn': dict(gate_confidence=0.999, new_landmark_confidence=0.99999, tentative_hits=1),
    'nn_t2': dict(gate_confidence=0.999, new_landmark_confidence=0.99999),
    'nn_nodel': dict(gate_confidence=0.999, new_landmark_confidence=0.99999, tentative_hits=1,
                     delete_misses=0),
    'g999': dict(gate_confidence=0.999),
    'g999_n9999': dict(gate_confidence=0.999, new_landmark_confidence=0.9999),
    'g99_n99999': dict(new_landmark_confidence=0.99999),
    'g99_n99999_t1': dict(new_landmark_confidence=0.99999, tentative_hits=1),
    'g99_t1': dict(tentative_hits=1),
    'g9999_n999999_t1': dict(gate_confidence=0.9999, new_landmark_confidence=0.999999,
                             tentative_hits=1),
    'nn_n999999': dict(gate_confidence=0.999, new_landmark_confidence=0.999999,
                       tentative_hits=1),
    # multi-hypothesis association (``multi``: the manager's settings) over nearest neighbour
    'nn_mh4': dict(gate_confidence=0.999, new_landmark_confidence=0.99999, tentative_hits=1,
                   multi=MultiConfig(max_hypotheses=4, ratio=10.0, prune=1e-3)),
    'nn_mh8': dict(gate_confidence=0.999, new_landmark_confidence=0.99999, tentative_hits=1,
                   multi=MultiConfig(max_hypotheses=8, ratio=10.0, prune=1e-3)),
    'defaults_mh4': dict(multi=MultiConfig(max_hypotheses=4, ratio=10.0, prune=1e-3)),
    # the linearisations (consistency.md): first-estimate, observability-constrained (the
    # default) and the textbook EKF's latest estimates
    'fej': dict(first_estimate_jacobians=True),
    'oc': dict(observability_constrained=True),
    'latest': dict(observability_constrained=False),
}


def _variants(names: str) -> dict[str, dict[str, Any]]:
    out = {}
    for n in names.split(','):
        if n not in VARIANTS:
            raise SystemExit(f'variant must be one of {sorted(VARIANTS)}, not {n!r}')
        out[n] = VARIANTS[n]
    return out


def sweep_seeds(n: int, names: str) -> None:
    """Known ids and each variant with unknown ids on n small worlds; JSON per run, summary."""
    variants = _variants(names)
    res: dict[str, list[float]] = {'known': [], **{v: [] for v in variants}}
    spur: dict[str, list[float]] = {v: [] for v in variants}
    for seed in range(1, n + 1):
        kw: dict[str, Any] = dict(SMALL, seed=seed)
        world = make_world(**kw)
        res['known'].append(ate(drive(world, config_for(kw), known_ids=True, drop_clutter=True)))
        for v, over in variants.items():
            if 'multi' in over:
                raise SystemExit(f'sweep-seeds runs single-hypothesis variants, not {v!r}')
            run = drive(world, config_for(kw, **over))
            q = map_quality(run, world)
            res[v].append(ate(run))
            spur[v].append(q.spurious_share)
            print(json.dumps({'seed': seed, 'variant': v, 'ate_m': ate(run),
                              'known_ate_m': res['known'][-1], 'estimates': q.estimates,
                              'unmatched': q.unmatched, 'spurious': q.spurious,
                              'duplicated': q.duplicated}), flush=True)
    k = np.asarray(res['known'])
    for v in variants:
        a = np.asarray(res[v])
        print(f'{v:18s} mean ATE {a.mean():.4f} m, mean / known {a.mean() / k.mean():.3f}, '
              f'mean spurious share {np.mean(spur[v]):.4f} (max {np.max(spur[v]):.4f})',
              flush=True)


def sweep_mrclam(dataset: str, robots: list[int], names: str, seconds: float | None,
                 capacity: int = 0, skip_known: bool = False) -> None:
    """MRCLAM robots: known ids (defaults) and each variant with the ids stripped.

    ``capacity`` (``$ASSOC_CAPACITY``) > 0 sets the accelerator's capacity of every run: a
    small store makes the multi-hypothesis copies cheap (no run here comes near it);
    ``skip_known`` (``$ASSOC_SKIP_KNOWN=1``) leaves out the known-id runs.
    """
    import os

    from ekf_fpga_slam.bags.mrclam import convert
    from ekf_fpga_slam.bags.storage import params_path, read_params
    from ekf_fpga_slam.bags.streams import read_input_bag
    from ekf_fpga_slam.evaluation.evaluate import evaluate
    from ekf_fpga_slam.evaluation.pipeline import run_pipeline

    variants = _variants(names)
    root = Path(os.environ.get('ASSOC_BAGS') or tempfile.mkdtemp())
    for r in robots:
        for strip in (False, True):
            bag = root / f'robot{r}_{int(strip)}_{seconds or "all"}'
            if not bag.exists():
                convert(dataset, r, bag, strip_ids=strip, duration=seconds)
            data = read_input_bag(bag)
            params = read_params(params_path(bag))
            assert data.truth is not None
            extra = {'capacity': capacity} if capacity else {}
            if not strip and skip_known:
                continue
            for v, over in (variants.items() if strip else [('known', {})]):
                t = time.perf_counter()
                run = run_pipeline(data, params, **extra, **over)
                rep = evaluate(run.estimates, data.truth, data.truth_map,
                               by_id=not strip).report
                hyp = {d.name: d.values for d in run.estimates.diagnostics
                       if d.name == 'pipeline: hypotheses'}
                print(json.dumps({'robot': r, 'variant': v, 'frames': len(data.frames),
                                  'emulated_s': run.emulated_s, **hyp,
                                  'ate_m': rep['pose']['ate_rmse_m'],
                                  'landmarks': rep['map']['landmarks_estimated'],
                                  'matched': rep['map']['landmarks_matched'],
                                  'wall_s': round(time.perf_counter() - t, 1)}), flush=True)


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
    elif cmd == 'sweep-seeds':
        sweep_seeds(int(sys.argv[2]), sys.argv[3])
    elif cmd == 'sweep-mrclam':
        import os
        sweep_mrclam(sys.argv[2], [int(x) for x in sys.argv[3].split(',')], sys.argv[4],
                     float(sys.argv[5]) if len(sys.argv) > 5 else None,
                     int(os.environ.get('ASSOC_CAPACITY', '0')),
                     os.environ.get('ASSOC_SKIP_KNOWN') == '1')
    elif cmd == 'cost':
        cost()
    else:
        raise SystemExit(__doc__)
