"""Synthetic worlds for the soft-core, generated from ekf_fpga_slam.models (tests, studies).

A robot drives a lawn-mower pattern of arcs through a field of point landmarks (some placed
in pairs closer than 3σ of the sensor). Odometry reports the true (v, ω) plus white noise per
sample, held over the sample's interval; frames detect the landmarks in range and field of
view with range-bearing noise, miss some, and add clutter (false detections) at a rate per
frame. Ids are the true ones or −1 (unknown); clutter is always −1.

:func:`drive` feeds a world through a SoftCore and a ReferenceAccelerator; :func:`map_quality`
scores the final map against the true landmarks.
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment

from ekf_fpga_slam.bags.streams import LandmarkMap
from ekf_fpga_slam.evaluation.evaluate import landmark_metrics
from ekf_fpga_slam.models import R_DIM, S_DIM, Array, SensorPose, motion_model
from ekf_fpga_slam.reference import ReferenceAccelerator
from ekf_fpga_slam.softcore.config import SoftCoreConfig
from ekf_fpga_slam.softcore.core import SoftCore

IntArray = np.ndarray[Any, np.dtype[np.int64]]


@dataclass
class World:
    """A synthetic world: the true landmarks and the inputs in stamp order.

    :ivar landmarks: (N, 2) true positions
    :ivar events: ('odom', t, v, w) | ('frame', t, xyz, ids, true ids)
    :ivar truth: frame stamp → true pose (3,)
    :ivar sightings: (N,) true detections per landmark
    """

    landmarks: Array
    events: list[tuple[Any, ...]] = field(default_factory=list)
    truth: dict[int, Array] = field(default_factory=dict)
    sightings: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))


def make_world(*, n_landmarks: int = 60, size: tuple[float, float] = (30.0, 20.0),
               duration: float = 60.0, speed: float = 1.0, odom_hz: float = 20.0,
               frame_every: int = 4, max_range: float = 6.0, fov: float = math.pi,
               range_std: float = 0.05, bearing_std: float = 0.01, v_std: float = 0.05,
               omega_std: float = 0.02, miss: float = 0.0, clutter: float = 0.0,
               close_pairs: int = 0, close_dist: float = 0.1, unknown: bool = True,
               seed: int = 0, sensor: SensorPose = SensorPose()) -> World:
    """Lay out a field and drive a lawn-mower pattern of lanes through it.

    :param n_landmarks: landmarks placed uniformly on the field
    :param size: the field's width and height [m]
    :param duration: simulated seconds
    :param speed: forward speed [m/s]
    :param odom_hz: odometry rate [Hz]
    :param frame_every: one frame every this many odometry samples
    :param max_range: sensor range [m]
    :param fov: sensor field of view [rad]
    :param range_std: range noise [m]
    :param bearing_std: bearing noise [rad]
    :param v_std: odometry speed noise [m/s]
    :param omega_std: odometry turn-rate noise [rad/s]
    :param miss: probability that a landmark in view is not detected
    :param clutter: mean false detections per frame (Poisson)
    :param close_pairs: landmarks that get a twin ``close_dist`` away
    :param close_dist: distance of the twins [m]
    :param unknown: detections carry id −1 (else their true ids)
    :param seed: random seed
    :param sensor: the sensor's pose on the robot
    :return: the world
    """
    rng = np.random.default_rng(seed)
    w, h = size
    lm = rng.uniform([0.0, 0.0], [w, h], size=(n_landmarks, 2))
    if close_pairs:
        base = lm[:close_pairs]
        ang = rng.uniform(0, 2 * math.pi, close_pairs)
        twins = base + close_dist * np.stack([np.cos(ang), np.sin(ang)], axis=1)
        lm = np.vstack([lm, twins])
    world = World(lm)
    # Lanes along x, spaced so that the sensor covers the field; turn between lanes.
    lane = max(2.0, 0.8 * max_range)
    ys = np.arange(lane / 2, h, lane)
    pose = np.array([0.0, ys[0], 0.0])
    dt = 1.0 / odom_hz
    steps = round(duration * odom_hz)
    lane_i, direction = 0, 1.0
    sightings = np.zeros(lm.shape[0], dtype=np.int64)
    for k in range(steps):
        t_ns = round(k * dt * 1e9)
        # Steering: hold the lane heading, turn around past the field's ends.
        target_y = ys[lane_i]
        heading = 0.0 if direction > 0 else math.pi
        if (direction > 0 and pose[0] > w) or (direction < 0 and pose[0] < 0.0):
            lane_i = (lane_i + 1) % len(ys)
            direction = -direction
            heading = 0.0 if direction > 0 else math.pi
            target_y = ys[lane_i]
        err_y = target_y - pose[1]
        desired = heading + direction * math.atan2(err_y, 3.0)
        herr = (desired - pose[2] + math.pi) % (2 * math.pi) - math.pi
        v_true = speed
        w_true = float(np.clip(1.5 * herr, -1.0, 1.0))
        v_meas = v_true + rng.normal(0, v_std)
        w_meas = w_true + rng.normal(0, omega_std)
        if k % frame_every == 0 and k > 0:
            world.events.append(('frame', t_ns, *_detect(rng, pose, lm, max_range, fov,
                                 range_std, bearing_std, miss, clutter, unknown, sensor,
                                 sightings)))
            world.truth[t_ns] = pose.copy()
        world.events.append(('odom', t_ns, v_meas, w_meas))
        pose = motion_model(pose, v_true, w_true, dt).mu_v
    world.sightings = sightings
    return world


def _detect(rng: np.random.Generator, pose: Array, lm: Array, max_range: float, fov: float,
            range_std: float, bearing_std: float, miss: float, clutter: float, unknown: bool,
            sensor: SensorPose, sightings: IntArray) -> tuple[Array, IntArray, IntArray]:
    c, s = math.cos(pose[2]), math.sin(pose[2])
    sx = pose[0] + c * sensor.x - s * sensor.y
    sy = pose[1] + s * sensor.x + c * sensor.y
    d = lm - np.array([sx, sy])
    r = np.hypot(d[:, 0], d[:, 1])
    b = (np.arctan2(d[:, 1], d[:, 0]) - pose[2] - sensor.yaw + math.pi) % (2 * math.pi) - math.pi
    vis = (r < max_range) & (np.abs(b) < fov / 2) & (r > 0.2)
    vis &= rng.uniform(size=r.size) >= miss
    idx = np.flatnonzero(vis)
    sightings[idx] += 1
    zr = r[idx] + rng.normal(0, range_std, idx.size)
    zb = b[idx] + rng.normal(0, bearing_std, idx.size)
    n_cl = rng.poisson(clutter) if clutter > 0 else 0
    cr = rng.uniform(0.5, max_range, n_cl)
    cb = rng.uniform(-fov / 2, fov / 2, n_cl)
    zr, zb = np.concatenate([zr, cr]), np.concatenate([zb, cb])
    true_ids = np.concatenate([idx, np.full(n_cl, -1)]).astype(np.int64)
    order = rng.permutation(zr.size)
    zr, zb, true_ids = zr[order], zb[order], true_ids[order]
    xyz = np.stack([zr * np.cos(zb), zr * np.sin(zb), np.zeros_like(zr)], axis=1)
    ids = np.full(zr.size, -1, dtype=np.int64) if unknown else true_ids.copy()
    return xyz, ids, true_ids


def config_for(world_kw: Mapping[str, Any], **over: Any) -> SoftCoreConfig:
    """Return the soft-core configuration that matches a world's noise and sensor.

    :param world_kw: the keyword arguments the world was made with
    :param over: configuration fields to override
    :return: the configuration (initial pose on the first lane)
    """
    kw = dict(range_std=world_kw.get('range_std', 0.05),
              bearing_std=world_kw.get('bearing_std', 0.01),
              v_std=world_kw.get('v_std', 0.05), omega_std=world_kw.get('omega_std', 0.02),
              max_range=world_kw.get('max_range', 6.0), fov=world_kw.get('fov', math.pi),
              init_y=first_lane(world_kw))
    kw.update(over)
    return SoftCoreConfig(**kw)


def first_lane(world_kw: Mapping[str, Any]) -> float:
    """Return the y of the first lane, where the robot starts.

    :param world_kw: the keyword arguments the world was made with
    :return: y [m]
    """
    max_range = world_kw.get('max_range', 6.0)
    return max(2.0, 0.8 * float(max_range)) / 2


@dataclass
class Run:
    """A world driven through a soft-core.

    :ivar core: the soft-core at the end
    :ivar handler: the ideal accelerator it ran against
    :ivar errors: (frames,) position error after each frame
    """

    core: SoftCore
    handler: ReferenceAccelerator
    errors: Array


def drive(world: World, config: SoftCoreConfig, *, known_ids: bool = False,
          drop_clutter: bool = False, fast: bool = True, epoch: int = 1) -> Run:
    """Run the world through a SoftCore over a ReferenceAccelerator.

    :param world: the world
    :param config: the soft-core configuration
    :param known_ids: give the detections their true ids
    :param drop_clutter: leave out the false detections
    :param fast: use the block-wise reference filter
    :param epoch: the soft-core epoch
    :return: the run
    """
    core = SoftCore(config, epoch=epoch)
    h = ReferenceAccelerator(config.mu_v0, config.Sigma_vv0, dense=not fast)
    errs = []
    for ev in world.events:
        if ev[0] == 'odom':
            core.on_odom(ev[1], ev[2], ev[3])
            continue
        _, t, xyz, ids, true = ev
        if known_ids:
            ids = true.copy()
        if drop_clutter:
            keep = true >= 0
            xyz, ids = xyz[keep], ids[keep]
        core.on_frame(t, xyz, ids)
        core.run_with(h)
        errs.append(float(np.hypot(*(core.mu_v[:2] - world.truth[t][:2]))))
    core.flush()
    core.run_with(h)
    return Run(core, h, np.asarray(errs))


def ate(run: Run) -> float:
    """Return the position RMSE over the frames of a run.

    :param run: the run
    :return: metres
    """
    return float(np.sqrt(np.mean(run.errors ** 2)))


@dataclass
class MapQuality:
    """The final map against the true landmarks (see :func:`map_quality`)."""

    true_total: int
    true_observed: int        # true landmarks seen often enough to be mappable
    estimates: int
    mapped: int               # observed true landmarks matched one-to-one within 3σ
    spurious: int             # estimates with no true landmark within 3σ
    duplicated: int           # unmatched estimates within 3σ of a true landmark (a 2nd copy)
    unmatched: int = 0        # as `evaluate` counts spurious: estimates left unmatched by
    #                           greedy nearest-pair matching to true landmarks within `gate` m
    gate: float = 1.0

    @property
    def spurious_share(self) -> float:
        """The share of estimates `evaluate` reports as spurious (unmatched within the gate)."""
        return self.unmatched / self.estimates if self.estimates else 0.0


def map_quality(run: Run, world: World, *, min_sightings: int = 3, sigma: float = 3.0,
                gate: float = 1.0) -> MapQuality:
    """Score the accelerator's final map (the handler's EKF) against the true landmarks.

    Estimates and true landmarks are matched one-to-one (Hungarian, Mahalanobis distance under
    the estimate's marginal Σ_ff, gated at ``sigma``). An estimate left over is a duplicate when
    some true landmark is within ``sigma`` of it (that landmark already has its estimate), and
    spurious otherwise. ``unmatched`` counts spurious estimates the way ``evaluate`` does
    (``landmark_metrics(by_id=False, gate=gate)``: greedy nearest pairs within ``gate`` metres,
    every estimate left over, duplicates included).

    :param run: the run
    :param world: its world
    :param min_sightings: true landmarks seen fewer times are not expected in the map
    :param sigma: Mahalanobis gate of a match
    :param gate: ``evaluate``'s position gate [m]
    :return: the counts
    """
    e = run.handler.ekf
    n = e.n_features
    truth = world.landmarks
    obs = np.asarray(world.sightings >= min_sightings, dtype=bool)
    if n == 0:
        return MapQuality(truth.shape[0], int(obs.sum()), 0, 0, 0, 0)
    est = e.mu[R_DIM:].reshape(n, S_DIM)
    both = R_DIM + S_DIM * np.arange(n)[:, None] + np.arange(2)[None, :]
    cov = e.Sigma[both[:, :, None], both[:, None, :]]
    d = truth[:, None, :] - est[None, :, :]                      # (N, n, 2)
    d2 = np.einsum('tni,nij,tnj->tn', d, np.linalg.inv(cov), d)
    within = d2 <= sigma ** 2
    cost = np.where(within, np.sqrt(np.maximum(d2, 0.0)), 1e6)
    rows, cols = linear_sum_assignment(cost)
    good = cost[rows, cols] < 1e6
    matched_est = np.zeros(n, dtype=bool)
    matched_est[cols[good]] = True
    near_any = within.any(axis=0)
    lm = landmark_metrics(LandmarkMap(np.full(n, -1, dtype=np.int64), est, cov),
                          LandmarkMap(np.arange(truth.shape[0], dtype=np.int64), truth),
                          by_id=False, gate=gate)
    return MapQuality(
        true_total=truth.shape[0], true_observed=int(obs.sum()), estimates=n,
        mapped=int(obs[rows[good]].sum()), spurious=int(np.count_nonzero(~near_any)),
        duplicated=int(np.count_nonzero(~matched_est & near_any)),
        unmatched=n - int(lm['landmarks_matched']), gate=gate)
