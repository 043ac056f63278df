"""Soak (marker ``slow``): a 20-minute, 1000-landmark synthetic bag in float32.

``ekf-fpga-slam sim`` makes the bag; SoftCore and Accelerator (emulate, float32) run it in
process with the health checks on. Checks: no covariance repair was needed, the mean pose
NEES stays in its 95 % band, and memory is flat (RSS growth < 5 % between the first and the
last quarter). ``EKF_SOAK_DURATION_S`` shortens the run (e.g. 120) for a quick look.
"""
from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import chi2

from ekf_fpga_slam.accelerator.health import HealthConfig
from ekf_fpga_slam.accelerator.machine import Accelerator
from ekf_fpga_slam.bags.bagio import params_path, read_input_bag, read_params
from ekf_fpga_slam.cli import main as cli
from ekf_fpga_slam.nodes.params import SoftcoreNodeParams
from ekf_fpga_slam.softcore.core import SoftCore

pytestmark = pytest.mark.slow

#: measured: the float32 emulate backend loses positive definiteness of a landmark block at
#: t ≈ 58 s of this bag (3 updates refused: S not PD); float64 emulate runs it clean.
FLOAT32_BREAKDOWN = ('float32 emulate: a 2x2 landmark block goes indefinite at ~58 s of the '
                     '1000-landmark sim (float64 is clean); see docs/failure_behaviour.md')


def _rss_bytes() -> int:
    fields = Path('/proc/self/statm').read_text().split()
    return int(fields[1]) * os.sysconf('SC_PAGE_SIZE')


@pytest.mark.xfail(strict=True, reason=FLOAT32_BREAKDOWN)
def test_soak_float32_health_nees_and_memory(tmp_path: Path) -> None:
    duration = os.environ.get('EKF_SOAK_DURATION_S', '1200')
    bag = tmp_path / 'soak'
    assert cli(['sim', '--out', str(bag), '--landmarks', '1000', '--duration', duration,
                '--seed', '8', '--rate-hz', '5', '--odom-hz', '20']) == 0
    data = read_input_bag(bag)
    assert data.truth is not None
    cfg = SoftcoreNodeParams.from_values({**read_params(params_path(bag)), 'capacity': 1000,
                                          'precision': 'float32', 'backend': 'emulate'})
    core = SoftCore(cfg.softcore_config(), epoch=1)
    accel = Accelerator(cfg.shared.accelerator_config(), cfg.shared.init_mu_v,
                        cfg.shared.init_Sigma_vv,
                        health=HealthConfig(every_ops=50, sweep_every=20))
    events = sorted([(int(t), 0, k) for k, t in enumerate(data.odom.stamps)]
                    + [(int(f.stamp_ns), 1, j) for j, f in enumerate(data.frames)])
    truth_t, truth_p = data.truth.stamps, data.truth.poses
    nees: list[float] = []
    rss: list[int] = []
    step = max(1, len(data.frames) // 64)
    for stamp, kind, k in events:
        if kind == 0:
            core.on_odom(stamp, float(data.odom.v[k]), float(data.odom.omega[k]))
            continue
        f = data.frames[k]
        core.on_frame(stamp, np.column_stack([f.xy, np.zeros(len(f.xy))]), f.ids)
        core.run_with(accel.handle)
        i = int(np.clip(np.searchsorted(truth_t, stamp), 0, len(truth_t) - 1))
        if truth_t[i] != stamp:
            continue
        e = core.mu_v - truth_p[i]
        e[2] = (e[2] + math.pi) % (2 * math.pi) - math.pi
        nees.append(float(e @ np.linalg.solve(core.Sigma_vv, e)))
        if k % step == 0:
            rss.append(_rss_bytes())
    core.run_with(accel.handle)
    st = accel.health.stats
    assert st.checks > 0 and st.sweeps > 0
    assert st.repairs == 0 and st.non_finite == 0, st.last_problem
    assert st.min_eigenvalue > 0
    n = len(nees)
    assert n > 0.5 * len(data.frames)
    lo, hi = chi2.ppf([0.025, 0.975], 3 * n) / n
    mean = float(np.mean(nees))
    assert lo <= mean <= hi, f'mean pose NEES {mean:.3f} outside [{lo:.3f}, {hi:.3f}]'
    q = max(1, len(rss) // 4)
    first, last = float(np.mean(rss[:q])), float(np.mean(rss[-q:]))
    assert last <= 1.05 * first, f'RSS grew from {first / 2**20:.1f} to {last / 2**20:.1f} MiB'
