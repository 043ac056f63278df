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
:mod:`ekf_fpga_slam.accelerator.pe` executes the same schedules element by element through
:class:`~ekf_fpga_slam.accelerator.pe.ProcessingElement` objects; the tests compare bits.
"""
from __future__ import annotations

import numpy as np

from ekf_fpga_slam.accelerator.backend import (
    Backend,
    _nonzero,
    add_landmark_noise,
    charge,
    wrap_word,
)
from ekf_fpga_slam.accelerator.config import R_DIM, S_DIM, AcceleratorConfig
from ekf_fpga_slam.accelerator.schedule import MatOp, Schedule
from ekf_fpga_slam.accelerator.store import BankedStore, FloatArray

#: words of one row block of (6) and of its scratch (256 KiB in float32: both stay in L2)
SCRATCH_ELEMENTS = 1 << 16
#: fewest rows of a block of (6) (bounds the Python loop at very large m)
MIN_BLOCK_ROWS = 8


def mm00(A: FloatArray, B: FloatArray) -> FloatArray:
    """R = AB in the PE's order (first product, then accumulate), dtype of A and B.

    :param A: (p, M)
    :param B: (M, q)
    :return: (p, q)
    """
    acc = A[:, 0:1] * B[0:1, :]
    for k in range(1, A.shape[1]):
        acc = acc + A[:, k:k + 1] * B[k:k + 1, :]
    return acc


def mmacc(C: FloatArray, A: FloatArray, B: FloatArray, sign: int) -> FloatArray:
    """R = C + AB (sign +1) or C − AB (sign −1) in the PE's order.

    :param C: (p, q)
    :param A: (p, M)
    :param B: (M, q)
    :param sign: +1 or −1
    :return: (p, q)
    """
    acc = np.array(C, copy=True)
    for k in range(A.shape[1]):
        prod = A[:, k:k + 1] * B[k:k + 1, :]
        acc = acc + prod if sign > 0 else acc - prod
    return acc


class EmulateBackend(Backend):
    """Bit-exact functional model of the PE array on the banked store.

    :param config: the accelerator configuration
    """

    name = 'emulate'

    def __init__(self, config: AcceleratorConfig) -> None:
        """Preallocate the scratch of (6)."""
        super().__init__(config)
        cap = max(config.cap_dim, 1)
        self._scratch: FloatArray = np.zeros(
            min(max(SCRATCH_ELEMENTS, MIN_BLOCK_ROWS * cap), cap * cap), dtype=self.dtype)
        self._Y: FloatArray = np.zeros((S_DIM, 0), dtype=self.dtype)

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
            return mm00(A, B)
        return mmacc(C, A, B, +1 if op.code == '10' else -1)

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
        m, S = store.dim, store.Sigma
        charge(store, sched.steps)
        store.mu[:R_DIM, 0] = mu_v
        T = mm00(F, S[:R_DIM, :m])                  # (3a) and (4): same PE arithmetic
        S[:R_DIM, :R_DIM] = mmacc(Q, T[:, :R_DIM], F.T, +1)
        S[:R_DIM, R_DIM:m] = T[:, R_DIM:]
        S[R_DIM:m, :R_DIM] = T[:, R_DIM:].T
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
        if self.config.schedule == 'reuse':
            self._Y = mm00(H, S[nz, :m])
            Yi = self._Y[:, nz]
        else:                                       # only the columns S needs are kept
            Yi = mm00(H, S[np.ix_(nz, nz)])
        return mmacc(R, Yi, H.T, +1)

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
        if self.config.schedule == 'reuse':
            WT = self._Y
        else:
            WT = mm00(H, S[:m, nz].T)              # transposed form: (H Σ̄ᵀ)ᵀ
        store.W[:m] = WT.T
        W = store.W[:m]
        t = mm00(Sinv, nu.reshape(S_DIM, 1))        # (5)
        store.mu[:m, 0] = mmacc(store.mu[:m, 0][None, :], t.T, WT, +1)[0]
        store.mu[2, 0] = wrap_word(store.mu[2, 0], self.dtype)
        Bm = mm00(Sinv, WT)                          # (6) B = S⁻¹W'ᵀ, on chip
        rows = self.block_rows(m)
        scr = self._scratch[:rows * m].reshape(rows, m)
        Bk = [Bm[k:k + 1, :] for k in range(S_DIM)]
        for r0 in range(0, m, rows):
            r1 = min(m, r0 + rows)
            blk = S[r0:r1, :m]
            tmp = scr[:r1 - r0]
            for k in range(S_DIM):
                np.multiply(W[r0:r1, k:k + 1], Bk[k], out=tmp)
                np.subtract(blk, tmp, out=blk)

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
        m, S = store.dim, store.Sigma
        charge(store, sched.steps)
        L = mm00(Gv, S[:R_DIM, :m])
        N2 = mm00(mm00(Gz, R), Gz.T)
        S[m:m + S_DIM, :m] = L
        S[:m, m:m + S_DIM] = L.T
        S[m:m + S_DIM, m:m + S_DIM] = mmacc(N2, L[:, :R_DIM], Gv.T, +1)
        store.mu[m:m + S_DIM, 0] = mu_f
        store.dim = sched.new_dim
