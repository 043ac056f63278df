"""The float64 reference run: the soft-core over an exact float64 accelerator, no ROS.

:func:`run_reference` drives a :class:`~ekf_fpga_slam.softcore.core.SoftCore`, configured
from the node parameters as softcore_node is, through the one in-process driver
(:func:`~ekf_fpga_slam.evaluation.pipeline.drive`), each request answered by
:class:`~ekf_fpga_slam.reference.ReferenceAccelerator` (the textbook float64 filter instead
of the emulated float32 accelerator). The same association, gating, landmark management and
duplicate-id rule as the nodes, so the difference between a node run and this one is the
accelerator's arithmetic alone. It yields the streams ``evaluate`` consumes
(:class:`~ekf_fpga_slam.bags.streams.Estimates`).
"""
from __future__ import annotations

import argparse
from collections.abc import Mapping
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from scipy.stats import chi2

from ekf_fpga_slam.bags.storage import read_params
from ekf_fpga_slam.bags.streams import (
    Estimates,
    InputBag,
    LandmarkMap,
    write_estimate_bag,
)
from ekf_fpga_slam.errors import ConfigError
from ekf_fpga_slam.evaluation.pipeline import drive, load_inputs
from ekf_fpga_slam.models import R_DIM
from ekf_fpga_slam.parameters import Values, softcore_config
from ekf_fpga_slam.protocol import Augment, Operation, Predict, Reply, Request, Status, Update
from ekf_fpga_slam.reference import ReferenceAccelerator, ReferenceEkf
from ekf_fpga_slam.softcore.core import SoftCore


@dataclass
class ReferenceRun:
    """The result of :func:`run_reference`.

    :ivar estimates: the pose stream (one per input) and the final map
    :ivar ekf: the filter in its final state
    :ivar predictions: Predict operations applied
    :ivar updates: Update operations applied
    :ivar augments: landmarks added
    :ivar totals: the soft-core's counters (``SoftCore.totals``: ``known_gated``,
        ``rejected``…)
    :ivar maps: (stamp, map) snapshots, every ``map_every`` frames (empty when 0)
    """

    estimates: Estimates
    ekf: ReferenceEkf
    predictions: int
    updates: int
    augments: int
    totals: dict[str, int]
    maps: list[tuple[int, LandmarkMap]]


def current_map(ekf: ReferenceEkf) -> LandmarkMap:
    """Return the filter's map with the 2×2 marginal covariances.

    :param ekf: the filter
    :return: ids, positions, covariances
    """
    n = ekf.n_features
    xy = ekf.mu[R_DIM:].reshape(n, 2).copy()
    idx = R_DIM + 2 * np.arange(n)
    cov = np.empty((n, 2, 2))
    cov[:, 0, 0] = ekf.Sigma[idx, idx]
    cov[:, 0, 1] = ekf.Sigma[idx, idx + 1]
    cov[:, 1, 0] = ekf.Sigma[idx + 1, idx]
    cov[:, 1, 1] = ekf.Sigma[idx + 1, idx + 1]
    return LandmarkMap(np.asarray(ekf.ids, dtype=np.int64), xy, cov)


def run_reference(source: str | Path | InputBag, params: Mapping[str, Any] | None = None, *,
                  dense: bool = False, map_every: int = 0,
                  nis_gate: float | None = None) -> ReferenceRun:
    """Drive the soft-core over the float64 reference filter with a bag's inputs.

    :param source: an input bag (rosbag2 directory / ``.mcap``) or its contents
    :param params: node parameters; default: the bag's ``params.yaml`` (names that are not
        node parameters are left out; missing ones take their defaults)
    :param dense: the literal dense ReferenceEkf (O(n³) prediction) instead of the
        equivalent block-wise one
    :param map_every: keep a map snapshot every this many frames (0: none)
    :param nis_gate: gate known-id detections whose innovation νᵀS⁻¹ν exceeds this (None:
        the params' ``known_gate_confidence``, by default 0.999, i.e. 13.8 = χ²₂ 99.9 %)
    :return: the estimate streams, the final filter and counters
    :raises BagError: if params are not given and the bag has no params file
    :raises ConfigError: on a bad parameter, or if nis_gate is not > 0
    """
    if nis_gate is not None and not nis_gate > 0.0:
        raise ConfigError(f'nis_gate must be > 0, not {nis_gate!r}')
    data, given = load_inputs(source, params, with_truth=False)
    config = softcore_config(Values(given))
    if nis_gate is not None:
        config = replace(config, known_gate_confidence=float(chi2.cdf(nis_gate, 2)))
    core = SoftCore(config)
    acc = ReferenceAccelerator(config.mu_v0, config.Sigma_vv0, dense=dense)
    maps: list[tuple[int, LandmarkMap]] = []

    def snapshot(frame: int, stamp: int) -> None:
        if map_every and frame % map_every == 0:
            maps.append((stamp, current_map(acc.ekf)))
    applied: list[Operation] = []

    def handle(req: Request) -> Reply:
        reply = acc.handle(req)
        if reply.status == Status.OK:
            applied.append(req.op)
        return reply
    run = drive(core, handle, data, snapshot if map_every else None)
    est = Estimates(run.poses, final_map=current_map(acc.ekf),
                    map_stamps=np.asarray([s for s, _ in maps], dtype=np.int64),
                    map_sizes=np.asarray([len(m) for _, m in maps], dtype=np.int64))
    return ReferenceRun(est, acc.ekf, sum(isinstance(op, Predict) for op in applied),
                        sum(isinstance(op, Update) for op in applied),
                        sum(isinstance(op, Augment) for op in applied),
                        asdict(core.totals), maps)


def cli_reference(args: argparse.Namespace) -> int:
    """Run the reference on ``args.bag`` and record its estimates into ``args.out``.

    :param args: namespace with bag, out and optional params
    :return: exit status 0
    """
    params = read_params(args.params) if getattr(args, 'params', None) else None
    run = run_reference(args.bag, params, map_every=getattr(args, 'map_every', 0) or 0,
                        nis_gate=getattr(args, 'nis_gate', None))
    counts = write_estimate_bag(args.out, run.estimates, run.maps)
    print(f'reference: {run.predictions} predictions, {run.updates} updates, '
          f'{run.augments} landmarks, {run.totals["known_gated"]} gated out, '
          f'{run.totals["rejected"]} detections refused; '
          f'wrote {args.out} ' + ', '.join(f'{t}: {n}' for t, n in counts.items()))
    return 0
