#!/usr/bin/env python3
"""Host time per frame on the emulate backend, a pass per update against a pass per frame.

For each (n, k), two :class:`~ekf_fpga_slam.bench.iteration.IterationBench` (``fuse=1`` and
the default) are built side by side at n landmarks and timed alternately (``--rounds``
rounds of ``--frames`` frames each, after one warm-up frame); prints one JSON line per
(n, k): the median wall and CPU time of a frame (its pass included) for each, and the load
average.

Usage::

    nice -n 10 .venv/bin/python tools/emulate_frame_time.py --sizes 1000 3000 --k 8 16
"""
from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

from ekf_fpga_slam.bench.iteration import IterationBench


def measure(n: int, k: int, rounds: int, frames: int) -> dict[str, object]:
    """Time frames of k updates at n landmarks with one pass per update and per frame.

    :param n: landmarks
    :param k: updates per frame
    :param rounds: alternations of the two
    :param frames: frames per round and configuration
    :return: the JSON row
    """
    benches = {'per_update': IterationBench('emulate', n, updates=k, fuse=1),
               'per_frame': IterationBench('emulate', n, updates=k)}
    for b in benches.values():
        b.resize(n)
        b.iteration()
    wall: dict[str, list[float]] = {name: [] for name in benches}
    cpu: dict[str, list[float]] = {name: [] for name in benches}
    for _ in range(rounds):
        for name, b in benches.items():
            for _ in range(frames):
                c0, w0 = time.process_time(), time.perf_counter()
                b.iteration()
                wall[name].append(time.perf_counter() - w0)
                cpu[name].append(time.process_time() - c0)
    row: dict[str, object] = {'n': n, 'k': k}
    for name in benches:
        row[f'{name}_wall_ms'] = round(float(np.median(wall[name])) * 1e3, 1)
        row[f'{name}_cpu_ms'] = round(float(np.median(cpu[name])) * 1e3, 1)
    row['load_average'] = [round(x, 2) for x in os.getloadavg()]
    return row


def main() -> None:
    """Parse the arguments and print the rows."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--sizes', type=int, nargs='+', default=[1000, 3000])
    ap.add_argument('--k', type=int, nargs='+', default=[8, 16])
    ap.add_argument('--rounds', type=int, default=3)
    ap.add_argument('--frames', type=int, default=3)
    a = ap.parse_args()
    for n in a.sizes:
        for k in a.k:
            print(json.dumps(measure(n, k, a.rounds, a.frames)), flush=True)


if __name__ == '__main__':
    main()
