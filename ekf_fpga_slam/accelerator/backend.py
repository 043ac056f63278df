"""Functional backends: what computes the results of a `Schedule` on the `BankedStore`.

Every backend works on the same store and the same schedules, so the timing report (from
:mod:`ekf_fpga_slam.accelerator.timing`) and the per-bank traffic counters are the same
whichever computes the numbers; only the arithmetic differs:

- ``emulate`` (:mod:`~ekf_fpga_slam.accelerator.emulate`): bit-exact to the PE array;
- ``reference``: float64 textbook products (numpy matmul) on the same store;
- ``host``: the fast BLAS path, :mod:`ekf_fpga_slam.accelerator.host` (registered lazily).

A backend implements :meth:`Backend.predict`, :meth:`Backend.innovation` (the steps of an
update before the S check), :meth:`Backend.correct` (the steps after it) and
:meth:`Backend.augment`; data movement (delete, read, reset), the traffic accounting and
the divider are shared here.
"""
from __future__ import annotations

import importlib
import math
import threading
from abc import ABC, abstractmethod
from typing import Any, ClassVar

import numpy as np

from ekf_fpga_slam.accelerator.config import R_DIM, S_DIM, AcceleratorConfig
from ekf_fpga_slam.accelerator.health import HealthMonitor, HealthReport
from ekf_fpga_slam.accelerator.schedule import (
    MatOp,
    Schedule,
    SmOp,
    Step,
    fuse_columns,
    has_landmark_noise,
    nonzero_columns,
)
from ekf_fpga_slam.accelerator.store import BankedStore, FloatArray, IntArray, Ref, ref_index
from ekf_fpga_slam.accelerator.timing import step_words
from ekf_fpga_slam.errors import ConfigError, NumericalError, StateError
from ekf_fpga_slam.models import wrap_angle
from ekf_fpga_slam.protocol import all_finite


def charge(store: BankedStore, steps: tuple[Step, ...] | list[Step]) -> None:
    """Count the external traffic of ``steps`` in the store, as the PE array streams it.

    A MatOp reads A's row once per block (``a_per_block``), B and C once, and writes every
    destination once; a SmOp reads its sources and writes its destinations.

    The words of each step come from :func:`~ekf_fpga_slam.accelerator.timing.step_words`
    (the timing model's own count, memoised for a schedule builder's steps), and the store
    bounds-checks every step's operands before anything is counted (once per memoised step).

    :param store: the store whose counters advance
    :param steps: the steps executed
    :raises CapacityError: if an operand addresses words outside the store
    """
    bmap = store.map
    key = (bmap.banks, bmap.block, bmap.mu_width, *map(id, steps))
    hit = _CHARGES.get(key)
    if hit is not None and all(a is b for a, b in zip(hit.steps, steps, strict=True)):
        store.count_words(hit.reads, hit.writes, hit.refs, hit)
        return
    words = [step_words(op, bmap) for op in steps]
    for op, sw in zip(steps, words, strict=True):
        store.check_refs(sw.refs, op if sw.frozen else None)
    for sw in words:
        store.count_words(sw.reads, sw.writes, ())
    if words and all(sw.frozen for sw in words):
        with _CHARGES_LOCK:
            while len(_CHARGES) >= CHARGE_CACHE_SIZE:
                del _CHARGES[next(iter(_CHARGES))]
            _CHARGES[key] = _Charge(tuple(steps), np.sum([sw.reads for sw in words], axis=0),
                                    np.sum([sw.writes for sw in words], axis=0),
                                    tuple(r for sw in words for r in sw.refs))


class _Charge:
    """The summed traffic of a run of memoised steps (what :func:`charge` counts at once).

    Also the token under which a store remembers that the steps' operands are inside it.
    """

    __slots__ = ('__weakref__', 'reads', 'refs', 'steps', 'writes')

    def __init__(self, steps: tuple[Step, ...], reads: IntArray, writes: IntArray,
                 refs: tuple[Ref, ...]) -> None:
        """Hold the steps (so their identities stay theirs while memoised) and the sums."""
        self.steps, self.reads, self.writes, self.refs = steps, reads, writes, refs


#: memoised step runs of :func:`charge` (bounded; oldest entries leave first)
CHARGE_CACHE_SIZE = 4096
_CHARGES: dict[tuple[int, ...], _Charge] = {}
_CHARGES_LOCK = threading.Lock()


def invert(S: FloatArray, dtype: np.dtype[Any]) -> FloatArray:
    """Invert a 2 × 2 S on the state machine's divider, in the configured precision.

    S is an innovation covariance, symmetric by definition, so the divider reads its upper
    triangle only: det = S00·S11 − S01·S01 (two MULT, one SUB, each rounded), then four
    divisions; the negations are exact. Reading S01 for S10 matters in float32: the
    computed HΣ̄Hᵀ is not exactly symmetric, and an asymmetric S⁻¹ in (6) feeds the
    covariance's antisymmetric part back with the gain K (E ← E + K H E Hᵀ Kᵀ), so rounding
    asymmetry would grow geometrically instead of staying at rounding level.
    S must be finite with S00 > 0, S11 > 0 and det > 0.

    :param S: innovation covariance (2, 2)
    :param dtype: precision
    :return: S⁻¹ (2, 2) in ``dtype``, exactly symmetric
    :raises NumericalError: if S is not positive definite or not finite
    """
    S = np.asarray(S, dtype=dtype)
    if S.shape != (S_DIM, S_DIM):
        raise StateError(f'S must have shape {(S_DIM, S_DIM)}, not {S.shape}')
    a, b, d = S[0, 0], S[0, 1], S[1, 1]
    det = a * d - b * b
    if not (all_finite(S) and a > 0 and d > 0 and det > 0
            and np.isfinite(det)):
        raise NumericalError(f'S must be positive definite, not {S.tolist()!r}')
    out = np.empty((S_DIM, S_DIM), dtype=dtype)
    out[0, 0] = d / det
    out[0, 1] = -b / det
    out[1, 0] = -b / det
    out[1, 1] = a / det
    return out


def wrap_word(value: np.floating[Any], dtype: np.dtype[Any]) -> np.floating[Any]:
    """Wrap θ to [−π, π), leaving a word that is already inside untouched (bit for bit).

    :param value: θ as stored
    :param dtype: precision
    :return: the wrapped word
    """
    v = float(value)
    if -math.pi <= v < math.pi:
        return dtype.type(value)  # type: ignore[no-any-return]
    w = dtype.type(wrap_angle(v))
    return w if w < math.pi else dtype.type(-math.pi)  # type: ignore[no-any-return]


class Backend(ABC):
    """How a schedule's results are computed; traffic and timing are shared.

    :param config: the accelerator configuration
    """

    name: ClassVar[str] = ''
    #: whether the BankedStore holds Σ for this backend (False: the backend keeps it)
    dense_store: ClassVar[bool] = True

    def __init__(self, config: AcceleratorConfig) -> None:
        """Keep the configuration."""
        self.config = config
        self.dtype = config.dtype
        #: precision of the on-chip registers (the word's; wider on the emulate backend
        #: with ``registers: float64``)
        self.reg_dtype = self.dtype

    # -- what a backend implements ----------------------------------------------------------
    @abstractmethod
    def predict(self, store: BankedStore, sched: Schedule, mu_v: FloatArray, F: FloatArray,
                Q: FloatArray, Qf: FloatArray) -> None:
        """Run (2), (3) and (4) on the store (and the landmark noise, when scheduled).

        :param store: the store
        :param sched: the prediction schedule
        :param mu_v: predicted pose (3,)
        :param F: motion Jacobian (3, 3)
        :param Q: process noise (3, 3)
        :param Qf: variance added to every landmark coordinate, (1, 1) register; used only
            when the schedule has the 'landmark_noise' step
        """

    @abstractmethod
    def innovation(self, store: BankedStore, sched: Schedule, H: FloatArray,
                   R: FloatArray) -> FloatArray:
        """Run the steps of (11) that produce S; nothing of the state is written.

        :param store: the store
        :param sched: the update schedule
        :param H: the non-zero columns of H, [H_v H_fi] (2, 5)
        :param R: measurement noise (2, 2)
        :return: S (2, 2) in the configured precision
        """

    @abstractmethod
    def correct(self, store: BankedStore, sched: Schedule, H: FloatArray, Sinv: FloatArray,
                nu: FloatArray) -> None:
        """Run (12), (5) and (6) after S was checked and inverted.

        :param store: the store
        :param sched: the update schedule
        :param H: [H_v H_fi] (2, 5)
        :param Sinv: S⁻¹ (2, 2)
        :param nu: innovation (2,)
        """

    @abstractmethod
    def augment(self, store: BankedStore, sched: Schedule, mu_f: FloatArray, Gv: FloatArray,
                Gz: FloatArray, R: FloatArray) -> None:
        """Append a landmark: its mean, Σ_lx and Σ_ll.

        :param store: the store (capacity already checked)
        :param sched: the augmentation schedule
        :param mu_f: landmark position (2,)
        :param Gv: ∂l/∂x_v (2, 3)
        :param Gz: ∂l/∂z (2, 2)
        :param R: measurement noise (2, 2)
        """

    # -- shared data movement ---------------------------------------------------------------
    def cast(self, value: object) -> FloatArray:
        """Round an input to the registers' precision (what the soft-core sends).

        :param value: array-like
        :return: the array in the on-chip registers' precision (the store's, but on the
            emulate backend with ``registers: float64``)
        """
        with np.errstate(over='ignore'):       # the caller rejects non-finite words
            return np.asarray(value, dtype=np.float64).astype(self.reg_dtype)

    def copy(self, store: BankedStore, op: SmOp, chip: dict[str, FloatArray]) -> list[
            FloatArray]:
        """Execute a 'copy' step: read every source first, then write the destinations.

        :param store: the store
        :param op: the step
        :param chip: on-chip registers by name
        :return: the values read
        """
        values = [store.read(ref) if ref.external else _chip(chip, ref) for ref in op.src]
        for ref, val in zip(op.dst, values, strict=False):
            if ref.external:
                store.write(ref, val)
            else:
                chip[ref.space] = np.array(val, dtype=self.reg_dtype)
        return values

    def delete(self, store: BankedStore, sched: Schedule) -> None:
        """Move the last landmark into the deleted slot and shrink the state.

        :param store: the store
        :param sched: the delete schedule
        """
        for op in sched.steps:
            if isinstance(op, SmOp):
                self.copy(store, op, {})
        store.dim = sched.new_dim

    def read(self, store: BankedStore, sched: Schedule) -> list[FloatArray]:
        """Read back what a read schedule lists.

        :param store: the store
        :param sched: the read schedule
        :return: the values, in the schedule's order
        """
        out: list[FloatArray] = []
        for op in sched.steps:
            if isinstance(op, SmOp):
                out.extend(self.copy(store, op, {}))
        return out

    def reset(self, store: BankedStore, sched: Schedule, mu_v: FloatArray,
              Sigma_vv: FloatArray) -> None:
        """Load a pose and empty the map.

        :param store: the store
        :param sched: the reset schedule
        :param mu_v: pose (3,)
        :param Sigma_vv: pose covariance (3, 3)
        """
        chip = {'mu_v': self.cast(mu_v).reshape(R_DIM, 1), 'Svv': self.cast(Sigma_vv)}
        for op in sched.steps:
            if isinstance(op, SmOp):
                self.copy(store, op, chip)
        store.dim = sched.new_dim

    def matmul(self, op: MatOp, A: FloatArray, B: FloatArray, C: FloatArray | None
               ) -> FloatArray:
        """Compute one MatOp's result from its operands (the backend's arithmetic).

        :param op: the operation (its code)
        :param A: (p, M)
        :param B: (M, q)
        :param C: (p, q) or None
        :return: R (p, q)
        """
        prod = np.asarray(A, dtype=np.float64) @ np.asarray(B, dtype=np.float64)
        out = prod if C is None else C + prod if op.code == '10' else C - prod
        return np.asarray(out, dtype=self.dtype)

    def run(self, store: BankedStore, sched: Schedule, chip: dict[str, FloatArray]) -> None:
        """Execute a schedule of MatOps and 'copy' steps step by step, vectorised.

        Each MatOp reads its operands, computes with :meth:`matmul`, then writes every
        destination (as the PE array does: results leave after the operation).

        :param store: the store (counted once for the whole schedule)
        :param sched: the schedule
        :param chip: on-chip registers by name (inputs; results are added)
        :raises StateError: on a state-machine step other than 'copy'
        """
        charge(store, sched.steps)
        for op in sched.steps:
            if isinstance(op, SmOp):
                if op.kind != 'copy':
                    raise StateError(f'run() executes copy steps only, not {op.kind!r}')
                vals = [_get(store, chip, ref) for ref in op.src]
                for ref, val in zip(op.dst, vals, strict=False):
                    _put(store, chip, ref, val)
                continue
            out = self.matmul(op, _get(store, chip, op.a), _get(store, chip, op.b),
                              None if op.c is None else _get(store, chip, op.c))
            for ref in op.outs:
                _put(store, chip, ref, out)
        store.dim = sched.new_dim

    def join(self, store: BankedStore, sched: Schedule, chip: dict[str, FloatArray]) -> None:
        """Execute a join schedule (:func:`~.schedule.join_schedule`) on the store.

        :param store: the store holding the global map (capacity checked)
        :param sched: the join schedule
        :param chip: its registers (:func:`~.schedule.join_registers`)
        """
        self.run(store, sched, chip)

    def fuse_nu(self, store: BankedStore, sched: Schedule, H: FloatArray) -> FloatArray:
        """Compute a fuse schedule's first step ν = 0 − Hμ (not counted here).

        :param store: the store
        :param sched: the fuse schedule
        :param H: (2, 4)
        :return: ν (2,)
        """
        op = sched.steps[0]
        assert isinstance(op, MatOp)
        chip = {'H': H, 'zero': np.zeros((S_DIM, 1), dtype=self.dtype)}
        out = self.matmul(op, _get(store, chip, op.a), _get(store, chip, op.b),
                          None if op.c is None else _get(store, chip, op.c))
        return np.asarray(out.T if op.transposed else out).reshape(S_DIM)

    # -- frames (see :func:`~.schedule.frame_update_schedule`) -------------------------------
    @property
    def frame_updates(self) -> int:
        """Updates whose landmark-block downdates one schedule pass applies at most.

        1 (here): every update runs :func:`~.schedule.update_schedule`, (6) over the whole Σ.
        """
        return 1

    #: columns of the gain banks the backend's schedules address (the store allocates them)
    gain_columns: int = S_DIM

    @property
    def pending_updates(self) -> int:
        """Updates whose landmark-block downdate waits for :meth:`frame_pass` (0 here)."""
        return 0

    def frame_pass(self, store: BankedStore) -> Schedule | None:
        """Apply the pending downdates in one pass; return its schedule (None: none pending).

        :param store: the store
        :return: the schedule executed, for the timing model
        """
        return None

    def discard_frame(self) -> None:  # noqa: B027  (nothing pending here)
        """Forget the pending downdates: the store's state is about to be replaced whole."""

    def current_sigma(self, store: BankedStore) -> FloatArray:
        """Return the active Σ as the state holds it (a copy: tests and small maps only).

        :param store: the store
        :return: Σ (m, m) in the configured precision
        """
        return np.array(store.sigma_view(), copy=True)

    def discard(self) -> None:  # noqa: B027  (no prepared state here; host keeps one)
        """Forget an innovation prepared by :meth:`innovation` that will not be corrected."""

    def check_health(self, store: BankedStore, monitor: HealthMonitor, *,
                     sweep: bool | None = None) -> HealthReport:
        """Check (and repair) the covariance's diagonal blocks in the banked store.

        :param store: the store (Σ lives in ``store.Sigma``, both triangles)
        :param monitor: the checks' configuration and counters
        :param sweep: force or skip the whole-matrix symmetry sweep (None: on schedule)
        :return: the report
        """
        return monitor.run(store.Sigma, store.dim, sweep=sweep)


def add_landmark_noise(store: BankedStore, sched: Schedule, Qf: FloatArray) -> None:
    """Execute a prediction's 'landmark_noise' step, if it has one: Σ_fkfk += Qf (rounded).

    :param store: the store
    :param sched: the prediction schedule
    :param Qf: (1, 1) register in the store's precision
    """
    if has_landmark_noise(sched):
        d = np.arange(R_DIM, store.dim)
        S = store.Sigma
        S[d, d] = S[d, d] + np.asarray(Qf, dtype=S.dtype).reshape(())


def _chip(chip: dict[str, FloatArray], ref: Ref) -> FloatArray:
    arr = chip[ref.space]
    out = arr[np.ix_(ref.rows, ref.cols)]
    return out.T if ref.t else out


def _get(store: BankedStore, chip: dict[str, FloatArray], ref: Ref) -> FloatArray:
    """Return the logical matrix of ``ref`` (a copy; the store's words are not counted)."""
    if not ref.external:
        return np.array(_chip(chip, ref))
    out = np.array(store._array(ref.space)[ref_index(ref)])
    if ref.pairs:
        return out[:, None]
    return out.T if ref.t else out


def _put(store: BankedStore, chip: dict[str, FloatArray], ref: Ref, values: FloatArray) -> None:
    """Write ``values`` (shape ``ref.shape``) to ``ref`` (not counted; chips grow)."""
    if ref.external:
        arr = store._array(ref.space)
        if ref.pairs:
            arr[ref.rows, ref.cols] = values[:, 0]
        else:
            arr[ref_index(ref)] = values.T if ref.t else values
        return
    v = values.T if ref.t else values
    rows, cols = ref.rows, ref.cols
    cur = chip.get(ref.space)
    need = (int(rows.max()) + 1 if rows.size else 0, int(cols.max()) + 1 if cols.size else 0)
    if cur is None or cur.shape[0] < need[0] or cur.shape[1] < need[1]:
        grown = np.zeros((max(need[0], 0 if cur is None else cur.shape[0]),
                          max(need[1], 0 if cur is None else cur.shape[1])),
                         dtype=store.dtype)
        if cur is not None:
            grown[:cur.shape[0], :cur.shape[1]] = cur
        chip[ref.space] = cur = grown
    cur[np.ix_(rows, cols)] = v


class ReferenceBackend(Backend):
    """Float64 textbook products (numpy matmul, BLAS) on the same store and schedules."""

    name = 'reference'

    def __init__(self, config: AcceleratorConfig) -> None:
        """Check the precision.

        :param config: the configuration (precision must be float64)
        :raises ConfigError: otherwise
        """
        super().__init__(config)
        if self.dtype != np.float64:
            raise ConfigError(f"backend 'reference' needs precision 'float64', "
                              f'not {config.precision!r}')
        self._Y: FloatArray = np.zeros((S_DIM, 0))

    def predict(self, store: BankedStore, sched: Schedule, mu_v: FloatArray, F: FloatArray,
                Q: FloatArray, Qf: FloatArray) -> None:
        """See :meth:`Backend.predict`."""
        m, S = store.dim, store.Sigma
        charge(store, sched.steps)
        store.mu[:R_DIM, 0] = mu_v
        T = F @ S[:R_DIM, :m]
        S[:R_DIM, :R_DIM] = T[:, :R_DIM] @ F.T + Q
        S[:R_DIM, R_DIM:m] = T[:, R_DIM:]
        S[R_DIM:m, :R_DIM] = T[:, R_DIM:].T
        add_landmark_noise(store, sched, Qf)

    def innovation(self, store: BankedStore, sched: Schedule, H: FloatArray,
                   R: FloatArray) -> FloatArray:
        """See :meth:`Backend.innovation`."""
        m, nz = store.dim, _nonzero(sched)
        charge(store, sched.steps[:sched.split])
        self._Y = H @ store.Sigma[nz, :m]
        return np.asarray(self._Y[:, nz] @ H.T + R)

    def correct(self, store: BankedStore, sched: Schedule, H: FloatArray, Sinv: FloatArray,
                nu: FloatArray) -> None:
        """See :meth:`Backend.correct`."""
        m, nz, S = store.dim, _nonzero(sched), store.Sigma
        charge(store, sched.steps[sched.split:])
        W = self._Y.T if self.config.schedule == 'reuse' else S[:m, nz] @ H.T
        store.W[:m] = W
        store.mu[:m, 0] += W @ (Sinv @ nu)
        store.mu[2, 0] = wrap_word(store.mu[2, 0], self.dtype)
        B = Sinv @ W.T
        step = max(1, (1 << 20) // max(m, 1))
        for r0 in range(0, m, step):
            r1 = min(m, r0 + step)
            S[r0:r1, :m] -= W[r0:r1] @ B

    def augment(self, store: BankedStore, sched: Schedule, mu_f: FloatArray, Gv: FloatArray,
                Gz: FloatArray, R: FloatArray) -> None:
        """See :meth:`Backend.augment`."""
        m, S = store.dim, store.Sigma
        charge(store, sched.steps)
        L = Gv @ S[:R_DIM, :m]
        S[m:m + S_DIM, :m] = L
        S[:m, m:m + S_DIM] = L.T
        S[m:m + S_DIM, m:m + S_DIM] = Gz @ R @ Gz.T + L[:, :R_DIM] @ Gv.T
        store.mu[m:m + S_DIM, 0] = mu_f
        store.dim = sched.new_dim


def _nonzero(sched: Schedule) -> IntArray:
    if sched.kind == 'fuse':
        return fuse_columns(sched.meta['index'], sched.meta['other'], R_DIM, S_DIM)
    return nonzero_columns(sched.meta['index'], R_DIM, S_DIM)


#: name → "module:Class" of every backend the Accelerator can load
BACKEND_TARGETS: dict[str, str] = {
    'emulate': 'ekf_fpga_slam.accelerator.emulate:EmulateBackend',
    'reference': 'ekf_fpga_slam.accelerator.backend:ReferenceBackend',
    'host': 'ekf_fpga_slam.accelerator.host:HostBackend',
}


def make_backend(config: AcceleratorConfig) -> Backend:
    """Instantiate the backend ``config.backend`` names.

    :param config: the configuration
    :return: the backend
    :raises ConfigError: if the backend's module is not available
    """
    target = BACKEND_TARGETS.get(config.backend)
    if target is None:
        raise ConfigError(f'backend must be one of {tuple(BACKEND_TARGETS)}, '
                          f'not {config.backend!r}')
    module, cls = target.split(':')
    try:
        kind: type[Backend] = getattr(importlib.import_module(module), cls)
    except (ImportError, AttributeError) as exc:
        raise ConfigError(f'backend {config.backend!r} must be importable as {target}, '
                          f'it is not: {exc}') from exc
    return kind(config)
