"""Reliability through the nodes: services, and a SIGKILLed accelerator in a replay."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
from node_inputs import PARAMS, make_inputs, run_pure
from process_kill import newest_applied, node_pid
from rclpy.node import Node
from sensor_msgs.msg import PointCloud2
from std_srvs.srv import Trigger

from ekf_fpga_slam.accelerator.checkpoint import list_checkpoints
from ekf_fpga_slam.bags.storage import bag_topics, params_path, read_params
from ekf_fpga_slam.bags.streams import read_estimate_bag
from ekf_fpga_slam.cli import main as cli
from ekf_fpga_slam.evaluation.pipeline import run_pipeline
from ekf_fpga_slam.nodes.accelerator_node import DIAG_QOS
from ekf_fpga_slam.nodes.composed import ComposedSlam
from msg_adapters import diagnostics
from msg_adapters.clouds import detections_to_cloud
from msg_adapters.geometry import odometry_msg

pytestmark = pytest.mark.ros


class Client:
    def __init__(self, slam: ComposedSlam) -> None:
        self.slam = slam
        self.node = Node('reliability_client', context=slam.context)
        slam.executor.add_node(self.node)
        n = self.node
        self.odom = n.create_publisher(Odometry, 'odom', 1000)
        self.frames = n.create_publisher(PointCloud2, 'landmarks', 1000)
        self.srv = {name: n.create_client(Trigger, f'/accelerator_node/{name}')
                    for name in ('save_map', 'reset', 'pause', 'resume')}
        self.health: dict[str, str] = {}
        self.level: object = None
        n.create_subscription(DiagnosticArray, '/diagnostics', self._diag, DIAG_QOS)

    def _diag(self, msg: DiagnosticArray) -> None:
        for st in msg.status:
            if st.name == 'accelerator_node: health':
                self.health = {**diagnostics.values(st), '_message': st.message}
                self.level = st.level

    def call(self, name: str) -> Trigger.Response:
        cl = self.srv[name]
        assert self.slam.spin_until(cl.service_is_ready, 10.0), f'{name} not available'
        fut = cl.call_async(Trigger.Request())
        assert self.slam.spin_until(fut.done, 10.0), f'{name} did not answer'
        res = fut.result()
        assert res is not None
        return res

    def publish(self, events) -> None:
        for ev in events:
            if ev[0] == 'odom':
                self.odom.publish(odometry_msg(ev[1], ev[2], ev[3]))
            else:
                self.frames.publish(detections_to_cloud(ev[1], 'base_link', ev[2], ev[3]))


def test_services_save_map_pause_and_reset(ros_domain: int, tmp_path: Path) -> None:
    inputs = make_inputs()
    pure = run_pure(inputs)
    map_file = tmp_path / 'out' / 'map.yaml'
    overrides = {**PARAMS, 'map_file': str(map_file), 'checkpoint_dir': str(tmp_path / 'ck'),
                 'request_timeout_s': 0.3}
    with ComposedSlam(overrides=overrides) as slam:
        c = Client(slam)
        assert slam.spin_until(lambda: c.odom.get_subscription_count() > 0
                               and c.frames.get_subscription_count() > 0, 10.0)
        sc, acc = slam.softcore, slam.accelerator
        assert sc is not None and acc is not None and acc.server is not None
        half = len(inputs.events) // 2
        c.publish(inputs.events[:half])
        assert slam.spin_until(lambda: sc.processed == half, 30.0)
        # pause: requests are held unanswered; the soft-core's resends pile up, nothing applied
        res = c.call('pause')
        assert res.success and res.message.startswith('paused: ')
        res = c.call('pause')                     # a retried call: still paused
        assert res.success and res.message.startswith('paused already') and acc.server.paused
        applied = acc.server.accelerator.last_applied
        c.publish(inputs.events[half:])
        slam.spin_for(1.0)
        assert acc.server.held > 0 and acc.server.accelerator.last_applied == applied
        assert sc.processed < len(inputs.events)
        res = c.call('resume')
        assert res.success and res.message.startswith('resumed: ') and 'applied in order' \
            in res.message
        res = c.call('resume')                    # a retried call: nothing more
        assert res.success and res.message == 'not paused: nothing to resume'
        assert not acc.server.paused
        assert slam.spin_until(lambda: sc.processed == len(inputs.events), 30.0)
        # exactly once despite the resends while paused: the pure cores' map
        ids, xy, _ = acc.server.accelerator.landmarks()
        np.testing.assert_array_equal(ids, pure.ids)
        np.testing.assert_allclose(xy, pure.xy, rtol=1e-5, atol=1e-6)
        # save_map: the documented YAML
        res = c.call('save_map')
        assert res.success and f'saved {len(pure.ids)} landmarks' in res.message
        doc = yaml.safe_load(map_file.read_text())
        assert doc['format'] == 'ekf_fpga_slam map 1' and doc['frame_id'] == 'map'
        assert [lm['id'] for lm in doc['landmarks']] == pure.ids.tolist()
        np.testing.assert_allclose([[lm['x'], lm['y']] for lm in doc['landmarks']], xy)
        assert np.array(doc['landmarks'][0]['covariance']).shape == (2, 2)
        assert set(doc['pose']) == {'x', 'y', 'yaw', 'covariance'}
        # reset: the map is cleared, the soft-core follows at its next request
        res = c.call('reset')
        assert res.success and f'map of {len(pure.ids)} landmarks cleared' in res.message
        assert acc.server.accelerator.n_features == 0
        more = [(ev[0], ev[1] + 10**10, *ev[2:]) for ev in inputs.events[:12]]
        c.publish(more)
        total = len(inputs.events) + len(more)
        assert slam.spin_until(lambda: sc.processed == total, 30.0)
        core = sc.core
        assert core is not None and core.totals.map_resets == 1
        assert core.n_features == acc.server.accelerator.n_features > 0
        assert slam.spin_until(lambda: c.health.get('map_generation') == '1', 5.0)
        assert c.health['checkpoints_written'] != '0'
        assert 'health_checks' in c.health and c.health['health_repairs'] == '0'
        assert core.totals.failed_ops == 0


def test_capacity_warning_on_diagnostics(ros_domain: int) -> None:
    inputs = make_inputs()
    with ComposedSlam(overrides={**PARAMS, 'capacity': 3}) as slam:
        c = Client(slam)
        assert slam.spin_until(lambda: c.odom.get_subscription_count() > 0
                               and c.frames.get_subscription_count() > 0, 10.0)
        c.publish(inputs.events)
        sc = slam.softcore
        assert sc is not None
        assert slam.spin_until(lambda: sc.processed == inputs.count, 30.0)
        assert slam.spin_until(lambda: int(c.health.get('capacity_refused', '0')) > 0, 5.0)
        assert c.level == diagnostics.WARN
        assert 'store full: capacity 3 landmarks' in c.health['_message']
        assert c.health['n_features'] == '3' and c.health['capacity'] == '3'
        assert sc.core is not None and sc.core.totals.capacity_refused > 0


def _accelerator_pid(replay_pid: int) -> int | None:
    return node_pid(replay_pid, 'accelerator_node')


def test_sigkill_of_the_accelerator_mid_replay_loses_nothing(ros_domain: int,
                                                             tmp_path: Path) -> None:
    bag = tmp_path / 'world'
    assert cli(['sim', '--out', str(bag), '--landmarks', '20', '--duration', '20', '--seed',
                '5', '--rate-hz', '5', '--odom-hz', '20']) == 0
    topics = bag_topics(bag)
    n_in = topics['odom'][1] + topics['landmarks'][1]
    base = read_params(params_path(bag))
    ck = tmp_path / 'ck'
    params = tmp_path / 'params.yaml'
    params.write_text(yaml.safe_dump({'/**': {'ros__parameters': {
        **base, 'checkpoint_dir': str(ck), 'checkpoint_every_ops': 25,
        'request_timeout_s': 0.5}}}))
    clean = run_pipeline(bag)
    out = tmp_path / 'run'
    proc = subprocess.Popen([sys.executable, '-m', 'ekf_fpga_slam.cli', 'replay', str(bag),
                             '--record', str(out), '--params', str(params), '--quiet',
                             '--timeout', '60'],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=os.environ.copy())
    killed = None
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and proc.poll() is None:
            if len(list_checkpoints(ck)) >= 3 or (ck.is_dir() and any(
                    int(p.name.split('-')[1].split('.')[0]) >= 4 for p in
                    list_checkpoints(ck))):
                killed = _accelerator_pid(proc.pid)
                if killed is not None:
                    os.kill(killed, signal.SIGKILL)
                    break
            time.sleep(0.05)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert killed is not None, 'the accelerator was not found to kill'
    assert proc.returncode == 0, stdout + stderr
    assert f'processed {n_in};' in stdout, stdout
    assert "restarts {'softcore_node': 0, 'accelerator_node': 1}" in stdout, stdout
    logs = (out.with_name(out.name + '.logs'))
    acc_log = ''.join(p.read_text() for p in logs.glob('accelerator_node*'))
    assert 'restored checkpoint' in acc_log, acc_log[-2000:]
    est = read_estimate_bag(out)
    sc = [d.values for d in est.diagnostics if d.name == 'softcore_node: health']
    assert sc and int(sc[-1]['total_accel_restarts']) >= 1
    assert int(sc[-1]['protocol_errors']) == 0 and int(sc[-1]['total_replay_mismatches']) == 0
    fm = est.final_map
    assert fm is not None
    np.testing.assert_array_equal(fm.ids, clean.estimates.final_map.ids)
    np.testing.assert_allclose(fm.xy, clean.estimates.final_map.xy, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(est.poses.poses[-1], clean.estimates.poses.poses[-1],
                               rtol=1e-5, atol=1e-5)


def _replay_with_defaults_and_a_kill(bag: Path, out: Path, kill_after_ops: int,
                                     timeout_s: float) -> tuple[str, int]:
    """Replay ``bag`` with only its own params; SIGKILL the accelerator once it has
    checkpointed ``kill_after_ops`` operations; return replay's stdout and the kill count."""
    proc = subprocess.Popen([sys.executable, '-m', 'ekf_fpga_slam.cli', 'replay', str(bag),
                             '--record', str(out), '--quiet', '--timeout', '120'],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=os.environ.copy())
    ck = out / 'checkpoints'
    kills = 0
    try:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and proc.poll() is None and not kills:
            if newest_applied(ck) >= kill_after_ops:
                pid = _accelerator_pid(proc.pid)
                if pid is not None:
                    os.kill(pid, signal.SIGKILL)
                    kills += 1
            time.sleep(0.1)
        stdout, stderr = proc.communicate(timeout=timeout_s)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, stdout + stderr[-3000:]
    return stdout, kills


def _assert_recovered_exactly_once(bag: Path, out: Path, stdout: str) -> None:
    topics = bag_topics(bag)
    n_in = topics['odom'][1] + topics['landmarks'][1]
    assert f'processed {n_in};' in stdout, stdout
    assert "restarts {'softcore_node': 0, 'accelerator_node': 1}" in stdout, stdout
    logs = out.with_name(out.name + '.logs')
    acc_log = ''.join(p.read_text() for p in logs.glob('accelerator_node*'))
    assert f'checkpoints in {out.resolve() / "checkpoints"}' in acc_log, acc_log[-2000:]
    assert 'restored checkpoint' in acc_log, acc_log[-2000:]
    est = read_estimate_bag(out)
    sc = [d.values for d in est.diagnostics if d.name == 'softcore_node: health']
    assert sc and int(sc[-1]['total_accel_restarts']) == 1
    assert int(sc[-1]['protocol_errors']) == 0 and int(sc[-1]['total_replay_mismatches']) == 0
    assert int(sc[-1]['total_resyncs']) == 0 and int(sc[-1]['total_log_forgotten']) == 0
    clean = run_pipeline(bag)
    fm = est.final_map
    assert fm is not None and clean.estimates.final_map is not None
    np.testing.assert_array_equal(fm.ids, clean.estimates.final_map.ids)
    np.testing.assert_allclose(fm.xy, clean.estimates.final_map.xy, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(est.poses.poses[-1], clean.estimates.poses.poses[-1],
                               rtol=1e-5, atol=1e-5)


def test_sigkill_with_the_shipped_defaults_loses_nothing(ros_domain: int,
                                                         tmp_path: Path) -> None:
    # Only the bag's own params (sensor, noise, initial pose): checkpoints are on by default.
    bag = tmp_path / 'world'
    assert cli(['sim', '--out', str(bag), '--landmarks', '20', '--duration', '30', '--seed',
                '7', '--rate-hz', '5', '--odom-hz', '20']) == 0
    assert 'checkpoint' not in params_path(bag).read_text()
    out = tmp_path / 'run'
    stdout, kills = _replay_with_defaults_and_a_kill(bag, out, 400, 120.0)
    assert kills == 1
    _assert_recovered_exactly_once(bag, out, stdout)


@pytest.mark.slow
def test_sigkill_after_30000_operations_with_the_shipped_defaults(ros_domain: int,
                                                                  tmp_path: Path) -> None:
    # Longer than one replay_log_limit (10,000) of operations before the kill: the log
    # reaches back to the last checkpoint whatever the run's length.
    bag = tmp_path / 'world'
    # 720 s: ≈ 38,000 operations (2.1 per input with epoch prediction: 31,641 for the 600 s
    # world in process), the kill after 30,000 of them
    assert cli(['sim', '--out', str(bag), '--landmarks', '40', '--duration', '720', '--seed',
                '8', '--rate-hz', '5', '--odom-hz', '20']) == 0
    out = tmp_path / 'run'
    stdout, kills = _replay_with_defaults_and_a_kill(bag, out, 30_000, 3600.0)
    assert kills == 1
    _assert_recovered_exactly_once(bag, out, stdout)


def test_a_breakdown_is_an_error_on_diagnostics(ros_domain: int) -> None:
    inputs = make_inputs()
    with ComposedSlam(overrides=dict(PARAMS)) as slam:
        c = Client(slam)
        assert slam.spin_until(lambda: c.odom.get_subscription_count() > 0
                               and c.frames.get_subscription_count() > 0, 10.0)
        c.publish(inputs.events)
        sc, an = slam.softcore, slam.accelerator
        assert sc is not None and an is not None and an.server is not None
        assert slam.spin_until(lambda: sc.processed == inputs.count, 30.0)
        assert slam.spin_until(lambda: c.level is not None, 5.0)
        assert c.level == diagnostics.OK and c.health['health_breakdowns'] == '0'
        an.server.accelerator.health.breakdown('update of landmark 2 (request 9): test')
        assert slam.spin_until(lambda: c.health.get('health_breakdowns') == '1', 5.0)
        assert c.level == diagnostics.ERROR
        assert c.health['_message'].startswith(
            'STATE BROKEN DOWN (1 findings), the map and pose are not estimates: update of '
            'landmark 2 (request 9): test')
