"""A seeded synthetic world for EKF-SLAM: landmarks along a closed loop, odometry, detections.

Pure generation (:func:`simulate` → :class:`SimWorld`, numpy arrays) apart from bag writing
(:func:`write_sim_bag`). The world is consistent with the filter's models by construction:

- the true controls u_k = (v_k, ω_k) are held over each odometry interval and the true pose
  is the velocity motion model α integrated exactly over it (a pure-pursuit controller keeps
  the robot on the loop); the ``odom`` sample is u_k + N(0, diag(v_std², omega_std²)),
  i.e. Thrun's velocity model with M per sample;
- each ``landmarks`` frame holds the landmarks within ``max_range`` and the field of view of
  the sensor at the true pose at the frame stamp (α integrated from the last odometry stamp),
  with range-bearing noise N(0, diag(range_std², bearing_std²)), optional missed detections
  and clutter (false detections, id −1).

Scale: the landmark density is set so that about ``in_view`` landmarks are in the field of
view; the loop's length grows with N, landmarks fill a corridor of half-width
``corridor × max_range`` around it on a jittered grid (so no two are closer than ~0.3 grid
steps). The robot drives a whole number of laps when that is within a factor 2 of the
nominal speed, otherwise it drives at the nominal speed (part of a lap for huge worlds).
"""
from __future__ import annotations

import argparse
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from ekf_fpga_slam.bags.streams import (
    DetectionFrame,
    FloatArray,
    InputBag,
    LandmarkMap,
    OdomSeries,
    PoseSeries,
    write_input_bag,
)
from ekf_fpga_slam.errors import ConfigError
from ekf_fpga_slam.models import motion_model, wrap_angle, wrap_angles

#: The stamp of the first odometry sample [ns] (a plausible Unix time, fixed for determinism).
T0_NS = 1_700_000_000 * 1_000_000_000
#: Minimum loop length [m] (keeps the curvature radius of the smallest worlds ≥ ~3 m).
MIN_LOOP = 40.0
#: Unit loop: an ellipse with these semi-axes (scaled to the loop length).
_AXES = (1.6, 1.0)


@dataclass(frozen=True)
class SimConfig:
    """Parameters of a synthetic world.

    :ivar landmarks: number of landmarks N
    :ivar duration: length of the run [s]
    :ivar seed: random seed
    :ivar unknown_ids: detections carry id −1
    :ivar rate_hz: detection frame rate [Hz]
    :ivar odom_hz: odometry rate [Hz]
    :ivar speed: nominal forward speed [m/s]
    :ivar max_range: sensor range [m]
    :ivar min_range: detections closer than this are not reported [m]
    :ivar fov: full field of view [rad], in (0, 2π]
    :ivar in_view: target mean number of landmarks in the field of view
    :ivar corridor: landmark corridor half-width as a fraction of max_range
    :ivar clutter: mean number of false detections per frame (Poisson)
    :ivar miss_rate: probability that a visible landmark is not detected
    :ivar range_std: range noise σ [m]
    :ivar bearing_std: bearing noise σ [rad]
    :ivar v_std: σ of each odometry sample's v [m/s]
    :ivar omega_std: σ of each odometry sample's ω [rad/s]
    :ivar init_pos_std: initial position σ written to the params [m]
    :ivar init_yaw_std: initial yaw σ written to the params [rad]
    :ivar sensor_x: sensor forward offset on the robot [m]
    :ivar sensor_y: sensor left offset [m]
    :ivar sensor_yaw: sensor yaw offset [rad]
    """

    landmarks: int = 50
    duration: float = 60.0
    seed: int = 0
    unknown_ids: bool = False
    rate_hz: float = 14.0
    odom_hz: float = 50.0
    speed: float = 1.0
    max_range: float = 8.0
    min_range: float = 0.3
    fov: float = math.pi
    in_view: float = 10.0
    corridor: float = 0.75
    clutter: float = 0.0
    miss_rate: float = 0.0
    range_std: float = 0.1
    bearing_std: float = 0.01
    v_std: float = 0.1
    omega_std: float = 0.05
    init_pos_std: float = 0.001
    init_yaw_std: float = 0.001
    sensor_x: float = 0.0
    sensor_y: float = 0.0
    sensor_yaw: float = 0.0

    def validate(self) -> None:
        """Check every value's range.

        :raises ConfigError: naming the first value out of range
        """
        if self.landmarks < 1:
            raise ConfigError(f'landmarks must be >= 1, not {self.landmarks!r}')
        for name in ('duration', 'rate_hz', 'odom_hz', 'speed', 'max_range', 'in_view',
                     'corridor', 'range_std', 'bearing_std'):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ConfigError(f'{name} must be a finite number > 0, not {v!r}')
        for name in ('clutter', 'v_std', 'omega_std', 'init_pos_std', 'init_yaw_std',
                     'min_range'):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ConfigError(f'{name} must be a finite number >= 0, not {v!r}')
        if not 0.0 < self.fov <= 2.0 * math.pi:
            raise ConfigError(f'fov must be in (0, 2π], not {self.fov!r}')
        if not 0.0 <= self.miss_rate < 1.0:
            raise ConfigError(f'miss_rate must be in [0, 1), not {self.miss_rate!r}')
        if self.min_range >= self.max_range:
            raise ConfigError(f'min_range must be < max_range = {self.max_range!r}, '
                              f'not {self.min_range!r}')
        if self.odom_hz < self.rate_hz:
            raise ConfigError(f'odom_hz must be >= rate_hz = {self.rate_hz!r}, '
                              f'not {self.odom_hz!r}')


@dataclass
class SimWorld:
    """A generated world: ground truth and the inputs a SLAM node would get.

    :ivar config: the parameters
    :ivar truth_map: landmark ids and positions in ``map``
    :ivar truth: true poses at the odometry stamps
    :ivar truth_twist: true (v, ω) held from each odometry stamp
    :ivar odom: the noisy odometry samples
    :ivar frames: detection frames (sensor frame)
    :ivar frame_truth: true poses at the frame stamps
    :ivar loop_length: length of the loop [m]
    :ivar laps: laps driven (may be fractional)
    :ivar seen: (N,) bool, landmarks detected at least once
    """

    config: SimConfig
    truth_map: LandmarkMap
    truth: PoseSeries
    truth_twist: OdomSeries
    odom: OdomSeries
    frames: list[DetectionFrame]
    frame_truth: PoseSeries
    loop_length: float
    laps: float
    seen: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0, dtype=bool))

    def params(self) -> dict[str, float]:
        """Return the node parameters this world was generated with.

        :return: the params (names of the interface document)
        """
        c = self.config
        p0 = self.truth.poses[0]
        return {
            'sensor_x': c.sensor_x, 'sensor_y': c.sensor_y, 'sensor_yaw': c.sensor_yaw,
            'range_std': c.range_std, 'bearing_std': c.bearing_std,
            'v_std': c.v_std, 'omega_std': c.omega_std,
            'init_x': float(p0[0]), 'init_y': float(p0[1]), 'init_yaw': float(p0[2]),
            'init_pos_std': c.init_pos_std, 'init_yaw_std': c.init_yaw_std,
        }

    def to_input_bag(self) -> InputBag:
        """Return the bag contents (inputs and ground truth).

        :return: the InputBag
        """
        return InputBag(self.odom, self.frames, self.truth, self.truth_map)

    @property
    def detections_per_frame(self) -> float:
        """Mean number of detections per frame."""
        return float(np.mean([f.ids.size for f in self.frames])) if self.frames else 0.0


def _loop(length: float, step: float = 0.1) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Sample the loop densely: points (m, 2), arc length (m,), tangent heading (m,)."""
    t = np.linspace(0.0, 2.0 * math.pi, 20001)
    a, b = _AXES
    pts = np.stack([a * np.cos(t), b * np.sin(t)], axis=1)
    seg = np.hypot(*np.diff(pts, axis=0).T)
    unit_len = float(seg.sum())
    scale = length / unit_len
    s_unit = np.concatenate([[0.0], np.cumsum(seg)]) * scale
    m = max(int(length / step), 64)
    s = np.linspace(0.0, length, m, endpoint=False)
    tt = np.interp(s, s_unit, t)
    xy = np.stack([a * scale * np.cos(tt), b * scale * np.sin(tt)], axis=1)
    heading = np.arctan2(b * np.cos(tt), -a * np.sin(tt))
    return xy, s, heading


def _place_landmarks(rng: np.random.Generator, n: int, path: FloatArray, half_width: float,
                     density: float) -> FloatArray:
    """Jittered-grid landmarks in the corridor around path (no per-landmark Python)."""
    tree = cKDTree(path)
    lo = path.min(axis=0) - half_width
    hi = path.max(axis=0) + half_width
    step = 1.0 / math.sqrt(density)
    for _ in range(200):
        gx = np.arange(lo[0], hi[0], step)
        gy = np.arange(lo[1], hi[1], step)
        cells = np.stack(np.meshgrid(gx, gy, indexing='ij'), axis=-1).reshape(-1, 2)
        cells = cells + rng.uniform(-0.35 * step, 0.35 * step, size=cells.shape)
        d, _ = tree.query(cells)
        ok = cells[(d <= half_width) & (d >= 0.5)]
        if ok.shape[0] >= n:
            pick = rng.choice(ok.shape[0], size=n, replace=False)
            return np.asarray(ok[np.sort(pick)], dtype=np.float64)
        step *= 0.93
    raise ConfigError(f'could not place {n} landmarks in the corridor')  # pragma: no cover


def simulate(config: SimConfig) -> SimWorld:
    """Generate a world, its ground truth and its inputs.

    :param config: the parameters
    :return: the world
    :raises ConfigError: if a parameter is out of range
    """
    c = config
    c.validate()
    rng = np.random.default_rng(c.seed)
    # -- geometry: density from the target number in view, loop length from N ------------
    footprint = 0.5 * c.fov * (c.max_range ** 2 - c.min_range ** 2)
    density = c.in_view / footprint
    half_width = c.corridor * c.max_range
    length = max(c.landmarks / (density * 2.0 * half_width), MIN_LOOP)
    path, s_path, _ = _loop(length)
    lm = _place_landmarks(rng, c.landmarks, path, half_width, density)
    ids = np.arange(c.landmarks, dtype=np.int64)
    # -- speed: whole laps if within a factor 2 of the nominal speed ----------------------
    laps = max(1, round(c.duration * c.speed / length))
    v_nom = laps * length / c.duration
    if not 0.5 * c.speed <= v_nom <= 2.0 * c.speed:
        v_nom = c.speed
    # -- trajectory: pure pursuit on the loop, α integrated exactly ----------------------
    n_odom = math.floor(c.duration * c.odom_hz) + 1
    dt = 1.0 / c.odom_hz
    stamps = T0_NS + np.round(np.arange(n_odom) * dt * 1e9).astype(np.int64)
    tree = cKDTree(path)
    lookahead = max(2.0, 1.5 * v_nom)
    ahead = max(1, round(lookahead / (s_path[1] - s_path[0])))
    poses = np.empty((n_odom, 3))
    u = np.empty((n_odom, 2))
    x = np.array([path[0, 0], path[0, 1], math.atan2(path[1, 1] - path[0, 1],
                                                     path[1, 0] - path[0, 0])])
    phase = rng.uniform(0.0, 2.0 * math.pi)
    for k in range(n_odom):
        poses[k] = x
        _, j = tree.query(x[:2])
        tx, ty = path[(int(j) + ahead) % path.shape[0]]
        alpha = wrap_angle(math.atan2(ty - x[1], tx - x[0]) - x[2])
        v = v_nom * (1.0 + 0.1 * math.sin(2.0 * math.pi * k * dt / 20.0 + phase))
        w = float(np.clip(2.0 * v * math.sin(alpha) / lookahead, -1.5, 1.5))
        u[k] = (v, w)
        x = motion_model(x, v, w, dt).mu_v
    odom_v = u[:, 0] + rng.normal(0.0, c.v_std, n_odom) if c.v_std > 0 else u[:, 0].copy()
    odom_w = u[:, 1] + rng.normal(0.0, c.omega_std, n_odom) if c.omega_std > 0 else u[:, 1].copy()
    # -- frames: true pose at each frame stamp, visible landmarks, noise ------------------
    n_frames = math.floor(c.duration * c.rate_hz)
    f_stamps = T0_NS + np.round(np.arange(1, n_frames + 1) / c.rate_hz * 1e9).astype(np.int64)
    f_stamps = f_stamps[f_stamps <= stamps[-1]]
    lm_tree = cKDTree(lm)
    frames: list[DetectionFrame] = []
    f_poses = np.empty((f_stamps.size, 3))
    seen = np.zeros(c.landmarks, dtype=bool)
    k_of = np.searchsorted(stamps, f_stamps, side='right') - 1
    for j, (fs, k) in enumerate(zip(f_stamps.tolist(), k_of.tolist(), strict=True)):
        tau = (fs - int(stamps[k])) * 1e-9
        p = motion_model(poses[k], float(u[k, 0]), float(u[k, 1]), tau).mu_v
        f_poses[j] = p
        ct, st = math.cos(p[2]), math.sin(p[2])
        sx = p[0] + ct * c.sensor_x - st * c.sensor_y
        sy = p[1] + st * c.sensor_x + ct * c.sensor_y
        sth = p[2] + c.sensor_yaw
        cand = np.asarray(lm_tree.query_ball_point([sx, sy], c.max_range), dtype=np.int64)
        d = lm[cand] - (sx, sy)
        r = np.hypot(d[:, 0], d[:, 1])
        b = wrap_angles(np.arctan2(d[:, 1], d[:, 0]) - sth)
        vis = (r >= c.min_range) & (np.abs(b) <= 0.5 * c.fov)
        if c.miss_rate > 0.0:
            vis &= rng.random(vis.size) >= c.miss_rate
        cand, r, b = cand[vis], r[vis], b[vis]
        seen[cand] = True
        r = r + rng.normal(0.0, c.range_std, r.size)
        b = wrap_angles(b + rng.normal(0.0, c.bearing_std, b.size))
        fid = ids[cand] if not c.unknown_ids else np.full(cand.size, -1, dtype=np.int64)
        n_cl = int(rng.poisson(c.clutter)) if c.clutter > 0 else 0
        if n_cl:
            rc = np.sqrt(rng.uniform(c.min_range ** 2, c.max_range ** 2, n_cl))
            bc = rng.uniform(-0.5 * c.fov, 0.5 * c.fov, n_cl)
            r = np.concatenate([r, rc])
            b = np.concatenate([b, bc])
            fid = np.concatenate([fid, np.full(n_cl, -1, dtype=np.int64)])
        order = rng.permutation(r.size)
        frames.append(DetectionFrame.from_range_bearing(fs, np.maximum(r[order], 0.0),
                                                        b[order], fid[order]))
    return SimWorld(
        config=c, truth_map=LandmarkMap(ids, lm), truth=PoseSeries(stamps, poses),
        truth_twist=OdomSeries(stamps, u[:, 0].copy(), u[:, 1].copy()),
        odom=OdomSeries(stamps, odom_v, odom_w), frames=frames,
        frame_truth=PoseSeries(f_stamps, f_poses), loop_length=float(length),
        laps=float(c.duration * v_nom / length), seen=seen)


def write_sim_bag(path: str | Path, world: SimWorld) -> dict[str, int]:
    """Write a world as a rosbag2 directory (MCAP) with ``path/params.yaml``.

    Topics: ``odom``, ``landmarks`` (id field −1 with unknown ids), ``ground_truth/odom``
    (true pose, true v and ω in the twist), ``ground_truth/landmarks``.

    :param path: the bag directory to create
    :param world: the world
    :return: topic → message count
    """
    counts = write_input_bag(path, world.to_input_bag(), params=world.params(),
                             truth_twist=world.truth_twist)
    meta = {k: (float(v) if isinstance(v, float) else v) for k, v in asdict(world.config).items()}
    meta.update(loop_length=world.loop_length, laps=world.laps,
                detections_per_frame=world.detections_per_frame,
                landmarks_seen=int(world.seen.sum()))
    import yaml
    (Path(path) / 'sim.yaml').write_text(yaml.safe_dump(meta, sort_keys=False))
    return counts


def config_from_args(args: argparse.Namespace) -> SimConfig:
    """Build a SimConfig from the ``sim`` subcommand's namespace (missing options: defaults).

    :param args: parsed arguments
    :return: the config
    """
    kw = {}
    for name in ('landmarks', 'duration', 'seed', 'unknown_ids', 'rate_hz', 'odom_hz',
                 'clutter', 'miss_rate', 'fov', 'max_range', 'in_view', 'speed', 'range_std',
                 'bearing_std', 'v_std', 'omega_std'):
        v = getattr(args, name, None)
        if v is not None:
            kw[name] = v
    return SimConfig(**kw)


def cli_sim(args: argparse.Namespace) -> int:
    """Run ``ekf-fpga-slam sim`` (with ``--scan``: LaserScan instead of point detections).

    :param args: parsed arguments (out, landmarks, duration, seed, unknown_ids, scan, …)
    :return: exit status 0
    :raises ConfigError: if an option is out of range
    """
    cfg = config_from_args(args)
    if getattr(args, 'scan', False):
        from ekf_fpga_slam.bags.scan_sim import cli_sim_scan
        return cli_sim_scan(args, cfg)
    world = simulate(cfg)
    counts = write_sim_bag(args.out, world)
    print(f'wrote {args.out}: {cfg.landmarks} landmarks, {cfg.duration:g} s, loop '
          f'{world.loop_length:.0f} m ({world.laps:.2f} laps), '
          f'{world.detections_per_frame:.1f} detections/frame, '
          f'{int(world.seen.sum())} landmarks seen; '
          + ', '.join(f'{t}: {n}' for t, n in counts.items()))
    return 0

