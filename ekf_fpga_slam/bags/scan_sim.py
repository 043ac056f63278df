"""A seeded synthetic world seen by a planar laser scanner: poles, walls, clutter.

The trajectory, odometry and landmark positions are :func:`ekf_fpga_slam.bags.sim.simulate`'s
(landmarks = pole centres); instead of point detections every frame stamp carries a
``sensor_msgs/LaserScan`` ray-cast from the true sensor pose against

- the poles: discs of diameters drawn uniformly from ``[min_diameter, max_diameter]``;
- walls: straight segments of ``wall_length`` metres, parallel to the loop just outside the
  pole corridor (in range of the sensor, so the front-end has to reject them);
- clutter: per scan, ``clutter`` (Poisson mean) beams return from a random nearer range;
- missed returns: each beam returns nothing (+inf) with probability ``miss_rate``,

with N(0, ``range_std``²) range noise and +inf beyond ``max_range``. The bag holds ``odom``,
``scan``, ``ground_truth/odom`` and the pole centres on ``ground_truth/landmarks``.
:attr:`ScanWorld.ideal_frames` are the exact centres of the poles each scan hits: the same
world fed with ideal point detections, for comparison.
"""
from __future__ import annotations

import argparse
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from ekf_fpga_slam.bags.scans import (
    StampedScan,
    detection_residuals,
    extract_frames,
    label_frames,
    scan_messages,
)
from ekf_fpga_slam.bags.sim import SimConfig, SimWorld, _loop, simulate
from ekf_fpga_slam.bags.storage import (
    merge_streams,
    params_path,
    write_bag,
    write_params,
)
from ekf_fpga_slam.bags.streams import (
    DetectionFrame,
    FloatArray,
    InputBag,
    input_messages,
)
from ekf_fpga_slam.errors import ConfigError
from ekf_fpga_slam.frontend.extractor import ScanArrays
from ekf_fpga_slam.models import SensorPose

#: The laser's frame in the bag.
LASER_FRAME = 'laser'
#: Detections of the extractor are labelled with the nearest pole within this [m] to fit
#: the measurement noise written to params.yaml.
FIT_GATE = 0.5
#: Lower bounds of the fitted noise (keep the filter well conditioned).
MIN_RANGE_STD = 0.01
MIN_BEARING_STD = 0.002


@dataclass(frozen=True)
class ScanSimConfig:
    """The scanner and the scene.

    :ivar beams: beams per scan
    :ivar fov: full field of view [rad], in (0, 2π]; the increment is fov / beams
    :ivar range_std: range noise σ [m]
    :ivar min_diameter: smallest pole diameter [m]
    :ivar max_diameter: largest pole diameter [m]
    :ivar walls: number of walls
    :ivar wall_length: length of each wall [m]
    :ivar clutter: mean spurious returns per scan (Poisson)
    :ivar miss_rate: probability that a beam returns nothing
    """

    beams: int = 1080
    fov: float = 1.5 * math.pi
    range_std: float = 0.02
    min_diameter: float = 0.1
    max_diameter: float = 0.4
    walls: int = 20
    wall_length: float = 6.0
    clutter: float = 5.0
    miss_rate: float = 0.01

    def __post_init__(self) -> None:
        """Check every value's range.

        :raises ConfigError: naming the first value out of range
        """
        if self.beams < 2:
            raise ConfigError(f'beams must be >= 2, not {self.beams!r}')
        if not 0.0 < self.fov <= 2.0 * math.pi:
            raise ConfigError(f'fov must be in (0, 2π], not {self.fov!r}')
        for name in ('range_std', 'clutter', 'wall_length'):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ConfigError(f'{name} must be a finite number >= 0, not {v!r}')
        if not 0.0 < self.min_diameter <= self.max_diameter:
            raise ConfigError(f'diameters must satisfy 0 < min_diameter <= max_diameter, not '
                              f'{self.min_diameter!r}, {self.max_diameter!r}')
        if self.walls < 0:
            raise ConfigError(f'walls must be >= 0, not {self.walls!r}')
        if not 0.0 <= self.miss_rate < 1.0:
            raise ConfigError(f'miss_rate must be in [0, 1), not {self.miss_rate!r}')

    @property
    def increment(self) -> float:
        """Angular resolution [rad]."""
        return self.fov / self.beams


@dataclass
class ScanWorld:
    """A world seen by the scanner.

    :ivar world: the trajectory, odometry and pole centres (its point frames unused)
    :ivar config: the scanner and scene
    :ivar diameters: (N,) pole diameters [m]
    :ivar walls: (W, 2, 2) wall end points [m]
    :ivar scans: one scan per frame stamp
    :ivar ideal_frames: per scan, the exact centres of the poles it hits (ids = pole ids)
    """

    world: SimWorld
    config: ScanSimConfig
    diameters: FloatArray
    walls: FloatArray
    scans: list[StampedScan]
    ideal_frames: list[DetectionFrame]

    def params(self) -> dict[str, float]:
        """Return the node parameters.

        The sensor pose, the initial pose, the odometry noise and the measurement noise
        fitted to the extractor's detections (default configuration) against the truth.

        :return: the params
        """
        p = dict(self.world.params())
        frames = extract_frames(self.scans)
        w = self.world
        sensor = SensorPose(w.config.sensor_x, w.config.sensor_y, w.config.sensor_yaw)
        labelled = label_frames(frames, w.truth, w.truth_map, sensor, FIT_GATE)
        from ekf_fpga_slam.bags.mrclam import robust_rms
        _, r_res, b_res = detection_residuals(labelled, w.truth, w.truth_map, sensor)
        p['range_std'] = max(robust_rms(r_res), MIN_RANGE_STD)
        p['bearing_std'] = max(robust_rms(b_res), MIN_BEARING_STD)
        return p


def _walls(rng: np.random.Generator, c: SimConfig, s: ScanSimConfig,
           length: float) -> FloatArray:
    """Walls parallel to the loop, just outside the pole corridor, both sides."""
    if s.walls == 0:
        return np.zeros((0, 2, 2))
    path, _, heading = _loop(length)
    half = c.corridor * c.max_range
    k = rng.choice(path.shape[0], size=s.walls, replace=False)
    side = rng.choice([-1.0, 1.0], size=s.walls)
    off = half + rng.uniform(0.3, max(0.35, 0.2 * c.max_range), s.walls)
    nx, ny = -np.sin(heading[k]), np.cos(heading[k])
    cx = path[k, 0] + side * off * nx
    cy = path[k, 1] + side * off * ny
    tx, ty = np.cos(heading[k]), np.sin(heading[k])
    h = 0.5 * s.wall_length
    return np.stack([np.stack([cx - h * tx, cy - h * ty], axis=1),
                     np.stack([cx + h * tx, cy + h * ty], axis=1)], axis=1)


def cast(origin: tuple[float, float], angles: FloatArray, centres: FloatArray,
         radii: FloatArray, walls: FloatArray) -> tuple[FloatArray, np.ndarray]:
    """Ray-cast beams against discs and segments.

    :param origin: the sensor position in ``map``
    :param angles: (n,) beam directions in ``map`` [rad]
    :param centres: (k, 2) disc centres
    :param radii: (k,) disc radii
    :param walls: (w, 2, 2) segment end points
    :return: (n,) ranges (+inf: nothing hit), (n,) index of the disc hit (−1: none)
    """
    ux, uy = np.cos(angles), np.sin(angles)
    n = angles.size
    best = np.full(n, np.inf)
    hit = np.full(n, -1, dtype=np.int64)
    if centres.shape[0]:
        dx = centres[:, 0] - origin[0]
        dy = centres[:, 1] - origin[1]
        b = np.outer(ux, dx) + np.outer(uy, dy)                       # (n, k)
        disc = b * b - (dx * dx + dy * dy - radii * radii)
        with np.errstate(invalid='ignore'):
            t = np.where((disc >= 0.0) & (b > 0.0), b - np.sqrt(np.maximum(disc, 0.0)), np.inf)
        j = np.argmin(t, axis=1)
        tj = t[np.arange(n), j]
        best = tj
        hit = np.where(np.isfinite(tj), j, -1)
    if walls.shape[0]:
        p0 = walls[:, 0, :] - origin
        e = walls[:, 1, :] - walls[:, 0, :]
        den = np.outer(ux, e[:, 1]) - np.outer(uy, e[:, 0])           # u × e
        with np.errstate(divide='ignore', invalid='ignore'):
            t = (p0[:, 0] * e[:, 1] - p0[:, 1] * e[:, 0]) / den       # (p0 × e) / (u × e)
            sgm = (p0[:, 0] * uy[:, None] - p0[:, 1] * ux[:, None]) / den
        ok = (np.abs(den) > 1e-12) & (t > 0.0) & (sgm >= 0.0) & (sgm <= 1.0)
        tw = np.where(ok, t, np.inf).min(axis=1)
        closer = tw < best
        best = np.where(closer, tw, best)
        hit = np.where(closer, -1, hit)
    return best, hit


def simulate_scans(config: SimConfig, scan: ScanSimConfig | None = None) -> ScanWorld:
    """Generate a world and its scans.

    :param config: trajectory, odometry and landmarks (``fov`` and ``max_range`` are the
        scanner's)
    :param scan: the scanner and scene (default :class:`ScanSimConfig`)
    :return: the world
    :raises ConfigError: if a parameter is out of range
    """
    s = scan if scan is not None else ScanSimConfig()
    c = SimConfig(**{**asdict(config), 'fov': s.fov})
    world = simulate(c)
    rng = np.random.default_rng([c.seed, 1])
    lm = world.truth_map.xy
    diam: FloatArray = np.asarray(rng.uniform(s.min_diameter, s.max_diameter, lm.shape[0]),
                                  dtype=np.float64)
    walls = _walls(rng, c, s, world.loop_length)
    tree = cKDTree(lm)
    inc = s.increment
    a0 = -0.5 * s.fov + 0.5 * inc
    rel = a0 + inc * np.arange(s.beams)
    scans: list[StampedScan] = []
    ideal: list[DetectionFrame] = []
    for stamp, p in zip(world.frame_truth.stamps.tolist(), world.frame_truth.poses,
                        strict=True):
        ct, st = math.cos(p[2]), math.sin(p[2])
        sx = p[0] + ct * c.sensor_x - st * c.sensor_y
        sy = p[1] + st * c.sensor_x + ct * c.sensor_y
        sth = p[2] + c.sensor_yaw
        cand = np.asarray(tree.query_ball_point([sx, sy], c.max_range + s.max_diameter),
                          dtype=np.int64)
        near = walls[np.minimum(np.hypot(walls[:, 0, 0] - sx, walls[:, 0, 1] - sy),
                                np.hypot(walls[:, 1, 0] - sx, walls[:, 1, 1] - sy))
                     < c.max_range + s.wall_length] if walls.shape[0] else walls
        r, hit = cast((sx, sy), sth + rel, lm[cand], 0.5 * diam[cand], near)
        seen = np.unique(hit[(hit >= 0) & (r <= c.max_range)])
        ids = cand[seen]
        d = lm[ids] - (sx, sy)
        cc, ss = math.cos(sth), math.sin(sth)
        ideal.append(DetectionFrame(int(stamp), np.stack(
            [cc * d[:, 0] + ss * d[:, 1], -ss * d[:, 0] + cc * d[:, 1]], axis=1).reshape(-1, 2),
            world.truth_map.ids[ids], LASER_FRAME))
        if s.range_std > 0.0:
            r = r + rng.normal(0.0, s.range_std, r.size)
        n_cl = int(rng.poisson(s.clutter)) if s.clutter > 0.0 else 0
        if n_cl:
            j = rng.integers(0, s.beams, n_cl)
            top = np.minimum(r[j], c.max_range)
            r[j] = rng.uniform(c.min_range, np.maximum(top, c.min_range + 1e-3))
        if s.miss_rate > 0.0:
            r[rng.random(r.size) < s.miss_rate] = np.inf
        r[(r > c.max_range) | (r < c.min_range)] = np.inf
        scans.append(StampedScan(int(stamp), LASER_FRAME, ScanArrays(
            a0, inc, r, c.min_range, c.max_range)))
    return ScanWorld(world, s, diam, walls, scans, ideal)


def write_scan_bag(path: str | Path, sw: ScanWorld) -> dict[str, int]:
    """Write a scan world as a rosbag2 directory (MCAP) with ``path/params.yaml``.

    Topics: ``odom``, ``scan``, ``ground_truth/odom``, ``ground_truth/landmarks``.

    :param path: the bag directory to create
    :param sw: the world
    :return: topic → message count
    """
    w = sw.world
    data = InputBag(w.odom, [], w.truth, w.truth_map)
    counts = write_bag(path, merge_streams(
        input_messages(data, truth_twist=w.truth_twist), scan_messages(sw.scans)))
    write_params(params_path(path), sw.params())
    import yaml
    meta = {k: (float(v) if isinstance(v, float) else v) for k, v in asdict(w.config).items()}
    meta.update({f'scan_{k}': (float(v) if isinstance(v, float) else v)
                 for k, v in asdict(sw.config).items()})
    meta.update(loop_length=w.loop_length, laps=w.laps,
                poles_hit=len({int(i) for f in sw.ideal_frames for i in f.ids.tolist()}))
    (Path(path) / 'sim.yaml').write_text(yaml.safe_dump(meta, sort_keys=False))
    return counts


def scan_config_from_args(args: argparse.Namespace) -> ScanSimConfig:
    """Build a ScanSimConfig from the ``sim`` subcommand's namespace (missing: defaults).

    :param args: parsed arguments
    :return: the config
    """
    kw = {}
    for name in ('beams', 'walls', 'wall_length', 'min_diameter', 'max_diameter'):
        v = getattr(args, name, None)
        if v is not None:
            kw[name] = v
    for name, key in (('scan_range_std', 'range_std'), ('scan_clutter', 'clutter'),
                      ('scan_miss_rate', 'miss_rate'), ('fov', 'fov')):
        v = getattr(args, name, None)
        if v is not None:
            kw[key] = v
    return ScanSimConfig(**kw)


def cli_sim_scan(args: argparse.Namespace, config: SimConfig) -> int:
    """Run ``ekf-fpga-slam sim --scan``.

    :param args: parsed arguments
    :param config: the world's configuration from the common options
    :return: exit status 0
    :raises ConfigError: if an option is out of range
    """
    sw = simulate_scans(config, scan_config_from_args(args))
    counts = write_scan_bag(args.out, sw)
    hit = len({int(i) for f in sw.ideal_frames for i in f.ids.tolist()})
    print(f'wrote {args.out}: {config.landmarks} poles ({hit} hit by a beam), '
          f'{sw.walls.shape[0]} walls, {sw.config.beams} beams at '
          f'{math.degrees(sw.config.increment):.3g} deg, {config.duration:g} s, loop '
          f'{sw.world.loop_length:.0f} m; ' + ', '.join(f'{t}: {n}' for t, n in counts.items()))
    return 0
