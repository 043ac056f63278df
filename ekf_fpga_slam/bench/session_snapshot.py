"""``session_snapshot``: what the soft-core's session snapshot costs between two inputs.

The soft-core node writes one every ``session_snapshot_period_s`` (0.5 s) while inputs
come in; its largest part is the replay log (the operations no accelerator checkpoint
covers yet: thousands while a large map's checkpoint is written).
"""
from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np


def session_snapshot(landmarks: int, duration: float, repeats: int = 5,
                     seed: int = 0) -> dict[str, Any]:
    """Run a simulated world in process, then time the snapshot of the soft-core at its end.

    In process nothing checkpoints, so the replay log holds its ``replay_log_limit``
    newest operations (10,000 by default) — the log of a soft-core whose accelerator
    takes long to write a checkpoint. The first snapshot pickles every entry; the next
    ones only what was logged since (the node snapshots every 0.5 s from the start).

    :param landmarks: landmarks of the simulated world
    :param duration: simulated seconds
    :param repeats: snapshots timed after the first
    :param seed: random seed
    :return: the figures, with ``method``
    """
    from ekf_fpga_slam.accelerator.machine import Accelerator
    from ekf_fpga_slam.bags.sim import SimConfig, simulate, write_sim_bag
    from ekf_fpga_slam.evaluation.pipeline import drive, load_inputs
    from ekf_fpga_slam.parameters import Values, accelerator_config, initial_pose, softcore_config
    from ekf_fpga_slam.softcore.core import SoftCore

    with tempfile.TemporaryDirectory(prefix='ekf-bench-session-') as tmp:
        bag = Path(tmp) / 'world'
        write_sim_bag(bag, simulate(SimConfig(landmarks=landmarks, duration=duration,
                                              seed=seed)))
        data, given = load_inputs(bag, None)
    cfg = Values({**given, 'capacity': landmarks + landmarks // 4 + 16})
    acc = Accelerator(accelerator_config(cfg), *initial_pose(cfg))
    core = SoftCore(softcore_config(cfg))
    drive(core, acc.handle, data)
    t = time.perf_counter()
    first = core.snapshot()
    first_s = time.perf_counter() - t
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        data_ = core.snapshot()
        times.append(time.perf_counter() - t)
    t = time.perf_counter()
    SoftCore.from_snapshot(data_, core.config)
    restore_s = time.perf_counter() - t
    return {
        'landmarks': core.n_features, 'requests': core.totals.requests,
        'replay_log': core.log_length, 'bytes': len(first), 'first_s': first_s,
        'median_s': float(np.median(times)), 'max_s': float(max(times)),
        'restore_s': restore_s,
        'method': f'sim world of {landmarks} landmarks, {duration:g} s, seed {seed}, run in '
                  'process (no checkpoints: the replay log at its limit); SoftCore.snapshot '
                  f'timed once, then {repeats} times (median, max), and one from_snapshot',
    }
