"""The soft-core's bookkeeping of landmarks: the mapped ones and the tentative ones.

:class:`LandmarkTable` mirrors the accelerator's feature order: index i here is feature i
there. It holds what the replies gave (each landmark's last returned mean), the external id
(−1 when unknown), the id → index map, the sighting counters of the deletion policy and the
spatial index of the means. Deletion follows the store's compaction: the last landmark moves
into the freed slot.

:class:`TentativeSet` holds candidate landmarks seen fewer than k times: they live only in
the soft-core until they are promoted (augmented into the accelerator's state) or expire.
"""
from __future__ import annotations

import numpy as np
import numpy.typing as npt

from ekf_fpga_slam.errors import StateError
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
        self._ids[i] = lid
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
            if moved >= 0:
                self._index_of[moved] = i
        self._n = n - 1
        return last

    def clear(self) -> None:
        """Forget every landmark (after a Reset)."""
        self.__init__(self.grid.cell)  # type: ignore[misc]


class TentativeSet:
    """Landmark candidates held by the soft-core until seen k times within a window.

    Each has a position estimate in ``map`` with its covariance (the fusion of its sightings),
    a hit count and the frame number of its first sighting.
    """

    def __init__(self) -> None:
        """Start empty."""
        self.pos = np.zeros((0, 2))
        self.cov = np.zeros((0, 2, 2))
        self.hits = np.zeros(0, dtype=np.int64)
        self.first = np.zeros(0, dtype=np.int64)

    def __len__(self) -> int:
        """Return the number of tentative landmarks."""
        return int(self.hits.shape[0])

    def add(self, pos: Array, cov: Array, frame: int) -> int:
        """Start a tentative landmark from one sighting.

        :param pos: position in ``map`` (2,)
        :param cov: its covariance (2, 2)
        :param frame: frame number
        :return: its index in the set
        """
        self.pos = np.vstack([self.pos, np.asarray(pos, dtype=np.float64).reshape(1, 2)])
        self.cov = np.concatenate([self.cov, np.asarray(cov, dtype=np.float64).reshape(1, 2, 2)])
        self.hits = np.append(self.hits, 1)
        self.first = np.append(self.first, int(frame))
        return len(self) - 1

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

    def fuse(self, i: int, pos: Array, cov: Array) -> None:
        """Fuse one more sighting into tentative landmark ``i`` (information form).

        :param i: index in the set
        :param pos: sighting position (2,)
        :param cov: its covariance (2, 2)
        """
        Ia = np.linalg.inv(self.cov[i])
        Ib = np.linalg.inv(cov)
        P = np.linalg.inv(Ia + Ib)
        self.pos[i] = P @ (Ia @ self.pos[i] + Ib @ pos)
        self.cov[i] = 0.5 * (P + P.T)
        self.hits[i] += 1

    def remove(self, mask: npt.NDArray[np.bool_]) -> int:
        """Drop the tentative landmarks where ``mask`` is set.

        :param mask: (t,) bool
        :return: how many were dropped
        """
        keep = ~mask
        dropped = int(mask.sum())
        self.pos, self.cov = self.pos[keep], self.cov[keep]
        self.hits, self.first = self.hits[keep], self.first[keep]
        return dropped

    def clear(self) -> None:
        """Forget every tentative landmark."""
        self.__init__()  # type: ignore[misc]
