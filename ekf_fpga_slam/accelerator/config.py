"""Configuration of the emulated accelerator and the constants of its timing model.

The defaults are the paper's platform (Bonato et al., Sections 4 and 5): 4 PEs with an
on-chip buffer of 8 words, 4 external SRAM banks, a 70 MHz system clock, single precision,
MULT and ADD latency 3 and a minimal PE latency of 4 (Table 4), ≈3 % of the cycles
lost to the state machine's loop control (Section 5.1), the 12,608 bits of on-chip memory
the design uses (Table 5) and a power model calibrated to the 1.3 W of Section 5.1.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ekf_fpga_slam.errors import ConfigError
from ekf_fpga_slam.models import R_DIM as R_DIM  # re-exported: the state layout
from ekf_fpga_slam.models import S_DIM as S_DIM
from ekf_fpga_slam.parameters import LOCAL_CAPACITY_MARGIN, P

PRECISIONS = P.precision.choices
ACCUMULATORS = P.accumulator.choices
REGISTERS = P.registers.choices
SCHEDULES = P.schedule.choices
MAPPINGS = P.mapping.choices
#: backends the Accelerator knows; 'host' is registered by ekf_fpga_slam.accelerator.host
BACKENDS = ('emulate', 'reference', 'host')


def _check_int(name: str, value: object, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ConfigError(f'{name} must be an integer >= {minimum}, not {value!r}')
    if int(value) < minimum:
        raise ConfigError(f'{name} must be an integer >= {minimum}, not {value!r}')


def _check_pos(name: str, value: object) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float | np.floating | np.integer):
        raise ConfigError(f'{name} must be a finite number > 0, not {value!r}')
    if not (math.isfinite(float(value)) and float(value) > 0.0):
        raise ConfigError(f'{name} must be a finite number > 0, not {value!r}')


@dataclass(frozen=True)
class TimingParams:
    """Latencies and overheads of the cycle model.

    :ivar mult_latency: MULT pipeline depth [cycles] (Table 4: 3)
    :ivar add_latency: ADD/SUB pipeline depth [cycles] (Table 4: 3)
    :ivar pe_min_latency: minimal latency of the whole PE [cycles] (Table 4: 4)
    :ivar div_latency: latency of the state machine's divider [cycles] (not in the paper;
        taken equal to the ADD unit's)
    :ivar loop_idle: fraction of streaming cycles in which the state machine sends no data
        because of its loop control (Section 5.1: "approximately 3 %")
    :ivar words_per_cycle: words each external bank moves per system clock cycle (1: the
        banks run at the 70 MHz system clock; the paper's 400 MB/s SRAM would be 100/70)
    """

    mult_latency: int = 3
    add_latency: int = 3
    pe_min_latency: int = 4
    div_latency: int = 3
    loop_idle: float = 0.03
    words_per_cycle: float = 1.0

    def __post_init__(self) -> None:
        """Validate every field."""
        for name in ('mult_latency', 'add_latency', 'pe_min_latency', 'div_latency'):
            _check_int(name, getattr(self, name), 1)
        _check_pos('words_per_cycle', self.words_per_cycle)
        if not (isinstance(self.loop_idle, int | float) and 0.0 <= self.loop_idle < 1.0):
            raise ConfigError(f'loop_idle must be in [0, 1), not {self.loop_idle!r}')

    @property
    def flush_cycles(self) -> int:
        """Cycles to drain the PE pipelines (FIFO flush) at a change of matrix operation."""
        return max(self.pe_min_latency, self.mult_latency + self.add_latency)


#: on-chip memory bits of the paper's design (Table 5: 9216 in the 4 PEs + 3392 in SM + EMC)
PAPER_ONCHIP_BITS = 12608


@dataclass(frozen=True)
class PowerParams:
    """The accelerator's power model: P = static + e_FLOP · FLOP/s + e_byte · external B/s.

    The paper gives one figure, 1.3 W for the whole design at 70 MHz with 4 PEs (Section 5.1,
    PowerPlay with probabilistic signal activities), so only one field can be calibrated on
    it; the two energies are physical estimates and ``static_w`` is the rest (see
    :func:`ekf_fpga_slam.accelerator.power.calibrate_static`).

    :ivar static_w: power drawn whether or not the PEs work [W]: calibrated so that the model
        gives 1.3 W at the paper's operating point (70 MHz, 4 PEs, 1800 features, busy),
        0.823 W with the two energies below
    :ivar flop_j: energy of one useful float32 FLOP on the FPGA [J]: Horowitz (ISSCC 2014,
        45 nm): add 0.9 pJ, multiply 3.7 pJ, i.e. 2.3 pJ per FLOP of a multiply-add pair;
        × 3.6 to 90 nm at 1.2 V (C·V²: 2 × (1.2 / 0.9)²); × 14 for an FPGA against an ASIC
        (Kuon and Rose, 2007, dynamic power): 116 pJ
    :ivar byte_j: energy of one byte moved to or from the external SRAM banks [J]: the FPGA's
        data pins switching a 10 pF board load at 3.3 V, half of them toggling per
        transfer: 8 × 0.5 × 10 pF × (3.3 V)² = 436 pJ (address and control pins not counted;
        load and voltage are assumptions, the RC250's are not published in the paper)
    """

    static_w: float = 0.823
    flop_j: float = 116e-12
    byte_j: float = 436e-12

    def __post_init__(self) -> None:
        """Validate every field."""
        for name in ('static_w', 'flop_j', 'byte_j'):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float) \
                    or not (math.isfinite(float(value)) and float(value) >= 0.0):
                raise ConfigError(f'{name} must be a finite number >= 0, not {value!r}')


@dataclass(frozen=True)
class AcceleratorConfig:
    """What the emulated accelerator is built from.

    :ivar pes: number of processing elements
    :ivar buffer: words of each PE's on-chip buffer (j, the block width)
    :ivar banks: number of external memory banks
    :ivar clock_mhz: system clock [MHz]
    :ivar precision: 'float32' (the paper's) or 'float64': the word type of the banks
    :ivar accumulator: 'word' (every PE product and sum rounded to ``precision``, the
        paper's) or 'float64' (PE products and sums in float64, a result rounded to
        ``precision`` when it is written to a bank); emulate backend
    :ivar registers: 'word' or 'float64': the precision of μ, of Σ_vv and of the on-chip
        registers (a double-precision register file beside the banks); emulate backend
    :ivar backend: functional backend: 'emulate' (PE-exact), 'reference' (float64 textbook
        products on the same store) or 'host' (BLAS, ekf_fpga_slam.accelerator.host)
    :ivar capacity: maximum number of landmarks the store holds
    :ivar schedule: 'paper' (Table 2's schedule) or 'reuse' (reuse HΣ̄ of (11) in (12))
    :ivar rate_hz: the EKF iteration rate the real-time margin is measured against
    :ivar bank_words: capacity of each bank in words; 0 = exactly what ``capacity`` needs
    :ivar timing: latencies and overheads of the cycle model
    :ivar power: the power model
    :ivar onchip_bits: on-chip memory for the state machine's registers and the PE buffers
        [bits] (the paper's Table 5: 12,608 in use)
    :ivar mapping: 'global' (one map, the paper's) or 'local' (per-frame operations on a
        local map of at most ``local_capacity`` landmarks, joined into a global map of
        ``capacity`` landmarks by the Join operation)
    :ivar local_capacity: the most landmarks of the local map (``mapping: local``)
    """

    pes: int = P.pes.default
    buffer: int = P.buffer.default
    banks: int = P.banks.default
    clock_mhz: float = P.clock_mhz.default
    precision: str = P.precision.default
    accumulator: str = P.accumulator.default
    registers: str = P.registers.default
    backend: str = P.backend.default
    capacity: int = P.capacity.default
    schedule: str = P.schedule.default
    rate_hz: float = P.rate_hz.default
    bank_words: int = 0
    timing: TimingParams = TimingParams()
    power: PowerParams = PowerParams()
    onchip_bits: int = PAPER_ONCHIP_BITS
    mapping: str = P.mapping.default
    local_capacity: int = P.local_map_landmarks.default + LOCAL_CAPACITY_MARGIN

    def __post_init__(self) -> None:
        """Validate every field; a ConfigError names the field."""
        _check_int('pes', self.pes, 1)
        _check_int('buffer', self.buffer, 1)
        _check_int('banks', self.banks, 1)
        _check_int('capacity', self.capacity, 0)
        _check_int('bank_words', self.bank_words, 0)
        _check_pos('clock_mhz', self.clock_mhz)
        _check_pos('rate_hz', self.rate_hz)
        if self.precision not in PRECISIONS:
            raise ConfigError(f'precision must be one of {PRECISIONS}, not {self.precision!r}')
        if self.accumulator not in ACCUMULATORS:
            raise ConfigError(f'accumulator must be one of {ACCUMULATORS}, '
                              f'not {self.accumulator!r}')
        if self.registers not in REGISTERS:
            raise ConfigError(f'registers must be one of {REGISTERS}, not {self.registers!r}')
        if self.schedule not in SCHEDULES:
            raise ConfigError(f'schedule must be one of {SCHEDULES}, not {self.schedule!r}')
        if self.backend not in BACKENDS:
            raise ConfigError(f'backend must be one of {BACKENDS}, not {self.backend!r}')
        if self.backend == 'reference' and self.precision != 'float64':
            raise ConfigError(f"backend 'reference' needs precision 'float64', "
                              f'not {self.precision!r}')
        if not isinstance(self.timing, TimingParams):
            raise ConfigError(f'timing must be a TimingParams, not {self.timing!r}')
        if not isinstance(self.power, PowerParams):
            raise ConfigError(f'power must be a PowerParams, not {self.power!r}')
        _check_int('onchip_bits', self.onchip_bits, 1)
        _check_int('local_capacity', self.local_capacity, 1)
        if self.mapping not in MAPPINGS:
            raise ConfigError(f'mapping must be one of {MAPPINGS}, not {self.mapping!r}')

    @property
    def dtype(self) -> np.dtype[Any]:
        """The numpy dtype of the configured precision."""
        return np.dtype(self.precision)

    @property
    def accumulator_dtype(self) -> np.dtype[Any]:
        """The numpy dtype of the PEs' products and sums (the word's off ``emulate``)."""
        wide = self.backend == 'emulate' and self.accumulator != 'word'
        return np.dtype(self.accumulator if wide else self.precision)

    @property
    def register_dtype(self) -> np.dtype[Any]:
        """The numpy dtype of μ, Σ_vv and the on-chip registers (the word's off ``emulate``)."""
        wide = self.backend == 'emulate' and self.registers != 'word'
        return np.dtype(self.registers if wide else self.precision)

    @property
    def mu_width(self) -> int:
        """Bank words one element of μ takes: 2 when μ is float64 in float32 banks."""
        return max(1, self.register_dtype.itemsize // self.dtype.itemsize)

    @property
    def word_bytes(self) -> int:
        """Bytes of one word in the external memories."""
        return int(self.dtype.itemsize)

    @property
    def clock_hz(self) -> float:
        """The system clock [Hz]."""
        return float(self.clock_mhz) * 1e6

    @property
    def cap_dim(self) -> int:
        """State dimension at full capacity, 3 + 2·capacity."""
        return R_DIM + S_DIM * int(self.capacity)
