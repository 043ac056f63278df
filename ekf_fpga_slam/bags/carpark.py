"""Convert the ACFR car park run (raw SICK scans, encoder + steering, GPS, beacons) to a bag.

The data set's files and the vehicle geometry are described in its README. The conversion:

- ``scan``: one LaserScan per laser row, beam i at −π/2 + i·π/360 in the laser frame, ranges
  at or above :data:`NO_RETURN` (the scanner's no-return codes 81.87 and 81.91 m) as +inf,
  ``range_max`` :data:`RANGE_MAX`, intensities as recorded (non-zero: a reflector);
- ``odom``: (v, ω) of the rear axle's centre from the rear-left encoder speed v and the
  steering angle α: v_c = v / (1 − tan α · h / L), ω = v_c tan α / L, both times the
  encoder's speed scale fitted to the GPS (:func:`fit_odometry_scale`: 1.07 on this run;
  uncorrected, the systematic 7 % would be the odometry's largest error and no white noise
  describes it);
- ``ground_truth/odom``: the GPS fixes, heading from the direction of travel between fixes
  (:func:`gps_poses`); ``ground_truth/landmarks``: the 15 surveyed beacons (ids 0–14).
  ``map`` is the beacons' frame, ``estbeac``'s columns as they are: x = ``GPSLon``,
  y = ``GPSLat`` (the fixes span the beacons' x and y so, and in this frame the GPS heading
  turns with the odometry's ω = v tan α / L: correlation +0.82 over the moving fixes,
  −0.82 with x and y the other way round);
- ``params.yaml``: the laser's pose on the rear axle (:data:`LASER_X`, :data:`LASER_Y`),
  the initial pose from the first GPS fixes, the extractor's ``reflector_intensity`` (the
  scanner marks reflector hits with a non-zero intensity) and noise values fitted to the
  data: the extractor's detections labelled with the nearest beacon within
  :data:`LABEL_GATE` at the GPS pose, then :func:`ekf_fpga_slam.bags.mrclam.fit_noise`
  (the same fit as the MRCLAM conversion, nothing inflated) for the measurements, and
  :func:`fit_odometry_noise` (GPS scatter separated from the odometry's) for v and ω.
"""
from __future__ import annotations

import argparse
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ekf_fpga_slam.bags.bagio import (
    FloatArray,
    InputBag,
    IntArray,
    LandmarkMap,
    OdomSeries,
    PoseSeries,
    input_messages,
    merge_streams,
    params_path,
    write_bag,
    write_params,
)
from ekf_fpga_slam.bags.scans import StampedScan, extract_frames, label_frames, scan_messages
from ekf_fpga_slam.errors import BagError, ConfigError
from ekf_fpga_slam.frontend.extractor import ExtractorConfig, ScanArrays
from ekf_fpga_slam.models import SensorPose, odometry_periods, wrap_angles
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
#: Odometry noise: residuals against the GPS over windows of these lengths [s]; their
#: variance is regressed on the windows' Σdt² so the GPS scatter (the same for every window
#: length) goes into the intercept and the odometry's per-sample variance is the slope.
FIT_WINDOWS_S = (1.0, 2.0, 4.0, 8.0)
#: The encoder's speed scale is fitted over windows of this length [s].
SCALE_WINDOW_S = 4.0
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


def gps_poses(stamps: IntArray, x: FloatArray, y: FloatArray) -> PoseSeries:
    """GPS fixes as rear-axle poses, the heading the direction of travel.

    The antenna sits at (:data:`GPS_X`, :data:`GPS_Y`) on the vehicle. Each fix's heading
    is the direction from the last fix at least :data:`GPS_STEP` behind to the first at
    least that far ahead (the ends use one side); held over stops.

    :param stamps: fix stamps [ns]
    :param x: x [m]
    :param y: y [m]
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
    truth = gps_poses(_ns(t_gps), gx, gy)
    scale = fit_odometry_scale(OdomSeries(_ns(t_vs), vc, w), truth)
    odom = OdomSeries(_ns(t_vs), scale * vc, scale * w)
    beac = LandmarkMap(np.arange(beacons.shape[0], dtype=np.int64), beacons[:, :2].copy())
    ranges = np.where(laser >= NO_RETURN, np.inf, laser)
    scans = [StampedScan(int(s), LASER_FRAME, ScanArrays(ANGLE_MIN, ANGLE_INCREMENT, ranges[k],
                                                         RANGE_MIN, RANGE_MAX, inten[k]))
             for k, s in enumerate(_ns(t_laser).tolist())]
    data = InputBag(odom, [], truth, beac)
    x0, y0, yaw0 = initial_pose(odom, _ns(t_gps), gx, gy)
    params: dict[str, Any] = {'sensor_x': LASER_X, 'sensor_y': LASER_Y, 'sensor_yaw': 0.0,
                              'reflector_intensity': REFLECTOR_INTENSITY,
                              'init_x': x0, 'init_y': y0, 'init_yaw': yaw0}
    run = CarparkRun(data, scans, params, scale)
    params.update(fit_carpark_noise(run))
    return run


def _windows(odom: OdomSeries, truth: PoseSeries, window_s: float
             ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, float]:
    """Return the odometry's and the reference's distance and heading change per window.

    :return: d_odo, d_ref, th_odo, th_ref (windows inside the reference), mean Σ T̄·dt
        (the odometry variance of a window is σ² Σ T̄·dt, see ``models.OdometryNoise``)
    """
    from ekf_fpga_slam.bags.bagio import interpolate_poses
    t = (odom.stamps - odom.stamps[0]).astype(np.float64) * 1e-9
    dt = np.diff(t, append=t[-1])
    win = np.floor(t / window_s).astype(np.int64)
    n_w = int(win[-1])
    keep = win < n_w
    d_odo = np.bincount(win[keep], weights=(odom.v * dt)[keep], minlength=n_w)
    th_odo = np.bincount(win[keep], weights=(odom.omega * dt)[keep], minlength=n_w)
    period = np.append(odometry_periods(odom.stamps), 0.0)    # the filters' T̄ per interval
    sdt2 = np.bincount(win[keep], weights=(period * dt)[keep], minlength=n_w)
    edges = odom.stamps[0] + np.round(np.arange(n_w + 1) * window_s * 1e9).astype(np.int64)
    gt, valid = interpolate_poses(truth, edges)
    inside = valid[:-1] & valid[1:]
    yaw = np.unwrap(gt[:, 2])
    step = np.diff(gt[:, :2], axis=0)
    mid = yaw[:-1] + 0.5 * np.diff(yaw)
    d_ref = step[:, 0] * np.cos(mid) + step[:, 1] * np.sin(mid)
    th_ref = np.diff(yaw)
    return (np.asarray(d_odo[inside], dtype=np.float64), d_ref[inside],
            np.asarray(th_odo[inside], dtype=np.float64), th_ref[inside],
            float(np.mean(sdt2[inside])) if np.any(inside) else 0.0)


def fit_odometry_scale(odom: OdomSeries, truth: PoseSeries,
                       window_s: float = SCALE_WINDOW_S) -> float:
    """Fit the encoder's speed scale against the reference (least squares through 0).

    :param odom: the odometry
    :param truth: the reference poses
    :param window_s: window length [s]
    :return: k: the reference's distance per metre of odometry
    """
    d_odo, d_ref, _, _, _ = _windows(odom, truth, window_s)
    nn = float(np.dot(d_odo, d_odo))
    return float(np.dot(d_odo, d_ref)) / nn if nn > 0.0 else 1.0


def fit_odometry_noise(odom: OdomSeries, truth: PoseSeries,
                       windows_s: tuple[float, ...] = FIT_WINDOWS_S) -> dict[str, float]:
    """Fit the per-sample odometry noise against a noisy reference (GPS).

    Per window length, the robust variance of the distance and heading-change residuals
    (:func:`ekf_fpga_slam.bags.mrclam.robust_rms`, about their median);
    var = a + σ²·mean Σ T̄·dt is fitted over the window lengths by non-negative least squares:
    a is the reference's scatter, σ the odometry's per-sample noise (not inflated).

    :param odom: the odometry
    :param truth: the reference poses
    :param windows_s: window lengths [s]
    :return: v_std, omega_std (empty when fewer than two window lengths fit in the run)
    """
    from scipy.optimize import nnls

    from ekf_fpga_slam.bags.mrclam import robust_rms
    rows, vd, vt = [], [], []
    for w in windows_s:
        d_odo, d_ref, th_odo, th_ref, m = _windows(odom, truth, w)
        if d_odo.size >= 3 and m > 0.0:
            rd, rt = d_odo - d_ref, wrap_angles(th_odo - th_ref)
            rows.append(m)
            vd.append(robust_rms(rd - np.median(rd)) ** 2)
            vt.append(robust_rms(rt - np.median(rt)) ** 2)
    out: dict[str, float] = {}
    if len(rows) >= 2:
        A = np.column_stack([np.ones(len(rows)), rows])
        for name, v in (('v_std', vd), ('omega_std', vt)):
            coef, _ = nnls(A, np.asarray(v))
            out[name] = math.sqrt(float(coef[1]))
    return out


def fit_carpark_noise(run: CarparkRun) -> dict[str, float]:
    """Fit the measurement and odometry noise to the run (GPS poses and beacons as truth).

    Measurement noise: :func:`ekf_fpga_slam.bags.mrclam.fit_noise` on the extractor's
    detections labelled with the nearest beacon; odometry noise: :func:`fit_odometry_noise`.

    :param run: the run (its params set the sensor pose and the extractor)
    :return: range_std, range_std_per_m, bearing_std, v_std, omega_std
    """
    from ekf_fpga_slam.bags.mrclam import MIN_NOISE, fit_noise
    assert run.data.truth is not None and run.data.truth_map is not None
    frames = extract_frames(run.scans, run.extractor_config())
    sensor = SensorPose(float(run.params['sensor_x']), float(run.params['sensor_y']),
                        float(run.params['sensor_yaw']))
    labelled = label_frames(frames, run.data.truth, run.data.truth_map, sensor, LABEL_GATE)
    # fit_noise measures from the robot's origin: move the detections to the base frame
    base = [type(f)(f.stamp_ns, f.xy + np.array([sensor.x, sensor.y]), f.ids, f.frame_id)
            for f in labelled]
    out = fit_noise(InputBag(run.data.odom, base, run.data.truth, run.data.truth_map))
    out.update(fit_odometry_noise(run.data.odom, run.data.truth))
    for k in ('v_std', 'omega_std'):
        out[k] = max(out[k], MIN_NOISE[k])
    return out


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
