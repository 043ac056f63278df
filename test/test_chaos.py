"""Chaos through the nodes: offload faults, malformed inputs and SIGKILLs, nothing lost.

Runs tools/chaos_study.py (a relay in this process between the nodes' remapped offload
topics; malformed odometry in a copy of the bag; both nodes SIGKILLed on a schedule of bag
time, the first accelerator kill while a checkpoint is written).
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import sys
from pathlib import Path
from types import ModuleType

import pytest

from ekf_fpga_slam.cli import main as cli

pytestmark = pytest.mark.ros

TOOL = Path(__file__).resolve().parent.parent / 'tools' / 'chaos_study.py'


def _study() -> ModuleType:
    spec = importlib.util.spec_from_file_location('chaos_study', TOOL)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules['chaos_study'] = mod      # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


def _chaos(tmp_path: Path, sim: list[str], kill_acc_s: float, kill_sc_s: float
           ) -> dict[str, object]:
    bag = tmp_path / 'world'
    assert cli(['sim', '--out', str(bag), *sim]) == 0
    args = argparse.Namespace(bag=str(bag), out=str(tmp_path / 'chaos'), seed=3, fault=0.10,
                              malformed=0.01, kill_accelerator_s=kill_acc_s,
                              kill_softcore_s=kill_sc_s, request_timeout_s=0.3,
                              timeout_s=120.0)
    figures: dict[str, object] = _study().run(args)
    print(json.dumps(figures))             # the figures, with -s
    return figures


def _assert_nothing_lost(f: dict[str, object], min_kills: int) -> None:
    assert 'error' not in f, f
    kills = f['kills']
    assert isinstance(kills, dict) and min(kills.values()) >= min_kills, f
    assert f['restarts'] == kills, f
    assert f['processed'] == f['inputs'], f                  # every input once
    assert f['rewinds'] == kills['softcore_node'], f
    relay = f['relay']
    assert isinstance(relay, dict) and relay['dropped'] and relay['duplicated'] \
        and relay['reordered'], f
    assert f['malformed_inputs'] and f['map_ids_equal'], f
    assert float(f['map_max_diff_m']) <= 1e-5, f           # float32 rounding
    assert float(f['pose_max_diff']) <= 1e-5, f
    log = f['kill_log']
    assert isinstance(log, list) and any(k['while_writing_checkpoint'] for k in log), f


def test_a_few_minutes_of_chaos_lose_nothing(ros_domain: int, tmp_path: Path) -> None:
    f = _chaos(tmp_path, ['--landmarks', '20', '--duration', '30', '--seed', '21',
                          '--rate-hz', '5', '--odom-hz', '20'], 10.0, 14.0)
    _assert_nothing_lost(f, 1)


@pytest.mark.slow
def test_an_hour_of_chaos_loses_nothing(ros_domain: int, tmp_path: Path) -> None:
    f = _chaos(tmp_path, ['--landmarks', '2000', '--duration', '3600', '--seed', '21',
                          '--rate-hz', '5', '--odom-hz', '20'], 300.0, 420.0)
    _assert_nothing_lost(f, 8)
    for node in ('softcore_node', 'accelerator_node'):
        rss = f[f'rss_kib_{node}']
        assert isinstance(rss, dict)
        assert rss['last_quarter_mean'] <= 1.05 * rss['first_quarter_mean'], f
    assert int(f['resends']) < 0.01 * int(f['requests']), f
