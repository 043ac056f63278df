from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ekf_fpga_slam.bags import storage, streams
from ekf_fpga_slam.bags.streams import (
    DetectionFrame,
    DiagnosticRecord,
    Estimates,
    InputBag,
    LandmarkMap,
    OdomSeries,
    PoseSeries,
)
from ekf_fpga_slam.errors import BagError
from msg_adapters import diagnostics, geometry
from msg_adapters.clouds import array_to_cloud
from msg_adapters.scan import scan_to_msg
from msg_adapters.stamps import stamp_to_ns

T0 = 1_700_000_000_000_000_000


def _inputs() -> InputBag:
    st = T0 + np.array([0, 10, 10, 20, 30], dtype=np.int64) * 1_000_000
    odom = OdomSeries(st, np.array([0.1, 0.2, 0.3, 0.4, 0.5]), np.array([0.0, -0.1, 0.1, 0.2, 0.3]))
    frames = [DetectionFrame.from_range_bearing(T0 + 15_000_000, np.array([1.0, 2.0]),
                                                np.array([0.1, -0.2]), np.array([3, -1])),
              DetectionFrame(T0 + 25_000_000, np.zeros((0, 2)), np.zeros(0, dtype=np.int64))]
    truth = PoseSeries(st, np.stack([np.arange(5.0), np.zeros(5), np.linspace(-3, 3, 5)], 1))
    tmap = LandmarkMap(np.array([3, 4]), np.array([[1.0, 2.0], [3.0, -4.0]]))
    return InputBag(odom, frames, truth, tmap)


def test_pointcloud2_roundtrip_structured(tmp_path: Path) -> None:
    """A cloud msg_adapters builds goes through a bag (as the typestore's) and back."""
    pts = np.zeros(4, dtype=[('x', '<f4'), ('y', '<f4'), ('z', '<f4'), ('id', '<i4'),
                             ('cov_xx', '<f4')])
    pts['x'] = [1, 2, 3, 4]
    pts['id'] = [0, -1, 7, 9]
    storage.write_bag(tmp_path / 'b', [('map', T0, array_to_cloud(pts, T0, 'map'))])
    msg = next(storage.read_bag(tmp_path / 'b')).msg
    assert msg.point_step == 20 and msg.width == 4 and msg.row_step == 80
    assert [(f.name, f.offset, f.datatype) for f in msg.fields] == [
        ('x', 0, 7), ('y', 4, 7), ('z', 8, 7), ('id', 12, 5), ('cov_xx', 16, 7)]
    assert stamp_to_ns(msg.header.stamp) == T0 and msg.header.frame_id == 'map'
    back = streams.pointcloud2_array(msg)
    assert back.dtype.names == pts.dtype.names
    np.testing.assert_array_equal(back['id'], pts['id'])
    np.testing.assert_array_equal(back['x'], pts['x'])


def test_pointcloud2_rejects_malformed_cloud() -> None:
    msg = storage.to_typestore(array_to_cloud(np.zeros(2, dtype=[('x', '<f4')]), T0, 'map'))
    msg.point_step = 2
    with pytest.raises(BagError, match='PointCloud2 must be well-formed'):
        streams.pointcloud2_array(msg)


def test_to_typestore_serialises_as_the_typestore_builds() -> None:
    """Converted ROS 2 messages serialise to the bytes of the typestore's own messages."""
    ts = storage.typestore()
    T = ts.types
    stamp = T['builtin_interfaces/msg/Time'](sec=T0 // 10**9, nanosec=T0 % 10**9 + 7)
    hdr = T['std_msgs/msg/Header'](stamp=stamp, frame_id='laser')
    scan = scan_to_msg(T0 + 7, 'laser', -0.5, 0.25, [1.0, float('inf'), 2.5], 0.1, 30.0,
                       [3.0, 0.0, 1.0])
    want = T['sensor_msgs/msg/LaserScan'](
        header=hdr, angle_min=-0.5, angle_max=0.0, angle_increment=0.25, time_increment=0.0,
        scan_time=0.0, range_min=0.1, range_max=30.0,
        ranges=np.array([1.0, np.inf, 2.5], dtype=np.float32),
        intensities=np.array([3.0, 0.0, 1.0], dtype=np.float32))
    name = 'sensor_msgs/msg/LaserScan'
    assert bytes(ts.serialize_cdr(storage.to_typestore(scan), name)) == \
        bytes(ts.serialize_cdr(want, name))
    st = diagnostics.status('accelerator', '', diagnostics.WARN, 'slow', {'cycles': 12})
    got = storage.to_typestore(diagnostics.array(T0 + 7, [st]))
    kv = T['diagnostic_msgs/msg/KeyValue'](key='cycles', value='12')
    want_d = T['diagnostic_msgs/msg/DiagnosticArray'](
        header=T['std_msgs/msg/Header'](stamp=stamp, frame_id=''),
        status=[T['diagnostic_msgs/msg/DiagnosticStatus'](
            level=1, name='accelerator', message='slow', hardware_id='', values=[kv])])
    name = 'diagnostic_msgs/msg/DiagnosticArray'
    assert bytes(ts.serialize_cdr(got, name)) == bytes(ts.serialize_cdr(want_d, name))
    assert storage.to_typestore(want_d) is want_d


def test_ros_messages_are_written_as_they_are(tmp_path: Path) -> None:
    """msg_adapters' ROS 2 messages go into a bag unchanged and read back equal."""
    odom = geometry.odometry_msg(T0, 0.5, -0.25, 'map', pose=(1.0, -2.0, 0.75))
    path = geometry.path_from_poses(T0, 'map', [T0, T0 + 1], np.array([[0, 0, 0], [1, 2, 3.0]]))
    assert storage.msgtype_of(odom) == 'nav_msgs/msg/Odometry'
    storage.write_bag(tmp_path / 'b', [('odom', T0, odom), ('slam/path', T0, path)])
    got = list(storage.read_bag(tmp_path / 'b'))
    assert [m.msgtype for m in got] == ['nav_msgs/msg/Odometry', 'nav_msgs/msg/Path']
    assert got[0].msg.twist.twist.angular.z == -0.25
    assert geometry.quaternion_to_yaw(got[0].msg.pose.pose.orientation) == pytest.approx(0.75)
    assert got[1].msg.poses[1].pose.position.y == 2.0
    with pytest.raises(BagError, match='must be a ROS 2 or typestore message, not int'):
        storage.msgtype_of(3)


def test_input_bag_roundtrip(tmp_path: Path) -> None:
    data = _inputs()
    counts = streams.write_input_bag(tmp_path / 'b', data, params={'range_std': 0.1, 'v_std': 0.2})
    assert counts == {'ground_truth/landmarks': 1, 'ground_truth/odom': 5, 'odom': 5,
                      'landmarks': 2}
    assert storage.read_params(tmp_path / 'b' / 'params.yaml') == {'range_std': 0.1,
                                                                  'v_std': 0.2}
    topics = storage.bag_topics(tmp_path / 'b')
    assert topics['odom'] == ('nav_msgs/msg/Odometry', 5)
    assert topics['landmarks'] == ('sensor_msgs/msg/PointCloud2', 2)
    back = streams.read_input_bag(tmp_path / 'b')
    np.testing.assert_array_equal(back.odom.stamps, data.odom.stamps)
    np.testing.assert_array_equal(back.odom.v, data.odom.v)  # order kept at equal stamps
    np.testing.assert_array_equal(back.odom.omega, data.odom.omega)
    assert [f.stamp_ns for f in back.frames] == [f.stamp_ns for f in data.frames]
    np.testing.assert_array_equal(back.frames[0].ids, [3, -1])
    np.testing.assert_allclose(back.frames[0].ranges, [1.0, 2.0], rtol=1e-6)
    np.testing.assert_allclose(back.frames[0].bearings, [0.1, -0.2], atol=1e-6)
    assert back.frames[1].ids.size == 0
    assert back.truth is not None and back.truth_map is not None
    np.testing.assert_allclose(back.truth.poses, data.truth.poses, atol=1e-12)  # type: ignore
    np.testing.assert_array_equal(back.truth_map.ids, [3, 4])


def test_bare_mcap_read(tmp_path: Path) -> None:
    streams.write_input_bag(tmp_path / 'b', _inputs())
    mcap = next((tmp_path / 'b').glob('*.mcap'))
    back = streams.read_input_bag(mcap)
    assert len(back.odom) == 5 and len(back.frames) == 2
    assert storage.bag_topics(mcap)['odom'][1] == 5


def test_estimate_bag_roundtrip(tmp_path: Path) -> None:
    st = T0 + np.arange(3, dtype=np.int64) * 1_000_000_000
    cov = np.stack([np.diag([1.0, 2.0, 3.0]) * (k + 1) for k in range(3)])
    cov[:, 0, 2] = cov[:, 2, 0] = 0.1
    est = Estimates(PoseSeries(st, np.array([[0, 0, 0], [1, 0, 1], [2, 1, -2.0]]), cov),
                    final_map=LandmarkMap(np.array([5, 6]), np.array([[1.0, 1.0], [2.0, 2.0]]),
                                          np.stack([np.eye(2), 2 * np.eye(2)])),
                    diagnostics=[DiagnosticRecord(int(st[1]), 'accelerator', 0, 'ok',
                                                  {'emulated_cycles': '123'})])
    counts = streams.write_estimate_bag(tmp_path / 'o', est)
    assert counts == {'slam/pose': 3, 'slam/landmarks': 1, 'slam/path': 1, '/diagnostics': 1}
    back = streams.read_estimate_bag(tmp_path / 'o')
    np.testing.assert_allclose(back.poses.poses, est.poses.poses, atol=1e-12)
    np.testing.assert_allclose(back.poses.cov, cov)  # type: ignore[arg-type]
    assert back.final_map is not None and back.final_map.cov is not None
    np.testing.assert_allclose(back.final_map.cov[1], 2 * np.eye(2))
    assert back.diagnostics[0].values == {'emulated_cycles': '123'}
    assert back.map_sizes.tolist() == [2]


def test_errors(tmp_path: Path) -> None:
    with pytest.raises(BagError, match='must exist'):
        list(storage.read_bag(tmp_path / 'nope'))
    (tmp_path / 'empty').mkdir()
    with pytest.raises(BagError, match=r'must hold metadata\.yaml'):
        list(storage.read_bag(tmp_path / 'empty'))
    streams.write_input_bag(tmp_path / 'b', _inputs())
    with pytest.raises(BagError, match='must not exist yet'):
        streams.write_input_bag(tmp_path / 'b', _inputs())
    with pytest.raises(BagError, match="must have messages on 'slam/pose'"):
        streams.read_estimate_bag(tmp_path / 'b')
    with pytest.raises(BagError, match='params file must exist'):
        storage.read_params(tmp_path / 'x.yaml')
    with pytest.raises(BagError, match='log time must be >= 0'):
        with storage.BagWriter(tmp_path / 'c') as w:
            w.write('odom', -1, geometry.odometry_msg(0, 0.0, 0.0))


def test_merge_streams_stable() -> None:
    a = [('a', 1, 0), ('a', 2, 1), ('a', 2, 2)]
    b = [('b', 0, 0), ('b', 2, 1)]
    out = list(storage.merge_streams(a, b))
    assert [(t, s) for t, s, _ in out] == [('b', 0), ('a', 1), ('a', 2), ('a', 2), ('b', 2)]
