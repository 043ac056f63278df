"""The checkpoint payload's layouts: what each store writes and how each file loads.

A checkpoint (:mod:`ekf_fpga_slam.accelerator.checkpoint`: the file format, its header and
checks) carries Σ in one of two layouts, 'dense' (the banked store) and 'packed-lower' (the
host store). This module streams Σ in chunks of at most 4 MiB: the sections each layout
writes (:func:`dense_sections`, :func:`packed_sections`) and the four converters that read a
layout into either store (:func:`dense_to_dense`, :func:`dense_to_host`,
:func:`packed_to_dense`, :func:`packed_to_host`).
"""
from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO

import numpy as np
import numpy.typing as npt

from ekf_fpga_slam.accelerator.config import R_DIM, S_DIM
from ekf_fpga_slam.accelerator.store import BankedStore
from ekf_fpga_slam.errors import CheckpointError

if TYPE_CHECKING:
    from ekf_fpga_slam.accelerator.host import HostSnapshot, HostStore

#: the largest block of Σ streamed at once [bytes]
CHUNK_BYTES = 4 << 20
I64 = np.dtype(np.int64)
F64 = np.dtype(np.float64)


def read_exact(f: BinaryIO, n: int, path: Path, what: str) -> bytes:
    """Read exactly n bytes.

    :param f: the open file
    :param n: bytes
    :param path: the file's name (for the error)
    :param what: what the bytes are (for the error)
    :return: the bytes
    :raises CheckpointError: if the file ends first (truncated)
    """
    data = f.read(n)
    if len(data) != n:
        raise CheckpointError(f'checkpoint {str(path)!r} must hold {n} bytes of {what}, '
                              f'found {len(data)} (truncated)')
    return data


def row_chunks(dim: int, itemsize: int) -> Iterator[tuple[int, int]]:
    """Split the rows of a dim × dim matrix into ranges of at most ~4 MiB (≥ 1 row)."""
    rows = max(1, CHUNK_BYTES // max(1, dim * itemsize))
    for r0 in range(0, dim, rows):
        yield r0, min(dim, r0 + rows)


def tri(a: int) -> int:
    """Words in the first a rows of a lower triangle (diagonal included)."""
    return a * (a + 1) // 2


def tri_chunks(d: int, itemsize: int) -> Iterator[tuple[int, int]]:
    """Split the rows of a d × d lower triangle into ranges of at most ~4 MiB (≥ 1 row)."""
    budget = max(1, CHUNK_BYTES // max(1, itemsize))
    a0 = 0
    while a0 < d:
        a1 = min(d, max(a0 + 1, (math.isqrt(8 * (tri(a0) + budget) + 1) - 1) // 2))
        yield a0, a1
        a0 = a1


@dataclass
class Section:
    """One payload section of a file being written: its header entry and its bytes."""

    name: str
    dtype: str
    shape: tuple[int, ...]
    nbytes: int
    chunks: Iterable[bytes]


def le_bytes(a: npt.ArrayLike, dt: np.dtype[Any]) -> bytes:
    """Return an array's bytes as little-endian ``dt``, C order."""
    return np.ascontiguousarray(a, dtype=dt.newbyteorder('<')).tobytes()


def dense_sections(store: BankedStore, ids: npt.NDArray[np.int64]) -> list[Section]:
    """Return the 'dense' layout's sections of a banked store: ids, μ, the active Σ.

    :param store: the banked store
    :param ids: landmark ids (capacity,)
    :return: the sections, Σ streamed by rows
    """
    dim, n = store.dim, store.n_features
    dt = np.dtype(store.dtype)
    S = store.Sigma

    def sigma() -> Iterator[bytes]:
        for r0, r1 in row_chunks(dim, dt.itemsize):
            yield le_bytes(S[r0:r1, :dim], dt)

    return [
        Section('ids', 'int64', (n,), 8 * n, [le_bytes(ids[:n], I64)]),
        Section('mu', dt.name, (dim,), dt.itemsize * dim, [le_bytes(store.mu[:dim, 0], dt)]),
        Section('Sigma', dt.name, (dim, dim), dt.itemsize * dim * dim, sigma()),
    ]


def packed_sections(host: HostStore | HostSnapshot, ids: npt.NDArray[np.int64]
                    ) -> list[Section]:
    """Return the 'packed-lower' layout's sections of the host store, deferred work as it is.

    :param host: the host backend's store, or a snapshot of it
    :param ids: landmark ids (capacity,)
    :return: the sections, Σ_ff's lower triangle streamed by rows
    """
    n = host.n_features
    d, dim = S_DIM * n, host.dim
    dt = np.dtype(host.dtype)
    F, Lv, Lf = host.pending_state()
    k, r = (0 if F is None else 1), int(Lv.shape[0])

    def triangle() -> Iterator[bytes]:
        for a0, a1 in tri_chunks(d, dt.itemsize):
            yield le_bytes(host.triangle_rows(a0, a1), dt)

    return [
        Section('ids', 'int64', (n,), 8 * n, [le_bytes(ids[:n], I64)]),
        Section('mu', 'float64', (dim,), 8 * dim, [le_bytes(host.mu[:dim], F64)]),
        Section('Sigma_vv', 'float64', (R_DIM, R_DIM), 8 * R_DIM * R_DIM,
                 [le_bytes(host.Svv, F64)]),
        Section('Sigma_vf', dt.name, (R_DIM, d), dt.itemsize * R_DIM * d,
                 [le_bytes(host.Svf[:, :d], dt)]),
        Section('F', 'float64', (k, R_DIM, R_DIM), 8 * k * R_DIM * R_DIM,
                 [le_bytes(F, F64)] if F is not None else []),
        Section('L_v', 'float64', (r, R_DIM), 8 * r * R_DIM, [le_bytes(Lv, F64)]),
        Section('L_f', dt.name, (r, d), dt.itemsize * r * d, [le_bytes(Lf, dt)]),
        Section('Sigma_ff', dt.name, (tri(d),), dt.itemsize * tri(d), triangle()),
    ]


class Reader:
    """Reads a verified payload's sections in order, as little-endian arrays."""

    def __init__(self, f: BinaryIO, path: Path) -> None:
        self.f, self.path = f, path

    def array(self, what: str, dtype: np.dtype[Any], count: int) -> npt.NDArray[Any]:
        """Read the next ``count`` words of a section.

        :param what: the section (for the error)
        :param dtype: its word type
        :param count: words
        :return: a read-only 1-D array
        :raises CheckpointError: if the file ends first
        """
        raw = read_exact(self.f, dtype.itemsize * count, self.path, what)
        return np.frombuffer(raw, dtype=dtype.newbyteorder('<'))


def lower_mask(a0: int, a1: int) -> npt.NDArray[np.bool_]:
    """(a1 − a0, a1) mask of the lower triangle's entries in rows [a0, a1)."""
    return np.arange(a1)[None, :] <= np.arange(a0, a1)[:, None]


def dense_to_dense(rd: Reader, store: BankedStore, dim: int) -> None:
    """Stream a dense Σ into the banked store's Σ, row blocks as they are."""
    dt = np.dtype(store.dtype)
    S = store.Sigma
    for r0, r1 in row_chunks(dim, dt.itemsize):
        S[r0:r1, :dim] = rd.array('Sigma', dt, dim * (r1 - r0)).reshape(r1 - r0, dim)


def dense_to_host(rd: Reader, host: HostStore, n: int
                   ) -> tuple[npt.NDArray[np.float64], npt.NDArray[Any]]:
    """Stream a dense Σ into the host triangle (lower triangle taken); return Σ_vv, Σ_vf."""
    dt = np.dtype(host.dtype)
    dim = R_DIM + S_DIM * n
    Svv = np.zeros((R_DIM, R_DIM))
    Svf = np.empty((R_DIM, S_DIM * n), dtype=dt)
    for r0, r1 in row_chunks(dim, dt.itemsize):
        blk = rd.array('Sigma', dt, dim * (r1 - r0)).reshape(r1 - r0, dim)
        for r in range(r0, min(r1, R_DIM)):
            Svv[r] = blk[r - r0, :R_DIM]
        g0 = max(r0, R_DIM)
        if g0 < r1:
            part = blk[g0 - r0:]
            a0, a1 = g0 - R_DIM, r1 - R_DIM
            Svf[:, a0:a1] = part[:, :R_DIM].T
            host.load_triangle_rows(a0, a1, part[:, R_DIM:R_DIM + a1][lower_mask(a0, a1)])
    return np.tril(Svv) + np.tril(Svv, -1).T, Svf


def packed_to_dense(rd: Reader, store: BankedStore, n: int, Svv: npt.NDArray[Any],
                     Svf: npt.NDArray[Any], F: npt.NDArray[Any] | None, Lv: npt.NDArray[Any],
                     Lf: npt.NDArray[Any]) -> None:
    """Stream a packed triangle into the dense Σ, the deferred work applied (float64)."""
    dt = np.dtype(store.dtype)
    d = S_DIM * n
    S = store.Sigma
    r = Lv.shape[0]
    Lf64 = Lf.astype(np.float64)
    vf = Svf.astype(np.float64)
    if F is not None:
        vf = F @ vf
    if r:
        vf -= Lv.T @ Lf64
    S[:R_DIM, :R_DIM] = Svv.astype(dt)
    S[:R_DIM, R_DIM:R_DIM + d] = vf.astype(dt)
    S[R_DIM:R_DIM + d, :R_DIM] = vf.T.astype(dt)
    for a0, a1 in tri_chunks(d, dt.itemsize):
        vals = rd.array('Sigma_ff', dt, tri(a1) - tri(a0))
        mask = lower_mask(a0, a1)
        if r:
            vals = (vals.astype(np.float64)
                    - (Lf64[:, a0:a1].T @ Lf64[:, :a1])[mask]).astype(dt)
        S[R_DIM + a0:R_DIM + a1, R_DIM:R_DIM + a1][mask] = vals
        S[R_DIM:R_DIM + a1, R_DIM + a0:R_DIM + a1].T[mask] = vals


def packed_to_host(rd: Reader, host: HostStore, n: int) -> None:
    """Stream a packed triangle into the host store's triangle as it is.

    :param rd: the payload, at the ``Sigma_ff`` section
    :param host: the host backend's store
    :param n: landmarks
    """
    dt = np.dtype(host.dtype)
    for a0, a1 in tri_chunks(S_DIM * n, dt.itemsize):
        host.load_triangle_rows(a0, a1, rd.array('Sigma_ff', dt, tri(a1) - tri(a0)))
