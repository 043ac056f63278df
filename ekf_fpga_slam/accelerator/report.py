"""`ekf-fpga-slam accel-report`: the emulated accelerator's figures for one EKF iteration.

Built from the timing model on the schedule for N features (one prediction + one update,
each with its reply's read-back of μ_v and Σ_vv); no N-sized covariance is allocated. The
power model turns the same report into energy per iteration and power per feature, and the
on-chip registers of the schedules are checked against the configured on-chip memory.
"""
from __future__ import annotations

import argparse
import json

from ekf_fpga_slam.accelerator.config import R_DIM, AcceleratorConfig
from ekf_fpga_slam.accelerator.power import report_energy
from ekf_fpga_slam.accelerator.schedule import EQ_KEYS
from ekf_fpga_slam.accelerator.timing import (
    OpReport,
    iteration_report,
    join_report,
    max_features_at_rate,
    max_features_onchip,
    onchip_bits_needed,
)
from ekf_fpga_slam.parameters import P

#: the equations of Table 2, in the paper's row order
TABLE2_KEYS = ('2', '3', '4', '10', '11', '12', '5', '6')


def _join_values(features: int, local: int, fused: int, config: AcceleratorConfig,
                 state_size: int) -> dict[str, object]:
    """Return the figures of one Join of ``local`` landmarks into ``features`` (JSON-ready)."""
    rep = join_report(features, local, fused, config, state_size)
    return {'local_landmarks': local, 'fused': fused,
            'flops': {'join': rep.flops['join'], 'fuse': rep.flops['fuse'],
                      'total': rep.total_flops},
            'bank_bytes': _banks(rep), 'cycles': rep.cycles, 'time_s': rep.time_s}


def _banks(rep: OpReport) -> list[dict[str, int]]:
    return [{'bank': b.bank, 'read': b.read_bytes, 'write': b.write_bytes}
            for b in rep.bank_bytes]


def accel_report(features: int, config: AcceleratorConfig, state_size: int = 2,
                 local_landmarks: int = P.local_map_landmarks.default, fused: int = 0
                 ) -> dict[str, object]:
    """Return the figures of one iteration at ``features`` features as JSON-ready values.

    :param features: N
    :param config: PEs, buffer, banks, clock, schedule and rate
    :param state_size: feature state size s
    :param local_landmarks: landmarks of the local map in the ``join`` figures
        (``mapping: local``: one Join of a closed local map into a global map of N)
    :param fused: of those, landmarks the global map holds too (fused at the join)
    :return: the report (features, state_dim, flops, bank_bytes, bandwidth_bytes_per_s,
        cycles, time_s, max_features_at_rate, energy_per_iteration_j, power_w,
        mw_per_feature, onchip_bits_needed, onchip_bits, max_features_onchip, join, …)
    :raises ConfigError: if features < 0, or fused exceeds either map
    """
    rep = iteration_report(features, config, state_size)
    energy = report_energy(rep, features, config)
    onchip = onchip_bits_needed(max(features, 1), config, state_size)
    total_bytes = rep.read_bytes + rep.write_bytes
    flops = {k: rep.flops[k] for k in EQ_KEYS}
    flops['total'] = rep.total_flops
    budget = 1.0 / config.rate_hz
    return {
        'features': features,
        'state_dim': R_DIM + state_size * features,
        'state_size': state_size,
        'pes': config.pes, 'buffer': config.buffer, 'banks': config.banks,
        'clock_mhz': config.clock_mhz, 'rate_hz': config.rate_hz,
        'schedule': config.schedule, 'precision': config.precision,
        'flops': flops,
        'adds': rep.adds, 'muls': rep.muls, 'divs': rep.divs,
        'bank_bytes': _banks(rep),
        'bytes_per_iteration': total_bytes,
        'bandwidth_bytes_per_s': total_bytes * config.rate_hz,
        'cycles': rep.cycles,
        'time_s': rep.time_s,
        'compute_cycles': rep.compute_cycles,
        'memory_cycles': rep.memory_cycles,
        'idle_cycles': rep.idle_cycles,
        'flush_cycles': rep.flush_cycles,
        'fifo_flushes': rep.fifo_flushes,
        'dummy_slots': rep.dummy_slots,
        'sustained_flops_per_s': rep.total_flops / rep.time_s if rep.time_s else 0.0,
        'real_time_margin_s': budget - rep.time_s,
        'max_features_at_rate': max_features_at_rate(config, config.rate_hz, state_size),
        **energy.to_dict(),
        'onchip_bits_needed': onchip,
        'onchip_bits': config.onchip_bits,
        'onchip_fits': onchip <= config.onchip_bits,
        'max_features_onchip': max_features_onchip(config, state_size),
        'join': _join_values(features, local_landmarks, fused, config, state_size),
    }


def _table(rep: dict[str, object]) -> str:
    flops = rep['flops']
    assert isinstance(flops, dict)
    lines = [f"accelerator: {rep['pes']} PEs, buffer {rep['buffer']}, {rep['banks']} banks, "
             f"{rep['clock_mhz']} MHz, schedule {rep['schedule']}",
             f"features {rep['features']} (state {rep['state_dim']}, s = {rep['state_size']})",
             'FLOPs per equation:']
    lines += [f'  ({k}) {flops[k]}' for k in TABLE2_KEYS] + [f"  total {flops['total']}"]
    banks = rep['bank_bytes']
    assert isinstance(banks, list)
    lines.append('bytes per bank (read / write):')
    lines += [f"  bank {b['bank']}: {b['read']} / {b['write']}" for b in banks]
    lines += [f"bandwidth {float(str(rep['bandwidth_bytes_per_s'])) / 1e6:.1f} MB/s "
              f"at {rep['rate_hz']} Hz",
              f"cycles {rep['cycles']}  time {float(str(rep['time_s'])) * 1e3:.3f} ms",
              f"max features at {rep['rate_hz']} Hz: {rep['max_features_at_rate']}",
              f"energy {float(str(rep['energy_per_iteration_j'])) * 1e3:.3f} mJ per iteration, "
              f"{float(str(rep['power_w'])):.3f} W, "
              f"{float(str(rep['mw_per_feature'])):.3f} mW per feature",
              f"on-chip registers {rep['onchip_bits_needed']} of {rep['onchip_bits']} bits; "
              f"largest map that fits: {rep['max_features_onchip']} features"]
    join = rep['join']
    assert isinstance(join, dict)
    jf = join['flops']
    assert isinstance(jf, dict)
    lines += [f"join of a local map of {join['local_landmarks']} landmarks "
              f"({join['fused']} fused) into {rep['features']} (mapping: local):",
              f"  FLOPs join {jf['join']}  fuse {jf['fuse']}  total {jf['total']}",
              f"  cycles {join['cycles']}  time {float(str(join['time_s'])) * 1e3:.3f} ms"]
    return '\n'.join(lines)


def cli_accel_report(args: argparse.Namespace) -> int:
    """Run ``accel-report``.

    :param args: parsed arguments (features, pes, buffer, clock_mhz, state_size, rate_hz,
        banks, schedule, local_landmarks, fused, json)
    :return: exit status 0
    :raises ConfigError: on an invalid configuration
    """
    config = AcceleratorConfig(pes=args.pes, buffer=args.buffer, banks=args.banks,
                               clock_mhz=args.clock_mhz, rate_hz=args.rate_hz,
                               schedule=args.schedule, capacity=0)
    rep = accel_report(args.features, config, args.state_size, args.local_landmarks,
                       args.fused)
    print(json.dumps(rep, indent=2) if args.json else _table(rep))
    return 0
