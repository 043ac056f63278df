"""The consistency table: accuracy and covariance honesty of each filter candidate.

For every world — the MRCLAM Dataset 6 robots (when the dataset is there; known ids, noise
fitted by the converter) and synthetic worlds of several seeds (``ekf-fpga-slam sim --seed
N``, known and unknown ids, the noise they were generated with) — and every candidate
(:data:`CANDIDATES`), with the fitted noise and with it inflated (:data:`INFLATION`), in
float64 and float32: position ATE, landmark RMSE, mean pose NEES with its 95 % band, and the
share of pose NEES inside the χ²₃ 95 % bound. float64 runs are the soft-core over the
reference filter (``offline.run_reference``); float32 runs are the in-process pipeline on the
default (emulate, float32) accelerator. Everything runs in process (no DDS).

Writes ``OUT`` (markdown, with the commit, the command and the machine) and ``OUT`` with
``.json``. Usage::

    python -m ekf_fpga_slam.evaluation.consistency [--dataset DIR] [--seeds 0 1 2]
        [--duration S] [--sim-duration S] [--float32 all|default|none]
        [--out docs/results/consistency.md]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ekf_fpga_slam.bags.mrclam import (
    dead_reckoning_horizon,
    load_run,
    odometry_window_residuals,
)
from ekf_fpga_slam.bags.sim import SimConfig, simulate
from ekf_fpga_slam.bags.streams import InputBag
from ekf_fpga_slam.errors import ConfigError
from ekf_fpga_slam.evaluation.evaluate import evaluate
from ekf_fpga_slam.evaluation.offline import run_reference
from ekf_fpga_slam.evaluation.pipeline import run_pipeline

Params = dict[str, Any]

#: The inflated noise: odometry σ × the first, measurement σ × the second (the factors the
#: MRCLAM table was once tuned with).
INFLATION = (2.0, 1.5)
#: The textbook linearisation (the latest estimates), in place of the default OC-EKF.
_LATEST: Params = {'observability_constrained': False}
#: Candidates: name → parameter overrides on top of the defaults (the default filter is
#: :data:`DEFAULT_CANDIDATE`: known ids gated at χ²₂ 99.9 %, the observability-constrained
#: linearisation; ``gate`` is the filter before OC became the default, the yardstick of the
#: synthetic "no regression" target).
CANDIDATES: dict[str, Params] = {
    'textbook': {'known_gate_confidence': 0.0, **_LATEST},
    'gate': _LATEST,
    'gate+FEJ': {'first_estimate_jacobians': True},
    'gate+OC': {},
}
#: The candidate the product's defaults are
DEFAULT_CANDIDATE = 'gate+OC'
#: Candidates only for MRCLAM, converted with options of ``mrclam.load_run``: ``lag`` stamps
#: the odometry later by its fitted lag, ``sensor`` fits the camera's mounting pose,
#: ``long_run`` fits white-equivalent measurement noise; ``scales`` fits the odometry noise
#: at every scale up to the data's dead-reckoning horizon (``mrclam.fit_odometry_noise``;
#: the default fits it at the frame interval alone), ``horizon20`` up to 20 s.
#: Name → (options, overrides).
MRCLAM_CANDIDATES: dict[str, tuple[Params, Params]] = {
    'gate+lag': ({'lag': True}, _LATEST),
    'gate+lag+FEJ': ({'lag': True}, {'first_estimate_jacobians': True}),
    'gate+sensor+FEJ': ({'sensor': True}, {'first_estimate_jacobians': True}),
    'gate+long-run+FEJ': ({'long_run': True}, {'first_estimate_jacobians': True}),
    'gate+scales': ({'odometry_horizon_s': None}, _LATEST),
    'gate+scales+FEJ': ({'odometry_horizon_s': None}, {'first_estimate_jacobians': True}),
    'gate+scales+long-run+FEJ': ({'odometry_horizon_s': None, 'long_run': True},
                                 {'first_estimate_jacobians': True}),
    'gate+horizon20': ({'odometry_horizon_s': 20.0}, _LATEST),
    'gate+lag+OC': ({'lag': True}, {'observability_constrained': True}),
    'gate+sensor+OC': ({'sensor': True}, {'observability_constrained': True}),
    'gate+long-run+OC': ({'long_run': True}, {'observability_constrained': True}),
    'gate+scales+OC': ({'odometry_horizon_s': None}, {'observability_constrained': True}),
    'gate+scales+long-run+OC': ({'odometry_horizon_s': None, 'long_run': True},
                                {'observability_constrained': True}),
}
#: The noise variants: the fitted values and :func:`inflate`'s.
NOISES = ('fitted', 'inflated')
#: The MRCLAM table as it was tuned (inflated noise, FEJ, the gate; reference f64 ATE [m],
#: robots 1–5): the ATE target is 1.05 × these.
TUNED_ATE = {1: 0.318, 2: 0.358, 3: 0.202, 4: 0.479, 5: 0.464}
_MRCLAM = 'MRCLAM_Dataset6'


@dataclass(frozen=True)
class World:
    """One world of the table.

    :ivar name: its label
    :ivar data: inputs and ground truth
    :ivar params: the fitted (or generating) params
    :ivar known_ids: whether detections carry ids
    :ivar kind: 'mrclam' or 'sim'
    """

    name: str
    data: InputBag
    params: Params
    known_ids: bool
    kind: str


def inflate(params: Params, factors: tuple[float, float] = INFLATION) -> Params:
    """Return params with the odometry and measurement σ multiplied by the factors.

    :param params: the params
    :param factors: (odometry, measurement) factors
    :return: a new dict
    """
    out = dict(params)
    for k in ('v_std', 'omega_std'):
        out[k] = out[k] * factors[0]
    for k in ('range_std', 'range_std_per_m', 'bearing_std'):
        if k in out:
            out[k] = out[k] * factors[1]
    return out


def _metrics(est: Any, world: World) -> dict[str, Any]:
    assert world.data.truth is not None
    rep = evaluate(est, world.data.truth, world.data.truth_map, by_id=world.known_ids).report
    p = rep['pose']
    band = p['nees_mean_band_95']
    return {'ate_m': p['ate_rmse_m'], 'nees_mean': p['nees_mean'], 'nees_band': band,
            'nees_in_band': band is not None and p['nees_mean'] is not None
            and band[0] <= p['nees_mean'] <= band[1],
            'nees_share': p['nees_share_in_95'],
            'landmark_rmse_m': rep['map']['landmark_rmse_m'] if rep.get('map') else None}


def run_one(world: World, params: Params, precision: str) -> dict[str, Any]:
    """Run one filter on one world and evaluate it.

    :param world: the world
    :param params: the params
    :param precision: 'float64' or 'float32'
    :return: the metrics and the run's wall time ``s``
    :raises ConfigError: for another precision
    """
    t = time.perf_counter()
    if precision == 'float64':
        est = run_reference(world.data, params).estimates
    elif precision == 'float32':
        est = run_pipeline(world.data, params).estimates
    else:
        raise ConfigError(f"precision must be 'float64' or 'float32', not {precision!r}")
    out = _metrics(est, world)
    out['s'] = round(time.perf_counter() - t, 1)
    return out


def mrclam_worlds(dataset: Path, robots: list[int], duration: float | None,
                  **options: Any) -> list[World]:
    """Convert the MRCLAM robots in memory.

    :param dataset: the MRCLAM_Dataset6 directory
    :param robots: robot numbers
    :param duration: seconds of each run (None: all)
    :param options: ``mrclam.load_run`` options (lag, sensor, long_run, odometry_horizon_s)
    :return: one world per robot
    """
    out = []
    for r in robots:
        run = load_run(dataset, r, duration=duration, **options)
        out.append(World(f'MRCLAM robot {r}', run.data, dict(run.params), True, 'mrclam'))
    return out


def sim_worlds(seeds: list[int], duration: float = SimConfig.duration) -> list[World]:
    """Generate the synthetic worlds (``sim`` defaults), known and unknown ids.

    :param seeds: the seeds
    :param duration: their length [s]
    :return: two worlds per seed
    """
    out = []
    for unknown in (False, True):
        for s in seeds:
            w = simulate(SimConfig(seed=s, unknown_ids=unknown, duration=duration))
            out.append(World(f"sim seed {s} {'unknown' if unknown else 'known'} ids",
                             w.to_input_bag(), w.params(), not unknown, 'sim'))
    return out


def build(dataset: Path | None, seeds: list[int], robots: list[int], duration: float | None,
          float32: str, log: Callable[[dict[str, Any]], None] = lambda row: None,
          sim_duration: float = SimConfig.duration,
          only: list[str] | None = None,
          noises: tuple[str, ...] = NOISES) -> list[dict[str, Any]]:
    """Run every world × candidate × noise × precision.

    :param dataset: the MRCLAM_Dataset6 directory, or None
    :param seeds: synthetic seeds
    :param robots: MRCLAM robots
    :param duration: seconds of each MRCLAM run (None: all)
    :param float32: 'all' candidates, 'default' (:data:`DEFAULT_CANDIDATE` only) or 'none'
    :param log: called with each row as it is done
    :param sim_duration: length of the synthetic worlds [s]
    :param only: run only these candidates (None: all); no seeds: no synthetic worlds
    :param noises: the noise variants to run (of :data:`NOISES`)
    :return: the rows
    """
    cands = {k: v for k, v in CANDIDATES.items() if only is None or k in only}
    groups: list[tuple[list[World], dict[str, Params]]] = []
    if dataset is not None and cands:
        groups.append((mrclam_worlds(dataset, robots, duration), cands))
    if seeds and cands:
        groups.append((sim_worlds(seeds, sim_duration), cands))
    if dataset is not None:
        for name, (options, over) in MRCLAM_CANDIDATES.items():
            if only is None or name in only:
                groups.append((mrclam_worlds(dataset, robots, duration, **options),
                               {name: over}))
    rows = []
    for worlds, cands in groups:
        for world in worlds:
            for cand, over in cands.items():
                for noise in noises:
                    base = world.params if noise == 'fitted' else inflate(world.params)
                    precs = ['float64']
                    if float32 == 'all' or (float32 == 'default' and cand == DEFAULT_CANDIDATE
                                            and noise == 'fitted'):
                        precs.append('float32')
                    for prec in precs:
                        row = {'world': world.name, 'kind': world.kind, 'candidate': cand,
                               'noise': noise, 'precision': prec,
                               **run_one(world, {**base, **over}, prec)}
                        rows.append(row)
                        log(row)
    return rows


#: The aggregation scales of :func:`odometry_scales` [s].
SCALES_S = (0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0)


def odometry_scales(dataset: Path, robots: list[int], duration: float | None) -> str:
    """Tabulate each robot's odometry error at several aggregation scales.

    Per scale W: the white-equivalent σ of v and ω (RMS of the windows' distance and
    heading errors over sqrt(mean Σ T̄ dt), ``mrclam.odometry_window_residuals``): for
    white noise every column reads the same; a σ that grows with W is an error that adds
    up faster than white noise (a bias or scale of the commanded velocity). Also the
    run's dead-reckoning horizon (``mrclam.dead_reckoning_horizon``).

    :param dataset: the MRCLAM_Dataset6 directory
    :param robots: robot numbers
    :param duration: seconds of each run (None: all)
    :return: markdown
    """
    head = ('| robot | horizon [s] | ' + ' | '.join(f'W = {w:g} s' for w in SCALES_S)
            + ' |')
    lines = ['σ of v [m/s] / σ of ω [rad/s] equivalent at scale W:', '', head,
             '|' + '---|' * (len(SCALES_S) + 2)]
    for r in robots:
        run = load_run(dataset, r, duration=duration, odometry_horizon_s=0.0)
        st = [f.stamp_ns for f in run.data.frames if f.ids.size]
        cells = []
        for w in SCALES_S:
            ed, eth, m = odometry_window_residuals(run.data, w)
            cells.append('—' if m <= 0.0 else
                         f'{(float(np.mean(ed ** 2)) / m) ** 0.5:.3f} / '
                         f'{(float(np.mean(eth ** 2)) / m) ** 0.5:.3f}')
        lines.append(f'| {r} | {dead_reckoning_horizon(np.asarray(st, dtype=np.int64)):.1f} | '
                     + ' | '.join(cells) + ' |')
    return '\n'.join(lines) + '\n'


def _f(v: Any, digits: int = 3) -> str:
    return '—' if v is None else f'{v:.{digits}f}'


def markdown(rows: list[dict[str, Any]], header: str) -> str:
    """Render the table.

    :param rows: the rows of :func:`build`
    :param header: text put before the table (provenance)
    :return: markdown
    """
    lines = [header, '',
             '| world | candidate | noise | precision | ATE [m] | landmark RMSE [m] | '
             'mean NEES | 95 % band | in band | share ≤ χ²₃ 95 % |',
             '|---|---|---|---|---|---|---|---|---|---|']
    for r in rows:
        b = r['nees_band']
        lines.append('| ' + ' | '.join([
            r['world'], r['candidate'], r['noise'], r['precision'], _f(r['ate_m']),
            _f(r['landmark_rmse_m']), _f(r['nees_mean'], 2),
            '—' if b is None else f'[{b[0]:.2f}, {b[1]:.2f}]',
            'yes' if r['nees_in_band'] else 'no', _f(r['nees_share'])]) + ' |')
    return '\n'.join(lines) + '\n'


def summary(rows: list[dict[str, Any]]) -> str:
    """Summarise the float64 rows per candidate and noise against the targets.

    MRCLAM: robots with ATE ≤ 1.05 × :data:`TUNED_ATE` and with the NEES share ≥ 0.8;
    synthetic: the mean ATE against ``gate``'s (the filter before the OC default), and the
    smallest NEES share.

    :param rows: the rows of :func:`build`
    :return: markdown
    """
    keys = sorted({(r['candidate'], r['noise']) for r in rows if r['precision'] == 'float64'},
                  key=lambda k: (k[1], k[0]))
    out = ['| candidate | noise | MRCLAM: ATE ≤ 1.05 × tuned | MRCLAM: share ≥ 0.8 | '
           'sim: mean ATE / gate | sim: min share |', '|---|---|---|---|---|---|']
    sim_ref = [r['ate_m'] for r in rows if r['kind'] == 'sim' and r['precision'] == 'float64'
               and r['candidate'] == 'gate' and r['noise'] == 'fitted']
    for cand, noise in keys:
        sel = [r for r in rows if r['precision'] == 'float64' and r['candidate'] == cand
               and r['noise'] == noise]
        mr = [r for r in sel if r['kind'] == 'mrclam']
        sim = [r for r in sel if r['kind'] == 'sim']
        ok_ate = sum(r['ate_m'] <= 1.05 * TUNED_ATE[int(r['world'].split()[-1])] for r in mr)
        ok_nees = sum((r['nees_share'] or 0.0) >= 0.8 for r in mr)
        ratio = (sum(r['ate_m'] for r in sim) / sum(sim_ref)
                 if sim and sim_ref and len(sim) == len(sim_ref) else None)
        out.append(f'| {cand} | {noise} | '
                   + (f'{ok_ate} of {len(mr)}' if mr else '—') + ' | '
                   + (f'{ok_nees} of {len(mr)}' if mr else '—') + ' | '
                   + _f(ratio) + ' | '
                   + (_f(min(r['nees_share'] or 0.0 for r in sim)) if sim else '—') + ' |')
    return '\n'.join(out) + '\n'


def provenance(argv: list[str]) -> str:
    """Return the commit, command and machine lines.

    :param argv: the command's arguments
    :return: markdown lines
    """
    try:
        commit = subprocess.run(['git', 'rev-parse', '--short', 'HEAD'], capture_output=True,
                                text=True, check=False).stdout.strip() or 'unknown'
    except OSError:
        commit = 'unknown'
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path('/proc/cpuinfo').read_text().splitlines():
            if line.startswith('model name'):
                cpu = line.split(':', 1)[1].strip()
                break
    except OSError:
        pass
    return '\n'.join([
        f'- commit: `{commit}`',
        '- command: `python -m ekf_fpga_slam.evaluation.consistency ' + ' '.join(argv) + '`',
        f'- machine: {os.cpu_count()} cores, {cpu} (shared with other jobs)'])


def main(argv: list[str] | None = None) -> int:
    """Build the table.

    :param argv: arguments
    :return: exit status
    """
    args_in = list(sys.argv[1:] if argv is None else argv)
    ap = argparse.ArgumentParser(description=(__doc__ or '').splitlines()[0])
    ap.add_argument('--dataset', type=Path, default=Path('../shared/datasets') / _MRCLAM,
                    help='the MRCLAM_Dataset6 directory (skipped when absent)')
    ap.add_argument('--seeds', type=int, nargs='*', default=[0, 1, 2])
    ap.add_argument('--candidates', nargs='+', default=None, metavar='NAME',
                    help='only these candidates (default: all)')
    ap.add_argument('--robots', type=int, nargs='+', default=[1, 2, 3, 4, 5])
    ap.add_argument('--duration', type=float, default=None,
                    help='seconds of each MRCLAM run (default: all)')
    ap.add_argument('--sim-duration', type=float, default=SimConfig.duration,
                    help='length of the synthetic worlds [s] (default: the sim default)')
    ap.add_argument('--float32', choices=('all', 'default', 'none'), default='all')
    ap.add_argument('--noise', choices=NOISES, nargs='+', default=list(NOISES),
                    help='the noise variants (default: both)')
    ap.add_argument('--out', type=Path, default=Path('docs/results/consistency.md'))
    ap.add_argument('--no-dataset', action='store_true', help='synthetic worlds only')
    ap.add_argument('--odometry-scales', action='store_true',
                    help="only print the odometry error at several scales (MRCLAM)")
    ap.add_argument('--render', type=Path, nargs='+', default=None, metavar='JSON',
                    help='only render the rows of these JSON files (earlier runs)')
    args = ap.parse_args(args_in)
    dataset = args.dataset if (args.dataset / 'Barcodes.dat').is_file() and \
        not args.no_dataset else None
    if args.odometry_scales:
        if dataset is None:
            raise ConfigError(f'--odometry-scales needs the dataset, {str(args.dataset)!r} '
                              'holds none')
        print(odometry_scales(dataset, args.robots, args.duration))
        return 0
    json_out = args.out.with_suffix('.json')
    args.out.parent.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []

    def log(row: dict[str, Any]) -> None:
        rows.append(row)
        print(json.dumps(row), flush=True)
        json_out.write_text(json.dumps(rows, indent=1))

    if args.render:
        for path in args.render:
            rows.extend(json.loads(path.read_text()))
        json_out.write_text(json.dumps(rows, indent=1))
        dataset = args.dataset if any(r['kind'] == 'mrclam' for r in rows) else None
    else:
        build(dataset, args.seeds, args.robots, args.duration, args.float32, log,
              args.sim_duration, args.candidates, tuple(args.noise))
    head = '\n'.join(['# Consistency of the filter candidates', '', provenance(args_in),
                      '- MRCLAM: ' + ('robots ' + ', '.join(map(str, args.robots))
                                      + (f', first {args.duration:g} s' if args.duration
                                         else ', whole runs')
                                      if dataset is not None else 'dataset absent, skipped'),
                      f'- synthetic: seeds {", ".join(map(str, args.seeds))}, '
                      f'{args.sim_duration:g} s each', '',
                      *(['On MRCLAM runs cut to their first seconds the ATE target column '
                         'compares against the whole-run tuned ATE: indicative only.', '']
                        if args.duration else []),
                      '## Targets', '', summary(rows), '## All runs'])
    args.out.write_text(markdown(rows, head))
    print(args.out.read_text())
    return 0


if __name__ == '__main__':
    sys.exit(main())
