"""Convert the ACFR car park run (raw SICK scans, encoder + steering, GPS, beacons) to a bag.

The data set's files and the vehicle geometry are described in its README. The conversion:

- ``scan``: one LaserScan per laser row, beam i at −π/2 + i·π/360 in the laser frame, ranges
  at or above :data:`NO_RETURN` (the scanner's no-return codes 81.87 and 81.91 m) as +inf,
  ``range_max`` :data:`RANGE_MAX`, intensities as recorded (non-zero: a reflector);
- ``odom``: (v, ω) of the rear axle's centre from the rear-left encoder speed v and the
  steering angle α: v_c = v / (1 − tan α · h / L), ω = v_c tan α / L, both times the
  encoder's speed scale fitted to the GPS (:func:`fit_odometry`: 1.001 on this run);
- ``ground_truth/odom``: the GPS fixes as rear-axle poses, the heading from the antenna's
  direction of travel corrected for its swing in turns (:func:`gps_poses`);
  ``ground_truth/landmarks``: the 15 surveyed beacons (ids 0–14). ``map`` is the beacons'
  frame, ``estbeac``'s columns as they are: x = ``GPSLon``, y = ``GPSLat`` (the fixes span
  the beacons' x and y so, and in this frame the GPS heading turns with the odometry's
  ω = v tan α / L: correlation +0.82 over the moving fixes, −0.82 with x and y the other way
  round);
- ``params.yaml``: the laser's pose on the rear axle (:data:`LASER_X`, :data:`LASER_Y`), the
  initial pose (:func:`initial_pose`), the extractor's ``reflector_intensity`` (the scanner
  marks reflector hits with a non-zero intensity) and noise values fitted to the data: the
  extractor's detections labelled with the nearest beacon within :data:`LABEL_GATE` at the
  GPS pose, then :func:`ekf_fpga_slam.bags.mrclam.fit_noise` (the same fit as the MRCLAM
  conversion, nothing inflated) for the measurements, and :func:`fit_odometry` (the
  likelihood of the GPS fixes under an odometry + GPS filter, maximised over the speed
  scale, the odometry's noise and the GPS's) for v and ω.
"""
from __future__ import annotations

import argparse
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ekf_fpga_slam.bags.mrclam import MIN_NOISE
from ekf_fpga_slam.bags.scans import StampedScan, extract_frames, label_frames, scan_messages
from ekf_fpga_slam.bags.storage import (
    merge_streams,
    params_path,
    write_bag,
    write_params,
)
from ekf_fpga_slam.bags.streams import (
    FloatArray,
    InputBag,
    IntArray,
    LandmarkMap,
    OdomSeries,
    PoseSeries,
    input_messages,
)
from ekf_fpga_slam.errors import BagError, ConfigError
from ekf_fpga_slam.frontend.extractor import ExtractorConfig, ScanArrays
from ekf_fpga_slam.models import SensorPose, wrap_angles
from ekf_fpga_slam.parameters import EXTRACTOR, names_for, only

#: Vehicle geometry (the data set's README): wheelbase, encoder offset from the rear axle's
#: centre, laser position ahead of and left of the rear axle's centre [m].
WHEELBASE = 2.83
ENCODER_H = 0.76
LASER_X = 3.78
LASER_Y = 0.50
#: The GPS antenna's position on the vehicle: taken as the laser's (shared mount). Mapping
#: the reflector detections to ``map`` through the GPS poses puts them a median 0.99 m from
#: the nearest beacon with the antenna there, 3.7 m with it at the rear axle.
GPS_X = LASER_X
GPS_Y = LASER_Y
#: Ranges at or above this are the scanner's no-return codes [m].
NO_RETURN = 81.0
#: The scanner's longest valid range [m] and shortest [m].
RANGE_MAX = 80.0
RANGE_MIN = 0.1
#: Beam geometry: 361 beams over 180°, beam 0 to the right.
ANGLE_MIN = -0.5 * math.pi
ANGLE_INCREMENT = math.pi / 360.0
#: A reflector hit has a non-zero intensity (8192 … 32768 in the data).
REFLECTOR_INTENSITY = 1.0
#: Detections within this distance of a beacon (at the GPS pose) fit the noise [m].
LABEL_GATE = 1.0
#: The initial pose is the rigid motion that best lays the odometry's dead-reckoned antenna
#: track over the GPS fixes of the first this many seconds (least squares).
INIT_FIT_S = 10.0
#: GPS heading: direction of travel over fixes at least this far apart [m] (the fixes scatter
#: by decimetres, so shorter baselines give headings off by tenths of a radian).
GPS_STEP = 2.0
#: Odometry noise fit: GPS fixes at least this far apart [s] (one a second; the receiver's
#: errors of fixes closer together are correlated).
FIT_FIX_SPACING_S = 1.0
#: Odometry noise fit: least GPS noise [m] (the likelihood alone would let it go to 0).
FIT_MIN_GPS_STD = 0.01
#: The encoder's speed scale is searched within these bounds.
SCALE_BOUNDS = (0.8, 1.25)
LASER_FRAME = 'laser'


@dataclass
class CarparkRun:
    """The converted run.

    :ivar data: odometry, GPS poses as the truth and the beacons (frames empty)
    :ivar scans: the laser scans
    :ivar params: node parameters (sensor pose, initial pose, fitted noise, extractor)
    :ivar encoder_scale: the fitted speed scale applied to the odometry
    """

    data: InputBag
    scans: list[StampedScan]
    params: dict[str, Any]
    encoder_scale: float = 1.0

    def extractor_config(self) -> ExtractorConfig:
        """Return the extractor configuration the params file sets.

        :return: the config
        """
        return ExtractorConfig.from_values(only(self.params, EXTRACTOR))

    def filter_params(self) -> dict[str, Any]:
        """Return the params without the extractor's (what the soft-core reads).

        :return: the params
        """
        mine = names_for(EXTRACTOR)
        return {k: v for k, v in self.params.items() if k not in mine}


def _ns(t: FloatArray) -> IntArray:
    return np.round(np.asarray(t, dtype=np.float64) * 1e6).astype(np.int64) * 1000


def axle_twist(v: FloatArray, steering: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Speed and yaw rate of the rear axle's centre from the rear-left encoder and steering.

    :param v: encoder speeds [m/s]
    :param steering: steering angles [rad]
    :return: (v_c, ω)
    """
    t = np.tan(steering)
    vc = v / (1.0 - t * ENCODER_H / WHEELBASE)
    return vc, vc * t / WHEELBASE


def gps_poses(stamps: IntArray, x: FloatArray, y: FloatArray,
              odom: OdomSeries | None = None) -> PoseSeries:
    """GPS fixes as rear-axle poses, the heading from the antenna's direction of travel.

    The antenna sits at (a, b) = (:data:`GPS_X`, :data:`GPS_Y`) on the vehicle. Each fix's
    direction of travel φ is the direction from the last fix at least :data:`GPS_STEP`
    behind to the first at least that far ahead (the ends use one side); held over stops.
    The rear axle's centre moves along the heading θ, but an antenna ahead of it swings out
    in a turn: its velocity is v·(cos θ, sin θ) + ω·R(θ)·(−b, a), so
    θ = φ − atan2(ω·a, v − ω·b) with the odometry's (v, ω) at the fix (0.36 rad at the car
    park's start: 2 m/s, 0.2 rad/s, a = 3.78 m). Without ``odom``, θ = φ.

    :param stamps: fix stamps [ns]
    :param x: x [m]
    :param y: y [m]
    :param odom: the odometry, for the turn correction (None: none)
    :return: the poses
    :raises BagError: if the vehicle never moves :data:`GPS_STEP`
    """
    p = np.stack([x, y], axis=1)
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(p, axis=0).T))])
    if s[-1] < GPS_STEP:
        raise BagError(f'GPS track must span >= {GPS_STEP} m, it spans {s[-1]:.3g} m')
    ahead = np.minimum(np.searchsorted(s, s + GPS_STEP), s.size - 1)
    behind = np.maximum(np.searchsorted(s, s - GPS_STEP, side='right') - 1, 0)
    d = p[ahead] - p[behind]
    yaw = np.arctan2(d[:, 1], d[:, 0])
    if odom is not None:
        # the chord's direction belongs to its midpoint in time: (v, ω) there
        t_mid = 0.5 * (stamps[ahead] + stamps[behind]).astype(np.float64)
        v = np.interp(t_mid, odom.stamps.astype(np.float64), odom.v)
        w = np.interp(t_mid, odom.stamps.astype(np.float64), odom.omega)
        yaw = wrap_angles(yaw - np.arctan2(w * GPS_X, v - w * GPS_Y))
    c, sn = np.cos(yaw), np.sin(yaw)
    ax = x - c * GPS_X + sn * GPS_Y
    ay = y - sn * GPS_X - c * GPS_Y
    return PoseSeries(np.asarray(stamps, dtype=np.int64), np.column_stack([ax, ay, yaw]))


def initial_pose(odom: OdomSeries, stamps: IntArray, x: FloatArray, y: FloatArray
                 ) -> tuple[float, float, float]:
    """Return the rear-axle pose at the first odometry stamp from the first GPS fixes.

    Dead-reckons the antenna's track from the odometry (velocity model, start at the origin
    facing +x) over the fixes of the first :data:`INIT_FIT_S` seconds and solves for the
    rotation and translation that best map it onto the fixes (least squares, Kabsch).

    :param odom: the odometry
    :param stamps: GPS fix stamps [ns]
    :param x: fix x [m]
    :param y: fix y [m]
    :return: (x, y, yaw) of the rear axle's centre
    :raises BagError: if fewer than 3 fixes fall in the window or the vehicle does not move
    """
    t = (odom.stamps - odom.stamps[0]) * 1e-9
    dt = np.diff(t, append=t[-1])
    yaw = np.concatenate([[0.0], np.cumsum(odom.omega * dt)[:-1]])
    px = np.concatenate([[0.0], np.cumsum(odom.v * np.cos(yaw) * dt)[:-1]])
    py = np.concatenate([[0.0], np.cumsum(odom.v * np.sin(yaw) * dt)[:-1]])
    tg = (stamps - odom.stamps[0]) * 1e-9
    k = (tg >= 0.0) & (tg <= INIT_FIT_S)
    if int(k.sum()) < 3:
        raise BagError(f'GPS must have >= 3 fixes in the first {INIT_FIT_S} s, not {int(k.sum())}')
    yq = np.interp(tg[k], t, yaw)
    ant = np.stack([np.interp(tg[k], t, px) + np.cos(yq) * GPS_X - np.sin(yq) * GPS_Y,
                    np.interp(tg[k], t, py) + np.sin(yq) * GPS_X + np.cos(yq) * GPS_Y], axis=1)
    fix = np.stack([x[k], y[k]], axis=1)
    a, b = ant - ant.mean(axis=0), fix - fix.mean(axis=0)
    if float(np.sum(a * a)) < 1.0:
        raise BagError('the vehicle must move in the first fixes to give the initial heading')
    h = a.T @ b
    rot = math.atan2(h[0, 1] - h[1, 0], h[0, 0] + h[1, 1])
    c, s = math.cos(rot), math.sin(rot)
    tx, ty = fix.mean(axis=0) - np.array([[c, -s], [s, c]]) @ ant.mean(axis=0)
    return float(tx), float(ty), float(math.atan2(s, c))


def _mat(path: Path) -> dict[str, Any]:
    from scipy.io import loadmat
    if not path.is_file():
        raise BagError(f'dataset file must exist, {str(path)!r} does not')
    out: dict[str, Any] = loadmat(str(path))
    return out


def _row(d: dict[str, Any], key: str, name: str) -> FloatArray:
    if key not in d:
        raise BagError(f'{name} must hold {key!r}, it has {sorted(k for k in d if k[0] != "_")}')
    return np.asarray(d[key], dtype=np.float64)


def load_carpark(dataset_dir: str | Path) -> CarparkRun:
    """Load and convert the run (pure: arrays in memory, no bag written).

    :param dataset_dir: the ACFR_CarPark directory (``data_set.mat``, ``beac_juan3.mat``)
    :return: the run
    :raises BagError: if a file or an array is missing or malformed
    """
    d = Path(dataset_dir)
    ds = _mat(d / 'data_set.mat')
    bc = _mat(d / 'beac_juan3.mat')
    laser = _row(ds, 'Laser', 'data_set.mat')
    inten = _row(ds, 'Intensity', 'data_set.mat')
    t_laser = _row(ds, 'TimeLaser', 'data_set.mat').reshape(-1)
    if laser.ndim != 2 or laser.shape != inten.shape or laser.shape[0] != t_laser.size:
        raise BagError(f'Laser, Intensity and TimeLaser must agree in shape, not '
                       f'{laser.shape}, {inten.shape}, {t_laser.shape}')
    vel = _row(ds, 'Velocity', 'data_set.mat').reshape(-1)
    steer = _row(ds, 'Steering', 'data_set.mat').reshape(-1)
    t_vs = _row(ds, 'Time_VS', 'data_set.mat').reshape(-1)
    gx = _row(ds, 'GPSLon', 'data_set.mat').reshape(-1)
    gy = _row(ds, 'GPSLat', 'data_set.mat').reshape(-1)
    t_gps = _row(ds, 'TimeGPS', 'data_set.mat').reshape(-1)
    beacons = _row(bc, 'estbeac', 'beac_juan3.mat')
    if not (vel.size == steer.size == t_vs.size and gx.size == gy.size == t_gps.size):
        raise BagError('Velocity, Steering, Time_VS (and GPSLat, GPSLon, TimeGPS) must have '
                       'equal lengths')
    vc, w = axle_twist(vel, steer)
    raw = OdomSeries(_ns(t_vs), vc, w)
    truth = gps_poses(_ns(t_gps), gx, gy, raw)   # (the turn correction is scale-free: ω/v)
    cal = fit_odometry(raw, _ns(t_gps), gx, gy)
    scale = cal.scale
    odom = _scaled(raw, scale)
    beac = LandmarkMap(np.arange(beacons.shape[0], dtype=np.int64), beacons[:, :2].copy())
    ranges = np.where(laser >= NO_RETURN, np.inf, laser)
    scans = [StampedScan(int(s), LASER_FRAME, ScanArrays(ANGLE_MIN, ANGLE_INCREMENT, ranges[k],
                                                         RANGE_MIN, RANGE_MAX, inten[k]))
             for k, s in enumerate(_ns(t_laser).tolist())]
    data = InputBag(odom, [], truth, beac)
    x0, y0, yaw0 = cal.start
    params: dict[str, Any] = {'sensor_x': LASER_X, 'sensor_y': LASER_Y, 'sensor_yaw': 0.0,
                              'reflector_intensity': REFLECTOR_INTENSITY,
                              'init_x': x0, 'init_y': y0, 'init_yaw': yaw0}
    run = CarparkRun(data, scans, params, scale)
    params.update(fit_carpark_noise(run))
    params.update(v_std=max(cal.v_std, MIN_NOISE['v_std']),
                  omega_std=max(cal.omega_std, MIN_NOISE['omega_std']))
    return run


@dataclass(frozen=True)
class _Legs:
    """The odometry between consecutive GPS fixes, each leg in the frame of its start.

    :ivar delta: (k, 3) the leg's motion (x, y, yaw) in the start pose's frame
    :ivar A: (k, 3, 3) the leg's covariance per unit v density, in that frame
    :ivar B: (k, 3, 3) the same per unit ω density
    """

    delta: FloatArray
    A: FloatArray
    B: FloatArray


def _legs(odom: OdomSeries, fix_stamps: IntArray) -> _Legs:
    """Compose the odometry (each (v, ω) held to the next sample) into legs between fixes.

    Dead reckoning between two fixes does not depend on where the leg starts, so its motion
    and its covariance (linear in the two densities) are computed once, in the leg's frame.
    """
    ts, vs, ws = odom.stamps.tolist(), odom.v.tolist(), odom.omega.tolist()
    k, u, t_last = 0, (0.0, 0.0), ts[0]
    n = fix_stamps.size
    delta, A, B = np.zeros((n, 3)), np.zeros((n, 3, 3)), np.zeros((n, 3, 3))
    eye = np.eye(3)
    for j, s in enumerate(fix_stamps.tolist()):
        x = y = th = 0.0
        Pa, Pb = np.zeros((3, 3)), np.zeros((3, 3))
        while True:
            t = min(ts[k], s) if k < len(ts) else s
            dt = (t - t_last) * 1e-9
            if dt > 0.0:
                c, sn = math.cos(th), math.sin(th)
                F = eye.copy()
                F[0, 2], F[1, 2] = -u[0] * sn * dt, u[0] * c * dt
                ga, gb = np.array([c, sn, 0.0]), np.array([0.0, 0.0, 1.0])
                Pa = F @ Pa @ F.T + dt * np.outer(ga, ga)
                Pb = F @ Pb @ F.T + dt * np.outer(gb, gb)
                x, y, th = x + u[0] * c * dt, y + u[0] * sn * dt, th + u[1] * dt
                t_last = t
            if k < len(ts) and ts[k] <= s:
                u = (vs[k], ws[k])
                k += 1
                continue
            break
        delta[j], A[j], B[j] = (x, y, th), Pa, Pb
    return _Legs(delta, A, B)


def gps_innovation_cost(log_sigmas: FloatArray, legs: _Legs, fixes: FloatArray,
                        start: tuple[float, float, float], period_s: float) -> float:
    """Return −2 log-likelihood of the GPS fixes under an odometry + GPS EKF (prediction error).

    State: the rear axle's pose. Prediction: the odometry's (v, ω) held over each interval,
    with the densities σ_v²·T̄ and σ_ω²·T̄ (T̄ the median odometry period, as the filter
    carries them, ``models.OdometryNoise``); update: a fix of the antenna at
    (:data:`GPS_X`, :data:`GPS_Y`) with isotropic noise σ_gps.

    :param log_sigmas: log σ_v [m/s], log σ_ω [rad/s], log σ_gps [m]
    :param legs: the odometry composed between the fixes (:func:`_legs`)
    :param fixes: (k, 2) antenna positions [m]
    :param start: the pose at the first odometry stamp (covariance 1 m², 0.1 rad²)
    :param period_s: T̄ [s]
    :return: Σ (log det S + νᵀ S⁻¹ ν) over the fixes
    """
    sv, sw, sg = (math.exp(float(z)) for z in log_sigmas)
    qv, qw, rg = sv * sv * period_s, sw * sw * period_s, sg * sg
    mu = np.array(start, dtype=np.float64)
    P = np.diag([1.0, 1.0, 0.1])
    cost = 0.0
    for d, a, b, z in zip(legs.delta, legs.A, legs.B, fixes, strict=True):
        c, sn = math.cos(mu[2]), math.sin(mu[2])
        R = np.array([[c, -sn, 0.0], [sn, c, 0.0], [0.0, 0.0, 1.0]])
        J = np.array([[1.0, 0.0, -sn * d[0] - c * d[1]], [0.0, 1.0, c * d[0] - sn * d[1]],
                      [0.0, 0.0, 1.0]])
        mu = mu + R @ d
        P = J @ P @ J.T + R @ (qv * a + qw * b) @ R.T
        c, sn = math.cos(mu[2]), math.sin(mu[2])
        H = np.array([[1.0, 0.0, -sn * GPS_X - c * GPS_Y], [0.0, 1.0, c * GPS_X - sn * GPS_Y]])
        nu = z - np.array([mu[0] + c * GPS_X - sn * GPS_Y, mu[1] + sn * GPS_X + c * GPS_Y])
        S = H @ P @ H.T + rg * np.eye(2)
        Si = np.linalg.inv(S)
        cost += math.log(float(np.linalg.det(S))) + float(nu @ Si @ nu)
        K = P @ H.T @ Si
        mu = mu + K @ nu
        P = (np.eye(3) - K @ H) @ P
    return cost


@dataclass(frozen=True)
class OdometryFit:
    """The odometry's calibration against the GPS (:func:`fit_odometry`).

    :ivar scale: the encoder's speed scale (applied to v and ω)
    :ivar v_std: per-sample σ of v [m/s]
    :ivar omega_std: per-sample σ of ω [rad/s]
    :ivar gps_std: the GPS fixes' σ [m]
    :ivar start: the rear axle's pose at the first odometry stamp (:func:`initial_pose`)
    """

    scale: float
    v_std: float
    omega_std: float
    gps_std: float
    start: tuple[float, float, float]


def _scaled(odom: OdomSeries, k: float) -> OdomSeries:
    return OdomSeries(odom.stamps, k * odom.v, k * odom.omega)


def fit_odometry(raw: OdomSeries, fix_stamps: IntArray, x: FloatArray, y: FloatArray,
                 spacing_s: float = FIT_FIX_SPACING_S) -> OdometryFit:
    """Calibrate the odometry to the GPS by maximum likelihood (prediction error).

    The encoder's speed scale k, σ_v, σ_ω and the GPS's σ_gps maximise the likelihood of
    the GPS fixes' innovations (:func:`gps_innovation_cost`): k by a bounded scalar search
    over :data:`SCALE_BOUNDS`, the three σ by Nelder–Mead over their logs for each k (σ_gps
    at least :data:`FIT_MIN_GPS_STD`), the start pose by :func:`initial_pose` from the
    scaled odometry. The fixes are taken ``spacing_s`` apart: the receiver's errors of
    neighbouring fixes are correlated, which a white-noise model would read as precision.

    :param raw: the odometry before scaling
    :param fix_stamps: GPS fix stamps [ns]
    :param x: fix x [m]
    :param y: fix y [m]
    :param spacing_s: least time between the fixes used [s]
    :return: the fit
    :raises BagError: if fewer than 3 fixes fall inside the odometry's span
    """
    from scipy.optimize import minimize, minimize_scalar
    keep, last = [], None
    for j, s in enumerate(fix_stamps.tolist()):
        if raw.stamps[0] <= s <= raw.stamps[-1] and (
                last is None or (s - last) * 1e-9 >= spacing_s - 1e-9):
            keep.append(j)
            last = s
    if len(keep) < 3:
        raise BagError(f'the odometry fit needs >= 3 GPS fixes inside the odometry, not '
                       f'{len(keep)}')
    stamps, fixes = fix_stamps[keep], np.column_stack([x[keep], y[keep]])
    period = float(np.median(np.diff(raw.stamps))) * 1e-9
    floor = math.log(FIT_MIN_GPS_STD)
    best: dict[float, tuple[float, FloatArray, tuple[float, float, float]]] = {}

    def profile(k: float) -> float:
        odom = _scaled(raw, k)
        start = initial_pose(odom, fix_stamps, x, y)
        legs = _legs(odom, stamps)

        def cost(z: FloatArray) -> float:
            return gps_innovation_cost(np.array([z[0], z[1], max(float(z[2]), floor)]),
                                       legs, fixes, start, period)
        res = minimize(cost, np.log([0.3, 0.1, 0.3]), method='Nelder-Mead',
                       options={'xatol': 0.02, 'fatol': 0.1, 'maxiter': 300})
        best[k] = (float(res.fun), np.asarray(res.x), start)
        return float(res.fun)

    lo, hi = SCALE_BOUNDS
    out = minimize_scalar(profile, bounds=(lo, hi), method='bounded',
                          options={'xatol': 2e-3})
    k = float(out.x)
    if k not in best:
        profile(k)
    _, z, start = best[k]
    sv, sw, sg = np.exp(z)
    return OdometryFit(k, float(sv), float(sw), max(float(sg), FIT_MIN_GPS_STD), start)


def fit_carpark_noise(run: CarparkRun) -> dict[str, float]:
    """Fit the measurement noise to the run (GPS poses and beacons as truth).

    :func:`ekf_fpga_slam.bags.mrclam.fit_noise` on the extractor's detections labelled with
    the nearest beacon (the odometry's noise comes from :func:`fit_odometry`).

    :param run: the run (its params set the sensor pose and the extractor)
    :return: range_std, range_std_per_m, bearing_std
    """
    from ekf_fpga_slam.bags.mrclam import fit_noise
    assert run.data.truth is not None and run.data.truth_map is not None
    frames = extract_frames(run.scans, run.extractor_config())
    sensor = SensorPose(float(run.params['sensor_x']), float(run.params['sensor_y']),
                        float(run.params['sensor_yaw']))
    labelled = label_frames(frames, run.data.truth, run.data.truth_map, sensor, LABEL_GATE)
    # fit_noise measures from the robot's origin: move the detections to the base frame
    base = [type(f)(f.stamp_ns, f.xy + np.array([sensor.x, sensor.y]), f.ids, f.frame_id)
            for f in labelled]
    out = fit_noise(InputBag(run.data.odom, base, run.data.truth, run.data.truth_map))
    return {k: v for k, v in out.items() if k not in ('v_std', 'omega_std')}


def convert(dataset_dir: str | Path, out: str | Path) -> CarparkRun:
    """Convert the run into a rosbag2 directory (MCAP) with ``out/params.yaml``.

    :param dataset_dir: the ACFR_CarPark directory
    :param out: the bag directory to create
    :return: the converted run
    """
    run = load_carpark(dataset_dir)
    write_bag(out, merge_streams(input_messages(run.data), scan_messages(run.scans)))
    write_params(params_path(out), run.params)
    return run


def cli_convert_carpark(args: argparse.Namespace) -> int:
    """Run ``ekf-fpga-slam convert carpark DATASET_DIR --out BAG``.

    :param args: parsed arguments
    :return: exit status 0
    :raises ConfigError: for a format other than carpark
    """
    if args.format != 'carpark':
        raise ConfigError(f"format must be 'carpark', not {args.format!r}")
    run = convert(args.dataset_dir, args.out)
    p = run.params
    print(f'wrote {args.out}: {len(run.scans)} scans, {len(run.data.odom)} odometry rows '
          f'(encoder scale {run.encoder_scale:.4f}), '
          f'{len(run.data.truth or [])} GPS fixes, {len(run.data.truth_map or [])} beacons; '
          f"noise range {p['range_std']:.3g} m + {p['range_std_per_m']:.3g}·r, "
          f"bearing {p['bearing_std']:.3g} rad, v {p['v_std']:.3g} m/s, "
          f"omega {p['omega_std']:.3g} rad/s")
    return 0
