"""Fuzz the offload channel: random and mutated Float64MultiArray requests and replies.

Requests go to the accelerator node's real ``_on_request``, replies to the soft-core node's
real ``_on_reply`` (both nodes in-process, ``node_harness``). Neither may raise; a request not
answered OK leaves the accelerator's μ, Σ and map bit for bit as they were; a reply the
soft-core does not consume leaves its full state as it was. Afterwards both still work: the
accelerator applies a fresh valid sequence exactly like a new one, and the soft-core finishes
its inputs exactly like the pure cores.

``EKF_FUZZ_SCALE`` (default 1) multiplies the number of examples.
"""
from __future__ import annotations

import array
import copy
import math
import os

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from node_harness import NodePair, core_state, freeze, pure_run, spy_core
from node_inputs import PARAMS
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from ekf_fpga_slam.accelerator.machine import Accelerator
from ekf_fpga_slam.models import inverse_measurement, motion_model
from ekf_fpga_slam.parameters import accelerator_config, initial_pose
from ekf_fpga_slam.protocol import (
    Augment,
    Delete,
    OpCode,
    Predict,
    Read,
    Request,
    Reset,
    Status,
    Update,
)
from msg_adapters.clouds import detections_to_cloud
from msg_adapters.geometry import odometry_msg
from msg_adapters.offload import (
    OP_FIELDS,
    REPLY_FIELDS,
    REQUEST_FIELDS,
    msg_to_reply,
    request_to_msg,
)

pytestmark = pytest.mark.ros

SCALE = float(os.environ.get('EKF_FUZZ_SCALE', '1'))
_S = 1_000_000_000
OVERRIDES = {**PARAMS, 'input_merge_timeout_s': 0.001, 'backend': 'host', 'capacity': 40}
LABELS = sorted({*REQUEST_FIELDS, *REPLY_FIELDS, *(n for f in OP_FIELDS.values() for n, _ in f),
                 'junk', ''})
#: Values the fuzz writes into messages. Finite values stay small enough that one operation
#: cannot overflow float32 (the accelerator does not yet refuse an operation whose *result*
#: overflows: see test_input_validation.py::test_predict_overflowing_float32_is_refused_whole);
#: 3.5e38 and 1e300 are finite in float64 but not in float32, and must be refused.
VALUES = st.one_of(st.integers(-3, 12).map(float), st.floats(-5.0, 5.0),
                   st.sampled_from([math.nan, math.inf, -math.inf, 3.5e38, 2.0 ** 53, -1.0,
                                    0.5, 1e300, -0.0, 1e-45]),
                   st.floats(-1e3, 1e3))


def _examples(n: int) -> int:
    return max(1, int(n * SCALE))


def _run(examples: int, body) -> None:
    """Run ``body(data)`` on ``examples`` generated cases, reporting the first failure."""
    failures: list[Exception] = []

    @settings(max_examples=examples, deadline=None, database=None, phases=[Phase.generate],
              suppress_health_check=list(HealthCheck))
    @given(st.data())
    def one(data: st.DataObject) -> None:
        if failures:
            return
        try:
            body(data)
        except Exception as exc:
            failures.append(exc)
            raise

    try:
        one()
    except Exception:
        if failures:
            raise failures[0] from None
        raise


def _random_layout(data: st.DataObject) -> Float64MultiArray:
    msg = Float64MultiArray()
    dims = data.draw(st.lists(st.tuples(st.sampled_from(LABELS), st.integers(0, 12)),
                              max_size=18), label='dims')
    msg.layout.dim = [MultiArrayDimension(label=n, size=s, stride=s) for n, s in dims]
    if data.draw(st.integers(0, 9), label='stride/offset') == 0 and dims:
        msg.layout.dim[0].stride = data.draw(st.integers(0, 2 ** 32 - 1))
        msg.layout.data_offset = data.draw(st.integers(0, 3))
    n = sum(s for _, s in dims) + data.draw(st.sampled_from([0, 0, 0, -1, 1]))
    msg.data = array.array('d', data.draw(st.lists(VALUES, min_size=max(0, n),
                                                   max_size=max(0, n))))
    return msg


#: A mutation recipe, drawn before the message it applies to (whose size may depend on the
#: nodes' state): (kind, an index reduced modulo the size, a value, a few more values).
MUTATIONS = st.lists(st.tuples(
    st.sampled_from(['value', 'value', 'size', 'label', 'drop', 'dup', 'truncate', 'extend',
                     'stride', 'offset']),
    st.integers(0, 10_000), VALUES, st.lists(VALUES, max_size=4), st.sampled_from(LABELS)),
    min_size=1, max_size=3)


def _mutate(recipe: list[tuple], msg: Float64MultiArray) -> Float64MultiArray:
    values = list(msg.data)
    dims = list(msg.layout.dim)
    for kind, k, value, more, label in recipe:
        if kind == 'value' and values:
            values[k % len(values)] = value
        elif kind == 'size' and dims:
            dims[k % len(dims)].size = k % 13
        elif kind == 'label' and dims:
            dims[k % len(dims)].label = label
        elif kind == 'drop' and dims:
            del dims[k % len(dims)]
        elif kind == 'dup' and dims:
            d = dims[k % len(dims)]
            dims.append(MultiArrayDimension(label=d.label, size=d.size, stride=d.stride))
        elif kind == 'truncate':
            values = values[:k % (len(values) + 1)]
        elif kind == 'extend':
            values += more
        elif kind == 'stride' and dims:
            dims[0].stride = k % 21
        elif kind == 'offset':
            msg.layout.data_offset = k % 3
    msg.layout.dim = dims
    msg.data = array.array('d', values)
    return msg


def _valid_ops(n: int) -> list:
    m = motion_model(np.zeros(3), 0.5, 0.1, 0.1, 0.05, 0.02)
    inv = inverse_measurement(np.zeros(3), np.array([2.0, 0.4]))
    R = np.diag([0.0025, 1e-4])
    ops = [Predict(m.mu_v, m.F, m.Q), Augment(-1, inv.landmark, inv.Gv, inv.Gz, R), Read(),
           Reset(np.zeros(3), np.eye(3) * 1e-4)]
    if n:
        ops += [Update(n - 1, np.array([0.01, -0.002]), np.ones((2, 3)) * 0.1, np.eye(2), R),
                Delete(n - 1)]
    return ops


def _warm(pair: NodePair) -> None:
    xyz = np.array([[2.0, 1.0, 0.0], [3.0, -1.0, 0.0], [1.5, -2.0, 0.0]])
    for k in range(4):
        pair.sc._on_odom(odometry_msg(k * _S // 10, 0.4, 0.1))
        pair.sc._on_landmarks(detections_to_cloud(k * _S // 10 + _S // 20, 'base_link', xyz,
                                                  np.array([5, 6, 7])))
    pair.settle()
    assert pair.core.n_features == 3


@pytest.fixture
def pair(ros_domain: int):
    p = NodePair(OVERRIDES)
    _warm(p)
    yield p
    p.close()


def _map_state(pair: NodePair) -> tuple:
    a = pair.accelerator
    return freeze(a.mean()), freeze(a.covariance()), a.n_features, freeze(a.landmarks()[0])


def test_fuzz_accelerator_requests(pair: NodePair) -> None:
    server = pair.acc.server
    assert server is not None
    epoch = pair.core.epoch + 1          # the fuzz's own soft-core epoch
    seq = [0]

    def body(data: st.DataObject) -> None:
        if data.draw(st.booleans(), label='random layout'):
            msg = _random_layout(data)
        else:
            # Draws must not depend on the accelerator's state: map them onto it.
            n = pair.accelerator.n_features
            ops = _valid_ops(n)
            op = ops[data.draw(st.integers(0, 5), label='op') % len(ops)]
            picks = data.draw(st.lists(st.integers(0, 50), max_size=3), label='read')
            read = tuple(sorted({i % n for i in picks})) if n else ()
            nxt = seq[0] + data.draw(st.sampled_from([1, 1, 1, 0, 2, -5]), label='seq')
            msg = request_to_msg(Request(seq=max(1, nxt), epoch=epoch, op=op,
                                         read=read, stamp_ns=7 * _S,
                                         marginals=data.draw(st.booleans())))
            recipe = data.draw(MUTATIONS, label='mutations')
            if data.draw(st.integers(0, 3), label='keep valid') > 0:
                msg = _mutate(recipe, msg)
        before = _map_state(pair)
        malformed = server.stats.malformed
        pair.acc._on_request(msg)
        reply = msg_to_reply(pair.replies.popleft()) if pair.replies else None
        assert not pair.replies
        if reply is None:
            assert server.stats.unanswerable > 0 and server.stats.malformed == malformed + 1
        if reply is None or reply.status != Status.OK:
            assert _map_state(pair) == before, server.stats.last_error
        if reply is not None and reply.epoch == epoch and reply.status != Status.OUT_OF_ORDER:
            seq[0] = max(seq[0], pair.accelerator.last_applied)
        if reply is not None and reply.status == Status.OK and \
                float(np.abs(pair.accelerator.covariance()).max()) > 1e15:
            # Keep the fuzzed state well inside float32 (repeated fuzzed Jacobians grow Σ).
            seq[0] = pair.accelerator.last_applied + 1
            pair.acc._on_request(request_to_msg(Request(
                seq=seq[0], epoch=epoch, op=Reset(np.zeros(3), np.eye(3) * 1e-4))))
            assert msg_to_reply(pair.replies.popleft()).status == Status.OK

    _run(_examples(650), body)
    st_ = server.stats
    assert st_.malformed > 0 and st_.applied > 0 and st_.out_of_order + st_.duplicates > 0
    # Still works: a fresh epoch's valid sequence gives what a new accelerator gives.
    cfg = pair.acc.config
    assert cfg is not None
    fresh = Accelerator(accelerator_config(cfg), *initial_pose(cfg))
    seqs = [Reset(np.zeros(3), np.eye(3) * 1e-4), *_valid_ops(0)[:2], *_valid_ops(1)[:2],
            *_valid_ops(1)[:1]]
    for i, op in enumerate(seqs, 1):
        req = Request(seq=i, epoch=epoch + 1, op=op, read=(0,) if i > 2 else (),
                      marginals=True, stamp_ns=9 * _S)
        pair.acc._on_request(request_to_msg(req))
        got = msg_to_reply(pair.replies.popleft())
        want = fresh.handle(req)
        assert got.status == want.status == Status.OK, got.error
        np.testing.assert_array_equal(got.Sigma_ff, want.Sigma_ff)
    np.testing.assert_array_equal(pair.accelerator.covariance(), fresh.covariance())
    np.testing.assert_array_equal(pair.accelerator.mean(), fresh.mean())


def test_fuzz_softcore_replies(ros_domain: int) -> None:
    pair = NodePair(OVERRIDES)
    try:
        log = spy_core(pair.core)
        _warm(pair)
        sc, core = pair.sc, pair.core
        # More inputs; the first request they cause is outstanding, its genuine reply is
        # computed by the accelerator but held back while the fuzz runs.
        sc._on_odom(odometry_msg(_S, 0.4, 0.1))
        sc._on_landmarks(detections_to_cloud(_S + _S // 20, 'base_link',
                                             np.array([[2.0, 1.0, 0.0], [4.0, 0.0, 0.0]]),
                                             np.array([5, -1])))
        sc._on_odom(odometry_msg(2 * _S, 0.4, 0.1))
        assert len(pair.requests) == 1
        pair.acc._on_request(pair.requests.popleft())
        genuine = pair.replies.popleft()
        out = core.outstanding
        assert out is not None and not pair.replies

        def body(data: st.DataObject) -> None:
            if data.draw(st.booleans(), label='random layout'):
                msg = _random_layout(data)
            else:
                recipe = data.draw(MUTATIONS, label='mutations')
                delta = data.draw(st.sampled_from([0.0, -1.0, 1.0, 3.0, 1e6]), label='seq')
                msg = _mutate_header(delta, _mutate(recipe, copy.deepcopy(genuine)))
            try:
                rep = msg_to_reply(msg)
            except ValueError:
                rep = None
            if rep is not None and (rep.seq, rep.epoch) == (out.seq, core.epoch):
                return   # a well-formed answer to the request: indistinguishable, not sent
            before = core_state(core)
            replies = core.totals.replies
            sc._on_reply(msg)
            assert core.totals.replies == replies
            assert core_state(core) == before, sc.last_error
            assert not pair.requests

        _run(_examples(650), body)
        assert sc.bad_replies > 0 and core.totals.ignored_replies + sc.protocol_errors > 0
        # The genuine reply is still consumed, and the run ends as the pure cores end it.
        sc._on_reply(genuine)
        pair.drain()
        pair.settle()
        assert core.idle and sc.rejected_inputs == 0, (
            core.outstanding, core.queued, len(pair.requests), len(pair.replies),
            sc.protocol_errors, sc.last_error, core.last_reply_kind)
        pure, accel = pure_run(log, OVERRIDES)
        np.testing.assert_array_equal(core.mu_v, pure.mu_v)
        np.testing.assert_array_equal(core.Sigma_vv, pure.Sigma_vv)
        np.testing.assert_array_equal(pair.accelerator.covariance(), accel.covariance())
    finally:
        pair.close()


def _mutate_header(delta: float, msg: Float64MultiArray) -> Float64MultiArray:
    """Add delta to seq and epoch (where the layout says they are)."""
    values = list(msg.data)
    start = 0
    for d in msg.layout.dim:
        if d.label in ('seq', 'epoch') and d.size == 1 and start < len(values):
            values[start] += delta
        start += d.size
    msg.data = array.array('d', values)
    return msg


def test_every_op_code_has_an_encoding() -> None:
    assert set(OP_FIELDS) == set(OpCode)
