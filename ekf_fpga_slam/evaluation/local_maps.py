"""Local maps in process: sequential map joining around the reference EKF or the accelerator.

The filter runs on a local map that starts at the robot pose with zero uncertainty in its
own frame; :class:`~ekf_fpga_slam.softcore.local_maps.LocalMapper` decides when it is
closed and gives the global pose and map. Two engines join it into the global map
G = (x_b, g_1, …) (known ids, a landmark of both maps fused):

- :class:`LocalMapJoiner`: float64, :func:`~ekf_fpga_slam.reference.reference_join` (the
  yardstick);
- :class:`AcceleratorJoiner`: the :class:`~ekf_fpga_slam.accelerator.machine.Accelerator`
  with ``mapping: local``, driven through :class:`AcceleratorEkf` (the reference runner's
  view of the accelerator's local map) and the :class:`~ekf_fpga_slam.protocol.Join`
  operation.

:func:`~ekf_fpga_slam.evaluation.offline.run_reference` takes either (``local_maps``,
``accelerator``); :func:`main` is the study behind docs/results/local_maps.md.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from ekf_fpga_slam.accelerator.machine import Accelerator
from ekf_fpga_slam.bags.bagio import LandmarkMap
from ekf_fpga_slam.models import R_DIM, S_DIM, Array, SensorPose, inverse_measurement
from ekf_fpga_slam.protocol import Augment, Operation
from ekf_fpga_slam.reference import ReferenceEkf, reference_join
from ekf_fpga_slam.softcore.local_maps import LocalMapper


def _marginals(mu: Array, Sigma: Array, ids: list[int]) -> tuple[Any, Array, Array]:
    n = (mu.size - R_DIM) // S_DIM
    d = R_DIM + S_DIM * np.arange(n)
    cov = np.stack([Sigma[d, d], Sigma[d, d + 1], Sigma[d + 1, d], Sigma[d + 1, d + 1]],
                   axis=1).reshape(n, 2, 2)
    return np.asarray(ids, dtype=np.int64), mu[R_DIM:].reshape(n, 2), cov


class LocalMapJoiner:
    """The global map of sequential map joining in float64 (the reference).

    :param mu_v: initial pose (3,): the first local map's base
    :param Sigma_vv: initial pose covariance (3, 3)
    :param mapper: the closing rule
    """

    def __init__(self, mu_v: Array, Sigma_vv: Array, mapper: LocalMapper) -> None:
        """Start with an empty global map whose base is the initial pose."""
        self.mu = np.array(mu_v, dtype=np.float64).reshape(R_DIM)
        self.Sigma = np.array(Sigma_vv, dtype=np.float64).reshape(R_DIM, R_DIM)
        self.ids: list[int] = []
        self.mapper = mapper
        self.joins = 0

    def due(self, local: ReferenceEkf) -> bool:
        """Whether the open local map must be closed now.

        :param local: the open local map
        :return: True when a closing limit is reached
        """
        return self.mapper.due(local.n_features, local.mu[:R_DIM])

    def join(self, local: ReferenceEkf) -> None:
        """Join the local map into the global one (known ids) and restart it empty.

        :param local: the open local map (reset to the origin with zero covariance)
        """
        where = {lid: g for g, lid in enumerate(self.ids) if lid >= 0}
        pairs = [(where[lid], i) for i, lid in enumerate(local.ids) if lid in where]
        self.mu, self.Sigma, self.ids = reference_join(
            self.mu, self.Sigma, self.ids, local.mu, local.Sigma, local.ids, pairs)
        self.joins += 1
        local.__init__(np.zeros(R_DIM), np.zeros((R_DIM, R_DIM)))  # type: ignore[misc]

    def pose(self, local: ReferenceEkf) -> tuple[Array, Array]:
        """Return the global pose x_b ⊕ x_r and its covariance.

        :param local: the open local map
        :return: pose (3,), covariance (3, 3)
        """
        return self.mapper.pose(self.mu[:R_DIM], self.Sigma[:R_DIM, :R_DIM],
                                local.mu[:R_DIM], local.Sigma[:R_DIM, :R_DIM])

    def map(self, local: ReferenceEkf) -> LandmarkMap:
        """Return G plus the open local map's landmarks not in G, in the global frame.

        :param local: the open local map
        :return: ids, positions and 2 × 2 marginals
        """
        out = self.mapper.joined_map(_marginals(self.mu, self.Sigma, self.ids),
                                    self.mu[:R_DIM], self.Sigma[:R_DIM, :R_DIM],
                                    _marginals(local.mu, local.Sigma, local.ids))
        return LandmarkMap(*out)


class AcceleratorEkf(ReferenceEkf):
    """The accelerator's open local map seen as a ReferenceEkf (reads are copies).

    ``mu``, ``Sigma`` and ``ids`` read the accelerator; :meth:`apply` sends it the
    operation. Dense reads are O(m_L²) in the local map's size only.

    :param acc: an accelerator with ``mapping: local``
    """

    def __init__(self, acc: Accelerator) -> None:
        self.acc = acc

    @property
    def mu(self) -> Array:  # type: ignore[override]
        """μ of the local map (a copy)."""
        return self.acc.mean()

    @property
    def Sigma(self) -> Array:  # type: ignore[override]
        """Σ of the local map (a copy)."""
        return self.acc.covariance()

    @property
    def ids(self) -> list[int]:  # type: ignore[override]
        """The local landmarks' ids."""
        return [int(x) for x in self.acc.ids[:self.acc.n_features]]

    @property
    def n_features(self) -> int:
        """Landmarks of the local map."""
        return self.acc.n_features

    def apply(self, op: Operation) -> int:
        """Apply an operation on the accelerator.

        :param op: the operation
        :return: the new index of an Augment, −1 otherwise
        """
        return self.acc.apply(op).new_index

    def augment(self, z: Array, R: Array, landmark_id: int = -1,
                sensor: SensorPose = SensorPose()) -> int:
        """Add a landmark from a measurement (see :meth:`ReferenceEkf.augment`).

        :param z: (range, bearing)
        :param R: measurement noise (2, 2)
        :param landmark_id: external id
        :param sensor: sensor mounting pose
        :return: its index
        """
        inv = inverse_measurement(self.mu[:R_DIM], z, sensor)
        return self.apply(Augment(landmark_id, inv.landmark, inv.Gv, inv.Gz, R))


class AcceleratorJoiner:
    """The global map on the accelerator: Join operations, reads for the outputs.

    :param acc: an accelerator with ``mapping: local``
    :param mapper: the closing rule
    """

    def __init__(self, acc: Accelerator, mapper: LocalMapper) -> None:
        """Keep the accelerator and the rule."""
        self.acc = acc
        self.mapper = mapper
        self.join_cycles: list[int] = []
        self.join_dims: list[int] = []

    def due(self, local: ReferenceEkf) -> bool:
        """See :meth:`LocalMapJoiner.due`."""
        return self.mapper.due(self.acc.n_features, self.acc.mean()[:R_DIM])

    def join(self, local: ReferenceEkf) -> None:
        """Send the Join of the open local map (known ids)."""
        mu = self.acc.mean()
        n = self.acc.n_features
        mu_b, _ = self.acc.global_pose()
        op = self.mapper.join_op(mu_b, mu[:R_DIM], mu[R_DIM:].reshape(n, S_DIM),
                                 self.acc.ids[:n],
                                 self.acc.global_ids[:self.acc.global_store_features])
        self.join_dims.append(R_DIM + S_DIM * self.acc.global_store_features)
        self.join_cycles.append(self.acc.apply(op).report.cycles)

    def pose(self, local: ReferenceEkf) -> tuple[Array, Array]:
        """See :meth:`LocalMapJoiner.pose`."""
        mu_b, Sb = self.acc.global_pose()
        mu_r, Sr = self.acc.pose()
        return self.mapper.pose(mu_b, Sb, mu_r, Sr)

    def map(self, local: ReferenceEkf) -> LandmarkMap:
        """See :meth:`LocalMapJoiner.map`."""
        mu_b, Sb = self.acc.global_pose()
        return LandmarkMap(*self.mapper.joined_map(self.acc.global_landmarks(), mu_b, Sb,
                                                  self.acc.landmarks()))
