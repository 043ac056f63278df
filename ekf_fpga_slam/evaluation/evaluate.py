"""Accuracy of a recorded run against the ground truth: pure metrics, then bag reading.

Metrics (pure functions over numpy arrays):

- pose: position ATE RMSE, heading RMSE (wrap-safe), final and maximum position error,
  of the estimated ``slam/pose`` against ``ground_truth/odom`` interpolated at the pose
  stamps (poses outside the truth's time span are left out and counted);
- consistency: 3-dof pose NEES eᵀP⁻¹e with P the (x, y, yaw) block of the pose covariance,
  its mean, the share of poses below the 95 % χ²₃ bound, and the 95 % band of the mean.
  One run's NEES is correlated over many seconds, so the band is that of the mean of
  n_eff = n / τ independent χ²₃ samples, n the samples taken 1 s apart and τ their
  integrated autocorrelation time (:func:`integrated_autocorrelation_time`); the band that
  treats the 1 s samples as independent (τ = 1, narrower) is reported beside it;
- map: landmark RMSE over matched landmarks, matched by id (known ids) or by position
  (greedy nearest pairs within a gate, unknown ids), with the matched and spurious shares;
- accelerator: emulated cycles and time per iteration, bytes per bank and real-time margin
  from ``/diagnostics`` when present (missing keys are left out, never guessed);
- breakdown: whether the run's state broke down (:func:`breakdown_findings`): the
  accelerator said so on ``/diagnostics``, or a published pose or landmark is not finite or
  carries a covariance that is not positive semi-definite. Its figures are then not those
  of an estimate, and the report and the table say so first.
"""
from __future__ import annotations

import math
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree
from scipy.stats import chi2

from ekf_fpga_slam.bags.storage import read_bag
from ekf_fpga_slam.bags.streams import (
    LANDMARKS,
    DiagnosticRecord,
    Estimates,
    FloatArray,
    IntArray,
    LandmarkMap,
    PoseSeries,
    pointcloud2_array,
    read_estimate_bag,
    read_input_bag,
)
from ekf_fpga_slam.errors import BagError, ConfigError
from ekf_fpga_slam.evaluation.interpolate import interpolate_poses
from ekf_fpga_slam.models import wrap_angles

#: The χ²₃ 95 % bound on a single pose's NEES.
NEES_BOUND_95 = float(chi2.ppf(0.95, 3))

#: ``/diagnostics`` KeyValue names evaluate reads (normalised: lower case, ``_`` for
#: spaces and dashes), first match wins; the first names are what accelerator_node publishes
#: (``accelerator/server.py``). Bytes per bank: the sum of every key naming a bank number
#: and bytes, e.g. ``bank0_read_bytes`` + ``bank0_written_bytes``, ``bytes_bank_1``.
DIAG_KEYS: dict[str, tuple[str, ...]] = {
    'cycles': ('emulated_cycles', 'cycles', 'cycles_per_iteration', 'iteration_cycles'),
    'time_s': ('emulated_time_s', 'emulated_time', 'iteration_time_s', 'time_s'),
    'margin': ('realtime_margin_s', 'real_time_margin', 'realtime_margin', 'rt_margin',
               'margin'),
    'features': ('features', 'n_features', 'map_size', 'landmarks'),
}
_BANK_RE = re.compile(r'bank_?(\d+).*bytes|bytes.*bank_?(\d+)')


# -- pose metrics ----------------------------------------------------------------------------
def pose_errors(est: FloatArray, truth: FloatArray) -> FloatArray:
    """Return estimate − truth per pose with the yaw difference wrapped to [−π, π).

    :param est: (m, 3)
    :param truth: (m, 3)
    :return: (m, 3)
    """
    e = np.asarray(est, dtype=np.float64) - np.asarray(truth, dtype=np.float64)
    e[:, 2] = wrap_angles(e[:, 2])
    return e


def ate_rmse(err: FloatArray) -> float:
    """Position ATE RMSE: sqrt(mean(dx² + dy²)).

    :param err: (m, 3) or (m, 2) errors
    :return: the RMSE [m] (nan for no poses)
    """
    if err.shape[0] == 0:
        return math.nan
    return float(np.sqrt(np.mean(err[:, 0] ** 2 + err[:, 1] ** 2)))


def heading_rmse(err: FloatArray) -> float:
    """Heading RMSE of wrapped yaw errors.

    :param err: (m, 3) errors (yaw already wrapped)
    :return: the RMSE [rad] (nan for no poses)
    """
    if err.shape[0] == 0:
        return math.nan
    return float(np.sqrt(np.mean(wrap_angles(err[:, 2]) ** 2)))


def nees(err: FloatArray, cov: FloatArray) -> FloatArray:
    """Return the normalised estimation error squared eᵀP⁻¹e per pose.

    :param err: (m, k) errors
    :param cov: (m, k, k) covariances
    :return: (m,) NEES, nan where P is not positive definite
    """
    m = err.shape[0]
    out = np.full(m, np.nan)
    if m == 0:
        return out
    c = np.asarray(cov, dtype=np.float64)
    c = 0.5 * (c + np.swapaxes(c, 1, 2))
    w = np.linalg.eigvalsh(c)
    ok = np.all(w > 0.0, axis=1) & np.all(np.isfinite(c.reshape(m, -1)), axis=1)
    if np.any(ok):
        sol = np.linalg.solve(c[ok], err[ok][..., None])[..., 0]
        out[ok] = np.einsum('ij,ij->i', err[ok], sol)
    return out


def nees_mean_band(n: float, dof: int = 3, conf: float = 0.95) -> tuple[float, float]:
    """Two-sided band of the mean of n independent χ²_dof samples.

    :param n: number of samples (an effective number may be fractional), ≥ 1
    :param dof: degrees of freedom
    :param conf: confidence
    :return: (low, high)
    :raises ConfigError: if n < 1
    """
    if n < 1:
        raise ConfigError(f'n must be >= 1, not {n!r}')
    a = 0.5 * (1.0 - conf)
    return float(chi2.ppf(a, dof * n) / n), float(chi2.ppf(1.0 - a, dof * n) / n)


def integrated_autocorrelation_time(x: FloatArray, window: float = 5.0) -> float:
    """Return the integrated autocorrelation time τ = 1 + 2 Σ_k ρ_k of a series, in samples.

    The sum runs over lags k ≤ M with Sokal's automatic window: the smallest M ≥ window·τ(M)
    (A. Sokal, "Monte Carlo methods in statistical mechanics", 1997). The mean of n samples
    then has the variance of n / τ independent ones.

    :param x: the series (n,)
    :param window: Sokal's c, > 0
    :return: τ ≥ 1 (1 for fewer than 3 samples or a constant series)
    :raises ConfigError: if window is not > 0
    """
    if not window > 0.0:
        raise ConfigError(f'window must be > 0, not {window!r}')
    y = np.asarray(x, dtype=np.float64)
    n = y.size
    y = y - y.mean() if n else y
    if n < 3 or not np.any(y):
        return 1.0
    f = np.fft.rfft(y, 2 * n)
    acf = np.fft.irfft(f * np.conj(f))[:n]
    rho = acf / acf[0]
    tau = np.cumsum(2.0 * rho[1:]) + 1.0          # τ(M) for M = 1 … n − 1
    ok = np.flatnonzero(np.arange(1, n) >= window * tau)
    m = int(ok[0]) if ok.size else n - 2
    return max(1.0, float(tau[m]))


def subsample_every(stamps: IntArray, period_ns: int) -> IntArray:
    """Return the indices of the first stamp in each period (for roughly independent samples).

    :param stamps: (m,) non-decreasing stamps [ns]
    :param period_ns: the period [ns], > 0
    :return: indices
    """
    if stamps.size == 0:
        return np.zeros(0, dtype=np.int64)
    bins = (stamps - stamps[0]) // period_ns
    _, first = np.unique(bins, return_index=True)
    return np.asarray(first, dtype=np.int64)


@dataclass
class PoseMetrics:
    """Pose accuracy and consistency.

    :ivar stamps: (m,) stamps of the evaluated poses
    :ivar errors: (m, 3) errors
    :ivar sigma: (m, 3) standard deviations from the covariances (nan if absent)
    :ivar nees: (m,) NEES (nan where P is not positive definite)
    :ivar left_out: poses outside the truth's time span
    """

    stamps: IntArray
    errors: FloatArray
    sigma: FloatArray
    nees: FloatArray
    left_out: int

    def summary(self) -> dict[str, Any]:
        """Return the scalar figures.

        :return: name → value (None where undefined)
        """
        e = self.errors
        pos = np.hypot(e[:, 0], e[:, 1]) if e.shape[0] else np.zeros(0)
        good = np.isfinite(self.nees)
        out: dict[str, Any] = {
            'poses': int(e.shape[0]),
            'poses_outside_truth': int(self.left_out),
            'ate_rmse_m': _num(ate_rmse(e)),
            'heading_rmse_rad': _num(heading_rmse(e)),
            'final_position_error_m': _num(float(pos[-1])) if pos.size else None,
            'max_position_error_m': _num(float(pos.max())) if pos.size else None,
            'nees_mean': None, 'nees_share_in_95': None, 'nees_bound_95': NEES_BOUND_95,
            'nees_mean_band_95': None, 'nees_samples_1hz': 0,
            'nees_autocorrelation_s': None, 'nees_effective_samples': None,
            'nees_mean_band_95_independent_1hz': None,
        }
        if np.any(good):
            out['nees_mean'] = float(np.mean(self.nees[good]))
            out['nees_share_in_95'] = float(np.mean(self.nees[good] <= NEES_BOUND_95))
            idx = subsample_every(self.stamps[good], 1_000_000_000)
            n1 = max(idx.size, 1)
            tau = integrated_autocorrelation_time(self.nees[good][idx])
            n_eff = max(n1 / tau, 1.0)
            out['nees_samples_1hz'] = int(idx.size)
            out['nees_autocorrelation_s'] = tau
            out['nees_effective_samples'] = n_eff
            out['nees_mean_band_95'] = list(nees_mean_band(n_eff))
            out['nees_mean_band_95_independent_1hz'] = list(nees_mean_band(n1))
        return out


def _band(b: list[float] | None) -> str:
    return '—' if b is None else f'[{b[0]:.3g}, {b[1]:.3g}]'


def _num(x: float) -> float | None:
    return None if not math.isfinite(x) else float(x)


def pose_metrics(est: PoseSeries, truth: PoseSeries) -> PoseMetrics:
    """Compare an estimated pose stream with the ground truth.

    :param est: estimated poses (cov may be None)
    :param truth: true poses
    :return: the metrics
    """
    gt, valid = interpolate_poses(truth, est.stamps)
    err = pose_errors(est.poses[valid], gt[valid])
    m = err.shape[0]
    if est.cov is not None:
        cov = est.cov[valid]
        sig = np.sqrt(np.clip(np.diagonal(cov, axis1=1, axis2=2), 0.0, None))
        nn = nees(err, cov)
    else:
        sig = np.full((m, 3), np.nan)
        nn = np.full(m, np.nan)
    return PoseMetrics(est.stamps[valid], err, sig, nn, int((~valid).sum()))


# -- map metrics ----------------------------------------------------------------------------
def match_by_id(est: LandmarkMap, truth: LandmarkMap) -> tuple[IntArray, IntArray]:
    """Pair estimated and true landmarks with equal ids ≥ 0 (each id once, first wins).

    :param est: estimated map
    :param truth: true map
    :return: (estimate indices, truth indices)
    """
    t_ids = np.asarray(truth.ids, dtype=np.int64)
    e_ids = np.asarray(est.ids, dtype=np.int64)
    if t_ids.size == 0 or e_ids.size == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    order = np.argsort(t_ids, kind='stable')
    sorted_ids = t_ids[order]
    _, first = np.unique(e_ids, return_index=True)
    cand = np.zeros(e_ids.size, dtype=bool)
    cand[first] = True
    pos = np.clip(np.searchsorted(sorted_ids, e_ids), 0, sorted_ids.size - 1)
    ei = np.flatnonzero(cand & (e_ids >= 0) & (sorted_ids[pos] == e_ids))
    return ei.astype(np.int64), order[pos[ei]].astype(np.int64)


def match_by_position(est: LandmarkMap, truth: LandmarkMap, gate: float
                      ) -> tuple[IntArray, IntArray]:
    """Pair estimated and true landmarks greedily, nearest pairs first, within a gate.

    :param est: estimated map
    :param truth: true map
    :param gate: largest distance of a pair [m], > 0
    :return: (estimate indices, truth indices)
    :raises ConfigError: if gate is not > 0
    """
    if not gate > 0.0:
        raise ConfigError(f'gate must be > 0, not {gate!r}')
    if len(est) == 0 or len(truth) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    pairs = cKDTree(est.xy).sparse_distance_matrix(cKDTree(truth.xy), gate,
                                                   output_type='ndarray')
    order = np.argsort(pairs['v'], kind='stable')
    used_e = np.zeros(len(est), dtype=bool)
    used_t = np.zeros(len(truth), dtype=bool)
    ei, ti = [], []
    for i, j in zip(pairs['i'][order].tolist(), pairs['j'][order].tolist(), strict=True):
        if not used_e[i] and not used_t[j]:
            used_e[i] = used_t[j] = True
            ei.append(i)
            ti.append(j)
    return np.asarray(ei, dtype=np.int64), np.asarray(ti, dtype=np.int64)


def landmark_metrics(est: LandmarkMap, truth: LandmarkMap, *, by_id: bool,
                     gate: float = 1.0) -> dict[str, Any]:
    """Landmark RMSE over matched pairs, with matched and spurious shares.

    :param est: estimated map
    :param truth: true map
    :param by_id: match by id (else by position within gate)
    :param gate: position gate [m]
    :return: landmarks_estimated, landmarks_true, matched, landmark_rmse_m,
        matched_share (of the estimates), spurious_share (of the estimates),
        truth_coverage (share of the true landmarks matched), matched_by
    """
    ei, ti = match_by_id(est, truth) if by_id else match_by_position(est, truth, gate)
    n_e, n_t, n_m = len(est), len(truth), int(ei.size)
    rmse = (float(np.sqrt(np.mean(np.sum((est.xy[ei] - truth.xy[ti]) ** 2, axis=1))))
            if n_m else None)
    return {
        'matched_by': 'id' if by_id else f'position (gate {gate:g} m)',
        'landmarks_estimated': n_e, 'landmarks_true': n_t, 'landmarks_matched': n_m,
        'landmark_rmse_m': rmse,
        'matched_share': n_m / n_e if n_e else None,
        'spurious_share': (n_e - n_m) / n_e if n_e else None,
        'truth_coverage': n_m / n_t if n_t else None,
    }


# -- accelerator figures ---------------------------------------------------------------------
def _norm_key(k: str) -> str:
    return re.sub(r'[\s\-]+', '_', k.strip().lower())


def _float(v: str) -> float | None:
    try:
        x = float(v)
    except ValueError:
        return None
    return x if math.isfinite(x) else None


@dataclass
class AcceleratorSeries:
    """Per-iteration accelerator figures parsed from ``/diagnostics`` (nan where missing).

    :ivar stamps: (k,) stamps
    :ivar cycles: (k,) emulated cycles
    :ivar time_s: (k,) emulated time [s]
    :ivar margin: (k,) real-time margin
    :ivar features: (k,) map size
    :ivar bank_bytes: bank number → (k,) bytes
    """

    stamps: IntArray
    cycles: FloatArray
    time_s: FloatArray
    margin: FloatArray
    features: FloatArray
    bank_bytes: dict[int, FloatArray]

    def __len__(self) -> int:
        """Return the number of statuses."""
        return int(self.stamps.size)


def accelerator_series(records: Iterable[DiagnosticRecord]) -> AcceleratorSeries:
    """Pick the accelerator's statuses and parse their figures.

    A status is the accelerator's when its name contains ``accel`` or it carries a cycle or
    time key of :data:`DIAG_KEYS`.

    :param records: diagnostic statuses
    :return: the series (empty when there are none)
    """
    rows: list[tuple[int, dict[str, float | None], dict[int, float]]] = []
    for r in records:
        vals = {_norm_key(k): v for k, v in r.values.items()}
        got: dict[str, float | None] = {}
        for name, keys in DIAG_KEYS.items():
            got[name] = next((_float(vals[k]) for k in keys if k in vals), None)
        banks: dict[int, float] = {}
        for k, v in vals.items():
            mt = _BANK_RE.search(k)
            x = _float(v)
            if mt and x is not None:
                b = int(mt.group(1) or mt.group(2))
                banks[b] = banks.get(b, 0.0) + x
        if 'accel' in r.name.lower() or got['cycles'] is not None or got['time_s'] is not None:
            rows.append((r.stamp_ns, got, banks))
    n_rows = len(rows)

    def col(name: str) -> FloatArray:
        return np.array([np.nan if g[name] is None else g[name] for _, g, _ in rows],
                        dtype=np.float64).reshape(n_rows)

    all_banks = sorted({b for _, _, bb in rows for b in bb})
    bank = {b: np.array([bb.get(b, np.nan) for _, _, bb in rows], dtype=np.float64)
            for b in all_banks}
    return AcceleratorSeries(np.array([s for s, _, _ in rows], dtype=np.int64), col('cycles'),
                             col('time_s'), col('margin'), col('features'), bank)


def accelerator_summary(acc: AcceleratorSeries) -> dict[str, Any] | None:
    """Summarise the accelerator's figures.

    :param acc: the series
    :return: iterations, mean/max emulated cycles and time per iteration, mean bytes per
        bank, min/mean real-time margin (keys only for figures present), or None if empty
    """
    if len(acc) == 0:
        return None
    out: dict[str, Any] = {'iterations': len(acc)}

    def stat(name: str, a: FloatArray, fns: Sequence[str]) -> None:
        g = a[np.isfinite(a)]
        if g.size:
            for fn in fns:
                out[f'{name}_{fn}'] = float(getattr(np, fn)(g))

    stat('emulated_cycles', acc.cycles, ('mean', 'max'))
    stat('emulated_time_s', acc.time_s, ('mean', 'max'))
    stat('real_time_margin', acc.margin, ('min', 'mean'))
    if acc.bank_bytes:
        out['bank_bytes_mean'] = {str(b): float(np.nanmean(v))
                                  for b, v in acc.bank_bytes.items()}
    return out


#: The soft-core's /diagnostics counters evaluate reports (``softcore_node``'s ``total_*``).
SOFTCORE_TOTALS = ('frames', 'updates', 'rejected', 'known_gated', 'new_landmarks',
                   'deleted', 'failed_ops')


def softcore_summary(records: Iterable[DiagnosticRecord]) -> dict[str, int] | None:
    """Return the soft-core's counters from its last health status.

    :param records: diagnostic statuses
    :return: each of :data:`SOFTCORE_TOTALS` present (``known_gated``: known-id detections
        the innovation gate left out), or None without a soft-core status
    """
    last: dict[str, str] | None = None
    for r in records:
        vals = {_norm_key(k): v for k, v in r.values.items()}
        if 'total_frames' in vals:
            last = vals
    if last is None:
        return None
    out: dict[str, int] = {}
    for k in SOFTCORE_TOTALS:
        x = _float(last.get(f'total_{k}', ''))
        if x is not None:
            out[k] = int(x)
    return out


# -- breakdown -------------------------------------------------------------------------------
#: a published covariance whose smallest eigenvalue is below −this × its largest variance is
#: not positive semi-definite (float32 rounding leaves about 1e-7)
PSD_TOL = 1e-4


def _not_psd(cov: FloatArray) -> npt.NDArray[np.bool_]:
    """Per matrix of (k, d, d): non-finite, or not positive semi-definite beyond rounding."""
    c = np.asarray(cov, dtype=np.float64)
    k = c.shape[0]
    if k == 0:
        return np.zeros(0, dtype=bool)
    finite = np.all(np.isfinite(c.reshape(k, -1)), axis=1)
    bad = ~finite
    if np.any(finite):
        cf = c[finite]
        w = np.linalg.eigvalsh(0.5 * (cf + np.swapaxes(cf, 1, 2)))
        scale = np.abs(np.diagonal(cf, axis1=1, axis2=2)).max(axis=1)
        bad[np.flatnonzero(finite)] = w[:, 0] < -PSD_TOL * scale
    out: npt.NDArray[np.bool_] = bad
    return out


def breakdown_findings(est: Estimates) -> dict[str, Any]:
    """Find the signs that a run's state broke down.

    :param est: the recorded estimates (poses, final map, ``/diagnostics``)
    :return: ``detected`` (bool), ``reasons`` (what was found, in words) and
        ``first_stamp_ns`` (the first published pose found broken, or the first
        diagnostic saying so; None when neither)
    """
    reasons: list[str] = []
    first: int | None = None
    for r in est.diagnostics:
        vals = {_norm_key(k): v for k, v in r.values.items()}
        n = _float(vals.get('health_breakdowns', ''))
        if n is not None and n > 0:
            reasons.append(f"the accelerator reported a breakdown on /diagnostics ({r.name}): "
                           f"{vals.get('health_breakdown', '') or r.message}")
            first = int(r.stamp_ns)
            break
    p = est.poses
    bad_pose = ~np.all(np.isfinite(np.asarray(p.poses, dtype=np.float64).reshape(
        len(p.stamps), -1)), axis=1)
    if p.cov is not None:
        bad_pose |= _not_psd(p.cov)
    if np.any(bad_pose):
        k = int(np.flatnonzero(bad_pose)[0])
        reasons.append(f'{int(bad_pose.sum())} of {bad_pose.size} published poses are not '
                       'finite or have a covariance that is not positive semi-definite '
                       f'(the first at stamp {int(p.stamps[k])})')
        first = int(p.stamps[k]) if first is None else min(first, int(p.stamps[k]))
    m = est.final_map
    if m is not None and len(m):
        bad_lm = ~np.all(np.isfinite(np.asarray(m.xy, dtype=np.float64)), axis=1)
        if m.cov is not None:
            bad_lm |= _not_psd(m.cov)
        if np.any(bad_lm):
            reasons.append(f'{int(bad_lm.sum())} of {bad_lm.size} landmarks of the final map '
                           'are not finite or have a covariance that is not positive '
                           'semi-definite')
    return {'detected': bool(reasons), 'reasons': reasons, 'first_stamp_ns': first}


# -- the whole evaluation --------------------------------------------------------------------
@dataclass
class Evaluation:
    """Everything evaluate computed (figures draw from it).

    :ivar report: the JSON-able summary
    :ivar pose: the pose metrics
    :ivar estimates: the recorded estimates
    :ivar truth: the true poses
    :ivar truth_map: the true landmarks or None
    :ivar accelerator: the accelerator series
    """

    report: dict[str, Any]
    pose: PoseMetrics
    estimates: Estimates
    truth: PoseSeries
    truth_map: LandmarkMap | None
    accelerator: AcceleratorSeries


def evaluate(est: Estimates, truth: PoseSeries, truth_map: LandmarkMap | None, *,
             by_id: bool = True, gate: float = 1.0) -> Evaluation:
    """Evaluate estimates against the ground truth.

    :param est: the recorded estimates
    :param truth: the true poses
    :param truth_map: the true landmarks (None: no map figures)
    :param by_id: match landmarks by id (else by position)
    :param gate: position gate for matching [m]
    :return: the evaluation
    """
    pm = pose_metrics(est.poses, truth)
    report: dict[str, Any] = {'breakdown': breakdown_findings(est), 'pose': pm.summary()}
    if truth_map is not None and est.final_map is not None:
        report['map'] = landmark_metrics(est.final_map, truth_map, by_id=by_id, gate=gate)
    else:
        report['map'] = None
    acc = accelerator_series(est.diagnostics)
    report['accelerator'] = accelerator_summary(acc)
    report['softcore'] = softcore_summary(est.diagnostics)
    return Evaluation(report, pm, est, truth, truth_map, acc)


def truth_has_known_ids(bag: str | Path) -> bool:
    """Whether the input ``landmarks`` of a bag carry known ids (any id ≥ 0).

    :param bag: the truth/input bag
    :return: True if some detection has an id ≥ 0
    """
    for m in read_bag(bag, [LANDMARKS]):
        pts = pointcloud2_array(m.msg)
        if 'id' in (pts.dtype.names or ()) and np.any(pts['id'] >= 0):
            return True
    return False


def evaluate_bags(out: str | Path, truth_bag: str | Path, *, match: str = 'auto',
                  gate: float = 1.0) -> Evaluation:
    """Read a recorded run and its truth bag, and evaluate.

    :param out: the recorded run (``slam/*``, ``/diagnostics``)
    :param truth_bag: the bag with ``ground_truth/*`` (and the inputs)
    :param match: ``'id'``, ``'position'`` or ``'auto'`` (by id when the inputs carry ids)
    :param gate: position gate [m]
    :return: the evaluation
    :raises BagError: if the truth bag has no ``ground_truth/odom``
    :raises ConfigError: if match is not one of the three
    """
    if match not in ('auto', 'id', 'position'):
        raise ConfigError(f"match must be 'auto', 'id' or 'position', not {match!r}")
    est = read_estimate_bag(out)
    data = read_input_bag(truth_bag)
    if data.truth is None:
        raise BagError(f"truth bag must have 'ground_truth/odom', {str(truth_bag)!r} has none")
    by_id = truth_has_known_ids(truth_bag) if match == 'auto' else match == 'id'
    ev = evaluate(est, data.truth, data.truth_map, by_id=by_id, gate=gate)
    ev.report['inputs'] = {'run': str(out), 'truth': str(truth_bag)}
    return ev


def _fmt(v: Any, unit: str = '') -> str:
    if v is None:
        return '—'
    if isinstance(v, float):
        return f'{v:.4g}{unit}'
    return f'{v}{unit}'


def format_table(report: dict[str, Any]) -> str:
    """Render the report as a terminal table.

    :param report: the evaluate report
    :return: the table text
    """
    p = report['pose']
    bd = report.get('breakdown') or {}
    rows = [
        ('state breakdown', ('DETECTED: ' + '; '.join(bd['reasons']) + ' (the figures below '
                             'are not those of an estimate)') if bd.get('detected')
         else 'none detected'),
        ('poses evaluated', _fmt(p['poses'])),
        ('position ATE RMSE', _fmt(p['ate_rmse_m'], ' m')),
        ('heading RMSE', _fmt(p['heading_rmse_rad'], ' rad')),
        ('final position error', _fmt(p['final_position_error_m'], ' m')),
        ('max position error', _fmt(p['max_position_error_m'], ' m')),
        ('mean pose NEES (3 dof)', _fmt(p['nees_mean'])),
        ('  95 % band of the mean (autocorrelation τ = '
         f"{_fmt(p['nees_autocorrelation_s'], ' s')})", _band(p['nees_mean_band_95'])),
        ('  95 % band if 1 Hz samples were independent',
         _band(p['nees_mean_band_95_independent_1hz'])),
        (f"  share of NEES <= {NEES_BOUND_95:.3g} (expect 0.95)", _fmt(p['nees_share_in_95'])),
    ]
    m = report.get('map')
    if m:
        rows += [
            ('landmarks estimated / true', f"{m['landmarks_estimated']} / {m['landmarks_true']}"),
            (f"landmarks matched ({m['matched_by']})", _fmt(m['landmarks_matched'])),
            ('landmark RMSE', _fmt(m['landmark_rmse_m'], ' m')),
            ('matched share / spurious share',
             f"{_fmt(m['matched_share'])} / {_fmt(m['spurious_share'])}"),
        ]
    sc = report.get('softcore')
    if sc:
        rows += [(f"soft-core {k.replace('_', ' ')}", _fmt(v)) for k, v in sc.items()]
    a = report.get('accelerator')
    if a:
        rows.append(('accelerator iterations', _fmt(a['iterations'])))
        for k in ('emulated_cycles_mean', 'emulated_time_s_mean', 'emulated_time_s_max',
                  'real_time_margin_min'):
            if k in a:
                rows.append((k.replace('_', ' '), _fmt(a[k])))
        if 'bank_bytes_mean' in a:
            rows.append(('bytes per bank (mean)',
                         ', '.join(f'{b}: {v:.4g}' for b, v in a['bank_bytes_mean'].items())))
    else:
        rows.append(('accelerator', 'no /diagnostics figures'))
    w = max(len(r[0]) for r in rows)
    return '\n'.join(f'{k:<{w}}  {v}' for k, v in rows)
