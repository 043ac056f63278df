"""``scan_extractor``: the pole extractor's time per 1080-beam scan."""
from __future__ import annotations

import time
from typing import Any

import numpy as np


def scan_extractor_benchmark(scans: int = 200, seed: int = 0) -> dict[str, Any]:
    """Time the pole extractor on 1080-beam scans of the scan simulator's default world.

    :param scans: scans timed (the first ones of the world)
    :param seed: world seed
    :return: median and p99 seconds per scan, beams, scans, detections per scan
    """
    from ekf_fpga_slam.bags.scan_sim import ScanSimConfig, simulate_scans
    from ekf_fpga_slam.bags.sim import SimConfig
    from ekf_fpga_slam.frontend.extractor import PoleExtractor
    cfg = ScanSimConfig()
    duration = scans / SimConfig.rate_hz + 1.0
    sw = simulate_scans(SimConfig(landmarks=300, duration=duration, seed=seed,
                                  max_range=10.0), cfg)
    ex = PoleExtractor()
    times, found = [], []
    for s in sw.scans[:scans]:
        t = time.perf_counter()
        e = ex.extract(s.scan)
        times.append(time.perf_counter() - t)
        found.append(e.xy.shape[0])
    return {'method': 'PoleExtractor.extract (default configuration) on each scan of a '
                      'simulated 300-pole world with walls and clutter, one thread',
            'beams': cfg.beams, 'scans': len(times),
            'median_s': float(np.median(times)), 'p99_s': float(np.percentile(times, 99)),
            'detections_per_scan': float(np.mean(found))}
