"""The soft-core's data-association cost per frame against the map size (issue 7).

One frame's association is what the soft-core does between the accelerator's read-back and
its first update: the candidate query on the spatial index
(:func:`~ekf_fpga_slam.softcore.frame.candidates`, the grid of
:mod:`ekf_fpga_slam.softcore.spatial`), the gather of the candidates' marginal
blocks, the vectorised γ, S and χ² gate, and nearest neighbour or JCBB
(:func:`ekf_fpga_slam.softcore.association.associate`). The accelerator's work is not timed.

The map is synthetic: n landmark means spread uniformly over a square whose side grows as √n,
so that the density, and so the number of landmarks in view, is the same at every n. Each
frame puts the robot at a random pose inside the square and observes every candidate in
range and field of view (with noise, a few missed and a few clutter points). Association that
is O(1) or O(log n) per frame gives the same time at 1000 and 12,000 landmarks.

``ekf-fpga-slam bench`` (:mod:`ekf_fpga_slam.bench.cli`) reports :func:`association_benchmark` as
``association`` → {n: seconds per frame}.
"""
from __future__ import annotations

import math
import time

import numpy as np
import numpy.typing as npt

from ekf_fpga_slam.errors import ConfigError
from ekf_fpga_slam.softcore.association import associate, predict_measurements
from ekf_fpga_slam.softcore.config import SoftCoreConfig
from ekf_fpga_slam.softcore.core import SoftCore
from ekf_fpga_slam.softcore.frame import Frame, candidates

Array = npt.NDArray[np.float64]


def _config(use_jcbb: bool) -> SoftCoreConfig:
    return SoftCoreConfig(range_std=0.05, bearing_std=0.01, v_std=0.05, omega_std=0.02,
                          max_range=6.0, fov=math.pi, use_jcbb=use_jcbb)


def association_seconds(n_landmarks: int, *, in_view: float = 30.0, frames: int = 100,
                        use_jcbb: bool = False, seed: int = 0) -> float:
    """Return the median wall time of one frame's association over a map of n landmarks.

    :param n_landmarks: landmarks in the map, ≥ 1
    :param in_view: mean number of landmarks inside the sensor's range and field of view
        (6 m, 180°), > 0: it sets the density
    :param frames: frames timed, ≥ 1
    :param use_jcbb: JCBB instead of nearest neighbour
    :param seed: random seed of the map and the frames
    :return: seconds per frame (median over the frames)
    :raises ConfigError: if a count is out of range
    """
    if isinstance(n_landmarks, bool) or not isinstance(n_landmarks, int) or n_landmarks < 1:
        raise ConfigError(f'n_landmarks must be an integer >= 1, not {n_landmarks!r}')
    if isinstance(frames, bool) or not isinstance(frames, int) or frames < 1:
        raise ConfigError(f'frames must be an integer >= 1, not {frames!r}')
    if not (math.isfinite(in_view) and in_view > 0.0):
        raise ConfigError(f'in_view must be finite and > 0, not {in_view!r}')
    cfg = _config(use_jcbb)
    rng = np.random.default_rng(seed)
    view_area = cfg.max_range ** 2 * cfg.fov / 2.0
    side = math.sqrt(n_landmarks * view_area / in_view)
    core = SoftCore(cfg, epoch=0)
    means = rng.uniform(0.0, side, (n_landmarks, 2))
    for p in means:
        core.table.append(p, -1)
    R = cfg.R
    Sigma_vv = np.diag([0.02 ** 2, 0.02 ** 2, 0.005 ** 2])
    # Marginal blocks as the accelerator returns them, one per landmark (gathered per frame).
    Svf_all = np.zeros((n_landmarks, 3, 2))
    Svf_all[:, 0, 0] = Svf_all[:, 1, 1] = 0.5 * 0.02 ** 2
    Sff_all = np.tile(np.eye(2) * 0.03 ** 2, (n_landmarks, 1, 1))
    times: list[float] = []
    for _ in range(frames):
        mu_v = np.array([*rng.uniform(0.0, side, 2), rng.uniform(-math.pi, math.pi)])
        # The frame: every landmark truly in view, 10 % missed, plus one clutter point.
        pred = predict_measurements(mu_v, means, cfg.sensor)
        vis = np.flatnonzero((pred.z[:, 0] < cfg.max_range) & (np.abs(pred.z[:, 1]) < cfg.fov / 2)
                             & (rng.uniform(size=n_landmarks) > 0.1))
        z = pred.z[vis] + rng.normal(0.0, [cfg.range_std, cfg.bearing_std], (vis.size, 2))
        z = np.vstack([z, [rng.uniform(0.5, cfg.max_range), rng.uniform(-1.5, 1.5)]])
        frame = Frame(0, z, np.full(z.shape[0], -1, dtype=np.int64), z[:, 0] > 1e-6)
        t0 = time.perf_counter()
        cand = candidates(cfg, core.table, mu_v, Sigma_vv, frame)
        if cand.size:
            associate(z, mu_v, Sigma_vv, core.table.means[cand], Svf_all[cand], Sff_all[cand],
                      R, cfg.sensor, gate_confidence=cfg.gate_confidence,
                      use_jcbb=cfg.use_jcbb, jcbb_max_nodes=cfg.jcbb_max_nodes)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def association_benchmark(sizes: tuple[int, ...] = (1000, 12000), *, in_view: float = 30.0,
                          frames: int = 100, use_jcbb: bool = False, seed: int = 0
                          ) -> dict[int, float]:
    """Return seconds per frame of association at each map size (see the module docstring).

    :param sizes: map sizes n
    :param in_view: mean landmarks in view (the same at every n)
    :param frames: frames timed per size
    :param use_jcbb: JCBB instead of nearest neighbour
    :param seed: random seed
    :return: {n: median seconds per frame}
    :raises ConfigError: if a size or count is out of range
    """
    return {int(n): association_seconds(int(n), in_view=in_view, frames=frames,
                                        use_jcbb=use_jcbb, seed=seed) for n in sizes}
