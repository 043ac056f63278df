#!/usr/bin/env python3
"""Compare the accelerator's functional backends on simulated worlds (a study script).

``run``: each (backend, precision) over a bag with :func:`run_pipeline`, evaluated against the
bag's truth; prints one JSON line per run (ATE, landmark RMSE, NEES share, wall time).

``lockstep``: two configurations driven over the same inputs side by side, one input at a
time; prints, every ``--every`` inputs and at the first input where they separate by more
than ``--tol`` metres, the pose difference and the largest relative difference of
Σ_vv, so that the first operation where two backends part beyond rounding can be found.

Usage::

    nice -n 10 .venv/bin/python tools/backend_study.py run BAG --capacity 2100 \
        --config emulate:float32 --config host:float32 --config host:float64
    nice -n 10 .venv/bin/python tools/backend_study.py lockstep BAG --capacity 2100 \
        --config emulate:float32 --config host:float32

A configuration is ``backend:precision[:accumulator[:registers]]``; the last two are the
emulate backend's arithmetic options, e.g. ``emulate:float32:float64:float64``.
"""
from __future__ import annotations

import argparse
import json
import math
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from ekf_fpga_slam.accelerator.machine import Accelerator
from ekf_fpga_slam.bags.storage import params_path, read_params
from ekf_fpga_slam.bags.streams import read_input_bag
from ekf_fpga_slam.evaluation.evaluate import evaluate
from ekf_fpga_slam.evaluation.pipeline import (
    feed_input,
    health_record,
    input_events,
    run_pipeline,
)
from ekf_fpga_slam.parameters import Values, accelerator_config, initial_pose, softcore_config
from ekf_fpga_slam.softcore.core import SoftCore


def _config(text: str) -> dict[str, str]:
    """Parse ``backend:precision[:accumulator[:registers]]`` (the last two: emulate's)."""
    parts = text.split(':')
    out = {'backend': parts[0], 'precision': parts[1] if len(parts) > 1 else 'float32'}
    out.update(zip(('accumulator', 'registers'), parts[2:4], strict=False))
    return out


def _params(pairs: list[str]) -> dict[str, Any]:
    """Parse ``--param NAME=VALUE`` overrides (numbers as float, else text)."""
    out: dict[str, Any] = {}
    for text in pairs:
        name, _, value = text.partition('=')
        try:
            out[name] = float(value)
        except ValueError:
            out[name] = value
    return out


def cmd_run(args: argparse.Namespace) -> int:
    """Run each configuration with run_pipeline and print its figures (one JSON line)."""
    data = read_input_bag(args.bag)
    params = read_params(params_path(args.bag))
    assert data.truth is not None
    for text in args.config:
        over: dict[str, Any] = {**_config(text), 'capacity': args.capacity,
                                **_params(args.param)}
        if args.duration:
            data_cut = _cut(data, args.duration)
        else:
            data_cut = data
        run = run_pipeline(data_cut, params, **over)
        ev = evaluate(run.estimates, data.truth, data.truth_map, by_id=True)
        p, m = ev.report['pose'], ev.report['map'] or {}
        out = {'bag': str(args.bag), **over, 'ate_m': p['ate_rmse_m'],
               'landmark_rmse_m': m.get('landmark_rmse_m'),
               'nees_share_in_95': p['nees_share_in_95'], 'nees_mean': p['nees_mean'],
               'wall_s': run.host_s, 'accelerator_s': run.accelerator_s, 'ops': run.ops,
               'breakdown': ev.report.get('breakdown')}
        print(json.dumps(out), flush=True)
    return 0


def _cut(data: Any, duration: float) -> Any:
    from dataclasses import replace

    t0 = int(data.odom.stamps[0])
    end = t0 + int(duration * 1e9)
    keep = data.odom.stamps <= end
    odom = replace(data.odom, **{f: getattr(data.odom, f)[keep]
                                 for f in ('stamps', 'v', 'omega')})
    frames = [f for f in data.frames if int(f.stamp_ns) <= end]
    return replace(data, odom=odom, frames=frames)


class _Side:
    """One soft-core + accelerator pair, fed one input at a time."""

    def __init__(self, params: dict[str, Any], over: dict[str, Any]) -> None:
        cfg = Values({**params, **over})
        self.core = SoftCore(softcore_config(cfg))
        self.acc = Accelerator(accelerator_config(cfg), *initial_pose(cfg))
        self.ops: list[str] = []

    def feed(self, data: Any, kind: int, k: int, stamp: int) -> None:
        feed_input(self.core, data, kind, k, stamp)
        self.ops = []
        while (req := self.core.next_request()) is not None:
            reply = self.acc.handle(req)
            self.ops.append(f'{type(req.op).__name__}:{reply.status.name}')
            self.core.on_reply(reply)


def cmd_lockstep(args: argparse.Namespace) -> int:
    """Drive two configurations side by side and print where they separate."""
    data = read_input_bag(args.bag)
    params = read_params(params_path(args.bag))
    if args.duration:
        data = _cut(data, args.duration)
    a, b = (_Side(params, {**_config(c), 'capacity': args.capacity, **_params(args.param)})
            for c in args.config)
    worst = 0.0
    t0 = time.perf_counter()
    for n, (stamp, kind, k) in enumerate(input_events(data)):
        a.feed(data, kind, k, stamp)
        b.feed(data, kind, k, stamp)
        dp = float(np.hypot(*(a.core.mu_v[:2] - b.core.mu_v[:2])))
        dth = abs(math.remainder(float(a.core.mu_v[2] - b.core.mu_v[2]), math.tau))
        Pa, Pb = a.core.Sigma_vv, b.core.Sigma_vv
        dP = float(np.abs(Pa - Pb).max() / max(np.abs(Pb).max(), 1e-300))
        first = dp > args.tol and worst <= args.tol
        worst = max(worst, dp)
        if first or n % args.every == 0 or a.ops != b.ops:
            t = (stamp - int(data.odom.stamps[0])) * 1e-9
            print(json.dumps({'input': n, 't': round(t, 3), 'kind': 'frame' if kind else 'odom',
                              'dpos_m': dp, 'dyaw_rad': dth, 'dSvv_rel': dP,
                              'n_a': a.acc.n_features, 'n_b': b.acc.n_features,
                              'ops_a': a.ops if a.ops != b.ops or first else len(a.ops),
                              'ops_b': b.ops if a.ops != b.ops or first else len(b.ops),
                              'wall_s': round(time.perf_counter() - t0, 1)}), flush=True)
        if a.ops != b.ops and args.stop_on_ops:
            return 1
    return 0


def cmd_trace(args: argparse.Namespace) -> int:
    """One configuration, the loop of run_pipeline, with its error to the truth every N inputs."""
    from ekf_fpga_slam.bags.streams import Estimates, LandmarkMap, PoseSeries
    from ekf_fpga_slam.evaluation.interpolate import interpolate_poses
    from ekf_fpga_slam.protocol import Predict, Update

    data = read_input_bag(args.bag)
    params = read_params(params_path(args.bag))
    if args.duration:
        data = _cut(data, args.duration)
    assert data.truth is not None
    over = {**_config(args.config[0]), 'capacity': args.capacity, **_params(args.param)}
    side = _Side(params, over)
    core, acc = side.core, side.acc
    stamps: list[int] = []
    poses: list[np.ndarray] = []
    covs: list[np.ndarray] = []
    t0 = time.perf_counter()
    t_start = int(data.odom.stamps[0])
    for n, (stamp, kind, k) in enumerate(input_events(data)):
        feed_input(core, data, kind, k, stamp)
        while (req := core.next_request()) is not None:
            reply = acc.handle(req)
            core.on_reply(reply)
            if reply.ok and isinstance(req.op, Predict | Update):
                stamps.append(req.stamp_ns)
                poses.append(core.mu_v.copy())
                covs.append(core.Sigma_vv.copy())
        if n % args.every == 0:
            gt, ok = interpolate_poses(data.truth, np.array([stamp], dtype=np.int64))
            err = float(np.hypot(*(core.mu_v[:2] - gt[0, :2]))) if ok[0] else math.nan
            sd = np.sqrt(np.diag(core.Sigma_vv))
            print(json.dumps({'input': n, 't': round((stamp - t_start) * 1e-9, 2),
                              'pos_err_m': err, 'sd': sd.tolist(), 'n': acc.n_features,
                              'health_problems': acc.health.stats.problems,
                              'wall_s': round(time.perf_counter() - t0, 1)}), flush=True)
    host_s = time.perf_counter() - t0
    ids, xy, cov = acc.landmarks()
    est = Estimates(
        poses=PoseSeries(np.array(stamps, dtype=np.int64), np.array(poses).reshape(-1, 3),
                         np.array(covs).reshape(-1, 3, 3)),
        final_map=LandmarkMap(np.asarray(ids, dtype=np.int64), np.asarray(xy, dtype=float),
                              np.asarray(cov, dtype=float)),
        diagnostics=[health_record(acc, stamps[-1] if stamps else 0)])
    ev = evaluate(est, data.truth, data.truth_map, by_id=True)
    p, m = ev.report['pose'], ev.report['map'] or {}
    print(json.dumps({'bag': str(args.bag), **over, 'duration': args.duration,
                      'ate_m': p['ate_rmse_m'], 'landmark_rmse_m': m.get('landmark_rmse_m'),
                      'nees_share_in_95': p['nees_share_in_95'], 'nees_mean': p['nees_mean'],
                      'wall_s': host_s, 'breakdown': ev.report.get('breakdown'),
                      'health': acc.health.stats.values()}), flush=True)
    if args.save:
        np.savez(args.save, stamps=np.array(stamps), poses=np.array(poses),
                 covs=np.array(covs), ids=ids, xy=xy)
    return 0


def machine() -> str:
    """Return the machine description the results table names."""
    cpu = ''
    try:
        cpu = next(ln.split(':', 1)[1].strip()
                   for ln in subprocess.run(['lscpu'], capture_output=True, text=True,
                                            check=False).stdout.splitlines()
                   if ln.startswith('Model name'))
    except StopIteration:
        pass
    import os
    return f'{platform.machine()} {cpu}, {os.cpu_count()} CPUs, Python {platform.python_version()}'


def main(argv: list[str] | None = None) -> int:
    """Parse the arguments and run a sub-command."""
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    sub = ap.add_subparsers(dest='cmd', required=True)
    for name in ('run', 'lockstep', 'trace'):
        p = sub.add_parser(name)
        p.add_argument('bag', type=Path)
        p.add_argument('--capacity', type=int, default=2100)
        p.add_argument('--config', action='append', required=True,
                       help='backend:precision[:accumulator[:registers]], e.g. emulate:float32 or '
                       'emulate:float32:float64:float64 (repeat)')
        p.add_argument('--duration', type=float, default=0.0, help='cut the inputs [s]')
        p.add_argument('--param', action='append', default=[],
                       help='node parameter override NAME=VALUE (repeat)')
        if name == 'trace':
            p.add_argument('--every', type=int, default=1000)
            p.add_argument('--save', type=Path, default=None)
        if name == 'lockstep':
            p.add_argument('--tol', type=float, default=1e-3)
            p.add_argument('--every', type=int, default=500)
            p.add_argument('--stop-on-ops', action='store_true')
    sub.add_parser('machine')
    args = ap.parse_args(argv)
    if args.cmd == 'machine':
        print(machine())
        return 0
    return {'run': cmd_run, 'lockstep': cmd_lockstep, 'trace': cmd_trace}[args.cmd](args)


if __name__ == '__main__':
    sys.exit(main())
