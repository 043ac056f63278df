"""What saving the reply cache costs a checkpoint: write time, file size, restore time.

Usage::

    .venv/bin/ekf-fpga-slam sim --out /tmp/w40 --landmarks 20 --duration 40 --seed 11 \
        --rate-hz 5 --odom-hz 20
    nice -n 10 .venv/bin/python tools/checkpoint_replies_study.py /tmp/w40 [--delay 2000]

Runs the world in process (``SoftCore`` over an ``Accelerator``), then writes five
synchronous checkpoints of the final state saving no replies and then the newest
``CHECKPOINT_REPLIES``, and restores the last of each; prints one line per case. With
``--delay N`` it also runs the ``checkpoint_delay`` bench (host backend, N landmarks, the
background checkpoint written by the snapshot's thread while requests go on, its reply
cache full) ``--repeats`` times for each case.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from ekf_fpga_slam.accelerator import machine
from ekf_fpga_slam.accelerator.checkpoint import CheckpointDir
from ekf_fpga_slam.accelerator.machine import Accelerator
from ekf_fpga_slam.evaluation.pipeline import (
    feed_input,
    initial_pose,
    input_events,
    load_inputs,
)
from ekf_fpga_slam.parameters import Values, accelerator_config, softcore_config
from ekf_fpga_slam.softcore.core import SoftCore


def main() -> int:
    """Run the world, then time the checkpoints; print the figures."""
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('bag')
    ap.add_argument('--delay', type=int, default=0)
    ap.add_argument('--repeats', type=int, default=2)
    args = ap.parse_args()
    saved = machine.CHECKPOINT_REPLIES
    data, given = load_inputs(Path(args.bag), None)
    cfg = Values(given)
    acc = Accelerator(accelerator_config(cfg), *initial_pose(cfg))
    core = SoftCore(softcore_config(cfg))
    for stamp, kind, k in input_events(data):
        feed_input(core, data, kind, k, stamp)
        core.run_with(acc.handle)
    print(f'{acc.last_applied} requests, {acc.n_features} landmarks')
    for n in (0, machine.CHECKPOINT_REPLIES):
        machine.CHECKPOINT_REPLIES = n
        times, size, d = [], 0, Path()
        for _ in range(5):
            d = Path(tempfile.mkdtemp())
            acc.checkpoints = CheckpointDir(d)
            t = time.perf_counter()
            info = acc.checkpoint()
            times.append(time.perf_counter() - t)
            assert info is not None
            size = info.path.stat().st_size
        t = time.perf_counter()
        Accelerator(accelerator_config(cfg), *initial_pose(cfg), checkpoints=CheckpointDir(d))
        restore = time.perf_counter() - t
        print(f'replies saved {n}: write median {np.median(times) * 1e3:.1f} ms, '
              f'file {size / 1024:.0f} KiB, restore {restore * 1e3:.1f} ms')
    if args.delay:
        from ekf_fpga_slam.bench.checkpoint_delay import checkpoint_delay
        for _ in range(args.repeats):
            for n in (0, saved):
                machine.CHECKPOINT_REPLIES = n
                r = checkpoint_delay(args.delay, Path(tempfile.mkdtemp()), backend='host')
                print(f'delay, replies saved {n}: reply delay {r["reply_delay_s"] * 1e3:.1f} '
                      f'ms, iterations during the write: median '
                      f'{r["median_iteration_during_write_s"] * 1e3:.1f} ms, slowest '
                      f'{r["slowest_iteration_during_write_s"] * 1e3:.1f} ms (without: '
                      f'{r["slowest_iteration_without_s"] * 1e3:.1f} ms), write '
                      f'{r["write_s"]:.2f} s')
    return 0


if __name__ == '__main__':
    sys.exit(main())
