"""The scan front-end's figures: a simulated pole world and (when present) the ACFR car park.

Both run in one process (no DDS): the pole extractor over every scan, then the soft-core and
the accelerator (:func:`~ekf_fpga_slam.evaluation.pipeline.run_pipeline`, host backend), so
the figures are what the node chain computes.

- **Simulated world** (``sim --scan``): share of the poles mapped (a map landmark within
  :data:`MATCH_GATE` of the pole, greedy one-to-one), share of spurious landmarks, ATE; and
  the same world fed with ideal point detections of the poles each scan hits (ids
  stripped): ``ideal`` as the point simulator makes them, the true centre with range and
  bearing noise drawn from the filter's R (params.yaml), the reference of the ATE ratio;
  ``exact``, the true centres without noise, reported beside it. One noise draw is one
  sample of a widely spread ATE (docs/results/scan.md), so the ideal input is also run
  with :data:`IDEAL_DRAWS` independent draws and the ratio is reported against their
  median as well (``ideal_draws``, ``ate_over_ideal_median``).
- **Car park**: beacons mapped within :data:`BEACON_GATE` of their survey, and the landmarks
  farther than that from every beacon (spurious).

``python -m ekf_fpga_slam.evaluation.scan_targets --out DIR [--carpark DIR]`` writes
``DIR/scan_targets.json`` and prints a table.
"""
from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from ekf_fpga_slam.bags.scan_sim import FIT_GATE, ScanSimConfig, simulate_scans
from ekf_fpga_slam.bags.scans import extract_frames, label_frames
from ekf_fpga_slam.bags.sim import SimConfig
from ekf_fpga_slam.bags.streams import DetectionFrame, InputBag, IntArray, LandmarkMap
from ekf_fpga_slam.errors import ConfigError
from ekf_fpga_slam.evaluation.evaluate import ate_rmse, landmark_metrics, pose_metrics
from ekf_fpga_slam.evaluation.pipeline import run_pipeline
from ekf_fpga_slam.models import SensorPose

#: A pole counts as mapped with a landmark within this distance [m].
MATCH_GATE = 1.0
#: A beacon counts as mapped with a landmark within this distance of its survey [m].
BEACON_GATE = 0.5
#: Independent noise draws of the ideal input (the ratio's reference is their median ATE).
IDEAL_DRAWS = 5
#: The simulated world of the targets.
WORLD = SimConfig(landmarks=300, duration=400.0, seed=0, unknown_ids=True, max_range=10.0,
                  rate_hz=10.0, speed=1.5)


def _strip(frames: list[DetectionFrame]) -> list[DetectionFrame]:
    return [replace(f, ids=np.full(f.ids.size, -1, dtype=np.int64)) for f in frames]


def _only(frame: DetectionFrame, ids: IntArray) -> DetectionFrame:
    keep = np.isin(frame.ids, ids)
    return replace(frame, xy=frame.xy[keep], ids=frame.ids[keep])


def _noisy(frames: list[DetectionFrame], range_std: float, bearing_std: float,
           seed: int, draw: int = 0) -> list[DetectionFrame]:
    rng = np.random.default_rng([seed, 2] if draw == 0 else [seed, 2, draw])
    out = []
    for f in frames:
        r = f.ranges + rng.normal(0.0, range_std, f.ids.size)
        b = f.bearings + rng.normal(0.0, bearing_std, f.ids.size)
        out.append(DetectionFrame.from_range_bearing(f.stamp_ns, r, b, f.ids, f.frame_id))
    return out


def _run(data: InputBag, params: dict[str, Any]) -> tuple[Any, float]:
    t = time.perf_counter()
    run = run_pipeline(data, params, backend='host')
    return run, time.perf_counter() - t


def sim_targets(config: SimConfig = WORLD, scan: ScanSimConfig | None = None,
                ideal_draws: int = IDEAL_DRAWS) -> dict[str, Any]:
    """Measure the simulated world's figures.

    :param config: the world
    :param scan: the scanner and scene (None: defaults)
    :param ideal_draws: noise draws of the ideal input, ≥ 1 (the first is ``ideal``)
    :return: the figures
    :raises ConfigError: if ideal_draws < 1
    """
    if ideal_draws < 1:
        raise ConfigError(f'ideal_draws must be >= 1, not {ideal_draws!r}')
    t0 = time.perf_counter()
    sw = simulate_scans(config, scan)
    w = sw.world
    params = sw.params()
    t1 = time.perf_counter()
    frames = extract_frames(sw.scans)
    extract_s = (time.perf_counter() - t1) / max(len(sw.scans), 1)
    out: dict[str, Any] = {'world': {'poles': config.landmarks, 'seed': config.seed,
                                     'scans': len(sw.scans), 'walls': int(sw.walls.shape[0]),
                                     'loop_m': w.loop_length, 'laps': w.laps,
                                     'simulate_s': t1 - t0},
                           'params': params, 'extract_s_per_scan': extract_s}
    assert w.truth is not None
    exact = _strip(sw.ideal_frames)
    ideal = _noisy(exact, params['range_std'], params['bearing_std'], config.seed)
    # the same, restricted per scan to the poles the extractor found (within FIT_GATE)
    sensor = SensorPose(w.config.sensor_x, w.config.sensor_y, w.config.sensor_yaw)
    found = label_frames(frames, w.truth, w.truth_map, sensor, FIT_GATE)
    detected = _strip([_only(f, g.ids[g.ids >= 0]) for f, g in
                       zip(sw.ideal_frames, found, strict=True)])
    ideal_detected = _noisy(detected, params['range_std'], params['bearing_std'], config.seed)
    for name, fr in (('scan', frames), ('ideal', ideal), ('ideal_detected', ideal_detected),
                     ('exact', exact)):
        run, wall = _run(InputBag(w.odom, fr, w.truth, None), params)
        est = run.estimates
        lm = landmark_metrics(est.final_map, w.truth_map, by_id=False, gate=MATCH_GATE)
        pm = pose_metrics(est.poses, w.truth)
        out[name] = {'ate_m': ate_rmse(pm.errors), 'map': lm, 'pipeline_s': wall,
                     'detections_per_scan': float(np.mean([f.ids.size for f in fr]))}
    draws = [out['ideal']]
    for k in range(1, ideal_draws):
        fr = _noisy(exact, params['range_std'], params['bearing_std'], config.seed, k)
        run, wall = _run(InputBag(w.odom, fr, w.truth, None), params)
        lm = landmark_metrics(run.estimates.final_map, w.truth_map, by_id=False,
                              gate=MATCH_GATE)
        draws.append({'ate_m': ate_rmse(pose_metrics(run.estimates.poses, w.truth).errors),
                      'map': lm, 'pipeline_s': wall})
    out['ideal_draws'] = [{'ate_m': d['ate_m'], 'truth_coverage': d['map']['truth_coverage'],
                           'spurious_share': d['map']['spurious_share']} for d in draws]
    median = float(np.median([d['ate_m'] for d in draws]))
    out['ideal_median_ate_m'] = median
    s, i = out['scan'], out['ideal']
    out['targets'] = {
        'poles_mapped_share': _row(s['map']['truth_coverage'], '>= 0.95',
                                   (s['map']['truth_coverage'] or 0) >= 0.95),
        'spurious_share': _row(s['map']['spurious_share'], '<= 0.02',
                               (s['map']['spurious_share'] or 0) <= 0.02),
        'ate_over_ideal': _row(s['ate_m'] / i['ate_m'] if i['ate_m'] else None, '<= 1.2',
                               i['ate_m'] > 0 and s['ate_m'] / i['ate_m'] <= 1.2),
    }
    out['targets']['ate_over_ideal_median'] = _row(
        s['ate_m'] / median if median else None, '<= 1.2', median > 0
        and s['ate_m'] / median <= 1.2)
    out['ate_over_exact'] = s['ate_m'] / out['exact']['ate_m'] if out['exact']['ate_m'] else None
    d = out['ideal_detected']
    out['ate_over_ideal_detected'] = s['ate_m'] / d['ate_m'] if d['ate_m'] else None
    return out


def _row(value: Any, target: str, met: bool) -> dict[str, Any]:
    return {'value': value, 'target': target, 'met': bool(met)}


def beacon_figures(final_map: LandmarkMap, beacons: LandmarkMap,
                   gate: float = BEACON_GATE) -> dict[str, Any]:
    """Beacons mapped within ``gate`` and landmarks farther than ``gate`` from every beacon.

    :param final_map: the estimated map
    :param beacons: the surveyed beacons
    :param gate: distance [m]
    :return: beacons, landmarks, beacons_mapped, spurious, errors_m (per mapped beacon)
    """
    if len(final_map) == 0:
        return {'beacons': len(beacons), 'landmarks': 0, 'beacons_mapped': 0, 'spurious': 0,
                'errors_m': []}
    d, _ = cKDTree(final_map.xy).query(beacons.xy)
    d_lm, _ = cKDTree(beacons.xy).query(final_map.xy)
    return {'beacons': len(beacons), 'landmarks': len(final_map),
            'beacons_mapped': int(np.sum(d <= gate)), 'spurious': int(np.sum(d_lm > gate)),
            'errors_m': [float(x) for x in d]}


def carpark_targets(dataset_dir: str | Path) -> dict[str, Any]:
    """Measure the car park figures.

    :param dataset_dir: the ACFR_CarPark directory
    :return: the figures
    """
    from ekf_fpga_slam.bags.carpark import load_carpark
    run = load_carpark(dataset_dir)
    frames = extract_frames(run.scans, run.extractor_config())
    gps = run.data.truth
    assert gps is not None and run.data.truth_map is not None
    pr, wall = _run(InputBag(run.data.odom, frames, gps, None), run.filter_params())
    est = pr.estimates
    fig = beacon_figures(est.final_map, run.data.truth_map)
    pm = pose_metrics(est.poses, gps)
    out = {'params': run.params, 'figures': fig, 'ate_vs_gps_m': ate_rmse(pm.errors),
           'pipeline_s': wall,
           'detections_per_scan': float(np.mean([f.ids.size for f in frames]))}
    out['targets'] = {
        'beacons_mapped_within_0.5m': _row(fig['beacons_mapped'], '>= 13',
                                           fig['beacons_mapped'] >= 13),
        'spurious_landmarks': _row(fig['spurious'], '<= 3', fig['spurious'] <= 3),
    }
    return out


def _table(out: dict[str, Any]) -> str:
    lines = []
    for part in ('sim', 'carpark'):
        if part not in out:
            continue
        for k, v in out[part]['targets'].items():
            val = v['value']
            txt = f'{val:.4g}' if isinstance(val, float) else str(val)
            lines.append(f'{part:8s} {k:28s} {txt:>10s}  {v["target"]:8s} '
                         f'{"met" if v["met"] else "NOT met"}')
    return '\n'.join(lines)


def main(argv: list[str] | None = None) -> int:
    """Run the study.

    :param argv: command line
    :return: exit status 0
    """
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('--out', required=True)
    p.add_argument('--carpark', default=None, help='the ACFR_CarPark directory')
    p.add_argument('--seed', type=int, default=WORLD.seed)
    p.add_argument('--no-sim', action='store_true')
    p.add_argument('--ideal-draws', type=int, default=IDEAL_DRAWS,
                   help='noise draws of the ideal input (the reference is their median)')
    a = p.parse_args(argv)
    out: dict[str, Any] = {}
    if not a.no_sim:
        out['sim'] = sim_targets(replace(WORLD, seed=a.seed), ideal_draws=a.ideal_draws)
    if a.carpark:
        out['carpark'] = carpark_targets(a.carpark)
    d = Path(a.out)
    d.mkdir(parents=True, exist_ok=True)
    (d / 'scan_targets.json').write_text(json.dumps(out, indent=1, default=float))
    print(_table(out))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
