"""The MRCLAM Dataset 6 table: every robot through the replayed pipeline and its references.

For each robot: convert the run, replay it through both node processes (float32
accelerator, DDS), run the same cores in-process with a float32 and a float64 accelerator,
run the float64 textbook reference filter, and evaluate all four against the Vicon ground
truth. Writes ``OUT/mrclam.json`` and ``OUT/mrclam.md``; ``make mrclam`` runs it.

Usage: ``python -m ekf_fpga_slam.evaluation.mrclam_table DATASET_DIR --out DIR``
"""
from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import sys
from pathlib import Path
from typing import Any

from ekf_fpga_slam.bags.mrclam import convert
from ekf_fpga_slam.bags.storage import params_path, read_params
from ekf_fpga_slam.bags.streams import read_input_bag
from ekf_fpga_slam.evaluation.evaluate import evaluate, evaluate_bags
from ekf_fpga_slam.evaluation.offline import run_reference
from ekf_fpga_slam.evaluation.pipeline import run_pipeline


def _pose(report: dict[str, Any]) -> dict[str, Any]:
    p = report['pose']
    keys = ('ate_rmse_m', 'heading_rmse_rad', 'nees_mean', 'nees_mean_band_95',
            'nees_mean_band_95_independent_1hz', 'nees_autocorrelation_s', 'nees_share_in_95',
            'max_position_error_m')
    out = {k: p[k] for k in keys}
    if report.get('map'):
        out['landmark_rmse_m'] = report['map']['landmark_rmse_m']
    return out


def robot_row(dataset: Path, robot: int, work: Path, duration: float | None,
              replay: bool) -> dict[str, Any]:
    """Evaluate one robot four ways.

    :param dataset: the MRCLAM_Dataset6 directory
    :param robot: 1..5
    :param work: scratch directory
    :param duration: seconds of the run to use (None: all)
    :param replay: also replay through the node processes
    :return: the row
    """
    bag = work / f'robot{robot}'
    if bag.exists():
        shutil.rmtree(bag)
    convert(dataset, robot, bag, duration=duration)
    data = read_input_bag(bag)
    assert data.truth is not None
    params = read_params(params_path(bag))
    row: dict[str, Any] = {'robot': robot, 'inputs': len(data.odom.stamps) + len(data.frames)}
    ref = run_reference(data, params)
    row['reference_f64'] = _pose(evaluate(ref.estimates, data.truth, data.truth_map,
                                          by_id=True).report)
    for prec in ('float32', 'float64'):
        run = run_pipeline(data, params, precision=prec)
        row[f'inprocess_{prec}'] = _pose(evaluate(run.estimates, data.truth, data.truth_map,
                                                  by_id=True).report)
        row[f'inprocess_{prec}']['host_s'] = run.host_s
    if replay:
        from ekf_fpga_slam.nodes.replay import ReplayConfig, run_replay
        out = work / f'robot{robot}_run'
        for old in (out, out.with_name(out.name + '.logs')):
            if old.exists():
                shutil.rmtree(old)
        res = run_replay(ReplayConfig(bag=bag, out=out, quiet=True, timeout_s=600.0))
        row['replay_f32'] = _pose(evaluate_bags(out, bag).report)
        row['replay_f32'].update(wall_s=res.wall_s, processed=res.processed,
                                 real_time_factor=res.real_time_factor)
    return row


def _fmt(v: Any) -> str:
    return '—' if v is None else (f'{v:.3f}' if isinstance(v, float) else str(v))


def markdown(rows: list[dict[str, Any]]) -> str:
    """Render the table.

    :param rows: robot rows
    :return: markdown text
    """
    head = ('| robot | ATE replay f32 [m] | ATE reference f64 [m] | replay / reference | '
            'ATE in-process f32 | ATE in-process f64 | f32 / f64 − 1 | mean NEES (replay) | '
            'τ [s] | 95 % band | inside | band if 1 Hz independent | inside | '
            'landmark RMSE [m] |')
    lines = [head, '|' + '---|' * 14]
    for r in rows:
        main = r.get('replay_f32') or r['inprocess_float32']
        a32, a64 = r['inprocess_float32']['ate_rmse_m'], r['inprocess_float64']['ate_rmse_m']
        band, band1 = main['nees_mean_band_95'], main['nees_mean_band_95_independent_1hz']
        inside = band is not None and band[0] <= main['nees_mean'] <= band[1]
        inside1 = band1 is not None and band1[0] <= main['nees_mean'] <= band1[1]
        lines.append('| ' + ' | '.join([
            str(r['robot']), _fmt(main['ate_rmse_m']), _fmt(r['reference_f64']['ate_rmse_m']),
            _fmt(main['ate_rmse_m'] / r['reference_f64']['ate_rmse_m']), _fmt(a32), _fmt(a64),
            f'{(a32 / a64 - 1) * 100:+.3f} %', _fmt(main['nees_mean']),
            f"{main['nees_autocorrelation_s']:.0f}" if main['nees_autocorrelation_s'] else '—',
            '—' if band is None else f'[{band[0]:.2f}, {band[1]:.2f}]',
            'yes' if inside else 'no',
            '—' if band1 is None else f'[{band1[0]:.2f}, {band1[1]:.2f}]',
            'yes' if inside1 else 'no', _fmt(main.get('landmark_rmse_m'))]) + ' |')
    return '\n'.join(lines) + '\n'


def main(argv: list[str] | None = None) -> int:
    """Build the table.

    :param argv: arguments
    :return: exit status
    """
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('dataset', type=Path)
    ap.add_argument('--out', type=Path, default=Path('out/mrclam'))
    ap.add_argument('--robots', type=int, nargs='+', default=[1, 2, 3, 4, 5])
    ap.add_argument('--duration', type=float, default=None)
    ap.add_argument('--no-replay', action='store_true')
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    os.environ.setdefault('ROS_DOMAIN_ID', str(random.Random(os.getpid()).randint(1, 100)))
    rows = []
    for robot in args.robots:
        row = robot_row(args.dataset, robot, args.out, args.duration, not args.no_replay)
        rows.append(row)
        print(json.dumps(row), flush=True)
        (args.out / 'mrclam.json').write_text(json.dumps(rows, indent=2))
        (args.out / 'mrclam.md').write_text(markdown(rows))
    print(markdown(rows))
    return 0


if __name__ == '__main__':
    sys.exit(main())
