"""The timing model: cycles, FLOPs, bytes per bank and FIFO flushes of a `Schedule`.

Computed from the schedule alone (dimensions and index arrays, never the data), apart from
the functional model. The cycle model of one matrix operation (paper, Sections 4.1 and 5.1):

- each PE issues one MULT and one ADD per cycle (2 FLOP/cycle); a block of 1×M of A and
  M×j of B occupies its PE for about M·max(j, L_add) cycles (exactly: :func:`block_slots`):
  the j accumulators of the block interleave to hide the ADD latency, and the PE's control
  always streams j columns (a narrower block is filled with dummy data, whose results are
  rejected);
- blocks are dealt round-robin, so the PE array needs ⌈blocks / P⌉ · M · max(j, L_add);
- each bank moves one word per cycle, so the operation also needs max over banks of the
  words it reads and writes there; the operation takes the larger of the two bounds;
- the state machine leaves ≈3 % of those streaming cycles idle for its loop control;
- the FIFOs are flushed at the end of each matrix operation: the pipelines drain
  (max(PE minimal latency, L_mult + L_add) cycles).

State-machine steps (copies, the divider) take their memory words plus their arithmetic,
serially, plus the latency of each unit they use.

The report of a schedule depends on its dimensions, the configuration and, through the bank
placement only, on where a feature's rows and columns fall: for an update of feature i that
is k = r + s·i modulo j·B (rows land in bank (row mod B), columns in ((col // j) mod B)).
:func:`time_schedule` therefore memoises reports by (schedule key with i reduced to that
class, configuration); a schedule without a key is always evaluated.
"""
from __future__ import annotations

import math
import threading
import weakref
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ekf_fpga_slam.accelerator.config import R_DIM, S_DIM, AcceleratorConfig, PowerParams
from ekf_fpga_slam.accelerator.host_kernels import MAX_RANK
from ekf_fpga_slam.accelerator.schedule import (
    EQ_KEYS,
    MatOp,
    Schedule,
    SmOp,
    Step,
    augment_schedule,
    delete_schedule,
    frame_pass_schedule,
    frame_update_schedule,
    fuse_schedule,
    join_schedule,
    local_read_schedule,
    predict_schedule,
    read_schedule,
    reset_schedule,
    update_schedule,
)
from ekf_fpga_slam.accelerator.store import (
    BankMap,
    IntArray,
    Ref,
    bank_map,
    freeze,
    is_frozen,
)
from ekf_fpga_slam.errors import ConfigError


@dataclass(frozen=True)
class BankTraffic:
    """Bytes read from and written to one external bank.

    :ivar bank: bank index
    :ivar read_bytes: bytes read
    :ivar write_bytes: bytes written
    """

    bank: int
    read_bytes: int
    write_bytes: int


@dataclass(frozen=True)
class StepTiming:
    """The timing of one step of a schedule.

    :ivar eq: equation key
    :ivar label: the step's name
    :ivar cycles: total cycles of the step
    :ivar compute_cycles: PE-array bound
    :ivar memory_cycles: busiest bank's bound
    :ivar flops: useful floating-point operations
    """

    eq: str
    label: str
    cycles: int
    compute_cycles: int
    memory_cycles: int
    flops: int


@dataclass(frozen=True)
class OpReport:
    """Cycles, time, FLOPs and traffic of one operation (or a sum of operations).

    :ivar kind: what was timed ('predict', 'update', …, 'iteration')
    :ivar cycles: total cycles
    :ivar time_s: cycles / clock [s]
    :ivar flops: useful FLOPs per equation key (every key of EQ_KEYS present)
    :ivar adds: additions and subtractions
    :ivar muls: multiplications
    :ivar divs: divisions
    :ivar bank_bytes: bytes read and written per bank
    :ivar fifo_flushes: FIFO flushes (one per matrix operation)
    :ivar compute_cycles: sum over steps of the PE-array bound
    :ivar memory_cycles: sum over steps of the busiest bank's bound
    :ivar idle_cycles: loop-control idle cycles
    :ivar flush_cycles: cycles spent draining the pipelines
    :ivar dummy_slots: MULT slots filled with dummy data
    :ivar steps: per-step timing
    """

    kind: str
    cycles: int
    time_s: float
    flops: dict[str, int]
    adds: int
    muls: int
    divs: int
    bank_bytes: tuple[BankTraffic, ...]
    fifo_flushes: int
    compute_cycles: int
    memory_cycles: int
    idle_cycles: int
    flush_cycles: int
    dummy_slots: int
    steps: tuple[StepTiming, ...] = field(default=(), repr=False)

    @property
    def total_flops(self) -> int:
        """All useful FLOPs."""
        return self.adds + self.muls + self.divs

    @property
    def read_bytes(self) -> int:
        """Bytes read over all banks."""
        return sum(b.read_bytes for b in self.bank_bytes)

    @property
    def write_bytes(self) -> int:
        """Bytes written over all banks."""
        return sum(b.write_bytes for b in self.bank_bytes)

    def energy_j(self, power: PowerParams) -> float:
        """Energy of the work: static power over its time, FLOPs and external bytes.

        :param power: the power model
        :return: joules
        """
        return (power.static_w * self.time_s + power.flop_j * self.total_flops
                + power.byte_j * (self.read_bytes + self.write_bytes))

    def to_dict(self) -> dict[str, object]:
        """Return the report as JSON-ready values.

        :return: a dict
        """
        return {
            'kind': self.kind, 'cycles': self.cycles, 'time_s': self.time_s,
            'flops': {**self.flops, 'total': self.total_flops},
            'adds': self.adds, 'muls': self.muls, 'divs': self.divs,
            'bank_bytes': [{'bank': b.bank, 'read': b.read_bytes, 'write': b.write_bytes}
                           for b in self.bank_bytes],
            'fifo_flushes': self.fifo_flushes, 'compute_cycles': self.compute_cycles,
            'memory_cycles': self.memory_cycles, 'idle_cycles': self.idle_cycles,
            'flush_cycles': self.flush_cycles, 'dummy_slots': self.dummy_slots,
        }

    @staticmethod
    def combine(kind: str, reports: list[OpReport], clock_hz: float) -> OpReport:
        """Sum reports (e.g. one prediction and one update make an iteration).

        :param kind: the new report's kind
        :param reports: reports with the same number of banks
        :param clock_hz: clock to convert cycles into time
        :return: the sum
        """
        banks = max((len(r.bank_bytes) for r in reports), default=0)
        rd = [0] * banks
        wr = [0] * banks
        flops = dict.fromkeys(EQ_KEYS, 0)
        for r in reports:
            for b in r.bank_bytes:
                rd[b.bank] += b.read_bytes
                wr[b.bank] += b.write_bytes
            for key, value in r.flops.items():
                flops[key] += value
        cycles = sum(r.cycles for r in reports)
        return OpReport(
            kind, cycles, cycles / clock_hz, flops,
            sum(r.adds for r in reports), sum(r.muls for r in reports),
            sum(r.divs for r in reports),
            tuple(BankTraffic(b, rd[b], wr[b]) for b in range(banks)),
            sum(r.fifo_flushes for r in reports), sum(r.compute_cycles for r in reports),
            sum(r.memory_cycles for r in reports), sum(r.idle_cycles for r in reports),
            sum(r.flush_cycles for r in reports), sum(r.dummy_slots for r in reports),
            tuple(s for r in reports for s in r.steps))


def block_slots(inner: int, code: str, j: int, add_latency: int) -> int:
    """Cycles one PE is busy with one block (1×M of A, M×j of B).

    A row k of the block waits for row k − 1's sums (L_add after their ADD started) when it
    accumulates onto them: rows 1 … M−1 for codes 10 and 11 (row 0 adds onto C), rows
    2 … M−1 for code 00 (row 0's products are written, row 1 adds onto them when they
    arrive). Such a row takes max(j, L_add) issue cycles, the others j.

    :param inner: inner dimension M
    :param code: Table 3 code
    :param j: PE buffer size
    :param add_latency: ADD pipeline depth
    :return: issue cycles, stalls included when j < L_add
    """
    waiting = max(inner - (2 if code == '00' else 1), 0)
    return (inner - waiting) * j + waiting * max(j, add_latency)


def matop_words(op: MatOp, bank_map: BankMap) -> tuple[IntArray, IntArray]:
    """Words the operation reads and writes in each bank.

    A's row is fetched once per block when ``a_per_block`` (otherwise once); B, C are read
    once (B is held in the PEs' on-chip memories across the blocks of a row); every
    destination is written once.

    :param op: the operation
    :param bank_map: the placement
    :return: (reads, writes) per bank
    """
    nb = math.ceil(op.q / bank_map.block)
    reads = bank_map.ref_words(op.a) * (nb if op.a_per_block else 1)
    reads = reads + bank_map.ref_words(op.b)
    if op.c is not None:
        reads = reads + bank_map.ref_words(op.c)
    writes = np.zeros(bank_map.banks, dtype=np.int64)
    for o in op.outs:
        writes = writes + bank_map.ref_words(o)
    return reads, writes


def smop_words(op: SmOp, bank_map: BankMap) -> tuple[IntArray, IntArray]:
    """Words a state-machine step reads and writes in each bank.

    :param op: the step
    :param bank_map: the placement
    :return: (reads, writes) per bank
    """
    reads = np.zeros(bank_map.banks, dtype=np.int64)
    writes = np.zeros(bank_map.banks, dtype=np.int64)
    for ref in op.src:
        reads = reads + bank_map.ref_words(ref)
    for ref in op.dst:
        writes = writes + bank_map.ref_words(ref)
    return reads, writes


#: memoised reports (bounded; oldest entries leave first)
REPORT_CACHE_SIZE = 4096
_REPORTS: dict[tuple[Any, ...], OpReport] = {}
_REPORTS_LOCK = threading.Lock()


def timing_key(key: tuple[Any, ...], config: AcceleratorConfig) -> tuple[Any, ...]:
    """Reduce a schedule key to what its report depends on (the memo's key).

    An update's feature index i (in a frame too) only matters through k = r + s·i modulo
    j·B, the period of the bank placement of its rows (k mod B) and columns ((k // j) mod B).

    :param key: :attr:`Schedule.key`
    :param config: the configuration (j = buffer, B = banks)
    :return: the reduced key
    """
    if key[0] == 'update':
        _, m, i, j, sched, r, s = key
        return ('update', m, (r + s * i) % (config.buffer * config.banks), j, sched, r, s)
    if key[0] == 'frame_update':
        _, m, i, j, sched, u, r, s = key
        return ('frame_update', m, (r + s * i) % (config.buffer * config.banks), j, sched, u,
                r, s)
    return key


@dataclass(frozen=True, eq=False)
class StepWords:
    """Words one step reads and writes per bank, and the external operands it touches.

    :ivar reads: words read per bank (B,), read-only when ``frozen``
    :ivar writes: words written per bank (B,), read-only when ``frozen``
    :ivar refs: the step's external operands (what a store must bounds-check)
    :ivar frozen: every operand is frozen, so this value is memoised and shared
    """

    reads: IntArray
    writes: IntArray
    refs: tuple[Ref, ...]
    frozen: bool


_STEP_MEMO: weakref.WeakKeyDictionary[Step, dict[tuple[int, int, int], StepWords]] = \
    weakref.WeakKeyDictionary()


def step_refs(op: Step) -> tuple[Ref, ...]:
    """Return the external operands of a step (sources and destinations).

    :param op: the step
    :return: the references that live in the external memories
    """
    refs: tuple[Ref | None, ...]
    if isinstance(op, MatOp):
        refs = (op.a, op.b, op.c, *op.outs)
    else:
        refs = (*op.src, *op.dst)
    return tuple(r for r in refs if r is not None and r.external)


def step_words(op: Step, bmap: BankMap) -> StepWords:
    """Words a step reads and writes per bank: :func:`matop_words` or :func:`smop_words`.

    Memoised per step and geometry (banks, block) when every operand is frozen.

    :param op: the step
    :param bmap: the placement
    :return: the traffic
    """
    geo = (bmap.banks, bmap.block, bmap.mu_width)
    memo = _STEP_MEMO.get(op)
    if memo is not None:
        got = memo.get(geo)
        if got is not None:
            return got
    r, w = matop_words(op, bmap) if isinstance(op, MatOp) else smop_words(op, bmap)
    refs = step_refs(op)
    frozen = all(is_frozen(x) for x in refs)
    out = StepWords(freeze(r) if frozen else r, freeze(w) if frozen else w, refs, frozen)
    if frozen:
        if memo is None:
            memo = _STEP_MEMO.setdefault(op, {})
        memo[geo] = out
    return out


def time_schedule(schedule: Schedule, config: AcceleratorConfig, *,
                  memo: bool = True) -> OpReport:
    """Evaluate the timing model on one schedule (memoised by its key, see the module).

    :param schedule: the steps
    :param config: PEs, buffer, banks, clock, precision and latencies
    :param memo: use and fill the memo (False: always evaluate the model)
    :return: the report (a shared value when memoised: do not modify its ``flops``)
    """
    if not memo or schedule.key is None:
        return _time_schedule(schedule, config)
    key = (timing_key(schedule.key, config), config)
    rep = _REPORTS.get(key)
    if rep is not None and len(rep.steps) != len(schedule.steps):
        return _time_schedule(schedule, config)   # steps replaced under a copied key
    if rep is None:
        rep = _time_schedule(schedule, config)
        with _REPORTS_LOCK:
            while len(_REPORTS) >= REPORT_CACHE_SIZE:
                del _REPORTS[next(iter(_REPORTS))]
            _REPORTS[key] = rep
    return rep


def _time_schedule(schedule: Schedule, config: AcceleratorConfig) -> OpReport:
    tp = config.timing
    j, P = config.buffer, config.pes
    bmap = bank_map(int(config.banks), int(j), config.mu_width)
    flops = dict.fromkeys(EQ_KEYS, 0)
    reads = np.zeros(config.banks, dtype=np.int64)
    writes = np.zeros(config.banks, dtype=np.int64)
    tot = {'cycles': 0, 'adds': 0, 'muls': 0, 'divs': 0, 'flushes': 0, 'compute': 0,
           'memory': 0, 'idle': 0, 'flush': 0, 'dummy': 0}
    steps: list[StepTiming] = []
    for op in schedule.steps:
        sw = step_words(op, bmap)
        r, w = sw.reads, sw.writes
        if isinstance(op, MatOp):
            nblk = op.p * math.ceil(op.q / j)
            compute = math.ceil(nblk / P) * block_slots(op.inner, op.code, j, tp.add_latency)
            memory = math.ceil(int((r + w).max()) / tp.words_per_cycle)
            stream = max(compute, memory)
            idle = math.ceil(stream * tp.loop_idle)
            cycles = stream + idle + tp.flush_cycles
            muls = op.p * op.q * op.inner
            adds = op.p * op.q * (op.inner - 1 if op.code == '00' else op.inner)
            divs = 0
            tot['flushes'] += 1
            tot['idle'] += idle
            tot['flush'] += tp.flush_cycles
            tot['dummy'] += nblk * op.inner * j - op.p * op.q * op.inner
        else:
            memory = math.ceil(int((r + w).max()) / tp.words_per_cycle)
            adds, muls, divs = op.adds, op.muls, op.divs
            latency = ((tp.mult_latency if muls else 0) + (tp.add_latency if adds else 0)
                       + (tp.div_latency if divs else 0))
            compute = adds + muls + divs + latency
            cycles = memory + compute
        reads += r
        writes += w
        flops[op.eq] += adds + muls + divs
        tot['cycles'] += cycles
        tot['adds'] += adds
        tot['muls'] += muls
        tot['divs'] += divs
        tot['compute'] += compute
        tot['memory'] += memory
        steps.append(StepTiming(op.eq, op.label, cycles, compute, memory, adds + muls + divs))
    wb = config.word_bytes
    bank_bytes = tuple(BankTraffic(b, int(reads[b]) * wb, int(writes[b]) * wb)
                       for b in range(config.banks))
    return OpReport(schedule.kind, tot['cycles'], tot['cycles'] / config.clock_hz, flops,
                    tot['adds'], tot['muls'], tot['divs'], bank_bytes, tot['flushes'],
                    tot['compute'], tot['memory'], tot['idle'], tot['flush'], tot['dummy'],
                    tuple(steps))


#: memoised sums of (operation, read-back) reports, by the identity of the two
_SUMS: dict[tuple[int, int, float], tuple[OpReport, OpReport, OpReport]] = {}


def with_readback(report: OpReport, readback: OpReport, clock_hz: float) -> OpReport:
    """Add the reply's read-back (a read schedule's report) to an operation's report.

    Both are usually memoised reports of :func:`time_schedule` (shared values that nothing
    modifies), so their sum is memoised too, by the identity of the two (the entry holds
    them, so an identity is never reused while it is in the memo).

    :param report: the operation's report
    :param readback: the report of the read schedule that fills its reply
    :param clock_hz: clock to convert cycles into time
    :return: the sum, with the operation's kind (a shared value: do not modify its ``flops``)
    """
    key = (id(report), id(readback), clock_hz)
    hit = _SUMS.get(key)
    if hit is not None and hit[0] is report and hit[1] is readback:
        return hit[2]
    out = OpReport.combine(report.kind, [report, readback], clock_hz)
    with _REPORTS_LOCK:
        while len(_SUMS) >= REPORT_CACHE_SIZE:
            del _SUMS[next(iter(_SUMS))]
        _SUMS[key] = (report, readback, out)
    return out


def iteration_report(n: int, config: AcceleratorConfig, s: int = S_DIM,
                     r: int = R_DIM) -> OpReport:
    """One EKF iteration (a prediction and an update of the last feature) at n features.

    Each operation's reply reads μ_v and Σ_vv back (the read schedule every reply runs);
    those words are in the cycles as well as in the bytes. Timing model only: nothing of
    size n² is allocated.

    :param n: number of features
    :param config: the accelerator configuration
    :param s: feature state size
    :param r: robot state size
    :return: the combined report (kind 'iteration'); with n = 0 only the prediction
    :raises ConfigError: if n < 0
    """
    if n < 0:
        raise ConfigError(f'features must be >= 0, not {n!r}')
    m = r + s * n
    readback = time_schedule(read_schedule(m, (), False, r, s), config)
    reports = [time_schedule(predict_schedule(m, config.buffer, r), config), readback]
    if n > 0:
        reports.append(time_schedule(
            update_schedule(m, n - 1, config.buffer, config.schedule, r, s), config))
        reports.append(readback)
    return OpReport.combine('iteration', reports, config.clock_hz)


def frame_report(n: int, k: int, config: AcceleratorConfig, fuse: int = 1, s: int = S_DIM,
                 r: int = R_DIM) -> OpReport:
    """One frame: a prediction and k updates (features n−1, n−2, …) at n features.

    With ``fuse`` = 1 every update runs :func:`update_schedule`; with ``fuse`` > 1 up to
    ``fuse`` updates in a row run :func:`frame_update_schedule` and one
    :func:`frame_pass_schedule` applies their landmark-block downdates (when the slots are
    full and at the frame's end), as the emulate backend and the offload server do. Each
    reply reads μ_v and Σ_vv back. Timing model only: nothing of size n² is allocated.

    :param n: number of features (≥ k)
    :param k: updates in the frame (≥ 0)
    :param config: the accelerator configuration
    :param fuse: updates per pass at most (≥ 1)
    :param s: feature state size
    :param r: robot state size
    :return: the combined report (kind 'frame')
    :raises ConfigError: if k < 0, n < k or fuse < 1
    """
    if k < 0 or n < k or fuse < 1:
        raise ConfigError(f'a frame needs 0 <= k <= n and fuse >= 1, not n={n!r}, k={k!r}, '
                          f'fuse={fuse!r}')
    m, j = r + s * n, config.buffer
    readback = time_schedule(read_schedule(m, (), False, r, s), config)
    reports = [time_schedule(predict_schedule(m, j, r), config), readback]
    u = 0
    for e in range(k):
        if fuse == 1:
            sched = update_schedule(m, n - 1 - e, j, config.schedule, r, s)
        else:
            sched = frame_update_schedule(m, n - 1 - e, j, u, config.schedule, r, s)
            u += 1
        reports += [time_schedule(sched, config), readback]
        if u and (u == fuse or e == k - 1):
            reports.append(time_schedule(frame_pass_schedule(m, u, j, r, s), config))
            u = 0
    return OpReport.combine('frame', reports, config.clock_hz)


def join_report(n_global: int, n_local: int, fused: int, config: AcceleratorConfig,
                s: int = S_DIM, r: int = R_DIM) -> OpReport:
    """One Join of a closed local map into the global map (``mapping: local``).

    As :meth:`Accelerator.apply` runs it: the local map read out, the join schedule (its
    robot pose and landmarks moved into the global frame), for each of ``fused`` landmarks
    held by both maps (here the first ones of each, paired in order) its fuse schedule,
    the duplicates deleted, and the local store reset.
    Timing model only: nothing of size n² is allocated.

    :param n_global: landmarks of the global map before the join
    :param n_local: landmarks of the local map
    :param fused: of those, the ones the global map holds too (0 ≤ fused ≤ min of both)
    :param config: the accelerator configuration
    :param s: feature state size
    :param r: robot state size
    :return: the combined report (kind 'join')
    :raises ConfigError: if a count is negative or fused exceeds either map
    """
    if min(n_global, n_local, fused) < 0 or fused > min(n_global, n_local):
        raise ConfigError(f'join needs 0 <= fused <= min(n_global, n_local) and counts >= 0, '
                          f'not n_global={n_global!r}, n_local={n_local!r}, fused={fused!r}')
    m_g = r + s * n_global
    reports = [time_schedule(local_read_schedule(r + s * n_local), config),
               time_schedule(join_schedule(m_g, n_local, config.buffer, r, s), config)]
    m = m_g + s * n_local
    reports += [time_schedule(fuse_schedule(m, i, n_global + i, config.buffer,
                                            config.schedule, r, s), config)
                for i in range(fused)]
    for k, i in enumerate(reversed(range(fused))):      # duplicates deleted last first
        reports.append(time_schedule(delete_schedule(m - s * k, n_global + i, r, s), config))
    reports.append(time_schedule(reset_schedule(r), config))
    return OpReport.combine('join', reports, config.clock_hz)


def register_words(schedule: Schedule) -> dict[str, int]:
    """Words of every on-chip register a schedule uses (its largest extent in the steps).

    :param schedule: the steps
    :return: register name → rows × columns it spans
    """
    extent: dict[str, tuple[int, int]] = {}
    for op in schedule.steps:
        refs = (op.a, op.b, op.c, *op.outs) if isinstance(op, MatOp) else (*op.src, *op.dst)
        for ref in refs:
            if ref is None or ref.external or ref.rows.size == 0 or ref.cols.size == 0:
                continue
            rows, cols = int(ref.rows.max()) + 1, int(ref.cols.max()) + 1
            old = extent.get(ref.space, (0, 0))
            extent[ref.space] = (max(old[0], rows), max(old[1], cols))
    return {name: p * q for name, (p, q) in extent.items()}


def onchip_bits_needed(n: int, config: AcceleratorConfig, s: int = S_DIM,
                       r: int = R_DIM) -> int:
    """On-chip bits the registers of the largest schedule at n features need, PE buffers in.

    The update's Y = HΣ̄ and B = S⁻¹W'ᵀ (s × m words each) dominate; the augmentation's
    L (s × m) is the other O(m) register. Every register of one schedule is counted as
    live at once, plus the P PE buffers of j words. Registers take
    ``config.register_dtype``'s bytes (and with a register file wider than the word, it
    also holds Σ_vv, 9 words, and the robot rows of the gain banks, 3 words per column of
    a frame's gains: 3 · 2 · MAX_RANK), the PE buffers (accumulators)
    ``config.accumulator_dtype``'s.

    :param n: features (≥ 1; the update needs one)
    :param config: the configuration (word size, PEs, buffer)
    :param s: feature state size
    :param r: robot state size
    :return: bits
    :raises ConfigError: if n < 1
    """
    if n < 1:
        raise ConfigError(f'features must be >= 1, not {n!r}')
    m = r + s * n
    j = config.buffer
    words = max(sum(register_words(sc).values()) for sc in (
        predict_schedule(m, j, r, True), update_schedule(m, n - 1, j, config.schedule, r, s),
        augment_schedule(m, j, r, s)))
    reg = config.register_dtype.itemsize
    vv = R_DIM * (R_DIM + 2 * MAX_RANK) if config.register_dtype != config.dtype else 0
    return ((words + vv) * reg + config.pes * j * config.accumulator_dtype.itemsize) * 8


def max_features_onchip(config: AcceleratorConfig, s: int = S_DIM, r: int = R_DIM) -> int:
    """Return the largest n whose registers fit the on-chip memory (``onchip_bits``).

    :param config: the configuration
    :param s: feature state size
    :param r: robot state size
    :return: the largest n (0 if not even one feature fits)
    """
    if onchip_bits_needed(1, config, s, r) > config.onchip_bits:
        return 0
    lo, hi = 1, 2
    while onchip_bits_needed(hi, config, s, r) <= config.onchip_bits:
        lo, hi = hi, hi * 2
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if onchip_bits_needed(mid, config, s, r) <= config.onchip_bits:
            lo = mid
        else:
            hi = mid
    return lo


def max_features_at_rate(config: AcceleratorConfig, rate_hz: float, s: int = S_DIM,
                         r: int = R_DIM, limit: int = 1 << 22) -> int:
    """Find the largest n whose iteration fits in 1 / rate_hz (search over the model).

    :param config: the accelerator configuration
    :param rate_hz: iteration rate [Hz]
    :param s: feature state size
    :param r: robot state size
    :param limit: give up above this many features
    :return: the largest n, or −1 if not even an empty map fits
    """
    budget = 1.0 / rate_hz

    def fits(n: int) -> bool:
        return iteration_report(n, config, s, r).time_s <= budget

    if not fits(0):
        return -1
    lo, hi = 0, 1
    while hi < limit and fits(hi):
        lo, hi = hi, hi * 2
    if hi >= limit and fits(limit):
        return limit
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if fits(mid):
            lo = mid
        else:
            hi = mid
    return lo
