"""The offload protocol between the soft-core and the accelerator, as plain values.

The soft-core sends a :class:`Request` carrying one operation; the accelerator applies it
(fully or not at all) and answers with a :class:`Reply` holding what the soft-core needs
next: μ_v, Σ_vv and, for the landmark indices listed in ``Request.read``, μ_fi and (when
``marginals`` is set) the blocks Σ_vfi and Σ_fifi that data association needs.

Every value is validated on construction (shape, finiteness, ranges) and a
:class:`~ekf_fpga_slam.errors.ProtocolError` names the field that is wrong. ``msg_adapters``
turns these values into ROS messages and back.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np
import numpy.typing as npt

from ekf_fpga_slam.errors import ProtocolError

Array = npt.NDArray[np.float64]


class OpCode(IntEnum):
    """Operation codes of the offload channel."""

    PREDICT = 1
    UPDATE = 2
    AUGMENT = 3
    READ = 4
    DELETE = 5
    RESET = 6
    JOIN = 7
    BRANCH = 8
    DROP = 9


class Status(IntEnum):
    """Outcome of a request."""

    OK = 0
    REJECTED = 1
    DUPLICATE = 2
    OUT_OF_ORDER = 3
    CAPACITY = 4


def all_finite(arr: npt.NDArray[np.floating] | npt.NDArray[np.integer]) -> bool:
    """Return whether every element of a numeric array is finite.

    One reduction on the way that holds (a finite sum has finite terms); the element test
    only when the sum is not finite (an inf or nan, or a sum that overflowed).

    :param arr: the array
    :return: whether all elements are finite
    """
    if math.isfinite(float(np.add.reduce(arr, axis=None))):
        return True
    return bool(np.isfinite(arr).all())


def as_array(name: str, value: object, shape: tuple[int, ...]) -> Array:
    """Return ``value`` as a finite float64 array of ``shape`` (a copy).

    :param name: field name for the error message
    :param value: array-like
    :param shape: required shape
    :return: the array
    :raises ProtocolError: on a wrong shape or a non-finite element
    """
    if type(value) is np.ndarray and value.dtype == np.float64:
        arr: Array = value.copy()
    else:
        try:
            arr = np.array(value, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ProtocolError(f'{name} must be numeric of shape {shape}, '
                                f'not {value!r}') from exc
    if arr.shape != shape:
        raise ProtocolError(f'{name} must have shape {shape}, not {arr.shape}')
    if not all_finite(arr):
        raise ProtocolError(f'{name} must be finite, not {arr.tolist()!r}')
    return arr


def as_index(name: str, value: object, *, minimum: int = 0) -> int:
    """Return ``value`` as an int ≥ ``minimum``.

    :param name: field name for the error message
    :param value: an integer
    :param minimum: smallest allowed value
    :return: the integer
    :raises ProtocolError: if it is not an integer or is below ``minimum``
    """
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ProtocolError(f'{name} must be an integer, not {value!r}')
    if int(value) < minimum:
        raise ProtocolError(f'{name} must be >= {minimum}, not {value!r}')
    return int(value)


def _set(obj: object, name: str, value: object) -> None:
    object.__setattr__(obj, name, value)


@dataclass(frozen=True)
class Predict:
    """Prediction: μ_v ← α(...) as computed by the soft-core, (3) and (4) on Σ.

    :ivar mu_v: predicted pose (3,)
    :ivar F: motion Jacobian ∂α/∂x_v (3, 3)
    :ivar Q: process noise G M Gᵀ (3, 3), symmetric positive semi-definite
    :ivar Qf: variance added to every landmark coordinate over this interval (the landmark
        random walk, q·dt) [m²], finite and ≥ 0; 0 leaves Σ_ff as (3)/(4) do
    """

    mu_v: Array
    F: Array
    Q: Array
    Qf: float = 0.0
    code = OpCode.PREDICT

    def __post_init__(self) -> None:
        """Validate shapes and values."""
        _set(self, 'mu_v', as_array('mu_v', self.mu_v, (3,)))
        _set(self, 'F', as_array('F', self.F, (3, 3)))
        _set(self, 'Q', as_array('Q', self.Q, (3, 3)))
        qf = float(as_array('Qf', self.Qf, ()))
        if qf < 0.0:
            raise ProtocolError(f'Qf must be >= 0, not {self.Qf!r}')
        _set(self, 'Qf', qf)


@dataclass(frozen=True)
class Update:
    """Update with one observation of landmark ``index``: (11), (12), (5), (6).

    :ivar index: feature index in the state, 0-based
    :ivar nu: innovation z − z_pred (2,)
    :ivar Hv: ∂γ/∂x_v (2, 3)
    :ivar Hf: ∂γ/∂f_i (2, 2)
    :ivar R: measurement noise (2, 2)
    """

    index: int
    nu: Array
    Hv: Array
    Hf: Array
    R: Array
    code = OpCode.UPDATE

    def __post_init__(self) -> None:
        """Validate shapes and values."""
        _set(self, 'index', as_index('index', self.index))
        _set(self, 'nu', as_array('nu', self.nu, (2,)))
        _set(self, 'Hv', as_array('Hv', self.Hv, (2, 3)))
        _set(self, 'Hf', as_array('Hf', self.Hf, (2, 2)))
        _set(self, 'R', as_array('R', self.R, (2, 2)))


@dataclass(frozen=True)
class Augment:
    """State augmentation with a new landmark l = γ⁻¹(μ_v, z).

    Σ_ll = G_v Σ_vv G_vᵀ + G_z R G_zᵀ and Σ_lx = G_v Σ_vx for every state block x.

    :ivar landmark_id: external identity (≥ 0), or −1 when unknown
    :ivar mu_f: landmark position (2,)
    :ivar Gv: ∂l/∂x_v (2, 3)
    :ivar Gz: ∂l/∂z (2, 2)
    :ivar R: measurement noise (2, 2)
    """

    landmark_id: int
    mu_f: Array
    Gv: Array
    Gz: Array
    R: Array
    code = OpCode.AUGMENT

    def __post_init__(self) -> None:
        """Validate shapes and values."""
        _set(self, 'landmark_id', as_index('landmark_id', self.landmark_id, minimum=-1))
        _set(self, 'mu_f', as_array('mu_f', self.mu_f, (2,)))
        _set(self, 'Gv', as_array('Gv', self.Gv, (2, 3)))
        _set(self, 'Gz', as_array('Gz', self.Gz, (2, 2)))
        _set(self, 'R', as_array('R', self.R, (2, 2)))


@dataclass(frozen=True)
class Read:
    """Read back only: μ_v, Σ_vv and the landmarks listed in ``Request.read``."""

    code = OpCode.READ


@dataclass(frozen=True)
class Delete:
    """Remove landmark ``index`` from the state; the store compacts.

    The last landmark moves into the freed slot, so its index becomes ``index``.

    :ivar index: feature index to delete
    """

    index: int
    code = OpCode.DELETE

    def __post_init__(self) -> None:
        """Validate the index."""
        _set(self, 'index', as_index('index', self.index))


@dataclass(frozen=True)
class Reset:
    """Clear the map and restart from a pose.

    :ivar mu_v: initial pose (3,)
    :ivar Sigma_vv: initial pose covariance (3, 3)
    """

    mu_v: Array
    Sigma_vv: Array
    code = OpCode.RESET

    def __post_init__(self) -> None:
        """Validate shapes and values."""
        _set(self, 'mu_v', as_array('mu_v', self.mu_v, (3,)))
        _set(self, 'Sigma_vv', as_array('Sigma_vv', self.Sigma_vv, (3, 3)))


@dataclass(frozen=True)
class Join:
    """Join the closed local map into the global map (``mapping: local``).

    The global map holds x_b (the robot pose where the local map started) and the global
    landmarks; the local map (x_r, l_1, …, l_L) is in x_b's frame. The soft-core computes
    the new means and the Jacobians (models, as for every operation): x_b ⊕ x_r with
    ∂/∂x_b and ∂/∂x_r, and each x_b ⊕ l_i with ∂/∂x_b and ∂/∂l_i (the rotation of x_b, the
    same for every i). The accelerator appends the local landmarks to the global map, fuses
    each pair of ``pairs`` (global index, local index: the same landmark in both maps) and
    deletes the duplicate, then restarts the local map at the origin with zero covariance.

    :ivar mu_b: x_b ⊕ x_r (3,)
    :ivar Jb: ∂(x_b ⊕ x_r)/∂x_b (3, 3)
    :ivar Jr: ∂(x_b ⊕ x_r)/∂x_r (3, 3)
    :ivar mu_f: x_b ⊕ l_i (L, 2)
    :ivar Jf: ∂(x_b ⊕ l_i)/∂x_b (L, 2, 3)
    :ivar Rot: ∂(x_b ⊕ l)/∂l (2, 2)
    :ivar pairs: (global index, local index) of landmarks in both maps, each index once
    """

    mu_b: Array
    Jb: Array
    Jr: Array
    mu_f: Array
    Jf: Array
    Rot: Array
    pairs: tuple[tuple[int, int], ...] = ()
    code = OpCode.JOIN

    def __post_init__(self) -> None:
        """Validate shapes, values and the pairs."""
        _set(self, 'mu_b', as_array('mu_b', self.mu_b, (3,)))
        _set(self, 'Jb', as_array('Jb', self.Jb, (3, 3)))
        _set(self, 'Jr', as_array('Jr', self.Jr, (3, 3)))
        n = int(np.shape(self.mu_f)[0]) if np.ndim(self.mu_f) == 2 else -1
        _set(self, 'mu_f', as_array('mu_f', self.mu_f, (max(n, 0), 2)))
        _set(self, 'Jf', as_array('Jf', self.Jf, (n, 2, 3)))
        _set(self, 'Rot', as_array('Rot', self.Rot, (2, 2)))
        try:
            pairs = tuple((as_index('pairs', g), as_index('pairs', i)) for g, i in self.pairs)
        except (TypeError, ValueError) as exc:
            raise ProtocolError(f'pairs must be (global, local) index pairs, '
                                f'not {self.pairs!r}') from exc
        gs, ls = [g for g, _ in pairs], [i for _, i in pairs]
        if len(set(gs)) != len(gs) or len(set(ls)) != len(ls) or any(i >= n for i in ls):
            raise ProtocolError(f'pairs must name each index once and local indices < {n}, '
                                f'not {self.pairs!r}')
        _set(self, 'pairs', pairs)

    @property
    def n_local(self) -> int:
        """Landmarks L of the local map."""
        return int(self.mu_f.shape[0])


@dataclass(frozen=True)
class Branch:
    """Copy hypothesis ``src``'s state (μ, Σ, landmark ids) into slot ``dst`` (multi-hypothesis).

    ``dst`` may be free or live (a live one is overwritten); it must differ from ``src``. The
    request's own ``hypothesis`` is the slot whose pose the reply carries.

    :ivar src: the hypothesis copied, ≥ 0
    :ivar dst: the slot written, ≥ 0, ≠ src
    """

    src: int
    dst: int
    code = OpCode.BRANCH

    def __post_init__(self) -> None:
        """Validate the slots."""
        _set(self, 'src', as_index('src', self.src))
        _set(self, 'dst', as_index('dst', self.dst))
        if self.src == self.dst:
            raise ProtocolError(f'dst must differ from src {self.src}, not {self.dst!r}')


@dataclass(frozen=True)
class Drop:
    """Free hypothesis slot ``slot`` (multi-hypothesis).

    Slot 0 is never freed (it is the one a checkpoint holds): branch another hypothesis into
    it instead. The request's own ``hypothesis`` (whose pose the reply carries) must be
    another, live slot.

    :ivar slot: the slot freed, ≥ 1
    """

    slot: int
    code = OpCode.DROP

    def __post_init__(self) -> None:
        """Validate the slot."""
        _set(self, 'slot', as_index('slot', self.slot, minimum=1))


Operation = Predict | Update | Augment | Read | Delete | Reset | Join | Branch | Drop


@dataclass(frozen=True)
class Request:
    """One operation sent from the soft-core to the accelerator.

    :ivar seq: sequence number, 1, 2, 3, … within one soft-core ``epoch``
    :ivar epoch: the soft-core's session id (changes when it restarts)
    :ivar op: the operation
    :ivar read: landmark indices whose μ_fi (and marginals) the reply must carry
    :ivar marginals: also return Σ_vfi and Σ_fifi for ``read``
    :ivar stamp_ns: the input stamp the operation belongs to [ns]
    :ivar hypothesis: the hypothesis slot the operation (and the reply's read-back)
        addresses, 0 with a single hypothesis
    """

    seq: int
    epoch: int
    op: Operation
    read: tuple[int, ...] = ()
    marginals: bool = False
    stamp_ns: int = 0
    hypothesis: int = 0

    def __post_init__(self) -> None:
        """Validate sequence numbers and the read list."""
        _set(self, 'seq', as_index('seq', self.seq, minimum=1))
        _set(self, 'epoch', as_index('epoch', self.epoch))
        _set(self, 'stamp_ns', as_index('stamp_ns', self.stamp_ns))
        _set(self, 'hypothesis', as_index('hypothesis', self.hypothesis))
        if not isinstance(self.op, Predict | Update | Augment | Read | Delete | Reset | Join
                          | Branch | Drop):
            raise ProtocolError(f'op must be an Operation, not {self.op!r}')
        _set(self, 'read', tuple(as_index('read', i) for i in self.read))


def _empty(*shape: int) -> Array:
    return np.zeros(shape, dtype=np.float64)


@dataclass(frozen=True)
class Reply:
    """The accelerator's answer to one request.

    :ivar seq: the request's sequence number
    :ivar epoch: the request's soft-core epoch
    :ivar accel_epoch: the accelerator's epoch (changes when it restarts from a checkpoint)
    :ivar status: outcome
    :ivar error: why the request was not applied ('' when OK)
    :ivar n_features: landmarks in the state after the operation
    :ivar mu_v: robot pose (3,); after a Join, the global map's new base pose x_b (the local
        robot pose is then 0)
    :ivar Sigma_vv: robot covariance (3, 3); after a Join, the base pose's
    :ivar read: landmark indices whose data follows
    :ivar ids: their external ids (k,)
    :ivar mu_f: their positions (k, 2)
    :ivar Sigma_vf: cross covariances Σ_vfi (k, 3, 2), empty unless marginals were asked
    :ivar Sigma_ff: marginals Σ_fifi (k, 2, 2), empty unless marginals were asked
    :ivar new_index: index of the landmark an Augment added, −1 otherwise
    :ivar cycles: emulated cycles of this operation and of the reply's read-back (only the
        read-back's when nothing was applied)
    :ivar emulated_s: emulated time of those cycles [s]
    :ivar last_applied: highest sequence number applied in this epoch (0 when the
        accelerator follows another soft-core epoch)
    :ivar checkpoint_seq: every operation of this epoch up to this seq is in every
        checkpoint the accelerator would restore from (0: none); the soft-core may forget
        the operations up to it
    :ivar map_generation: how many times the map was cleared by the accelerator's ``reset``
        service (the soft-core clears its own map when it changes)
    :ivar hypothesis: the request's hypothesis slot (whose state the reply carries)
    """

    seq: int
    epoch: int
    accel_epoch: int
    status: Status
    error: str = ''
    n_features: int = 0
    mu_v: Array = field(default_factory=lambda: _empty(3))
    Sigma_vv: Array = field(default_factory=lambda: _empty(3, 3))
    read: tuple[int, ...] = ()
    ids: tuple[int, ...] = ()
    mu_f: Array = field(default_factory=lambda: _empty(0, 2))
    Sigma_vf: Array = field(default_factory=lambda: _empty(0, 3, 2))
    Sigma_ff: Array = field(default_factory=lambda: _empty(0, 2, 2))
    new_index: int = -1
    cycles: int = 0
    emulated_s: float = 0.0
    last_applied: int = 0
    checkpoint_seq: int = 0
    map_generation: int = 0
    hypothesis: int = 0

    def __post_init__(self) -> None:
        """Validate shapes against the read list."""
        k = len(self.read)
        for name in ('last_applied', 'checkpoint_seq', 'map_generation', 'hypothesis'):
            _set(self, name, as_index(name, getattr(self, name)))
        _set(self, 'status', Status(self.status))
        _set(self, 'mu_v', as_array('mu_v', self.mu_v, (3,)))
        _set(self, 'Sigma_vv', as_array('Sigma_vv', self.Sigma_vv, (3, 3)))
        _set(self, 'mu_f', as_array('mu_f', self.mu_f, (k, 2)))
        if len(self.ids) != k:
            raise ProtocolError(f'ids must have {k} entries, not {len(self.ids)}')
        kk = self.Sigma_vf.shape[0] if np.ndim(self.Sigma_vf) == 3 else -1
        if kk not in (0, k):
            raise ProtocolError(f'Sigma_vf must have 0 or {k} blocks, not {kk}')
        _set(self, 'Sigma_vf', as_array('Sigma_vf', self.Sigma_vf, (kk, 3, 2)))
        _set(self, 'Sigma_ff', as_array('Sigma_ff', self.Sigma_ff, (kk, 2, 2)))

    @property
    def ok(self) -> bool:
        """Whether the operation was applied."""
        return self.status == Status.OK
