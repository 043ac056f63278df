"""Test helper: a small synthetic input sequence for the nodes, and the pure-core answer.

The robot drives an arc; odometry at 10 Hz carries the true (v, ω) plus noise; landmark
frames (known ids, range-bearing noise, in the sensor frame) come between odometry stamps.
Detections are rounded to float32 here because PointCloud2 carries FLOAT32 x y z, so the
pure run sees exactly what the nodes see.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ekf_fpga_slam.accelerator.machine import Accelerator
from ekf_fpga_slam.models import motion_model
from ekf_fpga_slam.parameters import (
    SPEC_BY_NAME,
    Values,
    accelerator_config,
    initial_pose,
    softcore_config,
)
from ekf_fpga_slam.softcore.core import SoftCore

LANDMARKS = np.array([[2.0, 1.5], [3.0, -1.0], [1.0, -2.0], [4.0, 2.5], [5.0, 0.0],
                      [0.5, 2.0]])
IDS = np.array([10, 11, 12, 13, 14, 15])

#: parameters the tests hand to both nodes (and the pure cores)
PARAMS: dict[str, object] = {
    'range_std': 0.05, 'bearing_std': 0.01, 'v_std': 0.05, 'omega_std': 0.02,
    'init_pos_std': 0.01, 'init_yaw_std': 0.01, 'capacity': 50,
    'diagnostics_period_s': 0.2, 'map_period_s': 0.05,
}


@dataclass(frozen=True)
class Inputs:
    """('odom', stamp_ns, v, ω) and ('frame', stamp_ns, xyz float32 (k, 3), ids) events."""

    events: list[tuple]

    @property
    def count(self) -> int:
        return len(self.events)


def make_inputs(n_odom: int = 25, seed: int = 3) -> Inputs:
    rng = np.random.default_rng(seed)
    pose = np.zeros(3)
    events: list[tuple] = []
    dt = 0.1
    for k in range(n_odom):
        t = k * dt
        v, w = 0.6, 0.25
        events.append(('odom', round(t * 1e9), v + rng.normal(0, 0.02), w + rng.normal(0, 0.01)))
        if k % 3 == 1:
            # A frame 40 ms after this odometry stamp, from the true pose at that time.
            ft = t + 0.04
            p = motion_model(pose, v, w, 0.04).mu_v
            d = LANDMARKS - p[:2]
            r = np.hypot(d[:, 0], d[:, 1]) + rng.normal(0, 0.05, len(LANDMARKS))
            b = np.arctan2(d[:, 1], d[:, 0]) - p[2] + rng.normal(0, 0.01, len(LANDMARKS))
            keep = r < 4.5
            xyz = np.stack([r * np.cos(b), r * np.sin(b), np.zeros_like(r)], axis=1)[keep]
            events.append(('frame', round(ft * 1e9), xyz.astype(np.float32), IDS[keep]))
        pose = motion_model(pose, v, w, dt).mu_v
    return Inputs(events)


@dataclass(frozen=True)
class PureResult:
    mu_v: np.ndarray
    Sigma_vv: np.ndarray
    ids: np.ndarray
    xy: np.ndarray
    cov: np.ndarray
    poses: list[tuple[int, np.ndarray]]


def run_pure(inputs: Inputs, values: dict[str, object] | None = None) -> PureResult:
    """Drive SoftCore + Accelerator in-process with the nodes' configuration."""
    cfg = Values({k: v for k, v in (values or PARAMS).items() if k in SPEC_BY_NAME})
    core = SoftCore(softcore_config(cfg), epoch=1)
    accel = Accelerator(accelerator_config(cfg), *initial_pose(cfg))
    poses: list[tuple[int, np.ndarray]] = []
    for ev in inputs.events:
        if ev[0] == 'odom':
            core.on_odom(ev[1], ev[2], ev[3])
        else:
            core.on_frame(ev[1], ev[2].astype(np.float64), ev[3])
        while (req := core.next_request()) is not None:
            core.on_reply(accel.handle(req))
        poses += [(e.stamp_ns, e.mu_v) for e in core.take_estimates()]
    core.flush()
    core.run_with(accel.handle)
    ids, xy, cov = accel.landmarks()
    return PureResult(core.mu_v, core.Sigma_vv, ids, xy, cov, poses)


def assert_close_f32(a: np.ndarray, b: np.ndarray) -> None:
    """Equal to float32 accuracy (the accelerator computes in float32)."""
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


def angle_close(a: float, b: float) -> bool:
    return abs((a - b + math.pi) % (2 * math.pi) - math.pi) < 1e-5
