"""Answer offload Requests from the float64 ReferenceEkf: an ideal accelerator, in process.

``ReferenceHandler(mu_v, Sigma_vv)(request) -> Reply`` applies the operation to a
:class:`~ekf_fpga_slam.reference.ReferenceEkf` and builds the Reply the way the accelerator
must: μ_v, Σ_vv, and for ``request.read`` the ids, μ_fi and (``marginals``) Σ_vfi, Σ_fifi
taken from the dense Σ; ``new_index`` for Augment. Sequence numbers are checked per epoch:
a repeat is answered DUPLICATE without applying, a gap OUT_OF_ORDER; a failing operation is
REJECTED with the error text and leaves the state untouched.

``FastReferenceEkf`` is the same filter with the prediction and update written on blocks
(identical equations, O(n²) instead of O(n³) prediction) so that worlds of a few hundred
landmarks run in seconds.
"""
from __future__ import annotations

import numpy as np

from ekf_fpga_slam.errors import EkfSlamError, NumericalError, StateError
from ekf_fpga_slam.models import R_DIM, S_DIM, Array, wrap_angle
from ekf_fpga_slam.protocol import Augment, Reply, Request, Status
from ekf_fpga_slam.reference import ReferenceEkf


class FastReferenceEkf(ReferenceEkf):
    """ReferenceEkf with block-wise prediction and update (same results to rounding)."""

    def _predict(self, mu_v: Array, F: Array, Q: Array, Qf: float = 0.0) -> None:
        self.mu[:R_DIM] = mu_v
        S = self.Sigma
        S[:R_DIM, R_DIM:] = F @ S[:R_DIM, R_DIM:]
        S[R_DIM:, :R_DIM] = S[:R_DIM, R_DIM:].T
        S[:R_DIM, :R_DIM] = F @ S[:R_DIM, :R_DIM] @ F.T + Q
        if Qf:
            d = np.arange(R_DIM, S.shape[0])
            S[d, d] += Qf

    def _update(self, i: int, nu: Array, Hv: Array, Hf: Array, R: Array) -> None:
        self._check_index(i)
        k = R_DIM + S_DIM * i
        cols = np.r_[0:R_DIM, k:k + S_DIM]
        Hs = np.hstack([Hv, Hf])
        PHt = self.Sigma[:, cols] @ Hs.T                        # Σ Hᵀ (n, 2)
        S = Hs @ PHt[cols] + R
        try:
            L = np.linalg.cholesky(S)
        except np.linalg.LinAlgError as exc:
            raise NumericalError(f'S must be positive definite, not {S.tolist()!r}') from exc
        W = PHt @ np.linalg.inv(S)
        self.mu += W @ nu
        self.mu[2] = wrap_angle(float(self.mu[2]))
        WL = W @ L
        self.Sigma -= WL @ WL.T


class ReferenceHandler:
    """An in-process accelerator stand-in over ReferenceEkf.

    :param mu_v: initial pose
    :param Sigma_vv: initial pose covariance
    :param fast: use FastReferenceEkf
    """

    def __init__(self, mu_v: Array, Sigma_vv: Array, fast: bool = False) -> None:
        """Start the filter at the initial pose."""
        self.ekf = (FastReferenceEkf if fast else ReferenceEkf)(mu_v, Sigma_vv)
        self.last_seq: dict[int, int] = {}
        self.requests: list[Request] = []
        self.fail_next: Status | None = None

    def _reply(self, req: Request, status: Status, error: str = '', new_index: int = -1
               ) -> Reply:
        e = self.ekf
        n = e.n_features
        ok = status == Status.OK
        read = tuple(req.read) if ok else ()
        idx = np.asarray(read, dtype=np.int64)
        cols = R_DIM + S_DIM * idx
        mu_f = np.stack([e.mu[cols], e.mu[cols + 1]], axis=1) if idx.size else np.zeros((0, 2))
        Svf = np.zeros((0, 3, 2))
        Sff = np.zeros((0, 2, 2))
        if ok and req.marginals and idx.size:
            both = np.stack([cols, cols + 1], axis=1)                  # (k, 2)
            Svf = e.Sigma[:R_DIM][:, both].transpose(1, 0, 2)          # (k, 3, 2)
            Sff = e.Sigma[both[:, :, None], both[:, None, :]]          # (k, 2, 2)
        return Reply(req.seq, req.epoch, 0, status, error, n, e.mu_v, e.Sigma[:R_DIM, :R_DIM],
                     read, tuple(int(e.ids[i]) for i in read), mu_f, Svf, Sff, new_index,
                     last_applied=self.last_seq.get(req.epoch, 0))

    def __call__(self, req: Request) -> Reply:
        """Apply one request, as the accelerator must.

        :param req: the request
        :return: its reply
        """
        self.requests.append(req)
        last = self.last_seq.get(req.epoch, 0)
        if req.seq <= last:
            return self._reply(req, Status.DUPLICATE, f'seq {req.seq} already applied')
        if req.seq != last + 1:
            return self._reply(req, Status.OUT_OF_ORDER, f'seq must be {last + 1}')
        if self.fail_next is not None:
            status, self.fail_next = self.fail_next, None
            self.last_seq[req.epoch] = req.seq
            return self._reply(req, status, 'injected failure')
        n_after = self.ekf.n_features + (1 if isinstance(req.op, Augment) else 0)
        bad = [i for i in req.read if i >= n_after]
        if bad:
            self.last_seq[req.epoch] = req.seq
            return self._reply(req, Status.REJECTED,
                               f'read indices must be < {n_after}, not {bad!r}')
        mu, Sigma, ids = self.ekf.mu.copy(), self.ekf.Sigma.copy(), list(self.ekf.ids)
        try:
            new_index = self.ekf.apply(req.op)
        except (StateError, NumericalError, EkfSlamError) as exc:
            self.ekf.mu, self.ekf.Sigma, self.ekf.ids = mu, Sigma, ids
            self.last_seq[req.epoch] = req.seq
            return self._reply(req, Status.REJECTED, str(exc))
        self.last_seq[req.epoch] = req.seq
        return self._reply(req, Status.OK, '', new_index)
