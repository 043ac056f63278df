"""The pure in-process pipeline: the float64 ReferenceEkf driven by a bag's inputs.

The same processing the nodes do, without ROS: odometry (v, ω) is held from its stamp to the
next (with the soft-core's process noise, :meth:`~ekf_fpga_slam.models.OdometryNoise.motion`
at the :class:`~ekf_fpga_slam.models.OdometryPeriod` of the samples before the held one);
a ``landmarks`` frame first predicts to its stamp with the held (v, ω), then updates
with every detection of a landmark already in the map and augments the map with every new
id (known ids only: detections with id −1 are counted and skipped). A pose is emitted after
every prediction and after each frame's updates, so :func:`run_reference` yields the
streams ``evaluate`` consumes (:class:`~ekf_fpga_slam.bags.streams.Estimates`).
"""
from __future__ import annotations

import argparse
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.stats import chi2

from ekf_fpga_slam.bags.storage import params_path, read_params
from ekf_fpga_slam.bags.streams import (
    Estimates,
    InputBag,
    LandmarkMap,
    PoseSeries,
    read_input_bag,
    write_estimate_bag,
)
from ekf_fpga_slam.errors import BagError, ConfigError
from ekf_fpga_slam.models import (
    R_DIM,
    OdometryNoise,
    OdometryPeriod,
    SensorPose,
    first_estimate_F,
    innovation,
    measurement_model,
    range_bearing_noise,
)
from ekf_fpga_slam.protocol import Predict, Update
from ekf_fpga_slam.reference import ReferenceEkf

Array = np.ndarray[Any, np.dtype[np.float64]]

#: Parameters :func:`run_reference` needs, with the defaults of the interface document.
PARAM_DEFAULTS: dict[str, float | None] = {
    'sensor_x': 0.0, 'sensor_y': 0.0, 'sensor_yaw': 0.0,
    'range_std': None, 'bearing_std': None, 'v_std': None, 'omega_std': None,
    'init_x': 0.0, 'init_y': 0.0, 'init_yaw': 0.0,
    'init_pos_std': 0.001, 'init_yaw_std': 0.001,
    'range_std_per_m': 0.0, 'known_gate_confidence': 0.999,
    'v_density': 0.0, 'omega_density': 0.0, 'v_density_per_v': 0.0,
    'omega_density_per_omega': 0.0, 'first_estimate_jacobians': 0.0, 'fej_max_shift': 5.0,
    'landmark_noise_density': 0.0,
}


class PoseBlockEkf(ReferenceEkf):
    """ReferenceEkf whose prediction touches only the pose rows and columns.

    (3), (4) with F_x = diag(F, I) and Q_x = diag(Q, Qf·I) change Σ_vv ← FΣ_vvFᵀ + Q,
    Σ_vm ← FΣ_vm and the landmark variances only; this computes exactly that in O(n)
    instead of the dense O(n³), so the reference can run on large maps. Everything else is
    the ReferenceEkf's.
    """

    def _predict(self, mu_v: Array, F: Array, Q: Array, Qf: float = 0.0) -> None:
        self.mu[:R_DIM] = mu_v
        S = self.Sigma
        S[:R_DIM, :R_DIM] = F @ S[:R_DIM, :R_DIM] @ F.T + Q
        if S.shape[0] > R_DIM:
            S[:R_DIM, R_DIM:] = F @ S[:R_DIM, R_DIM:]
            S[R_DIM:, :R_DIM] = S[:R_DIM, R_DIM:].T
            if Qf:
                d = np.arange(R_DIM, S.shape[0])
                S[d, d] += Qf


@dataclass
class ReferenceRun:
    """The result of :func:`run_reference`.

    :ivar estimates: the pose stream (after every prediction and every frame) and the map
    :ivar ekf: the filter in its final state
    :ivar predictions: number of predictions
    :ivar updates: number of single-landmark updates
    :ivar augments: number of landmarks added
    :ivar skipped_unknown: detections with id −1 (skipped)
    :ivar skipped_early: frames before the first odometry sample (skipped)
    :ivar rejected: detections rejected by the innovation gate
    :ivar maps: (stamp, map) snapshots, every ``map_every`` frames (empty when 0)
    """

    estimates: Estimates
    ekf: ReferenceEkf
    predictions: int
    updates: int
    augments: int
    skipped_unknown: int
    skipped_early: int
    rejected: int
    maps: list[tuple[int, LandmarkMap]]


def resolve_params(params: Mapping[str, Any] | None) -> dict[str, float]:
    """Fill the interface defaults and check the required noise values.

    :param params: parameter name → value (extra names are ignored)
    :return: every name of :data:`PARAM_DEFAULTS` → float
    :raises ConfigError: if a noise value is missing or not > 0
    """
    given = dict(params or {})
    out: dict[str, float] = {}
    for name, default in PARAM_DEFAULTS.items():
        v = given.get(name, default)
        if v is None:
            raise ConfigError(f'parameter {name!r} must be given, it is missing')
        out[name] = float(v)
    for name in ('range_std', 'bearing_std', 'fej_max_shift'):
        if not out[name] > 0.0:
            raise ConfigError(f'{name} must be > 0, not {out[name]!r}')
    for name in ('v_std', 'omega_std', 'init_pos_std', 'init_yaw_std', 'range_std_per_m',
                 'v_density', 'omega_density', 'v_density_per_v', 'omega_density_per_omega',
                 'landmark_noise_density'):
        if not out[name] >= 0.0:
            raise ConfigError(f'{name} must be >= 0, not {out[name]!r}')
    return out


def current_map(ekf: ReferenceEkf) -> LandmarkMap:
    """Return the filter's map with the 2×2 marginal covariances.

    :param ekf: the filter
    :return: ids, positions, covariances
    """
    n = ekf.n_features
    xy = ekf.mu[R_DIM:].reshape(n, 2).copy()
    idx = R_DIM + 2 * np.arange(n)
    cov = np.empty((n, 2, 2))
    cov[:, 0, 0] = ekf.Sigma[idx, idx]
    cov[:, 0, 1] = ekf.Sigma[idx, idx + 1]
    cov[:, 1, 0] = ekf.Sigma[idx + 1, idx]
    cov[:, 1, 1] = ekf.Sigma[idx + 1, idx + 1]
    return LandmarkMap(np.asarray(ekf.ids, dtype=np.int64), xy, cov)


def innovation_nis(ekf: ReferenceEkf, i: int, z: Array, R: Array, sensor: SensorPose) -> float:
    """Return the normalised innovation squared νᵀS⁻¹ν of observing landmark i as z.

    :param ekf: the filter
    :param i: feature index
    :param z: (range, bearing)
    :param R: measurement noise (2, 2)
    :param sensor: sensor pose
    :return: the NIS (inf when S is not positive definite)
    """
    m = measurement_model(ekf.mu[:R_DIM], ekf.landmark(i), sensor)
    nu = innovation(z, m.z)
    k = R_DIM + 2 * i
    idx = np.r_[0:R_DIM, k:k + 2]
    H = np.hstack([m.Hv, m.Hf])
    S = H @ ekf.Sigma[np.ix_(idx, idx)] @ H.T + R
    try:
        return float(nu @ np.linalg.solve(S, nu))
    except np.linalg.LinAlgError:
        return math.inf


def run_reference(source: str | Path | InputBag, params: Mapping[str, Any] | None = None, *,
                  dense: bool = False, map_every: int = 0,
                  nis_gate: float | None = None) -> ReferenceRun:
    """Drive the float64 reference EKF with a bag's inputs (known ids).

    :param source: an input bag (rosbag2 directory / ``.mcap``) or its contents
    :param params: node parameters; default: the bag's ``params.yaml``
    :param dense: use the literal dense ReferenceEkf prediction (O(n³)) instead of the
        equivalent pose-block one
    :param map_every: keep a map snapshot every this many frames (0: none)
    :param nis_gate: reject an update whose innovation νᵀS⁻¹ν exceeds this (None: the
        params' ``known_gate_confidence`` as the soft-core uses it, by default 0.999,
        i.e. 13.8 = χ²₂ 99.9 %; with ``known_gate_confidence: 0`` the textbook filter,
        no gate)
    :return: the estimate streams, the final filter and counters
    :raises BagError: if params are not given and the bag has no params file
    :raises ConfigError: if a required parameter is missing or nis_gate is not > 0
    """
    if nis_gate is not None and not nis_gate > 0.0:
        raise ConfigError(f'nis_gate must be > 0, not {nis_gate!r}')
    if isinstance(source, InputBag):
        data = source
        if params is None:
            raise BagError('params must be given with in-memory inputs, not None')
    else:
        data = read_input_bag(source, with_truth=False)
        if params is None:
            pf = params_path(source)
            if not pf.is_file():
                raise BagError(f'params must be given or be in {str(pf)!r}, which is missing')
            params = read_params(pf)
    p = resolve_params(params)
    sensor = SensorPose(p['sensor_x'], p['sensor_y'], p['sensor_yaw'])
    if not 0.0 <= p['known_gate_confidence'] < 1.0:
        raise ConfigError(f"known_gate_confidence must be in [0, 1), not "
                          f"{p['known_gate_confidence']!r}")
    if nis_gate is None and p['known_gate_confidence'] > 0.0:
        nis_gate = float(chi2.ppf(p['known_gate_confidence'], 2))

    noise = OdometryNoise(p['v_std'], p['omega_std'], p['v_density'], p['omega_density'],
                          p['v_density_per_v'], p['omega_density_per_omega'])
    period = OdometryPeriod()

    def R_at(r: float) -> Array:
        return range_bearing_noise(r, p['range_std'], p['range_std_per_m'], p['bearing_std'])
    cls = ReferenceEkf if dense else PoseBlockEkf
    ekf = cls(np.array([p['init_x'], p['init_y'], p['init_yaw']]),
              np.diag([p['init_pos_std'] ** 2, p['init_pos_std'] ** 2, p['init_yaw_std'] ** 2]))
    odom = data.odom
    if len(odom) == 0:
        raise BagError('inputs must hold odometry, not none')
    stamps: list[int] = []
    poses: list[Array] = []
    covs: list[Array] = []
    maps: list[tuple[int, LandmarkMap]] = []

    def emit(t: int) -> None:
        stamps.append(t)
        poses.append(ekf.mu[:R_DIM].copy())
        covs.append(ekf.Sigma[:R_DIM, :R_DIM].copy())

    index: dict[int, int] = {}
    n_pred = n_upd = n_aug = n_unknown = n_early = n_rej = 0
    t_last = int(odom.stamps[0])
    held: tuple[float, float] | None = None

    fej = bool(p['first_estimate_jacobians'])
    lin = ekf.mu[:R_DIM].copy()        # the last predicted pose (first-estimate Jacobians)
    first: dict[int, Array] = {}       # feature index → first estimate

    def predict_to(t: int) -> None:
        nonlocal t_last, n_pred, lin
        if held is not None and t > t_last:
            dt = (t - t_last) * 1e-9
            m = noise.motion(ekf.mu[:R_DIM], held[0], held[1], dt, period.period(dt))
            F = m.F
            if fej and math.hypot(*(ekf.mu[:2] - lin[:2])) <= p['fej_max_shift']:
                F = first_estimate_F(F, m.mu_v, lin)
            ekf.apply(Predict(m.mu_v, F, m.Q, p['landmark_noise_density'] * dt))
            lin = m.mu_v.copy()
            n_pred += 1
            emit(t)
        t_last = max(t_last, t)

    fi = 0
    frames = data.frames
    ov, ow, os_ = odom.v.tolist(), odom.omega.tolist(), odom.stamps.tolist()
    for k in range(len(odom) + 1):
        t_next = os_[k] if k < len(odom) else None
        # frames up to (and including) this odometry stamp come first
        while fi < len(frames) and (t_next is None or frames[fi].stamp_ns <= t_next):
            f = frames[fi]
            fi += 1
            if f.stamp_ns < int(odom.stamps[0]):
                n_early += 1
                continue
            predict_to(f.stamp_ns)
            r, b = f.ranges, f.bearings
            ids = f.ids.tolist()
            # as the soft-core does: gate the mapped landmarks' detections at the predicted
            # state, update with those kept, then add the new ones (each id once per frame:
            # a repeated id cannot be told apart)
            counts = {lid: ids.count(lid) for lid in set(ids)}
            new: list[tuple[int, int]] = []
            todo: list[tuple[int, int]] = []
            for j, lid in enumerate(ids):
                if lid < 0 or counts[lid] > 1:
                    n_unknown += 1
                elif lid not in index:
                    new.append((j, lid))
                else:
                    todo.append((j, index[lid]))
            if nis_gate is not None:
                # the gate sees the frame's predicted state, before any of its updates
                keep = [innovation_nis(ekf, i, np.array([r[j], b[j]]),
                                       R_at(float(measurement_model(
                                           ekf.mu[:R_DIM], ekf.landmark(i), sensor).z[0])),
                                       sensor) <= nis_gate for j, i in todo]
                n_rej += keep.count(False)
                todo = [t for t, ok in zip(todo, keep, strict=True) if ok]
            for j, i in todo:
                z = np.array([r[j], b[j]])
                mm = measurement_model(ekf.mu[:R_DIM], ekf.landmark(i), sensor)
                R = R_at(float(mm.z[0]))
                Hv, Hf = mm.Hv, mm.Hf
                if fej:
                    if math.hypot(*(ekf.landmark(i) - first[i])) > p['fej_max_shift']:
                        first[i] = ekf.landmark(i).copy()   # re-linearise at the mean
                    fe = measurement_model(lin, first[i], sensor)
                    Hv, Hf = fe.Hv, fe.Hf
                ekf.apply(Update(i, innovation(z, mm.z), Hv, Hf, R))
                n_upd += 1
            for j, lid in new:
                index[lid] = ekf.augment(np.array([r[j], b[j]]), R_at(r[j]), lid, sensor)
                first[index[lid]] = ekf.landmark(index[lid]).copy()
                n_aug += 1
            emit(f.stamp_ns)
            if map_every and fi % map_every == 0:
                maps.append((f.stamp_ns, current_map(ekf)))
        if t_next is None:
            break
        predict_to(t_next)
        held = (ov[k], ow[k])
        period.observe(t_next)
    final = current_map(ekf)
    est = Estimates(PoseSeries(np.asarray(stamps, dtype=np.int64),
                               np.asarray(poses).reshape(-1, 3),
                               np.asarray(covs).reshape(-1, 3, 3)),
                    final_map=final,
                    map_stamps=np.asarray([s for s, _ in maps], dtype=np.int64),
                    map_sizes=np.asarray([len(m) for _, m in maps], dtype=np.int64))
    return ReferenceRun(est, ekf, n_pred, n_upd, n_aug, n_unknown, n_early, n_rej,
                        maps)


def cli_reference(args: argparse.Namespace) -> int:
    """Run the reference on ``args.bag`` and record its estimates into ``args.out``.

    :param args: namespace with bag, out and optional params
    :return: exit status 0
    """
    params = read_params(args.params) if getattr(args, 'params', None) else None
    run = run_reference(args.bag, params, map_every=getattr(args, 'map_every', 0) or 0,
                        nis_gate=getattr(args, 'nis_gate', None))
    counts = write_estimate_bag(args.out, run.estimates, run.maps)
    print(f'reference: {run.predictions} predictions, {run.updates} updates, '
          f'{run.augments} landmarks, {run.skipped_unknown} unknown-id detections skipped, '
          f'{run.rejected} gated out; '
          f'wrote {args.out} ' + ', '.join(f'{t}: {n}' for t, n in counts.items()))
    return 0
