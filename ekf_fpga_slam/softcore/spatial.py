"""A uniform-grid hash of landmark means: the soft-core's spatial index for association.

Landmark means move a little after every update and landmarks come and go (augment, delete
with swap-last compaction), so a static tree would need rebuilding all the time. The grid is
updated incrementally instead: inserting, moving and removing a landmark is O(1), and a disc
query costs O(cells + hits), independent of the map size n for a map of bounded density. The
per-frame association stays O(k log n) or better, with k the landmarks near the sensor.
"""
from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from ekf_fpga_slam.errors import ConfigError, StateError
from ekf_fpga_slam.protocol import all_finite

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


class GridIndex:
    """Landmark indices 0..n−1 bucketed by the grid cell their mean falls in.

    :param cell: cell edge length [m], > 0
    """

    def __init__(self, cell: float) -> None:
        """Start empty."""
        if not (math.isfinite(cell) and cell > 0.0):
            raise ConfigError(f'grid cell must be finite and > 0, not {cell!r}')
        self.cell = float(cell)
        self._cells: dict[tuple[int, int], set[int]] = {}
        self._n = 0
        self._key_buf = np.zeros((16, 2), dtype=np.int64)
        self._xy_buf = np.zeros((16, 2), dtype=np.float64)

    def __len__(self) -> int:
        """Return the number of indexed landmarks."""
        return self._n

    @property
    def _keys(self) -> IntArray:
        return self._key_buf[:self._n]

    @property
    def _xy(self) -> Array:
        return self._xy_buf[:self._n]

    def _key_of(self, xy: Array) -> IntArray:
        return np.floor(np.asarray(xy, dtype=np.float64) / self.cell).astype(np.int64)

    @property
    def points(self) -> Array:
        """The indexed positions (n, 2) (a read-only view)."""
        v = self._xy.view()
        v.flags.writeable = False
        return v

    def append(self, xy: Array) -> int:
        """Index a new landmark at ``xy`` under the next free index.

        :param xy: position (2,)
        :return: its index (the previous length)
        :raises StateError: if xy is not a finite (2,) position
        """
        p = np.asarray(xy, dtype=np.float64).reshape(-1)
        if p.shape != (2,) or not np.all(np.isfinite(p)):
            raise StateError(f'landmark position must be finite of shape (2,), not {xy!r}')
        i = self._n
        key = self._key_of(p)
        if i == self._key_buf.shape[0]:  # amortised O(1) growth
            self._key_buf = np.vstack([self._key_buf, np.zeros_like(self._key_buf)])
            self._xy_buf = np.vstack([self._xy_buf, np.zeros_like(self._xy_buf)])
        self._key_buf[i] = key
        self._xy_buf[i] = p
        self._n = i + 1
        self._cells.setdefault((int(key[0]), int(key[1])), set()).add(i)
        return i

    def move(self, indices: IntArray | list[int] | tuple[int, ...], xy: Array) -> None:
        """Set the positions of ``indices`` to ``xy`` (m, 2), re-bucketing those that change cell.

        :param indices: landmark indices (m,)
        :param xy: their new positions (m, 2)
        :raises StateError: if an index is out of range or the shapes disagree
        """
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        if idx.size == 0:
            return
        p = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        if p.shape[0] != idx.size or not all_finite(p):
            raise StateError(f'positions must be finite of shape ({idx.size}, 2), not {p.shape}')
        n = len(self)
        if idx.min() < 0 or idx.max() >= n:
            raise StateError(f'landmark index must be < {n}, not {idx.tolist()!r}')
        new = self._key_of(p)
        changed = np.flatnonzero(np.any(new != self._keys[idx], axis=1))
        for c in changed.tolist():  # only landmarks that crossed a cell edge
            i = int(idx[c])
            old = (int(self._keys[i, 0]), int(self._keys[i, 1]))
            bucket = self._cells[old]
            bucket.discard(i)
            if not bucket:
                del self._cells[old]
            self._cells.setdefault((int(new[c, 0]), int(new[c, 1])), set()).add(i)
        self._key_buf[idx] = new
        self._xy_buf[idx] = p

    def swap_remove(self, i: int) -> int:
        """Remove landmark ``i``; the last landmark takes index ``i`` (the store's compaction).

        :param i: index to remove
        :return: the old index of the landmark now at ``i`` (== i when i was the last)
        :raises StateError: if i is out of range
        """
        n = len(self)
        if not 0 <= i < n:
            raise StateError(f'landmark index must be < {n}, not {i!r}')
        last = n - 1
        key = (int(self._keys[i, 0]), int(self._keys[i, 1]))
        self._cells[key].discard(i)
        if not self._cells[key]:
            del self._cells[key]
        if last != i:
            lk = (int(self._keys[last, 0]), int(self._keys[last, 1]))
            self._cells[lk].discard(last)
            self._cells[lk].add(i)
            self._key_buf[i] = self._key_buf[last]
            self._xy_buf[i] = self._xy_buf[last]
        self._n = last
        return last

    def query_disc(self, center: Array, radius: float) -> IntArray:
        """Return the indices of landmarks within ``radius`` of ``center``, ascending.

        :param center: (2,)
        :param radius: [m], ≥ 0; ``inf`` returns every landmark
        :return: indices (m,) int64
        :raises StateError: if the radius is negative or NaN
        """
        if not radius >= 0.0:
            raise StateError(f'query radius must be >= 0, not {radius!r}')
        n = len(self)
        if n == 0:
            return np.zeros(0, dtype=np.int64)
        c = np.asarray(center, dtype=np.float64).reshape(2)
        span = radius / self.cell
        if not math.isfinite(radius) or (2.0 * span + 2.0) ** 2 >= len(self._cells):
            cand = np.arange(n, dtype=np.int64)  # the disc covers more cells than are occupied
        else:
            lo = np.floor((c - radius) / self.cell).astype(np.int64)
            hi = np.floor((c + radius) / self.cell).astype(np.int64)
            found: list[int] = []
            for kx in range(int(lo[0]), int(hi[0]) + 1):
                for ky in range(int(lo[1]), int(hi[1]) + 1):
                    b = self._cells.get((kx, ky))
                    if b:
                        found.extend(b)
            if not found:
                return np.zeros(0, dtype=np.int64)
            cand = np.sort(np.fromiter(found, dtype=np.int64, count=len(found)))
        if math.isfinite(radius):
            d = self._xy[cand] - c
            cand = cand[np.einsum('ij,ij->i', d, d) <= radius * radius]
        return cand
