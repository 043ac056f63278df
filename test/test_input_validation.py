"""Bad input never crashes a node or corrupts state: every refusal is typed, logged, counted.

The inputs go through the nodes' real callbacks (both nodes in-process, ``node_harness``);
after each refused message the SoftCore's full state and the accelerator's μ, Σ are compared
bit for bit with their values before it.
"""
from __future__ import annotations

import array
import math
import re

import numpy as np
import pytest
from node_harness import NodePair, core_state, spy_core
from node_inputs import PARAMS, make_inputs
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Float64MultiArray

from ekf_fpga_slam.accelerator.config import AcceleratorConfig
from ekf_fpga_slam.accelerator.machine import Accelerator
from ekf_fpga_slam.errors import StampOrderError
from ekf_fpga_slam.nodes.input_guard import INPUT_REASONS, TimeJumpTracker, input_reason
from ekf_fpga_slam.nodes.merge import StampMerger
from ekf_fpga_slam.parameters import (
    SPEC_BY_NAME,
    Values,
    accelerator_config,
    initial_pose,
    softcore_config,
)
from ekf_fpga_slam.protocol import Predict, Read, Request, Reset, Status, Update
from ekf_fpga_slam.softcore.core import SoftCore
from msg_adapters import clouds
from msg_adapters.errors import (
    FieldTypeError,
    LayoutError,
    NonFiniteError,
    RangeError,
    TooManyPointsError,
    reason_of,
)
from msg_adapters.geometry import odometry_input, odometry_msg, pose_from_msg
from msg_adapters.offload import msg_to_reply, request_to_msg
from msg_adapters.stamps import ns_to_stamp

pytestmark = pytest.mark.ros

# the inputs below are about input handling, not physically consistent (the robot moves, the
# detections stay put): the known-id gate (tested on its own) would refuse them
OVERRIDES = {**PARAMS, 'input_merge_timeout_s': 0.001, 'max_points_per_frame': 20,
             'known_gate_confidence': 0.0}
_S = 1_000_000_000


@pytest.fixture
def pair(ros_domain: int):
    p = NodePair(OVERRIDES)
    yield p
    p.close()


def _cloud(stamp: int = 2 * _S, k: int = 3, ids: bool = True) -> PointCloud2:
    xyz = np.array([[1.0 + i, 0.5 * i, 0.0] for i in range(k)])
    return clouds.detections_to_cloud(stamp, 'base_link', xyz,
                                      np.arange(k) + 100 if ids else None)


def _set_float(msg: PointCloud2, point: int, field: str, value: float) -> PointCloud2:
    off = next(f.offset for f in msg.fields if f.name == field)
    data = bytearray(bytes(msg.data))
    data[point * msg.point_step + off:point * msg.point_step + off + 4] = \
        np.float32(value).tobytes()
    msg.data = array.array('B', bytes(data))
    return msg


def _field(msg: PointCloud2, name: str, **kw: object) -> PointCloud2:
    for f in msg.fields:
        if f.name == name:
            for k, v in kw.items():
                setattr(f, k, v)
    return msg


def _warm(pair: NodePair) -> None:
    """A few valid inputs so the state is not trivial (landmarks mapped, odom held)."""
    pair.sc._on_odom(odometry_msg(0, 0.5, 0.1))
    pair.sc._on_landmarks(_cloud(_S // 2))
    pair.sc._on_odom(odometry_msg(_S, 0.5, 0.1))
    pair.settle()
    assert pair.core.n_features == 3 and pair.sc.rejected_inputs == 0


def _bad_clouds() -> list[tuple[str, object, str, str]]:
    cases: list[tuple[str, object, str, str]] = []
    m = _cloud()
    m.fields = [f for f in m.fields if f.name != 'y']
    cases.append(('no y', m, 'bad_fields', r"must have a FLOAT32 field 'y'"))
    cases.append(('x FLOAT64', _field(_cloud(), 'x', datatype=PointField.FLOAT64),
                  'bad_fields', r"field 'x' must be FLOAT32, not 'FLOAT64'"))
    cases.append(('id FLOAT32', _field(_cloud(), 'id', datatype=PointField.FLOAT32),
                  'bad_fields', r"field 'id' must be INT32, not 'FLOAT32'"))
    cases.append(('x unknown datatype', _field(_cloud(), 'x', datatype=42),
                  'bad_fields', r"field 'x' must be FLOAT32, not 42"))
    cases.append(('x count 2', _field(_cloud(), 'x', count=2),
                  'bad_fields', r"field 'x' count must be 1, not 2"))
    m = _cloud()
    m.fields = [*m.fields, PointField(name='x', offset=0, datatype=PointField.FLOAT32, count=1)]
    cases.append(('repeated x', m, 'bad_fields', r"names must be unique, not repeated \['x'\]"))
    cases.append(('NaN x', _set_float(_cloud(), 1, 'x', math.nan), 'nonfinite',
                  r'points must be finite, not at indices \[1\] \(first: \[nan'))
    cases.append(('Inf z', _set_float(_cloud(), 2, 'z', math.inf), 'nonfinite',
                  r'points must be finite, not at indices \[2\]'))
    m = _cloud()
    m.data = array.array('B', bytes(m.data)[:-1])
    cases.append(('truncated', m, 'bad_layout',
                  r'data must hold row_step \* height = 48 bytes, not 47'))
    m = _cloud()
    m.data = array.array('B', bytes(m.data) + b'\0' * 16)
    cases.append(('too long', m, 'bad_layout',
                  r'data must hold row_step \* height = 48 bytes, not 64'))
    m = _cloud()
    m.width = 4
    cases.append(('width > data', m, 'bad_layout',
                  r'row_step must be >= width \* point_step = 64, not 48'))
    m = _cloud()
    m.height = 2
    cases.append(('height > data', m, 'bad_layout',
                  r'data must hold row_step \* height = 96 bytes, not 48'))
    m = _cloud()
    m.point_step = 8
    cases.append(('point_step too small', m, 'bad_layout',
                  r"field 'z' must fit in point_step = 8, its offset is 8 and size 4"))
    m = _cloud()
    m.row_step = 40
    cases.append(('row_step too small', m, 'bad_layout',
                  r'row_step must be >= width \* point_step = 48, not 40'))
    cases.append(('too many points', _cloud(k=21), 'too_many_points',
                  r'width \* height must be <= max_points_per_frame = 20, not 21 \* 1 = 21'))
    m = _cloud()
    m.header.stamp.nanosec = 1_500_000_000
    cases.append(('nanosec', m, 'bad_stamp',
                  r'stamp.nanosec must be in \[0, 1000000000\), not 1500000000'))
    m = _cloud()
    m.header.stamp.sec = -3
    cases.append(('negative sec', m, 'bad_stamp', r'stamp.sec must be >= 0, not -3'))
    bad_id = clouds.detections_to_cloud(2 * _S, 'b', np.ones((2, 3)), np.array([3, -7]))
    cases.append(('id -7', bad_id, 'out_of_range', r"field 'id' must be >= -1, not -7"))
    cases.append(('backwards', _cloud(_S // 4), 'stamp_backwards',
                  r'landmarks header.stamp must be >= the previous landmarks stamp 500000000 '
                  r'ns, not 250000000 ns'))
    cases.append(('not a cloud', 'garbage', 'invalid',
                  r'landmarks must be a sensor_msgs/msg/PointCloud2, not str'))
    return cases


@pytest.mark.parametrize(('what', 'msg', 'reason', 'match'), _bad_clouds(),
                         ids=[c[0] for c in _bad_clouds()])
def test_bad_landmarks_are_refused_counted_and_change_nothing(pair, what, msg, reason, match):
    _warm(pair)
    before, acc_before = core_state(pair.core), pair.accel_state()
    merged = len(pair.sc._merger)
    pair.sc._on_landmarks(msg)
    pair.drain()
    assert pair.sc.rejected_inputs == 1
    assert pair.sc.rejected_by_reason[reason] == 1
    assert pair.sc.last_error.startswith(f'landmarks refused ({reason}): ')
    assert re.search(match, pair.sc.last_error), pair.sc.last_error
    assert core_state(pair.core) == before
    assert pair.accel_state() == acc_before
    assert len(pair.sc._merger) == merged
    # Counted in /diagnostics and in softcore/processed; a valid frame still works.
    pair.sc._publish_health()
    diag = pair.sc._pubs['diag'].msgs[-1].status[0]
    values = {kv.key: kv.value for kv in diag.values}
    assert values[f'rejected_inputs_{reason}'] == '1' and values['rejected_inputs'] == '1'
    assert all(f'rejected_inputs_{r}' in values for r in INPUT_REASONS)
    processed = pair.sc.processed
    pair.sc._on_landmarks(_cloud(3 * _S))
    pair.settle()
    assert pair.sc.processed == processed + 1 and pair.sc.rejected_inputs == 1


@pytest.mark.parametrize(('v', 'w', 'stamp', 'reason', 'match'), [
    (math.nan, 0.0, 2 * _S, 'nonfinite', r'twist.twist.linear.x must be finite, not nan'),
    (0.1, -math.inf, 2 * _S, 'nonfinite', r'twist.twist.angular.z must be finite, not -inf'),
    (1e30, 0.0, 2 * _S, 'out_of_range',
     r'linear.x must be within \+-max_speed = 100.0 m/s, not 1e\+30'),
    (0.0, 250.0, 2 * _S, 'out_of_range',
     r'angular.z must be within \+-max_yaw_rate = 100.0 rad/s, not 250.0'),
    (0.1, 0.0, _S // 2, 'stamp_backwards',
     r'odom header.stamp must be >= the previous odom stamp 1000000000 ns, not 500000000'),
])
def test_bad_odometry_is_refused_counted_and_changes_nothing(pair, v, w, stamp, reason, match):
    _warm(pair)
    before, acc_before = core_state(pair.core), pair.accel_state()
    pair.sc._on_odom(odometry_msg(stamp, v, w))
    pair.drain()
    assert pair.sc.rejected_by_reason[reason] == 1 and pair.sc.rejected_inputs == 1
    assert re.search(match, pair.sc.last_error), pair.sc.last_error
    assert core_state(pair.core) == before and pair.accel_state() == acc_before


def test_frame_behind_the_other_stream_is_refused_by_the_core(pair):
    """Cross-topic order is the merge's job; a frame older than an input already processed
    (released by the merge timeout) is refused by the soft-core, state untouched."""
    _warm(pair)
    pair.sc._on_odom(odometry_msg(3 * _S, 0.5, 0.1))
    pair.settle()
    before, acc_before = core_state(pair.core), pair.accel_state()
    pair.sc._on_landmarks(_cloud(2 * _S))    # after the last frame, before the last odom
    pair.settle()
    assert pair.sc.rejected_by_reason['stamp_backwards'] == 1
    assert 'stamp_ns must be >= the last input stamp 3000000000, not 2000000000' in \
        pair.sc.last_error
    assert core_state(pair.core) == before and pair.accel_state() == acc_before


def test_duplicated_odometry_stamp_replaces_the_held_velocity_without_prediction(pair):
    pair.sc._on_odom(odometry_msg(0, 0.5, 0.0))
    pair.sc._on_odom(odometry_msg(_S // 10, 0.5, 0.0))
    pair.settle()
    applied = pair.accelerator.last_applied
    pair.sc._on_odom(odometry_msg(_S // 10, 2.0, 0.3))   # same stamp: replaces (v, ω)
    pair.settle()
    assert pair.sc.duplicate_stamps == 1 and pair.sc.rejected_inputs == 0
    assert pair.accelerator.last_applied == applied      # no Predict was sent
    assert pair.core._u == (2.0, 0.3)
    pair.sc._on_odom(odometry_msg(2 * _S // 10, 0.0, 0.0))
    pair.settle()
    # The interval 0.1 .. 0.2 s was predicted with the replacing (v, ω).
    cfg = Values({k: v for k, v in OVERRIDES.items() if k in SPEC_BY_NAME})
    core = SoftCore(softcore_config(cfg), epoch=1)
    accel = Accelerator(accelerator_config(cfg), *initial_pose(cfg))
    for t, v, w in ((0, 0.5, 0.0), (_S // 10, 2.0, 0.3), (2 * _S // 10, 0.0, 0.0)):
        core.on_odom(t, v, w)
        core.run_with(accel.handle)
    np.testing.assert_array_equal(pair.core.mu_v, core.mu_v)
    np.testing.assert_array_equal(pair.accelerator.covariance(), accel.covariance())


def test_duplicated_frame_stamp_is_processed(pair):
    _warm(pair)
    processed = pair.sc.processed
    applied = pair.accelerator.last_applied
    stamp = 2 * _S
    pair.sc._on_landmarks(_cloud(stamp))
    pair.sc._on_landmarks(_cloud(stamp))
    pair.sc._on_odom(odometry_msg(3 * _S, 0.0, 0.0))
    pair.settle()
    assert pair.sc.processed == processed + 3 and pair.sc.rejected_inputs == 0
    assert pair.sc.duplicate_stamps == 1
    assert pair.core.totals.frames == 3 and pair.core.last_stats is not None
    # Both frames updated the three landmarks; the second predicted nothing (dt = 0).
    assert pair.accelerator.last_applied > applied + 6


# -- time jumps ----------------------------------------------------------------------------
def _publish(pair: NodePair, inputs) -> None:
    for ev in inputs.events:
        if ev[0] == 'odom':
            pair.sc._on_odom(odometry_msg(ev[1], ev[2], ev[3]))
        else:
            pair.sc._on_landmarks(clouds.detections_to_cloud(ev[1], 'base_link', ev[2], ev[3]))
    pair.settle()


def _poses(pair: NodePair) -> list:
    return [pose_from_msg(m) for m in pair.sc._pubs['pose'].msgs]


def _tf(pair: NodePair) -> list:
    return [(m.transform.translation.x, m.transform.translation.y, m.transform.rotation.z,
             m.transform.rotation.w) for m in pair.sc._pubs['map_to_odom'].msgs]


@pytest.fixture
def looping_pair(ros_domain: int):
    p = NodePair({**OVERRIDES, 'reset_on_time_jump': True, 'time_jump_threshold_s': 0.5})
    yield p
    p.close()


def test_time_jump_with_reset_repeats_the_first_pass_exactly(looping_pair):
    pair = looping_pair
    inputs = make_inputs(n_odom=12)
    log = spy_core(pair.core)
    _publish(pair, inputs)
    first = _poses(pair)
    tf_first = _tf(pair)
    acc_first = pair.accel_state()[:3]
    map_first = pair.core.landmark_means, pair.core.landmark_ids
    assert first and pair.core.n_features > 0
    _publish(pair, inputs)                     # the bag loops: 0 .. T again
    second = _poses(pair)[len(first):]
    assert pair.sc.time_jump_resets == 1 and pair.core.restarts == 1
    assert pair.sc.rejected_inputs == 0 and pair.sc.processed == 2 * inputs.count
    assert [kind for kind, *_ in log].count('restart') == 1
    assert len(second) == len(first)
    for (t1, mu1, c1), (t2, mu2, c2) in zip(first, second, strict=True):
        assert t1 == t2
        np.testing.assert_array_equal(mu1, mu2)
        np.testing.assert_array_equal(c1, c2)
    assert _tf(pair)[len(tf_first):] == tf_first          # map -> odom restarted too
    assert pair.accel_state()[:3] == acc_first
    np.testing.assert_array_equal(pair.core.landmark_means, map_first[0])
    np.testing.assert_array_equal(pair.core.landmark_ids, map_first[1])
    assert len(pair.sc._path) <= inputs.count              # the path restarted
    pair.sc._publish_health()
    values = {kv.key: kv.value for kv in pair.sc._pubs['diag'].msgs[-1].status[0].values}
    assert values['time_jump_resets'] == '1' and values['reset_on_time_jump'] == 'true'


def test_time_jump_without_reset_refuses_the_second_pass(pair):
    inputs = make_inputs(n_odom=12)
    _publish(pair, inputs)
    before, acc_before = pair.core._mu_v.copy(), pair.accel_state()
    table = core_state(pair.core.table)
    _publish(pair, inputs)
    # Every second-pass input is refused except the last odometry message, whose stamp
    # equals the last one (a duplicate: it replaces the held (v, ω), predicts nothing).
    assert pair.sc.rejected_inputs == inputs.count - 1
    assert pair.sc.rejected_by_reason['stamp_backwards'] == inputs.count - 1
    assert pair.sc.time_jump_resets == 0 and pair.core.restarts == 0
    assert pair.sc.processed == 2 * inputs.count
    assert pair.accel_state() == acc_before and core_state(pair.core.table) == table
    np.testing.assert_array_equal(pair.core._mu_v, before)
    assert 'reset_on_time_jump is false' in pair.sc.last_error or \
        'stamp_ns must be >= the last input stamp' in pair.sc.last_error


# -- the offload channel -------------------------------------------------------------------
def _edit(msg: Float64MultiArray, label: str, values: list[float] | None = None,
          size: int | None = None, stride: int | None = None) -> Float64MultiArray:
    data = list(msg.data)
    start = 0
    for d in msg.layout.dim:
        if d.label == label:
            if values is not None:
                data[start:start + d.size] = values
                d.size = d.stride = len(values)
            if size is not None:
                d.size = size
            if stride is not None:
                d.stride = stride
            break
        start += d.size
    msg.data = array.array('d', data)
    return msg


def _next_request(pair: NodePair, op, read=()) -> Float64MultiArray:
    return request_to_msg(Request(seq=pair.accelerator.last_applied + 1,
                                  epoch=pair.core.epoch, op=op, read=read, stamp_ns=5 * _S))


def _predict() -> Predict:
    return Predict(np.zeros(3), np.eye(3), np.eye(3) * 1e-4)


@pytest.mark.parametrize(('make', 'reason', 'match'), [
    (lambda p: _edit(_next_request(p, Read()), 'op', [99.0]), 'unknown_op',
     r"'op' must be one of 1 \(PREDICT\).*not 99"),
    (lambda p: _edit(_next_request(p, _predict()), 'F', [1.0] * 8), 'bad_shape',
     r"'F' must have 9 elements"),
    (lambda p: _edit(_next_request(p, _predict()), 'Q', [math.nan] * 9), 'nonfinite',
     r"'Q' must be finite"),
    (lambda p: _edit(_next_request(p, _predict()), 'F', stride=3), 'bad_layout',
     r"'F' stride must equal its size 9, not 3"),
    (lambda p: _edit(_next_request(p, _predict()), 'Q', size=8, stride=8), 'bad_layout',
     r'sum of layout.dim sizes = 27 elements, not 28'),
    (lambda p: _next_request(p, Update(60, np.zeros(2), np.zeros((2, 3)), np.eye(2),
                                       np.eye(2))), 'index_out_of_range',
     r"'index' must be < 50, not 60"),
    (lambda p: _next_request(p, Read(), read=(3, 77)), 'index_out_of_range',
     r"'read' must hold indices < 50, not \[77\]"),
    (lambda p: _edit(_next_request(p, Read()), 'marginals', [0.5]), 'out_of_range',
     r"'marginals' must hold integers"),
])
def test_malformed_requests_are_counted_per_reason_state_untouched(pair, make, reason, match):
    _warm(pair)
    before = pair.accel_state()
    pair.acc._on_request(make(pair))
    stats = pair.acc.server.stats
    if reason == 'bad_layout':
        # seq and epoch are not readable from a message whose layout is broken: no answer.
        assert not pair.replies and stats.unanswerable == 1
        assert re.search(match, stats.last_error), stats.last_error
    else:
        reply = msg_to_reply(pair.replies.popleft())
        assert reply.status == Status.REJECTED
        assert re.search(match, reply.error), reply.error
    assert stats.malformed == 1 and stats.malformed_by_reason[reason] == 1
    assert pair.accel_state() == before
    pair.acc._publish_health()
    values = {kv.key: kv.value for kv in pair.acc._pubs['diag'].msgs[-1].status[0].values}
    assert values[f'requests_malformed_{reason}'] == '1'


def test_update_of_a_feature_not_in_the_state_is_refused_whole(pair):
    _warm(pair)
    before = pair.accel_state()
    pair.acc._on_request(_next_request(pair, Update(7, np.array([0.1, 0.0]), np.ones((2, 3)),
                                                    np.eye(2), np.eye(2) * 0.01)))
    reply = msg_to_reply(pair.replies.popleft())
    assert reply.status == Status.REJECTED and '7' in reply.error
    assert pair.accel_state()[:3] == before[:3]   # μ, Σ and the map untouched


# -- pure parts ----------------------------------------------------------------------------
def test_reasons_of_each_error_class() -> None:
    assert reason_of(NonFiniteError('x')) == 'nonfinite'
    assert reason_of(LayoutError('x')) == 'bad_layout'
    assert reason_of(TooManyPointsError('x')) == 'too_many_points'
    assert reason_of(ValueError('x')) == 'internal_error'
    assert input_reason(StampOrderError('x')) == 'stamp_backwards'
    assert input_reason(KeyError('x')) == 'internal_error'
    assert isinstance(RangeError('x'), ValueError) and issubclass(FieldTypeError, ValueError)


def test_cloud_layout_checks_come_before_reading_the_data() -> None:
    msg = _cloud(k=2)
    msg.width = 2 ** 31
    with pytest.raises(TooManyPointsError, match=r'must be <= max_points_per_frame = 100'):
        clouds.detections_from_cloud(msg, max_points=100)
    with pytest.raises(LayoutError, match=r'row_step must be >= width \* point_step'):
        clouds.detections_from_cloud(msg)
    other = _cloud(k=2)
    other.fields = [*other.fields, PointField(name='rgb', offset=99, datatype=77, count=3)]
    assert clouds.detections_from_cloud(other).xyz.shape == (2, 3)   # unused field ignored
    with pytest.raises(FieldTypeError, match=r"field 'rgb' datatype must be one of"):
        clouds.cloud_to_array(other)
    empty = clouds.detections_to_cloud(0, 's', np.zeros((0, 3)))
    assert clouds.detections_from_cloud(empty).xyz.shape == (0, 3)
    empty.data = array.array('B', b'\0')
    with pytest.raises(LayoutError, match=r'data must hold row_step \* height = 0 bytes, not 1'):
        clouds.detections_from_cloud(empty)


def test_odometry_limits() -> None:
    msg = odometry_msg(7, -3.0, 0.5)
    assert odometry_input(msg, max_speed=3.0, max_yaw_rate=0.5) == (7, -3.0, 0.5)
    with pytest.raises(RangeError, match=r'within \+-max_speed = 2.9 m/s, not -3.0'):
        odometry_input(msg, max_speed=2.9)
    msg.header.stamp = ns_to_stamp(5)
    msg.header.stamp.nanosec = 2_000_000_000
    with pytest.raises(Exception, match=r'stamp.nanosec must be in'):
        odometry_input(msg)


def test_time_jump_tracker() -> None:
    t = TimeJumpTracker(('a', 'b'), reset_on_jump=False, threshold_ns=2)
    assert t.admit('a', 10) == (0, False) and t.admit('a', 10) == (0, True)
    assert t.admit('b', 3) == (0, False)      # streams are independent
    with pytest.raises(StampOrderError, match=r'a header.stamp must be >= the previous a '
                                              r'stamp 10 ns, not 1 ns .*reset_on_time_jump '
                                              r'is false'):
        t.admit('a', 1)
    assert t.last_stamp('a') == 10 and t.jumps == 0
    r = TimeJumpTracker(('a', 'b'), reset_on_jump=True, threshold_ns=2)
    assert r.admit('a', 10) == (0, False) and r.admit('b', 11) == (0, False)
    assert r.admit('a', 0) == (1, False) and r.jumps == 1       # back 10 ns: a jump
    assert r.admit('a', 5) == (1, False)
    with pytest.raises(StampOrderError, match=r'not a clock jump: <= time_jump_threshold_s'):
        r.admit('a', 3)                                          # back 2 ns: not > 2
    assert r.admit('b', 12) == (0, False)     # far from timeline 1's newest stamp (5): stays
    assert r.admit('b', 7) == (1, False)      # within 2 ns of it: joins timeline 1
    assert (r.jumps, r.joins, r.timeline('b')) == (1, 1, 1)
    assert r.admit('b', 7) == (1, True)       # its own previous stamp is now 7


def test_stale_message_reset_then_the_other_stream_joins(looping_pair):
    pair = looping_pair
    for k in range(10):
        pair.sc._on_odom(odometry_msg(k * _S // 5, 0.4, 0.1))
        if k % 3 == 1:
            pair.sc._on_landmarks(_cloud(k * _S // 5 + _S // 50))
    pair.settle()
    t = 9 * _S // 5
    pair.sc._on_landmarks(_cloud(t - 3 * _S // 2))     # one stale frame: a jump, a reset
    pair.settle()
    assert pair.core.restarts == 1 and pair.sc.rejected_inputs == 0
    pair.sc._on_odom(odometry_msg(t + _S // 10, 0.4, 0.1))   # far from the stale frame
    pair.settle()
    assert pair.sc.rejected_by_reason['stamp_backwards'] == 1
    assert 'is from before the last clock jump' in pair.sc.last_error
    pair.sc._on_landmarks(_cloud(t + _S // 7))        # landmarks resumes: forward
    pair.sc._on_odom(odometry_msg(t + _S // 5, 0.4, 0.1))   # odometry joins the timeline
    pair.sc._on_odom(odometry_msg(t + _S // 4, 0.4, 0.1))
    pair.settle()
    assert pair.sc.rejected_inputs == 1 and pair.core.restarts == 1
    assert pair.sc._stamp_order.timeline('odom') == pair.sc._stamp_order.timeline('landmarks')
    assert pair.core.idle and pair.sc.processed == pair.core.processed + 1


def test_merge_releases_the_old_timeline_first() -> None:
    m: StampMerger[str] = StampMerger(('odom', 'landmarks'), timeout_s=10.0)
    m.push('landmarks', 900, 'old frame', 0.0)
    m.push('odom', 0, 'new odom', 0.0, timeline=1)
    # The landmarks stream has not jumped yet: its old frame goes first, the new odom waits
    # until landmarks delivers on timeline 1.
    assert m.pop_ready(0.0) == [('landmarks', 900, 'old frame')]
    assert m.pop_ready(0.0) == []
    m.push('landmarks', 50, 'new frame', 0.0, timeline=1)
    assert m.pop_ready(0.0) == [('odom', 0, 'new odom')]
    assert m.flush() == [('landmarks', 50, 'new frame')]


def test_core_restart_is_ordered_after_queued_inputs() -> None:
    cfg = Values({k: v for k, v in PARAMS.items() if k in SPEC_BY_NAME})
    inputs = make_inputs(n_odom=9)

    def run(twice: bool) -> tuple:
        core = SoftCore(softcore_config(cfg), epoch=1)
        accel = Accelerator(accelerator_config(cfg), *initial_pose(cfg))
        for rnd in range(2 if twice else 1):
            if rnd:
                core.restart()
                assert core.queued == 0
            for ev in inputs.events:
                if ev[0] == 'odom':
                    core.on_odom(ev[1], ev[2], ev[3])
                else:
                    core.on_frame(ev[1], ev[2].astype(np.float64), ev[3])
            core.run_with(accel.handle)
        return core.mu_v, core.Sigma_vv, accel.covariance(), core.restarts, core.processed

    once, twice = run(False), run(True)
    for a, b in zip(once[:3], twice[:3], strict=True):
        np.testing.assert_array_equal(a, b)
    assert (once[3], twice[3]) == (0, 1) and twice[4] == 2 * once[4]


@pytest.mark.parametrize('backend', ['emulate', 'host'])
def test_predict_overflowing_float32_is_refused_whole(backend: str) -> None:
    accel = Accelerator(AcceleratorConfig(capacity=10, backend=backend), np.zeros(3),
                        np.eye(3) * 1e-4)
    assert accel.handle(Request(1, 5, Reset(np.zeros(3), np.eye(3) * 1e-4))).ok
    before = accel.covariance().copy()
    reply = accel.handle(Request(2, 5, Predict(np.zeros(3), np.eye(3) * 1e25,
                                               np.eye(3) * 1e-4)))
    assert reply.status == Status.REJECTED
    assert 'the predicted covariance must stay below' in reply.error
    np.testing.assert_array_equal(accel.covariance(), before)
    ok = accel.handle(Request(3, 5, Predict(np.zeros(3), np.eye(3), np.eye(3) * 1e-4)))
    assert ok.ok
