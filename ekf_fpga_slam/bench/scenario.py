"""Synthetic operation streams for testing and benchmarking the accelerator backends.

A :class:`Scenario` plays the soft-core: it drives a :class:`ReferenceEkf` (float64) with
the velocity motion model and range-bearing observations of a random landmark field and
emits the protocol operations it applied (Predict, Augment, Update, Delete), so any other
implementation can be fed the very same operations and compared with the reference.
"""
from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np

from ekf_fpga_slam.models import (
    SensorPose,
    innovation,
    inverse_measurement,
    measurement_model,
    motion_model,
)
from ekf_fpga_slam.protocol import Augment, Delete, Operation, Predict, Update
from ekf_fpga_slam.reference import ReferenceEkf

R_NOISE = np.diag([0.05 ** 2, (2.0 * math.pi / 180.0) ** 2])


class Scenario:
    """A robot circling in a random landmark field, observed with range and bearing.

    :param seed: random seed
    :param landmarks: landmarks in the field
    :param extent: half-width of the square field [m]
    :param max_range: sensor range [m]
    :param per_frame: at most this many observations per frame
    :param delete_every: delete a random landmark every this many frames (0 = never)
    :param landmark_noise: ``Predict.Qf`` of every prediction (landmark random walk) [m²]
    """

    def __init__(self, seed: int = 0, landmarks: int = 40, extent: float = 10.0,
                 max_range: float = 6.0, per_frame: int = 4, delete_every: int = 0,
                 landmark_noise: float = 0.0) -> None:
        """Lay out the field and start the reference filter."""
        self.rng = np.random.default_rng(seed)
        self.field = self.rng.uniform(-extent, extent, size=(landmarks, 2))
        self.truth = np.array([0.0, 0.0, 0.0])
        self.ref = ReferenceEkf(np.zeros(3), np.eye(3) * 1e-4)
        self.index: dict[int, int] = {}
        self.max_range = max_range
        self.per_frame = per_frame
        self.delete_every = delete_every
        self.landmark_noise = landmark_noise
        self.frame = 0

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
        """Advance one frame: a prediction, then augments and updates, maybe a delete.

        :return: the operations, already applied to ``self.ref``
        """
        self.frame += 1
        ops: list[Operation] = []
        v, w, dt = 1.0, 0.3, 0.1
        self.truth = motion_model(self.truth, v, w, dt).mu_v
        mres = motion_model(self.ref.mu_v, v + self.rng.normal(0, 0.02),
                            w + self.rng.normal(0, 0.01), dt, 0.05, 0.02)
        ops.append(Predict(mres.mu_v, mres.F, mres.Q, self.landmark_noise))
        self.ref.apply(ops[-1])
        dist = np.hypot(*(self.field - self.truth[:2]).T)
        seen = np.flatnonzero(dist < self.max_range)
        self.rng.shuffle(seen)
        for k in seen[:self.per_frame]:
            z = self._observe(int(k))
            if int(k) not in self.index:
                inv = inverse_measurement(self.ref.mu_v, z, SensorPose())
                op: Operation = Augment(int(k), inv.landmark, inv.Gv, inv.Gz, R_NOISE)
                self.index[int(k)] = self.ref.apply(op)
            else:
                i = self.index[int(k)]
                m = measurement_model(self.ref.mu_v, self.ref.landmark(i), SensorPose())
                op = Update(i, innovation(z, m.z), m.Hv, m.Hf, R_NOISE)
                self.ref.apply(op)
            ops.append(op)
        if self.delete_every and self.frame % self.delete_every == 0 and self.index:
            i = int(self.rng.integers(self.ref.n_features))
            last = self.ref.n_features - 1
            inv_index = {v_: k_ for k_, v_ in self.index.items()}
            op = Delete(i)
            self.ref.apply(op)
            del self.index[inv_index[i]]
            if i != last:
                self.index[inv_index[last]] = i
            ops.append(op)
        return ops
