"""Synthetic operation streams for testing and benchmarking the accelerator backends.

A :class:`Scenario` is a robot with odometry and a range-bearing sensor in a random landmark
field; its inputs go through the soft-core (:class:`~ekf_fpga_slam.softcore.core.SoftCore`,
known ids) over the float64 reference (:class:`~ekf_fpga_slam.reference.ReferenceAccelerator`),
and it emits the protocol operations that were applied (Reset, Predict, Read, Augment,
Update, Delete), so any other implementation can be fed the very same operations and
compared with the reference.
"""
from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np

from ekf_fpga_slam.models import SensorPose, measurement_model, motion_model
from ekf_fpga_slam.protocol import Operation, Reply, Request, Status
from ekf_fpga_slam.reference import ReferenceAccelerator
from ekf_fpga_slam.softcore.config import SoftCoreConfig
from ekf_fpga_slam.softcore.core import SoftCore

R_NOISE = np.diag([0.05 ** 2, (2.0 * math.pi / 180.0) ** 2])


class Scenario:
    """A robot circling in a random landmark field, observed with range and bearing.

    :param seed: random seed
    :param landmarks: landmarks in the field
    :param extent: half-width of the square field [m]
    :param max_range: sensor range [m]
    :param per_frame: at most this many observations per frame
    :param delete_every: the soft-core deletes a landmark predicted in view but not seen in
        this many frames in a row (0 = never)
    :param landmark_noise: ``Predict.Qf`` of every prediction (landmark random walk) [m²]
    """

    DT = 0.1

    def __init__(self, seed: int = 0, landmarks: int = 40, extent: float = 10.0,
                 max_range: float = 6.0, per_frame: int = 4, delete_every: int = 0,
                 landmark_noise: float = 0.0) -> None:
        """Lay out the field and start the soft-core over the reference filter."""
        self.rng = np.random.default_rng(seed)
        self.field = self.rng.uniform(-extent, extent, size=(landmarks, 2))
        self.truth = np.array([0.0, 0.0, 0.0])
        config = SoftCoreConfig(
            range_std=math.sqrt(R_NOISE[0, 0]), bearing_std=math.sqrt(R_NOISE[1, 1]),
            v_std=0.05, omega_std=0.02, init_pos_std=0.01, init_yaw_std=0.01,
            landmark_noise_density=landmark_noise / self.DT, max_predict_period=0.0,
            known_gate_confidence=0.0, delete_misses=delete_every, delete_known=True,
            max_range=max_range)
        self.core = SoftCore(config)
        self.accelerator = ReferenceAccelerator(config.mu_v0, config.Sigma_vv0)
        self.ref = self.accelerator.ekf
        self.max_range = max_range
        self.per_frame = per_frame
        self.frame = 0
        self._stamp_ns = 0
        self._odometry()

    def _odometry(self) -> None:
        self.core.on_odom(self._stamp_ns, 1.0 + self.rng.normal(0, 0.02),
                          0.3 + self.rng.normal(0, 0.01))

    def _observe(self, k: int) -> np.ndarray:
        m = measurement_model(self.truth, self.field[k], SensorPose())
        noise = self.rng.normal(0.0, np.sqrt(np.diag(R_NOISE)))
        return np.asarray(m.z + noise, dtype=np.float64)

    def frames(self, count: int) -> Iterator[list[Operation]]:
        """Yield ``count`` frames, each the list of operations applied to the reference.

        :param count: frames
        :return: an iterator of operation lists
        """
        for _ in range(count):
            yield self.step()

    def step(self) -> list[Operation]:
        """Advance one frame: the soft-core predicts, updates, augments, maybe deletes.

        :return: the operations, already applied to ``self.ref``
        """
        self.frame += 1
        self.truth = motion_model(self.truth, 1.0, 0.3, self.DT).mu_v
        self._stamp_ns += round(self.DT * 1e9)
        dist = np.hypot(*(self.field - self.truth[:2]).T)
        seen = np.flatnonzero(dist < self.max_range)
        self.rng.shuffle(seen)
        seen = seen[:self.per_frame]
        z = np.array([self._observe(int(k)) for k in seen]).reshape(-1, 2)
        xy = np.column_stack([z[:, 0] * np.cos(z[:, 1]), z[:, 0] * np.sin(z[:, 1])])
        self.core.on_frame(self._stamp_ns, xy, seen.astype(np.int64))
        self._odometry()
        ops: list[Operation] = []

        def handle(req: Request) -> Reply:
            reply = self.accelerator.handle(req)
            if reply.status == Status.OK:
                ops.append(req.op)
            return reply
        self.core.run_with(handle)
        return ops
