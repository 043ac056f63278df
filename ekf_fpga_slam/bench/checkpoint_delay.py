"""``checkpoint_delay``: how much a checkpoint being written delays the replies.

At n landmarks (host backend, the node's background writer: a forked copy-on-write child).
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from ekf_fpga_slam.bench.common import REPEATS
from ekf_fpga_slam.bench.iteration import IterationBench


def checkpoint_delay(n: int, workdir: Path, repeats: int = REPEATS) -> dict[str, Any]:
    """Measure the reply delay while a background checkpoint is written at n landmarks.

    The accelerator node sends a reply, then starts the due checkpoint
    (``Accelerator.background_checkpoint``: wait for the pass in flight, fork a writer), and
    handles the next requests while the child writes. The delay of a reply is therefore the
    start call plus what the writer costs the iterations that run meanwhile (copy-on-write
    page copies on the parent's first writes to the covariance, disk and CPU contention):
    ``reply_delay_s`` = start call + (slowest iteration during the write − the median
    iteration without a checkpoint).

    :param n: landmarks (host backend, float32)
    :param workdir: where the checkpoint is written
    :param repeats: iterations for the median without a checkpoint
    :return: the figures, with ``method``
    """
    from ekf_fpga_slam.accelerator.checkpoint import CheckpointDir
    bench = IterationBench('host', n)
    bench.resize(n)
    acc = bench.accel
    acc.checkpoints = CheckpointDir(workdir, keep=1)
    acc.checkpoint_in_background = True
    base = bench.measure(repeats)
    t0 = time.perf_counter()
    acc.background_checkpoint(period_s=1e-9)          # due: requests were handled
    start_s = time.perf_counter() - t0
    during: list[float] = []
    while acc.checkpoints.writing:
        during.append(bench.iteration())
        acc.checkpoints.finish_write()
    write_s = time.perf_counter() - t0
    slowest = max(during) if during else base
    size = sum(p.stat().st_size for p in workdir.glob('checkpoint-*'))
    return {
        'landmarks': n, 'backend': 'host', 'iteration_s': base, 'start_s': start_s,
        'iterations_during_write': len(during), 'slowest_iteration_during_write_s': slowest,
        'median_iteration_during_write_s': float(np.median(during)) if during else base,
        'reply_delay_s': start_s + max(0.0, slowest - base), 'write_s': write_s,
        'file_bytes': size, 'target_s': 0.05,
        'method': 'host backend, float32; one checkpoint by Accelerator.background_checkpoint '
                  '(fork, copy-on-write) while predict+update iterations go on; reply delay = '
                  'start call + slowest iteration during the write − median iteration without',
    }
