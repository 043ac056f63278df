"""Soak (marker ``slow``): a 20-minute, 1000-landmark synthetic bag in float32.

``ekf-fpga-slam sim`` makes the bag; SoftCore and Accelerator (emulate, float32) run it in
process with the health checks on. Checks: no covariance repair was needed, the mean pose
NEES stays in its 95 % band, and memory is flat (RSS growth < 5 % between the first and the
last quarter). The world (a 418 m loop driven at 2 m/s, ~20 landmarks in view) is mapped
completely within the first quarter, so later growth would be a leak, not the map.
``EKF_SOAK_DURATION_S`` shortens the run (e.g. 120) for a quick look.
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

def _rss_bytes() -> int:
    fields = Path('/proc/self/statm').read_text().split()
    return int(fields[1]) * os.sysconf('SC_PAGE_SIZE')


#: measured (this file's world, 1200 s, seed 8): float32 loses positive definiteness of the
#: robot block after several loop closures — emulate at t ≈ 495 s, host at t ≈ 737 s (the
#: yaw variance goes negative after the pose has been pinned down near the start area); the
#: float64 run of this world was not completed. The divider fix (symmetric S⁻¹) removed the
#: earlier breakdown at 58 s of another world; this one remains.
FLOAT32_BREAKDOWN = ('float32 loses positive definiteness of the robot block after repeated '
                     'loop closures (emulate ~495 s, host ~737 s of the 1200 s soak)')


@pytest.mark.xfail(strict=True, reason=FLOAT32_BREAKDOWN)
def test_soak_float32_health_nees_and_memory(tmp_path: Path) -> None:
    duration = os.environ.get('EKF_SOAK_DURATION_S', '1200')
    bag = tmp_path / 'soak'
    assert cli(['sim', '--out', str(bag), '--landmarks', '1000', '--duration', duration,
                '--seed', '8', '--rate-hz', '5', '--odom-hz', '20',
                '--in-view', '20', '--speed', '2']) == 0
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
    # Pose errors of one run are correlated over many seconds, so the χ² band of the mean is
    # taken over samples 10 s apart (about independent), not over every frame.
    period = max(1, round(10.0 * len(nees) / float(duration)))
    spaced = np.asarray(nees[::period])
    lo, hi = chi2.ppf([0.025, 0.975], 3 * spaced.size) / spaced.size
    mean = float(np.mean(nees))
    assert lo <= mean <= hi, f'mean pose NEES {mean:.3f} outside [{lo:.3f}, {hi:.3f}]'
    inside = float(np.mean(np.asarray(nees) <= chi2.ppf(0.95, 3)))
    assert inside >= 0.90, f'only {inside:.1%} of pose NEES below the χ²₃ 95 % bound'
    q = max(1, len(rss) // 4)
    first, last = float(np.mean(rss[:q])), float(np.mean(rss[-q:]))
    assert last <= 1.05 * first, f'RSS grew from {first / 2**20:.1f} to {last / 2**20:.1f} MiB'
