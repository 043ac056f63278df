"""`ekf-fpga-slam paper`: the paper's tables and figures, from the emulator's own counters.

Everything here is read off the timing model's reports of the schedules the accelerator
runs (FLOPs per equation, bytes per bank, cycles); the paper's closed forms are printed
beside them only for comparison. Table 6 and Fig. 5 apply the power model
(:mod:`ekf_fpga_slam.accelerator.power`) to the same reports; the Pentium M and ARM9 columns
are the paper's own figures, and the host backend's row is measured here (CPU time of one
iteration) with an assumed CPU power. Writes ``paper.md`` and PNG figures (matplotlib, Agg).
"""
from __future__ import annotations

import argparse
import math
import os
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ekf_fpga_slam.accelerator.config import R_DIM, AcceleratorConfig, TimingParams
from ekf_fpga_slam.accelerator.power import (
    PAPER_FEATURES,
    PAPER_POWER_W,
    PAPER_RATE_HZ,
    TABLE6,
    Energy,
    iteration_energy,
)
from ekf_fpga_slam.accelerator.schedule import Schedule, update_schedule
from ekf_fpga_slam.accelerator.timing import (
    OpReport,
    iteration_report,
    max_features_at_rate,
    time_schedule,
)

#: Table 2 of the paper, r = 3, s = 2: equation → (n², n, constant) of the total FLOPs
TABLE2: dict[str, tuple[int, int, int]] = {
    '2': (0, 0, 9), '3': (0, 0, 105), '4': (0, 30, 0), '10': (0, 0, 2),
    '11': (0, 36, 98), '12': (0, 36, 91), '5': (0, 8, 12), '6': (16, 60, 54),
    'total': (16, 170, 371),
}
TABLE2_N = (1, 10, 100, 1000, 1800)
EQ17_N = (500, 1000, 1500)
EQ17_J = (1, 8, 16)
#: assumed power of one CPU core of this machine [W], for the host backend's row of Table 6:
#: an AMD EPYC 7003 (Milan, family 25 model 1, as lscpu reports it under KVM; the exact part
#: is not exposed) taken as a 280 W, 64-core package, shared equally by its cores. An
#: assumption, not a measurement
HOST_CORE_W = 280.0 / 64
#: the host backend's search for its largest map at 14 Hz stops here
HOST_LIMIT = 16000


def flops_at(n: int, config: AcceleratorConfig) -> dict[str, int]:
    """FLOPs per Table 2 equation of one iteration at n features, from the counters.

    :param n: features
    :param config: configuration
    :return: equation → FLOPs, plus 'total' (the sum of Table 2's equations)
    """
    rep = iteration_report(n, config)
    out = {k: rep.flops[k] for k in TABLE2 if k != 'total'}
    out['total'] = sum(out.values())
    return out


def fitted_coefficients(config: AcceleratorConfig) -> dict[str, tuple[int, int, int]]:
    """Fit a·n² + b·n + c through the counters at n = 1, 2, 3 for every equation.

    :param config: configuration
    :return: equation → (a, b, c)
    """
    f1, f2, f3 = (flops_at(n, config) for n in (1, 2, 3))
    out: dict[str, tuple[int, int, int]] = {}
    for k in TABLE2:
        a2 = f3[k] - 2 * f2[k] + f1[k]          # = 2a
        a = a2 // 2
        b = f2[k] - f1[k] - 3 * a
        c = f1[k] - a - b
        out[k] = (a, b, c)
    return out


def eq6_bytes(n: int, config: AcceleratorConfig, s: int = 2) -> int:
    """External-memory bytes of equation (6) in one update at n features, from the model.

    :param n: features
    :param config: configuration (buffer j)
    :param s: feature state size
    :return: bytes read and written by the steps of (6)
    """
    m = R_DIM + s * n
    full = update_schedule(m, n - 1, config.buffer, config.schedule, R_DIM, s)
    only6 = Schedule('update', m, tuple(st for st in full.steps if st.eq == '6'))
    rep = time_schedule(only6, config)
    return rep.read_bytes + rep.write_bytes


def eq17_bytes(n: int, j: int, s: int = 2, word: int = 4) -> float:
    """Evaluate the paper's Eq. (17) per iteration: (m²s/j + ms + 2m²)·4 bytes.

    :param n: features
    :param j: PE buffer
    :param s: feature state size
    :param word: bytes per word
    :return: bytes
    """
    m = R_DIM + s * n
    return (m * m * s / j + m * s + 2 * m * m) * word


@dataclass(frozen=True)
class HostRow:
    """The host backend's row of Table 6, measured on this machine.

    :ivar max_features: largest n whose median CPU time per iteration fits 1/14 s
    :ivar cpu_s: median CPU seconds of one iteration per measured n
    :ivar package_w: the CPU power assumed for this machine's cores [W]
    :ivar core_w: the power assumed per core [W]
    :ivar note: why the search stopped early ('' if it did not)
    """

    max_features: int
    cpu_s: dict[int, float]
    package_w: float
    core_w: float
    note: str

    @property
    def mw_per_feature(self) -> float:
        """Package power over the largest map [mW]."""
        return 1e3 * self.package_w / self.max_features if self.max_features else math.inf

    def energy_j(self, n: int) -> float:
        """Energy of one iteration at a measured n: its CPU seconds × the power per core.

        :param n: a measured n
        :return: joules
        """
        return self.cpu_s[n] * self.core_w


def measure_host(package_w: float | None = None, limit: int = HOST_LIMIT,
                 grid: tuple[int, ...] = (500, 1800), repeats: int = 5,
                 tolerance: float = 0.02) -> HostRow:
    """Measure the host backend's CPU time per iteration and its largest map at 14 Hz.

    One iteration is the benchmark's; the largest map is found by bisection on the median
    CPU time of one iteration against 1/14 s. CPU time is the process's (every thread), so
    a backend that works on two cores is charged for both.

    :param package_w: assumed CPU power [W] (default: HOST_CORE_W × the CPUs of this machine)
    :param limit: the largest n searched
    :param grid: n always measured (the table shows their energy per iteration)
    :param repeats: iterations per measured n
    :param tolerance: relative bisection tolerance
    :return: the row
    """
    from ekf_fpga_slam.bench.iteration import IterationBench, Search

    cores = os.cpu_count() or 1
    power = HOST_CORE_W * cores if package_w is None else float(package_w)
    bench = IterationBench('host', max(limit, *grid))

    def cpu_iteration() -> float:
        t0 = time.process_time()
        bench.iteration()
        return time.process_time() - t0

    def measure(n: int, reps: int) -> float:
        bench.resize(n)
        cpu_iteration()
        return float(np.median([cpu_iteration() for _ in range(reps)]))

    search = Search(measure, 1.0 / PAPER_RATE_HZ, limit)
    for n in grid:
        search.time_at(n, repeats)
    best, note = search.max_features(tolerance, repeats)
    return HostRow(best, dict(sorted(search.times.items())), power, power / cores, note)


def _table6(base: AcceleratorConfig, host: HostRow | None) -> tuple[list[str], dict[
        str, tuple[float, int, float]]]:
    n_emu = max_features_at_rate(base, PAPER_RATE_HZ)
    at_paper: Energy = iteration_energy(PAPER_FEATURES, base)
    at_emu: Energy = iteration_energy(n_emu, base)
    rows: dict[str, tuple[float, int, float]] = dict(TABLE6)
    rows['FPGA, emulator + power model at 1800'] = (at_paper.power_w, PAPER_FEATURES,
                                                    at_paper.mw_per_feature)
    rows['FPGA, emulator + power model at its own maximum'] = (at_emu.power_w, n_emu,
                                                               at_emu.mw_per_feature)
    if host is not None:
        rows['this machine, host backend (assumed power)'] = (
            host.package_w, host.max_features, host.mw_per_feature)
    md = ['| device | device power [W] | max features at 14 Hz | power per feature [mW] |',
          '|---|---|---|---|']
    for name, (w, n, mw) in rows.items():
        src = ' (paper)' if name in TABLE6 else ''
        md.append(f'| {name}{src} | {w:.3f} | {n} | {mw:.3f} |')
    pw = at_paper.power_w
    mw = at_paper.mw_per_feature
    md += ['', f'At the paper\'s operating point (70 MHz, 4 PEs, {PAPER_FEATURES} features, '
           f'{PAPER_RATE_HZ:g} Hz) the model gives {pw:.3f} W '
           f'({100 * (pw / PAPER_POWER_W - 1):+.2f} % against {PAPER_POWER_W} W) and '
           f'{mw:.3f} mW per feature '
           f'({100 * (mw / TABLE6["FPGA"][2] - 1):+.1f} % against the table\'s rounded 0.7; '
           f'{PAPER_POWER_W} W / {PAPER_FEATURES} = {1e3 * PAPER_POWER_W / PAPER_FEATURES:.3f}). '
           f'One iteration there takes {at_paper.time_s * 1e3:.1f} ms, so it runs back to back: '
           f'{at_paper.energy_j * 1e3:.1f} mJ per iteration = {at_paper.static_j * 1e3:.1f} '
           f'static + {at_paper.flop_j * 1e3:.1f} FLOPs + {at_paper.byte_j * 1e3:.1f} external '
           'bytes. Energy per feature against the processors: '
           f'{100 * mw / TABLE6["Pentium M 1.6 GHz"][2]:.2f} % of the Pentium M, '
           f'{100 * mw / TABLE6["ARM920T 200 MHz"][2]:.1f} % of the ARM9 (paper: 1.3 % and '
           '12.3 %).', '',
           'The paper gives only the total 1.3 W (PowerPlay, Section 5.1). The energies per '
           'FLOP and per external byte are physical estimates with their sources in '
           '`PowerParams`; the static power is what is left of 1.3 W at the operating point '
           '(`power.calibrate_static`).', '']
    if host is not None:
        md += ['Host backend: median CPU time of one iteration (all threads of the process) '
               + ', '.join(f'n = {n}: {t * 1e3:.2f} ms' for n, t in host.cpu_s.items())
               + f'. Its power is an assumption: {host.core_w:.2f} W per core '
               f'(a 280 W, 64-core EPYC 7003 package shared by its cores) × '
               f'{round(host.package_w / host.core_w)} cores = {host.package_w:.2f} W; '
               f'energy per iteration at n = 1800: {host.energy_j(1800) * 1e3:.2f} mJ '
               f'(emulated FPGA: {iteration_energy(1800, base).energy_j * 1e3:.1f} mJ).'
               + (f' Search note: {host.note}.' if host.note else ''), '']
    return md, rows


def _poly(c: tuple[int, int, int]) -> str:
    a, b, k = c
    parts = [f'{a}n²' if a else '', f'{b}n' if b else '', f'{k}' if k or not (a or b) else '']
    return ' + '.join(p for p in parts if p)


def _table2(config: AcceleratorConfig) -> list[str]:
    fit = fitted_coefficients(config)
    rows = ['| equation | paper (Table 2) | emulator (fitted on its counters) | '
            + ' | '.join(f'n={n}: emulator / paper' for n in TABLE2_N) + ' |',
            '|---|---|---|' + '---|' * len(TABLE2_N)]
    per_n = {n: flops_at(n, config) for n in TABLE2_N}
    for k, coef in TABLE2.items():
        cells = []
        for n in TABLE2_N:
            paper = coef[0] * n * n + coef[1] * n + coef[2]
            cells.append(f'{per_n[n][k]} / {paper}')
        rows.append(f'| ({k}) | {_poly(coef)} | {_poly(fit[k])} | ' + ' | '.join(cells) + ' |')
    return rows


def cli_paper(args: argparse.Namespace) -> int:
    """Run ``paper``: write paper.md and the figures into ``args.out``.

    :param args: parsed arguments (out)
    :return: exit status 0
    """
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    base = AcceleratorConfig(capacity=0)
    reuse = replace(base, schedule='reuse')
    md: list[str] = ['# The paper\'s tables and figures, from the emulator', '',
                     'Every number below is read off the emulator\'s timing model (the same '
                     'schedules the accelerator executes); the paper\'s formulas are shown '
                     'beside them. Platform: 4 PEs, j = 8, 4 banks, 70 MHz, float32, 14 Hz.',
                     '', '## Table 2: FLOPs per equation (r = 3, s = 2), schedule `paper`', '']
    md += _table2(base)
    md += ['', 'Schedule `reuse` (W\' = (HΣ̄)ᵀ kept from (11)):', '']
    md += _table2(reuse)
    fit = fitted_coefficients(base)
    md += ['', 'Notes. (2) and (10) are computed by the soft-core (Section 4), so the '
           'accelerator counts 0 for them. (3) counts 99 useful FLOPs of the padded '
           'FΣ_vvFᵀ + Q (the dummy slots are counted apart). (11) includes the divider '
           '(det: 2 MUL + 1 SUB, then 4 DIV), hence +3 against the table. The n-terms of (12) '
           '(36n) are the recomputation of Σ̄Hᵀ; its constant is that product\'s 18·3 = '
           f'{fit["12"][2]}: the table\'s 91 has 37 FLOPs (22 MUL, 11 ADD, 4 DIV) the '
           'schedule has no work for (a second count of the divider and of S⁻¹ν are the '
           'likeliest reading), so they are not invented here. (5) carries S⁻¹ν (+6). The '
           f'total is therefore {_poly(fit["total"])} against 16n² + 170n + 371 (the paper\'s '
           'Section 2.1 text itself says 16n² + 170n + 465).', '']

    # -- Eq. 17 / Fig. 2 ---------------------------------------------------------------------
    md += ['## Eq. (17) / Fig. 2: external-memory bytes of (6) per iteration', '',
           '| n | j | emulator [bytes] | Eq. (17) [bytes] | error |', '|---|---|---|---|---|']
    worst = 0.0
    for n in EQ17_N:
        for j in EQ17_J:
            cfg = replace(base, buffer=j)
            got, want = eq6_bytes(n, cfg), eq17_bytes(n, j)
            err = got / want - 1.0
            worst = max(worst, abs(err))
            md.append(f'| {n} | {j} | {got} | {want:.0f} | {100 * err:+.3f} % |')
    md += ['', f'Largest deviation: {100 * worst:.3f} %. The emulator also reads W\' once '
           'more to form B = S⁻¹W\'ᵀ on chip (the ms term) and rounds m/j up to whole blocks.',
           '']
    ns = np.arange(100, 2001, 100)
    fig, ax = plt.subplots(figsize=(6, 4))
    for j in EQ17_J:
        cfg = replace(base, buffer=j)
        ax.plot(ns, [eq6_bytes(int(n), cfg) * 14 / 1e6 for n in ns], label=f'j = {j}')
    ax.set_xlabel('features n')
    ax.set_ylabel('bandwidth of (6) at 14 Hz [MB/s]')
    ax.set_title('Fig. 2 (emulator): external memory bandwidth of (6)')
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / 'fig2_bandwidth_eq6.png', dpi=120)
    plt.close(fig)

    # -- Fig. 3 -------------------------------------------------------------------------------
    md += ['## Fig. 3: bandwidth vs feature state size (4 PEs, j = 8, 1.5k features, 14 Hz)',
           '', '| s | total [MB/s] | busiest bank [MB/s] |', '|---|---|---|']
    sizes = list(range(2, 7))
    tot_bw, bank_bw = [], []
    for s in sizes:
        rep = iteration_report(1500, base, s)
        tot_bw.append((rep.read_bytes + rep.write_bytes) * 14 / 1e6)
        bank_bw.append(max(b.read_bytes + b.write_bytes for b in rep.bank_bytes) * 14 / 1e6)
        md.append(f'| {s} | {tot_bw[-1]:.0f} | {bank_bw[-1]:.0f} |')
    md += ['', 'The paper\'s SRAM moves 400 MB/s per bank; the emulator\'s banks move one '
           f'word per 70 MHz cycle = {4 * 70:.0f} MB/s.', '']
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(sizes, tot_bw, 'o-', label='all banks')
    ax.plot(sizes, bank_bw, 's-', label='busiest bank')
    ax.axhline(400, color='grey', ls='--', label='400 MB/s (one SRAM bank)')
    ax.set_xlabel('feature state size s')
    ax.set_ylabel('bandwidth [MB/s]')
    ax.set_title('Fig. 3 (emulator): 4 PEs, j = 8, 1.5k features, 14 Hz')
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / 'fig3_bandwidth_state_size.png', dpi=120)
    plt.close(fig)

    # -- Fig. 4 -------------------------------------------------------------------------------
    md += ['## Fig. 4: PE clock needed for 1.5k features at 14 Hz vs number of PEs', '',
           '| PEs | compute bound (FLOPs / 2P) [MHz] | full model [MHz] |', '|---|---|---|']
    pes = list(range(1, 9))
    f_compute, f_full = [], []
    for p in pes:
        rep = iteration_report(1500, replace(base, pes=p))
        f_compute.append(rep.total_flops / (2 * p) * 14 / 1e6)
        f_full.append(rep.cycles * 14 / 1e6)
        md.append(f'| {p} | {f_compute[-1]:.1f} | {f_full[-1]:.1f} |')
    md += ['', 'The full model includes the memory bound (4 banks at one word per cycle) and '
           'the loop-control idle; beyond 4 PEs the banks, not the PEs, set the clock.', '']
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(pes, f_compute, 'o-', label='FLOPs / (2 FLOP/cycle · P)')
    ax.plot(pes, f_full, 's-', label='full cycle model')
    ax.set_xlabel('number of PEs')
    ax.set_ylabel('required clock [MHz]')
    ax.set_title('Fig. 4 (emulator): 1.5k features, 14 Hz, s = 2')
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / 'fig4_pe_frequency.png', dpi=120)
    plt.close(fig)

    # -- Table 6 / Section 5.1 ----------------------------------------------------------------
    n_paper = max_features_at_rate(base, 14.0)
    n_reuse = max_features_at_rate(reuse, 14.0)
    fast_mem = replace(base, timing=TimingParams(words_per_cycle=100 / 70))
    n_400 = max_features_at_rate(fast_mem, 14.0)
    huge = replace(base, timing=TimingParams(words_per_cycle=1e9))
    n_compute = max_features_at_rate(huge, 14.0)
    peak = 2 * 4 * 70e6
    n_table2 = int((-170 + math.sqrt(170 ** 2 - 4 * 16 * (371 - peak / 14))) / 32)
    n_table2_idle = int((-170 + math.sqrt(170 ** 2 - 4 * 16 * (371 - 0.97 * peak / 14)))
                        / 32)
    rep1800: OpReport = iteration_report(1800, base)
    md += ['## Table 6 / Section 5.1: maximum features at 14 Hz (70 MHz, 4 PEs)', '',
           '| model | max features |', '|---|---|',
           f'| emulator, schedule `paper` (banks at 1 word/cycle) | {n_paper} |',
           f'| emulator, schedule `reuse` | {n_reuse} |',
           f'| emulator, banks at 400 MB/s (Section 4.2) | {n_400} |',
           f'| emulator, memory unlimited (compute + idle + flushes only) | {n_compute} |',
           f'| Table 2 total at the 560 MFLOPS peak | {n_table2} |',
           f'| Table 2 total at 97 % of the peak | {n_table2_idle} |',
           '| paper (Table 6) | 1800 |', '',
           f'At 1800 features the emulator needs {rep1800.cycles} cycles = '
           f'{rep1800.time_s * 1e3:.1f} ms per iteration (budget {1e3 / 14:.1f} ms): '
           f'{rep1800.compute_cycles} PE-bound and {rep1800.memory_cycles} memory-bound '
           'cycles summed over its steps.', '',
           'Why not 1.8k: the paper\'s own Table 2 at its 560 MFLOPS peak allows '
           f'{n_table2} features at 14 Hz, {n_table2_idle} with its ≈3 % loop-control idle, '
           'so 1.8k exceeds what its FLOP count permits even with perfect PEs. Eq. (6) also '
           'streams Σ in and out (2m² words) plus W\' rows per block (m²s/j) each iteration; '
           'with Fig. 1\'s placement W\' sits in banks 2 and 3, so those two banks carry the '
           'extra m²s/j words and become the bottleneck. Eq. (17) at 1.8k features and 14 Hz '
           f'is {eq17_bytes(1800, 8) * 14 / 1e9:.2f} GB/s, more than 4 banks × 70 MHz × 4 B '
           '= 1.12 GB/s, and even than 4 × 400 MB/s = 1.6 GB/s. The model is not tuned '
           'to reach the paper\'s figure.', '']
    # -- Table 6 / Fig. 5: power ---------------------------------------------------------------
    host = None if args.no_host else measure_host(args.host_package_w)
    t6, rows = _table6(base, host)
    md += ['## Table 6 / Fig. 5: power and power per feature', '', *t6]
    names = list(rows)
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4.5))
    ypos = np.arange(len(names))
    ax1.barh(ypos, [rows[k][1] for k in names], color='tab:blue')
    ax1.set_yticks(ypos, [f'{k} (paper)' if k in TABLE6 else k for k in names], fontsize=7)
    ax1.invert_yaxis()
    ax1.set_xscale('log')
    ax1.set_xlabel('max features at 14 Hz')
    ax2.barh(ypos, [rows[k][2] for k in names], color='tab:orange')
    ax2.set_yticks(ypos, [f'{rows[k][0]:.2f} W' for k in names], fontsize=7)
    ax2.invert_yaxis()
    ax2.set_xscale('log')
    ax2.set_xlabel('power per feature [mW] (label: device power)')
    fig.suptitle('Fig. 5 (paper + emulator): maximum features and power')
    fig.tight_layout()
    fig.savefig(out / 'fig5_power.png', dpi=120)
    plt.close(fig)

    (out / 'paper.md').write_text('\n'.join(md) + '\n', encoding='utf-8')
    print('\n'.join(md))
    return 0
