"""The ideal EKF: the EKF linearised at the truth, a yardstick of online accuracy on a sim world.

The ideal EKF (Huang, Mourikis and Roumeliotis, "Observability-based rules for designing
consistent EKF SLAM estimators", IJRR 2010) is the EKF whose Jacobians F, G, H and the
landmark initialisation's Gv, Gz are evaluated at the **true** robot poses and landmark
positions, while its means follow the estimates as any filter's do. Its covariance carries
no linearisation error, so, where it stays consistent, it says how well the data up to each
instant locate the robot: a yardstick for what an online filter of this data can reach, against
a batch smoother that also uses the future. It holds only while the estimate stays near the
truth (innovations at the estimate, Jacobians at the truth): a filter that has drifted far can
break it down, as its NEES then shows.

Float64, dense, known ids only (detections with id −1 are left out); a frame's detections
are one stacked update (its Jacobians do not move between them, so it equals sequential
updates to first order).
The noise models are the soft-core's (:meth:`~ekf_fpga_slam.models.OdometryNoise.motion`,
:func:`~ekf_fpga_slam.models.range_bearing_noise`, the landmark random walk), so the
comparison with the product's runs is of linearisation only.
"""
from __future__ import annotations

import argparse
import json
import time
from collections.abc import Mapping
from typing import Any

import numpy as np

from ekf_fpga_slam.bags.streams import Estimates, InputBag, LandmarkMap, PoseSeries
from ekf_fpga_slam.errors import BagError
from ekf_fpga_slam.evaluation.interpolate import interpolate_poses
from ekf_fpga_slam.evaluation.pipeline import input_events
from ekf_fpga_slam.models import (
    R_DIM,
    S_DIM,
    Array,
    OdometryPeriod,
    innovation,
    inverse_measurement,
    measurement_model,
    range_bearing_noise,
    wrap_angle,
)
from ekf_fpga_slam.parameters import Values, softcore_config
from ekf_fpga_slam.softcore.config import SoftCoreConfig


def run_ideal(data: InputBag, params: Mapping[str, Any]) -> Estimates:
    """Run the ideal EKF over a simulated world's inputs.

    :param data: the inputs with ``truth`` and ``truth_map`` (a simulated world)
    :param params: the node parameters (noise, sensor pose, initial pose)
    :return: one pose estimate per input and the final map
    :raises BagError: if the truth poses or the true map are missing
    """
    if data.truth is None or data.truth_map is None:
        raise BagError('the ideal EKF needs ground_truth/odom and the true map, '
                       'this input has ' + ('no true map' if data.truth is not None
                                            else 'no true poses'))
    cfg = softcore_config(Values(dict(params)))
    noise = cfg.odometry_noise
    true_xy = {int(i): xy for i, xy in zip(data.truth_map.ids.tolist(), data.truth_map.xy,
                                                     strict=True)}
    events = input_events(data)
    stamps = np.array([e[0] for e in events], dtype=np.int64)
    truth, _ = interpolate_poses(data.truth, stamps)

    cap = R_DIM + S_DIM * len(true_xy)
    mu = np.zeros(cap)
    Sig = np.zeros((cap, cap))
    mu[:R_DIM] = cfg.mu_v0
    Sig[:R_DIM, :R_DIM] = cfg.Sigma_vv0
    dim = R_DIM
    index: dict[int, int] = {}
    period = OdometryPeriod()
    u = (0.0, 0.0)
    t_prev: int | None = None
    true_prev = truth[0]
    out_t, out_mu, out_cov = [], [], []
    for (stamp, kind, k), x_true in zip(events, truth, strict=True):
        if t_prev is not None and stamp > t_prev:
            dt = (stamp - t_prev) * 1e-9
            T = period.period(dt)
            est = noise.motion(mu[:R_DIM], u[0], u[1], dt, T)
            lin = noise.motion(true_prev, u[0], u[1], dt, T)     # F, Q at the true pose
            F = lin.F
            mu[:R_DIM] = est.mu_v
            Sig[:R_DIM, :dim] = F @ Sig[:R_DIM, :dim]
            Sig[:dim, :R_DIM] = Sig[:dim, :R_DIM] @ F.T
            Sig[:R_DIM, :R_DIM] += lin.Q
            if dim > R_DIM:
                d = np.arange(R_DIM, dim)
                Sig[d, d] += cfg.landmark_noise_density * dt
        if t_prev is None or stamp > t_prev:
            t_prev, true_prev = stamp, x_true
        if kind == 0:
            period.observe(stamp)
            u = (float(data.odom.v[k]), float(data.odom.omega[k]))
        else:
            dim = _frame(data, k, x_true, mu, Sig, dim, index, true_xy, cfg)
        out_t.append(stamp)
        out_mu.append(mu[:R_DIM].copy())
        out_cov.append(Sig[:R_DIM, :R_DIM].copy())
    ids = np.array(sorted(index, key=index.__getitem__), dtype=np.int64)
    xy = mu[R_DIM:dim].reshape(-1, S_DIM)
    cov = np.array([Sig[R_DIM + S_DIM * j:R_DIM + S_DIM * j + S_DIM,
                        R_DIM + S_DIM * j:R_DIM + S_DIM * j + S_DIM] for j in range(len(ids))])
    return Estimates(PoseSeries(np.array(out_t, dtype=np.int64), np.array(out_mu),
                                np.array(out_cov)),
                     LandmarkMap(ids, xy.copy(), cov.reshape(-1, S_DIM, S_DIM)))


def _frame(data: InputBag, k: int, x_true: Array, mu: Array, Sig: Array, dim: int,
           index: dict[int, int], true_xy: dict[int, Array], cfg: SoftCoreConfig) -> int:
    """Apply one frame: a stacked update of the mapped ids, then the new ones augmented."""
    sensor = cfg.sensor
    f = data.frames[k]
    rb = np.stack([f.ranges, f.bearings], axis=1)
    R = range_bearing_noise(rb[:, 0], cfg.range_std, cfg.range_std_per_m, cfg.bearing_std)
    seen = [(j, int(i)) for j, i in enumerate(f.ids.tolist()) if int(i) in true_xy]
    old = [(j, i) for j, i in seen if i in index]
    if old:
        m = len(old)
        H = np.zeros((S_DIM * m, dim))
        nu = np.zeros(S_DIM * m)
        Rs = np.zeros((S_DIM * m, S_DIM * m))
        for a, (j, i) in enumerate(old):
            c = R_DIM + S_DIM * index[i]
            t = measurement_model(x_true, true_xy[i], sensor)       # H at the truth
            e = measurement_model(mu[:R_DIM], mu[c:c + S_DIM], sensor)
            r = slice(S_DIM * a, S_DIM * a + S_DIM)
            H[r, :R_DIM] = t.Hv
            H[r, c:c + S_DIM] = t.Hf
            nu[r] = innovation(rb[j], e.z)
            Rs[r, r] = R[j]
        cols = np.flatnonzero(np.any(H != 0.0, axis=0))
        PHt = Sig[:dim, cols] @ H[:, cols].T
        S = H[:, cols] @ PHt[cols] + Rs
        K = np.linalg.solve(S, PHt.T).T
        mu[:dim] += K @ nu
        mu[2] = wrap_angle(float(mu[2]))
        # Σ − K S Kᵀ in the symmetric form K S Kᵀ = (K L)(K L)ᵀ, S = L Lᵀ
        KL = K @ np.linalg.cholesky(S)
        Sig[:dim, :dim] -= KL @ KL.T
    for j, i in seen:
        if i in index:
            continue
        z_true = measurement_model(x_true, true_xy[i], sensor).z
        lin = inverse_measurement(x_true, z_true, sensor)            # Gv, Gz at the truth
        est = inverse_measurement(mu[:R_DIM], rb[j], sensor)
        c = dim
        mu[c:c + S_DIM] = est.landmark
        cross = lin.Gv @ Sig[:R_DIM, :dim]
        Sig[c:c + S_DIM, :dim] = cross
        Sig[:dim, c:c + S_DIM] = cross.T
        Sig[c:c + S_DIM, c:c + S_DIM] = lin.Gv @ Sig[:R_DIM, :R_DIM] @ lin.Gv.T + \
            lin.Gz @ R[j] @ lin.Gz.T
        index[i] = (c - R_DIM) // S_DIM
        dim += S_DIM
    return dim


def main(argv: list[str] | None = None) -> None:
    """Run the ideal EKF on simulated worlds and print one JSON line per world.

    Usage: ``python -m ekf_fpga_slam.evaluation.ideal --landmarks 2000 --durations 200 335
    --seeds 0 1 --speed 5`` (the local-map study's worlds).

    :param argv: command-line arguments (default: sys.argv)
    """
    from ekf_fpga_slam.bags.sim import SimConfig, simulate
    from ekf_fpga_slam.evaluation.evaluate import evaluate

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    ap.add_argument('--landmarks', type=int, default=2000)
    ap.add_argument('--durations', type=float, nargs='+', default=[200.0])
    ap.add_argument('--seeds', type=int, nargs='+', default=[0])
    ap.add_argument('--speed', type=float, default=5.0)
    a = ap.parse_args(argv)
    for dur in a.durations:
        for seed in a.seeds:
            w = simulate(SimConfig(landmarks=a.landmarks, duration=dur, seed=seed,
                                   speed=a.speed))
            data = w.to_input_bag()
            t = time.perf_counter()
            est = run_ideal(data, w.params())
            assert data.truth is not None
            rep = evaluate(est, data.truth, data.truth_map, by_id=True).report
            p = rep['pose']
            print(json.dumps({'world': f'{dur:g} s, seed {seed}', 'filter': 'ideal EKF',
                              'ate_m': p['ate_rmse_m'],
                              'landmark_rmse_m': rep['map']['landmark_rmse_m'],
                              'nees_share': p['nees_share_in_95'],
                              'mean_nees': p.get('nees_mean'),
                              's': round(time.perf_counter() - t, 1)}), flush=True)


if __name__ == '__main__':
    main()
