"""Fuzz the soft-core node's input callbacks with random and mutated odom / landmarks messages.

Both nodes run in-process (``node_harness``); every message goes through the real
``_on_odom`` / ``_on_landmarks`` callbacks and the offload round trip. For every message:
the callback never raises; a refused message leaves the SoftCore's full state and the
accelerator's μ, Σ bit for bit as they were; nothing is counted as ``internal_error``. After
the sequence, valid inputs are still processed, and the whole run equals a pure
SoftCore + Accelerator fed with exactly the inputs the node accepted.

``EKF_FUZZ_SCALE`` (default 1) multiplies the number of examples (e.g. 10 for a long run).
"""
from __future__ import annotations

import array
import math
import os

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from node_harness import NodePair, core_state, pure_run, spy_core
from node_inputs import PARAMS
from sensor_msgs.msg import PointCloud2, PointField

from msg_adapters.clouds import detections_to_cloud
from msg_adapters.geometry import odometry_msg

pytestmark = pytest.mark.ros

SCALE = float(os.environ.get('EKF_FUZZ_SCALE', '1'))
_S = 1_000_000_000
OVERRIDES = {**PARAMS, 'input_merge_timeout_s': 0.001, 'max_points_per_frame': 12,
             'backend': 'host', 'tentative_hits': 1, 'capacity': 40}

WEIRD = st.sampled_from([math.nan, math.inf, -math.inf, 1e38, -1e38, 3.4e38, 0.0, -0.0,
                         1e-45, 1e300])
FLOATS = st.one_of(st.floats(-20.0, 20.0), WEIRD,
                   st.floats(allow_nan=True, allow_infinity=True))


def _f32(x: float) -> np.float32:
    """x as float32, ±inf beyond its range (no overflow warning)."""
    if math.isfinite(x) and abs(x) > float(np.finfo(np.float32).max):
        return np.float32(math.copysign(math.inf, x))
    return np.float32(x)


def _examples(n: int) -> int:
    return max(1, int(n * SCALE))


class Clock:
    """Stamps that mostly move forward; sometimes repeat, glitch back once, or jump back."""

    def __init__(self, jumps: bool) -> None:
        self.t = 1000 * _S   # far from 0: jumps back are not clamped
        self.jumps = jumps

    def next(self, data: st.DataObject) -> int:
        kind = data.draw(st.integers(0, 9 if self.jumps else 7), label='dt kind')
        if kind <= 5:
            self.t += data.draw(st.integers(1, _S // 5))
        elif kind == 7:   # one message from the past (by less or more than the threshold)
            return max(0, self.t - data.draw(st.sampled_from([_S // 10, _S // 2, 2 * _S])))
        elif kind >= 8:   # the clock jumps back (a bag loop) and stays there
            self.t = max(0, self.t - data.draw(st.sampled_from([3 * _S // 2, 4 * _S, 30 * _S])))
        return self.t

    def stamp(self, data: st.DataObject, header: object) -> None:
        """Overwrite a header stamp: mostly malformed, else close to the clock."""
        # Strategy bounds must not depend on this external state: draw offsets.
        neg = data.draw(st.one_of(st.none(), st.integers(-2 ** 31, -1)))
        sec = neg if neg is not None else max(0, self.t // _S + data.draw(st.integers(-2, 2)))
        nsec = data.draw(st.one_of(st.integers(_S, 2 ** 32 - 1), st.integers(0, _S - 1)))
        header.stamp.sec, header.stamp.nanosec = sec, nsec  # type: ignore[attr-defined]


def _mutate_cloud(data: st.DataObject, msg: PointCloud2, clock: Clock) -> PointCloud2:
    kinds = data.draw(st.lists(st.sampled_from(
        ['datatype', 'rename', 'drop', 'dup', 'count', 'offset', 'truncate', 'extend', 'width',
         'height', 'point_step', 'row_step', 'poke', 'bigendian', 'stamp', 'random_bytes']),
        max_size=3), label='mutations')
    for kind in kinds:
        fields = list(msg.fields)
        i = data.draw(st.integers(0, max(0, len(fields) - 1)), label='field')
        raw = bytearray(bytes(msg.data))
        if kind == 'datatype' and fields:
            fields[i].datatype = data.draw(st.integers(0, 12))
        elif kind == 'rename' and fields:
            fields[i].name = data.draw(st.sampled_from(['x', 'y', 'z', 'id', '', 'X', 'rgb']))
        elif kind == 'drop' and fields:
            del fields[i]
        elif kind == 'dup' and fields:
            f = fields[i]
            fields.append(PointField(name=f.name, offset=f.offset, datatype=f.datatype,
                                     count=f.count))
        elif kind == 'count' and fields:
            fields[i].count = data.draw(st.integers(0, 4))
        elif kind == 'offset' and fields:
            fields[i].offset = data.draw(st.integers(0, 64))
        elif kind == 'truncate':
            raw = raw[:data.draw(st.integers(0, len(raw)))]
        elif kind == 'extend':
            raw += data.draw(st.binary(max_size=40))
        elif kind in ('width', 'height', 'point_step', 'row_step'):
            setattr(msg, kind, data.draw(st.one_of(st.integers(0, 64),
                                                   st.integers(0, 2 ** 32 - 1))))
        elif kind == 'poke' and len(raw) >= 4:
            pos = data.draw(st.integers(0, len(raw) - 4))
            raw[pos:pos + 4] = _f32(data.draw(WEIRD)).tobytes()
        elif kind == 'bigendian':
            msg.is_bigendian = not msg.is_bigendian
        elif kind == 'stamp':
            clock.stamp(data, msg.header)
        elif kind == 'random_bytes':
            raw = bytearray(data.draw(st.binary(max_size=64)))
        msg.fields = fields
        msg.data = array.array('B', bytes(raw))
    return msg


def _cloud(data: st.DataObject, clock: Clock) -> PointCloud2:
    k = data.draw(st.integers(0, 6), label='k')
    xy = data.draw(st.lists(st.tuples(st.floats(-15, 15), st.floats(-15, 15)),
                            min_size=k, max_size=k), label='xy')
    xyz = np.array([[x, y, 0.0] for x, y in xy]).reshape(k, 3)
    ids = None
    if data.draw(st.booleans(), label='has_id'):
        ids = np.array(data.draw(st.lists(st.integers(-1, 15), min_size=k, max_size=k)),
                       dtype=np.int64)
    msg = detections_to_cloud(clock.next(data), 'base_link', xyz, ids)
    return _mutate_cloud(data, msg, clock)


def _odom(data: st.DataObject, clock: Clock):
    stamp = clock.next(data)
    v = data.draw(st.one_of(st.floats(-1.0, 1.0), FLOATS), label='v')
    w = data.draw(st.one_of(st.floats(-0.5, 0.5), FLOATS), label='w')
    msg = odometry_msg(stamp, 0.0, 0.0)
    msg.twist.twist.linear.x = v
    msg.twist.twist.angular.z = w
    if data.draw(st.integers(0, 9), label='bad_stamp') == 0:
        clock.stamp(data, msg.header)
    return msg


def _fuzz(pair: NodePair, examples: int, jumps: bool) -> list[tuple]:
    log = spy_core(pair.core)
    clock = Clock(jumps)
    sc = pair.sc

    # The node is external state that every example changes: no shrinking or replay, and
    # the first failure is reported as it happened.
    failures: list[Exception] = []

    @settings(max_examples=examples, deadline=None, database=None, phases=[Phase.generate],
              suppress_health_check=list(HealthCheck))
    @given(st.data())
    def one(data: st.DataObject) -> None:
        if failures:
            return
        try:
            check(data)
        except Exception as exc:
            failures.append(exc)
            raise

    def check(data: st.DataObject) -> None:
        msg = _cloud(data, clock) if data.draw(st.booleans(), label='cloud') else \
            _odom(data, clock)
        before, acc_before = core_state(pair.core), pair.accel_state()
        rejected, accepted = sc.rejected_inputs, sc._accepted
        pending = (len(pair.requests), len(pair.replies), pair.core.outstanding)
        (sc._on_landmarks if isinstance(msg, PointCloud2) else sc._on_odom)(msg)
        pair.drain()
        assert sc.rejected_by_reason['internal_error'] == 0, sc.last_error
        assert sc.protocol_errors == 0, sc.last_error
        if sc.rejected_inputs > rejected and sc._accepted == accepted:
            after = core_state(pair.core)
            changed = [k for (k, v), (_, w) in zip(before, after, strict=True) if v != w]
            assert not changed, f'{sc.last_error}: changed {changed}, pending {pending}'
            assert pair.accel_state() == acc_before, sc.last_error

    try:
        one()
    except Exception:
        if failures:
            raise failures[0] from None
        raise
    return log


def _finish_and_compare(pair: NodePair, log: list[tuple]) -> None:
    sc = pair.sc
    pair.settle()
    # Valid inputs after the fuzz are processed.
    t = max(sc._stamp_order.last_stamp(s) or 0 for s in ('odom', 'landmarks')) + _S
    processed = sc.processed
    sc._on_odom(odometry_msg(t, 0.3, 0.05))
    sc._on_landmarks(detections_to_cloud(t + _S // 10, 'base_link',
                                         np.array([[2.0, 0.5, 0.0], [3.0, -1.0, 0.0]]),
                                         np.array([1, 2])))
    sc._on_odom(odometry_msg(t + _S // 5, 0.3, 0.05))
    pair.settle()
    assert sc.processed == processed + 3 and pair.core.idle
    assert sc.processed == pair.core.processed + sc.rejected_inputs
    assert sc.rejected_by_reason['internal_error'] == 0 and sc.protocol_errors == 0
    # The node did exactly what the pure cores do with the inputs it accepted.
    core, accel = pure_run(log, OVERRIDES)
    np.testing.assert_array_equal(pair.core.mu_v, core.mu_v)
    np.testing.assert_array_equal(pair.core.Sigma_vv, core.Sigma_vv)
    np.testing.assert_array_equal(pair.core.landmark_means, core.landmark_means)
    np.testing.assert_array_equal(pair.accelerator.mean(), accel.mean())
    np.testing.assert_array_equal(pair.accelerator.covariance(), accel.covariance())
    assert pair.core.processed == core.processed


@pytest.mark.parametrize(('reset', 'examples'), [(False, 1000), (True, 400)])
def test_fuzz_softcore_inputs(ros_domain: int, reset: bool, examples: int) -> None:
    pair = NodePair({**OVERRIDES, 'reset_on_time_jump': reset})
    try:
        log = _fuzz(pair, _examples(examples), jumps=reset)
        sc = pair.sc
        assert sc.rejected_inputs > 0 and sc._accepted > 0   # both kinds were exercised
        if reset:
            assert pair.core.restarts == [k for k, *_ in log].count('restart') > 0
        _finish_and_compare(pair, log)
    finally:
        pair.close()
