"""Diagnostic levels from a recent window: OK again once the window is clean."""
from __future__ import annotations

import time

import pytest
from node_harness import NodePair
from node_inputs import PARAMS
from sensor_msgs.msg import PointCloud2

from ekf_fpga_slam.errors import ConfigError
from ekf_fpga_slam.nodes.health_window import RecentCounts
from ekf_fpga_slam.parameters import P
from msg_adapters import diagnostics as diag


def test_growth_is_counted_over_the_window_only() -> None:
    w = RecentCounts(10.0)
    assert w.update(0.0, {'bad': 0}) == {'bad': 0}
    assert w.update(1.0, {'bad': 1}) == {'bad': 1}
    assert w.update(5.0, {'bad': 1}) == {'bad': 1}
    assert w.update(10.5, {'bad': 1}) == {'bad': 1}    # the event at 1.0 is 9.5 s old
    assert w.update(11.5, {'bad': 1}) == {'bad': 0}    # window (1.5, 11.5] is clean
    assert w.update(12.0, {'bad': 3}) == {'bad': 2}
    assert w.update(30.0, {'bad': 3}) == {'bad': 0}


def test_counts_from_start_while_younger_than_the_window() -> None:
    w = RecentCounts(10.0)
    assert w.update(100.0, {'bad': 4}) == {'bad': 4}
    assert w.update(109.0, {'bad': 4}) == {'bad': 4}
    assert w.update(111.0, {'bad': 4}) == {'bad': 0}


def test_window_is_validated() -> None:
    with pytest.raises(ConfigError, match=r'window_s must be > 0, not 0\.0'):
        RecentCounts(0.0)


def _health(pair: NodePair, node: str) -> tuple[bytes, str, dict[str, str]]:
    n = pair.sc if node == 'softcore' else pair.acc
    n._publish_health()
    st = n._pubs['diag'].msgs[-1].status
    assert len(st) == 1
    return st[0].level, st[0].message, diag.values(st[0])


@pytest.mark.ros
def test_one_bad_input_warns_for_the_window_then_ok(ros_domain: int) -> None:
    pair = NodePair({**PARAMS, 'diagnostics_window_s': 0.5})
    try:
        assert _health(pair, 'softcore')[0] == diag.OK
        pair.sc._on_landmarks(PointCloud2())     # no fields: refused
        level, text, values = _health(pair, 'softcore')
        assert level == diag.WARN and values['rejected_inputs'] == '1'
        assert text.startswith('in the last 0.5 s: 1 inputs refused; last: landmarks refused')
        time.sleep(0.6)
        level, text, values = _health(pair, 'softcore')
        assert (level, text) == (diag.OK, 'ok') and values['rejected_inputs'] == '1'
        assert _health(pair, 'accelerator')[0] == diag.OK
    finally:
        pair.close()


@pytest.mark.ros
def test_max_pending_inputs_drops_the_oldest_and_counts_it(ros_domain: int) -> None:
    from msg_adapters.geometry import odometry_msg
    pair = NodePair({**PARAMS, 'max_pending_inputs': 3, 'input_merge_timeout_s': 0.001})
    try:
        sc = pair.sc
        assert sc.config is not None and sc.config[P.path_max_length] == 10_000
        # nothing is delivered to the accelerator: the inputs pile up in the core
        for k in range(8):
            sc._on_odom(odometry_msg(k * 100_000_000, 0.5, 0.0))
            time.sleep(0.002)
            sc._feed()
        core = pair.core
        assert core.queued <= 3 and core.totals.dropped_inputs >= 4
        pair.drain()
        pair.settle()
        assert sc.processed == 8 and core.idle
        level, text, values = _health(pair, 'softcore')
        assert level == diag.WARN and 'inputs dropped (max_pending_inputs)' in text
        assert values['total_dropped_inputs'] == str(core.totals.dropped_inputs)
    finally:
        pair.close()


def test_the_blas_fallback_of_the_host_kernel_is_logged() -> None:
    from types import SimpleNamespace

    from ekf_fpga_slam.nodes.accelerator_node import AcceleratorNode
    said: list[tuple[str, str]] = []
    log = SimpleNamespace(warn=lambda m: said.append(('warn', m)),
                          info=lambda m: said.append(('info', m)))
    node = SimpleNamespace(get_logger=lambda: log)
    blas = SimpleNamespace(kernel_name='blas', kernel=SimpleNamespace(threads=2))
    AcceleratorNode._report_kernel(node, SimpleNamespace(_host_store=lambda: blas))
    assert said[-1][0] == 'warn' and 'falling back to BLAS' in said[-1][1]
    c = SimpleNamespace(kernel_name='c', kernel=SimpleNamespace(threads=2))
    AcceleratorNode._report_kernel(node, SimpleNamespace(_host_store=lambda: c))
    assert said[-1] == ('info', 'host backend: compiled downdate kernel, 2 threads')
    AcceleratorNode._report_kernel(node, SimpleNamespace(_host_store=lambda: None))
    assert len(said) == 2                        # the emulate backend: nothing to say
