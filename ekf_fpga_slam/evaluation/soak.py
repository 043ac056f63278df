"""The soak world in process: a soft-core and an accelerator as the soak test runs them.

Used by the soak test (``test/test_reliability_soak.py``) and by the study behind
docs/results/soak.md (``tools/soak_study.py``).
"""
from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from ekf_fpga_slam.accelerator.health import HealthConfig
from ekf_fpga_slam.accelerator.machine import Accelerator
from ekf_fpga_slam.bags.storage import params_path, read_params
from ekf_fpga_slam.bags.streams import InputBag, read_input_bag
from ekf_fpga_slam.errors import BagError
from ekf_fpga_slam.evaluation.pipeline import feed_input
from ekf_fpga_slam.parameters import Values, accelerator_config, initial_pose, softcore_config
from ekf_fpga_slam.protocol import Reply, Request
from ekf_fpga_slam.softcore.core import SoftCore


def build(bag: str | Path, backend: str, precision: str,
          q: float) -> tuple[InputBag, SoftCore, Accelerator]:
    """Read the soak bag and start a soft-core and an accelerator as the soak test does.

    :param bag: the bag directory
    :param backend: 'emulate' or 'host'
    :param precision: 'float32' or 'float64'
    :param q: landmark_noise_density [m²/s]
    :return: the bag's data, the soft-core, the accelerator (health checks every 50 ops)
    """
    data = read_input_bag(bag)
    if data.truth is None:
        raise BagError(f"soak bag must have 'ground_truth/odom', {str(bag)!r} has none")
    cfg = Values({**read_params(params_path(bag)), 'capacity': 1000, 'precision': precision,
                  'backend': backend, 'landmark_noise_density': q})
    core = SoftCore(softcore_config(cfg), epoch=1)
    accel = Accelerator(accelerator_config(cfg), *initial_pose(cfg),
                        health=HealthConfig(every_ops=50, sweep_every=20))
    return data, core, accel


def feed(core: SoftCore, data: InputBag, kind: int, k: int, stamp: int,
         handle: Callable[[Request], Reply]) -> None:
    """Feed one input to the soft-core and run it against ``handle``.

    :param core: the soft-core
    :param data: the bag's inputs
    :param kind: 0 odometry, 1 frame (see ``pipeline.input_events``)
    :param k: the input's index in its series
    :param stamp: its stamp [ns]
    :param handle: the accelerator's request handler
    """
    feed_input(core, data, kind, k, stamp)
    if kind == 1:
        core.run_with(handle)
