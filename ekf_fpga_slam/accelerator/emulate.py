"""The `emulate` backend: the PE array's arithmetic, vectorised, bit-exact.

Each matrix operation of a schedule is computed once with numpy in the configured precision,
in the exact order the PEs use (Table 3, separate MULT and ADD, every product and every sum
rounded, no fused multiply-add):

- ``R = AB``:     acc = a₀·b₀, then acc = acc + a_k·b_k for k = 1 … M−1;
- ``R = C ± AB``: acc = C, then acc = acc ± a_k·b_k for k = 0 … M−1.

The loop runs over the inner dimension k in Python (M ≤ 5 here) and is vectorised over the
elements; the re-ordered forms Rᵀ = Cᵀ ± BᵀAᵀ give the same bits (IEEE products commute,
the k order is unchanged). Equation (6) runs in place on ``store.Sigma`` in row blocks
through a preallocated scratch, so there is no covariance-sized temporary; a block is sized
(:data:`SCRATCH_ELEMENTS` words) so that it and the scratch stay in the core's L2 cache
between the s passes, and Σ streams from memory once per update.
Inside a frame (``fuse`` > 1, the default) the updates run
:func:`~ekf_fpga_slam.accelerator.schedule.frame_update_schedule`: (6) at once on the robot
rows and columns, the landmark block's W' and Bᵀ kept in slots of the gain banks, and one
:func:`~ekf_fpga_slam.accelerator.schedule.frame_pass_schedule` per frame
(:meth:`EmulateBackend.frame_pass`, in the same row blocks), so Σ streams from memory once
per frame; every word gets the same rounded products in the same order, bit for bit the
per-update result (with the word's accumulators; float64 ones round a word once per pass).
Reads of Σ_ff words while downdates are pending account for them.
:mod:`ekf_fpga_slam.accelerator.pe` executes the same schedules element by element through
:class:`~ekf_fpga_slam.accelerator.pe.ProcessingElement` objects; the tests compare bits.

With ``accumulator: float64`` the products and sums above are float64 (operands widened
exactly) and a result is rounded to the word when it is written to a bank; with
``registers: float64`` μ, Σ_vv, the gain banks' robot rows and the on-chip registers are
float64 (:meth:`~ekf_fpga_slam.accelerator.store.BankedStore.robot_register`,
:meth:`~ekf_fpga_slam.accelerator.store.BankedStore.gain_register`). A result is rounded
to where it is written, in the PE model and here alike.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from ekf_fpga_slam.accelerator.backend import (
    Backend,
    _nonzero,
    add_landmark_noise,
    charge,
    wrap_word,
)
from ekf_fpga_slam.accelerator.config import R_DIM, S_DIM, AcceleratorConfig
from ekf_fpga_slam.accelerator.health import HealthMonitor, HealthReport
from ekf_fpga_slam.accelerator.host import FRAME_FUSE
from ekf_fpga_slam.accelerator.schedule import (
    MatOp,
    Schedule,
    SmOp,
    frame_pass_schedule,
    frame_slot_columns,
    has_landmark_noise,
)
from ekf_fpga_slam.accelerator.store import BankedStore, FloatArray, IntArray, Ref
from ekf_fpga_slam.errors import ConfigError, StateError

#: words of one row block of (6) and of its scratch (256 KiB in float32: both stay in L2)
SCRATCH_ELEMENTS = 1 << 16
#: fewest rows of a block of (6) (bounds the Python loop at very large m)
MIN_BLOCK_ROWS = 8


def mm00(A: FloatArray, B: FloatArray, dt: np.dtype[Any] | None = None) -> FloatArray:
    """R = AB in the PE's order (first product, then accumulate).

    :param A: (p, M)
    :param B: (M, q)
    :param dt: the accumulator's precision (operands rounded to it first; None: theirs)
    :return: (p, q) in ``dt``
    """
    if dt is not None:
        A, B = A.astype(dt, copy=False), B.astype(dt, copy=False)
    acc = A[:, 0:1] * B[0:1, :]
    for k in range(1, A.shape[1]):
        acc = acc + A[:, k:k + 1] * B[k:k + 1, :]
    return acc


def mmacc(C: FloatArray, A: FloatArray, B: FloatArray, sign: int,
          dt: np.dtype[Any] | None = None) -> FloatArray:
    """R = C + AB (sign +1) or C − AB (sign −1) in the PE's order.

    :param C: (p, q)
    :param A: (p, M)
    :param B: (M, q)
    :param sign: +1 or −1
    :param dt: the accumulator's precision (operands rounded to it first; None: theirs)
    :return: (p, q) in ``dt``
    """
    if dt is not None:
        A, B = A.astype(dt, copy=False), B.astype(dt, copy=False)
    acc = np.array(C, copy=True, dtype=dt)
    for k in range(A.shape[1]):
        prod = A[:, k:k + 1] * B[k:k + 1, :]
        acc = acc + prod if sign > 0 else acc - prod
    return acc


class EmulateBackend(Backend):
    """Bit-exact functional model of the PE array on the banked store.

    :param config: the accelerator configuration
    """

    name = 'emulate'

    def __init__(self, config: AcceleratorConfig, fuse: int = FRAME_FUSE) -> None:
        """Preallocate the scratch of (6).

        :param config: the accelerator configuration
        :param fuse: updates whose landmark-block downdates one covariance pass applies at
            most (1: :func:`~.schedule.update_schedule`, a pass per update; the default,
            the host backend's, lets a frame of up to FRAME_FUSE detections cost one pass)
        :raises ConfigError: if fuse is not an integer in [1, FRAME_FUSE]
        """
        super().__init__(config)
        if isinstance(fuse, bool) or not isinstance(fuse, int) or not 1 <= fuse <= FRAME_FUSE:
            raise ConfigError(f'fuse must be an integer in [1, {FRAME_FUSE}], not {fuse!r}')
        self._fuse = fuse
        #: the PEs' products and sums (``config.accumulator``) and the registers
        self.acc = config.accumulator_dtype
        self.reg_dtype = config.register_dtype
        self.gain_columns = S_DIM if fuse == 1 else 2 * S_DIM * fuse   # W', Bᵀ per slot
        cap = max(config.cap_dim, 1)
        self._scratch: FloatArray = np.zeros(
            min(max(SCRATCH_ELEMENTS, MIN_BLOCK_ROWS * cap), cap * cap), dtype=self.acc)
        #: a row block of (6) widened to the accumulator (when it is wider than the word)
        self._wide: FloatArray | None = None if self.acc == self.dtype else \
            np.zeros_like(self._scratch)
        self._Y: FloatArray = np.zeros((S_DIM, 0), dtype=self.reg_dtype)
        self._slots = 0

    @property
    def frame_updates(self) -> int:
        """Updates whose landmark-block downdates one pass applies at most (``fuse``)."""
        return self._fuse

    @property
    def pending_updates(self) -> int:
        """Updates of the frame whose landmark-block downdate waits for the pass."""
        return self._slots

    def matmul(self, op: MatOp, A: FloatArray, B: FloatArray, C: FloatArray | None
               ) -> FloatArray:
        """One MatOp in the PE's order (see :func:`mm00`, :func:`mmacc`), bit-exact.

        :param op: the operation (its code)
        :param A: (p, M)
        :param B: (M, q)
        :param C: (p, q) or None
        :return: R (p, q)
        """
        if C is None:
            return mm00(A, B, self.acc)
        return mmacc(C, A, B, +1 if op.code == '10' else -1, self.acc)

    def block_rows(self, m: int) -> int:
        """Rows of one block of (6) at state dimension m.

        :param m: state dimension
        :return: rows per block (the scratch holds rows × m words)
        """
        m = max(m, 1)
        return max(1, min(m, max(MIN_BLOCK_ROWS, SCRATCH_ELEMENTS // m),
                          self._scratch.size // m))

    def predict(self, store: BankedStore, sched: Schedule, mu_v: FloatArray, F: FloatArray,
                Q: FloatArray, Qf: FloatArray) -> None:
        """(2), (3) T = FΣ_vv, Σ_vv = Q + TFᵀ, (4) Σ_vf = FΣ_vf (and Σ_fv = Σ_vfᵀ).

        With the 'landmark_noise' step, Σ_fkfk = Σ_fkfk + Qf (one rounded ADD per word).

        :param store: the store
        :param sched: the prediction schedule
        :param mu_v: predicted pose (3,), configured precision
        :param F: (3, 3)
        :param Q: (3, 3)
        :param Qf: (1, 1) register
        """
        if has_landmark_noise(sched):
            self._require_flushed(sched)            # Σ_ff's diagonal: after the pass
        m, S, a = store.dim, store.Sigma, self.acc
        charge(store, sched.steps)
        store.mu[:R_DIM, 0] = mu_v
        T = mm00(F, store.robot_register(), a).astype(self.reg_dtype)      # (3a): register T
        store.set_robot(mmacc(Q, T, F.T, +1, a).astype(self.reg_dtype))
        Tf = mm00(F, S[:R_DIM, R_DIM:m], a)                                # (4)
        S[:R_DIM, R_DIM:m] = Tf
        S[R_DIM:m, :R_DIM] = Tf.T
        add_landmark_noise(store, sched, Qf)

    def innovation(self, store: BankedStore, sched: Schedule, H: FloatArray,
                   R: FloatArray) -> FloatArray:
        """(11): Y = HΣ̄ over the non-zero columns of H, S = R + Y Hᵀ.

        :param store: the store
        :param sched: the update schedule
        :param H: [H_v H_fi] (2, 5)
        :param R: (2, 2)
        :return: S (2, 2)
        """
        m, nz, S = store.dim, _nonzero(sched), store.Sigma
        charge(store, sched.steps[:sched.split])
        if 'slot' in sched.meta:                    # inside a frame: see frame_update_schedule
            self._frame_slot(store, sched)
            self._read_through(store, R_DIM + S_DIM * int(sched.meta['index']))
        a, rd = self.acc, self.reg_dtype
        if self.config.schedule == 'reuse':
            self._Y = mm00(H, self._robot_rows(store, S[nz, :m]), a).astype(rd)
            Yi = self._Y[:, nz]
        else:                                       # only the columns S needs are kept
            Yi = mm00(H, self._robot_rows(store, S[np.ix_(nz, nz)]), a).astype(rd)
        return mmacc(R, Yi, H.T, +1, a).astype(rd)

    def _robot_rows(self, store: BankedStore, block: FloatArray) -> FloatArray:
        """Return Σ words whose top-left 3 × 3 are Σ_vv with Σ_vv from the register file.

        :param store: the store
        :param block: a copy of Σ words starting at (0, 0) (rows and columns of nz or
            0 … m−1: both start with the robot's three)
        :return: the words, in the registers' precision when they are wider
        """
        if store.vv is None:
            return block
        out = block.astype(self.reg_dtype)
        out[:R_DIM, :R_DIM] = store.robot_register()
        return out

    def correct(self, store: BankedStore, sched: Schedule, H: FloatArray, Sinv: FloatArray,
                nu: FloatArray) -> None:
        """(12) W' = Σ̄Hᵀ (or (HΣ̄)ᵀ), (5) μ += W'(S⁻¹ν), (6) Σ −= W'(S⁻¹W'ᵀ).

        :param store: the store
        :param sched: the update schedule
        :param H: [H_v H_fi] (2, 5)
        :param Sinv: S⁻¹ (2, 2)
        :param nu: innovation (2,)
        """
        m, nz, S = store.dim, _nonzero(sched), store.Sigma
        charge(store, sched.steps[sched.split:])
        frame = 'slot' in sched.meta
        if frame:
            self._frame_slot(store, sched)
        else:
            self._require_flushed(sched)
        a, rd = self.acc, self.reg_dtype
        if self.config.schedule == 'reuse':
            WT = self._Y
        else:                                       # transposed form: (H Σ̄ᵀ)ᵀ
            WT = mm00(H, self._robot_rows(store, S[:m, nz]).T, a)
        c0 = 2 * S_DIM * self._slots if frame else 0
        wc = slice(c0, c0 + S_DIM)
        self._write_gain(store, wc, WT.T)           # the gain banks' words from here on
        W = self._gain(store, wc, m)
        t = mm00(Sinv, nu.reshape(S_DIM, 1), a).astype(rd)                 # (5)
        store.mu[:m, 0] = mmacc(store.mu[:m, 0][None, :], t.T, W.T, +1, a)[0]
        store.mu[2, 0] = wrap_word(store.mu[2, 0], store.mu.dtype)
        Bm = mm00(Sinv, W.T, a).astype(rd)           # (6) B = S⁻¹W'ᵀ, on chip
        if frame:                                    # robot rows and columns now, Bᵀ kept
            self._write_gain(store, slice(c0 + S_DIM, c0 + 2 * S_DIM), Bm.T)
            vv = mmacc(store.robot_register(), W[:R_DIM], Bm[:, :R_DIM], -1, a)
            S[:R_DIM, R_DIM:m] = mmacc(S[:R_DIM, R_DIM:m], W[:R_DIM], Bm[:, R_DIM:], -1, a)
            store.set_robot(vv.astype(rd))
            S[R_DIM:m, :R_DIM] = mmacc(S[R_DIM:m, :R_DIM], W[R_DIM:], Bm[:, :R_DIM], -1, a)
            self._slots += 1
            return
        vv = mmacc(store.robot_register(), W[:R_DIM], Bm[:, :R_DIM], -1, a)
        self._downdate_rows(S, W, Bm, 0, m)
        store.set_robot(vv.astype(rd))

    def _write_gain(self, store: BankedStore, cols: slice, value: FloatArray) -> None:
        """W[:m, cols] = value: the banks' words, and the robot rows in the register file.

        :param store: the store
        :param cols: gain-bank columns
        :param value: (m, width)
        """
        m = value.shape[0]
        if store.wv is None:
            store.W[:m, cols] = value
            return
        reg = store.gain_register().copy()          # before its rounding changes
        reg[:, cols] = value[:R_DIM]
        store.set_register('w', reg)
        store.W[R_DIM:m, cols] = value[R_DIM:]

    def _gain(self, store: BankedStore, cols: slice, m: int) -> FloatArray:
        """Return W[:m, cols] as the PEs read it: the robot rows from the register file.

        :param store: the store
        :param cols: gain-bank columns
        :param m: rows
        :return: a view of the banks' words, or a copy in the registers' precision
        """
        W = store.W[:m, cols]
        if store.wv is None:
            return W
        out = W.astype(self.reg_dtype)
        out[:R_DIM] = store.gain_register()[:, cols]
        return out

    def _downdate_rows(self, S: FloatArray, A: FloatArray, B: FloatArray, lo: int,
                       m: int) -> None:
        """Σ[lo:m, lo:m] −= A[lo:m] B[:, lo:m] in place, in row blocks, k in order (code 11).

        Each word: acc = Σ word, then acc = acc − a_k·b_k in the accumulator's precision,
        rounded to the word when written back.

        :param S: the store's Σ
        :param A: (m, K) (the gain banks' columns)
        :param B: (K, m)
        :param lo: first row and column
        :param m: state dimension
        """
        d = m - lo
        if d <= 0:
            return
        rows = self.block_rows(d)
        a = self.acc
        Ak = A.astype(a, copy=False)
        Bk = [np.ascontiguousarray(B[k, lo:m], dtype=a)[None, :] for k in range(B.shape[0])]
        scr = self._scratch[:rows * d].reshape(rows, d)
        for r0 in range(lo, m, rows):
            r1 = min(m, r0 + rows)
            blk = S[r0:r1, lo:m]
            tmp = scr[:r1 - r0]
            acc = blk if self._wide is None else self._wide[:rows * d].reshape(rows, d)[
                :r1 - r0]
            if self._wide is not None:
                acc[...] = blk
            for k in range(len(Bk)):
                np.multiply(Ak[r0:r1, k:k + 1], Bk[k], out=tmp)
                np.subtract(acc, tmp, out=acc)
            if self._wide is not None:
                blk[...] = acc

    # -- frames: the landmark-block downdates of a frame's updates in one pass --------------
    def _frame_slot(self, store: BankedStore, sched: Schedule) -> None:
        """Check that a frame update's slot is the next one, and that the gain banks hold it.

        :raises StateError: if the slot is not the number of pending updates, or the store's
            gain banks are narrower than the slot needs
        """
        u = int(sched.meta['slot'])
        if u != self._slots or u >= self.frame_updates:
            raise StateError(f'a frame update must take slot {self._slots} of '
                             f'{self.frame_updates}, not {u}')
        need = 2 * S_DIM * (u + 1)
        if store.gain_columns < need:
            raise StateError(f'the gain banks must hold {need} columns for slot {u}, not '
                             f'{store.gain_columns}: build the store with this backend\'s '
                             f'gain_columns')

    def _read_through(self, store: BankedStore, k: int) -> None:
        """Give the rows (and for 'paper' the columns) of the feature at k what is pending.

        R = C − A_i B over them, written back; then A_i (and B_i) zeroed, so that the pass
        leaves them alone (see :func:`~.schedule.frame_update_schedule`).
        """
        u = self._slots
        if not u:
            return
        m, S, Wb = store.dim, store.Sigma, store.W
        Ac, Bc = frame_slot_columns(u)
        Bt = Wb[:m, Bc]
        dt = self.acc
        S[k:k + S_DIM, R_DIM:m] = mmacc(S[k:k + S_DIM, R_DIM:m], Wb[k:k + S_DIM, Ac],
                                        Bt[R_DIM:].T, -1, dt)
        if self.config.schedule == 'paper':
            Bk = Bt[k:k + S_DIM].T
            for a, b in ((R_DIM, k), (k + S_DIM, m)):
                if b > a:
                    S[a:b, k:k + S_DIM] = mmacc(S[a:b, k:k + S_DIM], Wb[a:b, Ac], Bk, -1, dt)
            Wb[k:k + S_DIM, Bc] = 0
        Wb[k:k + S_DIM, Ac] = 0

    def _factors(self, store: BankedStore) -> tuple[FloatArray, FloatArray]:
        """Return the pending A (m × s·u, W'_f of each slot) and Bᵀ (m × s·u), copies."""
        Ac, Bc = frame_slot_columns(self._slots)
        m = store.dim
        return store.W[:m, Ac], store.W[:m, Bc]

    def _downdate_block(self, S: FloatArray, A: FloatArray, Bt: FloatArray, m: int) -> None:
        """Σ[3:m, 3:m] −= A Bᵀᵀ in place, in row blocks, k = 0 … s·u − 1 in order (code 11)."""
        self._downdate_rows(S, A, Bt.T, R_DIM, m)

    def frame_pass(self, store: BankedStore) -> Schedule | None:
        """Apply the pending landmark-block downdates: :func:`~.schedule.frame_pass_schedule`.

        :param store: the store
        :return: the schedule executed (for the timing model), None when nothing is pending
        """
        u = self._slots
        if not u:
            return None
        sched = frame_pass_schedule(store.dim, u, self.config.buffer)
        charge(store, sched.steps)
        A, Bt = self._factors(store)
        self._downdate_block(store.Sigma, A, Bt, store.dim)
        self._slots = 0
        return sched

    def _pending_words(self, store: BankedStore, rows: IntArray, cols: IntArray,
                       values: FloatArray) -> FloatArray:
        """Return Σ words (rows[e], cols[e]) as the pass will leave them (PE order)."""
        ff = (rows >= R_DIM) & (cols >= R_DIM)
        acc = np.array(values, copy=True)
        if not ff.any():                            # robot rows or columns: always current
            return acc
        A, Bt = self._factors(store)
        r, c = rows[ff], cols[ff]
        dt = self.acc
        sub = acc[ff].astype(dt)
        for k in range(A.shape[1]):
            sub = sub - A[r, k].astype(dt) * Bt[c, k].astype(dt)
        acc[ff] = sub
        return acc

    def read(self, store: BankedStore, sched: Schedule) -> list[FloatArray]:
        """Read back what a read schedule lists; Σ_ff words account for the pending pass.

        :param store: the store
        :param sched: the read schedule
        :return: the values, in the schedule's order
        """
        out = super().read(store, sched)
        if not self._slots:
            return out
        srcs = [ref for op in sched.steps if isinstance(op, SmOp) for ref in op.src]
        for e, ref in enumerate(srcs):
            if ref.space == 'sigma':
                out[e] = self._read_pending(store, ref, out[e])
        return out

    def _read_pending(self, store: BankedStore, ref: Ref, val: FloatArray) -> FloatArray:
        if not (ref.rows.size and ref.cols.size) or int(ref.rows.max()) < R_DIM \
                or int(ref.cols.max()) < R_DIM:
            return val                              # no landmark-block word
        if ref.pairs:
            return self._pending_words(store, ref.rows, ref.cols, val[:, 0])[:, None]
        phys = val.T if ref.t else val
        R, C = np.meshgrid(ref.rows, ref.cols, indexing='ij')
        got = self._pending_words(store, R.reshape(-1), C.reshape(-1),
                                  phys.reshape(-1)).reshape(phys.shape)
        return got.T if ref.t else got

    def current_sigma(self, store: BankedStore) -> FloatArray:
        """Return the active Σ as the pending pass will leave it (a copy: tests, small maps).

        :param store: the store
        :return: Σ (m, m) in the configured precision
        """
        S = np.array(store.sigma_view(), copy=True)
        if self._slots:
            A, Bt = self._factors(store)
            self._downdate_block(S, A, Bt, store.dim)
        if store.vv is not None:
            S = S.astype(self.reg_dtype)
            S[:R_DIM, :R_DIM] = store.robot_register()
        return S

    def discard_frame(self) -> None:
        """See :meth:`Backend.discard_frame`."""
        self._slots = 0

    def reset(self, store: BankedStore, sched: Schedule, mu_v: FloatArray,
              Sigma_vv: FloatArray) -> None:
        """Load a pose and empty the map; pending downdates are dropped with it."""
        self._slots = 0
        super().reset(store, sched, mu_v, Sigma_vv)

    def _require_flushed(self, sched: Schedule) -> None:
        """Refuse a schedule that needs Σ_ff whole while downdates are pending.

        :raises StateError: if any are pending (the Accelerator runs :meth:`frame_pass`
            before such operations)
        """
        if self._slots:
            raise StateError(f'a {sched.kind} schedule must not run with {self._slots} '
                             f'downdates pending: run frame_pass() first')

    def delete(self, store: BankedStore, sched: Schedule) -> None:
        """See :meth:`Backend.delete` (after the frame's pass)."""
        self._require_flushed(sched)
        super().delete(store, sched)

    def join(self, store: BankedStore, sched: Schedule, chip: dict[str, FloatArray]) -> None:
        """See :meth:`Backend.join` (after the frame's pass)."""
        self._require_flushed(sched)
        super().join(store, sched, chip)

    def check_health(self, store: BankedStore, monitor: HealthMonitor, *,
                     sweep: bool | None = None) -> HealthReport:
        """See :meth:`Backend.check_health` (after the frame's pass)."""
        self._require_flushed(Schedule('health', store.dim, ()))
        return super().check_health(store, monitor, sweep=sweep)

    def augment(self, store: BankedStore, sched: Schedule, mu_f: FloatArray, Gv: FloatArray,
                Gz: FloatArray, R: FloatArray) -> None:
        """L = G_vΣ_v·, Σ_ll = (G_z R) G_zᵀ + L_v G_vᵀ, μ_l.

        :param store: the store (capacity checked)
        :param sched: the augmentation schedule
        :param mu_f: (2,)
        :param Gv: (2, 3)
        :param Gz: (2, 2)
        :param R: (2, 2)
        """
        self._require_flushed(sched)
        m, S, a, rd = store.dim, store.Sigma, self.acc, self.reg_dtype
        charge(store, sched.steps)
        L = mm00(Gv, self._robot_rows(store, S[:R_DIM, :m]), a)
        N2 = mm00(mm00(Gz, R, a).astype(rd), Gz.T, a).astype(rd)
        S[m:m + S_DIM, :m] = L
        S[:m, m:m + S_DIM] = L.T
        S[m:m + S_DIM, m:m + S_DIM] = mmacc(N2, L[:, :R_DIM].astype(rd), Gv.T, +1, a)
        store.mu[m:m + S_DIM, 0] = mu_f
        store.dim = sched.new_dim
