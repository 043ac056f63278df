"""Ground truth at the estimates' stamps: :func:`interpolate_poses`."""
from __future__ import annotations

import numpy as np
import numpy.typing as npt

from ekf_fpga_slam.bags.streams import FloatArray, IntArray, PoseSeries
from ekf_fpga_slam.errors import BagError
from ekf_fpga_slam.models import wrap_angles


def interpolate_poses(truth: PoseSeries, stamps: IntArray
                      ) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
    """Interpolate true poses at stamps (linear in x, y and unwrapped yaw).

    :param truth: the true pose stream (stamps non-decreasing)
    :param stamps: (m,) query stamps [ns]
    :return: (m, 3) poses and an (m,) bool mask of stamps within the truth's time span
    :raises BagError: if the truth has fewer than 2 poses
    """
    if len(truth) < 2:
        raise BagError(f'ground truth must hold >= 2 poses, not {len(truth)}')
    t0 = int(truth.stamps[0])
    tt = (truth.stamps - t0).astype(np.float64)
    q = (np.asarray(stamps, dtype=np.int64) - t0).astype(np.float64)
    yaw = np.unwrap(truth.poses[:, 2])
    out = np.stack([np.interp(q, tt, truth.poses[:, 0]), np.interp(q, tt, truth.poses[:, 1]),
                    wrap_angles(np.interp(q, tt, yaw))], axis=1)
    valid = (q >= tt[0]) & (q <= tt[-1])
    return out, valid

