"""What every benchmark shares: the update rate, the repeats, the state size, progress lines."""
from __future__ import annotations

import sys

import numpy as np

RATE_HZ = 14.0
R_MEAS = np.diag([0.1 ** 2, 0.01 ** 2])
REPEATS = 5


def state_dim(n: int) -> int:
    """Return the state size m = 3 + 2n.

    :param n: landmarks
    :return: m
    """
    return 3 + 2 * n


def progress(msg: str) -> None:
    """Print one progress line on stderr.

    :param msg: the line
    """
    print(f'[bench] {msg}', file=sys.stderr, flush=True)
