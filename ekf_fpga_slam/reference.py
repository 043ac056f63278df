"""A plain float64 textbook EKF-SLAM: the yardstick the accelerator is tested against.

:class:`ReferenceEkf`: dense matrices, the paper's equations written as they stand:
prediction (2)–(4), update (9)–(12), (5), (6), and state augmentation with the full
cross-covariance. No sparsity tricks, no in-place kernels: obviously right first, fast never.
:class:`BlockReferenceEkf` computes the same equations on the blocks they touch, so that
maps of a few thousand landmarks run in seconds.

:class:`ReferenceAccelerator` answers the soft-core's offload requests from either filter,
as an ideal float64 accelerator: the soft-core (:class:`~ekf_fpga_slam.softcore.core.
SoftCore`) is the one driver of the reference, for the evaluation
(:func:`~ekf_fpga_slam.evaluation.offline.run_reference`), the tests and the studies.
"""
from __future__ import annotations

import copy

import numpy as np
from scipy.sparse import csr_matrix

from ekf_fpga_slam.errors import EkfSlamError, NumericalError, StateError
from ekf_fpga_slam.models import (
    R_DIM,
    S_DIM,
    Array,
    OdometryNoise,
    SensorPose,
    innovation,
    inverse_measurement,
    measurement_model,
    se2_compose,
    wrap_angle,
)
from ekf_fpga_slam.protocol import (
    Augment,
    Branch,
    Delete,
    Drop,
    Operation,
    Predict,
    Read,
    Reply,
    Request,
    Reset,
    Status,
    Update,
)


class ReferenceEkf:
    """Float64 EKF-SLAM on the full state μ = (x_v, f_1, …, f_n), Σ dense.

    :param mu_v: initial pose (3,)
    :param Sigma_vv: initial pose covariance (3, 3)
    """

    def __init__(self, mu_v: Array, Sigma_vv: Array) -> None:
        """Start with an empty map."""
        self.mu = np.array(mu_v, dtype=np.float64).reshape(R_DIM)
        self.Sigma = np.array(Sigma_vv, dtype=np.float64).reshape(R_DIM, R_DIM)
        self.ids: list[int] = []

    @property
    def n_features(self) -> int:
        """Number of landmarks in the state."""
        return (self.mu.size - R_DIM) // S_DIM

    @property
    def mu_v(self) -> Array:
        """Robot pose (3,)."""
        return self.mu[:R_DIM].copy()

    def landmark(self, i: int) -> Array:
        """Return μ_fi.

        :param i: feature index
        :return: (2,)
        :raises StateError: if i is out of range
        """
        self._check_index(i)
        k = R_DIM + S_DIM * i
        return self.mu[k:k + S_DIM].copy()

    def _check_index(self, i: int) -> None:
        if not 0 <= i < self.n_features:
            raise StateError(f'feature index must be < {self.n_features}, not {i!r}')

    # -- the operations of the offload protocol, applied literally -------------------------
    def apply(self, op: Operation) -> int:
        """Apply one protocol operation.

        :param op: the operation
        :return: the new landmark's index for Augment, −1 otherwise
        :raises StateError: if a feature index is out of range
        :raises NumericalError: if S is not positive definite
        """
        if isinstance(op, Predict):
            self._predict(op.mu_v, op.F, op.Q, op.Qf)
        elif isinstance(op, Update):
            self._update(op.index, op.nu, op.Hv, op.Hf, op.R)
        elif isinstance(op, Augment):
            return self._augment(op.mu_f, op.Gv, op.Gz, op.R, op.landmark_id)
        elif isinstance(op, Delete):
            self._delete(op.index)
        elif isinstance(op, Reset):
            self.__init__(op.mu_v, op.Sigma_vv)  # type: ignore[misc]
        elif not isinstance(op, Read):
            raise StateError(f'op must be an Operation, not {op!r}')
        return -1

    def _predict(self, mu_v: Array, F: Array, Q: Array, Qf: float = 0.0) -> None:
        n = self.mu.size
        Fx = np.eye(n)
        Fx[:R_DIM, :R_DIM] = F
        Qx = np.zeros((n, n))
        Qx[:R_DIM, :R_DIM] = Q
        Qx[R_DIM:, R_DIM:] = Qf * np.eye(n - R_DIM)            # landmark random walk
        self.mu[:R_DIM] = mu_v                                 # (2)
        self.Sigma = Fx @ self.Sigma @ Fx.T + Qx               # (3), (4)

    def _H(self, i: int, Hv: Array, Hf: Array) -> Array:
        H = np.zeros((S_DIM, self.mu.size))                    # (8)
        H[:, :R_DIM] = Hv
        k = R_DIM + S_DIM * i
        H[:, k:k + S_DIM] = Hf
        return H

    def _update(self, i: int, nu: Array, Hv: Array, Hf: Array, R: Array) -> None:
        self._check_index(i)
        H = self._H(i, Hv, Hf)
        S = H @ self.Sigma @ H.T + R                           # (11)
        try:
            np.linalg.cholesky(S)
        except np.linalg.LinAlgError as exc:
            raise NumericalError(f'S must be positive definite, not {S.tolist()!r}') from exc
        W = self.Sigma @ H.T @ np.linalg.inv(S)                # (12)
        self.mu = self.mu + W @ nu                             # (5)
        self.mu[2] = wrap_angle(float(self.mu[2]))
        self.Sigma = self.Sigma - W @ S @ W.T                  # (6)
        self.Sigma = 0.5 * (self.Sigma + self.Sigma.T)

    def _augment(self, mu_f: Array, Gv: Array, Gz: Array, R: Array, landmark_id: int) -> int:
        n = self.mu.size
        Gx = np.zeros((S_DIM, n))
        Gx[:, :R_DIM] = Gv
        cross = Gx @ self.Sigma                                # Σ_lx = G_v Σ_vx
        Sll = Gx @ self.Sigma @ Gx.T + Gz @ R @ Gz.T
        top = np.hstack([self.Sigma, cross.T])
        bottom = np.hstack([cross, Sll])
        self.Sigma = np.vstack([top, bottom])
        self.mu = np.concatenate([self.mu, mu_f])
        self.ids.append(landmark_id)
        return self.n_features - 1

    def _delete(self, i: int) -> None:
        self._check_index(i)
        last = self.n_features - 1
        order = list(range(self.mu.size))
        a, b = R_DIM + S_DIM * i, R_DIM + S_DIM * last
        order[a:a + S_DIM], order[b:b + S_DIM] = order[b:b + S_DIM], order[a:a + S_DIM]
        keep = order[:-S_DIM]
        self.mu = self.mu[keep]
        self.Sigma = self.Sigma[np.ix_(keep, keep)]
        self.ids[i] = self.ids[last]
        self.ids.pop()

    # -- the textbook front end: the soft-core's models and the filter in one place -------
    def predict(self, v: float, omega: float, dt: float, v_std: float, omega_std: float,
                period: float | None = None) -> None:
        """Predict with the velocity motion model over dt and the soft-core's process noise.

        :param v: linear velocity [m/s]
        :param omega: angular velocity [rad/s]
        :param dt: interval [s]
        :param v_std: σ of each odometry sample's v [m/s] (:class:`OdometryNoise`)
        :param omega_std: σ of each sample's ω [rad/s]
        :param period: the odometry period T̄ [s] (None: dt, one whole sample)
        """
        m = OdometryNoise(v_std, omega_std).motion(self.mu[:R_DIM], v, omega, dt,
                                                   dt if period is None else period)
        self._predict(m.mu_v, m.F, m.Q)

    def update(self, i: int, z: Array, R: Array, sensor: SensorPose = SensorPose()) -> Array:
        """Update with a range-bearing observation of landmark i.

        :param i: feature index
        :param z: (range, bearing)
        :param R: measurement noise (2, 2)
        :param sensor: sensor mounting pose
        :return: the innovation ν
        """
        self._check_index(i)
        m = measurement_model(self.mu[:R_DIM], self.landmark(i), sensor)
        nu = innovation(z, m.z)
        self._update(i, nu, m.Hv, m.Hf, R)
        return nu

    def augment(self, z: Array, R: Array, landmark_id: int = -1,
                sensor: SensorPose = SensorPose()) -> int:
        """Add a landmark initialised from a measurement.

        :param z: (range, bearing)
        :param R: measurement noise (2, 2)
        :param landmark_id: external id
        :param sensor: sensor mounting pose
        :return: the new landmark's index
        """
        inv = inverse_measurement(self.mu[:R_DIM], z, sensor)
        return self._augment(inv.landmark, inv.Gv, inv.Gz, R, landmark_id)


class BlockReferenceEkf(ReferenceEkf):
    """ReferenceEkf with the prediction and the update computed on the blocks they touch.

    (3), (4) with F_x = diag(F, I) and Q_x = diag(Q, Qf·I) change Σ_vv ← FΣ_vvFᵀ + Q,
    Σ_vm ← FΣ_vm and the landmark variances only: O(n) instead of the dense O(n³). The update
    (11), (12), (6) needs only ΣHᵀ, the columns of the pose and of landmark i: O(n²). The
    same equations as :class:`ReferenceEkf`, to rounding.
    """

    def _predict(self, mu_v: Array, F: Array, Q: Array, Qf: float = 0.0) -> None:
        self.mu[:R_DIM] = mu_v
        S = self.Sigma
        S[:R_DIM, :R_DIM] = F @ S[:R_DIM, :R_DIM] @ F.T + Q
        if S.shape[0] > R_DIM:
            S[:R_DIM, R_DIM:] = F @ S[:R_DIM, R_DIM:]
            S[R_DIM:, :R_DIM] = S[:R_DIM, R_DIM:].T
            if Qf:
                d = np.arange(R_DIM, S.shape[0])
                S[d, d] += Qf

    def _update(self, i: int, nu: Array, Hv: Array, Hf: Array, R: Array) -> None:
        self._check_index(i)
        k = R_DIM + S_DIM * i
        cols = np.r_[0:R_DIM, k:k + S_DIM]
        Hs = np.hstack([Hv, Hf])
        PHt = self.Sigma[:, cols] @ Hs.T                        # Σ Hᵀ (n, 2)
        S = Hs @ PHt[cols] + R                                  # (11)
        try:
            L = np.linalg.cholesky(S)
        except np.linalg.LinAlgError as exc:
            raise NumericalError(f'S must be positive definite, not {S.tolist()!r}') from exc
        W = PHt @ np.linalg.inv(S)                              # (12)
        self.mu += W @ nu                                       # (5)
        self.mu[2] = wrap_angle(float(self.mu[2]))
        WL = W @ L
        self.Sigma -= WL @ WL.T                                 # (6)


class ReferenceAccelerator:
    """An ideal float64 accelerator: offload requests answered from a reference filter.

    ``handle(request) -> Reply`` applies the operation and builds the Reply the way the
    accelerator must: μ_v, Σ_vv, and for ``request.read`` the ids, μ_fi and (``marginals``)
    Σ_vfi, Σ_fifi taken from Σ; ``new_index`` for Augment. Sequence numbers are checked per
    epoch: a repeat is answered DUPLICATE without applying, a gap OUT_OF_ORDER; a failing
    operation is REJECTED with the error text and leaves the state untouched.

    :param mu_v: initial pose (3,)
    :param Sigma_vv: initial pose covariance (3, 3)
    :param dense: the literal dense :class:`ReferenceEkf` (else :class:`BlockReferenceEkf`)
    :param max_hypotheses: hypothesis slots (``Request.hypothesis``; Branch copies a slot's
        filter, Drop frees one), as the accelerator's
    :ivar ekf: the filter of hypothesis slot 0
    :ivar slots: every slot's filter (None: free)
    :ivar requests: every request handled, in order
    :ivar fail_next: answer the next in-order request with this status (a test's injected
        failure), without applying it
    """

    def __init__(self, mu_v: Array, Sigma_vv: Array, dense: bool = True,
                 max_hypotheses: int = 1) -> None:
        """Start the filter at the initial pose with an empty map."""
        self.ekf: ReferenceEkf = (ReferenceEkf if dense else BlockReferenceEkf)(mu_v, Sigma_vv)
        self.slots: list[ReferenceEkf | None] = [self.ekf] + [None] * (max_hypotheses - 1)
        self.last_seq: dict[int, int] = {}
        self.requests: list[Request] = []
        self.fail_next: Status | None = None

    @property
    def max_hypotheses(self) -> int:
        """Hypothesis slots."""
        return len(self.slots)

    def _slot(self, name: str, h: int, live: bool = True) -> ReferenceEkf | None:
        k = len(self.slots)
        if not 0 <= h < k:
            raise StateError(f'{name} index must be < {k}, not {h!r}')
        if live and self.slots[h] is None:
            raise StateError(f'{name} {h} must be live (branched into), not free')
        return self.slots[h]

    def _reply(self, req: Request, status: Status, error: str = '',
               new_index: int = -1) -> Reply:
        h = req.hypothesis if 0 <= req.hypothesis < len(self.slots) \
            and self.slots[req.hypothesis] is not None else 0
        e = self.slots[h]
        assert e is not None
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
        return Reply(req.seq, req.epoch, 0, status, error, e.n_features, e.mu_v,
                     e.Sigma[:R_DIM, :R_DIM], read, tuple(int(e.ids[i]) for i in read), mu_f,
                     Svf, Sff, new_index, last_applied=self.last_seq.get(req.epoch, 0),
                     hypothesis=h)

    def handle(self, req: Request) -> Reply:
        """Apply one request and answer it.

        :param req: the request
        :return: the reply
        """
        self.requests.append(req)
        last = self.last_seq.get(req.epoch, 0)
        if req.seq <= last:
            return self._reply(req, Status.DUPLICATE, f'seq {req.seq} already applied')
        if req.seq != last + 1:
            return self._reply(req, Status.OUT_OF_ORDER, f'seq must be {last + 1}')
        self.last_seq[req.epoch] = req.seq
        if self.fail_next is not None:
            status, self.fail_next = self.fail_next, None
            return self._reply(req, status, 'injected failure')
        try:
            e = self._slot('hypothesis', req.hypothesis)
            assert e is not None
            if isinstance(req.op, Branch | Drop):
                return self._slot_op(req, req.op)
        except StateError as exc:
            return self._reply(req, Status.REJECTED, str(exc))
        n_after = e.n_features + (1 if isinstance(req.op, Augment) else 0)
        bad = [i for i in req.read if i >= n_after]
        if bad:
            return self._reply(req, Status.REJECTED,
                               f'read indices must be < {n_after}, not {bad!r}')
        mu, Sigma, ids = e.mu.copy(), e.Sigma.copy(), list(e.ids)
        try:
            new_index = e.apply(req.op)
        except EkfSlamError as exc:
            e.mu, e.Sigma, e.ids = mu, Sigma, ids
            return self._reply(req, Status.REJECTED, str(exc))
        return self._reply(req, Status.OK, '', new_index)

    def _slot_op(self, req: Request, op: Branch | Drop) -> Reply:
        """Apply a Branch (a deep copy of the source filter) or a Drop."""
        e = self.slots[req.hypothesis]
        assert e is not None
        if isinstance(op, Branch):
            src = self._slot('src hypothesis', op.src)
            assert src is not None
            self._slot('dst hypothesis', op.dst, live=False)
            n_after = src.n_features if op.dst == req.hypothesis else e.n_features
        else:
            self._slot('dropped hypothesis', op.slot)
            if op.slot == req.hypothesis:
                raise StateError(f'the request must address a hypothesis other than the '
                                 f'one it drops, not {op.slot}')
            n_after = e.n_features
        bad = [i for i in req.read if i >= n_after]
        if bad:
            raise StateError(f'read indices must be < {n_after}, not {bad!r}')
        if isinstance(op, Branch):
            assert src is not None
            new = copy.deepcopy(src)
            self.slots[op.dst] = new
            if op.dst == 0:
                self.ekf = new
        else:
            self.slots[op.slot] = None
        return self._reply(req, Status.OK)

    __call__ = handle


def reference_join(mu_G: Array, Sigma_G: Array, ids_G: list[int], mu_L: Array,
                   Sigma_L: Array, ids_L: list[int], pairs: list[tuple[int, int]]
                   ) -> tuple[Array, Array, list[int]]:
    """Join a closed local map into the global map, textbook (sequential map joining).

    G = (x_b, g_1, …) holds the base pose x_b (the robot pose where the local map started)
    and the global landmarks; L = (x_r, l_1, …) is the local map in x_b's frame, independent
    of G. The joined state is (x_b ⊕ x_r, g_1, …, x_b ⊕ l_1, …) with Σ' = J diag(Σ_G, Σ_L) Jᵀ;
    each matched pair (g, i) is then fused by one batch update with h = g − (x_b ⊕ l_i) = 0
    and no noise, and the duplicate x_b ⊕ l_i deleted (in descending i, each deletion moving
    the last landmark into the freed slot, as :meth:`ReferenceEkf.apply` does for Delete).

    :param mu_G: global state (3 + 2n_G,)
    :param Sigma_G: its covariance
    :param ids_G: its landmark ids
    :param mu_L: local state (3 + 2n_L,)
    :param Sigma_L: its covariance
    :param ids_L: its landmark ids
    :param pairs: (global index, local index) of landmarks seen in both maps
    :return: the joined μ, Σ and ids
    :raises StateError: if an index of ``pairs`` is out of range or repeated
    """
    nG, nL = (mu_G.size - R_DIM) // S_DIM, (mu_L.size - R_DIM) // S_DIM
    gs, ls = [g for g, _ in pairs], [i for _, i in pairs]
    if any(not 0 <= g < nG for g in gs) or any(not 0 <= i < nL for i in ls) \
            or len(set(gs)) != len(gs) or len(set(ls)) != len(ls):
        raise StateError(f'pairs must be distinct (global < {nG}, local < {nL}), '
                         f'not {pairs!r}')
    b = mu_G[:R_DIM]
    c, s = np.cos(b[2]), np.sin(b[2])
    Rot = np.array([[c, -s], [s, c]])
    mG, mL = mu_G.size, mu_L.size
    m = mG + S_DIM * nL
    J = np.zeros((m, mG + mL))
    J[:mG, :mG] = np.eye(mG)
    r = mu_L[:R_DIM]
    J[0:2, 2] = [-s * r[0] - c * r[1], c * r[0] - s * r[1]]
    J[:R_DIM, mG:mG + R_DIM] = np.eye(R_DIM)
    J[:2, mG:mG + 2] = Rot
    mu = np.concatenate([se2_compose(b, r), mu_G[R_DIM:], np.zeros(S_DIM * nL)])
    for i in range(nL):
        p = mu_L[R_DIM + S_DIM * i:R_DIM + S_DIM * i + S_DIM]
        k, kl = mG + S_DIM * i, mG + R_DIM + S_DIM * i
        J[k:k + 2, 0:2] = np.eye(2)
        J[k:k + 2, 2] = [-s * p[0] - c * p[1], c * p[0] - s * p[1]]
        J[k:k + 2, kl:kl + 2] = Rot
        mu[k:k + 2] = b[:2] + Rot @ p
    Js = csr_matrix(J)                 # J is the identity but for O(n_L) entries
    Z = np.zeros((mG, mL))
    Sigma = np.asarray((Js @ np.asarray(Js @ np.block([[Sigma_G, Z], [Z.T, Sigma_L]])).T).T)
    mu[2] = wrap_angle(float(mu[2]))
    if pairs:
        H = np.zeros((S_DIM * len(pairs), m))
        for q, (g, i) in enumerate(pairs):
            H[2 * q:2 * q + 2, R_DIM + 2 * g:R_DIM + 2 * g + 2] = np.eye(2)
            H[2 * q:2 * q + 2, mG + 2 * i:mG + 2 * i + 2] = -np.eye(2)
        nu = -(H @ mu)
        S = H @ Sigma @ H.T
        K = np.linalg.solve(S, H @ Sigma).T
        mu = mu + K @ nu
        mu[2] = wrap_angle(float(mu[2]))
        Sigma = Sigma - K @ S @ K.T
        Sigma = 0.5 * (Sigma + Sigma.T)
    ekf = ReferenceEkf(mu[:R_DIM], Sigma[:R_DIM, :R_DIM])
    ekf.mu, ekf.Sigma, ekf.ids = mu, Sigma, list(ids_G) + list(ids_L)
    for i in sorted(ls, reverse=True):
        ekf.apply(Delete(nG + i))
    return ekf.mu, ekf.Sigma, ekf.ids
