"""Hypothesis slots of the accelerator: k banked stores, each a full EKF state (μ, Σ, ids).

Multi-hypothesis association keeps several EKF states on the accelerator; in the paper's
hardware each is a store of its own in the external banks, addressed by a hypothesis index.
A :class:`Slot` is one of them: its :class:`~ekf_fpga_slam.accelerator.store.BankedStore`,
the functional backend that owns its words (the host backend keeps Σ in its own packed
store) and the landmark ids. :func:`copy_slot` is the functional half of a ``Branch``: it
copies one slot's state into another and charges the read of the source and the write of
the destination from :func:`~ekf_fpga_slam.accelerator.schedule.branch_schedule`, whose
report the timing model derives from the same schedule.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from ekf_fpga_slam.accelerator.backend import Backend, charge
from ekf_fpga_slam.accelerator.config import R_DIM, S_DIM
from ekf_fpga_slam.accelerator.schedule import Schedule
from ekf_fpga_slam.accelerator.store import BankedStore
from ekf_fpga_slam.errors import StateError


@dataclass
class Slot:
    """One hypothesis' store.

    :ivar store: the banked store (μ, Σ or its robot block, the traffic counters)
    :ivar backend: the functional backend working on it
    :ivar ids: landmark ids (capacity,), −1 unused
    :ivar vf_bound: the accelerator's carried bound on the landmark variances (None: unknown)
    """

    store: BankedStore
    backend: Backend
    ids: npt.NDArray[np.int64]
    vf_bound: float | None = None


def copy_slot(src: Slot, dst: Slot, sched: Schedule) -> None:
    """Copy ``src``'s state (μ, Σ, ids, deferred work) into ``dst``, as a Branch does.

    :param src: the slot copied
    :param dst: the slot written (its previous state is replaced)
    :param sched: :func:`~ekf_fpga_slam.accelerator.schedule.branch_schedule` of src's
        dimension: step 0 is charged to src's store, step 1 to dst's
    :raises StateError: if the schedule does not match the source or the backends differ
    """
    s, d = src.store, dst.store
    m = s.dim
    if sched.kind != 'branch' or sched.dim != m or len(sched.steps) != 2:
        raise StateError(f'a branch needs the branch schedule of dimension {m}, '
                         f'not {sched.kind!r} of {sched.dim}')
    if src.backend.name != dst.backend.name:
        raise StateError(f'slots must share one backend, not {src.backend.name!r} and '
                         f'{dst.backend.name!r}')
    charge(s, sched.steps[:1])
    charge(d, sched.steps[1:])
    sh, dh = getattr(src.backend, 'host', None), getattr(dst.backend, 'host', None)
    if sh is not None and dh is not None:
        n = sh.n_features
        w = S_DIM * n
        F, Lv, Lf = sh.pending_state()
        dh.load_state(n, sh.mu[:R_DIM + w], sh.Svv, sh.Svf[:, :w], F, Lv, Lf, sh.ids[:n])
        dh.load_triangle_rows(0, w, sh.triangle_rows(0, w))
        d.Sigma[:R_DIM, :R_DIM] = s.Sigma[:R_DIM, :R_DIM]
    else:
        d.Sigma[:m, :m] = s.Sigma[:m, :m]
        if d.vv is not None:                # the Σ_vv register file (registers: float64)
            d.set_robot(s.robot_register())
    d.mu[:m] = s.mu[:m]
    d.dim = m
    dst.ids[:] = src.ids
    dst.vf_bound = src.vf_bound


__all__ = ['Slot', 'copy_slot']
