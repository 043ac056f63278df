"""SoftCore state machine: protocol flow, known ids against ReferenceEkf, replies, landmarks."""
from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from ekf_fpga_slam.accelerator.config import AcceleratorConfig
from ekf_fpga_slam.accelerator.machine import Accelerator
from ekf_fpga_slam.errors import (
    ConfigError,
    DesyncError,
    ModelError,
    ProtocolError,
    StampOrderError,
    StateError,
)
from ekf_fpga_slam.evaluation.softcore_world import config_for, drive, make_world
from ekf_fpga_slam.models import OdometryPeriod, SensorPose, measurement_model
from ekf_fpga_slam.protocol import (
    Augment,
    Delete,
    Predict,
    Read,
    Reply,
    Reset,
    Status,
    Update,
)
from ekf_fpga_slam.reference import ReferenceAccelerator, ReferenceEkf
from ekf_fpga_slam.softcore.config import SoftCoreConfig
from ekf_fpga_slam.softcore.core import SoftCore

NOISE = dict(range_std=0.05, bearing_std=0.01, v_std=0.05, omega_std=0.02)
SENSOR = SensorPose(0.2, -0.1, 0.05)


def cfg(**over):
    return SoftCoreConfig(**{**NOISE, **over})


def xyz_of(z):
    z = np.atleast_2d(z)
    return np.stack([z[:, 0] * np.cos(z[:, 1]), z[:, 0] * np.sin(z[:, 1]), np.zeros(len(z))], 1)


# -- configuration ------------------------------------------------------------------------
@pytest.mark.parametrize(('field', 'value', 'match'), [
    ('range_std', 0.0, 'range_std must be > 0'),
    ('bearing_std', -1.0, 'bearing_std must be > 0'),
    ('v_std', -0.1, 'v_std must be >= 0'),
    ('omega_std', math.nan, 'omega_std must be finite'),
    ('init_pos_std', -1.0, 'init_pos_std must be >= 0'),
    ('gate_confidence', 1.0, r'gate_confidence must be in \(0, 1\)'),
    ('new_landmark_confidence', 0.9, 'new_landmark_confidence must be in'),
    ('tentative_hits', 0, 'tentative_hits must be >= 1'),
    ('tentative_hits', 2.0, 'tentative_hits must be an integer'),
    ('tentative_window', 1, 'tentative_window must be >= tentative_hits'),
    ('delete_misses', -1, 'delete_misses must be >= 0'),
    ('max_range', 0.0, 'max_range must be > 0'),
    ('fov', 7.0, 'fov must be in'),
    ('view_margin', math.inf, 'view_margin must be finite'),
    ('use_jcbb', 1, 'use_jcbb must be a bool'),
    ('jcbb_max_nodes', 0, 'jcbb_max_nodes must be >= 1'),
    ('start', 'warm', "start must be 'auto', 'reset' or 'resume'"),
    ('sensor', (0, 0, 0), 'sensor must be a SensorPose'),
])
def test_config_rejects_each_bad_field(field, value, match):
    with pytest.raises(ConfigError, match=match):
        cfg(**{field: value})


def test_config_defaults_and_derived_values():
    c = cfg(init_x=1.0, init_yaw=0.5, init_pos_std=0.1, max_range=8.0)
    assert c.gate_confidence == 0.99
    np.testing.assert_allclose(c.R, np.diag([0.05 ** 2, 0.01 ** 2]))
    np.testing.assert_allclose(c.mu_v0, [1.0, 0.0, 0.5])
    np.testing.assert_allclose(np.diag(c.Sigma_vv0), [0.01, 0.01, 1e-6])
    assert c.cell == 4.0
    with pytest.raises(ConfigError, match='epoch must be an integer >= 0'):
        SoftCore(c, epoch=-3)


# -- known ids against the textbook filter --------------------------------------------------
def textbook(world, config):
    """The same semantics written directly on ReferenceEkf's front end."""
    e = ReferenceEkf(config.mu_v0, config.Sigma_vv0)
    t_pred, u, index = None, (0.0, 0.0), {}
    period = OdometryPeriod()
    poses = []
    for ev in world.events:
        t = ev[1]
        if t_pred is not None and t > t_pred:
            dt = (t - t_pred) * 1e-9
            e.predict(u[0], u[1], dt, config.v_std, config.omega_std, period.period(dt))
        t_pred = t
        if ev[0] == 'odom':
            u = (ev[2], ev[3])
            period.observe(t)
            continue
        z = np.stack([np.hypot(ev[2][:, 0], ev[2][:, 1]), np.arctan2(ev[2][:, 1], ev[2][:, 0])], 1)
        new = []
        for j, lid in enumerate(ev[4].tolist()):
            if lid < 0:
                continue
            if lid in index:
                e.update(index[lid], z[j], config.R, config.sensor)
            else:
                new.append((j, lid))
        for j, lid in new:
            index[lid] = e.augment(z[j], config.R, lid, config.sensor)
        poses.append(e.mu_v)
    return e, poses


def test_known_ids_match_reference_ekf_exactly():
    kw = dict(n_landmarks=25, size=(14.0, 8.0), duration=12.0, seed=3, sensor=SENSOR)
    world = make_world(**kw, unknown=False)
    # the textbook: no gate, Jacobians at the latest estimates
    config = config_for(kw, sensor=SENSOR, known_gate_confidence=0.0,
                        observability_constrained=False)
    run = drive(world, config, known_ids=True, drop_clutter=True, fast=False)
    e, _ = textbook(world, config)
    assert run.core.n_features == e.n_features > 5
    np.testing.assert_allclose(run.handler.ekf.mu, e.mu, atol=1e-9)
    np.testing.assert_allclose(run.handler.ekf.Sigma, e.Sigma, atol=1e-9)
    np.testing.assert_allclose(run.core.mu_v, e.mu_v, atol=1e-9)
    np.testing.assert_allclose(run.core.Sigma_vv, e.Sigma[:3, :3], atol=1e-12)
    assert list(run.core.landmark_ids) == e.ids
    # The soft-core's copy of the means is what the accelerator returned for read landmarks.
    seen = run.core.landmark_means
    assert np.max(np.abs(seen - e.mu[3:].reshape(-1, 2))) < 0.5
    assert run.core.processed == len(world.events)
    assert run.core.idle


def test_one_round_trip_per_update_no_reads_with_known_ids():
    kw = dict(n_landmarks=20, size=(12.0, 8.0), duration=6.0, seed=5)
    world = make_world(**kw, unknown=False)
    run = drive(world, config_for(kw), known_ids=True)
    ops = [type(r.op) for r in run.handler.requests]
    assert ops[0] is Reset
    assert Read not in ops
    frames = [ev for ev in world.events if ev[0] == 'frame']
    n_obs = sum(len(ev[4]) for ev in frames)
    assert ops.count(Update) + ops.count(Augment) == n_obs
    # Each update request reads the landmark of the next update of its frame.
    reqs = run.handler.requests
    for a, b in itertools.pairwise(reqs):
        if isinstance(a.op, Update) and isinstance(b.op, Update):
            assert a.read == (b.op.index,)


# -- timing semantics -------------------------------------------------------------------------
def test_odometry_is_held_until_the_next_input_and_dt_zero_predicts_nothing():
    h = ReferenceAccelerator(np.zeros(3), np.diag([1e-6, 1e-6, 1e-6]))
    c = cfg(init_pos_std=0.001)
    core = SoftCore(c, epoch=7)
    core.on_odom(1_000_000_000, 1.0, 0.0)
    core.on_odom(1_000_000_000, 2.0, 0.5)          # same stamp: replaces the held sample
    core.on_frame(1_000_000_000, np.zeros((0, 3)))  # dt = 0: nothing to predict
    core.on_odom(2_000_000_000, 0.0, 0.0)           # predicts 1 s with (2.0, 0.5)
    core.on_frame(2_000_000_000, np.zeros((0, 3)))
    core.on_frame(2_500_000_000, np.zeros((0, 3)))  # predicts 0.5 s with (0, 0)
    core.run_with(h)
    preds = [r for r in h.requests if isinstance(r.op, Predict)]
    assert len(preds) == 2
    r, w = 2.0 / 0.5, 0.5
    np.testing.assert_allclose(preds[0].op.mu_v, [r * math.sin(w), r * (1 - math.cos(w)), w],
                               atol=1e-12)
    np.testing.assert_allclose(preds[1].op.mu_v, preds[0].op.mu_v, atol=1e-15)
    assert preds[0].stamp_ns == 2_000_000_000
    assert core.processed == 6
    assert core.stamp_ns == 2_500_000_000
    np.testing.assert_allclose(core.mu_v, preds[0].op.mu_v)
    assert core.Sigma_vv[2, 2] > 1e-6  # Q was added


def test_backwards_stamp_is_rejected_and_state_untouched():
    core = SoftCore(cfg(), epoch=1)
    core.on_odom(5, 0.1, 0.0)
    with pytest.raises(StampOrderError, match='stamp_ns must be >= the last input stamp 5, not 4'):
        core.on_frame(4, np.zeros((0, 3)))
    with pytest.raises(StampOrderError, match='not 3'):
        core.on_odom(3, 0.1, 0.0)
    assert core.queued == 1
    with pytest.raises(StateError, match='stamp_ns must be >= 0'):
        core.on_odom(-1, 0.0, 0.0)
    with pytest.raises(ModelError, match='v and omega must be finite'):
        core.on_odom(6, math.inf, 0.0)
    with pytest.raises(StateError, match=r'xyz must have shape \(k, 3\)'):
        core.on_frame(6, np.zeros((2, 4)))
    with pytest.raises(StateError, match='ids must be >= -1'):
        core.on_frame(6, np.ones((1, 3)), np.array([-2]))
    with pytest.raises(StateError, match=r'ids must be integers of shape \(1,\)'):
        core.on_frame(6, np.ones((1, 3)), np.array([0.5]))
    assert core.queued == 1


# -- the asynchronous driver interface --------------------------------------------------------
def test_async_flow_and_reply_validation():
    h = ReferenceAccelerator(np.zeros(3), np.diag([1e-6, 1e-6, 1e-6]))
    core = SoftCore(cfg(), epoch=11)
    core.on_odom(0, 1.0, 0.1)
    core.on_odom(100_000_000, 1.0, 0.1)
    req = core.next_request()
    assert isinstance(req.op, Reset) and req.seq == 1 and req.epoch == 11
    assert core.next_request() is None          # waiting for the reply
    assert core.outstanding is req              # for a re-send
    rep = h(req)
    stale = Reply(rep.seq, 99, 0, Status.OK, mu_v=rep.mu_v, Sigma_vv=rep.Sigma_vv)
    assert core.on_reply(stale) is False        # another session's reply: ignored
    future = Reply(5, 11, 0, Status.OK)
    with pytest.raises(ProtocolError, match='reply seq must answer the request sent'):
        core.on_reply(future)
    assert core.on_reply(rep) is True
    assert core.on_reply(rep) is False          # late duplicate: ignored
    assert core.totals.ignored_replies == 2
    req2 = core.next_request()
    assert isinstance(req2.op, Predict) and req2.seq == 2
    assert core.processed == 1                  # the first odometry needed no request
    bad = Reply(2, 11, 0, Status.OK, read=(0,), ids=(0,), mu_f=np.zeros((1, 2)))
    with pytest.raises(ProtocolError, match=r'reply read must be \(\)'):
        core.on_reply(bad)
    assert core.outstanding is req2             # refused once: still in flight
    assert core.on_reply(h(req2))
    assert core.next_request() is None and core.idle and core.processed == 2


def test_a_contradiction_repeated_after_a_resend_stops_sending_until_resync():
    acc = Accelerator(AcceleratorConfig(precision='float64'), np.zeros(3), np.diag([1e-6] * 3))
    core = SoftCore(cfg(), epoch=11)
    core.on_frame(0, xyz_of([[2.0, 0.1], [3.0, -0.2]]), np.array([4, 9]))
    core.run_with(acc.handle)
    assert core.n_features == 2
    core.on_odom(100_000_000, 1.0, 0.1)
    core.on_odom(200_000_000, 1.0, 0.1)
    req = core.next_request()
    assert req is not None
    wrong_n = Reply(req.seq, 11, 0, Status.OK, n_features=3)
    with pytest.raises(ProtocolError, match='reply n_features must be 2 after Predict, not 3'):
        core.on_reply(wrong_n)
    assert core.outstanding is req and not core.desynchronised
    with pytest.raises(DesyncError, match=rf'request {req.seq} \(epoch 11, Predict\) answered '
                                          r'OK .* 2 contradicting replies\): reply n_features'):
        core.on_reply(wrong_n)                  # the resend was answered the same way
    assert core.outstanding is None and core.next_request() is None
    assert 'n_features must be 2' in core.desynchronised
    # re-synchronise from the accelerator: a new epoch reads back its pose and landmarks
    assert core.resync(epoch=12) == 12 and core.epoch == 12 and not core.desynchronised
    first = core.next_request()
    assert first is not None and first.epoch == 12 and first.seq == 1
    assert isinstance(first.op, Read) and first.read == ()
    core.on_reply(acc.handle(first))
    core.run_with(acc.handle)
    assert core.idle and core.totals.resyncs == 1
    assert core.processed == 3                  # the abandoned odometry counts as processed
    assert acc.epoch == 12 and core.n_features == acc.n_features == 2
    np.testing.assert_array_equal(core.landmark_ids, acc.landmarks()[0])
    np.testing.assert_array_equal(core.mu_v, acc.pose()[0])
    with pytest.raises(ConfigError, match='epoch must be an integer >= 0 other than 12'):
        core.resync(epoch=12)


def test_reply_before_request_was_handed_out_is_an_error():
    core = SoftCore(cfg(), epoch=2)
    with pytest.raises(ProtocolError, match=r'reply seq must answer the request sent \(none\)'):
        core.on_reply(Reply(1, 2, 0, Status.OK))


def test_failed_reset_raises_and_failed_update_is_counted():
    h = ReferenceAccelerator(np.zeros(3), np.diag([1e-6] * 3))
    core = SoftCore(cfg(), epoch=3)
    h.fail_next = Status.REJECTED
    with pytest.raises(ProtocolError, match='Reset must be applied, not answered REJECTED'):
        core.run_with(h)
    h = ReferenceAccelerator(np.zeros(3), np.diag([1e-6] * 3))
    core = SoftCore(cfg(), epoch=4)
    core.on_frame(0, xyz_of([[2.0, 0.1], [3.0, -0.2]]), np.array([4, 9]))
    core.on_frame(1, xyz_of([[2.0, 0.1], [3.0, -0.2]]), np.array([4, 9]))
    core.run_with(h)
    assert core.n_features == 2
    core.on_frame(2, xyz_of([[2.0, 0.1], [3.0, -0.2]]), np.array([4, 9]))
    req = core.next_request()
    assert isinstance(req.op, Predict) and req.read == (0, 1)
    while not isinstance(req.op, Update):
        core.on_reply(h(req))
        req = core.next_request()
    h.fail_next = Status.REJECTED
    core.on_reply(h(req))
    core.run_with(h)
    assert core.last_stats.failed_ops == 1 and core.last_stats.updates == 1
    assert core.totals.failed_ops == 1
    # The failed update left no hole: the next update of the frame still used fresh data.
    assert core.idle


def test_resume_takes_over_the_accelerator_map():
    kw = dict(n_landmarks=15, size=(10.0, 6.0), duration=5.0, seed=2)
    world = make_world(**kw, unknown=False)
    config = config_for(kw)
    run = drive(world, config, known_ids=True)
    core2 = SoftCore(config_for(kw, start='resume'), epoch=2)
    core2.run_with(run.handler)
    assert core2.n_features == run.core.n_features > 0
    assert list(core2.landmark_ids) == list(run.core.landmark_ids)
    np.testing.assert_allclose(core2.landmark_means, run.handler.ekf.mu[3:].reshape(-1, 2))
    np.testing.assert_allclose(core2.mu_v, run.handler.ekf.mu_v)


# -- landmarks: mixed frames, wrap, deletion --------------------------------------------------
def still_frames(core, h, zs, ids, t0=0, n=1):
    for k in range(n):
        core.on_frame(t0 + k, xyz_of(zs), np.asarray(ids))
        core.run_with(h)


def test_mixed_frame_known_and_unknown_ids():
    h = ReferenceAccelerator(np.zeros(3), np.diag([1e-6] * 3))
    core = SoftCore(cfg(tentative_hits=2), epoch=5)
    zs = [[2.0, 0.3], [3.0, -0.4], [4.0, 1.0]]
    still_frames(core, h, zs, [7, -1, -1], n=1)
    assert core.n_features == 1 and len(core.tentative) == 2
    assert core.last_stats.tentative_created == 2
    still_frames(core, h, zs, [7, -1, -1], t0=1, n=1)
    assert core.n_features == 3 and len(core.tentative) == 0
    assert list(core.landmark_ids) == [7, -1, -1]
    still_frames(core, h, zs, [7, -1, -1], t0=2, n=3)
    s = core.last_stats
    assert (s.associated, s.updates, s.new_landmarks, s.rejected) == (2, 3, 0, 0)
    assert core.n_features == 3
    assert {p.index for p in core.last_pairs} == {0, 1, 2}
    # The unknown detection of the landmark a known id claims in this frame is not a new one.
    still_frames(core, h, [[2.0, 0.3], [2.01, 0.301]], [7, -1], t0=5)
    assert core.last_stats.rejected == 1 and core.n_features == 3


def test_landmark_behind_the_robot_is_not_duplicated():
    h = ReferenceAccelerator(np.zeros(3), np.diag([1e-6] * 3))
    core = SoftCore(cfg(tentative_hits=1), epoch=6)
    for k in range(10):
        b = math.pi - 0.004 if k % 2 else -math.pi + 0.004
        still_frames(core, h, [[3.0, b]], [-1], t0=k)
    assert core.n_features == 1
    assert core.totals.associated == 9


def test_duplicate_known_ids_in_a_frame_are_rejected():
    # every detection of a repeated id is refused (association.repeated_ids): not the first
    h = ReferenceAccelerator(np.zeros(3), np.diag([1e-6] * 3))
    core = SoftCore(cfg(), epoch=8)
    still_frames(core, h, [[2.0, 0.1], [2.1, 0.1], [3.0, -0.2]], [3, 3, 4])
    assert core.n_features == 1 and list(core.landmark_ids) == [4]
    assert core.last_stats.rejected == 2


def test_deletion_compacts_like_the_store():
    h = ReferenceAccelerator(np.zeros(3), np.diag([1e-6] * 3))
    core = SoftCore(cfg(tentative_hits=1, delete_misses=3, max_range=10.0, fov=math.pi),
                    epoch=9)
    zs = [[2.0, 0.5], [3.0, -0.5], [4.0, 0.0], [5.0, 1.0]]
    still_frames(core, h, zs, [-1, 12, -1, -1])
    assert list(core.landmark_ids) == [12, -1, -1, -1]   # known ids are augmented first
    before = core.landmark_means.copy()
    # Landmark 0 (unknown id) and landmark 1 (known id) vanish; known ids are kept by default.
    still_frames(core, h, zs[2:], [-1, -1], t0=1, n=2)
    assert core.n_features == 4 and core.totals.deleted == 0
    still_frames(core, h, zs[2:], [-1, -1], t0=3)
    assert core.last_stats.deleted == 1 and core.n_features == 3
    dels = [r.op.index for r in h.requests if isinstance(r.op, Delete)]
    assert dels == [1]
    # The store moved its last landmark into slot 1: the soft-core's maps follow.
    assert list(core.landmark_ids) == list(h.ekf.ids) == [12, -1, -1]
    np.testing.assert_allclose(core.landmark_means[1], before[3], atol=0.05)
    np.testing.assert_allclose(core.landmark_means, h.ekf.mu[3:].reshape(-1, 2), atol=1e-6)
    still_frames(core, h, [zs[1], *zs[2:]], [12, -1, -1], t0=4, n=2)
    assert core.n_features == 3 and core.last_stats.associated == 2


def test_deletion_of_known_ids_when_asked_and_reaugment():
    h = ReferenceAccelerator(np.zeros(3), np.diag([1e-6] * 3))
    core = SoftCore(cfg(delete_misses=2, delete_known=True, max_range=10.0), epoch=10)
    still_frames(core, h, [[2.0, 0.5], [3.0, -0.5]], [1, 2])
    still_frames(core, h, [[3.0, -0.5]], [2], t0=1, n=2)
    assert list(core.landmark_ids) == [2]
    still_frames(core, h, [[2.0, 0.5], [3.0, -0.5]], [1, 2], t0=3)
    assert list(core.landmark_ids) == [2, 1] == list(h.ekf.ids)


def test_unknown_ids_are_associated_with_the_right_landmarks():
    kw = dict(n_landmarks=30, size=(16.0, 8.0), duration=15.0, seed=4)
    world = make_world(**kw)
    run = drive(world, config_for(kw, tentative_hits=1))
    # Each estimate sits on its own true landmark.
    est = run.handler.ekf.mu[3:].reshape(-1, 2)
    d = np.linalg.norm(world.landmarks[:, None, :] - est[None], axis=2)
    nearest = d.argmin(axis=0)
    assert len(set(nearest.tolist())) == est.shape[0]     # no two estimates on one landmark
    assert np.all(d.min(axis=0) < 0.3)
    assert set(run.handler.ekf.ids) == {-1}
    assert run.core.totals.associated > 10 * est.shape[0]


def test_update_carries_the_models_innovation_and_jacobians():
    # The soft-core's Update carries ν and the Jacobians of models.measurement_model.
    h = ReferenceAccelerator(np.zeros(3), np.diag([1e-6] * 3))
    core = SoftCore(cfg(sensor=SENSOR), epoch=12)
    still_frames(core, h, [[2.0, 0.5]], [5])
    core.on_odom(10, 0.5, 0.1)
    core.on_frame(500_000_010, xyz_of([[1.9, 0.55]]), np.array([5]))
    core.run_with(h)
    upd = [r for r in h.requests if isinstance(r.op, Update)][-1]
    pred = [r for r in h.requests if isinstance(r.op, Predict)][-1]
    aug = [r for r in h.requests if isinstance(r.op, Augment)]
    assert len(aug) == 1                    # no update since: μ_f is still the augmented one
    mm = measurement_model(pred.op.mu_v, aug[0].op.mu_f, SENSOR)
    np.testing.assert_allclose(upd.op.Hv, mm.Hv, atol=1e-12)
    np.testing.assert_allclose(upd.op.Hf, mm.Hf, atol=1e-12)
    np.testing.assert_allclose(upd.op.R, np.diag([0.05 ** 2, 0.01 ** 2]))
    np.testing.assert_allclose(upd.op.nu, [1.9 - mm.z[0], 0.55 - mm.z[1]], atol=1e-12)



def test_drop_oldest_bounds_the_queue_and_counts_as_processed():
    core = SoftCore(cfg(), epoch=5)
    for k in range(4):
        core.on_odom(k * 100_000_000, 1.0, 0.0)
    assert core.queued == 4
    assert core.drop_oldest() and core.queued == 3
    assert core.processed == 1 and core.totals.dropped_inputs == 1
    acc = Accelerator(AcceleratorConfig(precision='float64'), np.zeros(3), np.diag([1e-6] * 3))
    core.run_with(acc.handle)
    assert core.idle and core.processed == 4
    assert not core.drop_oldest()
