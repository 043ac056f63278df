"""The scan front-end's target study on a small world: every comparison run, the restricted
ideal input no larger than the full one."""
from __future__ import annotations

from dataclasses import replace

import pytest

from ekf_fpga_slam.errors import ConfigError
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
    assert set(out['targets']) == {'poles_mapped_share', 'spurious_share', 'ate_over_ideal',
                                   'ate_over_ideal_median'}


def test_the_ideal_reference_takes_the_median_of_its_draws() -> None:
    out = sim_targets(replace(WORLD, landmarks=30, duration=20.0), ideal_draws=3)
    ates = [d['ate_m'] for d in out['ideal_draws']]
    assert len(ates) == 3 and ates[0] == out['ideal']['ate_m']
    assert len(set(ates)) == 3                       # independent draws
    assert out['ideal_median_ate_m'] == sorted(ates)[1]
    row = out['targets']['ate_over_ideal_median']
    assert row['value'] == out['scan']['ate_m'] / out['ideal_median_ate_m']


def test_ideal_draws_must_be_positive() -> None:
    with pytest.raises(ConfigError, match='ideal_draws must be >= 1, not 0'):
        sim_targets(replace(WORLD, landmarks=30, duration=20.0), ideal_draws=0)
