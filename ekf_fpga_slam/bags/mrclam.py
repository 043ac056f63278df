"""Convert a UTIAS MRCLAM robot run into an input bag (``odom``, ``landmarks``, ground truth).

The dataset (K. Leung et al., 2009): per robot ``RobotN_Odometry.dat`` (t, v, ω: commanded
velocities, several rows may share a stamp), ``RobotN_Measurement.dat`` (t, barcode, range,
bearing; rows sharing a stamp are one camera frame), ``RobotN_Groundtruth.dat`` (Vicon t, x,
y, θ) and the shared ``Barcodes.dat`` (subject → barcode) and ``Landmark_Groundtruth.dat``.

The conversion maps barcodes to subjects, drops the other robots (subjects 1–5, they move)
and barcodes not in ``Barcodes.dat`` (spurious), groups measurement rows by stamp into one
PointCloud2 per frame (ids = subject numbers, or −1 with ``strip_ids``), keeps odometry rows
in file order, and writes ``params.yaml`` with the initial pose = ground truth interpolated
at the first odometry stamp and noise values fitted to the data (:func:`fit_noise`), and
nothing else: the filter's own defaults do the rest.
"""
from __future__ import annotations

import argparse
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.optimize import nnls

from ekf_fpga_slam.bags.streams import (
    DetectionFrame,
    FloatArray,
    InputBag,
    IntArray,
    LandmarkMap,
    OdomSeries,
    PoseSeries,
    write_input_bag,
)
from ekf_fpga_slam.errors import BagError, ConfigError
from ekf_fpga_slam.evaluation.interpolate import interpolate_poses
from ekf_fpga_slam.models import odometry_periods, wrap_angles

#: Subjects 1–5 are the robots.
ROBOT_SUBJECTS = range(1, 6)
#: Odometry noise is fitted over windows of this length [s] (about the frame interval).
FIT_WINDOW_S = 1.0
#: Measurement residuals farther than this many MADs from the median are outliers.
OUTLIER_MADS = 5.0
#: Lower bounds on the fitted noise (keep the filter well conditioned).
MIN_NOISE = {'range_std': 0.02, 'bearing_std': 0.005, 'v_std': 0.01, 'omega_std': 0.01}


@dataclass
class MrclamRun:
    """One converted robot run.

    :ivar robot: robot number
    :ivar data: inputs and ground truth
    :ivar params: node parameters (initial pose, fitted noise)
    :ivar dropped_robot_rows: measurement rows of other robots (dropped)
    :ivar dropped_spurious_rows: measurement rows with unknown barcodes (dropped)
    :ivar measurement_rows: measurement rows kept
    """

    robot: int
    data: InputBag
    params: dict[str, float]
    dropped_robot_rows: int
    dropped_spurious_rows: int
    measurement_rows: int


def _load(path: Path, cols: int) -> FloatArray:
    if not path.is_file():
        raise BagError(f'dataset file must exist, {str(path)!r} does not')
    a = np.loadtxt(path, comments='#', ndmin=2)
    if a.shape[1] < cols:
        raise BagError(f'{path.name} must have {cols} columns, not {a.shape[1]}')
    return np.asarray(a[:, :cols], dtype=np.float64)


def seconds_to_ns(t: FloatArray) -> IntArray:
    """Convert Unix seconds (ms resolution in the files) to int64 ns without float loss.

    :param t: seconds
    :return: nanoseconds, rounded to the microsecond
    """
    return np.round(np.asarray(t, dtype=np.float64) * 1e6).astype(np.int64) * 1000


def robust_rms(res: FloatArray) -> float:
    """Return the RMS about 0 of the residuals within :data:`OUTLIER_MADS` MADs of the median.

    :param res: residuals
    :return: the RMS (0 for no residuals)
    """
    if res.size == 0:
        return 0.0
    med = float(np.median(res))
    mad = 1.4826 * float(np.median(np.abs(res - med)))
    keep = np.abs(res - med) <= OUTLIER_MADS * mad if mad > 0.0 else np.ones(res.size, bool)
    return float(np.sqrt(np.mean(res[keep] ** 2)))


def fit_range_noise(ranges: FloatArray, res: FloatArray) -> tuple[float, float]:
    """Fit σ_r(r)² = a² + (b·r)² to range residuals by non-negative least squares.

    Residuals farther than :data:`OUTLIER_MADS` MADs from the median are left out; the
    squared residuals (bias included) are regressed on [1, r²].

    :param ranges: measured ranges r [m]
    :param res: their residuals against the truth [m]
    :return: (a, b): the σ at range 0 [m] and its growth per metre of range
    """
    if res.size == 0:
        return 0.0, 0.0
    med = float(np.median(res))
    mad = 1.4826 * float(np.median(np.abs(res - med)))
    keep = np.abs(res - med) <= OUTLIER_MADS * mad if mad > 0.0 else np.ones(res.size, bool)
    A = np.column_stack([np.ones(int(keep.sum())), ranges[keep] ** 2])
    coef, _ = nnls(A, res[keep] ** 2)
    return math.sqrt(float(coef[0])), math.sqrt(float(coef[1]))


def long_run_factor(stamps: IntArray, landmark: IntArray, res: FloatArray,
                    window_s: float) -> float:
    """Return the ratio of the white-equivalent to the marginal variance of residuals.

    Residuals of one landmark's consecutive sightings less than ``window_s`` apart are
    correlated (the same viewpoint, the same bias); a white model of variance σ² then
    counts each as new information. With the pooled lag-one correlation ρ of those pairs
    (outliers, :data:`OUTLIER_MADS`, left out) an AR(1) sequence's long-run variance is
    σ² (1 + ρ) / (1 − ρ): that ratio, 1 when ρ ≤ 0.

    :param stamps: sighting stamps [ns]
    :param landmark: landmark index of each sighting
    :param res: residuals
    :param window_s: largest gap of a pair [s]
    :return: the ratio, ≥ 1
    """
    med = float(np.median(res))
    mad = 1.4826 * float(np.median(np.abs(res - med)))
    ok = np.abs(res - med) <= OUTLIER_MADS * mad if mad > 0.0 else np.ones(res.size, bool)
    order = np.lexsort((stamps, landmark))
    st_o, l_o, r_o, ok_o = stamps[order], landmark[order], res[order], ok[order]
    pair = (l_o[1:] == l_o[:-1]) & (np.diff(st_o) < window_s * 1e9) & ok_o[1:] & ok_o[:-1]
    if not np.any(pair):
        return 1.0
    y = r_o - float(np.mean(r_o[ok_o]))
    rho = float(np.sum(y[:-1][pair] * y[1:][pair]) / np.sum(y[ok_o] ** 2) * ok_o.sum()
                / pair.sum())
    rho = min(max(rho, 0.0), 0.95)
    return (1.0 + rho) / (1.0 - rho)


def sensor_residuals(pose: FloatArray, lm: FloatArray, r: FloatArray, b: FloatArray,
                     sensor: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Return the range and bearing residuals of detections for a sensor mounting pose.

    :param pose: robot poses (m, 3)
    :param lm: landmark positions (m, 2)
    :param r: measured ranges (m,)
    :param b: measured bearings (m,)
    :param sensor: (s_x, s_y, s_ψ) in the robot frame
    :return: (range residuals, wrapped bearing residuals)
    """
    ct, st = np.cos(pose[:, 2]), np.sin(pose[:, 2])
    xs = pose[:, 0] + ct * sensor[0] - st * sensor[1]
    ys = pose[:, 1] + st * sensor[0] + ct * sensor[1]
    dx, dy = lm[:, 0] - xs, lm[:, 1] - ys
    return (r - np.hypot(dx, dy),
            wrap_angles(b - (np.arctan2(dy, dx) - pose[:, 2] - sensor[2])))


def fit_sensor_pose(pose: FloatArray, lm: FloatArray, r: FloatArray, b: FloatArray
                    ) -> FloatArray:
    """Fit the sensor's mounting pose to detections against the truth (robust least squares).

    Residuals are scaled by their robust σ (MAD) at the zero pose; detections beyond
    :data:`OUTLIER_MADS` of it are left out; then (s_x, s_y, s_ψ) minimise the soft-L1 cost.

    :param pose: true robot poses (m, 3)
    :param lm: true landmark positions (m, 2)
    :param r: measured ranges (m,)
    :param b: measured bearings (m,)
    :return: (s_x, s_y, s_ψ)
    """
    from scipy.optimize import least_squares
    rr, bb = sensor_residuals(pose, lm, r, b, np.zeros(3))
    sr = 1.4826 * float(np.median(np.abs(rr - np.median(rr)))) or 1.0
    sb = 1.4826 * float(np.median(np.abs(bb - np.median(bb)))) or 1.0
    ok = (np.abs(rr - np.median(rr)) <= OUTLIER_MADS * sr) & \
        (np.abs(bb - np.median(bb)) <= OUTLIER_MADS * sb)

    def f(x: FloatArray) -> FloatArray:
        a, c = sensor_residuals(pose[ok], lm[ok], r[ok], b[ok], x)
        return np.concatenate([a / sr, c / sb])
    return np.asarray(least_squares(f, np.zeros(3), loss='soft_l1').x, dtype=np.float64)


#: Odometry aggregation scales of :func:`fit_odometry_noise` grow by this factor.
SCALE_STEP = 2.0
#: A scale is used only when the run holds at least this many windows of it.
MIN_WINDOWS = 8


def dead_reckoning_horizon(frame_stamps: IntArray) -> float:
    """Return the mean length of the sighting gap that holds a random instant: Σ g² / Σ g.

    The gaps g between consecutive frames with detections are the intervals the filter
    predicts on odometry alone; an instant picked uniformly lies in a gap of mean length
    Σ g² / Σ g (long gaps weigh by their length).

    :param frame_stamps: stamps of the frames with detections [ns]
    :return: the horizon [s] (0 for fewer than two frames)
    """
    st = np.unique(np.asarray(frame_stamps, dtype=np.int64))
    if st.size < 2:
        return 0.0
    g = np.diff(st).astype(np.float64) * 1e-9
    return float(np.sum(g ** 2) / np.sum(g))


def odometry_window_residuals(data: InputBag, window_s: float
                              ) -> tuple[FloatArray, FloatArray, float]:
    """Return the odometry's distance and heading errors over consecutive windows.

    Per window of ``window_s`` inside the truth's span (a last partial window left out):
    the travelled distance and heading change from odometry minus the truth's, and the
    mean of Σ T̄_k dt_k over the windows (the filter carries a sample's σ as the density
    σ²·T̄ over each interval dt_k, :class:`~ekf_fpga_slam.models.OdometryNoise`, T̄_k the
    :class:`~ekf_fpga_slam.models.OdometryPeriod` it uses there, so a window's variance
    is σ² Σ T̄_k dt_k).

    :param data: inputs with ground truth poses
    :param window_s: window length [s], > 0
    :return: (distance errors [m], heading errors [rad], mean Σ T̄_k dt_k [s²]); empty
        and 0 when fewer than two windows fit
    :raises BagError: if the data lacks ground truth
    """
    if data.truth is None or len(data.truth) < 2:
        raise BagError('odometry noise fitting needs ground truth poses, not None')
    o = data.odom
    t = (o.stamps - o.stamps[0]).astype(np.float64) * 1e-9
    dt = np.diff(t, append=t[-1])
    win = np.floor(t / window_s).astype(np.int64)
    n_w = int(win[-1])  # the last window may be partial: leave it out
    empty = np.zeros(0)
    if n_w < 2:
        return empty, empty, 0.0
    keep = win < n_w
    d_odo = np.bincount(win[keep], weights=(o.v * dt)[keep], minlength=n_w)
    th_odo = np.bincount(win[keep], weights=(o.omega * dt)[keep], minlength=n_w)
    period = np.append(odometry_periods(o.stamps), 0.0)
    sdt2 = np.bincount(win[keep], weights=(period * dt)[keep], minlength=n_w)
    # the truth's increments at the odometry stamps, along its local heading: the distance
    # travelled (an arc), not the chord of a window, which turning shortens
    at = np.append(o.stamps, o.stamps[-1])
    gt, valid = interpolate_poses(data.truth, at)
    step = np.diff(gt[:, :2], axis=0)
    yaw = np.unwrap(gt[:, 2])
    mid = yaw[:-1] + 0.5 * np.diff(yaw)
    d_true = np.bincount(win[keep], weights=(step[:, 0] * np.cos(mid)
                                             + step[:, 1] * np.sin(mid))[keep], minlength=n_w)
    th_true = np.bincount(win[keep], weights=np.diff(yaw)[keep], minlength=n_w)
    ok = valid[:-1] & valid[1:]
    inside = np.bincount(win[keep], weights=(~ok[keep]).astype(np.float64),
                         minlength=n_w) == 0.0
    if not np.any(inside):
        return empty, empty, 0.0
    return ((d_odo - d_true)[inside], (th_odo - th_true)[inside],
            float(np.mean(sdt2[inside])))


def fit_odometry_noise(data: InputBag, window_s: float = FIT_WINDOW_S, *,
                       horizon_s: float | None = 0.0,
                       frames: list[int] | None = None) -> tuple[float, float]:
    """Fit v_std and omega_std, white noise that bounds the odometry's drift up to a horizon.

    At one scale W (:func:`odometry_window_residuals`) σ = std(error) / sqrt(mean Σ T̄ dt).
    Commanded velocities are not white: their errors (a scale and a bias of v) add up
    faster than the square root of time, so σ fitted at the frame interval understates the
    drift the filter accumulates across a gap in the sightings. With a horizon, σ is the
    largest RMS-equivalent (bias included) over the scales ``window_s`` × 2^k up to it
    (each with at least :data:`MIN_WINDOWS` windows): a white density that is honest at
    every scale the filter dead-reckons over.

    :param data: inputs with ground truth poses
    :param window_s: the smallest scale [s], > 0
    :param horizon_s: the largest scale [s]; 0: ``window_s`` alone, std about the mean
        (as a single-scale fit); None: :func:`dead_reckoning_horizon` of ``frames``
    :param frames: stamps of the detections (for ``horizon_s=None``) [ns]
    :return: (v_std [m/s], omega_std [rad/s]); (0, 0) when the data are too short
    :raises ConfigError: if window_s is not > 0, or horizon_s is None without frames
    """
    if not window_s > 0.0:
        raise ConfigError(f'window_s must be > 0, not {window_s!r}')
    if horizon_s is None:
        if frames is None:
            raise ConfigError('a horizon from the data needs the frame stamps, not None')
        horizon_s = dead_reckoning_horizon(np.asarray(frames, dtype=np.int64))
    if horizon_s <= window_s:
        ed, eth, m = odometry_window_residuals(data, window_s)
        if m <= 0.0:
            return 0.0, 0.0
        return float(np.std(ed) / math.sqrt(m)), float(np.std(eth) / math.sqrt(m))
    best = (0.0, 0.0)
    w = window_s
    while w <= horizon_s * (1.0 + 1e-9):
        ed, eth, m = odometry_window_residuals(data, w)
        if m <= 0.0 or ed.size < MIN_WINDOWS:
            break
        best = (max(best[0], math.sqrt(float(np.mean(ed ** 2)) / m)),
                max(best[1], math.sqrt(float(np.mean(eth ** 2)) / m)))
        w *= SCALE_STEP
    return best


def fit_noise(data: InputBag, window_s: float = FIT_WINDOW_S, *,
              long_run: bool = False, sensor: bool = False,
              odometry_horizon_s: float | None = 0.0) -> dict[str, float]:
    """Fit the filter's noise values to a run against its ground truth.

    Measurement noise from the (range, bearing) residuals against the truth (robot pose
    interpolated at the frame stamp, surveyed landmark positions), outliers
    (:data:`OUTLIER_MADS`) left out: the range σ grows with
    the range (:func:`fit_range_noise`: range_std, range_std_per_m), the bearing σ is the
    RMS (bias included).
    Odometry noise: :func:`fit_odometry_noise` (at ``window_s``, or at every scale up to
    the dead-reckoning horizon). Nothing is inflated: the values are the data's.

    :param data: inputs with ground truth (truth poses and map, known ids)
    :param window_s: odometry window [s]
    :param long_run: scale the measurement variances by their :func:`long_run_factor`
    :param sensor: fit the sensor's mounting pose too (:func:`fit_sensor_pose`; residuals
        then from that pose) and return it as sensor_x, sensor_y, sensor_yaw
    :param odometry_horizon_s: :func:`fit_odometry_noise`'s horizon (0: ``window_s`` only;
        None: the data's :func:`dead_reckoning_horizon`)
    :return: range_std, range_std_per_m, bearing_std, v_std, omega_std (each at least
        :data:`MIN_NOISE`)
    :raises BagError: if the data lacks ground truth or measurements of known landmarks
    """
    if data.truth is None or data.truth_map is None or len(data.truth) < 2:
        raise BagError('noise fitting needs ground truth poses and landmarks, not None')
    tm = data.truth_map
    lut = {int(i): k for k, i in enumerate(tm.ids.tolist())}
    fr_st, fr_r, fr_b, fr_l = [], [], [], []
    for f in data.frames:
        for j, lid in enumerate(f.ids.tolist()):
            if lid in lut:
                fr_st.append(f.stamp_ns)
                fr_l.append(lut[lid])
                fr_r.append(float(f.ranges[j]))
                fr_b.append(float(f.bearings[j]))
    if not fr_st:
        raise BagError('noise fitting needs detections of known landmarks, not none')
    pose = interpolate_poses(data.truth, np.asarray(fr_st, dtype=np.int64))[0]
    lm_xy = tm.xy[np.asarray(fr_l)]
    r_a, b_a = np.asarray(fr_r), np.asarray(fr_b)
    mount = fit_sensor_pose(pose, lm_xy, r_a, b_a) if sensor else np.zeros(3)
    r_res, b_res = sensor_residuals(pose, lm_xy, r_a, b_a, mount)
    r_std, r_per_m = fit_range_noise(r_a, r_res)
    out = {'range_std': r_std, 'range_std_per_m': r_per_m, 'bearing_std': robust_rms(b_res)}
    if sensor:
        out.update(sensor_x=float(mount[0]), sensor_y=float(mount[1]),
                   sensor_yaw=float(mount[2]))
    if long_run:
        st_a, l_a = np.asarray(fr_st, dtype=np.int64), np.asarray(fr_l)
        fr = long_run_factor(st_a, l_a, r_res, window_s)
        fb = long_run_factor(st_a, l_a, b_res, window_s)
        out = {'range_std': r_std * math.sqrt(fr), 'range_std_per_m': r_per_m * math.sqrt(fr),
               'bearing_std': out['bearing_std'] * math.sqrt(fb)}
    v_std, omega_std = fit_odometry_noise(data, window_s, horizon_s=odometry_horizon_s,
                                          frames=fr_st)
    if v_std > 0.0:
        out['v_std'], out['omega_std'] = v_std, omega_std
    for k, lo in MIN_NOISE.items():
        out[k] = max(out.get(k, lo), lo)
    return out


#: Lags tried by :func:`fit_odometry_lag` [s] (the robots' commanded velocities lead their
#: motion by 0.16–0.18 s in Dataset 6).
LAG_GRID_S = np.arange(0.0, 0.5001, 0.01)
#: Grid step of the truth's yaw rate in :func:`fit_odometry_lag` [s].
LAG_STEP_S = 0.02


def fit_odometry_lag(odom: OdomSeries, truth: PoseSeries) -> float:
    """Fit the lag of the commanded ω behind which the robot turns.

    The truth's yaw rate on a grid of :data:`LAG_STEP_S` (central differences of the
    unwrapped, interpolated yaw) against the odometry ω held at (grid − lag): the lag of
    :data:`LAG_GRID_S` with the least mean squared difference.

    :param odom: the odometry (commanded velocities)
    :param truth: the true poses
    :return: the lag [s] (0 when the truth is too short to tell)
    """
    step = round(LAG_STEP_S * 1e9)
    lo = max(int(odom.stamps[0]), int(truth.stamps[0])) + round(LAG_GRID_S[-1] * 1e9)
    hi = min(int(odom.stamps[-1]), int(truth.stamps[-1]))
    if hi - lo < 100 * step:
        return 0.0
    grid = np.arange(lo, hi, step, dtype=np.int64)
    yaw = np.unwrap(interpolate_poses(truth, grid)[0][:, 2])
    rate = np.gradient(yaw, LAG_STEP_S)
    mse = [float(np.mean((odom.omega[np.searchsorted(odom.stamps, grid - round(lag * 1e9),
                                                      side='right') - 1] - rate) ** 2))
           for lag in LAG_GRID_S.tolist()]
    return float(LAG_GRID_S[int(np.argmin(mse))])


def starts_empty() -> IntArray:
    """Return an empty index array.

    :return: int64 array of length 0
    """
    return np.zeros(0, dtype=np.int64)


def load_run(dataset_dir: str | Path, robot: int, *, strip_ids: bool = False,
             duration: float | None = None, lag: bool = False,
             long_run: bool = False, sensor: bool = False,
             odometry_horizon_s: float | None = 0.0) -> MrclamRun:
    """Load and convert one robot's run (pure: arrays in memory, no bag written).

    :param dataset_dir: the ``MRCLAM_DatasetK`` directory
    :param robot: robot number 1–5
    :param strip_ids: write id −1 for every detection (noise is fitted with the ids)
    :param duration: keep only this many seconds after the first odometry row
    :param lag: stamp each odometry row later by the lag :func:`fit_odometry_lag` finds
        (when its commanded velocity takes effect)
    :param long_run: fit white-equivalent measurement noise (:func:`long_run_factor`)
    :param sensor: fit the sensor's mounting pose (:func:`fit_sensor_pose`)
    :param odometry_horizon_s: the odometry fit's horizon (:func:`fit_odometry_noise`; 0,
        the default: the frame interval alone; None: the data's
        :func:`dead_reckoning_horizon`)
    :return: the run
    :raises ConfigError: if robot or duration is out of range
    :raises BagError: if a file is missing or malformed
    """
    if robot not in ROBOT_SUBJECTS:
        raise ConfigError(f'robot must be 1..5, not {robot!r}')
    if duration is not None and not duration > 0.0:
        raise ConfigError(f'duration must be > 0, not {duration!r}')
    d = Path(dataset_dir)
    bc = _load(d / 'Barcodes.dat', 2).astype(np.int64)
    lm = _load(d / 'Landmark_Groundtruth.dat', 3)
    od = _load(d / f'Robot{robot}_Odometry.dat', 3)
    ms = _load(d / f'Robot{robot}_Measurement.dat', 4)
    gt = _load(d / f'Robot{robot}_Groundtruth.dat', 4)
    od_ns = seconds_to_ns(od[:, 0])
    if od_ns.size == 0:
        raise BagError(f'Robot{robot}_Odometry.dat must have rows, it has none')
    o_order = np.argsort(od_ns, kind='stable')           # file order within equal stamps
    od_ns, od = od_ns[o_order], od[o_order]
    t_start = int(od_ns[0])
    t_end = int(od_ns[-1]) if duration is None else t_start + round(duration * 1e9)
    ko = od_ns <= t_end
    odom = OdomSeries(od_ns[ko], od[ko, 1].copy(), od[ko, 2].copy())
    # ground truth: from the last sample at or before the first odometry row to t_end
    g_ns = seconds_to_ns(gt[:, 0])
    g_order = np.argsort(g_ns, kind='stable')
    g_ns, gt = g_ns[g_order], gt[g_order]
    first = max(int(np.searchsorted(g_ns, t_start, side='right')) - 1, 0)
    last = int(np.searchsorted(g_ns, t_end, side='right')) + 1
    truth = PoseSeries(g_ns[first:last], gt[first:last, 1:4].copy())
    if len(truth) < 2 or truth.stamps[0] > t_start:
        raise BagError(f'ground truth must cover the first odometry stamp {t_start} ns, '
                       f'robot {robot} truth starts at {int(g_ns[0]) if g_ns.size else None}')
    truth_map = LandmarkMap(lm[:, 0].astype(np.int64), lm[:, 1:3].copy())
    # measurements: barcode → subject, drop robots and spurious barcodes, group by stamp
    lut = dict(zip(bc[:, 1].tolist(), bc[:, 0].tolist(), strict=True))
    m_ns = seconds_to_ns(ms[:, 0])
    m_order = np.argsort(m_ns, kind='stable')
    m_ns, ms = m_ns[m_order], ms[m_order]
    inwin = (m_ns >= t_start) & (m_ns <= t_end)
    m_ns, ms = m_ns[inwin], ms[inwin]
    subj = np.array([lut.get(int(b), -1) for b in ms[:, 1].astype(np.int64).tolist()],
                    dtype=np.int64)
    spurious = subj < 0
    robots = np.isin(subj, np.asarray(ROBOT_SUBJECTS))
    keep = ~spurious & ~robots
    m_ns, ms, subj = m_ns[keep], ms[keep], subj[keep]
    ids = np.full_like(subj, -1) if strip_ids else subj
    frames: list[DetectionFrame] = []
    known: list[DetectionFrame] = []                      # with the ids, for noise fitting
    starts = np.flatnonzero(np.r_[True, m_ns[1:] != m_ns[:-1]]) if m_ns.size else starts_empty()
    ends = np.r_[starts[1:], m_ns.size].astype(np.int64)
    for a, b in zip(starts.tolist(), ends.tolist(), strict=True):
        f = DetectionFrame.from_range_bearing(int(m_ns[a]), ms[a:b, 2], ms[a:b, 3], ids[a:b],
                                              'camera')
        frames.append(f)
        known.append(DetectionFrame(f.stamp_ns, f.xy, subj[a:b], f.frame_id))
    if lag:
        shift = round(fit_odometry_lag(odom, truth) * 1e9)
        keep_o = odom.stamps + shift <= t_end
        odom = OdomSeries(odom.stamps[keep_o] + shift, odom.v[keep_o], odom.omega[keep_o])
        t_start += shift
    data = InputBag(odom, frames, truth, truth_map)
    noise_src = InputBag(odom, known, truth, truth_map)
    noise = fit_noise(noise_src, long_run=long_run, sensor=sensor,
                      odometry_horizon_s=odometry_horizon_s)
    p0 = interpolate_poses(truth, np.array([t_start], dtype=np.int64))[0][0]
    params = {'sensor_x': 0.0, 'sensor_y': 0.0, 'sensor_yaw': 0.0, **noise,  # noise wins
              'init_x': float(p0[0]), 'init_y': float(p0[1]), 'init_yaw': float(p0[2]),
              'init_pos_std': 0.001, 'init_yaw_std': 0.001}
    return MrclamRun(robot, data, params, int(robots.sum()), int(spurious.sum()),
                     int(keep.sum()))


def convert(dataset_dir: str | Path, robot: int, out: str | Path, *, strip_ids: bool = False,
            duration: float | None = None) -> MrclamRun:
    """Convert one robot's run into a rosbag2 directory (MCAP) with ``out/params.yaml``.

    :param dataset_dir: the ``MRCLAM_DatasetK`` directory
    :param robot: robot number 1–5
    :param out: the bag directory to create
    :param strip_ids: write id −1 for every detection
    :param duration: keep only this many seconds after the first odometry row
    :return: the converted run
    """
    run = load_run(dataset_dir, robot, strip_ids=strip_ids, duration=duration)
    write_input_bag(out, run.data, params=run.params, with_ids=True)
    return run


def cli_convert(args: argparse.Namespace) -> int:
    """Run ``ekf-fpga-slam convert mrclam DATASET_DIR --robot N --out BAG [--strip-ids]``.

    :param args: parsed arguments
    :return: exit status 0
    :raises ConfigError: for a format other than mrclam
    """
    if args.format != 'mrclam':
        raise ConfigError(f"format must be 'mrclam', not {args.format!r}")
    run = convert(args.dataset_dir, args.robot, args.out, strip_ids=args.strip_ids,
                  duration=getattr(args, 'duration', None))
    p = run.params
    print(f'wrote {args.out}: robot {run.robot}, {len(run.data.odom)} odometry rows, '
          f'{len(run.data.frames)} frames ({run.measurement_rows} detections; dropped '
          f'{run.dropped_robot_rows} robot and {run.dropped_spurious_rows} spurious rows); '
          f"noise range {p['range_std']:.3g} m + {p['range_std_per_m']:.3g}·r, "
          f"bearing {p['bearing_std']:.3g} rad, "
          f"v {p['v_std']:.3g} m/s, omega {p['omega_std']:.3g} rad/s")
    return 0
