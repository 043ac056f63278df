"""The scan front-end's target study on a small world: every comparison run, the restricted
ideal input no larger than the full one."""
from __future__ import annotations

from dataclasses import replace

from ekf_fpga_slam.evaluation.scan_targets import WORLD, sim_targets


def test_sim_targets_compares_against_all_and_detected_poles() -> None:
    out = sim_targets(replace(WORLD, landmarks=40, duration=40.0))
    for name in ('scan', 'ideal', 'ideal_detected', 'exact'):
        assert out[name]['ate_m'] > 0.0, name
    # the poles the extractor found are a subset of those each scan hits
    assert out['ideal_detected']['detections_per_scan'] <= out['ideal']['detections_per_scan']
    assert out['ideal_detected']['detections_per_scan'] >= 0.8 * out['scan'][
        'detections_per_scan']
    assert out['ate_over_ideal_detected'] == out['scan']['ate_m'] / out['ideal_detected'][
        'ate_m']
    assert set(out['targets']) == {'poles_mapped_share', 'spurious_share', 'ate_over_ideal'}
