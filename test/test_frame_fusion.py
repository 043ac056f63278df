"""One covariance pass per frame: the host store's stacked downdates and the server's inputs."""
from __future__ import annotations

import math

import numpy as np
import pytest

from ekf_fpga_slam.accelerator.config import AcceleratorConfig
from ekf_fpga_slam.accelerator.host import FRAME_FUSE, HostBackend, HostStore
from ekf_fpga_slam.accelerator.machine import Accelerator
from ekf_fpga_slam.accelerator.server import OffloadServer
from ekf_fpga_slam.bench.scenario import Scenario
from ekf_fpga_slam.protocol import Request, Update

#: float32 rounding: the per-update path's own distance to the float64 reference reaches
#: 3.7e-6 max|Σ| (31 ε₃₂) on the study's worlds; fused and per-update must agree that well
F32_REL = 64 * float(np.finfo(np.float32).eps)


@pytest.mark.parametrize('dtype', ['float32', 'float64'])
@pytest.mark.parametrize('per_frame', [4, 16])
def test_fused_frames_match_the_per_update_passes(dtype: str, per_frame: int) -> None:
    sc = Scenario(seed=5, landmarks=60, per_frame=per_frame, delete_every=9)
    kw = dict(mu_v=sc.ref.mu_v, Sigma_vv=sc.ref.Sigma[:3, :3], panel_rows=8)
    seq = HostStore(60, dtype, fuse=1, **kw)          # type: ignore[arg-type]
    fused = HostStore(60, dtype, fuse=FRAME_FUSE, **kw)  # type: ignore[arg-type]
    want_passes = 0
    for ops in sc.frames(40):
        before = fused.passes
        for op in ops:
            seq.apply(op)
            fused.apply(op)
        fused.flush()
        ups = sum(isinstance(op, Update) for op in ops)
        # a delete flushes what is pending first: at most one more pass
        assert fused.passes - before <= math.ceil(ups / FRAME_FUSE) + 1
        want_passes += math.ceil(ups / FRAME_FUSE)
        scale = np.abs(sc.ref.Sigma).max()
        rel = F32_REL if dtype == 'float32' else 1e-13
        for store in (seq, fused):
            np.testing.assert_allclose(store.to_dense(), sc.ref.Sigma, atol=rel * 4 * scale)
            np.testing.assert_allclose(store.mean(), sc.ref.mu,
                                       atol=2e-5 if dtype == 'float32' else 1e-12)
        np.testing.assert_allclose(fused.to_dense(), seq.to_dense(), atol=rel * scale, rtol=0)
    assert fused.passes <= want_passes + 40 and fused.passes < seq.passes


def _requests(sc: Scenario, frames: int) -> list[Request]:
    out: list[Request] = []
    for f, ops in enumerate(sc.frames(frames), start=1):
        for op in ops:
            out.append(Request(len(out) + 1, 1, op, stamp_ns=f * 71_000_000))
    return out


@pytest.mark.parametrize('backend', ['host', 'emulate'])
def test_server_frames_follow_the_reference(backend: str) -> None:
    sc = Scenario(seed=2, landmarks=30, per_frame=12)
    acc = Accelerator(AcceleratorConfig(backend=backend, capacity=30), sc.ref.mu_v,
                      sc.ref.Sigma[:3, :3], accel_epoch=1)
    server = OffloadServer(acc, 14.0)
    reqs = _requests(sc, 30)
    for r in reqs:
        assert server.handle(r).ok
    server.close_iteration()
    scale = np.abs(sc.ref.Sigma).max()
    np.testing.assert_allclose(acc.covariance(), sc.ref.Sigma, atol=4 * F32_REL * scale)
    np.testing.assert_allclose(acc.mean(), sc.ref.mu, atol=2e-5)
    assert len(server.take_finished()) == 30


def test_server_makes_one_pass_per_input() -> None:
    sc = Scenario(seed=4, landmarks=20, per_frame=FRAME_FUSE)
    acc = Accelerator(AcceleratorConfig(backend='host', capacity=20), sc.ref.mu_v,
                      sc.ref.Sigma[:3, :3], accel_epoch=1)
    assert isinstance(acc.backend, HostBackend)
    host = acc.backend.host
    assert host.fuse == FRAME_FUSE
    server = OffloadServer(acc, 14.0)
    reqs = _requests(sc, 25)
    by_stamp: dict[int, int] = {}
    for r in reqs:
        by_stamp[r.stamp_ns] = by_stamp.get(r.stamp_ns, 0) + isinstance(r.op, Update)
    passes = []
    last = None
    for r in reqs:
        assert server.handle(r).ok
        if r.stamp_ns != last:                   # the last input's pass came before this
            passes.append(host.passes)
            last = r.stamp_ns
    server.close_iteration()
    passes.append(host.passes)
    made = np.diff(passes)
    assert made.tolist() == [1 if n else 0 for n in by_stamp.values()]
    assert host.pending_rank == 0


def test_a_refused_request_of_a_new_input_leaves_the_pending_pass_alone() -> None:
    sc = Scenario(seed=6, landmarks=20, per_frame=4)
    acc = Accelerator(AcceleratorConfig(backend='host', capacity=20), sc.ref.mu_v,
                      sc.ref.Sigma[:3, :3], accel_epoch=1)
    assert isinstance(acc.backend, HostBackend)
    server = OffloadServer(acc, 14.0)
    reqs = _requests(sc, 12)
    for r in reqs:
        assert server.handle(r).ok
    host = acc.backend.host
    assert host.pending_rank > 0
    before = (acc.covariance().tobytes(), acc.mean().tobytes(), host.pending_rank, host.passes)
    stale = Request(reqs[-1].seq + 5, 1, reqs[-1].op, stamp_ns=reqs[-1].stamp_ns + 1)
    assert not server.handle(stale).ok                            # out of order: refused
    assert (acc.covariance().tobytes(), acc.mean().tobytes(), host.pending_rank,
            host.passes) == before
