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


def _chaos(tmp_path: Path, sim: list[str], kill_acc_s: float, kill_sc_s: float,
           malformed: float = 0.01, kill_both_s: float = 0.0) -> dict[str, object]:
    bag = tmp_path / 'world'
    assert cli(['sim', '--out', str(bag), *sim]) == 0
    args = argparse.Namespace(bag=str(bag), out=str(tmp_path / 'chaos'), seed=3, fault=0.10,
                              malformed=malformed, kill_accelerator_s=kill_acc_s,
                              kill_softcore_s=kill_sc_s, kill_both_s=kill_both_s,
                              request_timeout_s=0.3,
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


def test_every_malformation_is_one_the_softcore_refuses(tmp_path: Path) -> None:
    """Each way the chaos copy malforms an input is refused by the soft-core node's adapters
    with the node's defaults (what :func:`_assert_nothing_lost` relies on), and only that input."""
    from nav_msgs.msg import Odometry
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import PointCloud2

    from ekf_fpga_slam.bags.raw import read_raw
    from ekf_fpga_slam.parameters import P
    from msg_adapters.clouds import detections_from_cloud
    from msg_adapters.geometry import odometry_input, odometry_pose
    study = _study()
    bag = tmp_path / 'world'
    assert cli(['sim', '--out', str(bag), '--landmarks', '10', '--duration', '2']) == 0
    first: dict[str, bytes] = {}
    for m in read_raw(bag, ('odom', 'landmarks')):
        if m.topic == 'landmarks' and not first.get(m.topic):
            first[m.topic] = m.data if deserialize_message(m.data, PointCloud2).width else b''
        first.setdefault(m.topic, m.data)

    def read(topic: str, data: bytes) -> object:
        if topic == 'odom':
            msg = deserialize_message(data, Odometry)
            odometry_pose(msg)
            return odometry_input(msg, P.max_speed.default, P.max_yaw_rate.default)
        return detections_from_cloud(deserialize_message(data, PointCloud2),
                                     P.max_points_per_frame.default,
                                     P.max_point_range.default)

    assert first['landmarks'], 'the world must have a frame with detections'
    for topic, kinds in study.MALFORMATIONS.items():
        read(topic, first[topic])                                  # the input as it is: read
        for kind in kinds:
            with pytest.raises(Exception, match='must') as err:   # typed, saying what must hold
                read(topic, study.malform(topic, first[topic], kind))
            assert type(err.value).__module__.startswith('msg_adapters'), (kind, err.value)
    with pytest.raises(ValueError, match=r"kind must be one of .* for 'odom', not 'nan_point'"):
        study.malform('odom', first['odom'], 'nan_point')


def test_a_few_minutes_of_chaos_lose_nothing(ros_domain: int, tmp_path: Path) -> None:
    # 3 % malformed here (1 % in the hour): a 751-input run then malforms both streams
    f = _chaos(tmp_path, ['--landmarks', '20', '--duration', '30', '--seed', '21',
                          '--rate-hz', '5', '--odom-hz', '20'], 10.0, 14.0, malformed=0.03)
    _assert_nothing_lost(f, 1)
    bad = f['malformed_inputs']
    assert isinstance(bad, dict) and {k.split('/')[0] for k in bad} == {'odom', 'landmarks'}, f


def test_both_nodes_killed_at_once_lose_nothing(ros_domain: int, tmp_path: Path) -> None:
    """Both SIGKILLed in the same instant, each time with the accelerator's newest checkpoint
    newer than the soft-core's session snapshot: every input once, the undisturbed map.

    The resumed soft-core sends the requests after its snapshot again and the accelerator
    answers them from the replies its checkpoint saved; that holds because the requests
    depend on the inputs alone (test_request_determinism.py), not on wall-time pauses.
    """
    f = _chaos(tmp_path, ['--landmarks', '20', '--duration', '40', '--seed', '11',
                          '--rate-hz', '5', '--odom-hz', '20'], 0.0, 0.0, malformed=0.0,
               kill_both_s=8.0)
    assert 'error' not in f, f
    log = f['kill_log']
    assert isinstance(log, list) and len(log) >= 2 and f['both_kills'] == len(log), f
    assert all(k['node'] == 'both' and k['checkpoint_seq'] > k['snapshot_seq'] for k in log), f
    assert f['restarts'] == f['kills'] == dict.fromkeys(('accelerator_node', 'softcore_node'),
                                                        len(log)), f
    assert f['processed'] == f['inputs'] and f['resyncs'] == 0, f
    assert f['map_ids_equal'] and float(f['map_max_diff_m']) <= 1e-5, f
    assert float(f['pose_max_diff']) <= 1e-5, f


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
