"""The soft-core and the accelerator in one process, driven by a bag's inputs (no DDS).

The same cores the nodes wrap, called directly: the answer the two node processes must
reproduce, and the fast way to compare configurations (float32 against float64, emulate
against host) on long runs.
"""
from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ekf_fpga_slam.accelerator.machine import Accelerator
from ekf_fpga_slam.bags.storage import params_path, read_params
from ekf_fpga_slam.bags.streams import (
    DiagnosticRecord,
    Estimates,
    InputBag,
    LandmarkMap,
    PoseSeries,
    read_input_bag,
)
from ekf_fpga_slam.errors import BagError
from ekf_fpga_slam.nodes.params import SoftcoreNodeParams
from ekf_fpga_slam.softcore.core import SoftCore


@dataclass(frozen=True)
class PipelineRun:
    """What an in-process run produced.

    :ivar estimates: poses after every prediction and update, the final map, and one
        ``/diagnostics`` record of the accelerator's health at the end (ERROR when its
        state broke down)
    :ivar ops: offload operations exchanged
    :ivar inputs: input messages processed
    :ivar host_s: wall time of the run [s]
    :ivar accelerator_s: wall time inside ``Accelerator.handle`` [s]
    :ivar emulated_s: emulated accelerator time summed over every operation [s]
    :ivar totals: the soft-core's counters at the end (``SoftCore.totals``, e.g.
        ``known_gated``)
    """

    estimates: Estimates
    ops: int
    inputs: int
    host_s: float
    accelerator_s: float
    emulated_s: float
    totals: dict[str, int] = field(default_factory=dict)


def health_record(acc: Accelerator, stamp_ns: int) -> DiagnosticRecord:
    """Return the accelerator's health as a ``/diagnostics`` status (ERROR on a breakdown).

    :param acc: the accelerator of the run
    :param stamp_ns: the status's stamp
    :return: the status, with the health counters as its values
    """
    hs = acc.health.stats
    return DiagnosticRecord(
        stamp_ns, 'pipeline: health', 2 if acc.broken_down else 0,
        f'state broken down: {hs.breakdown}' if acc.broken_down else 'ok',
        {k: str(v) for k, v in hs.values().items()})


def input_events(data: InputBag) -> list[tuple[int, int, int]]:
    """Return a bag's inputs in stamp order: (stamp, 0 odometry / 1 frame, index).

    :param data: the bag's inputs
    :return: the events, odometry first at equal stamps
    """
    ev = [(int(t), 0, k) for k, t in enumerate(data.odom.stamps)]
    ev += [(int(f.stamp_ns), 1, j) for j, f in enumerate(data.frames)]
    ev.sort()
    return ev


def run_pipeline(source: str | Path | InputBag, params: Mapping[str, Any] | None = None,
                 **overrides: Any) -> PipelineRun:
    """Run SoftCore and Accelerator over a bag's inputs, in stamp order.

    :param source: an input bag (rosbag2 directory / ``.mcap``) or its contents
    :param params: node parameters (default: the bag's params file)
    :param overrides: parameter overrides, e.g. ``precision='float64'``, ``backend='host'``
    :return: the estimates and timing
    :raises BagError: if params are needed and there is none
    :raises ConfigError: on a bad parameter
    """
    if isinstance(source, InputBag):
        data = source
        if params is None:
            raise BagError('params must be given with in-memory inputs, not None')
    else:
        data = read_input_bag(source)
        if params is None:
            params = read_params(params_path(source))
    cfg = SoftcoreNodeParams.from_values({**params, **overrides})
    core = SoftCore(cfg.softcore_config())
    acc = Accelerator(cfg.shared.accelerator_config(), cfg.shared.init_mu_v,
                      cfg.shared.init_Sigma_vv)
    stamps: list[int] = []
    poses: list[np.ndarray] = []
    covs: list[np.ndarray] = []
    ops = 0
    acc_s = emu_s = 0.0
    t0 = time.perf_counter()
    for stamp, kind, k in input_events(data):
        if kind == 0:
            core.on_odom(stamp, float(data.odom.v[k]), float(data.odom.omega[k]))
        else:
            f = data.frames[k]
            xyz = np.column_stack([f.xy, np.zeros(len(f.xy))])
            core.on_frame(stamp, xyz, f.ids)
        while (req := core.next_request()) is not None:
            a = time.perf_counter()
            reply = acc.handle(req)
            acc_s += time.perf_counter() - a
            emu_s += reply.emulated_s
            ops += 1
            core.on_reply(reply)
        for e in core.take_estimates():
            stamps.append(e.stamp_ns)
            poses.append(e.mu_v)
            covs.append(e.Sigma_vv)
    host_s = time.perf_counter() - t0
    ids, xy, cov = acc.landmarks()
    health = health_record(acc, stamps[-1] if stamps else 0)
    est = Estimates(
        poses=PoseSeries(np.array(stamps, dtype=np.int64), np.array(poses).reshape(-1, 3),
                         np.array(covs).reshape(-1, 3, 3)),
        final_map=LandmarkMap(np.asarray(ids, dtype=np.int64), np.asarray(xy, dtype=float),
                              np.asarray(cov, dtype=float)),
        diagnostics=[health])
    return PipelineRun(est, ops, len(data.odom.stamps) + len(data.frames), host_s, acc_s,
                       emu_s, asdict(core.totals))
