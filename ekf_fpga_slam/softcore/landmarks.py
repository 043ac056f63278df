"""The soft-core's bookkeeping of landmarks: the mapped ones and the tentative ones.

:class:`LandmarkTable` mirrors the accelerator's feature order: index i here is feature i
there. It holds what the replies gave (each landmark's last returned mean), the external id
(−1 when unknown), the id → index map, the sighting counters of the deletion policy and the
spatial index of the means. Deletion follows the store's compaction: the last landmark moves
into the freed slot.

:class:`TentativeSet` holds candidate landmarks seen fewer than k times: they live only in
the soft-core until they are promoted (augmented into the accelerator's state) or expire. It
is robot-centric and keeps each candidate's sightings, so that a confirmed landmark's earlier
sightings still update the filter (see :class:`TentativeSet`).
"""
from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from ekf_fpga_slam.errors import StateError
from ekf_fpga_slam.models import motion_model, se2_compose, se2_inverse
from ekf_fpga_slam.softcore.spatial import GridIndex

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


class LandmarkTable:
    """Per-feature data in the accelerator's index order.

    :param cell: grid cell of the spatial index [m]
    """

    def __init__(self, cell: float) -> None:
        """Start empty."""
        self.grid = GridIndex(cell)
        self._n = 0
        self._ids = np.zeros(16, dtype=np.int64)
        self._hits = np.zeros(16, dtype=np.int64)
        self._misses = np.zeros(16, dtype=np.int64)
        self._born = np.zeros(16, dtype=np.int64)
        self._first = np.zeros((16, 2))
        self._index_of: dict[int, int] = {}

    def __len__(self) -> int:
        """Return the number of mapped landmarks."""
        return self._n

    @property
    def means(self) -> Array:
        """The last returned mean of every landmark (n, 2), read-only."""
        return self.grid.points

    @property
    def ids(self) -> IntArray:
        """External ids (n,), −1 for landmarks found by association; a read-only view."""
        v = self._ids[:self._n].view()
        v.flags.writeable = False
        return v

    @property
    def hits(self) -> IntArray:
        """How often each landmark was observed (n,), including its initialisation."""
        return self._hits[:self._n]

    @property
    def misses(self) -> IntArray:
        """Consecutive frames each landmark was predicted in view but not observed (n,)."""
        return self._misses[:self._n]

    @property
    def first(self) -> Array:
        """Each landmark's first estimate (n, 2), for first-estimate Jacobians.

        That is its mean when it was augmented, or when the soft-core learnt of it from the
        accelerator (resume); writable, for re-linearisation.
        """
        return self._first[:self._n]

    @property
    def born(self) -> IntArray:
        """The frame number each landmark was augmented in (n,)."""
        return self._born[:self._n]

    def index_of(self, landmark_id: int) -> int | None:
        """Return the feature index of a known external id, or None when unmapped.

        :param landmark_id: external id ≥ 0
        :return: the index or None
        """
        return self._index_of.get(int(landmark_id))

    def append(self, mean: Array, landmark_id: int, frame: int = 0) -> int:
        """Record a landmark the accelerator has just added at the next index.

        :param mean: its position (2,)
        :param landmark_id: external id, −1 when unknown
        :param frame: the frame number it was augmented in
        :return: its index
        :raises StateError: if the id is already mapped or is below −1
        """
        lid = int(landmark_id)
        if lid < -1:
            raise StateError(f'landmark id must be >= -1, not {lid!r}')
        if lid >= 0 and lid in self._index_of:
            raise StateError(f'landmark id must be new, not {lid!r} (index {self._index_of[lid]})')
        i = self.grid.append(mean)
        if i == self._ids.shape[0]:
            grow = self._ids.shape[0]
            self._ids = np.concatenate([self._ids, np.zeros(grow, dtype=np.int64)])
            self._hits = np.concatenate([self._hits, np.zeros(grow, dtype=np.int64)])
            self._misses = np.concatenate([self._misses, np.zeros(grow, dtype=np.int64)])
            self._born = np.concatenate([self._born, np.zeros(grow, dtype=np.int64)])
            self._first = np.concatenate([self._first, np.zeros((grow, 2))])
        self._ids[i] = lid
        self._first[i] = mean
        self._born[i] = int(frame)
        self._hits[i] = 1
        self._misses[i] = 0
        if lid >= 0:
            self._index_of[lid] = i
        self._n = i + 1
        return i

    def set_means(self, indices: tuple[int, ...] | IntArray, means: Array) -> None:
        """Refresh the means the accelerator returned.

        :param indices: feature indices (m,)
        :param means: their positions (m, 2)
        """
        self.grid.move(np.asarray(indices, dtype=np.int64), means)

    def swap_remove(self, i: int) -> int:
        """Forget landmark ``i``; the last landmark takes index ``i`` (store compaction).

        :param i: feature index deleted in the accelerator
        :return: the former index of the landmark now at ``i``
        :raises StateError: if i is out of range
        """
        n = self._n
        if not 0 <= i < n:
            raise StateError(f'feature index must be < {n}, not {i!r}')
        last = self.grid.swap_remove(i)
        gone = int(self._ids[i])
        if gone >= 0:
            del self._index_of[gone]
        if last != i:
            moved = int(self._ids[last])
            self._ids[i] = moved
            self._hits[i] = self._hits[last]
            self._misses[i] = self._misses[last]
            self._born[i] = self._born[last]
            self._first[i] = self._first[last]
            if moved >= 0:
                self._index_of[moved] = i
        self._n = n - 1
        return last

    def clear(self) -> None:
        """Forget every landmark (after a Reset)."""
        self.__init__(self.grid.cell)  # type: ignore[misc]


def compose_jacobians(a: Array, b: Array) -> tuple[Array, Array]:
    """Return ∂(a ⊕ b)/∂a and ∂(a ⊕ b)/∂b for one pose a (3,) and poses b (m, 3).

    :param a: pose (3,)
    :param b: poses (m, 3)
    :return: J_a (m, 3, 3) and J_b (3, 3), the same for every b
    """
    c, s = math.cos(float(a[2])), math.sin(float(a[2]))
    m = b.shape[0]
    Ja = np.tile(np.eye(3), (m, 1, 1))
    Ja[:, 0, 2] = -s * b[:, 0] - c * b[:, 1]
    Ja[:, 1, 2] = c * b[:, 0] - s * b[:, 1]
    Jb = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return Ja, Jb


def local_motion(v: float, omega: float, dt: float, v_std: float, omega_std: float
                 ) -> tuple[Array, Array]:
    """Return one prediction step's motion in the robot frame it starts from, and its noise.

    The velocity model α is invariant under moving the start pose, so the step from the
    origin is the step from any pose expressed in that pose's frame (models.motion_model).

    :param v: linear velocity [m/s]
    :param omega: angular velocity [rad/s]
    :param dt: interval [s], ≥ 0
    :param v_std: σ of v [m/s]
    :param omega_std: σ of ω [rad/s]
    :return: δ (3,) and its covariance Q_δ (3, 3), both in the frame at the step's start
    """
    m = motion_model(np.zeros(3), v, omega, dt, v_std, omega_std)
    return m.mu_v, m.Q


class TentativeSet:
    """Landmark candidates held by the soft-core until seen k times within a window.

    Everything here is robot-centric: positions are in the robot's base frame at the last
    prediction, and :meth:`propagate` carries them along with every prediction step (the
    odometry between two sightings is their only relative error, so two sightings of one
    landmark are compared without the robot's absolute uncertainty, which they share).

    Each tentative landmark has a position estimate ``pos`` with covariance ``cov`` (the
    fusion of its sightings), a hit count and the frame number of its first sighting. Its
    sightings are kept too (:meth:`sightings`): the range-bearing measurement, the pose of
    the robot that took it relative to the current robot frame, and that relative pose's
    covariance (the odometry noise since), so that once the landmark is confirmed the
    sightings can still be applied to the filter as updates instead of being thrown away.
    """

    def __init__(self) -> None:
        """Start empty."""
        self.pos = np.zeros((0, 2))
        self.cov = np.zeros((0, 2, 2))
        self.hits = np.zeros(0, dtype=np.int64)
        self.first = np.zeros(0, dtype=np.int64)
        self.uid = np.zeros(0, dtype=np.int64)
        self._next_uid = 0
        self._s_owner = np.zeros(0, dtype=np.int64)
        self._s_z = np.zeros((0, 2))
        self._s_pose = np.zeros((0, 3))
        self._s_cov = np.zeros((0, 3, 3))

    def __len__(self) -> int:
        """Return the number of tentative landmarks."""
        return int(self.hits.shape[0])

    @property
    def n_sightings(self) -> int:
        """Sightings buffered over every tentative landmark."""
        return int(self._s_owner.shape[0])

    def add(self, pos: Array, cov: Array, frame: int, z: Array | None = None) -> int:
        """Start a tentative landmark from one sighting.

        :param pos: position in the robot frame (2,)
        :param cov: its covariance (2, 2)
        :param frame: frame number
        :param z: the sighting's (range, bearing), buffered when given
        :return: its index in the set
        """
        self.pos = np.vstack([self.pos, np.asarray(pos, dtype=np.float64).reshape(1, 2)])
        self.cov = np.concatenate([self.cov, np.asarray(cov, dtype=np.float64).reshape(1, 2, 2)])
        self.hits = np.append(self.hits, 1)
        self.first = np.append(self.first, int(frame))
        self.uid = np.append(self.uid, self._next_uid)
        self._next_uid += 1
        i = len(self) - 1
        if z is not None:
            self._record(i, z)
        return i

    def _record(self, i: int, z: Array) -> None:
        self._s_owner = np.append(self._s_owner, self.uid[i])
        self._s_z = np.vstack([self._s_z, np.asarray(z, dtype=np.float64).reshape(1, 2)])
        self._s_pose = np.vstack([self._s_pose, np.zeros((1, 3))])
        self._s_cov = np.concatenate([self._s_cov, np.zeros((1, 3, 3))])

    def sightings(self, i: int) -> tuple[Array, Array, Array]:
        """Return the buffered sightings of tentative landmark ``i``, oldest first.

        :param i: index in the set
        :return: z (s, 2) (range, bearing); the pose of the robot that took each (s, 3) in
            the current robot frame; its covariance (s, 3, 3)
        :raises StateError: if i is out of range
        """
        if not 0 <= i < len(self):
            raise StateError(f'tentative index must be < {len(self)}, not {i!r}')
        sel = self._s_owner == self.uid[i]
        return self._s_z[sel].copy(), self._s_pose[sel].copy(), self._s_cov[sel].copy()

    def propagate(self, delta: Array, Q: Array) -> None:
        """Move everything into the robot frame after one prediction step.

        :param delta: the step in the frame it starts from (3,) (see :func:`local_motion`)
        :param Q: its covariance (3, 3)
        """
        if len(self) == 0:
            return
        e = se2_inverse(np.asarray(delta, dtype=np.float64).reshape(3))
        c, s = math.cos(float(e[2])), math.sin(float(e[2]))
        Rot = np.array([[c, -s], [s, c]])
        dx, dy = float(delta[0]), float(delta[1])
        cd, sd = math.cos(float(delta[2])), math.sin(float(delta[2]))
        De = np.array([[-cd, -sd, sd * dx - cd * dy],       # ∂(⊖δ)/∂δ
                       [sd, -cd, cd * dx + sd * dy],
                       [0.0, 0.0, -1.0]])
        Qe = De @ Q @ De.T                                   # covariance of ⊖δ
        # points: p' = e ⊕ p
        p = self.pos
        Jp = np.zeros((p.shape[0], 2, 3))
        Jp[:, 0, 0] = Jp[:, 1, 1] = 1.0
        Jp[:, 0, 2] = -s * p[:, 0] - c * p[:, 1]
        Jp[:, 1, 2] = c * p[:, 0] - s * p[:, 1]
        self.pos = p @ Rot.T + e[:2]
        cov = Rot @ self.cov @ Rot.T + Jp @ Qe @ Jp.transpose(0, 2, 1)
        self.cov = 0.5 * (cov + cov.transpose(0, 2, 1))
        # sighting poses: d' = e ⊕ d
        if self.n_sightings:
            Ja, Jb = compose_jacobians(e, self._s_pose)
            self._s_pose = se2_compose(e, self._s_pose)
            P = Jb @ self._s_cov @ Jb.T + Ja @ Qe @ Ja.transpose(0, 2, 1)
            self._s_cov = 0.5 * (P + P.transpose(0, 2, 1))

    def distances(self, pos: Array, cov: Array) -> Array:
        """Return d² between sightings and tentative landmarks (independent errors assumed).

        :param pos: sighting positions (k, 2)
        :param cov: their covariances (k, 2, 2)
        :return: d² (k, t)
        """
        k, t = pos.shape[0], len(self)
        if k == 0 or t == 0:
            return np.full((k, t), np.inf)
        d = pos[:, None, :] - self.pos[None, :, :]
        S = cov[:, None, :, :] + self.cov[None, :, :, :]
        a, b, c = S[..., 0, 0], S[..., 0, 1], S[..., 1, 1]
        det = a * c - b * b
        ok = (a > 0.0) & (det > 0.0)
        d2 = (c * d[..., 0] ** 2 - 2.0 * b * d[..., 0] * d[..., 1] + a * d[..., 1] ** 2)
        return np.asarray(np.where(ok, d2 / np.where(ok, det, 1.0), np.inf), dtype=np.float64)

    def fuse(self, i: int, pos: Array, cov: Array, z: Array | None = None) -> None:
        """Fuse one more sighting into tentative landmark ``i`` (information form).

        :param i: index in the set
        :param pos: sighting position (2,)
        :param cov: its covariance (2, 2)
        :param z: the sighting's (range, bearing), buffered when given
        """
        Ia = np.linalg.inv(self.cov[i])
        Ib = np.linalg.inv(cov)
        P = np.linalg.inv(Ia + Ib)
        self.pos[i] = P @ (Ia @ self.pos[i] + Ib @ pos)
        self.cov[i] = 0.5 * (P + P.T)
        self.hits[i] += 1
        if z is not None:
            self._record(i, z)

    def remove(self, mask: npt.NDArray[np.bool_]) -> int:
        """Drop the tentative landmarks where ``mask`` is set, with their sightings.

        :param mask: (t,) bool
        :return: how many were dropped
        """
        keep = ~mask
        dropped = int(mask.sum())
        if self.n_sightings:
            alive = np.isin(self._s_owner, self.uid[keep])
            self._s_owner, self._s_z = self._s_owner[alive], self._s_z[alive]
            self._s_pose, self._s_cov = self._s_pose[alive], self._s_cov[alive]
        self.pos, self.cov = self.pos[keep], self.cov[keep]
        self.hits, self.first = self.hits[keep], self.first[keep]
        self.uid = self.uid[keep]
        return dropped

    def clear(self) -> None:
        """Forget every tentative landmark."""
        self.__init__()  # type: ignore[misc]
