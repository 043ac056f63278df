r"""Time one covariance pass of the host backend's C kernel (a study script).

Usage, from the repository root::

    .venv/bin/python tools/host_pass_study.py D RANKS REPS    # e.g. 24000 2,16 5

D is the state dimension (3 + 2·n; n = 12,000 landmarks is about 24,000), RANKS the
downdate ranks to time (2 per detection: one detection 2, a frame of 8 detections 16),
REPS the passes timed per rank. For 1 and 2 threads it prints the median and minimum wall
time, the median CPU time, the multiply-add rate of the fastest pass and the load average
(the figures of docs/results/performance.md).
"""
from __future__ import annotations

import os
import sys
import time

import numpy as np

from ekf_fpga_slam.accelerator.host_kernels import Downdater, PanelLayout


def main(d: int, ranks: list[int], reps: int) -> None:
    """Time ``reps`` passes of each rank on a float32 triangle of dimension d.

    :param d: state dimension
    :param ranks: downdate ranks
    :param reps: passes per rank
    """
    lay = PanelLayout(d)
    S = np.ones(lay.size, np.float32)
    rng = np.random.default_rng(0)
    tri = d * (d + 1) / 2
    for threads in (1, 2):
        kernel = Downdater(lay, np.dtype(np.float32), 'c', threads)
        for r in ranks:
            L = (rng.standard_normal((r, d)) * 1e-3).astype(np.float32)
            wall, cpu = [], []
            for _ in range(reps):
                t, c = time.perf_counter(), time.process_time()
                kernel(S, d, L)
                wall.append(time.perf_counter() - t)
                cpu.append(time.process_time() - c)
            print(f'threads={threads} d={d} r={r} wall median {np.median(wall) * 1e3:.1f} ms '
                  f'min {min(wall) * 1e3:.1f} ms cpu median {np.median(cpu) * 1e3:.1f} ms '
                  f'G multiply-adds/s (fastest) {tri * r / min(wall) / 1e9:.1f} '
                  f'load {os.getloadavg()[0]:.2f}', flush=True)
        kernel.close()


if __name__ == '__main__':
    main(int(sys.argv[1]), [int(x) for x in sys.argv[2].split(',')], int(sys.argv[3]))
