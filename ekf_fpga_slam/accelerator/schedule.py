"""The EKF state machine as a `Schedule` of block operations (paper, Sections 2.1 and 4).

A :class:`MatOp` is one matrix operation of Table 3 executed on the PE array,
``R = A·B`` (code 00), ``R = C + A·B`` (10) or ``R = C − A·B`` (11), already in the
orientation the state machine sends to the FIFOs: when B has fewer than j columns and A more
rows than B columns it is re-ordered into ``Rᵀ = Cᵀ ± BᵀAᵀ`` (Section 4.1). The PE array
partitions it into blocks of 1×M of A, M×j of B and 1×j of C, dealt round-robin to the PEs.
A :class:`SmOp` is work of the state machine itself: copies between memories, the divider
(inversion of S) and the wrap of θ.

The sparsity of H (8) is used exactly as Section 2.1 says: H = [H_v 0 H_fi 0] has r + s
non-zero columns, so HΣ̄ streams only those r + s rows of Σ̄ (inner dimension r + s, not m),
and Σ̄Hᵀ only those columns. Schedules are built from dimensions alone (index arrays of
O(m)), so the timing model can evaluate 12,000 landmarks without allocating Σ; the
functional backends execute the same steps on the store.

Schedules are values: their index arrays are read-only (so what the store and the timing
model derive from them is memoised, see :mod:`ekf_fpga_slam.accelerator.store`), and the
builders of the operations that repeat at one dimension (predict, update, augment, small
reads, reset) return a shared schedule from a bounded cache. Each carries its ``key``, the
builder's arguments, which the timing model uses to memoise its report.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from ekf_fpga_slam.accelerator.config import R_DIM, S_DIM
from ekf_fpga_slam.accelerator.store import IntArray, Ref, freeze, frozen_range, idx
from ekf_fpga_slam.errors import StateError

#: cached schedules per builder (bounded: the index arrays of size m are shared ranges)
CACHE_SIZE = 2048
#: reads of at most this many features are cached
READ_CACHE_MAX_FEATURES = 64

#: every key a FLOP/traffic report carries: Table 2's equations plus the other operations
EQ_KEYS = ('2', '3', '4', '10', '11', '12', '5', '6', 'augment', 'read', 'delete', 'reset',
           'landmark_noise', 'join', 'fuse', 'branch')
CODES = ('00', '10', '11')


@dataclass(frozen=True, eq=False)
class MatOp:
    """One PE-array matrix operation ``outs = C ± A·B`` (or ``A·B``).

    :ivar eq: equation key (see EQ_KEYS)
    :ivar label: human-readable name
    :ivar code: Table 3 operation code: '00' R = AB, '10' R = C + AB, '11' R = C − AB
    :ivar a: A (p × M) — each block holds one row of it, reused j times
    :ivar b: B (M × q) — each block holds an M × j slice of it
    :ivar c: C (p × q) or None for code '00'
    :ivar outs: destinations of R (p × q); the first defines the shape
    :ivar transposed: the state machine re-ordered the operation into Rᵀ = Cᵀ ± BᵀAᵀ
    :ivar a_per_block: A's row is fetched once per block (Eq. 17's m²s/j term), else once
    """

    eq: str
    label: str
    code: str
    a: Ref
    b: Ref
    c: Ref | None
    outs: tuple[Ref, ...]
    transposed: bool = False
    a_per_block: bool = True

    @property
    def p(self) -> int:
        """Rows of R."""
        return self.a.shape[0]

    @property
    def inner(self) -> int:
        """Inner dimension M."""
        return self.a.shape[1]

    @property
    def q(self) -> int:
        """Columns of R."""
        return self.b.shape[1]


@dataclass(frozen=True, eq=False)
class SmOp:
    """Work of the state machine: a copy, the divider, the wrap of θ or a scalar add.

    'copy' src → dst, 'inv' (divider: S⁻¹), 'wrap' (θ) or 'addq' (dst = src[0] + the
    scalar register src[1], element by element).

    :ivar eq: equation key
    :ivar label: human-readable name
    :ivar kind: 'copy', 'inv', 'wrap' or 'addq'
    :ivar src: sources (read; external ones are counted)
    :ivar dst: destinations (written), same logical shapes as ``src``
    :ivar adds: additions/subtractions
    :ivar muls: multiplications
    :ivar divs: divisions
    """

    eq: str
    label: str
    kind: str
    src: tuple[Ref, ...] = ()
    dst: tuple[Ref, ...] = ()
    adds: int = 0
    muls: int = 0
    divs: int = 0


Step = MatOp | SmOp


@dataclass(frozen=True, eq=False)
class Schedule:
    """The steps of one protocol operation.

    :ivar kind: 'predict', 'update', 'augment', 'delete', 'read', 'reset', 'join', 'fuse' or
        'frame' (a frame's covariance pass)
    :ivar dim: state dimension m before the operation
    :ivar steps: the steps, in order
    :ivar split: for an update, the number of steps that produce S; the state machine
        checks S (positive definite) before it runs the rest, so nothing is written first
    :ivar new_dim: state dimension after the operation
    :ivar meta: the operation's parameters ('index' of an update or delete, 'k' of a read)
    :ivar key: the builder and its arguments, e.g. ``('update', m, i, j, 'paper', r, s)``;
        None for a hand-made schedule (the timing model then never memoises it). A schedule
        derived from a built one with other steps (``dataclasses.replace``) must set
        ``key=None``
    """

    kind: str
    dim: int
    steps: tuple[Step, ...]
    split: int = 0
    new_dim: int = 0
    meta: dict[str, int] = field(default_factory=dict)
    key: tuple[Any, ...] | None = None


def sigma(rows: IntArray, cols: IntArray) -> Ref:
    """Return a reference to a block of Σ.

    :param rows: physical rows
    :param cols: physical columns
    :return: the reference
    """
    return Ref('sigma', rows, cols)


def mu(rows: IntArray) -> Ref:
    """Return a reference to a slice of μ as a column vector.

    :param rows: state indices
    :return: the reference
    """
    return Ref('mu', rows, frozen_range(0, 1))


def gain(m: int, s: int) -> Ref:
    """Return a reference to the gain W' (m × s) in banks 2 and 3.

    :param m: rows
    :param s: columns
    :return: the reference (over shared read-only ranges)
    """
    return Ref('w', frozen_range(0, m), frozen_range(0, s))


def chip(name: str, p: int, q: int) -> Ref:
    """Return a reference to an on-chip register matrix of shape (p, q), read-only indices.

    :param name: register name
    :param p: rows
    :param q: columns
    :return: the reference
    """
    return Ref(name, frozen_range(0, p), frozen_range(0, q))


_rng = frozen_range


def matop(eq: str, label: str, code: str, a: Ref, b: Ref, c: Ref | None,
          outs: tuple[Ref, ...], j: int, *, a_per_block: bool = True) -> MatOp:
    """Build a MatOp in the orientation the state machine uses (Section 4.1).

    :param eq: equation key
    :param label: name
    :param code: '00', '10' or '11'
    :param a: A (p × M)
    :param b: B (M × q)
    :param c: C (p × q) or None
    :param outs: destinations, each (p × q)
    :param j: PE buffer size
    :param a_per_block: fetch A's row once per block
    :return: the operation, transposed when B has fewer than j columns and A more rows
    :raises StateError: on inconsistent shapes or a code without/with C
    """
    p, M = a.shape
    if b.shape[0] != M:
        raise StateError(f'{label}: B must have {M} rows, not {b.shape[0]}')
    q = b.shape[1]
    for o in ((c,) if c is not None else ()) + outs:
        if o.shape != (p, q):
            raise StateError(f'{label}: C and R must have shape {(p, q)}, not {o.shape}')
    if code not in CODES or (code == '00') != (c is None):
        raise StateError(f'{label}: code must be 00 without C or 10/11 with C, not {code!r}')
    if q < j and p > q:
        return MatOp(eq, label, code, b.T, a.T, None if c is None else c.T,
                     tuple(o.T for o in outs), True, a_per_block)
    return MatOp(eq, label, code, a, b, c, outs, False, a_per_block)


def inverse_flops(s: int) -> tuple[int, int, int]:
    """FLOPs of the state machine's s × s inversion (adds, muls, divs).

    s = 2 uses the closed form (det: 2 mul + 1 sub, then 4 divisions; negation is free);
    other sizes Gauss–Jordan elimination without pivoting (timing model only).

    :param s: size of S
    :return: (adds, muls, divs)
    """
    if s == 1:
        return 0, 0, 1
    if s == 2:
        return 1, 2, 4
    return s * (s - 1) * s, s * (s - 1) * s + s * (s - 1), s * s


def predict_schedule(m: int, j: int, r: int = R_DIM, landmark_noise: bool = False) -> Schedule:
    """(2), (3) and (4) for a state of dimension m.

    :param m: state dimension
    :param j: PE buffer size
    :param r: robot state size
    :param landmark_noise: also add the register Qf to every landmark variance (the
        landmark random walk, key 'landmark_noise': m − r adds by the state machine)
    :return: the schedule (shared: cached by its arguments)
    """
    return _predict_schedule(int(m), int(j), int(r), bool(landmark_noise))


@functools.lru_cache(maxsize=CACHE_SIZE)
def _predict_schedule(m: int, j: int, r: int, landmark_noise: bool) -> Schedule:
    v = _rng(0, r)
    steps: list[Step] = [SmOp('2', 'mu_v <- alpha', 'copy', (chip('mu_v', r, 1),),
                              (mu(v),))]
    steps.append(matop('3', 'T = F Svv', '00', chip('F', r, r), sigma(v, v), None,
                       (chip('T', r, r),), j))
    steps.append(matop('3', 'Svv = Q + T Ft', '10', chip('T', r, r),
                       chip('F', r, r).T, chip('Q', r, r), (sigma(v, v),), j))
    if m > r:
        f = _rng(r, m)
        steps.append(matop('4', 'Svf = F Svf', '00', chip('F', r, r), sigma(v, f), None,
                           (sigma(v, f), sigma(f, v).T), j))
        if landmark_noise:
            diag = Ref('sigma', f, f, pairs=True)
            steps.append(SmOp('landmark_noise', 'diag(Sff) += Qf', 'addq',
                              (diag, chip('Qf', 1, 1)), (diag,), adds=m - r))
    return Schedule('predict', m, tuple(steps), new_dim=m,
                    key=('predict', m, j, r, landmark_noise))


def has_landmark_noise(sched: Schedule) -> bool:
    """Whether a prediction schedule ends with the 'landmark_noise' step.

    :param sched: a schedule
    :return: True when its backend must add Qf to every landmark variance
    """
    return bool(sched.steps) and sched.steps[-1].eq == 'landmark_noise'


def update_schedule(m: int, i: int, j: int, schedule: str = 'paper', r: int = R_DIM,
                    s: int = S_DIM) -> Schedule:
    """(11), the inversion of S, (12), (5) and (6) for an observation of feature i.

    'paper': (11) S = HΣ̄Hᵀ + R with HΣ̄ streamed through; (12) W' = Σ̄Hᵀ recomputed;
    (5) μ += W'(S⁻¹ν); (6) B = S⁻¹W'ᵀ, Σ −= W'B. 'reuse': (11) keeps W' = (HΣ̄)ᵀ in banks
    2–3 and (12) costs nothing.

    :param m: state dimension
    :param i: feature index
    :param j: PE buffer size
    :param schedule: 'paper' or 'reuse'
    :param r: robot state size
    :param s: feature state size
    :return: the schedule (shared: cached by its arguments)
    :raises StateError: if i is out of range
    """
    n = (m - r) // s
    if not 0 <= i < n:
        raise StateError(f'feature index must be < {n}, not {i!r}')
    return _update_schedule(int(m), int(i), int(j), str(schedule), int(r), int(s))


@functools.lru_cache(maxsize=CACHE_SIZE)
def _nonzero_cols(k: int, r: int, s: int) -> IntArray:
    return freeze(np.concatenate([idx(0, r), idx(k, k + s)]))


def nonzero_columns(i: int, r: int = R_DIM, s: int = S_DIM) -> IntArray:
    """Return the state indices of the non-zero columns of H for feature i (read-only).

    :param i: feature index
    :param r: robot state size
    :param s: feature state size
    :return: [0 … r−1, k … k+s−1] with k = r + s·i
    """
    return _nonzero_cols(r + s * int(i), r, s)


@functools.lru_cache(maxsize=CACHE_SIZE)
def _update_schedule(m: int, i: int, j: int, schedule: str, r: int, s: int) -> Schedule:
    steps, split = _update_steps(m, nonzero_columns(i, r, s), j, schedule, s, [])
    return Schedule('update', m, tuple(steps), split=split, new_dim=m,
                    meta={'index': i}, key=('update', m, i, j, schedule, r, s))


def _update_steps(m: int, nz: IntArray, j: int, schedule: str, s: int,
                  steps: list[Step], eq: dict[str, str] | None = None, W: Ref | None = None,
                  downdate: bool = True) -> tuple[list[Step], int]:
    """Append (11), the divider, (12), (5), (6) for an H whose non-zero columns are nz.

    :param m: state dimension
    :param nz: the non-zero columns of H (read-only)
    :param j: PE buffer size
    :param schedule: 'paper' or 'reuse'
    :param s: rows of H
    :param steps: steps before (the returned list extends it)
    :param eq: equation key of each of '11', '12', '5', '6' (default: themselves)
    :param W: where the gain W' (m × s) lives (default: :func:`gain`)
    :param downdate: append (6) (False: the caller appends its own)
    :return: the steps and the split (steps that produce S)
    """
    e = {k: k for k in ('11', '12', '5', '6')} if eq is None else eq
    all_m = _rng(0, m)
    H = chip('H', s, nz.size)
    Y = chip('Y', s, m)
    Wg = gain(m, s) if W is None else W
    outs11 = (Y, Wg.T) if schedule == 'reuse' else (Y,)
    steps.extend([
        matop(e['11'], 'Y = H Sbar', '00', H, sigma(nz, all_m), None, outs11, j),
        matop(e['11'], 'S = R + Y Ht', '10', Ref('Y', _rng(0, s), nz), H.T, chip('R', s, s),
              (chip('S', s, s),), j),
    ])
    split = len(steps)
    adds, muls, divs = inverse_flops(s)
    steps.append(SmOp(e['11'], 'Sinv = S^-1 (divider)', 'inv', (chip('S', s, s),),
                      (chip('Sinv', s, s),), adds, muls, divs))
    if schedule == 'paper':
        steps.append(matop(e['12'], "W' = Sbar Ht", '00', sigma(all_m, nz), H.T, None,
                           (Wg,), j))
    Sinv = chip('Sinv', s, s)
    steps.append(matop(e['5'], 't = Sinv nu', '00', Sinv, chip('nu', s, 1), None,
                       (chip('t', s, 1),), j))
    steps.append(matop(e['5'], "mu = mu + W' t", '10', Wg, chip('t', s, 1),
                       mu(all_m), (mu(all_m),), j))
    steps.append(SmOp(e['5'], 'wrap theta', 'wrap', (mu(_rng(2, 3)),), (mu(_rng(2, 3)),)))
    if downdate:
        steps.append(matop(e['6'], "B = Sinv W't", '00', Sinv, Wg.T, None,
                           (chip('B', s, m),), j))
        steps.append(matop(e['6'], "Sigma = Sigma - W' B", '11', Wg, chip('B', s, m),
                           sigma(all_m, all_m), (sigma(all_m, all_m),), j))
    return steps, split


# -- frames: the downdates of a frame's updates stacked into one covariance pass -------------
#
# Inside a frame, update u (u = 0, 1, …, the updates before it in the frame) keeps its gain
# W'_u and B_uᵀ = (S⁻¹W'_uᵀ)ᵀ in slot u of the gain banks ('w' columns 2su … 2su + 2s − 1:
# W'_u, then B_uᵀ). Its (6) runs at once on the robot rows and columns of Σ (what every
# reply reads back), while the landmark block waits: one pass per frame,
#
#     Σ_ff = Σ_ff − A B,  A = [W'_0,f … W'_{k−1},f] (d × sk),  B = [B_0,f; …; B_{k−1},f],
#
# a single code-11 operation with inner dimension sk. A later update of the frame reads the
# rows (and, for the 'paper' schedule's (12), the columns) of its feature through what is
# pending: R = C − A_i B over those rows, written back, then A_i (and B_i) zeroed so the
# pass leaves them alone. Every word of Σ thus receives the same rounded products in the
# same order as with one (6) per update: the frame's result is the per-update result, bit
# for bit. All of that downdate work is counted under (6): its FLOPs are those of the k
# per-update passes (4·k·m² of them), plus the early applications, O(m·k) per update.


@functools.lru_cache(maxsize=64)
def frame_slot_columns(u: int, s: int = S_DIM) -> tuple[IntArray, IntArray]:
    """Return the gain-bank columns of the slots before u: the stacked A and Bᵀ.

    :param u: slots (updates of the frame so far)
    :param s: feature state size
    :return: (A's columns, Bᵀ's columns), s·u each (read-only)
    """
    base = 2 * s * np.arange(u, dtype=np.int64)[:, None]
    a = (base + np.arange(s)[None, :]).reshape(-1)
    return freeze(a), freeze(a + s)


def frame_update_schedule(m: int, i: int, j: int, u: int, schedule: str = 'paper',
                          r: int = R_DIM, s: int = S_DIM) -> Schedule:
    """Build an update inside a frame, after u whose landmark-block downdates are pending.

    The rows of feature i (and for 'paper' its columns) get what is pending first; then
    (11), the divider, (12) and (5) as in :func:`update_schedule` with W' in slot u, and
    (6) on the robot rows and columns now, its landmark block left to
    :func:`frame_pass_schedule`.

    :param m: state dimension
    :param i: feature index
    :param j: PE buffer size
    :param u: updates of the frame before this one (its slot)
    :param schedule: 'paper' or 'reuse'
    :param r: robot state size
    :param s: feature state size
    :return: the schedule (kind 'update', meta 'index' i and 'slot' u; shared)
    :raises StateError: if i is out of range or u < 0
    """
    n = (m - r) // s
    if not 0 <= i < n:
        raise StateError(f'feature index must be < {n}, not {i!r}')
    if u < 0:
        raise StateError(f'the slot must be >= 0, not {u!r}')
    return _frame_update_schedule(int(m), int(i), int(j), int(u), str(schedule), int(r),
                                  int(s))


@functools.lru_cache(maxsize=CACHE_SIZE)
def _frame_update_schedule(m: int, i: int, j: int, u: int, schedule: str, r: int,
                           s: int) -> Schedule:
    k = r + s * i
    kf, f, v, all_m = _rng(k, k + s), _rng(r, m), _rng(0, r), _rng(0, m)
    steps: list[Step] = []
    if u:
        Ac, Bc = frame_slot_columns(u, s)
        steps.append(matop('6', 'Sigma_i. = Sigma_i. - A_i B (pending)', '11',
                           Ref('w', kf, Ac), Ref('w', f, Bc).T, sigma(kf, f), (sigma(kf, f),),
                           j))
        zero = chip('zero', s, s * u)
        src, dst = [zero], [Ref('w', kf, Ac)]
        rest = freeze(np.concatenate([idx(r, k), idx(k + s, m)]))
        if schedule == 'paper' and rest.size:
            steps.append(matop('6', 'Sigma_.i = Sigma_.i - A B_i (pending)', '11',
                               Ref('w', rest, Ac), Ref('w', kf, Bc).T, sigma(rest, kf),
                               (sigma(rest, kf),), j))
        if schedule == 'paper':
            src.append(zero)
            dst.append(Ref('w', kf, Bc))
        steps.append(SmOp('6', 'A_i = 0 (applied)', 'copy', tuple(src), tuple(dst)))
    wc = frame_slot_columns(u + 1, s)
    W = Ref('w', all_m, freeze(wc[0][s * u:]))
    Bt = Ref('w', all_m, freeze(wc[1][s * u:]))
    steps, split = _update_steps(m, nonzero_columns(i, r, s), j, schedule, s, steps, W=W,
                                 downdate=False)
    Sinv = chip('Sinv', s, s)
    steps.append(matop('6', "B = Sinv W't", '00', Sinv, W.T, None, (chip('B', s, m), Bt.T),
                       j))
    steps.append(matop('6', "Sigma_v. = Sigma_v. - W'_v B", '11', Ref('w', v, W.cols),
                       chip('B', s, m), sigma(v, all_m), (sigma(v, all_m),), j))
    if m > r:
        steps.append(matop('6', "Sigma_fv = Sigma_fv - W'_f B_v", '11', Ref('w', f, W.cols),
                           Ref('B', _rng(0, s), v), sigma(f, v), (sigma(f, v),), j))
    return Schedule('update', m, tuple(steps), split=split, new_dim=m,
                    meta={'index': i, 'slot': u},
                    key=('frame_update', m, i, j, schedule, u, r, s))


def frame_pass_schedule(m: int, u: int, j: int, r: int = R_DIM, s: int = S_DIM) -> Schedule:
    """Build the frame's covariance pass: Σ_ff = Σ_ff − A B over u pending slots (key '6').

    :param m: state dimension
    :param u: pending updates (≥ 1)
    :param j: PE buffer size
    :param r: robot state size
    :param s: feature state size
    :return: the schedule (kind 'frame', meta 'updates' u; shared)
    :raises StateError: if u < 1
    """
    if u < 1:
        raise StateError(f'a frame pass needs >= 1 pending update, not {u!r}')
    return _frame_pass_schedule(int(m), int(u), int(j), int(r), int(s))


@functools.lru_cache(maxsize=256)
def _frame_pass_schedule(m: int, u: int, j: int, r: int, s: int) -> Schedule:
    Ac, Bc = frame_slot_columns(u, s)
    f = _rng(r, m)
    steps: tuple[Step, ...] = (matop('6', "Sigma_ff = Sigma_ff - A B (the frame's downdates)",
                                     '11', Ref('w', f, Ac), Ref('w', f, Bc).T, sigma(f, f),
                                     (sigma(f, f),), j),)
    return Schedule('frame', m, steps, new_dim=m, meta={'updates': u},
                    key=('frame', m, u, j, r, s))


def augment_schedule(m: int, j: int, r: int = R_DIM, s: int = S_DIM) -> Schedule:
    """State augmentation: Σ_lx = G_v Σ_vx, Σ_ll = G_z R G_zᵀ + (G_v Σ_vv) G_vᵀ.

    :param m: state dimension before
    :param j: PE buffer size
    :param r: robot state size
    :param s: feature state size
    :return: the schedule (new_dim = m + s; shared: cached by its arguments)
    """
    return _augment_schedule(int(m), int(j), int(r), int(s))


@functools.lru_cache(maxsize=64)
def _augment_schedule(m: int, j: int, r: int, s: int) -> Schedule:
    v, all_m, new = _rng(0, r), _rng(0, m), _rng(m, m + s)
    steps: list[Step] = [
        matop('augment', 'L = Gv Sv.', '00', chip('Gv', s, r), sigma(v, all_m), None,
              (sigma(new, all_m), sigma(all_m, new).T, chip('L', s, m)), j),
        matop('augment', 'N = Gz R', '00', chip('Gz', s, s), chip('R', s, s), None,
              (chip('N', s, s),), j),
        matop('augment', 'N2 = N Gzt', '00', chip('N', s, s), chip('Gz', s, s).T,
              None, (chip('N2', s, s),), j),
        matop('augment', 'Sll = N2 + Lv Gvt', '10', Ref('L', _rng(0, s), v),
              chip('Gv', s, r).T, chip('N2', s, s), (sigma(new, new),), j),
        SmOp('augment', 'mu_l', 'copy', (chip('mu_f', s, 1),), (mu(new),)),
    ]
    return Schedule('augment', m, tuple(steps), new_dim=m + s,
                    key=('augment', m, j, r, s))


def delete_schedule(m: int, i: int, r: int = R_DIM, s: int = S_DIM) -> Schedule:
    """Delete feature i: the last feature moves into its slot (O(m) words, not O(m²)).

    :param m: state dimension before
    :param i: feature index
    :param r: robot state size
    :param s: feature state size
    :return: the schedule (new_dim = m − s)
    :raises StateError: if i is out of range
    """
    n = (m - r) // s
    if not 0 <= i < n:
        raise StateError(f'feature index must be < {n}, not {i!r}')
    k, last = r + s * i, m - s
    new = m - s
    steps: list[Step] = []
    if k != last:
        order = idx(0, new)
        order[k:k + s] = idx(last, m)                  # Σ'[x, y] = Σ[order[x], order[y]]
        order = freeze(order)
        kk, ll = _rng(k, k + s), _rng(last, m)
        steps.append(SmOp('delete', 'move last feature into the slot', 'copy',
                          (sigma(ll, order), sigma(order, ll), mu(ll)),
                          (sigma(kk, _rng(0, new)), sigma(_rng(0, new), kk), mu(kk))))
    return Schedule('delete', m, tuple(steps), new_dim=new, meta={'index': i},
                    key=('delete', m, i, r, s))


def read_schedule(m: int, features: tuple[int, ...] | IntArray, marginals: bool,
                  r: int = R_DIM, s: int = S_DIM) -> Schedule:
    """Read back μ_v, Σ_vv and, for each listed feature, μ_fi (and Σ_vfi, Σ_fifi).

    The diagonal blocks Σ_fifi of k features are read as one vectorised access.

    :param m: state dimension
    :param features: feature indices
    :param marginals: also read Σ_vfi and Σ_fifi
    :param r: robot state size
    :param s: feature state size
    :return: the schedule (shared for at most READ_CACHE_MAX_FEATURES features)
    :raises StateError: if a feature index is out of range
    """
    n = (m - r) // s
    if isinstance(features, tuple) and len(features) <= READ_CACHE_MAX_FEATURES:
        if all(isinstance(x, int) and 0 <= x < n for x in features):
            return _read_schedule(int(m), features, bool(marginals), int(r), int(s))
    f = np.asarray(features, dtype=np.int64).reshape(-1)
    if f.size and (int(f.min()) < 0 or int(f.max()) >= n):
        bad = int(f[(f < 0) | (f >= n)][0])
        raise StateError(f'feature index must be < {n}, not {bad!r}')
    if f.size <= READ_CACHE_MAX_FEATURES:
        return _read_schedule(int(m), tuple(int(x) for x in f), bool(marginals), int(r),
                              int(s))
    return _build_read(m, f, bool(marginals), r, s, None)


@functools.lru_cache(maxsize=CACHE_SIZE)
def _read_schedule(m: int, features: tuple[int, ...], marginals: bool, r: int,
                   s: int) -> Schedule:
    f = np.asarray(features, dtype=np.int64).reshape(-1)
    return _build_read(m, f, marginals, r, s, ('read', m, features, marginals, r, s))


def _build_read(m: int, f: IntArray, marginals: bool, r: int, s: int,
                key: tuple[Any, ...] | None) -> Schedule:
    v = _rng(0, r)
    cols = freeze((r + s * f[:, None] + np.arange(s)[None, :]).reshape(-1))   # (k·s,)
    src: list[Ref] = [mu(v), sigma(v, v)]
    if f.size:
        src.append(mu(cols))
        if marginals:
            src.append(sigma(v, cols))
            # Σ_fifi blocks: rows repeated s times against their own block's columns
            rr = freeze(np.repeat(cols, s))
            cc = freeze(r + s * np.repeat(f, s * s) + np.tile(np.arange(s), s * f.size))
            src.append(Ref('sigma', rr, cc, pairs=True))
    steps: tuple[Step, ...] = (SmOp('read', 'read back', 'copy', tuple(src), ()),)
    return Schedule('read', m, steps, new_dim=m, meta={'k': int(f.size)}, key=key)


def reset_schedule(r: int = R_DIM) -> Schedule:
    """Restart from a pose: write μ_v and Σ_vv, the map becomes empty.

    :param r: robot state size
    :return: the schedule (shared)
    """
    return _reset_schedule(int(r))


@functools.lru_cache(maxsize=8)
def _reset_schedule(r: int) -> Schedule:
    v = _rng(0, r)
    steps: tuple[Step, ...] = (SmOp('reset', 'load pose', 'copy',
                                    (chip('mu_v', r, 1), chip('Svv', r, r)),
                                    (mu(v), sigma(v, v))),)
    return Schedule('reset', r, steps, new_dim=r, key=('reset', r))


def blocks(op: MatOp, j: int) -> int:
    """Count the PE blocks of a MatOp: p rows × ⌈q / j⌉ column blocks.

    :param op: the operation
    :param j: PE buffer size
    :return: the block count
    """
    return op.p * math.ceil(op.q / j)


def fuse_columns(g: int, n: int, r: int = R_DIM, s: int = S_DIM) -> IntArray:
    """Return the non-zero columns of H = [I … −I] that fuses feature n into feature g.

    :param g: the kept feature
    :param n: its duplicate
    :param r: robot state size
    :param s: feature state size
    :return: [k_g … k_g+s−1, k_n … k_n+s−1] (read-only)
    """
    return _fuse_cols(r + s * int(g), r + s * int(n), s)


@functools.lru_cache(maxsize=CACHE_SIZE)
def _fuse_cols(kg: int, kn: int, s: int) -> IntArray:
    return freeze(np.concatenate([idx(kg, kg + s), idx(kn, kn + s)]))


def fuse_schedule(m: int, g: int, n: int, j: int, schedule: str = 'paper', r: int = R_DIM,
                  s: int = S_DIM) -> Schedule:
    """Fuse feature n into feature g: an update with h = f_g − f_n = 0 and R = 0.

    ν = 0 − Hμ is computed on the PEs (H = [I −I] over the two features' columns), then
    the update's (11), divider, (12), (5) and (6) run with the sparse H, all counted under
    the key 'fuse'. Feature n is left in place (a Delete removes it).

    :param m: state dimension
    :param g: the kept feature's index
    :param n: the duplicate's index
    :param j: PE buffer size
    :param schedule: 'paper' or 'reuse'
    :param r: robot state size
    :param s: feature state size
    :return: the schedule (meta 'index' g, 'other' n)
    :raises StateError: if an index is out of range or g == n
    """
    nf = (m - r) // s
    for name, i in (('g', g), ('n', n)):
        if not 0 <= i < nf:
            raise StateError(f'feature index {name} must be < {nf}, not {i!r}')
    if g == n:
        raise StateError(f'fused features must differ, not both {g!r}')
    return _fuse_schedule(int(m), int(g), int(n), int(j), str(schedule), int(r), int(s))


@functools.lru_cache(maxsize=CACHE_SIZE)
def _fuse_schedule(m: int, g: int, n: int, j: int, schedule: str, r: int,
                   s: int) -> Schedule:
    nz = fuse_columns(g, n, r, s)
    steps: list[Step] = [matop('fuse', 'nu = 0 - H mu', '11', chip('H', s, nz.size), mu(nz),
                               chip('zero', s, 1), (chip('nu', s, 1),), j)]
    steps, split = _update_steps(m, nz, j, schedule, s, steps, dict.fromkeys(
        ('11', '12', '5', '6'), 'fuse'))
    return Schedule('fuse', m, tuple(steps), split=split, new_dim=m,
                    meta={'index': g, 'other': n}, key=('fuse', m, g, n, j, schedule, r, s))


def local_read_schedule(m: int) -> Schedule:
    """Read the whole local map (μ and Σ of dimension m) out of its store: a Join's first step.

    :param m: local state dimension
    :return: the schedule (its words are charged as reads of the local store)
    """
    return Schedule('read', m, (SmOp('join', 'read local map', 'copy', (
        sigma(frozen_range(0, m), frozen_range(0, m)),), ()),), new_dim=m)


def join_schedule(m: int, n_local: int, j: int, r: int = R_DIM, s: int = S_DIM) -> Schedule:
    """Join a closed local map into the global map in this store (sequential map joining).

    The store holds G = (x_b, g_1, …) of dimension m. The local map L = (x_r, l_1, …, l_L)
    is loaded below it, reordered as (l_1, …, l_L, x_r), independent of G (its registers
    ``SL``). With A = [J_b; J_n1; …] (∂/∂x_b of x_b ⊕ x_r and of each x_b ⊕ l_i) and
    B = diag(J_r, Rot, …, Rot) (∂/∂L), the joined state (x_b ⊕ x_r, g, x_b ⊕ l_1, …) has

    Σ'_NG = A Σ_bG,  Σ'_NN = A Σ_bb Aᵀ + B Σ_L Bᵀ,  Σ'_gg unchanged,

    computed in place with Table 3's operations: Z = A_n Σ_b· (new rows against G), T =
    J_b Σ_bb, Σ_bg = J_b Σ_bg, U = B Σ_L row block by row block, then each new column block
    [U Z][Rotᵀ; J_njᵀ], the base column [U Z][J_rᵀ; J_bᵀ] and Σ_bb = U_br J_rᵀ + T J_bᵀ.
    The means x_b ⊕ x_r and x_b ⊕ l_i come from the soft-core (register ``muN``). O(m·L +
    L²) words and FLOPs; x_r's slot (the last three rows) is dropped.

    :param m: global state dimension before (≥ r)
    :param n_local: landmarks L of the local map
    :param j: PE buffer size
    :param r: robot state size
    :param s: feature state size
    :return: the schedule (new_dim = m + s·L)
    :raises StateError: if m < r or n_local < 0
    """
    if m < r or n_local < 0:
        raise StateError(f'join needs m >= {r} and n_local >= 0, not {m!r}, {n_local!r}')
    return _join_schedule(int(m), int(n_local), int(j), int(r), int(s))


@functools.lru_cache(maxsize=64)
def _join_schedule(m: int, L: int, j: int, r: int, s: int) -> Schedule:
    b, gl, G = _rng(0, r), _rng(r, m), _rng(0, m)
    mt = s * L + r
    tail, Lr, rr = _rng(m, m + mt), _rng(m, m + s * L), _rng(m + s * L, m + mt)
    steps: list[Step] = [SmOp('join', 'load local map', 'copy', (chip('SL', mt, mt),),
                              (sigma(tail, tail),))]
    if L:
        steps.append(matop('join', 'Z = An Sb.', '00', chip('An', s * L, r), sigma(b, G),
                           None, (sigma(Lr, G), sigma(G, Lr).T), j))
    steps.append(matop('join', 'T = Jb Sbb', '00', chip('Jb', r, r), sigma(b, b), None,
                       (chip('T', r, r),), j))
    if m > r:
        steps.append(matop('join', 'Sbg = Jb Sbg', '00', chip('Jb', r, r), sigma(b, gl),
                           None, (sigma(b, gl), sigma(gl, b).T), j))
    for i in range(L):
        li = _rng(m + s * i, m + s * i + s)
        steps.append(matop('join', 'U = Rot SL_l.', '00', chip('Rot', s, s),
                           sigma(li, tail), None, (sigma(li, tail),), j))
    steps.append(matop('join', 'U = Jr SL_r.', '00', chip('Jr', r, r), sigma(rr, tail),
                       None, (sigma(b, tail),), j))
    for i in range(L):
        li = idx(m + s * i, m + s * i + s)
        cols = freeze(np.concatenate([li, idx(0, r)]))
        steps.append(matop('join', 'Snn = [U Z] [Rott; Jnt]', '00', sigma(Lr, cols),
                           Ref('K', _rng(0, s + r), _rng(s * i, s * i + s)), None,
                           (sigma(Lr, freeze(li)),), j))
    if L:
        cols = freeze(np.concatenate([idx(m + s * L, m + mt), idx(0, r)]))
        steps.append(matop('join', 'Snb = [U Z] [Jrt; Jbt]', '00', sigma(Lr, cols),
                           chip('M', 2 * r, r), None, (sigma(Lr, b), sigma(b, Lr).T), j))
    steps.append(matop('join', 'W = U_br Jrt', '00', sigma(b, rr), chip('Jr', r, r).T, None,
                       (chip('W', r, r),), j))
    steps.append(matop('join', 'Sbb = W + T Jbt', '10', chip('T', r, r), chip('Jb', r, r).T,
                       chip('W', r, r), (sigma(b, b),), j))
    new = freeze(np.concatenate([idx(0, r), idx(m, m + s * L)]))
    steps.append(SmOp('join', 'mu_N', 'copy', (chip('muN', r + s * L, 1),), (mu(new),)))
    return Schedule('join', m, tuple(steps), new_dim=m + s * L, meta={'n_local': L},
                    key=('join', m, L, j, r, s))


def join_registers(mu_N: npt.ArrayLike, Jb: npt.ArrayLike, Jr: npt.ArrayLike,
                   Jn: npt.ArrayLike, Rot: npt.ArrayLike, Sigma_L: npt.ArrayLike,
                   dtype: np.dtype[Any]) -> dict[str, npt.NDArray[Any]]:
    """Return the registers a join schedule reads, in the store's precision.

    :param mu_N: the new means: x_b ⊕ x_r (3) then x_b ⊕ l_i (2 each), (3 + 2L,)
    :param Jb: ∂(x_b ⊕ x_r)/∂x_b (3, 3)
    :param Jr: ∂(x_b ⊕ x_r)/∂x_r (3, 3)
    :param Jn: ∂(x_b ⊕ l_i)/∂x_b (L, 2, 3)
    :param Rot: ∂(x_b ⊕ l)/∂l (2, 2)
    :param Sigma_L: the local map's covariance in its own order (x_r, l_1, …) (3 + 2L,)²
    :param dtype: precision
    :return: registers by name
    """
    Jn_ = np.asarray(Jn, dtype=np.float64).reshape(-1, S_DIM, R_DIM)
    L = Jn_.shape[0]
    SL = np.asarray(Sigma_L, dtype=np.float64)
    order = np.r_[R_DIM:R_DIM + S_DIM * L, 0:R_DIM]        # (l_1, …, l_L, x_r)
    Rot_ = np.asarray(Rot, dtype=np.float64)
    Jb_, Jr_ = np.asarray(Jb, dtype=np.float64), np.asarray(Jr, dtype=np.float64)
    K = np.zeros((S_DIM + R_DIM, S_DIM * L))
    for i in range(L):
        K[:S_DIM, S_DIM * i:S_DIM * i + S_DIM] = Rot_.T
        K[S_DIM:, S_DIM * i:S_DIM * i + S_DIM] = Jn_[i].T
    regs = {'SL': SL[np.ix_(order, order)], 'An': Jn_.reshape(S_DIM * L, R_DIM), 'Jb': Jb_,
            'Jr': Jr_, 'Rot': Rot_, 'K': K, 'M': np.vstack([Jr_.T, Jb_.T]),
            'muN': np.asarray(mu_N, dtype=np.float64).reshape(-1, 1)}
    return {k: v.astype(dtype) for k, v in regs.items()}


def branch_schedule(m: int) -> Schedule:
    """Copy one hypothesis' store into another's (multi-hypothesis ``Branch``): a block copy.

    Step 0 streams the source's μ and Σ (m × m) out of its banks, step 1 writes them into
    the destination's banks at the same addresses (the stores share the placement), so the
    copy costs the read and the write of the whole active state through the banks; the
    landmark ids are the state machine's registers.

    :param m: state dimension of the source
    :return: the schedule (shared; its first step is charged to the source store, its second
        to the destination store)
    """
    return _branch_schedule(int(m))


@functools.lru_cache(maxsize=CACHE_SIZE)
def _branch_schedule(m: int) -> Schedule:
    a = _rng(0, m)
    steps: tuple[Step, ...] = (
        SmOp('branch', 'read source store', 'copy', (sigma(a, a), mu(a)), ()),
        SmOp('branch', 'write destination store', 'copy', (), (sigma(a, a), mu(a))))
    return Schedule('branch', m, steps, new_dim=m, key=('branch', m))


def drop_schedule(r: int = R_DIM) -> Schedule:
    """Free a hypothesis slot (multi-hypothesis ``Drop``): no word moves, no cycle.

    :param r: robot state size
    :return: the schedule (shared, no steps)
    """
    return _drop_schedule(int(r))


@functools.lru_cache(maxsize=8)
def _drop_schedule(r: int) -> Schedule:
    return Schedule('drop', r, (), new_dim=r, key=('drop', r))
