"""Local maps, the soft-core's side: when to close, the Join operation, global outputs.

With ``mapping: local`` the accelerator's per-frame operations work on a local map that
starts at the robot pose with zero uncertainty in its own frame (base x_b); the global map
holds x_b and the joined landmarks. This module holds the soft-core's part of sequential
map joining (Tardós et al., 2002), all of it O(L) in the local map's size L:

- :meth:`LocalMapper.due`: close the local map at ``local_map_landmarks`` landmarks or
  ``local_map_distance`` metres from its origin;
- :meth:`LocalMapper.join_op`: the :class:`~ekf_fpga_slam.protocol.Join` (the models:
  x_b ⊕ x_r, x_b ⊕ l_i and their Jacobians) with the pairs of landmarks in both maps
  (known ids: the same id);
- :meth:`LocalMapper.pose` and :meth:`LocalMapper.joined_map`: ``slam/pose`` = x_b ⊕ x_r
  with J Σ Jᵀ over both maps (independent), and ``slam/landmarks`` = the global map plus
  the open local map's new landmarks in the global frame.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from ekf_fpga_slam.errors import ConfigError, ProtocolError
from ekf_fpga_slam.models import R_DIM, S_DIM, Array, se2_compose
from ekf_fpga_slam.protocol import Join, Read
from ekf_fpga_slam.softcore.channel import APPLIED, Task
from ekf_fpga_slam.softcore.landmarks import compose_jacobians

if TYPE_CHECKING:
    from ekf_fpga_slam.accelerator.machine import Accelerator
    from ekf_fpga_slam.softcore.core import SoftCore

IntArray = npt.NDArray[np.int64]


@dataclass(frozen=True)
class LocalMapper:
    """The closing rule and the global outputs of local maps.

    :ivar landmarks: close a local map holding this many landmarks (0: never by count)
    :ivar distance: close it when the robot is this far from its origin [m] (0: never)
    """

    landmarks: int
    distance: float

    def __post_init__(self) -> None:
        """Validate the limits.

        :raises ConfigError: if a limit is negative or both are 0
        """
        if isinstance(self.landmarks, bool) or not isinstance(self.landmarks, int) \
                or self.landmarks < 0:
            raise ConfigError(f'local_map_landmarks must be an integer >= 0, '
                              f'not {self.landmarks!r}')
        if not (math.isfinite(self.distance) and self.distance >= 0.0):
            raise ConfigError(f'local_map_distance must be finite and >= 0, '
                              f'not {self.distance!r}')
        if self.landmarks == 0 and self.distance == 0.0:
            raise ConfigError('local_map_landmarks or local_map_distance must be > 0, '
                              'not both 0')

    def due(self, n_features: int, mu_r: Array) -> bool:
        """Whether the open local map must be closed now.

        :param n_features: its landmarks
        :param mu_r: the robot pose in its frame (3,)
        :return: True when a limit is reached
        """
        return (self.landmarks > 0 and n_features >= self.landmarks) or \
            (self.distance > 0.0 and math.hypot(float(mu_r[0]), float(mu_r[1]))
             >= self.distance)

    @staticmethod
    def join_op(mu_b: Array, mu_r: Array, mu_f: Array, local_ids: IntArray,
                global_ids: IntArray) -> Join:
        """Build the Join of the open local map (known ids: pairs of the same id ≥ 0).

        :param mu_b: the global map's base pose x_b (3,)
        :param mu_r: the local robot pose x_r (3,)
        :param mu_f: the local landmarks (L, 2)
        :param local_ids: their ids (L,)
        :param global_ids: the global landmarks' ids (n,)
        :return: the operation
        """
        p = np.asarray(mu_f, dtype=np.float64).reshape(-1, S_DIM)
        pts = np.c_[p, np.zeros(len(p))]
        Ja, Jb = compose_jacobians(np.asarray(mu_b, dtype=np.float64),
                                   np.r_[np.asarray(mu_r, dtype=np.float64)[None, :], pts])
        where = {int(lid): g for g, lid in enumerate(np.asarray(global_ids).tolist())
                 if lid >= 0}
        pairs = tuple((where[int(lid)], i) for i, lid in enumerate(np.asarray(local_ids))
                      if int(lid) in where)
        return Join(se2_compose(mu_b, mu_r), Ja[0], Jb, se2_compose(mu_b, pts)[:, :S_DIM]
                    if len(p) else np.zeros((0, S_DIM)), Ja[1:, :S_DIM, :], Jb[:S_DIM, :S_DIM],
                    pairs)

    @staticmethod
    def pose(mu_b: Array, Sigma_b: Array, mu_r: Array, Sigma_r: Array) -> tuple[Array, Array]:
        """Return x_b ⊕ x_r and its covariance J_b Σ_bb J_bᵀ + J_r Σ_rr J_rᵀ.

        :param mu_b: base pose (3,)
        :param Sigma_b: its covariance (3, 3)
        :param mu_r: local robot pose (3,)
        :param Sigma_r: its covariance (3, 3)
        :return: pose (3,), covariance (3, 3)
        """
        Ja, Jb = compose_jacobians(mu_b, np.asarray(mu_r, dtype=np.float64).reshape(1, R_DIM))
        return se2_compose(mu_b, mu_r), Ja[0] @ Sigma_b @ Ja[0].T + Jb @ Sigma_r @ Jb.T

    @staticmethod
    def joined_map(global_map: tuple[IntArray, Array, Array], mu_b: Array, Sigma_b: Array,
                  local_map: tuple[IntArray, Array, Array]
                  ) -> tuple[IntArray, Array, Array]:
        """Return the global map plus the local landmarks whose id it does not hold.

        A local landmark l goes to x_b ⊕ l with marginal J Σ_bb Jᵀ + Rot Σ_ll Rotᵀ.

        :param global_map: ids (n,), xy (n, 2), cov (n, 2, 2) of the global map
        :param mu_b: base pose (3,)
        :param Sigma_b: its covariance (3, 3)
        :param local_map: ids, xy, cov of the open local map (its frame)
        :return: ids, xy, cov as one map
        """
        gid, gxy, gcov = global_map
        lid, lxy, lcov = local_map
        known = set(np.asarray(gid).tolist()) - {-1}
        new = np.array([i for i, x in enumerate(np.asarray(lid).tolist())
                        if x < 0 or x not in known], dtype=np.int64)
        if new.size == 0:
            return np.asarray(gid, dtype=np.int64), np.asarray(gxy), np.asarray(gcov)
        pts = np.c_[np.asarray(lxy)[new], np.zeros(new.size)]
        Ja, Jb = compose_jacobians(np.asarray(mu_b, dtype=np.float64), pts)
        Jp, Rot = Ja[:, :S_DIM, :], Jb[:S_DIM, :S_DIM]
        cov = Jp @ Sigma_b @ Jp.transpose(0, 2, 1) + Rot @ np.asarray(lcov)[new] @ Rot.T
        return (np.concatenate([np.asarray(gid, dtype=np.int64), np.asarray(lid)[new]]),
                np.concatenate([np.asarray(gxy).reshape(-1, 2),
                                se2_compose(mu_b, pts)[:, :S_DIM]]),
                np.concatenate([np.asarray(gcov).reshape(-1, 2, 2), cov]))


class LocalMapState:
    """The soft-core's record of the global map: its base pose and landmark ids.

    The soft-core's own landmark table, pose and covariance are the open local map's; this
    holds what the Join replies give of the global map (x_b, Σ_bb) and the global ids in
    the accelerator's order (the local ids appended at each join, each duplicate deleted
    as the accelerator deletes it: the last landmark moves into its slot).

    :param mapper: the closing rule
    :param mu_b: the first base pose (the initial pose) (3,)
    :param Sigma_b: its covariance (3, 3)
    """

    def __init__(self, mapper: LocalMapper, mu_b: Array, Sigma_b: Array) -> None:
        """Start with an empty global map."""
        self.mapper = mapper
        self.reset(mu_b, Sigma_b)

    def reset(self, mu_b: Array, Sigma_b: Array) -> None:
        """Forget the global map (after a Reset).

        :param mu_b: the base pose (3,)
        :param Sigma_b: its covariance (3, 3)
        """
        self.mu_b = np.array(mu_b, dtype=np.float64).reshape(R_DIM)
        self.Sigma_b = np.array(Sigma_b, dtype=np.float64).reshape(R_DIM, R_DIM)
        self.global_ids: list[int] = []
        self.joins = 0

    def pose(self, mu_r: Array, Sigma_r: Array) -> tuple[Array, Array]:
        """Return the global pose of the local pose (see :meth:`LocalMapper.pose`).

        :param mu_r: local robot pose (3,)
        :param Sigma_r: its covariance (3, 3)
        :return: pose (3,), covariance (3, 3)
        """
        return self.mapper.pose(self.mu_b, self.Sigma_b, mu_r, Sigma_r)

    def joined(self, op: Join, local_ids: list[int], mu_b: Array, Sigma_b: Array) -> None:
        """Record an applied Join: the new base and the global ids after it.

        :param op: the Join applied
        :param local_ids: the local map's ids in its order
        :param mu_b: the new base pose (from the reply)
        :param Sigma_b: its covariance
        """
        n_g = len(self.global_ids)
        ids = self.global_ids + list(local_ids)
        for i in sorted((i for _, i in op.pairs), reverse=True):
            ids[n_g + i] = ids[-1]
            ids.pop()
        self.global_ids = ids
        self.mu_b, self.Sigma_b = np.array(mu_b, dtype=np.float64), \
            np.array(Sigma_b, dtype=np.float64)
        self.joins += 1


def published_map(acc: Accelerator) -> tuple[IntArray, Array, Array]:
    """Return the map ``slam/landmarks`` carries: with local maps, global plus local.

    :param acc: the accelerator
    :return: ids (n,), xy (n, 2), cov (n, 2, 2)
    """
    if not acc.local:
        return acc.landmarks()
    mu_b, Sigma_b = acc.global_pose()
    return LocalMapper.joined_map(acc.global_landmarks(), mu_b, Sigma_b, acc.landmarks())


def join_task(core: SoftCore, stamp_ns: int) -> Task:
    """Close and join the open local map when it is due (the end of a frame's task).

    Sends the composed prediction, reads the local landmarks, sends the Join (pairs by
    known id), then follows the reply: the new base pose, the global ids, an empty landmark
    table and the robot at the local origin with zero covariance. A Join the accelerator
    refuses is counted in ``failed_ops`` and the local map stays open (tried again after the
    next frame).

    :param core: the soft-core (with local maps)
    :param stamp_ns: the frame's stamp
    :return: the task
    :raises ProtocolError: if the read of the local map is refused
    """
    state = core.local
    assert state is not None
    if not state.mapper.due(len(core.table), core._mu_v):
        return
    pending = core._take_predict()
    if pending is not None:
        reply = yield core._channel.request(pending, stamp_ns)
        if reply.status not in APPLIED:
            core.totals.failed_ops += 1
            core._predict_failed(reply)
    n = len(core.table)
    reply = yield core._channel.request(Read(), stamp_ns, tuple(range(n)))
    if reply.status not in APPLIED:
        raise ProtocolError(f'Read must be applied to join, not answered '
                            f'{reply.status.name}: {reply.error}')
    ids = [int(x) for x in core.table.ids]
    op = LocalMapper.join_op(state.mu_b, reply.mu_v, reply.mu_f, np.asarray(ids),
                             np.asarray(state.global_ids, dtype=np.int64))
    reply = yield core._channel.request(op, stamp_ns)
    if reply.status not in APPLIED:
        core.totals.failed_ops += 1
        return
    state.joined(op, ids, reply.mu_v, reply.Sigma_vv)
    core.table.clear()
    core._fresh = {}
    core._mu_v = np.zeros(R_DIM)
    core._Sigma_vv = np.zeros((R_DIM, R_DIM))
    core._lin = core._mu_v
