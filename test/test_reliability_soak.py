"""Soak (marker ``slow``): a 20-minute, 1000-landmark synthetic bag in float32.

``ekf-fpga-slam sim`` makes the bag; SoftCore and Accelerator (emulate, float32) run it in
process with the health checks on. Checks: no covariance repair was needed, the whole Σ is
still positive definite at the end (not only its diagonal blocks, the health checks' view),
the mean pose NEES lies in its 95 % band (``evaluate``'s band, which accounts for the NEES
series' autocorrelation) and ≥ 90 % of the pose NEES lie below the χ²₃ 95 % bound, and
memory is flat (RSS growth < 5 % between the first and the last quarter). The world (a 418 m
loop driven at 2 m/s, 6 laps, ~17 landmarks per frame) is mapped completely within the
first quarter, so later growth would be a leak. It does not pass yet (see
:data:`FLOAT32_BREAKDOWN`). ``EKF_SOAK_DURATION_S`` shortens the run for a quick look.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import chi2

from ekf_fpga_slam.accelerator.health import HealthConfig
from ekf_fpga_slam.accelerator.machine import Accelerator
from ekf_fpga_slam.bags.bagio import PoseSeries, params_path, read_input_bag, read_params
from ekf_fpga_slam.cli import main as cli
from ekf_fpga_slam.evaluation.evaluate import pose_metrics
from ekf_fpga_slam.nodes.params import SoftcoreNodeParams
from ekf_fpga_slam.softcore.core import SoftCore

pytestmark = pytest.mark.slow


def _rss_bytes() -> int:
    fields = Path('/proc/self/statm').read_text().split()
    return int(fields[1]) * os.sysconf('SC_PAGE_SIZE')


#: measured (this world, 1200 s, seed 8, in process as below; README "Failure behaviour"):
#: float64 (host backend) is consistent here: mean pose NEES 2.970, 96.8 % below the χ²₃
#: 95 % bound, smallest Σ_vv eigenvalue 2.0e-6. The exact Σ has cond(Σ) = 2.6e7 … 7.7e7
#: (λ_max 220 … 630, the map's common mode; λ_min 4e-6 … 1e-5, its relative geometry),
#: above 1/ε of float32 (1.7e7); (6) rounds every Σ word at ulp(|Σ_ij|) on every update and
#: those errors accumulate in the small directions: the WHOLE Σ goes indefinite first (host:
#: PD at 91 s, λ_min −5.9e-7 at 181 s), then the robot block (emulate at t = 495 s, host at
#: 737 s). Tried and not enough: the host backend's fused downdates (fuse = 2, 4: Σ_vv stays
#: PD, the whole Σ does not); an exactly symmetric (6), Σ −= U Uᵀ with U = W'L⁻ᵀ (branch
#: wip/symmetric-update: no repairs up to 570 s, whole Σ indefinite from 150 s); a world
#: with 3.3× less odometry noise (absolute σ ≤ 1.3 m): host float32 keeps Σ_vv PD through
#: the 1200 s (NEES 3.68, float64 3.66), emulate float32 needed 310 repairs and diverged.
FLOAT32_BREAKDOWN = ('float32: per-update rounding of every Σ word in (6) accumulates until Σ '
                     'is indefinite (host by t≈181 s), then the robot block goes indefinite '
                     '(emulate ~495 s, host ~737 s of 1200 s); fused or exactly symmetric '
                     'downdates only delay it')


@pytest.mark.xfail(strict=True, reason=FLOAT32_BREAKDOWN)
def test_soak_float32_health_nees_and_memory(tmp_path: Path) -> None:
    duration = os.environ.get('EKF_SOAK_DURATION_S', '1200')
    bag = tmp_path / 'soak'
    assert cli(['sim', '--out', str(bag), '--landmarks', '1000', '--duration', duration,
                '--seed', '8', '--rate-hz', '5', '--odom-hz', '20', '--in-view', '20',
                '--speed', '2']) == 0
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
    stamps: list[int] = []
    poses: list[np.ndarray] = []
    covs: list[np.ndarray] = []
    rss: list[int] = []
    step = max(1, len(data.frames) // 64)
    for stamp, kind, k in events:
        if kind == 0:
            core.on_odom(stamp, float(data.odom.v[k]), float(data.odom.omega[k]))
            continue
        f = data.frames[k]
        core.on_frame(stamp, np.column_stack([f.xy, np.zeros(len(f.xy))]), f.ids)
        core.run_with(accel.handle)
        stamps.append(stamp)
        poses.append(core.mu_v.copy())
        covs.append(core.Sigma_vv.copy())
        if k % step == 0:
            rss.append(_rss_bytes())
    core.run_with(accel.handle)
    st = accel.health.stats
    assert st.checks > 0 and st.sweeps > 0
    assert st.repairs == 0 and st.non_finite == 0, st.last_problem
    assert st.min_eigenvalue > 0
    # the whole Σ, not only its diagonal blocks (the health checks' view)
    lam = np.linalg.eigvalsh(np.asarray(accel.store.sigma_view(), dtype=np.float64))
    assert lam[0] > 0.0, f'Σ is indefinite at the end: smallest eigenvalue {lam[0]:.3g}'
    est = PoseSeries(np.asarray(stamps, dtype=np.int64), np.asarray(poses),
                     np.asarray(covs))
    pm = pose_metrics(est, data.truth).summary()
    assert pm['poses'] > 0.9 * len(data.frames)
    lo, hi = pm['nees_mean_band_95']
    mean = pm['nees_mean']
    assert lo <= mean <= hi, (f'mean pose NEES {mean:.3f} outside [{lo:.3f}, {hi:.3f}] '
                              f"(τ = {pm['nees_autocorrelation_s']:.0f} s)")
    assert pm['nees_share_in_95'] >= 0.90, \
        f"only {pm['nees_share_in_95']:.1%} of pose NEES below the χ²₃ 95 % bound"
    assert chi2.ppf(0.95, 3) == pytest.approx(pm['nees_bound_95'])
    q = max(1, len(rss) // 4)
    first, last = float(np.mean(rss[:q])), float(np.mean(rss[-q:]))
    assert last <= 1.05 * first, f'RSS grew from {first / 2**20:.1f} to {last / 2**20:.1f} MiB'
    print(f"soak: mean NEES {mean:.3f} in [{lo:.3f}, {hi:.3f}] (τ "
          f"{pm['nees_autocorrelation_s']:.0f} s), {pm['nees_share_in_95']:.1%} below the "
          f'bound, λ_min(Σ) {lam[0]:.3g}, cond(Σ) {lam[-1] / lam[0]:.3g}, '
          f'RSS {first / 2**20:.1f} -> {last / 2**20:.1f} MiB, health {st}')
