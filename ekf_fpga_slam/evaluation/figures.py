"""PNG figures of an evaluation (matplotlib, Agg): map, errors over time, accelerator cycles."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use('Agg')
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.collections import EllipseCollection

from ekf_fpga_slam.bags.streams import FloatArray
from ekf_fpga_slam.evaluation.evaluate import NEES_BOUND_95, Evaluation


def ellipse_params(cov: FloatArray, n_sigma: float = 3.0
                   ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Return the full axis lengths and angles of the n-σ ellipses of 2×2 covariances.

    :param cov: (m, 2, 2)
    :param n_sigma: ellipse size in standard deviations
    :return: widths (m,), heights (m,), angles [deg] (m,)
    """
    w, v = np.linalg.eigh(0.5 * (cov + np.swapaxes(cov, 1, 2)))
    w = np.clip(w, 0.0, None)
    widths = 2.0 * n_sigma * np.sqrt(w[:, 1])
    heights = 2.0 * n_sigma * np.sqrt(w[:, 0])
    angles = np.degrees(np.arctan2(v[:, 1, 1], v[:, 0, 1]))
    return widths, heights, angles


def map_figure(path: Path, ev: Evaluation) -> Path:
    """Draw the estimated map (3σ ellipses) and trajectory over the ground truth.

    :param path: the PNG to write
    :param ev: the evaluation
    :return: the path
    """
    fig, ax = plt.subplots(figsize=(8, 8))
    t = ev.truth.poses
    ax.plot(t[:, 0], t[:, 1], '-', color='0.6', lw=1.0, label='true trajectory')
    e = ev.estimates.poses.poses
    ax.plot(e[:, 0], e[:, 1], '-', color='tab:blue', lw=0.8, label='estimated trajectory')
    if ev.truth_map is not None and len(ev.truth_map):
        ax.plot(ev.truth_map.xy[:, 0], ev.truth_map.xy[:, 1], 'k+', ms=6, label='true landmarks')
    m = ev.estimates.final_map
    if m is not None and len(m):
        ax.plot(m.xy[:, 0], m.xy[:, 1], '.', color='tab:red', ms=3,
                label='estimated landmarks (3σ ellipses)')
        if m.cov is not None:
            wd, ht, an = ellipse_params(m.cov)
            ax.add_collection(EllipseCollection(wd, ht, an, units='xy', offsets=m.xy,
                                                offset_transform=ax.transData,
                                                facecolors='none', edgecolors='tab:red',
                                                linewidths=0.6))
    ax.set_aspect('equal', adjustable='datalim')
    ax.set_xlabel('x [m]')
    ax.set_ylabel('y [m]')
    r = ev.report
    title = f"map: ATE {r['pose']['ate_rmse_m']:.3g} m" if r['pose']['ate_rmse_m'] else 'map'
    if r.get('map') and r['map']['landmark_rmse_m'] is not None:
        title += f", landmark RMSE {r['map']['landmark_rmse_m']:.3g} m"
    ax.set_title(title)
    ax.legend(loc='best', fontsize=8)
    ax.grid(True, lw=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def error_figure(path: Path, ev: Evaluation) -> Path:
    """Draw the x, y, yaw errors over time with ±3σ bounds, and the NEES.

    :param path: the PNG to write
    :param ev: the evaluation
    :return: the path
    """
    pm = ev.pose
    t = (pm.stamps - pm.stamps[0]) * 1e-9 if pm.stamps.size else np.zeros(0)
    fig, axes = plt.subplots(4, 1, figsize=(9, 9), sharex=True)
    for k, (ax, name) in enumerate(zip(axes[:3], ('x [m]', 'y [m]', 'yaw [rad]'),
                                       strict=True)):
        ax.plot(t, pm.errors[:, k], color='tab:blue', lw=0.7, label='error')
        if np.any(np.isfinite(pm.sigma[:, k])):
            ax.fill_between(t, -3 * pm.sigma[:, k], 3 * pm.sigma[:, k], color='tab:orange',
                            alpha=0.25, lw=0, label='±3σ')
        ax.set_ylabel(name)
        ax.grid(True, lw=0.3)
    axes[0].legend(loc='upper right', fontsize=8)
    ax = axes[3]
    ax.semilogy(t, np.clip(pm.nees, 1e-3, None), color='tab:green', lw=0.6, label='NEES')
    ax.axhline(NEES_BOUND_95, color='k', ls='--', lw=0.8, label='χ²₃ 95 %')
    ax.set_ylabel('NEES')
    ax.set_xlabel('time [s]')
    ax.legend(loc='upper right', fontsize=8)
    ax.grid(True, lw=0.3)
    fig.suptitle('pose error with ±3σ bounds')
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def accelerator_figure(path: Path, ev: Evaluation) -> Path | None:
    """Draw the emulated cycles per iteration against the map size.

    The map size is the status' ``features`` value, else the size of the last
    ``slam/landmarks`` message at or before the status stamp.

    :param path: the PNG to write
    :param ev: the evaluation
    :return: the path, or None when there are no cycle figures
    """
    acc = ev.accelerator
    ok = np.isfinite(acc.cycles)
    if not np.any(ok):
        return None
    n = acc.features.copy()
    est = ev.estimates
    missing = ~np.isfinite(n)
    if np.any(missing) and est.map_stamps.size:
        j = np.searchsorted(est.map_stamps, acc.stamps[missing], side='right') - 1
        n[missing] = np.where(j >= 0, est.map_sizes[np.clip(j, 0, None)], np.nan)
    good = ok & np.isfinite(n)
    if not np.any(good):
        return None
    fig, ax = plt.subplots(figsize=(7, 4.5))
    ax.plot(n[good], acc.cycles[good], '.', ms=3, color='tab:purple')
    ax.set_xlabel('map size [landmarks]')
    ax.set_ylabel('emulated cycles per iteration')
    ax.set_title('accelerator: cycles per iteration against map size')
    ax.grid(True, lw=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_figures(out_dir: str | Path, ev: Evaluation) -> list[Path]:
    """Write every figure that the evaluation has data for.

    :param out_dir: directory (created if needed)
    :param ev: the evaluation
    :return: the PNGs written (map.png, errors.png, and accelerator.png when present)
    """
    d = Path(out_dir)
    d.mkdir(parents=True, exist_ok=True)
    out = [map_figure(d / 'map.png', ev), error_figure(d / 'errors.png', ev)]
    acc = accelerator_figure(d / 'accelerator.png', ev)
    if acc is not None:
        out.append(acc)
    return out
