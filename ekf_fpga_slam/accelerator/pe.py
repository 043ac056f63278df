"""Processing elements, literally: one block at a time, one element at a time.

A :class:`ProcessingElement` holds an on-chip buffer of j words (the accumulators of one
block's 1 × j slice of R) and separate MULT and ADD/SUB units, each rounding its result to
the accumulator's precision (the word's, or float64 with ``accumulator: float64``; no fused
multiply-add). It executes the three operations of
Table 3 on a block of 1 × M of A, M × j of B and 1 × j of C; columns of a block narrower
than j are filled with dummy data and their results rejected.

Its issue cycles are counted here by a scoreboard, independently of the timing model's
closed form: the PE issues one MULT per cycle, in order, for each (row k, column) of the
block, dummy columns included; the product's ADD starts L_mult cycles later and needs the
accumulator's previous value, which the ADD unit delivers L_add cycles after its own start
(a value loaded from C, or a row-0 product of code 00, is there when the product is). An
issue that would read an accumulator too early stalls the stream.

:func:`execute` runs a whole :class:`~ekf_fpga_slam.accelerator.schedule.Schedule` this way:
blocks dealt round-robin to P PEs, every word read from and written to the
:class:`~ekf_fpga_slam.accelerator.store.BankedStore` one at a time (so the store counts
each access on its own). It is slow (pure Python) and exists to check the vectorised
`emulate` backend bit for bit, and the timing model's bytes and PE cycles, on small cases.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np

from ekf_fpga_slam.accelerator.backend import invert, wrap_word
from ekf_fpga_slam.accelerator.config import R_DIM, S_DIM, AcceleratorConfig
from ekf_fpga_slam.accelerator.schedule import (
    MatOp,
    Schedule,
    SmOp,
    augment_schedule,
    delete_schedule,
    predict_schedule,
    read_schedule,
    reset_schedule,
    update_schedule,
)
from ekf_fpga_slam.accelerator.store import BankedStore, FloatArray, Ref
from ekf_fpga_slam.errors import StateError
from ekf_fpga_slam.protocol import Augment, Delete, Operation, Predict, Read, Reset, Update

Word = Any  # a numpy scalar of the configured precision


class ProcessingElement:
    """One PE: a j-word buffer, a MULT unit and an ADD/SUB unit.

    :param buffer: j, words of the on-chip buffer
    :param dtype: the precision every unit rounds to
    :param add_latency: ADD pipeline depth (stalls when j is smaller)
    :param mult_latency: MULT pipeline depth
    """

    def __init__(self, buffer: int, dtype: np.dtype[Any], add_latency: int = 3,
                 mult_latency: int = 3) -> None:
        """Create an idle PE."""
        self.j = int(buffer)
        self.dtype = np.dtype(dtype)
        self.add_latency = int(add_latency)
        self.mult_latency = int(mult_latency)
        self.buffer: list[Word] = [self.dtype.type(0)] * self.j
        self.blocks = 0
        self.slots = 0
        self.mults = 0
        self.adds = 0

    def mult(self, a: Word, b: Word) -> Word:
        """Multiply on the MULT unit: one rounded product.

        :param a: operand
        :param b: operand
        :return: a·b in the PE's precision
        """
        return self.dtype.type(self.dtype.type(a) * self.dtype.type(b))

    def add(self, a: Word, b: Word, subtract: bool = False) -> Word:
        """Add or subtract on the ADD/SUB unit: one rounded result.

        :param a: operand
        :param b: operand
        :param subtract: compute a − b
        :return: a ± b in the PE's precision
        """
        x, y = self.dtype.type(a), self.dtype.type(b)
        return self.dtype.type(x - y if subtract else x + y)

    def run(self, code: str, a_row: list[Word], b_block: list[list[Word]],
            c: list[Word] | None) -> list[Word]:
        """Execute one block: R = AB (00), C + AB (10) or C − AB (11).

        :param code: Table 3 operation code
        :param a_row: the 1 × M row of A (each element reused j times)
        :param b_block: M rows of the block's w ≤ j columns of B
        :param c: the block's w elements of C (codes 10 and 11)
        :return: the w results (dummy columns rejected)
        :raises StateError: on an unknown code or a block wider than j
        """
        if code not in ('00', '10', '11') or (code == '00') != (c is None):
            raise StateError(f'code must be 00 without C or 10/11 with C, not {code!r}')
        M = len(a_row)
        w = len(b_block[0]) if M else 0
        if w > self.j:
            raise StateError(f'a block must be at most {self.j} columns wide, not {w}')
        zero = self.dtype.type(0)
        dummy = [zero] * (self.j - w)
        if c is not None:
            self.buffer = [self.dtype.type(x) for x in c] + dummy
        lm, la = self.mult_latency, self.add_latency
        ready = [0] * self.j            # cycle (from the block's start) each accumulator holds
        t = 0                           # its current value; t: next MULT issue cycle
        for k in range(M):
            a = a_row[k]
            row = list(b_block[k]) + dummy
            for col in range(self.j):
                t = max(t, ready[col] - lm)              # stall until the ADD can read it
                p = self.mult(a, row[col])
                self.mults += 1
                if code == '00' and k == 0:
                    self.buffer[col] = p
                    ready[col] = t + lm
                else:
                    self.buffer[col] = self.add(self.buffer[col], p, subtract=code == '11')
                    self.adds += 1
                    ready[col] = t + lm + la
                t += 1
        self.blocks += 1
        self.slots += t
        return self.buffer[:w]


def _phys(ref: Ref, i: int, k: int) -> tuple[int, int]:
    if ref.pairs:
        return int(ref.rows[i]), int(ref.cols[i])
    if ref.t:
        return int(ref.rows[k]), int(ref.cols[i])
    return int(ref.rows[i]), int(ref.cols[k])


class _Exec:
    def __init__(self, store: BankedStore, chip: dict[str, FloatArray]) -> None:
        self.store = store
        self.chip = chip

    def _robot(self, ref: Ref, r: int, c: int) -> bool:
        """Whether (r, c) of ref is held in the register file: Σ_vv or a robot row of W."""
        return self.store.vv is not None and r < R_DIM and (
            (ref.space == 'sigma' and c < R_DIM) or ref.space == 'w')

    def get(self, ref: Ref, i: int, k: int, *, count: bool = True) -> Word:
        r, c = _phys(ref, i, k)
        if ref.external:
            if count:
                self.store.count_word(ref.space, r, c)
            if self._robot(ref, r, c):
                return self.store.register(ref.space)[r, c]
            return self.store._array(ref.space)[r, c]
        return self.chip[ref.space][r, c]

    def put(self, ref: Ref, i: int, k: int, value: Word) -> None:
        r, c = _phys(ref, i, k)
        if ref.external:
            self.store.count_word(ref.space, r, c, write=True)
            if self._robot(ref, r, c):           # the register, and its rounded word
                vv = np.array(self.store.register(ref.space), copy=True)
                vv[r, c] = self.store.reg_dtype.type(value)
                self.store.set_register(ref.space, vv)
                return
            self.store._array(ref.space)[r, c] = value
            return
        arr = self.chip.get(ref.space)
        if arr is None or arr.shape[0] <= r or arr.shape[1] <= c:
            shape = (max(r + 1, 0 if arr is None else arr.shape[0]),
                     max(c + 1, 0 if arr is None else arr.shape[1]))
            grown = np.zeros(shape, dtype=self.store.reg_dtype)
            if arr is not None:
                grown[:arr.shape[0], :arr.shape[1]] = arr
            self.chip[ref.space] = arr = grown
        arr[r, c] = value


def execute(schedule: Schedule, store: BankedStore, chip: dict[str, FloatArray],
            config: AcceleratorConfig) -> list[int]:
    """Execute a schedule element by element on P ProcessingElement objects.

    :param schedule: the steps
    :param store: the store (read and written word by word, every word counted)
    :param chip: on-chip registers by name (inputs; results are added)
    :param config: PEs, buffer, latencies, precision, accumulator
    :return: for each step, the busiest PE's issue cycles (0 for state-machine steps)

    Every PE unit rounds to ``config.accumulator_dtype``; a result is rounded to where it
    is written: a bank word to the store's precision, μ, Σ_vv and on-chip registers to the
    registers' (``store.reg_dtype``).
    """
    ex = _Exec(store, chip)
    j, P = config.buffer, config.pes
    acc, reg = config.accumulator_dtype, store.reg_dtype
    busy: list[int] = []
    for op in schedule.steps:
        if isinstance(op, MatOp):
            pes = [ProcessingElement(j, acc, config.timing.add_latency,
                                     config.timing.mult_latency) for _ in range(P)]
            p, M, q = op.p, op.inner, op.q
            nb = math.ceil(q / j)
            out = np.zeros((p, q), dtype=acc)
            for b in range(p * nb):
                i, cb = divmod(b, nb)
                cols = range(cb * j, min(q, cb * j + j))
                a_row = [ex.get(op.a, i, k, count=op.a_per_block or cb == 0)
                         for k in range(M)]
                b_block = [[ex.get(op.b, k, c, count=i == 0) for c in cols]
                           for k in range(M)]
                c_vals = None if op.c is None else [ex.get(op.c, i, c) for c in cols]
                res = pes[b % P].run(op.code, a_row, b_block, c_vals)
                for c, v in zip(cols, res, strict=True):
                    out[i, c] = v
            for ref in op.outs:                      # results leave after the operation
                for i in range(p):
                    for c in range(q):
                        ex.put(ref, i, c, out[i, c])
            busy.append(max(pe.slots for pe in pes))
            continue
        assert isinstance(op, SmOp)
        busy.append(0)
        if op.kind == 'copy':
            vals = [[[ex.get(ref, i, k) for k in range(ref.shape[1])]
                     for i in range(ref.shape[0])] for ref in op.src]
            for ref, v in zip(op.dst, vals, strict=False):
                for i in range(ref.shape[0]):
                    for k in range(ref.shape[1]):
                        ex.put(ref, i, k, v[i][k])
        elif op.kind == 'inv':
            src = op.src[0]
            S = np.array([[ex.get(src, i, k) for k in range(S_DIM)] for i in range(S_DIM)],
                         dtype=reg)
            Sinv = invert(S, reg)
            for i in range(S_DIM):
                for k in range(S_DIM):
                    ex.put(op.dst[0], i, k, Sinv[i, k])
        elif op.kind == 'wrap':
            ex.put(op.dst[0], 0, 0, wrap_word(ex.get(op.src[0], 0, 0), store.mu.dtype))
        elif op.kind == 'addq':                  # the state machine's adder: word precision
            q = store.dtype.type(ex.get(op.src[1], 0, 0))
            for e in range(op.src[0].shape[0]):
                ex.put(op.dst[0], e, 0, ex.get(op.src[0], e, 0) + q)
        else:
            raise StateError(f'state machine step kind must be copy, inv, wrap or addq, '
                             f'not {op.kind!r}')
    store.dim = schedule.new_dim
    return busy


def chip_inputs(op: Operation, dtype: np.dtype[Any]) -> dict[str, FloatArray]:
    """Return the on-chip registers the soft-core loads for an operation.

    :param op: the operation
    :param dtype: precision
    :return: registers by name
    """
    def c(x: FloatArray) -> FloatArray:
        return np.asarray(x, dtype=np.float64).astype(dtype)

    if isinstance(op, Predict):
        return {'mu_v': c(op.mu_v).reshape(R_DIM, 1), 'F': c(op.F), 'Q': c(op.Q),
                'Qf': c(np.array([[op.Qf]]))}
    if isinstance(op, Update):
        return {'H': c(np.hstack([op.Hv, op.Hf])), 'R': c(op.R),
                'nu': c(op.nu).reshape(S_DIM, 1)}
    if isinstance(op, Augment):
        return {'Gv': c(op.Gv), 'Gz': c(op.Gz), 'R': c(op.R),
                'mu_f': c(op.mu_f).reshape(S_DIM, 1)}
    if isinstance(op, Reset):
        return {'mu_v': c(op.mu_v).reshape(R_DIM, 1), 'Svv': c(op.Sigma_vv)}
    return {}


def schedule_for(op: Operation, m: int, config: AcceleratorConfig) -> Schedule:
    """Return the schedule the state machine builds for ``op`` at dimension m.

    :param op: the operation
    :param m: state dimension
    :param config: the configuration (buffer, schedule kind)
    :return: the schedule
    :raises StateError: on an index out of range or an unknown operation
    """
    if isinstance(op, Predict):
        return predict_schedule(m, config.buffer, landmark_noise=op.Qf > 0.0)
    if isinstance(op, Update):
        return update_schedule(m, op.index, config.buffer, config.schedule)
    if isinstance(op, Augment):
        return augment_schedule(m, config.buffer)
    if isinstance(op, Delete):
        return delete_schedule(m, op.index)
    if isinstance(op, Reset):
        return reset_schedule()
    if isinstance(op, Read):
        return read_schedule(m, (), False)
    raise StateError(f'op must be an Operation, not {op!r}')


def apply_literal(store: BankedStore, op: Operation,
                  config: AcceleratorConfig) -> tuple[Schedule, list[int]]:
    """Apply one operation to a store by literal element-by-element execution.

    :param store: the store
    :param op: the operation
    :param config: the configuration
    :return: the schedule executed and each step's busiest-PE cycles
    """
    sched = schedule_for(op, store.dim, config)
    if isinstance(op, Augment):
        store.require(store.dim + S_DIM)
    return sched, execute(sched, store, chip_inputs(op, store.reg_dtype), config)
