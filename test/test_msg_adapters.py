"""msg_adapters: exact round trips and typed, field-naming validation errors."""
from __future__ import annotations

import array
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from ekf_fpga_slam.models import motion_model, se2_compose, se2_inverse
from ekf_fpga_slam.protocol import (
    Augment,
    Delete,
    OpCode,
    Predict,
    Read,
    Reply,
    Request,
    Reset,
    Status,
    Update,
)
from msg_adapters import clouds, diagnostics, geometry, markers, offload
from msg_adapters.errors import FieldError, NonFiniteError, RangeError, UnknownOperationError
from msg_adapters.stamps import ns_to_stamp, stamp_to_ns

finite = st.floats(min_value=-1e12, max_value=1e12, allow_nan=False, allow_infinity=False,
                   width=64)


def arrays(*shape: int) -> st.SearchStrategy[np.ndarray]:
    return hnp.arrays(np.float64, shape, elements=finite)


indices = st.integers(min_value=0, max_value=2 ** 53 - 1)
small_indices = st.integers(min_value=0, max_value=20_000)
stamps = st.integers(min_value=0, max_value=(2 ** 31 - 1) * 10 ** 9)

operations = st.one_of(
    st.builds(Predict, arrays(3), arrays(3, 3), arrays(3, 3),
              st.floats(min_value=0.0, max_value=1e300, allow_nan=False)),
    st.builds(Update, small_indices, arrays(2), arrays(2, 3), arrays(2, 2), arrays(2, 2)),
    st.builds(Augment, st.integers(min_value=-1, max_value=2 ** 40), arrays(2), arrays(2, 3),
              arrays(2, 2), arrays(2, 2)),
    st.just(Read()),
    st.builds(Delete, small_indices),
    st.builds(Reset, arrays(3), arrays(3, 3)),
)

requests = st.builds(
    Request, seq=st.integers(min_value=1, max_value=2 ** 53 - 1), epoch=indices, op=operations,
    read=st.lists(small_indices, max_size=12).map(tuple), marginals=st.booleans(),
    stamp_ns=stamps)


def _same_op(a: object, b: object) -> None:
    assert type(a) is type(b)
    for name in ('mu_v', 'F', 'Q', 'nu', 'Hv', 'Hf', 'R', 'mu_f', 'Gv', 'Gz', 'Sigma_vv'):
        if hasattr(a, name):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    for name in ('index', 'landmark_id', 'Qf'):
        if hasattr(a, name):
            assert getattr(a, name) == getattr(b, name)


def _same_request(a: Request, b: Request) -> None:
    assert (a.seq, a.epoch, a.read, a.marginals, a.stamp_ns) == \
        (b.seq, b.epoch, b.read, b.marginals, b.stamp_ns)
    _same_op(a.op, b.op)


# -- requests ------------------------------------------------------------------------------
@settings(max_examples=150, deadline=None)
@given(requests)
def test_request_round_trip_is_exact(req: Request) -> None:
    _same_request(offload.msg_to_request(offload.request_to_msg(req)), req)


@pytest.mark.parametrize('op', [
    Predict(np.arange(3.0), np.eye(3), np.eye(3) * 0.1),
    Predict(np.arange(3.0), np.eye(3), np.eye(3) * 0.1, 2.5e-7),
    Update(4, [0.1, -0.2], np.ones((2, 3)), np.eye(2), np.eye(2) * 0.01),
    Augment(-1, [1.0, 2.0], np.ones((2, 3)), np.eye(2), np.eye(2)),
    Read(), Delete(7), Reset(np.zeros(3), np.eye(3)),
])
def test_every_operation_type_round_trips(op: object) -> None:
    req = Request(seq=3, epoch=9, op=op, read=(1, 2), marginals=True,  # type: ignore[arg-type]
                  stamp_ns=1_700_000_000_123_456_789)
    msg = offload.request_to_msg(req)
    assert msg.layout.dim[0].label == 'op'
    assert sum(d.size for d in msg.layout.dim) == len(msg.data)
    _same_request(offload.msg_to_request(msg), req)


def test_request_labels_are_self_describing() -> None:
    req = Request(seq=1, epoch=0, op=Update(2, [0, 0], np.zeros((2, 3)), np.eye(2), np.eye(2)))
    sizes = offload.field_sizes(offload.request_to_msg(req))
    assert sizes == {'op': 1, 'seq': 1, 'epoch': 1, 'stamp_sec': 1, 'stamp_nanosec': 1,
                     'marginals': 1, 'read': 0, 'index': 1, 'nu': 2, 'Hv': 6, 'Hf': 4,
                     'R': 4}


def _edit(msg: Float64MultiArray, label: str, values: list[float]) -> Float64MultiArray:
    """Replace one field's values (and size) of an offload message."""
    data = list(msg.data)
    out = Float64MultiArray()
    start = 0
    new: list[float] = []
    dims = []
    for d in msg.layout.dim:
        chunk = data[start:start + d.size]
        start += d.size
        if d.label == label:
            chunk = values
        dims.append(MultiArrayDimension(label=d.label, size=len(chunk), stride=len(chunk)))
        new.extend(chunk)
    out.layout.dim = dims
    out.data = array.array('d', new)
    return out


def _predict_msg() -> Float64MultiArray:
    return offload.request_to_msg(
        Request(seq=5, epoch=2, op=Predict(np.zeros(3), np.eye(3), np.eye(3))))


@pytest.mark.parametrize(('label', 'values', 'error', 'match'), [
    ('op', [99.0], UnknownOperationError, r"'op' must be one of 1 \(PREDICT\).*not 99"),
    ('op', [1.5], FieldError, r"'op' must hold integers"),
    ('F', [1.0] * 8, FieldError, r"'F' must have 9 elements \(shape \(3, 3\)\), not 8"),
    ('Q', [math.nan] * 9, FieldError, r"'Q' must be finite"),
    ('mu_v', [0.0, math.inf, 0.0], FieldError, r"'mu_v' must be finite"),
    ('seq', [0.0], FieldError, r"'seq' must hold integers in \[1, 2\*\*53\)"),
    ('seq', [2.0 ** 53], FieldError, r"'seq' must hold integers in \[1, 2\*\*53\)"),
    ('epoch', [-1.0], FieldError, r"'epoch' must hold integers in \[0"),
    ('read', [1.0, -2.0], FieldError, r"'read' must hold integers in \[0"),
    ('marginals', [2.0], FieldError, r"'marginals' must be 0 or 1, not 2"),
    ('stamp_nanosec', [1e9], FieldError, r"'stamp_nanosec' must be < 1000000000"),
    ('Qf', [-1e-6], FieldError, r'request Qf must be >= 0, not -1e-06'),
    ('Qf', [math.nan], FieldError, r"'Qf' must be finite"),
    ('Qf', [0.0, 0.0], FieldError, r"'Qf' must have 1 elements"),
])
def test_malformed_request_names_the_field(label: str, values: list[float],
                                           error: type[Exception], match: str) -> None:
    with pytest.raises(error, match=match):
        offload.msg_to_request(_edit(_predict_msg(), label, values))


def test_missing_and_unknown_fields_are_named() -> None:
    msg = _predict_msg()
    msg.layout.dim = [d for d in msg.layout.dim if d.label != 'Q']
    msg.data = msg.data[:-9]
    with pytest.raises(FieldError, match=r"request must have the field 'Q'"):
        offload.msg_to_request(msg)
    msg = _predict_msg()
    msg.layout.dim[-1].label = 'bogus'
    with pytest.raises(FieldError, match=r"fields must be among .* not \['bogus'\]"):
        offload.msg_to_request(msg)
    msg = _predict_msg()
    msg.layout.dim[-1].label = 'F'
    with pytest.raises(FieldError, match=r"labels must be unique, 'F' repeats"):
        offload.msg_to_request(msg)


def test_predict_without_landmark_noise_field_decodes_as_zero() -> None:
    msg = offload.request_to_msg(
        Request(seq=5, epoch=2, op=Predict(np.zeros(3), np.eye(3), np.eye(3), 1e-6)))
    assert msg.layout.dim[-1].label == 'Qf'
    msg.layout.dim = msg.layout.dim[:-1]        # an encoder from before the field existed
    msg.data = msg.data[:-1]
    op = offload.msg_to_request(msg).op
    assert isinstance(op, Predict) and op.Qf == 0.0


def test_size_mismatch_and_wrong_type_are_refused() -> None:
    msg = _predict_msg()
    msg.data.append(1.0)
    with pytest.raises(FieldError, match=r'sum of layout.dim sizes = 28 elements, not 29'):
        offload.msg_to_request(msg)
    with pytest.raises(FieldError, match=r'must be a std_msgs/msg/Float64MultiArray, not str'):
        offload.msg_to_request('hello')


def test_feature_index_range_checked_when_bound_given() -> None:
    req = Request(seq=1, epoch=0, op=Delete(5), read=(1,))
    msg = offload.request_to_msg(req)
    assert offload.msg_to_request(msg, max_index=6).op == Delete(5)
    with pytest.raises(FieldError, match=r"'index' must be < 5, not 5"):
        offload.msg_to_request(msg, max_index=5)
    msg = offload.request_to_msg(Request(seq=1, epoch=0, op=Read(), read=(1, 8)))
    with pytest.raises(FieldError, match=r"'read' must hold indices < 4, not \[8\]"):
        offload.msg_to_request(msg, max_index=4)


def test_request_header_survives_a_bad_body() -> None:
    msg = _edit(_predict_msg(), 'op', [42.0])
    assert offload.request_header(msg) == (5, 2)
    assert offload.request_header(Float64MultiArray()) is None


# -- replies -------------------------------------------------------------------------------
@st.composite
def replies(draw: st.DrawFn) -> Reply:
    k = draw(st.integers(min_value=0, max_value=6))
    marg = draw(st.booleans())
    kk = k if marg else 0
    return Reply(
        seq=draw(indices), epoch=draw(indices), accel_epoch=draw(indices),
        status=draw(st.sampled_from(list(Status))),
        error=draw(st.text(max_size=40)),
        n_features=draw(small_indices),
        mu_v=draw(arrays(3)), Sigma_vv=draw(arrays(3, 3)),
        read=tuple(draw(st.lists(small_indices, min_size=k, max_size=k))),
        ids=tuple(draw(st.lists(st.integers(min_value=-1, max_value=2 ** 40), min_size=k,
                                max_size=k))),
        mu_f=draw(arrays(k, 2)), Sigma_vf=draw(arrays(kk, 3, 2)),
        Sigma_ff=draw(arrays(kk, 2, 2)),
        new_index=draw(st.integers(min_value=-1, max_value=20_000)),
        cycles=draw(st.integers(min_value=0, max_value=2 ** 50)),
        emulated_s=draw(st.floats(min_value=0, max_value=1e6)),
        last_applied=draw(indices))


@settings(max_examples=150, deadline=None)
@given(replies())
def test_reply_round_trip_is_exact(rep: Reply) -> None:
    back = offload.msg_to_reply(offload.reply_to_msg(rep))
    for name in ('seq', 'epoch', 'accel_epoch', 'status', 'error', 'n_features', 'read', 'ids',
                 'new_index', 'cycles', 'emulated_s', 'last_applied'):
        assert getattr(back, name) == getattr(rep, name), name
    for name in ('mu_v', 'Sigma_vv', 'mu_f', 'Sigma_vf', 'Sigma_ff'):
        np.testing.assert_array_equal(getattr(back, name), getattr(rep, name))


def test_malformed_reply_names_the_field() -> None:
    rep = Reply(seq=1, epoch=1, accel_epoch=1, status=Status.OK, read=(0, 1), ids=(3, 4),
                mu_f=np.ones((2, 2)))
    msg = offload.reply_to_msg(rep)
    with pytest.raises(FieldError, match=r"'status' must be one of \[0, 1, 2, 3, 4\], not 9"):
        offload.msg_to_reply(_edit(msg, 'status', [9.0]))
    with pytest.raises(FieldError, match=r"'ids' must have 2 elements .*not 1"):
        offload.msg_to_reply(_edit(msg, 'ids', [3.0]))
    with pytest.raises(FieldError, match=r"'mu_f' must have 4 elements"):
        offload.msg_to_reply(_edit(msg, 'mu_f', [1.0, 2.0]))
    with pytest.raises(FieldError, match=r"'Sigma_vf' must have 0 or 12 elements, not 6"):
        offload.msg_to_reply(_edit(msg, 'Sigma_vf', [0.0] * 6))
    with pytest.raises(FieldError, match=r"'error' must be UTF-8"):
        offload.msg_to_reply(_edit(msg, 'error', [255.0, 254.0]))


def test_opcodes_cover_every_operation() -> None:
    assert set(offload.OP_FIELDS) == set(OpCode)


# -- stamps --------------------------------------------------------------------------------
@given(stamps)
def test_stamp_round_trip(ns: int) -> None:
    assert stamp_to_ns(ns_to_stamp(ns)) == ns


def test_stamp_refuses_negative() -> None:
    with pytest.raises(FieldError, match=r'stamp_ns must be in \[0, .*not -1'):
        ns_to_stamp(-1)


# -- point clouds --------------------------------------------------------------------------
@settings(max_examples=40, deadline=None)
@given(hnp.arrays(np.float32, st.tuples(st.integers(0, 30), st.just(3)),
                  elements=st.floats(-1e3, 1e3, width=32)),
       st.integers(-1, 1000))
def test_detections_round_trip(xyz: np.ndarray, first_id: int) -> None:
    ids = np.arange(first_id, first_id + xyz.shape[0])
    det = clouds.detections_from_cloud(clouds.detections_to_cloud(5, 'laser', xyz, ids))
    np.testing.assert_array_equal(det.xyz, xyz.astype(np.float64))
    np.testing.assert_array_equal(det.ids, ids)
    assert (det.stamp_ns, det.frame_id) == (5, 'laser')


def test_detections_without_id_field_are_unknown() -> None:
    det = clouds.detections_from_cloud(clouds.detections_to_cloud(0, 's', np.ones((3, 2))))
    np.testing.assert_array_equal(det.ids, [-1, -1, -1])
    np.testing.assert_array_equal(det.xyz[:, 2], 0.0)


def test_detections_honour_padding_and_byte_order() -> None:
    # A big-endian, padded, 2-row organised cloud with an extra field.
    dt = np.dtype({'names': ['id', 'x', 'y', 'z', 'intensity'],
                   'formats': ['>i4', '>f4', '>f4', '>f4', '>f8'],
                   'offsets': [0, 4, 8, 12, 16], 'itemsize': 32})
    pts = np.zeros(4, dtype=dt)
    pts['x'], pts['y'], pts['z'], pts['id'] = [1, 2, 3, 4], [5, 6, 7, 8], 0.5, [9, -1, 3, 4]
    msg = PointCloud2()
    msg.height, msg.width, msg.point_step, msg.row_step = 2, 2, 32, 72
    msg.is_bigendian = True
    msg.fields = [PointField(name=n, offset=dt.fields[n][1], count=1,
                             datatype={'>i4': 5, '>f4': 7, '>f8': 8}[dt[n].str])
                  for n in dt.names]
    rows = pts.tobytes()
    msg.data = array.array('B', rows[:64] + b'\0' * 8 + rows[64:] + b'\0' * 8)
    det = clouds.detections_from_cloud(msg)
    np.testing.assert_array_equal(det.xyz[:, 0], [1, 2, 3, 4])
    np.testing.assert_array_equal(det.xyz[:, 1], [5, 6, 7, 8])
    np.testing.assert_array_equal(det.ids, [9, -1, 3, 4])


def test_detection_errors_name_the_field() -> None:
    msg = clouds.detections_to_cloud(0, 's', np.ones((2, 3)), np.array([1, 2]))
    bad = clouds.array_to_cloud(np.zeros(2, dtype=[('x', 'f4'), ('y', 'f4')]), 0, 's')
    with pytest.raises(FieldError, match=r"landmarks must have a FLOAT32 field 'z'"):
        clouds.detections_from_cloud(bad)
    f64 = clouds.array_to_cloud(np.zeros(1, dtype=[('x', 'f8'), ('y', 'f4'), ('z', 'f4')]), 0, 's')
    with pytest.raises(FieldError, match=r"field 'x' must be FLOAT32, not 'FLOAT64'"):
        clouds.detections_from_cloud(f64)
    fid = clouds.array_to_cloud(np.zeros(1, dtype=[('x', 'f4'), ('y', 'f4'), ('z', 'f4'),
                                                   ('id', 'f4')]), 0, 's')
    with pytest.raises(FieldError, match=r"field 'id' must be INT32, not 'FLOAT32'"):
        clouds.detections_from_cloud(fid)
    nan = clouds.detections_to_cloud(0, 's', np.array([[1.0, 2.0, 0.0], [np.nan, 1.0, 0.0]]))
    with pytest.raises(FieldError, match=r'points must be finite, not at indices \[1\]'):
        clouds.detections_from_cloud(nan)
    low = clouds.detections_to_cloud(0, 's', np.ones((1, 3)), np.array([-5]))
    with pytest.raises(FieldError, match=r"'id' must be >= -1, not -5"):
        clouds.detections_from_cloud(low)
    msg.data = msg.data[:-1]
    with pytest.raises(FieldError, match=r'data must hold row_step \* height = 32 bytes, not 31'):
        clouds.detections_from_cloud(msg)


def test_map_cloud_round_trip_float32() -> None:
    rng = np.random.default_rng(1)
    n = 500
    ids = np.arange(n) * 3 - 1
    xy = rng.normal(size=(n, 2)) * 50
    a = rng.normal(size=(n, 2, 2))
    cov = a @ a.transpose(0, 2, 1)
    msg = clouds.map_to_cloud(7, 'map', ids, xy, cov)
    assert [f.name for f in msg.fields] == ['x', 'y', 'z', 'id', 'cov_xx', 'cov_xy', 'cov_yy']
    assert msg.point_step == 28 and msg.width == n and len(msg.data) == 28 * n
    ids2, xy2, cov2 = clouds.map_from_cloud(msg)
    np.testing.assert_array_equal(ids2, ids)
    np.testing.assert_array_equal(xy2, xy.astype(np.float32))
    np.testing.assert_allclose(cov2, cov, rtol=1e-6)
    with pytest.raises(FieldError, match=r'cov must have shape \(500, 2, 2\), not \(500, 4\)'):
        clouds.map_to_cloud(7, 'map', ids, xy, cov.reshape(n, 4))


# -- geometry ------------------------------------------------------------------------------
@given(finite, finite, st.floats(-math.pi, math.pi - 1e-9))
def test_pose_with_covariance_round_trip(x: float, y: float, yaw: float) -> None:
    cov = np.array([[1.0, 0.1, 0.2], [0.1, 2.0, 0.3], [0.2, 0.3, 3.0]])
    msg = geometry.pose_with_covariance(11, 'map', np.array([x, y, yaw]), cov)
    stamp, mu, cov2 = geometry.pose_from_msg(msg)
    assert stamp == 11 and msg.header.frame_id == 'map'
    assert (mu[0], mu[1]) == (x, y)
    assert abs(geometry.wrap_angle(mu[2] - yaw)) < 1e-12
    np.testing.assert_array_equal(cov2, cov)
    assert np.asarray(msg.pose.covariance).reshape(6, 6)[5, 5] == 3.0


@given(arrays(3).map(lambda a: np.clip(a, -100, 100)),
       arrays(3).map(lambda a: np.clip(a, -100, 100)))
def test_map_to_odom_composes_back(map_base: np.ndarray, odom_base: np.ndarray) -> None:
    t = geometry.map_to_odom(map_base, odom_base)
    back = se2_compose(t, odom_base)
    np.testing.assert_allclose(back[:2], map_base[:2], atol=1e-9)
    assert abs(geometry.wrap_angle(back[2] - map_base[2])) < 1e-9
    np.testing.assert_allclose(se2_compose(se2_inverse(odom_base), odom_base),
                               [0, 0, 0], atol=1e-9)


def test_map_to_odom_known_case() -> None:
    # Robot at (1, 0, 0) in odom, at (0, 1, pi/2) in map: odom sits at (0, 0, pi/2) - (0, 1)…
    t = geometry.map_to_odom([0.0, 1.0, math.pi / 2], [1.0, 0.0, 0.0])
    np.testing.assert_allclose(t, [0.0, 0.0, math.pi / 2], atol=1e-12)
    msg = geometry.transform_stamped(3, 'map', 'odom', t)
    assert msg.child_frame_id == 'odom' and abs(msg.transform.rotation.z - math.sqrt(0.5)) < 1e-12


def test_dead_reckon_matches_motion_model() -> None:
    p = geometry.dead_reckon(np.zeros(3), 1.0, 0.5, 2.0)
    np.testing.assert_array_equal(p, motion_model(np.zeros(3), 1.0, 0.5, 2.0).mu_v)


def test_odometry_input_and_errors() -> None:
    msg = geometry.odometry_msg(1_000_000_001, 0.5, -0.25)
    assert geometry.odometry_input(msg) == (1_000_000_001, 0.5, -0.25)
    msg.twist.twist.angular.z = math.nan
    with pytest.raises(FieldError, match=r'twist.twist.angular.z must be finite, not nan'):
        geometry.odometry_input(msg)
    msg = geometry.pose_with_covariance(0, 'map', np.zeros(3), np.eye(3))
    msg.pose.pose.orientation.w = 0.0
    with pytest.raises(FieldError, match=r'finite non-zero quaternion'):
        geometry.pose_from_msg(msg)


def test_path_append_caps_length() -> None:
    path = geometry.Path()
    path.header.frame_id = 'map'
    for k in range(5):
        geometry.append_path(path, k, [k, 0.0, 0.0], max_length=3)
    assert [p.pose.position.x for p in path.poses] == [2.0, 3.0, 4.0]
    assert path.poses[0].header.frame_id == 'map' and stamp_to_ns(path.header.stamp) == 4


@settings(max_examples=40, deadline=None)
@given(frame=st.text(alphabet='abcdefghij_/', max_size=9), k=st.integers(0, 40),
       cap=st.integers(0, 12), seed=st.integers(0, 2**31 - 1))
def test_path_buffer_cdr_is_the_message(frame: str, k: int, cap: int, seed: int) -> None:
    from nav_msgs.msg import Path
    from rclpy.serialization import deserialize_message, serialize_message
    buf = geometry.PathBuffer(frame, cap)
    rng = np.random.default_rng(seed)
    stamps = 1_700_000_000_000_000_000 + np.cumsum(rng.integers(0, 10**9, k))
    poses = rng.standard_normal((k, 3)) * 10.0
    for t, q in zip(stamps, poses, strict=True):
        buf.append(int(t), q)
    keep = slice(max(0, k - cap) if cap else 0, k)
    ref = geometry.path_from_poses(int(stamps[-1]) if k else 0, frame, stamps[keep],
                                   poses[keep])
    raw = buf.to_cdr()
    assert len(buf) == len(ref.poses) and deserialize_message(raw, Path) == ref
    assert len(raw) == len(serialize_message(ref))      # same layout (padding bytes aside)


@settings(max_examples=40, deadline=None)
@given(k=st.integers(0, 30), split=st.integers(0, 30), cap=st.integers(0, 12),
       seed=st.integers(0, 2**31 - 1))
def test_path_buffer_extend_is_append_one_by_one(k: int, split: int, cap: int,
                                                 seed: int) -> None:
    rng = np.random.default_rng(seed)
    stamps = np.cumsum(rng.integers(1, 10**9, k))
    poses = rng.standard_normal((k, 3))
    one, bulk = geometry.PathBuffer('map', cap), geometry.PathBuffer('map', cap)
    for t, q in zip(stamps, poses, strict=True):
        one.append(int(t), q)
    cut = min(split, k)
    for t, q in zip(stamps[:cut], poses[:cut], strict=True):
        bulk.append(int(t), q)
    bulk.extend(stamps[cut:], poses[cut:])           # e.g. a restored path, then more poses
    bulk.append(int(stamps[-1]) + 1 if k else 1, [0.0, 0.0, 0.0])
    one.append(int(stamps[-1]) + 1 if k else 1, [0.0, 0.0, 0.0])
    assert bulk.to_cdr() == one.to_cdr()


def test_path_buffer_clear_and_bad_length() -> None:
    buf = geometry.PathBuffer('map', 3)
    buf.append(5, [1.0, 2.0, 0.5])
    buf.clear()
    assert len(buf) == 0 and buf.to_msg().poses == []
    with pytest.raises(FieldError, match=r'max_length must be >= 0, not -1'):
        geometry.PathBuffer('map', -1)
    with pytest.raises(FieldError, match=r'poses must have the shape \(2, 3\) of the stamps'):
        buf.extend([1, 2], np.zeros((3, 3)))
    with pytest.raises(FieldError, match=r'stamp'):
        buf.extend([-1], np.zeros((1, 3)))


# -- markers and diagnostics ---------------------------------------------------------------
def test_ellipse_axes_known_cases() -> None:
    cov = np.array([[[4.0, 0.0], [0.0, 1.0]], [[1.0, 0.0], [0.0, 9.0]], [[2.0, 1.0], [1.0, 2.0]]])
    major, minor, angle = markers.ellipse_axes(cov)
    np.testing.assert_allclose(major, [2.0, 3.0, math.sqrt(3.0)])
    np.testing.assert_allclose(minor, [1.0, 1.0, 1.0])
    np.testing.assert_allclose(np.abs(angle), [0.0, math.pi / 2, math.pi / 4])


def test_markers_capped_nearest_first() -> None:
    xy = np.array([[10.0, 0.0], [1.0, 0.0], [5.0, 0.0], [2.0, 0.0]])
    sel = markers.select_nearest(xy, [0.0, 0.0], 2)
    assert sel.tolist() == [1, 3]
    assert markers.select_nearest(xy, [0.0, 0.0], 10).tolist() == [1, 3, 2, 0]
    arr = markers.landmark_markers(0, 'map', np.array([7, 8, -1, 9]), xy,
                                   np.tile(np.eye(2), (4, 1, 1)), indices=sel)
    assert len(arr.markers) == 1 + 2 * 2
    assert arr.markers[0].action == arr.markers[0].DELETEALL
    assert arr.markers[1].scale.x == pytest.approx(2 * markers.CONFIDENCE_95)
    assert [m.text for m in arr.markers if m.ns.endswith('/ids')] == ['8', '9']


def test_diagnostics_status_values() -> None:
    st_ = diagnostics.status('n: x', 'hw', diagnostics.OK, 'fine',
                             {'a': 1, 'b': 0.1, 'c': True, 'd': 'txt'})
    assert diagnostics.values(st_) == {'a': '1', 'b': '0.1', 'c': 'true', 'd': 'txt'}
    arr = diagnostics.array(5, [st_])
    assert arr.status[0].name == 'n: x' and stamp_to_ns(arr.header.stamp) == 5
    with pytest.raises(FieldError, match=r'level must be one of OK, WARN, ERROR, STALE'):
        diagnostics.status('n', 'hw', b'\x07', '', {})


def test_odom_frame_dead_reckons_held_velocities() -> None:
    f = geometry.OdomFrame('twist')
    f.add(1_000_000_000, 1.0, 0.0)
    f.add(3_000_000_000, 0.0, 0.5)
    np.testing.assert_allclose(f.pose_at(0), [0, 0, 0])
    np.testing.assert_allclose(f.pose_at(2_000_000_000), [1.0, 0, 0])
    np.testing.assert_allclose(f.pose_at(3_000_000_000), [2.0, 0, 0])
    np.testing.assert_allclose(f.pose_at(4_000_000_000), [2.0, 0, 0.5])


def test_odom_frame_takes_the_message_pose_and_holds_its_twist_between() -> None:
    """At a sample the driver's pose (not the twist's integral); between, its twist held."""
    f = geometry.OdomFrame('message')
    f.add(1_000_000_000, 1.0, 0.0, np.array([5.0, 1.0, math.pi / 2]))
    f.add(3_000_000_000, 0.0, 0.0, np.array([5.0, 9.0, 0.0]))
    np.testing.assert_allclose(f.pose_at(0), [0, 0, 0])
    np.testing.assert_allclose(f.pose_at(1_000_000_000), [5.0, 1.0, math.pi / 2])
    np.testing.assert_allclose(f.pose_at(2_000_000_000), [5.0, 2.0, math.pi / 2], atol=1e-12)
    np.testing.assert_allclose(f.pose_at(3_000_000_000), [5.0, 9.0, 0.0])


def test_odom_frame_errors() -> None:
    with pytest.raises(RangeError, match=r"odom_source must be one of \('message', 'twist'\), "
                       r"not 'gps'"):
        geometry.OdomFrame('gps')
    with pytest.raises(RangeError, match=r"odom_source 'message' needs each sample's pose"):
        geometry.OdomFrame('message').add(0, 0.0, 0.0)


def test_odometry_pose_reads_the_message_and_odom_poses_integrate() -> None:
    stamps, v, w = [0, 1_000_000_000, 2_000_000_000], [1.0, 1.0, 0.0], [0.0, 0.5, 0.0]
    poses = geometry.odom_poses(stamps, v, w)
    np.testing.assert_allclose(poses[:2], [[0, 0, 0], [1.0, 0, 0]])
    msg = geometry.odometry_msg(stamps[2], 0.0, 0.0, pose=poses[2])
    np.testing.assert_allclose(geometry.odometry_pose(msg), poses[2], atol=1e-12)
    msg.pose.pose.position.x = math.nan
    with pytest.raises(NonFiniteError, match=r'odom pose.pose.position must be finite'):
        geometry.odometry_pose(msg)


@given(st.floats(-math.pi, math.pi), st.floats(1e-3, 1e3), st.floats(-0.2, 0.2))
def test_quaternion_to_yaw_any_scale(yaw: float, scale: float, tilt: float) -> None:
    """Yaw of a scaled (not normalised) quaternion, including ones with roll."""
    q = geometry.yaw_to_quaternion(yaw)
    q.x, q.y, q.z, q.w = 0.0, 0.0, q.z * scale, q.w * scale
    assert abs(geometry.wrap_angle(geometry.quaternion_to_yaw(q) - yaw)) < 1e-9
    # a roll about the x axis after the yaw leaves the yaw unchanged
    c, s = math.cos(tilt / 2), math.sin(tilt / 2)
    z, w = math.sin(yaw / 2), math.cos(yaw / 2)
    q.x, q.y, q.z, q.w = w * s * scale, z * s * scale, z * c * scale, w * c * scale
    assert abs(geometry.wrap_angle(geometry.quaternion_to_yaw(q) - yaw)) < 1e-9


def test_quaternion_to_yaw_unnormalised_known_case() -> None:
    q = geometry.yaw_to_quaternion(0.0)
    q.x, q.y, q.z, q.w = 0.0, 0.0, 1.0, 1.0
    assert geometry.quaternion_to_yaw(q) == pytest.approx(math.pi / 2, abs=1e-15)


# -- CDR writers (msg_adapters.cdr): the bytes of the message the builder returns ----------
_frames = st.text(alphabet='abcdefghij_/ä', max_size=9)


@settings(max_examples=60, deadline=None)
@given(frame=_frames, stamp=stamps, mu=arrays(3), cov=arrays(3, 3))
def test_pose_cdr_is_the_message(frame: str, stamp: int, mu: np.ndarray,
                                 cov: np.ndarray) -> None:
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from rclpy.serialization import deserialize_message, serialize_message

    from msg_adapters import cdr
    ref = geometry.pose_with_covariance(stamp, frame, mu, cov)
    raw = cdr.pose_with_covariance_cdr(stamp, frame, mu, cov)
    assert deserialize_message(raw, PoseWithCovarianceStamped) == ref
    assert len(raw) == len(serialize_message(ref))


def test_pose_cdr_refuses_bad_shapes() -> None:
    from msg_adapters import cdr
    with pytest.raises(FieldError, match=r'must have shapes \(3,\), \(3, 3\), not \(2,\)'):
        cdr.pose_with_covariance_cdr(0, 'map', np.zeros(2), np.eye(3))
    with pytest.raises(FieldError, match='stamp_ns must be in'):
        cdr.pose_with_covariance_cdr(-1, 'map', np.zeros(3), np.eye(3))


@settings(max_examples=60, deadline=None)
@given(parent=_frames, child=_frames, stamp=stamps, pose=arrays(3), k=st.integers(0, 3))
def test_transform_cdr_is_the_message(parent: str, child: str, stamp: int, pose: np.ndarray,
                                      k: int) -> None:
    from geometry_msgs.msg import TransformStamped
    from rclpy.serialization import deserialize_message, serialize_message
    from tf2_msgs.msg import TFMessage

    from msg_adapters import cdr
    t = cdr.PlanarTransform(stamp, parent, child, tuple(pose.tolist()))
    ref = geometry.transform_stamped(stamp, parent, child, pose)
    assert t.to_msg() == ref
    assert deserialize_message(t.cdr(), TransformStamped) == ref
    assert len(t.cdr()) == len(serialize_message(ref))
    tf = TFMessage(transforms=[ref] * k)
    assert deserialize_message(cdr.tf_message_cdr([t] * k), TFMessage) == tf
    assert len(cdr.tf_message_cdr([t] * k)) == len(serialize_message(tf))


@given(value=st.integers(0, 2 ** 64 - 1))
def test_uint64_cdr_is_the_message(value: int) -> None:
    from rclpy.serialization import serialize_message
    from std_msgs.msg import UInt64

    from msg_adapters import cdr
    assert cdr.uint64_cdr(value) == serialize_message(UInt64(data=value))


def test_uint64_cdr_refuses_out_of_range() -> None:
    from msg_adapters import cdr
    with pytest.raises(FieldError, match=r'value must be in \[0, 2\*\*64\), not -1'):
        cdr.uint64_cdr(-1)


@settings(max_examples=100, deadline=None)
@given(req=requests, rep=replies())
def test_offload_cdr_is_the_message(req: Request, rep: Reply) -> None:
    from rclpy.serialization import deserialize_message, serialize_message
    for raw, ref in ((offload.request_to_cdr(req), offload.request_to_msg(req)),
                     (offload.reply_to_cdr(rep), offload.reply_to_msg(rep))):
        assert deserialize_message(raw, Float64MultiArray) == ref
        assert len(raw) == len(serialize_message(ref))


def _texts(max_size: int) -> st.SearchStrategy[str]:
    """Text a ROS string holds (valid UTF-8, a C string: no NUL)."""
    return st.text(st.characters(blacklist_categories=('Cs',), blacklist_characters='\x00'),
                   max_size=max_size)


_values = st.dictionaries(_texts(8), st.one_of(
    st.booleans(), st.integers(-2 ** 62, 2 ** 62), st.floats(allow_nan=False, width=64),
    _texts(12)), max_size=6)


@settings(max_examples=60, deadline=None)
@given(stamp=stamps, statuses=st.lists(st.tuples(
    _texts(10), _texts(10),
    st.sampled_from([diagnostics.OK, diagnostics.WARN, diagnostics.ERROR, diagnostics.STALE]),
    _texts(20), _values), max_size=3))
def test_diagnostic_array_cdr_is_the_message(stamp: int, statuses: list) -> None:
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.serialization import deserialize_message, serialize_message
    ref = diagnostics.array(stamp, [diagnostics.status(*a) for a in statuses])
    raw = diagnostics.array_cdr(stamp, statuses)
    assert deserialize_message(raw, DiagnosticArray) == ref
    assert len(raw) == len(serialize_message(ref))


def test_diagnostic_array_cdr_refuses_a_bad_level() -> None:
    with pytest.raises(FieldError, match="level must be one of OK, WARN, ERROR, STALE, not b'"):
        diagnostics.array_cdr(0, [('n', 'hw', b'\x07', 'm', {})])
