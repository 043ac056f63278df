"""The soft-core and the accelerator in one process, driven by a bag's inputs (no DDS).

The same cores the nodes wrap, called directly: the answer the two node processes must
reproduce, and the fast way to compare configurations (float32 against float64, emulate
against host) on long runs.
"""
from __future__ import annotations

import time
from collections.abc import Callable, Mapping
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
from ekf_fpga_slam.parameters import (
    SPEC_BY_NAME,
    Values,
    accelerator_config,
    initial_pose,
    multi_config,
    softcore_config,
)
from ekf_fpga_slam.protocol import Reply, Request
from ekf_fpga_slam.softcore.core import SoftCore
from ekf_fpga_slam.softcore.hypotheses import HypothesisManager, MultiConfig
from ekf_fpga_slam.softcore.local_maps import published_map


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


def feed_input(core: SoftCore | HypothesisManager, data: InputBag, kind: int, k: int,
               stamp: int) -> None:
    """Hand one input of :func:`input_events` to a soft-core (queued; nothing is sent).

    :param core: the soft-core or a multi-hypothesis manager
    :param data: the bag's inputs
    :param kind: 0 odometry, 1 frame
    :param k: the input's index in its series
    :param stamp: its stamp [ns]
    """
    if kind == 0:
        core.on_odom(stamp, float(data.odom.v[k]), float(data.odom.omega[k]))
    else:
        f = data.frames[k]
        core.on_frame(stamp, np.column_stack([f.xy, np.zeros(len(f.xy))]), f.ids)


@dataclass(frozen=True)
class Drive:
    """What :func:`drive` produced.

    :ivar poses: the soft-core's pose estimates, one per input
    :ivar ops: requests answered
    :ivar handle_s: wall time inside ``handle`` [s]
    :ivar emulated_s: the replies' emulated accelerator time summed [s]
    """

    poses: PoseSeries
    ops: int
    handle_s: float
    emulated_s: float


def drive(core: SoftCore | HypothesisManager, handle: Callable[[Request], Reply], data: InputBag,
          after_frame: Callable[[int, int], None] | None = None) -> Drive:
    """Feed a bag's inputs to a soft-core in stamp order, each request answered by ``handle``.

    The one in-process driver: the pipeline (an :class:`Accelerator`), the float64 reference
    (:class:`~ekf_fpga_slam.reference.ReferenceAccelerator`), the tests and the studies all
    run the soft-core through it. An odometry sample and a frame with the same stamp: the
    odometry first. At the end the odometry composed since the last frame is sent
    (``SoftCore.flush``), so the accelerator's state is the last estimate's.

    :param core: the soft-core (configured; inputs are queued after whatever it holds), or
        a multi-hypothesis manager (with its ``handle``)
    :param handle: answers one request (``Accelerator.handle``, ``ReferenceAccelerator.handle``)
    :param data: the inputs
    :param after_frame: called with (frame number from 1, stamp) once each frame is applied
    :return: the pose estimates and counters
    """
    stamps: list[int] = []
    poses: list[np.ndarray] = []
    covs: list[np.ndarray] = []
    count = [0, 0.0, 0.0]       # requests, time in handle, emulated time

    def pump() -> None:
        while (req := core.next_request()) is not None:
            t = time.perf_counter()
            reply = handle(req)
            count[1] += time.perf_counter() - t
            count[2] += reply.emulated_s
            count[0] += 1
            core.on_reply(reply)
        for e in core.take_estimates():
            stamps.append(e.stamp_ns)
            poses.append(e.mu_v)
            covs.append(e.Sigma_vv)
    frames = 0
    for stamp, kind, k in input_events(data):
        feed_input(core, data, kind, k, stamp)
        pump()
        if kind == 1 and after_frame is not None:
            frames += 1
            after_frame(frames, stamp)
    core.flush()  # the odometry composed since the last frame (the inputs end here)
    pump()
    return Drive(PoseSeries(np.array(stamps, dtype=np.int64), np.array(poses).reshape(-1, 3),
                            np.array(covs).reshape(-1, 3, 3)), int(count[0]), count[1], count[2])


def load_inputs(source: str | Path | InputBag, params: Mapping[str, Any] | None,
                with_truth: bool = True) -> tuple[InputBag, dict[str, Any]]:
    """Return a run's inputs and its node parameters.

    :param source: an input bag (rosbag2 directory / ``.mcap``) or its contents
    :param params: node parameters (None: the bag's params file); names that are not node
        parameters are left out
    :param with_truth: also read the bag's ground truth
    :return: the inputs, the parameters
    :raises BagError: if params are not given and the bag has no params file
    """
    if isinstance(source, InputBag):
        data = source
        if params is None:
            raise BagError('params must be given with in-memory inputs, not None')
    else:
        data = read_input_bag(source, with_truth=with_truth)
        if params is None:
            pf = params_path(source)
            if not pf.is_file():
                raise BagError(f'params must be given or be in {str(pf)!r}, which is missing')
            params = read_params(pf)
    return data, {k: v for k, v in params.items() if k in SPEC_BY_NAME}


def run_pipeline(source: str | Path | InputBag, params: Mapping[str, Any] | None = None,
                 *, multi: MultiConfig | None = None, **overrides: Any) -> PipelineRun:
    """Run SoftCore and Accelerator over a bag's inputs, in stamp order.

    :param source: an input bag (rosbag2 directory / ``.mcap``) or its contents
    :param params: node parameters (default: the bag's params file)
    :param multi: multi-hypothesis association with these settings
        (:mod:`~ekf_fpga_slam.softcore.hypotheses`; the published map, the health record and
        the totals are the best hypothesis', a second diagnostics record has the manager's
        counters, ``emulated_s`` sums the work of every hypothesis' slot of the one
        accelerator, copies included); None: as the parameters say (``association``,
        ``max_hypotheses``, ``mh_ratio``, ``mh_prune``; one hypothesis by default)
    :param overrides: parameter overrides, e.g. ``precision='float64'``, ``backend='host'``
    :return: the estimates and timing
    :raises BagError: if params are needed and there is none
    :raises ConfigError: on a bad parameter
    """
    data, given = load_inputs(source, params)
    cfg = Values({**given, **overrides})
    sc = softcore_config(cfg)
    if multi is None:
        multi = multi_config(cfg)
    acc = Accelerator(accelerator_config(cfg), *initial_pose(cfg),
                      max_hypotheses=1 if multi is None else multi.max_hypotheses)
    driven: SoftCore | HypothesisManager
    if multi is None:
        core = SoftCore(sc)
        driven, handle = core, acc.handle
    else:
        driven = HypothesisManager(sc, acc, multi)
        handle = driven.handle
    t0 = time.perf_counter()
    run = drive(driven, handle, data)
    host_s = time.perf_counter() - t0
    stamps = run.poses.stamps
    last = int(stamps[-1]) if len(stamps) else 0
    diagnostics: list[DiagnosticRecord] = []
    if isinstance(driven, HypothesisManager):
        acc.select(driven.best.slot)        # the published map is the best hypothesis'
        diagnostics.append(DiagnosticRecord(last, 'pipeline: hypotheses', 0, 'ok',
                                            driven.values()))
    ids, xy, cov = published_map(acc)
    diagnostics.insert(0, health_record(acc, last))
    est = Estimates(
        poses=run.poses,
        final_map=LandmarkMap(np.asarray(ids, dtype=np.int64), np.asarray(xy, dtype=float),
                              np.asarray(cov, dtype=float)),
        diagnostics=diagnostics)
    return PipelineRun(est, run.ops, len(data.odom.stamps) + len(data.frames), host_s,
                       run.handle_s, run.emulated_s, asdict(driven.totals))
