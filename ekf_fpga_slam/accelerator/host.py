"""The ``host`` functional backend: the EKF done the way the hardware wishes it could.

Same operations and results as the ``emulate`` backend (to float32 accuracy), but the
O(n²) work is ONE in-place pass over the covariance's lower triangle per update:

* Σ − W S Wᵀ with W = Σ̄Hᵀ S⁻¹ equals Σ − ℓ ℓᵀ with ℓ = (Σ̄Hᵀ) chol(S)⁻ᵀ (m × 2), so an
  update is a rank-2 symmetric downdate (:mod:`ekf_fpga_slam.accelerator.host_kernels`)
  plus μ += Wν. Σ̄Hᵀ with the sparse H needs only the robot rows and the two columns of
  feature i, gathered from the stored triangle in O(m).
* Storage (:class:`HostStore`): Σ_vv (3 × 3, float64, always current), Σ_vf (3 × d, the
  store's dtype, dense) and the lower triangle of Σ_ff (d × d, d = 2n) panel-packed in
  one flat preallocated array; μ (float64). Nothing moves when a landmark is added.
* Lazy work: predictions are not applied to Σ_vf; their Jacobians compose
  (Σ_vf ← F_k…F_1 Σ_vf) and are applied when an update, augment or read needs Σ_vf.
  Downdates are deferred too (``fuse`` > 1): the factors ℓ of several observations
  stack into L (r × m, r ≤ MAX_RANK = 16) and one pass applies Σ ← Σ − LᵀL, when L is
  full or at :meth:`HostStore.flush` (the offload server flushes once per input, so a
  frame of up to ``fuse`` detections costs one pass). Every read accounts for
  what is pending, so the state is always exactly
  ``Σ_vf = F_acc·Σ_vf[store] − L_vᵀ L_f`` and ``Σ_ff = Σ_ff[store] − L_fᵀ L_f``.
* No temporaries of the covariance's size anywhere; every accessor (means, 2 × 2
  marginals, cross-covariances) is O(n) or O(k).

Timing (cycles, FLOPs, bytes per bank) does not come from here: the Accelerator derives it
from the same Schedule for every backend.
"""
from __future__ import annotations

import mmap
import time
import weakref
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from ekf_fpga_slam.accelerator.backend import Backend, charge
from ekf_fpga_slam.accelerator.config import AcceleratorConfig
from ekf_fpga_slam.accelerator.health import HealthMonitor, HealthReport
from ekf_fpga_slam.accelerator.host_kernels import (
    MAX_RANK,
    PANEL_ROWS,
    Downdater,
    PanelLayout,
    Pass,
)
from ekf_fpga_slam.accelerator.schedule import (
    Schedule,
    SmOp,
    frame_pass_schedule,
    has_landmark_noise,
)
from ekf_fpga_slam.accelerator.store import BankedStore, FloatArray, Ref
from ekf_fpga_slam.errors import CapacityError, ConfigError, NumericalError, StateError
from ekf_fpga_slam.models import R_DIM, S_DIM, wrap_angle
from ekf_fpga_slam.protocol import (
    Augment,
    Delete,
    Operation,
    Predict,
    Read,
    Reset,
    Update,
    all_finite,
)

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
AnyArray = npt.NDArray[Any]

#: observations per covariance pass by default: the most one pass of the kernel applies
FRAME_FUSE = MAX_RANK // S_DIM



def _sym(a: Array) -> Array:
    return 0.5 * (a + a.T)


def triangle_pieces(layout: PanelLayout, ff: AnyArray, a0: int, a1: int
                    ) -> Iterator[tuple[AnyArray, AnyArray, int]]:
    """Yield (panel rows view, lower mask, offset into the packed rows) covering [a0, a1).

    The packed rows are the canonical lower triangle, row-major: row i holds columns
    0..i, so rows [a0, a1) hold T(a1) − T(a0) words (T(a) = a(a+1)/2).

    :param layout: the panel geometry of ``ff``
    :param ff: a panel-packed triangle (a store's, or a snapshot of it)
    :param a0: first row
    :param a1: one past the last row
    :raises StateError: if the rows are outside the capacity
    """
    if not 0 <= a0 <= a1 <= layout.dim_cap:
        raise StateError(f'triangle rows must satisfy 0 <= a0 <= a1 <= {layout.dim_cap}, '
                         f'not {a0}..{a1}')
    h = layout.h
    ro = layout.row_offset
    r0 = a0
    while r0 < a1:
        p = r0 // h
        r1 = min(a1, (p + 1) * h)
        w = (p + 1) * h
        start = int(ro[r0])
        view = ff[start:start + (r1 - r0) * w].reshape(r1 - r0, w)
        rows = np.arange(r0, r1, dtype=np.int64)[:, None]
        width = min(w, r1)
        mask = np.arange(width, dtype=np.int64)[None, :] <= rows
        yield view[:, :width], mask, (r0 * (r0 + 1) - a0 * (a0 + 1)) // 2
        r0 = r1


def packed_rows(layout: PanelLayout, ff: AnyArray, a0: int, a1: int) -> AnyArray:
    """Return rows [a0, a1) of a panel-packed triangle, packed row-major (row i: columns 0..i).

    :param layout: the panel geometry of ``ff``
    :param ff: the panel-packed triangle
    :param a0: first row
    :param a1: one past the last row
    :return: (T(a1) − T(a0),), T(a) = a(a+1)/2
    :raises StateError: if the rows are outside the capacity
    """
    out = np.empty((a1 * (a1 + 1) - a0 * (a0 + 1)) // 2, dtype=ff.dtype)
    for view, mask, off in triangle_pieces(layout, ff, a0, a1):
        k = int(np.count_nonzero(mask))
        out[off:off + k] = view[mask]
    return out


#: a change to the triangle logged while a snapshot is copied: ('pass', L (r × d), d) or
#: ('diag', positions, values added)
Redo = tuple[str, AnyArray, Any]


@dataclass
class HostSnapshot:
    """The host store's state at one instant, for a checkpoint written while it goes on.

    What :func:`~.checkpoint_layouts.packed_sections` reads from a :class:`HostStore`. The
    small arrays were copied at the instant; the triangle's panels were copied earlier,
    one step at a time while the store went on (:meth:`HostStore.begin_snapshot`), panel p
    after the first ``versions[p]`` logged changes. :meth:`roll_forward` applies to each
    panel the changes logged after its copy, with the store's own kernel, so the copy
    becomes the triangle of the instant to the bit (a pass is the same computation panel
    by panel); the writer does that on its own thread before it writes.

    :ivar layout: the panel geometry
    :ivar ff: the copied triangle (panel-packed, rows < 2n valid)
    :ivar n_features: landmarks
    :ivar mu: μ (3 + 2n,)
    :ivar Svv: Σ_vv
    :ivar Svf: Σ_vf as stored (3, 2n)
    :ivar F: composed pending predictions or None
    :ivar Lv: pending downdate factors, robot part
    :ivar Lf: pending downdate factors, landmark part
    :ivar versions: changes logged before each panel's copy (non-decreasing)
    :ivar redo: the changes logged, in order
    :ivar kernel: the store's downdate kernel
    :ivar pace: the writer sleeps this many times as long as it worked on each block
    """

    layout: PanelLayout
    ff: AnyArray
    n_features: int
    mu: Array
    Svv: Array
    Svf: AnyArray
    F: Array | None
    Lv: Array
    Lf: AnyArray
    versions: IntArray
    redo: list[Redo]
    kernel: Downdater
    pace: float = 0.0
    rolled: bool = False

    @property
    def dtype(self) -> np.dtype[Any]:
        """The triangle's dtype."""
        return self.ff.dtype

    @property
    def dim(self) -> int:
        """State dimension m = 3 + 2n."""
        return R_DIM + S_DIM * self.n_features

    def pending_state(self) -> tuple[Array | None, Array, AnyArray]:
        """Return the deferred work (see :meth:`HostStore.pending_state`), copies."""
        return (None if self.F is None else self.F.copy(), self.Lv.copy(), self.Lf.copy())

    def _paced(self, t0: float) -> None:
        if self.pace > 0:
            time.sleep(self.pace * (time.perf_counter() - t0))

    def roll_forward(self) -> None:
        """Apply to every panel the changes logged after its copy (once; paced).

        Change i (1-based) applies to the panels copied before it: those with
        ``versions[p] < i``, a prefix of the panels.
        """
        if self.rolled:
            return
        for i, (kind, a, b) in enumerate(self.redo, start=1):
            t0 = time.perf_counter()
            k = int(np.searchsorted(self.versions, i, side='left'))   # panels [0, k)
            if kind == 'pass':
                self.kernel.apply_panels(self.ff, int(b), a, 0, k)
            else:
                keep = a < self.layout.panel_offset(k) if k < self.layout.panels else \
                    np.ones(a.size, dtype=bool)
                pos = a[keep]
                self.ff[pos] = (self.ff[pos].astype(np.float64) + b[keep]).astype(self.dtype)
            self._paced(t0)
        self.redo = []
        self.rolled = True

    def triangle_rows(self, a0: int, a1: int) -> AnyArray:
        """Return rows [a0, a1) of the snapshot's triangle (see :meth:`HostStore.triangle_rows`).

        Paced: the writer then sleeps ``pace`` times as long, leaving the cores to the store.
        """
        self.roll_forward()
        t0 = time.perf_counter()
        out = packed_rows(self.layout, self.ff, a0, a1)
        self._paced(t0)
        return out


@dataclass
class _SnapshotInProgress:
    """A snapshot being copied: panels [0, next) of [0, end) copied, and what changed since."""

    end: int                                  # complete panels of the used triangle at start
    versions: IntArray                        # changes logged before each panel's copy
    next: int = 0
    redo: list[Redo] = field(default_factory=list)


class HostStore:
    """EKF-SLAM state with a one-pass, in-place, symmetric covariance update.

    :param capacity: the most landmarks the store holds
    :param dtype: 'float32' (default, the paper's precision) or 'float64'
    :param kernel: 'auto', 'c' or 'blas' (see :class:`~.host_kernels.Downdater`)
    :param threads: kernel threads (default: the CPUs this process may use)
    :param fuse: observations whose downdates one pass applies at most (1 = a pass per
        update, at most FRAME_FUSE = MAX_RANK // 2); fewer when :meth:`flush` comes first
    :param mu_v: initial pose (3,)
    :param Sigma_vv: initial pose covariance (3, 3)
    :param panel_rows: rows per panel of the packed triangle
    :raises ConfigError: on a bad capacity, dtype, kernel or fuse
    """

    def __init__(self, capacity: int, dtype: str = 'float32', *, kernel: str = 'auto',
                 threads: int | None = None, fuse: int = 1,
                 mu_v: AnyArray | None = None, Sigma_vv: AnyArray | None = None,
                 panel_rows: int = PANEL_ROWS) -> None:
        """Allocate the store (pages never touched cost no resident memory)."""
        if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 0:
            raise ConfigError(f'capacity must be an integer >= 0, not {capacity!r}')
        if dtype not in ('float32', 'float64'):
            raise ConfigError(f"dtype must be 'float32' or 'float64', not {dtype!r}")
        if isinstance(fuse, bool) or not isinstance(fuse, int) or not 1 <= fuse <= FRAME_FUSE:
            raise ConfigError(f'fuse must be an integer in [1, {FRAME_FUSE}], not {fuse!r}')
        self.capacity = capacity
        self.dtype = np.dtype(dtype)
        self.fuse = fuse
        self.d_cap = S_DIM * capacity
        self.layout = PanelLayout(self.d_cap, panel_rows)
        self.kernel = Downdater(self.layout, self.dtype, kernel, threads)
        self._finalizer = weakref.finalize(self, self.kernel.close)
        try:
            self.ff: AnyArray = np.zeros(self.layout.size, dtype=self.dtype)
        except MemoryError:
            gib = self.layout.size * self.dtype.itemsize / 2**30
            raise CapacityError(f'capacity {capacity} needs a {gib:.1f} GiB covariance '
                                f'triangle ({dtype}), more than this machine can allocate: '
                                f'lower capacity') from None
        self.Svf: AnyArray = np.zeros((R_DIM, self.d_cap), dtype=self.dtype)
        self.mu: Array = np.zeros(R_DIM + self.d_cap, dtype=np.float64)
        self.ids: IntArray = np.full(capacity, -1, dtype=np.int64)
        self.Svv: Array = np.zeros((R_DIM, R_DIM))
        self._Lf: AnyArray = np.zeros((MAX_RANK, self.d_cap), dtype=self.dtype)
        self._Lv: Array = np.zeros((MAX_RANK, R_DIM))
        self._rank = 0
        self._F: Array | None = None
        self._pending: tuple[int, int, Array, Array, Array, Array | None] | None = None
        self._inflight: Pass | None = None
        self._snap: AnyArray | None = None             # the snapshot buffer, kept for reuse
        self._snap_map: mmap.mmap | None = None
        self._snap_touched = 0                         # words of it touched so far
        self._snapshot: _SnapshotInProgress | None = None
        self._snap_held = False                        # a writer reads the buffer
        #: snapshots begun and given up (something other than a pass wrote the triangle)
        self.snapshots_aborted = 0
        self.n_features = 0
        #: O(m²) passes over the triangle so far
        self.passes = 0
        self.reset(np.zeros(3) if mu_v is None else mu_v,
                   np.eye(3) * 1e-6 if Sigma_vv is None else Sigma_vv)

    # -- geometry and plain accessors -------------------------------------------------------
    @property
    def kernel_name(self) -> str:
        """The downdate kernel in use: 'c' or 'blas'."""
        return self.kernel.name

    @property
    def dim(self) -> int:
        """State dimension m = 3 + 2n."""
        return R_DIM + S_DIM * self.n_features

    @property
    def pending_rank(self) -> int:
        """Rank of the downdate not yet applied to the stored triangle."""
        return self._rank

    def sync(self) -> None:
        """Wait for the pass in flight (if any): afterwards ``ff`` and ``_Lf`` are quiescent.

        Every method that reads or writes the triangle or the factors calls this first, so
        only code touching ``ff`` directly needs it.
        """
        w = self._inflight
        if w is not None:
            self._inflight = None
            w()

    # -- snapshots for checkpoints written while the store goes on -----------------------
    @property
    def snapshot_in_progress(self) -> bool:
        """Whether a snapshot was begun and is not complete yet."""
        return self._snapshot is not None

    def begin_snapshot(self) -> None:
        """Begin a snapshot: its triangle is copied by :meth:`snapshot_step`, a step at a time.

        Nothing is copied now and the store goes on as usual. Each step copies the next
        complete panels of the triangle as they are then; every change to the triangle
        meanwhile (a covariance pass: its factors; a diagonal addition) is logged. The
        snapshot is taken when the last of those panels is copied: the small arrays and the
        partly filled panels at the end then, and the log lets the writer bring the earlier
        panels to that instant (:meth:`HostSnapshot.roll_forward`). Anything else that
        writes the triangle's rows (a deletion, a reset, a load) gives the snapshot up
        (``snapshots_aborted``).

        :raises StateError: if a snapshot is in progress or a writer still holds the last one
        """
        if self._snapshot is not None or self._snap_held:
            raise StateError('a snapshot must be begun when none is in progress or being '
                             'written, not while one is')
        self.enable_snapshots()
        end = S_DIM * self.n_features // self.layout.h
        self._snapshot = _SnapshotInProgress(end, np.zeros(end, dtype=np.int64))

    def enable_snapshots(self) -> None:
        """Keep a snapshot buffer beside the triangle, its pages touched as the map grows.

        A snapshot is then copied into memory that is already mapped: its steps pay no page
        faults (at 12,000 landmarks a first touch of the 1.1 GiB costs hundreds of
        milliseconds). The price is a second copy of the used triangle in memory. The buffer
        asks for transparent huge pages where Linux has them.

        :raises CapacityError: if the buffer (the triangle's size at capacity) cannot be mapped
        """
        if self._snap is None:
            nbytes = max(self.layout.size, 1) * self.dtype.itemsize
            try:
                mm = mmap.mmap(-1, nbytes)
            except (OSError, MemoryError, OverflowError) as exc:
                raise CapacityError(f'a snapshot buffer of {nbytes / 2**30:.1f} GiB must be '
                                    f'mappable for checkpoints in the background, not: '
                                    f'{exc}') from None
            if hasattr(mmap, 'MADV_HUGEPAGE'):
                try:
                    mm.madvise(mmap.MADV_HUGEPAGE)
                except OSError:
                    pass                            # not supported here: small pages
            self._snap_map = mm
            self._snap = np.frombuffer(mm, dtype=self.dtype, count=self.layout.size)
            self._snap_touched = 0
        self._touch_snapshot()

    def _touch_snapshot(self) -> None:
        """Touch the snapshot buffer's pages up to the used triangle.

        The pages touched here are never part of a snapshot in progress or held: those end
        at the used triangle of their start, which was touched then.
        """
        if self._snap is None:
            return
        used = self.layout.used(S_DIM * self.n_features)
        if used > self._snap_touched:
            self._snap[self._snap_touched:used] = 0
            self._snap_touched = used

    def snapshot_step(self, max_bytes: int, pace: float = 0.0) -> HostSnapshot | None:
        """Copy up to ``max_bytes`` more of the triangle (never waiting for a pass).

        :param max_bytes: the most bytes copied by this call (at least one panel)
        :param pace: passed to the :class:`HostSnapshot` (its writer's pacing)
        :return: the snapshot once the last panel is copied (its buffer is then held until
            :meth:`release_snapshot`), else None
        """
        sn = self._snapshot
        if sn is None:
            return None
        w = self._inflight
        if w is not None and not w.done():
            return None                       # a pass is writing the triangle: copy later
        self.sync()
        assert self._snap is not None
        lay, item = self.layout, self.dtype.itemsize
        clock = len(sn.redo)
        while sn.next < sn.end and max_bytes > 0:
            o0, o1 = lay.panel_offset(sn.next), lay.panel_offset(sn.next + 1)
            self._snap[o0:o1] = self.ff[o0:o1]
            sn.versions[sn.next] = clock
            max_bytes -= (o1 - o0) * item
            sn.next += 1
        if sn.next < sn.end:
            return None
        # the instant: the rest of the triangle (partly filled panels), the small arrays
        n, r = self.n_features, self._rank
        d = S_DIM * n
        o0, o1 = lay.panel_offset(sn.end), lay.used(d)
        if o1 > o0:
            self._snap[o0:o1] = self.ff[o0:o1]
        state = HostSnapshot(self.layout, self._snap, n, self.mu[:R_DIM + d].copy(),
                             self.Svv.copy(), self.Svf[:, :d].copy(),
                             None if self._F is None else self._F.copy(),
                             self._Lv[:r].copy(), self._Lf[:r, :d].copy(), sn.versions,
                             sn.redo, self.kernel, pace)
        self._snapshot = None
        self._snap_held = True
        return state

    def release_snapshot(self) -> None:
        """Give the snapshot buffer back (its writer has finished with it)."""
        self._snap_held = False

    def abort_snapshot(self) -> None:
        """Give up the snapshot in progress (e.g. the triangle's rows are about to move)."""
        if self._snapshot is not None:
            self._snapshot = None             # the buffer is only written by its own steps
            self.snapshots_aborted += 1

    @property
    def mu_v(self) -> Array:
        """Robot pose (3,), a copy."""
        return self.mu[:R_DIM].copy()

    @property
    def Sigma_vv(self) -> Array:
        """Robot covariance (3, 3), a copy."""
        return self.Svv.copy()

    def mean(self) -> Array:
        """Return the whole state mean μ (m,), a copy.

        :return: μ
        """
        return self.mu[:self.dim].copy()

    def landmark_means(self) -> Array:
        """Return every landmark's position, O(n).

        :return: (n, 2), a copy
        """
        return self.mu[R_DIM:self.dim].reshape(self.n_features, S_DIM).copy()

    def landmark_ids(self) -> IntArray:
        """Return every landmark's external id (−1 = unknown).

        :return: (n,), a copy
        """
        return self.ids[:self.n_features].copy()

    def _indices(self, indices: object) -> IntArray:
        n = self.n_features
        if indices is None:
            return np.arange(n, dtype=np.int64)
        ix = np.asarray(indices)
        if ix.size == 0:
            return np.zeros(0, dtype=np.int64)
        if ix.dtype.kind not in 'iu' or ix.ndim != 1:
            raise StateError(f'feature indices must be a 1-D integer sequence, not {indices!r}')
        bad = ix[(ix < 0) | (ix >= n)]
        if bad.size:
            raise StateError(f'feature index must be < {n}, not {int(bad[0])!r}')
        return ix.astype(np.int64)

    def _check_index(self, i: int) -> None:
        if not 0 <= i < self.n_features:
            raise StateError(f'feature index must be < {self.n_features}, not {i!r}')

    def marginals(self, indices: object = None) -> Array:
        """Return the 2 × 2 marginal covariances Σ_fifi, O(k) (all landmarks: O(n)).

        :param indices: feature indices (default: every landmark)
        :return: (k, 2, 2) float64
        :raises StateError: on an index out of range
        """
        ix = self._indices(indices)
        self.sync()
        a = S_DIM * ix
        ro = self.layout.row_offset
        out = np.empty((ix.size, 2, 2))
        out[:, 0, 0] = self.ff[ro[a] + a]
        out[:, 1, 0] = self.ff[ro[a + 1] + a]
        out[:, 1, 1] = self.ff[ro[a + 1] + a + 1]
        r = self._rank
        if r:
            La = self._Lf[:r, a].astype(np.float64)
            Lb = self._Lf[:r, a + 1].astype(np.float64)
            out[:, 0, 0] -= np.einsum('rk,rk->k', La, La)
            out[:, 1, 0] -= np.einsum('rk,rk->k', Lb, La)
            out[:, 1, 1] -= np.einsum('rk,rk->k', Lb, Lb)
        out[:, 0, 1] = out[:, 1, 0]
        return out

    def _vf_cols(self, cols: IntArray) -> Array:
        """Return the true Σ_vf[:, cols] (3, len(cols)), every pending term applied."""
        v = self.Svf[:, cols].astype(np.float64)
        if self._F is not None:
            v = self._F @ v
        r = self._rank
        if r:
            v -= self._Lv[:r].T @ self._Lf[:r, cols].astype(np.float64)
        return v

    def cross(self, indices: object = None) -> Array:
        """Return the robot–landmark cross covariances Σ_vfi, O(k).

        :param indices: feature indices (default: every landmark)
        :return: (k, 3, 2) float64
        :raises StateError: on an index out of range
        """
        ix = self._indices(indices)
        cols = (S_DIM * ix[:, None] + np.arange(S_DIM)).reshape(-1)
        v = self._vf_cols(cols)
        return np.ascontiguousarray(v.reshape(R_DIM, ix.size, S_DIM).transpose(1, 0, 2))

    def _ff_cols(self, a: int, width: int) -> Array:
        """Return the true Σ_ff[:, a:a+width] (d, width) over the active d, O(d·width)."""
        self.sync()
        d = S_DIM * self.n_features
        out = np.empty((d, width))
        for k in range(width):
            out[:, k] = self.ff[self.layout.column_index(a + k, d)]
        r = self._rank
        if r:
            out -= self._Lf[:r, :d].T @ self._Lf[:r, a:a + width].astype(np.float64)
        return out

    def row(self, s: int) -> Array:
        """Return row s of the whole state covariance Σ (m,), O(m).

        :param s: state index (0..2 robot, 3 + 2i + k landmark i)
        :return: Σ[s, :]
        :raises StateError: if s is out of range
        """
        m = self.dim
        if not 0 <= s < m:
            raise StateError(f'state index must be < {m}, not {s!r}')
        d = m - R_DIM
        out = np.empty(m)
        if s < R_DIM:
            out[:R_DIM] = self.Svv[s]
            out[R_DIM:] = self._vf_cols(np.arange(d, dtype=np.int64))[s]
        else:
            a = s - R_DIM
            out[:R_DIM] = self._vf_cols(np.array([a], dtype=np.int64))[:, 0]
            out[R_DIM:] = self._ff_cols(a, 1)[:, 0]
        return out

    def to_dense(self, max_dim: int = 4096) -> Array:
        """Return the whole covariance Σ (m, m) in float64 — for tests and small maps.

        :param max_dim: refuse larger states (the dense copy costs 8·m² bytes)
        :return: Σ
        :raises StateError: if m > max_dim
        """
        m = self.dim
        if m > max_dim:
            raise StateError(f'state dimension must be <= {max_dim} for a dense copy, '
                             f'not {m}')
        d = m - R_DIM
        out = np.empty((m, m))
        out[:R_DIM, :R_DIM] = self.Svv
        vf = self._vf_cols(np.arange(d, dtype=np.int64))
        out[:R_DIM, R_DIM:] = vf
        out[R_DIM:, :R_DIM] = vf.T
        self.sync()
        i, j = np.tril_indices(d)
        ff = np.empty((d, d))
        ff[i, j] = self.ff[self.layout.row_offset[i] + j]
        ff[j, i] = ff[i, j]
        r = self._rank
        if r:
            Lf = self._Lf[:r, :d].astype(np.float64)
            ff -= Lf.T @ Lf
        out[R_DIM:, R_DIM:] = ff
        return out

    def gather(self, rows: object, cols: object, pairs: bool = False) -> Array:
        """Return elements of the whole covariance Σ, read from the valid triangle.

        :param rows: state row indices
        :param cols: state column indices
        :param pairs: elements (rows[k], cols[k]) instead of the block rows × cols
        :return: (len(rows), len(cols)), or (len(rows),) for pairs, float64
        :raises StateError: on an index outside the state or mismatched pairs
        """
        r_ix = np.asarray(rows, dtype=np.int64).reshape(-1)
        c_ix = np.asarray(cols, dtype=np.int64).reshape(-1)
        m = self.dim
        for name, ix in (('row', r_ix), ('column', c_ix)):
            if ix.size and (int(ix.min()) < 0 or int(ix.max()) >= m):
                raise StateError(f'{name} indices must be in [0, {m}), not '
                                 f'{int(ix.min())}..{int(ix.max())}')
        if pairs:
            if r_ix.shape != c_ix.shape:
                raise StateError(f'pairs need equal lengths, not {r_ix.size} and {c_ix.size}')
            R, C = r_ix, c_ix
        elif r_ix.size and c_ix.size and int(r_ix.max()) < R_DIM and int(c_ix.max()) < R_DIM:
            return self.Svv[r_ix[:, None], c_ix]             # within Σ_vv (every reply's)
        else:
            R, C = (g.reshape(-1) for g in np.meshgrid(r_ix, c_ix, indexing='ij'))
        hi, lo = np.maximum(R, C), np.minimum(R, C)
        out = np.empty(R.shape)
        vv = hi < R_DIM
        out[vv] = self.Svv[hi[vv], lo[vv]]
        vf = (lo < R_DIM) & ~vv
        if np.any(vf):
            cols_f = hi[vf] - R_DIM
            out[vf] = self._vf_cols(cols_f)[lo[vf], np.arange(cols_f.size)]
        ff = lo >= R_DIM
        if np.any(ff):
            self.sync()
            a, b = hi[ff] - R_DIM, lo[ff] - R_DIM
            val = self.ff[self.layout.row_offset[a] + b].astype(np.float64)
            r = self._rank
            if r:
                val -= np.einsum('rk,rk->k', self._Lf[:r, a].astype(np.float64),
                                 self._Lf[:r, b].astype(np.float64))
            out[ff] = val
        return out if pairs else out.reshape(r_ix.size, c_ix.size)

    # -- checkpoint state: streamed in row ranges, never dense --------------------------------
    def _triangle_pieces(self, a0: int, a1: int) -> Iterator[tuple[AnyArray, AnyArray, int]]:
        return triangle_pieces(self.layout, self.ff, a0, a1)

    def triangle_rows(self, a0: int, a1: int) -> AnyArray:
        """Return rows [a0, a1) of the stored lower triangle of Σ_ff, packed row-major.

        Row i holds columns 0..i. The values are as stored: deferred downdates
        (:meth:`pending_state`) are not applied.

        :param a0: first row
        :param a1: one past the last row
        :return: (T(a1) − T(a0),) in the store's dtype, T(a) = a(a+1)/2
        :raises StateError: if the rows are outside the capacity
        """
        self.sync()
        return packed_rows(self.layout, self.ff, a0, a1)

    def load_triangle_rows(self, a0: int, a1: int, values: AnyArray) -> None:
        """Write rows [a0, a1) of the stored lower triangle of Σ_ff (see :meth:`triangle_rows`).

        :param a0: first row
        :param a1: one past the last row
        :param values: the packed rows (T(a1) − T(a0),)
        :raises StateError: if the rows are outside the capacity or the length is wrong
        """
        want = (a1 * (a1 + 1) - a0 * (a0 + 1)) // 2
        vals = np.asarray(values).reshape(-1)
        if vals.size != want:
            raise StateError(f'triangle rows {a0}..{a1} must hold {want} values, '
                             f'not {vals.size}')
        self.sync()
        self.abort_snapshot()
        for view, mask, off in self._triangle_pieces(a0, a1):
            k = int(np.count_nonzero(mask))
            view[mask] = vals[off:off + k]

    def pending_state(self) -> tuple[Array | None, Array, AnyArray]:
        """Return the deferred work, so that a checkpoint can save it exactly.

        The state is ``Σ_vf = F·Σ_vf[store] − L_vᵀ L_f`` and ``Σ_ff = Σ_ff[store] − L_fᵀ L_f``.

        :return: the composed predictions F (3, 3) or None, L_v (r, 3) float64 and
            L_f (r, d) in the store's dtype, copies
        """
        self.sync()
        r, d = self._rank, S_DIM * self.n_features
        return (None if self._F is None else self._F.copy(), self._Lv[:r].copy(),
                self._Lf[:r, :d].copy())

    def load_state(self, n_features: int, mu: AnyArray, Sigma_vv: AnyArray, Sigma_vf: AnyArray,
                   F: AnyArray | None, Lv: AnyArray, Lf: AnyArray,
                   ids: AnyArray | None = None) -> None:
        """Replace everything but the triangle (:meth:`load_triangle_rows` loads that).

        :param n_features: landmarks
        :param mu: μ (3 + 2n,)
        :param Sigma_vv: Σ_vv (3, 3)
        :param Sigma_vf: Σ_vf as stored (3, 2n)
        :param F: composed pending predictions (3, 3) or None
        :param Lv: pending downdate factors, robot part (r, 3)
        :param Lf: pending downdate factors, landmark part (r, 2n)
        :param ids: external landmark ids (n,) (default: all −1, unknown)
        :raises StateError: if n exceeds the capacity or a shape does not fit n
        """
        if not 0 <= n_features <= self.capacity:
            raise StateError(f'n_features must be in [0, {self.capacity}], not {n_features!r}')
        d = S_DIM * n_features
        r = np.shape(Lv)[0] if np.ndim(Lv) == 2 else -1
        shapes = {'mu': (np.shape(mu), (R_DIM + d,)), 'Sigma_vv': (np.shape(Sigma_vv),
                                                                  (R_DIM, R_DIM)),
                  'Sigma_vf': (np.shape(Sigma_vf), (R_DIM, d)),
                  'L_v': (np.shape(Lv), (r, R_DIM)), 'L_f': (np.shape(Lf), (r, d))}
        if F is not None:
            shapes['F'] = (np.shape(F), (R_DIM, R_DIM))
        for name, (got, want) in shapes.items():
            if got != want:
                raise StateError(f'{name} must have shape {want}, not {got}')
        if not 0 <= r <= MAX_RANK:
            raise StateError(f'the pending rank must be in [0, {MAX_RANK}], not {r}')
        self.sync()
        self.abort_snapshot()
        self.n_features = n_features
        self.mu[:R_DIM + d] = mu
        self.Svv = np.array(Sigma_vv, dtype=np.float64)
        self.Svf[:, :d] = Sigma_vf
        self._F = None if F is None else np.array(F, dtype=np.float64)
        self._Lv[:r] = Lv
        self._Lf[:r, :d] = Lf
        self._rank = r
        self._pending = None
        self.ids[:] = -1
        if ids is not None:
            self.ids[:n_features] = np.asarray(ids, dtype=np.int64).reshape(n_features)
        self._touch_snapshot()

    # -- the operations ---------------------------------------------------------------------
    def apply(self, op: Operation) -> int:
        """Apply one protocol operation (fully or not at all).

        :param op: the operation
        :return: the new landmark's index for Augment, −1 otherwise
        :raises StateError: on an index out of range
        :raises CapacityError: when an Augment exceeds the capacity
        :raises NumericalError: if S is not positive definite
        """
        if isinstance(op, Predict):
            self.predict(op.mu_v, op.F, op.Q)
        elif isinstance(op, Update):
            self.update(op.index, op.nu, op.Hv, op.Hf, op.R)
        elif isinstance(op, Augment):
            return self.augment(op.mu_f, op.Gv, op.Gz, op.R, op.landmark_id)
        elif isinstance(op, Delete):
            self.delete(op.index)
        elif isinstance(op, Reset):
            self.reset(op.mu_v, op.Sigma_vv)
        elif not isinstance(op, Read):
            raise StateError(f'op must be an Operation, not {op!r}')
        return -1

    def reset(self, mu_v: AnyArray, Sigma_vv: AnyArray) -> None:
        """Clear the map and restart from a pose (O(1): the triangle is not cleared).

        :param mu_v: pose (3,)
        :param Sigma_vv: pose covariance (3, 3)
        """
        self.sync()
        self.abort_snapshot()
        self.mu[:R_DIM] = np.asarray(mu_v, dtype=np.float64).reshape(R_DIM)
        self.Svv = _sym(np.asarray(Sigma_vv, dtype=np.float64).reshape(R_DIM, R_DIM))
        self.n_features = 0
        self._rank = 0
        self._F = None
        self._pending = None

    def predict(self, mu_v: AnyArray, F: AnyArray, Q: AnyArray, Qf: float = 0.0) -> None:
        """Prediction (2)–(4): μ_v, Σ_vv now; Σ_vf ← F Σ_vf deferred (composed), O(1).

        :param mu_v: predicted pose (3,)
        :param F: motion Jacobian (3, 3)
        :param Q: process noise (3, 3)
        :param Qf: added to every landmark variance (the landmark random walk), O(n) now
        """
        if Qf:
            self.add_to_variances(np.zeros(R_DIM), np.full((self.n_features, S_DIM), Qf))
        F = np.asarray(F, dtype=np.float64)
        self.mu[:R_DIM] = mu_v
        self.Svv = _sym(F @ self.Svv @ F.T + np.asarray(Q, dtype=np.float64))
        self._F = F.copy() if self._F is None else F @ self._F
        r = self._rank
        if r:
            self._Lv[:r] = self._Lv[:r] @ F.T

    def _apply_F(self) -> None:
        """Apply the composed predictions to the stored Σ_vf (O(d))."""
        if self._F is None:
            return
        d = S_DIM * self.n_features
        if d:
            vf = self.Svf[:, :d]
            vf[...] = self._F @ vf.astype(np.float64)
        self._F = None

    def flush(self) -> None:
        """Apply everything pending: the composed predictions and the stacked downdates."""
        self._apply_F()
        r = self._rank
        if not r:
            return
        d = S_DIM * self.n_features
        self.sync()                                  # one pass at a time on the triangle
        sn = self._snapshot
        if sn is not None and sn.next:        # panels already copied: log the pass for them
            sn.redo.append(('pass', self._Lf[:r, :d].copy(), d))
        # the pass runs on the kernel's workers; the next access to ff or _Lf waits for it
        self._inflight = self.kernel.submit(self.ff, d, self._Lf[:r])
        if d:
            vf = self.Svf[:, :d]
            vf[...] = vf.astype(np.float64) - self._Lv[:r].T @ self._Lf[:r, :d]
        self._rank = 0
        self.passes += 1

    def innovation(self, i: int, Hv: AnyArray, Hf: AnyArray, R: AnyArray) -> Array:
        """First half of an update: Σ̄Hᵀ (O(m) gathers) and S (11); the state is untouched.

        :param i: feature index
        :param Hv: ∂γ/∂x_v (2, 3)
        :param Hf: ∂γ/∂f_i (2, 2)
        :param R: measurement noise (2, 2)
        :return: S (2, 2) float64
        :raises StateError: if i is out of range
        """
        self._check_index(i)
        Hv = np.asarray(Hv, dtype=np.float64)
        Hf = np.asarray(Hf, dtype=np.float64)
        d = S_DIM * self.n_features
        a = S_DIM * i
        vf = self.Svf[:, :d].astype(np.float64)                      # Σ_vf (3, d)
        if self._F is not None:   # the composed predictions, applied here, stored by correct():
            vf = self._F @ vf     # a refused update leaves the state as it was, bit for bit
        r = self._rank
        if r:
            vf -= self._Lv[:r].T @ self._Lf[:r, :d]
        cf = self._ff_cols(a, S_DIM)                                 # Σ_ff[:, a:a+2] (d, 2)
        Pv = self.Svv @ Hv.T + vf[:, a:a + S_DIM] @ Hf.T             # Σ̄Hᵀ, robot rows
        Pf = vf.T @ Hv.T + cf @ Hf.T                                 # Σ̄Hᵀ, feature rows
        S = _sym(Hv @ Pv + Hf @ Pf[a:a + S_DIM] + np.asarray(R, dtype=np.float64))
        self._pending = (i, d, Pv, Pf, S, self._F)
        return S

    def correct(self, nu: AnyArray) -> None:
        """Second half of the update :meth:`innovation` prepared: (12), (5), (6).

        :param nu: innovation (2,)
        :raises StateError: without a prepared innovation, or if the state changed since
        :raises NumericalError: if S is not positive definite (state untouched)
        """
        if self._pending is None:
            raise StateError('correct() must follow innovation(), not come on its own')
        i, d, Pv, Pf, S, F_at = self._pending
        self._pending = None
        if d != S_DIM * self.n_features or self._F is not F_at:
            raise StateError(f'the state must not change between innovation() and correct() '
                             f'(feature {i})')
        try:
            C = np.linalg.cholesky(S)
        except np.linalg.LinAlgError as exc:
            raise NumericalError(f'S must be positive definite, not {S.tolist()!r}') from exc
        if not all_finite(C):
            raise NumericalError(f'S must be finite, not {S.tolist()!r}')
        Ci = np.linalg.inv(C)
        self._apply_F()                         # the update goes ahead: store the predictions
        lv = Pv @ Ci.T                                               # ℓ = Σ̄Hᵀ C⁻ᵀ
        lf = Pf @ Ci.T
        g = Ci @ np.asarray(nu, dtype=np.float64)                     # Wν = ℓ C⁻¹ν
        if self._rank + S_DIM > MAX_RANK:
            self.flush()
        self.sync()                                  # _Lf is about to change
        self.mu[:R_DIM] += lv @ g                                    # (5)
        self.mu[R_DIM:R_DIM + d] += lf @ g
        self.mu[2] = wrap_angle(float(self.mu[2]))
        self.Svv = _sym(self.Svv - lv @ lv.T)                         # (6), robot block
        r = self._rank
        self._Lv[r:r + S_DIM] = lv.T
        self._Lf[r:r + S_DIM, :d] = lf.T
        self._rank = r + S_DIM
        if self._rank >= S_DIM * self.fuse:
            self.flush()                                             # (6), one pass

    def update(self, i: int, nu: AnyArray, Hv: AnyArray, Hf: AnyArray, R: AnyArray) -> None:
        """Update with one observation of landmark i: (11), (12), (5), (6).

        :param i: feature index
        :param nu: innovation (2,)
        :param Hv: ∂γ/∂x_v (2, 3)
        :param Hf: ∂γ/∂f_i (2, 2)
        :param R: measurement noise (2, 2)
        :raises StateError: if i is out of range
        :raises NumericalError: if S is not positive definite (state untouched)
        """
        self.innovation(i, Hv, Hf, R)
        self.correct(nu)

    def augment(self, mu_f: AnyArray, Gv: AnyArray, Gz: AnyArray, R: AnyArray,
                landmark_id: int) -> int:
        """Add landmark l: Σ_ll = G_v Σ_vv G_vᵀ + G_z R G_zᵀ, Σ_lx = G_v Σ_vx, O(m).

        Pending downdates stay pending (the new rows get their share of L).

        :param mu_f: position (2,)
        :param Gv: ∂l/∂x_v (2, 3)
        :param Gz: ∂l/∂z (2, 2)
        :param R: measurement noise (2, 2)
        :param landmark_id: external id (−1 unknown)
        :return: the new landmark's index
        :raises CapacityError: if the store is full
        """
        n = self.n_features
        if n >= self.capacity:
            raise CapacityError(f'landmarks must be <= capacity {self.capacity}, not {n + 1}')
        Gv = np.asarray(Gv, dtype=np.float64)
        Gz = np.asarray(Gz, dtype=np.float64)
        self._apply_F()
        self.sync()
        d = S_DIM * n
        r = self._rank
        Lv = self._Lv[:r]
        Lf_new = (Lv @ Gv.T).astype(self.dtype)                      # (r, 2)
        Lf_new64 = Lf_new.astype(np.float64)
        Sll = _sym(Gv @ self.Svv @ Gv.T + Gz @ np.asarray(R, dtype=np.float64) @ Gz.T)
        ll = Sll + Lf_new64.T @ Lf_new64
        lf = Gv @ self.Svf[:, :d].astype(np.float64)                # stored Σ_lf (2, d)
        ro = self.layout.row_offset
        self.ff[ro[d]:ro[d] + d] = lf[0]
        self.ff[ro[d] + d] = ll[0, 0]
        self.ff[ro[d + 1]:ro[d + 1] + d] = lf[1]
        self.ff[ro[d + 1] + d] = ll[1, 0]
        self.ff[ro[d + 1] + d + 1] = ll[1, 1]
        self.Svf[:, d:d + S_DIM] = self.Svv @ Gv.T + Lv.T @ Lf_new64
        self._Lf[:r, d:d + S_DIM] = Lf_new
        self.mu[R_DIM + d:R_DIM + d + S_DIM] = mu_f
        self.ids[n] = landmark_id
        self.n_features = n + 1
        self._touch_snapshot()
        return n

    def join(self, regs: dict[str, AnyArray]) -> None:
        """Join a local map (sequential map joining, see :func:`~.schedule.join_schedule`).

        New rows Σ_nG = A_n Σ_bG, Σ_nn = A_n Σ_bb A_nᵀ + Rot Σ_ll Rotᵀ, Σ_bn, then
        Σ_bg = J_b Σ_bg (a composed prediction) and Σ_bb; O(m·L + L²), no pass.

        :param regs: the join registers (:func:`~.schedule.join_registers`, float64)
        :raises CapacityError: if the joined map exceeds the capacity
        """
        An = np.asarray(regs['An'], dtype=np.float64)
        L = An.shape[0] // S_DIM
        n = self.n_features
        if n + L > self.capacity:
            raise CapacityError(f'landmarks must be <= capacity {self.capacity}, not {n + L}')
        self.flush()
        self.sync()
        Jb, Jr = (np.asarray(regs[k], dtype=np.float64) for k in ('Jb', 'Jr'))
        Rot = np.asarray(regs['Rot'], dtype=np.float64)
        SL = np.asarray(regs['SL'], dtype=np.float64)        # (l_1, …, l_L, x_r) order
        muN = np.asarray(regs['muN'], dtype=np.float64).reshape(-1)
        d, dl = S_DIM * n, S_DIM * L
        vf = self.Svf[:, :d].astype(np.float64)
        Svv = self.Svv
        if L:
            B = np.kron(np.eye(L), Rot)
            Sll, Slr, Srr = SL[:dl, :dl], SL[:dl, dl:], SL[dl:, dl:]
            nG = An @ vf                                         # (2L, d)
            nn = _sym(An @ Svv @ An.T + B @ Sll @ B.T)
            bn = Jb @ Svv @ An.T + Jr @ Slr.T @ B.T              # (3, 2L)
            ro = self.layout.row_offset
            for k in range(dl):
                row = ro[d + k]
                self.ff[row:row + d] = nG[k]
                self.ff[row + d:row + d + k + 1] = nn[k, :k + 1]
            self.Svf[:, d:d + dl] = bn
            self.mu[R_DIM + d:R_DIM + d + dl] = muN[R_DIM:]
            self.ids[n:n + L] = -1
        else:
            Srr = SL
        self.Svf[:, :d] = Jb @ vf
        self.Svv = _sym(Jb @ Svv @ Jb.T + Jr @ Srr @ Jr.T)
        self.mu[:R_DIM] = muN[:R_DIM]
        self.mu[2] = wrap_angle(float(self.mu[2]))
        self.n_features = n + L
        self._touch_snapshot()

    def fuse_pair(self, g: int, n: int) -> Array:
        """First half of fusing feature n into g (h = f_g − f_n = 0, R = 0): S; O(m).

        :meth:`correct` with the returned ν finishes it.

        :param g: the kept feature
        :param n: its duplicate
        :return: ν (2,) float64 (S is kept for :meth:`correct`)
        :raises StateError: if an index is out of range
        """
        self._check_index(g)
        self._check_index(n)
        self._apply_F()
        d = S_DIM * self.n_features
        a, c = S_DIM * g, S_DIM * n
        vf = self._vf_cols(np.arange(d, dtype=np.int64))
        Pv = vf[:, a:a + S_DIM] - vf[:, c:c + S_DIM]                 # Σ̄Hᵀ, robot rows
        Pf = self._ff_cols(a, S_DIM) - self._ff_cols(c, S_DIM)        # Σ̄Hᵀ, feature rows
        S = _sym(Pf[a:a + S_DIM] - Pf[c:c + S_DIM])
        self._pending = (g, d, Pv, Pf, S, self._F)   # (_F is None: applied above)
        return self.mu[R_DIM + c:R_DIM + c + S_DIM] - self.mu[R_DIM + a:R_DIM + a + S_DIM]

    def add_to_variances(self, robot: AnyArray, landmarks: AnyArray) -> None:
        """Add to Σ's diagonal (health repairs, landmark noise): Σ_vv, Σ_ff variances += values.

        Adding to the stored diagonal is exact with deferred work pending (the pending terms
        are differences applied later), so nothing is flushed.

        :param robot: (3,) added to Σ_vv's variances
        :param landmarks: (n, 2) added to each landmark's two variances
        :raises StateError: on a shape that does not match the state
        """
        rv = np.asarray(robot, dtype=np.float64)
        lf = np.asarray(landmarks, dtype=np.float64)
        if rv.shape != (R_DIM,) or lf.shape != (self.n_features, S_DIM):
            raise StateError(f'additions must have shapes (3,) and ({self.n_features}, 2), '
                             f'not {rv.shape} and {lf.shape}')
        self.sync()
        self.Svv = self.Svv + np.diag(rv)
        d = np.arange(S_DIM * self.n_features, dtype=np.int64)
        pos = self.layout.row_offset[d] + d
        sn = self._snapshot
        if sn is not None and sn.next:        # panels already copied: log the addition
            sn.redo.append(('diag', pos.copy(), lf.reshape(-1).copy()))
        self.ff[pos] = (self.ff[pos].astype(np.float64) + lf.reshape(-1)).astype(self.dtype)

    def delete(self, i: int) -> None:
        """Remove landmark i; the last landmark moves into its slot, O(m).

        :param i: feature index
        :raises StateError: if i is out of range
        """
        self._check_index(i)
        self.flush()
        self.sync()
        self.abort_snapshot()                        # rows move
        last = self.n_features - 1
        if i != last:
            d_old = S_DIM * self.n_features
            a, b = S_DIM * i, S_DIM * last
            rows = self._ff_cols(b, S_DIM).T                         # Σ_ff[b:b+2, :] (2, d)
            rows[:, a:a + S_DIM] = rows[:, b:b + S_DIM]
            d_new = d_old - S_DIM
            j = np.arange(d_new, dtype=np.int64)
            for k in range(S_DIM):
                self.ff[self.layout.index(np.full(d_new, a + k), j)] = rows[k, :d_new]
            self.Svf[:, a:a + S_DIM] = self.Svf[:, b:b + S_DIM]
            self.mu[R_DIM + a:R_DIM + a + S_DIM] = self.mu[R_DIM + b:R_DIM + b + S_DIM]
            self.ids[i] = self.ids[last]
        self.ids[last] = -1
        self.n_features = last


class HostBackend(Backend):
    """The ``host`` backend of the Accelerator: :class:`HostStore` behind the Backend API.

    The BankedStore still receives every traffic count (``charge``), the schedule still
    gives the timing, and ``store.mu`` / ``store.dim`` / ``store.Sigma[:3, :3]`` are kept
    current; the covariance itself lives in the HostStore (one valid triangle, packed), so
    ``store.Sigma`` is only the robot block (``dense_store`` False: no cap_dim² words are
    allocated, and ``store.sigma_view()`` is refused once landmarks exist): read Σ through
    :meth:`read` (the shared read schedule), :meth:`gather`, :meth:`marginals`,
    :meth:`cross` or :meth:`to_dense`.

    :param config: the accelerator configuration (precision, capacity)
    :param kernel: 'auto', 'c' or 'blas'
    :param threads: kernel threads
    :param fuse: observations per pass at most (see :class:`HostStore`); the offload
        server flushes at the end of each input, so by default a frame of up to FRAME_FUSE
        detections costs one pass
    """

    name = 'host'
    dense_store = False   # Σ lives in the HostStore's packed triangle

    def __init__(self, config: AcceleratorConfig, kernel: str = 'auto',
                 threads: int | None = None, fuse: int = FRAME_FUSE) -> None:
        """Allocate the host store for ``config.capacity`` landmarks."""
        super().__init__(config)
        self.host = HostStore(int(config.capacity), config.precision, kernel=kernel,
                              threads=threads, fuse=fuse)
        # the timing follows the emulated hardware's frame schedules, as for emulate
        self.gain_columns = S_DIM if fuse == 1 else 2 * S_DIM * fuse
        self._slots = 0

    @property
    def frame_updates(self) -> int:
        """Updates per covariance pass at most: the host store's ``fuse``."""
        return self.host.fuse

    @property
    def pending_updates(self) -> int:
        """Frame updates since the last :meth:`frame_pass` (the schedules' slots)."""
        return self._slots

    def discard_frame(self) -> None:
        """See :meth:`Backend.discard_frame` (the host store's own pending work is loaded)."""
        self._slots = 0

    def frame_pass(self, store: BankedStore) -> Schedule | None:
        """Charge the frame's pass schedule (the host store applies its factors in flush()).

        :param store: the banked store (its counters advance)
        :return: the pass schedule, for the timing model; None without frame updates
        """
        u = self._slots
        if not u:
            return None
        sched = frame_pass_schedule(store.dim, u, self.config.buffer)
        charge(store, sched.steps)
        self._slots = 0
        return sched

    def _sync_robot(self, store: BankedStore) -> None:
        store.mu[:R_DIM, 0] = self.host.mu[:R_DIM]
        store.Sigma[:R_DIM, :R_DIM] = self.host.Svv

    def _sync_mu(self, store: BankedStore) -> None:
        m = self.host.dim
        store.mu[:m, 0] = self.host.mu[:m]
        store.Sigma[:R_DIM, :R_DIM] = self.host.Svv
        store.dim = m

    def predict(self, store: BankedStore, sched: Schedule, mu_v: FloatArray, F: FloatArray,
                Q: FloatArray, Qf: FloatArray) -> None:
        """See :meth:`Backend.predict`; Σ_vf ← F Σ_vf is deferred."""
        charge(store, sched.steps)
        qf = float(np.asarray(Qf).reshape(())) if has_landmark_noise(sched) else 0.0
        self.host.predict(np.asarray(mu_v, dtype=np.float64), F, Q, qf)
        self._sync_robot(store)

    def innovation(self, store: BankedStore, sched: Schedule, H: FloatArray,
                   R: FloatArray) -> FloatArray:
        """See :meth:`Backend.innovation`."""
        charge(store, sched.steps[:sched.split])
        if sched.kind == 'fuse':                 # fuse_nu() prepared S
            assert self.host._pending is not None
            return self.host._pending[4].astype(self.dtype)
        H64 = np.asarray(H, dtype=np.float64)
        S = self.host.innovation(int(sched.meta['index']), H64[:, :R_DIM], H64[:, R_DIM:],
                                 np.asarray(R, dtype=np.float64))
        return S.astype(self.dtype)

    def correct(self, store: BankedStore, sched: Schedule, H: FloatArray, Sinv: FloatArray,
                nu: FloatArray) -> None:
        """See :meth:`Backend.correct`: μ += Wν and one in-place pass Σ −= ℓℓᵀ."""
        charge(store, sched.steps[sched.split:])
        self.host.correct(np.asarray(nu, dtype=np.float64))
        self._sync_mu(store)
        if 'slot' in sched.meta:
            self._slots += 1

    def augment(self, store: BankedStore, sched: Schedule, mu_f: FloatArray, Gv: FloatArray,
                Gz: FloatArray, R: FloatArray) -> None:
        """See :meth:`Backend.augment`."""
        charge(store, sched.steps)
        self.host.augment(np.asarray(mu_f, dtype=np.float64), Gv, Gz, R, -1)
        self._sync_mu(store)

    def join(self, store: BankedStore, sched: Schedule, chip: dict[str, FloatArray]) -> None:
        """See :meth:`Backend.join`: :meth:`HostStore.join` in float64 arithmetic."""
        charge(store, sched.steps)
        self.host.join(chip)
        self._sync_mu(store)

    def discard(self) -> None:
        """See :meth:`Backend.discard`."""
        self.host._pending = None

    def fuse_nu(self, store: BankedStore, sched: Schedule, H: FloatArray) -> FloatArray:
        """See :meth:`Backend.fuse_nu` (the host store's S is prepared as well)."""
        return self.host.fuse_pair(int(sched.meta['index']), int(sched.meta['other']))

    def delete(self, store: BankedStore, sched: Schedule) -> None:
        """Move the last landmark into the deleted slot (O(m)), in the host store."""
        charge(store, sched.steps)
        self.host.delete(int(sched.meta['index']))
        self._sync_mu(store)

    def read(self, store: BankedStore, sched: Schedule) -> list[FloatArray]:
        """Read what the schedule lists from the host store's valid triangle."""
        charge(store, sched.steps)
        out: list[FloatArray] = []
        for op in sched.steps:
            if not isinstance(op, SmOp):
                continue
            for ref in op.src:
                out.append(self._value(ref))
        return out

    def _value(self, ref: Ref) -> FloatArray:
        if ref.space == 'mu':
            val = self.host.mu[ref.rows][:, None][:, np.zeros(ref.cols.size, dtype=np.int64)]
        elif ref.space == 'sigma':
            pairs = bool(getattr(ref, 'pairs', False))
            val = self.host.gather(ref.rows, ref.cols, pairs=pairs)
            if pairs:
                return val.reshape(-1, 1).astype(self.dtype)     # logical shape (len, 1)
        else:
            raise StateError(f"the host backend reads 'mu' and 'sigma', not {ref.space!r}")
        return (val.T if ref.t else val).astype(self.dtype)

    def reset(self, store: BankedStore, sched: Schedule, mu_v: FloatArray,
              Sigma_vv: FloatArray) -> None:
        """Load a pose and empty the map."""
        charge(store, sched.steps)
        self._slots = 0
        self.host.reset(np.asarray(mu_v, dtype=np.float64), Sigma_vv)
        self._sync_mu(store)

    def check_health(self, store: BankedStore, monitor: HealthMonitor, *,
                     sweep: bool | None = None) -> HealthReport:
        """Check Σ_vv and every landmark's 2 × 2 marginal, and write the repairs.

        :param store: the banked store (its copy of Σ_vv is kept current)
        :param monitor: counts the check
        :param sweep: ignored: one stored triangle cannot be asymmetric
        :return: the report
        """
        rep, fix = monitor.run_symmetric(self.host.Svv, self.host.marginals())
        if fix is not None:
            self.host.add_to_variances(fix.robot, fix.landmarks)
            self._sync_robot(store)
        return rep

    # -- vectorised accessors for the node (O(n) or O(k), never O(n²)) -----------------------
    def landmark_means(self) -> Array:
        """Return every landmark's position (n, 2).

        :return: a copy
        """
        return self.host.landmark_means()

    def marginals(self, indices: object = None) -> Array:
        """Return the 2 × 2 marginals Σ_fifi (k, 2, 2).

        :param indices: feature indices (default all)
        :return: float64
        """
        return self.host.marginals(indices)

    def cross(self, indices: object = None) -> Array:
        """Return the cross covariances Σ_vfi (k, 3, 2).

        :param indices: feature indices (default all)
        :return: float64
        """
        return self.host.cross(indices)

    def gather(self, rows: object, cols: object, pairs: bool = False) -> Array:
        """Return elements of Σ (see :meth:`HostStore.gather`).

        :param rows: state rows
        :param cols: state columns
        :param pairs: element pairs instead of a block
        :return: float64 values
        """
        return self.host.gather(rows, cols, pairs)

    def to_dense(self, max_dim: int = 4096) -> Array:
        """Return the whole Σ as a dense float64 copy (small states only).

        :param max_dim: refuse larger states
        :return: Σ (m, m)
        """
        return self.host.to_dense(max_dim)

    def flush(self) -> None:
        """Apply every deferred prediction and downdate to the stored triangle, and wait."""
        self.host.flush()
        self.host.sync()
