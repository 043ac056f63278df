"""How often, and from how far apart, each mapped landmark is seen: true ones against spurious.

Runs the in-process pipeline (host backend) on the ACFR car park and/or simulated scan
worlds, then, for every landmark of the final map, takes the scans with a detection within
``GATE`` of it (detections placed in ``map`` at the run's own pose estimate, interpolated to
the scan's stamp): the number of such scans, the distance the robot travelled between the
first and the last of them (along its estimated path) and the spread of the viewing
directions (largest angle between two lines of sight, from the landmark). A landmark is
*true* when a surveyed beacon / pole lies within the evaluation gate of it.

``python tools/landmark_sightings_study.py --carpark ../shared/datasets/ACFR_CarPark
--seeds 0 1 2`` prints the quantiles per class.
"""
from __future__ import annotations

import argparse
from dataclasses import replace
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from ekf_fpga_slam.bags.scans import extract_frames, to_map
from ekf_fpga_slam.bags.streams import InputBag
from ekf_fpga_slam.evaluation.interpolate import interpolate_poses
from ekf_fpga_slam.evaluation.pipeline import run_pipeline
from ekf_fpga_slam.evaluation.scan_targets import BEACON_GATE, MATCH_GATE, WORLD
from ekf_fpga_slam.models import SensorPose

GATE = 0.5


def set_gate(g: float) -> None:
    """Set the sighting gate [m]."""
    global GATE
    GATE = g


def sightings(frames: list[Any], est: Any, sensor: SensorPose, truth_xy: np.ndarray,
              gate_true: float) -> list[dict[str, Any]]:
    """Per final landmark: scans seen, distance travelled between first and last, spread."""
    lm = est.final_map.xy
    stamps = np.asarray([f.stamp_ns for f in frames], dtype=np.int64)
    poses, _ = interpolate_poses(est.poses, stamps)
    step = np.r_[0.0, np.hypot(*np.diff(poses[:, :2], axis=0).T)]
    odo = np.cumsum(step)
    tree = cKDTree(lm)
    seen: list[list[int]] = [[] for _ in range(lm.shape[0])]
    for k, (f, p) in enumerate(zip(frames, poses, strict=True)):
        if f.xy.shape[0] == 0:
            continue
        d, j = tree.query(to_map(f.xy, p, sensor))
        for jj in set(np.asarray(j)[d <= GATE].tolist()):
            seen[jj].append(k)
    d_true, _ = cKDTree(truth_xy).query(lm)
    out = []
    for i, ks in enumerate(seen):
        if ks:
            a = np.arctan2(poses[ks, 1] - lm[i, 1], poses[ks, 0] - lm[i, 0])
            spread = float(np.ptp(np.unwrap(np.sort(a)))) if len(ks) > 1 else 0.0
            travel = float(odo[ks[-1]] - odo[ks[0]])
        else:
            spread = travel = 0.0
        out.append({'true': bool(d_true[i] <= gate_true), 'scans': len(ks), 'travel_m': travel,
                    'spread_rad': spread, 'per_m': len(ks) / max(travel, 1e-9)})
    return out


def summary(name: str, rows: list[dict[str, Any]]) -> None:
    """Print quantiles of each figure for true and spurious landmarks."""
    for cls in (True, False):
        sel = [r for r in rows if r['true'] is cls]
        if not sel:
            print(f'{name} {"true" if cls else "spurious"}: none')
            continue
        parts = []
        for key in ('scans', 'travel_m', 'spread_rad'):
            v = np.asarray([r[key] for r in sel])
            parts.append(f'{key} min {v.min():.3g} p5 {np.percentile(v, 5):.3g} '
                         f'med {np.median(v):.3g} max {v.max():.3g}')
        print(f'{name} {"true" if cls else "spurious"} ({len(sel)}): ' + '; '.join(parts))
    sp = [r for r in rows if not r['true']]
    if sp:
        print('  spurious rows:', [(r['scans'], round(r['travel_m'], 1),
                                    round(r['spread_rad'], 2)) for r in sp])


def main() -> None:
    """Run the worlds asked for."""
    p = argparse.ArgumentParser()
    p.add_argument('--carpark', default=None)
    p.add_argument('--seeds', type=int, nargs='*', default=[])
    p.add_argument('--gate', type=float, default=GATE)
    a = p.parse_args()
    set_gate(a.gate)
    if a.carpark:
        from ekf_fpga_slam.bags.carpark import LASER_X, LASER_Y, load_carpark
        run = load_carpark(a.carpark)
        frames = extract_frames(run.scans, run.extractor_config())
        gps = run.data.truth
        pr = run_pipeline(InputBag(run.data.odom, frames, gps, None), run.filter_params(),
                          backend='host')
        assert run.data.truth_map is not None
        summary('carpark', sightings(frames, pr.estimates, SensorPose(LASER_X, LASER_Y, 0.0),
                                     run.data.truth_map.xy, BEACON_GATE))
    for seed in a.seeds:
        from ekf_fpga_slam.bags.scan_sim import simulate_scans
        sw = simulate_scans(replace(WORLD, seed=seed))
        w = sw.world
        frames = extract_frames(sw.scans)
        pr = run_pipeline(InputBag(w.odom, frames, w.truth, None), sw.params(), backend='host')
        sensor = SensorPose(w.config.sensor_x, w.config.sensor_y, w.config.sensor_yaw)
        summary(f'scan seed {seed}', sightings(frames, pr.estimates, sensor, w.truth_map.xy,
                                               MATCH_GATE))


if __name__ == '__main__':
    main()
