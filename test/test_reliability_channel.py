"""Exactly-once offload over a lossy channel, accelerator crashes, capacity (issue 8).

An in-process channel between SoftCore and Accelerator drops, duplicates and reorders
requests and replies (seeded); the soft-core re-sends its request in flight when nothing is
left in the channel (its timeout). Every run must end bit-identical (emulate backend, float32)
to the clean run. The crash variant also throws the accelerator away at random points and
builds a new one from its checkpoint directory, with the emulate and the host backend (each
against its own clean run).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from ekf_fpga_slam.accelerator.checkpoint import CheckpointDir
from ekf_fpga_slam.accelerator.config import AcceleratorConfig
from ekf_fpga_slam.accelerator.machine import Accelerator
from ekf_fpga_slam.errors import ProtocolError
from ekf_fpga_slam.evaluation.softcore_world import config_for, make_world
from ekf_fpga_slam.protocol import Augment, Reply, Request, Status
from ekf_fpga_slam.softcore.config import SoftCoreConfig
from ekf_fpga_slam.softcore.core import SoftCore

WORLD = dict(n_landmarks=25, size=(14.0, 8.0), duration=12.0, max_range=5.0, fov=math.pi,
             seed=4)
ACCEL = AcceleratorConfig(capacity=60)


@dataclass
class Outcome:
    mu: np.ndarray
    Sigma: np.ndarray
    ids: np.ndarray
    core_mu_v: np.ndarray
    table_means: np.ndarray
    processed: int
    failed_ops: int
    core: SoftCore
    accel: Accelerator


def _world():
    return make_world(**WORLD)


def _feed(core: SoftCore, world) -> int:
    for ev in world.events:
        if ev[0] == 'odom':
            core.on_odom(ev[1], ev[2], ev[3])
        else:
            core.on_frame(ev[1], ev[2], ev[3])
    return len(world.events)


def _config() -> SoftCoreConfig:
    return config_for(WORLD)


def _new_accel(cfg: SoftCoreConfig, ckpt: Path | None = None, every: int = 0,
               backend: str = 'emulate') -> Accelerator:
    return Accelerator(dataclasses.replace(ACCEL, backend=backend), cfg.mu_v0, cfg.Sigma_vv0,
                       checkpoints=CheckpointDir(ckpt) if ckpt is not None else None,
                       checkpoint_every_ops=every)


def _outcome(core: SoftCore, accel: Accelerator) -> Outcome:
    ids, _, _ = accel.landmarks()
    return Outcome(accel.mean(), accel.covariance(), ids, core.mu_v, core.landmark_means,
                   core.processed, core.totals.failed_ops, core, accel)


def _clean_run(backend: str) -> Outcome:
    cfg = _config()
    core = SoftCore(cfg, epoch=1)
    accel = _new_accel(cfg, backend=backend)
    n = _feed(core, _world())
    core.run_with(accel.handle)
    assert core.idle and core.processed == n
    return _outcome(core, accel)


@pytest.fixture(scope='module')
def clean() -> Outcome:
    return _clean_run('emulate')


@pytest.fixture(scope='module')
def clean_host() -> Outcome:
    return _clean_run('host')


def run_lossy(seed: int, *, p_drop: float = 0.2, p_dup: float = 0.2, p_reorder: float = 0.5,
              p_early_resend: float = 0.05, ckpt: Path | None = None, p_crash: float = 0.0,
              every: int = 5, backend: str = 'emulate') -> Outcome:
    """Drive a SoftCore and an Accelerator through a lossy channel until idle."""
    rng = np.random.default_rng(seed)
    cfg = _config()
    core = SoftCore(cfg, epoch=1)
    accel = _new_accel(cfg, ckpt, every, backend)
    _feed(core, _world())
    to_accel: list[Request] = []
    to_core: list[Reply] = []

    def send(box: list, item) -> None:
        if rng.random() < p_drop:
            return
        box.append(item)
        if rng.random() < p_dup:
            box.append(item)

    def take(box: list):
        i = int(rng.integers(len(box))) if rng.random() < p_reorder else 0
        return box.pop(i)

    steps = 0
    while not core.idle or to_accel or to_core:
        steps += 1
        assert steps < 200_000, 'the lossy run does not converge'
        req = core.next_request()
        if req is not None:
            send(to_accel, req)
        if ckpt is not None and rng.random() < p_crash:
            # the accelerator process dies: its state and everything in flight is lost
            accel = _new_accel(cfg, ckpt, every, backend)
            to_accel.clear()
            to_core.clear()
            continue
        if to_accel or to_core:
            box = to_accel if (to_accel and (not to_core or rng.random() < 0.5)) else to_core
            item = take(box)
            if box is to_accel:
                send(to_core, accel.handle(item))
            else:
                core.on_reply(item)
            if core.outstanding is not None and rng.random() < p_early_resend:
                send(to_accel, core.outstanding)       # a premature timeout
        elif core.outstanding is not None:
            send(to_accel, core.outstanding)           # the request timeout
    return _outcome(core, accel)


def _assert_same(a: Outcome, b: Outcome) -> None:
    np.testing.assert_array_equal(a.mu, b.mu)
    np.testing.assert_array_equal(a.Sigma, b.Sigma)
    np.testing.assert_array_equal(a.ids, b.ids)
    np.testing.assert_array_equal(a.core_mu_v, b.core_mu_v)
    np.testing.assert_array_equal(a.table_means, b.table_means)
    assert a.processed == b.processed
    assert a.failed_ops == b.failed_ops


def test_clean_run_builds_a_map(clean: Outcome) -> None:
    assert clean.ids.size >= 10 and clean.failed_ops == 0
    assert clean.core.totals.ignored_replies == 0


@pytest.mark.parametrize('seed', range(4))
def test_lossy_channel_is_exactly_once(clean: Outcome, seed: int) -> None:
    out = run_lossy(seed)
    _assert_same(out, clean)
    t = out.core.totals
    assert t.ignored_replies > 0          # duplicates and stale replies did arrive
    assert t.replay_mismatches == 0 and t.accel_restarts == 0


@pytest.mark.parametrize(('backend', 'seed'), [('emulate', 0), ('emulate', 1), ('emulate', 2),
                                               ('host', 0), ('host', 1)])
def test_accelerator_crashes_are_recovered_from_checkpoints(
        request: pytest.FixtureRequest, tmp_path: Path, backend: str, seed: int) -> None:
    out = run_lossy(100 + seed, p_drop=0.1, p_dup=0.1, ckpt=tmp_path, p_crash=0.01, every=7,
                    backend=backend)
    _assert_same(out, request.getfixturevalue('clean_host' if backend == 'host' else 'clean'))
    t = out.core.totals
    assert t.accel_restarts > 0 and t.replayed_ops > 0 and t.replay_mismatches == 0
    # the log was trimmed to the checkpoints: it never holds much more than 3 × 7 operations
    assert out.core.log_length <= 3 * 7 + 2


def test_duplicate_of_the_last_request_gets_its_reply_with_read_blocks(clean: Outcome) -> None:
    cfg = _config()
    core = SoftCore(cfg, epoch=3)
    accel = _new_accel(cfg)
    _feed(core, _world())
    n = 0
    while (req := core.next_request()) is not None:
        rep = accel.handle(req)
        if req.read:
            again = accel.handle(req)              # the reply was lost: a resend
            assert again is rep and accel.answered_resend
            n += 1
        assert core.on_reply(rep)
        assert core.on_reply(rep) is False          # a late duplicate reply: ignored
    assert n > 0 and core.totals.ignored_replies > 0 and core.totals.failed_ops == 0
    old = accel.handle(Request(1, 3, Augment(-1, [0, 0], np.zeros((2, 3)), np.eye(2),
                                             np.eye(2))))
    assert old.status == Status.DUPLICATE and old.read == ()
    np.testing.assert_array_equal(accel.mean(), clean.mu)


def test_restart_without_the_needed_log_is_a_protocol_error(tmp_path: Path) -> None:
    cfg = SoftCoreConfig(**{**_config().__dict__, 'replay_log_limit': 3})
    core = SoftCore(cfg, epoch=5)
    accel = _new_accel(cfg)
    _feed(core, _world())
    for _ in range(10):
        req = core.next_request()
        assert req is not None
        core.on_reply(accel.handle(req))
    fresh = _new_accel(cfg)                        # restarted, no checkpoint
    req = core.next_request()
    assert req is not None
    rep = fresh.handle(req)
    assert rep.status == Status.OUT_OF_ORDER and rep.last_applied == 0
    with pytest.raises(ProtocolError, match=r're-sending needs the log to hold seq 1 on, '
                                            r'it holds 8\.\.10'):
        core.on_reply(rep)


def test_capacity_refuses_new_landmarks_and_keeps_tracking() -> None:
    world = make_world(n_landmarks=6, size=(10.0, 6.0), duration=15.0, max_range=8.0,
                       fov=2 * math.pi, unknown=False, seed=2)
    cfg = config_for({'max_range': 8.0, 'fov': 2 * math.pi}, tentative_hits=1)
    core = SoftCore(cfg, epoch=1)
    accel = Accelerator(AcceleratorConfig(capacity=3), cfg.mu_v0, cfg.Sigma_vv0)
    n = _feed(core, world)
    core.run_with(accel.handle)
    assert core.idle and core.processed == n
    assert accel.n_features == 3 and core.n_features == 3
    ids, _, _ = accel.landmarks()
    assert len(set(ids.tolist())) == 3
    assert accel.capacity_refused > 0
    assert core.totals.capacity_refused == accel.capacity_refused
    assert core.totals.failed_ops == 0 and core.totals.updates > 20
    # the three mapped landmarks are near their true positions: tracking went on
    _, xy, _ = accel.landmarks()
    truth = world.landmarks[ids]
    assert np.max(np.hypot(*(xy - truth).T)) < 0.5
