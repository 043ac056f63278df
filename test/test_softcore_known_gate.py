"""The innovation gate for known-id observations (`known_gate_confidence`, on by default)."""
from __future__ import annotations

import numpy as np
import pytest

from ekf_fpga_slam.accelerator.config import AcceleratorConfig
from ekf_fpga_slam.accelerator.machine import Accelerator
from ekf_fpga_slam.bags.streams import DiagnosticRecord
from ekf_fpga_slam.errors import ConfigError
from ekf_fpga_slam.evaluation.evaluate import softcore_summary
from ekf_fpga_slam.parameters import Values, softcore_config
from ekf_fpga_slam.softcore.config import SoftCoreConfig
from ekf_fpga_slam.softcore.core import SoftCore


def _run(gate: float) -> tuple[SoftCore, Accelerator]:
    cfg = SoftCoreConfig(range_std=0.05, bearing_std=0.01, v_std=0.05, omega_std=0.02,
                         known_gate_confidence=gate)
    core = SoftCore(cfg, epoch=1)
    acc = Accelerator(AcceleratorConfig(capacity=10), cfg.mu_v0, cfg.Sigma_vv0)
    lms = np.array([[2.0, 0.5], [3.0, -1.0]])
    core.on_odom(0, 0.0, 0.0)
    core.on_frame(10_000_000, np.column_stack([lms, np.zeros(2)]), np.array([1, 2]))
    core.run_with(acc.handle)
    # the same landmarks again, but landmark 2 seen 1.5 m too far: an outlier
    bad = lms.copy()
    bad[1] *= (np.hypot(*lms[1]) + 1.5) / np.hypot(*lms[1])
    core.on_frame(20_000_000, np.column_stack([bad, np.zeros(2)]), np.array([1, 2]))
    core.run_with(acc.handle)
    return core, acc


def test_outlier_is_refused_only_with_the_gate():
    (gated, gacc), (plain, pacc) = _run(0.999), _run(0.0)
    assert gated.last_stats is not None and plain.last_stats is not None
    assert (gated.last_stats.updates, gated.last_stats.rejected) == (1, 1)
    assert (plain.last_stats.updates, plain.last_stats.rejected) == (2, 0)
    assert (gated.totals.known_gated, plain.totals.known_gated) == (1, 0)
    # the outlier moved the plain filter's landmark, not the gated one's
    for acc, moved in ((gacc, False), (pacc, True)):
        ids, xy, _ = acc.landmarks()
        err = float(np.hypot(*(xy[list(ids).index(2)] - [3.0, -1.0])))
        assert (err > 0.05) == moved, err


def test_gate_confidence_must_be_below_one():
    with pytest.raises(ConfigError, match=r'known_gate_confidence must be in \[0, 1\), not 1\.0'):
        SoftCoreConfig(range_std=0.1, bearing_std=0.01, v_std=0.1, omega_std=0.1,
                       known_gate_confidence=1.0)


def test_known_ids_are_gated_by_default():
    cfg = SoftCoreConfig(range_std=0.1, bearing_std=0.01, v_std=0.1, omega_std=0.1)
    assert cfg.known_gate_confidence == 0.999
    assert softcore_config(Values()).known_gate_confidence == 0.999


def test_evaluate_reports_the_gated_detections():
    rec = DiagnosticRecord(5, 'softcore_node: health', 0, 'ok',
                           {'total_frames': '10', 'total_known_gated': '3',
                            'total_rejected': '4', 'queued': '0'})
    other = DiagnosticRecord(6, 'accelerator_node: health', 0, 'ok', {'features': '2'})
    assert softcore_summary([rec, other]) == {'frames': 10, 'rejected': 4, 'known_gated': 3}
    assert softcore_summary([other]) is None
