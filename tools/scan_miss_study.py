"""Where the pole extractor's misses come from, on the simulated scan world.

For every scan and every pole a beam hits within range (the ideal detections), the pole is
*found* when an extractor detection lies within ``FIT_GATE`` of its true centre; a missed
pole is put in one class, from the noise-free ray cast (which beam hit which object):

- ``no_return``: none of its beams returned (missed returns, clutter);
- ``merged_pole`` / ``merged_wall``: its beams lie in a segment that also holds beams of
  another pole / of a wall;
- otherwise the rejection reason of the segment holding most of its returned beams
  (``few_beams``, ``scan_edge``, ``occluded``, ``max_range``, ``size``), or ``kept_far``
  when that segment was kept but its centre is farther than the gate.

``python tools/scan_miss_study.py --seeds 0 1 2`` prints one table per seed.
"""
from __future__ import annotations

import argparse
from collections import Counter
from dataclasses import replace
from typing import Any

import numpy as np

import ekf_fpga_slam.bags.scan_sim as scan_sim
from ekf_fpga_slam.bags.scan_sim import FIT_GATE, simulate_scans
from ekf_fpga_slam.evaluation.scan_targets import WORLD
from ekf_fpga_slam.frontend.extractor import PoleExtractor

#: A detection farther than this from the nearest pole is counted as loose [m].
LOOSE = 0.1


def run(seed: int, duration: float) -> dict[str, Any]:
    """Classify the misses of one seed's world."""
    casts: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    orig = scan_sim.cast

    def spy(origin: Any, angles: Any, centres: Any, radii: Any, walls: Any) -> Any:
        r, hit = orig(origin, angles, centres, radii, walls)
        casts.append((centres.copy(), hit.copy(), r.copy()))
        return r, hit

    scan_sim.cast = spy
    try:
        sw = simulate_scans(replace(WORLD, seed=seed, duration=duration))
    finally:
        scan_sim.cast = orig
    lm = sw.world.truth_map.xy
    key = {(float(x), float(y)): k for k, (x, y) in enumerate(lm.tolist())}
    ex = PoleExtractor()
    cls: Counter[str] = Counter()
    beams_missed: Counter[int] = Counter()
    range_missed: list[float] = []
    hits = found = spurious = detections = loose = 0
    for s, ideal, (centres, hit, r0) in zip(sw.scans, sw.ideal_frames, casts, strict=True):
        pid = np.array([key[(float(x), float(y))] for x, y in centres.tolist()] or [],
                       dtype=np.int64)
        owner = np.where(hit >= 0, pid[np.maximum(hit, 0)] if pid.size else -1, -1)
        wall = (hit < 0) & np.isfinite(r0) & (r0 <= s.scan.range_max)
        owner = np.where(wall, -2, owner)                 # -2: wall, -1: nothing
        ra = s.scan.ranges
        ok = np.isfinite(ra) & (np.abs(ra - r0) < 0.1)
        seg = ex.segments(s.scan)
        e = ex.extract(s.scan)
        ids = sw.world.truth_map.ids
        detections += e.xy.shape[0]
        if e.xy.shape[0]:
            if ideal.xy.shape[0]:
                gap = np.hypot(e.xy[:, None, 0] - ideal.xy[None, :, 0],
                               e.xy[:, None, 1] - ideal.xy[None, :, 1]).min(axis=1)
                spurious += int(np.sum(gap > FIT_GATE))
                loose += int(np.sum((gap > LOOSE) & (gap <= FIT_GATE)))
            else:
                spurious += e.xy.shape[0]
        for j, p in zip(ideal.ids.tolist(), ideal.xy, strict=True):
            k = int(np.flatnonzero(ids == j)[0])
            hits += 1
            if e.xy.shape[0] and np.min(np.hypot(*(e.xy - p).T)) <= FIT_GATE:
                found += 1
                continue
            mine = np.flatnonzero((owner == k) & (r0 <= s.scan.range_max))
            beams_missed[min(mine.size, 6)] += 1
            range_missed.append(float(np.hypot(*p)))
            back = mine[ok[mine]]
            if back.size == 0:
                cls['no_return'] += 1
                continue
            inside = (seg.first[:, None] <= back) & (back <= seg.last[:, None])
            g = int(np.argmax(inside.sum(axis=1)))
            lo, hi = int(seg.first[g]), int(seg.last[g])
            others = set(owner[lo:hi + 1][ok[lo:hi + 1]].tolist()) - {k, -1}
            if -2 in others:
                cls['merged_wall'] += 1
            elif others:
                cls['merged_pole'] += 1
            elif seg.reason[g] < 0:
                cls['kept_far'] += 1
            else:
                cls[seg.reason_names[int(seg.reason[g])]] += 1
    return {'seed': seed, 'scans': len(sw.scans), 'hits': hits, 'found': found,
            'detections': detections, 'spurious': spurious, 'loose': loose,
            'classes': dict(cls), 'beams_of_missed': dict(sorted(beams_missed.items())),
            'range_missed_quartiles': np.percentile(range_missed, [25, 50, 75]).tolist()
            if range_missed else []}


def main() -> None:
    """Print the classes per seed."""
    p = argparse.ArgumentParser()
    p.add_argument('--seeds', type=int, nargs='+', default=[0])
    p.add_argument('--duration', type=float, default=WORLD.duration)
    a = p.parse_args()
    for seed in a.seeds:
        out = run(seed, a.duration)
        miss = out['hits'] - out['found']
        print(f"seed {seed}: {out['scans']} scans, {out['hits']} pole sightings, "
              f"{out['found']} found ({out['found'] / out['hits']:.1%}), {miss} missed; "
              f"{out['detections']} detections, {out['spurious']} farther than "
              f"{FIT_GATE} m from every pole hit, {out['loose']} {LOOSE}-{FIT_GATE} m")
        for c, n in sorted(out['classes'].items(), key=lambda t: -t[1]):
            print(f'  {c:12s} {n:6d}  {n / miss:6.1%} of misses  {n / out["hits"]:6.2%} of all')
        print(f"  beams on missed poles (6 = 6+): {out['beams_of_missed']}")
        print(f"  range of missed poles, quartiles: "
              f"{[round(x, 2) for x in out['range_missed_quartiles']]}")


if __name__ == '__main__':
    main()
