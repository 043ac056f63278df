#!/usr/bin/env python3
"""One covariance pass per frame against one per update, on synthetic worlds (a study script).

The same operation streams (:class:`~ekf_fpga_slam.bench.scenario.Scenario`: every
observation gated and linearised against the float64 reference, updated by the ones before
it) go through two host stores, ``fuse=1`` (a pass per update) and ``fuse=FRAME_FUSE``
(flushed at the end of every frame, as the offload server does); prints one JSON line per
(precision, seed): the largest absolute differences of μ and Σ between the two, of each
against the reference, and max |Σ| for scale. With ``--backend emulate`` the two are emulate
Accelerators behind offload servers (one stamp per frame), ``fuse=1`` and the default
(frame schedules, one pass per frame); ``bit_equal`` says whether μ and Σ were identical
after every frame.

Usage::

    nice -n 10 .venv/bin/python tools/frame_fusion_study.py --seeds 0 1 2 3 4
    nice -n 10 .venv/bin/python tools/frame_fusion_study.py --backend emulate --seeds 0 1 2
"""
from __future__ import annotations

import argparse
import json

import numpy as np

from ekf_fpga_slam.accelerator.config import AcceleratorConfig
from ekf_fpga_slam.accelerator.emulate import EmulateBackend
from ekf_fpga_slam.accelerator.host import FRAME_FUSE, HostStore
from ekf_fpga_slam.accelerator.machine import Accelerator
from ekf_fpga_slam.accelerator.server import OffloadServer
from ekf_fpga_slam.bench.scenario import Scenario
from ekf_fpga_slam.protocol import Request


def compare(seed: int, dtype: str, landmarks: int, per_frame: int, frames: int
            ) -> dict[str, object]:
    """Run one world through both stores and return the differences.

    :param seed: the world's seed
    :param dtype: 'float32' or 'float64'
    :param landmarks: landmarks in the field
    :param per_frame: observations per frame at most
    :param frames: frames
    :return: the JSON row
    """
    sc = Scenario(seed=seed, landmarks=landmarks, per_frame=per_frame, delete_every=11)
    cap = landmarks
    seq = HostStore(cap, dtype, fuse=1, mu_v=sc.ref.mu_v, Sigma_vv=sc.ref.Sigma[:3, :3])
    fused = HostStore(cap, dtype, fuse=FRAME_FUSE, mu_v=sc.ref.mu_v,
                      Sigma_vv=sc.ref.Sigma[:3, :3])
    worst = {'mu_fused_vs_seq': 0.0, 'sigma_fused_vs_seq': 0.0, 'mu_seq_vs_ref': 0.0,
             'sigma_seq_vs_ref': 0.0, 'mu_fused_vs_ref': 0.0, 'sigma_fused_vs_ref': 0.0}
    for ops in sc.frames(frames):
        for op in ops:
            seq.apply(op)
            fused.apply(op)
        fused.flush()
        S_ref, S_seq, S_fus = sc.ref.Sigma, seq.to_dense(), fused.to_dense()
        mu_ref, mu_seq, mu_fus = sc.ref.mu, seq.mean(), fused.mean()
        for key, val in (('mu_fused_vs_seq', np.abs(mu_fus - mu_seq).max()),
                         ('sigma_fused_vs_seq', np.abs(S_fus - S_seq).max()),
                         ('mu_seq_vs_ref', np.abs(mu_seq - mu_ref).max()),
                         ('sigma_seq_vs_ref', np.abs(S_seq - S_ref).max()),
                         ('mu_fused_vs_ref', np.abs(mu_fus - mu_ref).max()),
                         ('sigma_fused_vs_ref', np.abs(S_fus - S_ref).max())):
            worst[key] = max(worst[key], float(val))
    return {'seed': seed, 'dtype': dtype, 'landmarks': sc.ref.n_features,
            'per_frame': per_frame, 'frames': frames, 'fuse': FRAME_FUSE,
            'passes_seq': seq.passes, 'passes_fused': fused.passes,
            'max_abs_sigma': float(np.abs(sc.ref.Sigma).max()), **worst}


def compare_emulate(seed: int, dtype: str, landmarks: int, per_frame: int, frames: int
                    ) -> dict[str, object]:
    """Run one world through two emulate accelerators (a pass per update, per frame).

    :param seed: the world's seed
    :param dtype: 'float32' or 'float64'
    :param landmarks: landmarks in the field
    :param per_frame: observations per frame at most
    :param frames: frames
    :return: the JSON row
    """
    sc = Scenario(seed=seed, landmarks=landmarks, per_frame=per_frame, delete_every=11)
    cfg = AcceleratorConfig(backend='emulate', capacity=landmarks, precision=dtype)
    seq = Accelerator(cfg, sc.ref.mu_v, sc.ref.Sigma[:3, :3], accel_epoch=1)
    seq.backend = EmulateBackend(cfg, fuse=1)
    fused = Accelerator(cfg, sc.ref.mu_v, sc.ref.Sigma[:3, :3], accel_epoch=1)
    servers = (OffloadServer(seq, 14.0), OffloadServer(fused, 14.0))
    worst = {'mu_fused_vs_seq': 0.0, 'sigma_fused_vs_seq': 0.0, 'mu_seq_vs_ref': 0.0,
             'sigma_seq_vs_ref': 0.0, 'mu_fused_vs_ref': 0.0, 'sigma_fused_vs_ref': 0.0}
    bit_equal, n, cycles = True, 0, [0, 0]
    for f, ops in enumerate(sc.frames(frames), start=1):
        for op in ops:
            n += 1
            for srv in servers:
                srv.handle(Request(n, 1, op, stamp_ns=f * 71_000_000))
        for e, srv in enumerate(servers):
            srv.close_iteration()
            cycles[e] += sum(it.cycles for it in srv.take_finished())
        S_ref, S_seq, S_fus = sc.ref.Sigma, seq.covariance(), fused.covariance()
        mu_ref, mu_seq, mu_fus = sc.ref.mu, seq.mean(), fused.mean()
        bit_equal &= bool(np.array_equal(S_seq, S_fus) and np.array_equal(mu_seq, mu_fus))
        for key, val in (('mu_fused_vs_seq', np.abs(mu_fus - mu_seq).max()),
                         ('sigma_fused_vs_seq', np.abs(S_fus - S_seq).max()),
                         ('mu_seq_vs_ref', np.abs(mu_seq - mu_ref).max()),
                         ('sigma_seq_vs_ref', np.abs(S_seq - S_ref).max()),
                         ('mu_fused_vs_ref', np.abs(mu_fus - mu_ref).max()),
                         ('sigma_fused_vs_ref', np.abs(S_fus - S_ref).max())):
            worst[key] = max(worst[key], float(val))
    return {'backend': 'emulate', 'seed': seed, 'dtype': dtype,
            'landmarks': sc.ref.n_features, 'per_frame': per_frame, 'frames': frames,
            'fuse': FRAME_FUSE, 'bit_equal': bit_equal, 'cycles_seq': cycles[0],
            'cycles_fused': cycles[1], 'max_abs_sigma': float(np.abs(sc.ref.Sigma).max()),
            **worst}


def main() -> None:
    """Parse the arguments and print the rows."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--seeds', type=int, nargs='+', default=[0, 1, 2])
    ap.add_argument('--landmarks', type=int, default=200)
    ap.add_argument('--per-frame', type=int, default=16)
    ap.add_argument('--frames', type=int, default=300)
    ap.add_argument('--backend', choices=('host', 'emulate'), default='host')
    a = ap.parse_args()
    run = compare if a.backend == 'host' else compare_emulate
    for dtype in ('float32', 'float64'):
        for seed in a.seeds:
            print(json.dumps(run(seed, dtype, a.landmarks, a.per_frame, a.frames)),
                  flush=True)


if __name__ == '__main__':
    main()
