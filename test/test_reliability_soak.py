"""Soak (marker ``slow``): a 20-minute, 1000-landmark synthetic bag in float32.

``ekf-fpga-slam sim`` makes the bag; SoftCore and Accelerator (emulate, float32) run it in
process with the health checks on. Checks: no covariance repair was needed, the whole Σ is
still positive definite at the end (not only its diagonal blocks, the health checks' view),
the mean pose NEES lies in its 95 % band (``evaluate``'s band, which accounts for the NEES
series' autocorrelation) and ≥ 90 % of the pose NEES lie below the χ²₃ 95 % bound, and
memory is flat (RSS growth < 5 % from the end of the first quarter to the largest RSS in the
last quarter). The world (a 418 m loop driven at 2 m/s, 6 laps, ~17 landmarks per frame) is
mapped completely within the first quarter, so later growth would be a leak. The soft-core
runs with the stabilising noise :data:`LANDMARK_NOISE_DENSITY`. ``EKF_SOAK_DURATION_S``
shortens the run for a quick look.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import chi2

from ekf_fpga_slam.bags.streams import PoseSeries
from ekf_fpga_slam.cli import main as cli
from ekf_fpga_slam.evaluation.evaluate import pose_metrics
from ekf_fpga_slam.evaluation.pipeline import input_events
from ekf_fpga_slam.evaluation.soak import build, feed

pytestmark = pytest.mark.slow


def _rss_bytes() -> int:
    fields = Path('/proc/self/statm').read_text().split()
    return int(fields[1]) * os.sysconf('SC_PAGE_SIZE')


#: stabilising noise [m²/s] (``landmark_noise_density``): a landmark random walk of σ
#: √(q·t), 11 cm over the 20 minutes. Without it float32 fails this soak (docs/reliability.md,
#: "Numerical health"; cond(Σ) 2.6e7 … 7.7e7 is above 1/ε of float32 and the rounding of (6)
#: accumulates in Σ's small directions until Σ is indefinite, emulate's robot block by
#: t ≈ 495 s); with it the whole Σ stays positive definite (λ_min ≈ 4.8e-6 throughout).
LANDMARK_NOISE_DENSITY = 1e-5


def test_soak_float32_health_nees_and_memory(tmp_path: Path) -> None:
    duration = os.environ.get('EKF_SOAK_DURATION_S', '1200')
    bag = tmp_path / 'soak'
    assert cli(['sim', '--out', str(bag), '--landmarks', '1000', '--duration', duration,
                '--seed', '8', '--rate-hz', '5', '--odom-hz', '20', '--in-view', '20',
                '--speed', '2']) == 0
    data, core, accel = build(bag, 'emulate', 'float32', LANDMARK_NOISE_DENSITY)
    nf = len(data.frames)
    stamps = np.zeros(nf, dtype=np.int64)        # preallocated: only the filter allocates
    poses = np.zeros((nf, 3))
    covs = np.zeros((nf, 3, 3))
    rss: list[int] = []
    every = max(1, nf // 64)
    for stamp, kind, k in input_events(data):
        feed(core, data, kind, k, stamp, accel.handle)
        if kind == 0:
            continue
        stamps[k] = stamp
        poses[k] = core.mu_v
        covs[k] = core.Sigma_vv
        if k % every == 0:
            rss.append(_rss_bytes())
    core.run_with(accel.handle)
    st = accel.health.stats
    assert st.checks > 0 and st.sweeps > 0
    assert st.repairs == 0 and st.non_finite == 0, st.last_problem
    assert st.min_eigenvalue > 0
    # the whole Σ, not only its diagonal blocks (the health checks' view)
    lam = np.linalg.eigvalsh(np.asarray(accel.store.sigma_view(), dtype=np.float64))
    assert lam[0] > 0.0, f'Σ is indefinite at the end: smallest eigenvalue {lam[0]:.3g}'
    est = PoseSeries(stamps, poses, covs)
    pm = pose_metrics(est, data.truth).summary()
    assert pm['poses'] > 0.9 * len(data.frames)
    lo, hi = pm['nees_mean_band_95']
    mean = pm['nees_mean']
    assert lo <= mean <= hi, (f'mean pose NEES {mean:.3f} outside [{lo:.3f}, {hi:.3f}] '
                              f"(τ = {pm['nees_autocorrelation_s']:.0f} s)")
    assert pm['nees_share_in_95'] >= 0.90, \
        f"only {pm['nees_share_in_95']:.1%} of pose NEES below the χ²₃ 95 % bound"
    assert chi2.ppf(0.95, 3) == pytest.approx(pm['nees_bound_95'])
    # the map and the soft-core's replay log (10,000 operations) are complete within the
    # first quarter, so its last sample is the plateau; the last quarter must not exceed it
    q = max(1, len(rss) // 4)
    first, last = float(rss[q - 1]), float(np.max(rss[-q:]))
    assert last <= 1.05 * first, f'RSS grew from {first / 2**20:.1f} to {last / 2**20:.1f} MiB'
    print(f"soak: mean NEES {mean:.3f} in [{lo:.3f}, {hi:.3f}] (τ "
          f"{pm['nees_autocorrelation_s']:.0f} s), {pm['nees_share_in_95']:.1%} below the "
          f'bound, λ_min(Σ) {lam[0]:.3g}, cond(Σ) {lam[-1] / lam[0]:.3g}, '
          f'RSS {first / 2**20:.1f} -> {last / 2**20:.1f} MiB, health {st}')
