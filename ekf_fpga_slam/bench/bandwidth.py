"""Memory bandwidth and the bound it sets: the n whose covariance pass fits one update.

* ``bandwidth_gb_s``: an in-place float32 pass (x *= 1, one thread per CPU) over an array the
  size of the covariance at 12,000 landmarks, counting the bytes read and written;
* ``bound_features_at_14hz``: the n whose single read + write of the covariance's triangle
  (4·m(m+1)/2 bytes each way in float32) takes 1/14 s at that bandwidth.
"""
from __future__ import annotations

import math
import os
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from ekf_fpga_slam.bench.common import RATE_HZ, REPEATS, state_dim


def measure_bandwidth(n_landmarks: int, repeats: int = REPEATS,
                      threads: int | None = None) -> dict[str, float]:
    """Time an in-place float32 pass over an array the size of the covariance at n landmarks.

    The array is split into one contiguous chunk per thread (numpy releases the GIL);
    bytes = one read + one write of every element.

    :param n_landmarks: landmarks whose (3 + 2n)² float32 covariance sets the array size
    :param repeats: timed passes (the median is reported), after one untimed warm-up pass
    :param threads: threads (default: the usable CPUs)
    :return: ``gb_s`` (median), ``gb_s_best``, ``bytes`` of the array
    """
    m = state_dim(n_landmarks)
    if threads is None:
        try:
            threads = len(os.sched_getaffinity(0))
        except AttributeError:
            threads = os.cpu_count() or 1
    a = np.ones(m * m, dtype=np.float32)
    parts = np.array_split(a, threads)
    one = np.float32(1.0)

    def work(p: np.ndarray) -> None:
        np.multiply(p, one, out=p)

    with ThreadPoolExecutor(threads) as pool:
        def one_pass() -> float:
            t0 = time.perf_counter()
            for f in [pool.submit(work, p) for p in parts]:
                f.result()
            return time.perf_counter() - t0

        one_pass()
        times = [one_pass() for _ in range(repeats)]
    nbytes = 2.0 * a.nbytes
    return {'gb_s': nbytes / float(np.median(times)) / 1e9,
            'gb_s_best': nbytes / min(times) / 1e9, 'bytes': float(m * m * 4)}


def triangle_bytes(n: int, itemsize: int = 4) -> float:
    """Bytes of one read + one write of the covariance's triangle at n landmarks.

    :param n: landmarks
    :param itemsize: bytes per word
    :return: bytes moved by one pass
    """
    m = state_dim(n)
    return 2.0 * itemsize * m * (m + 1) / 2.0


def bound_features(bandwidth_gb_s: float, rate_hz: float = RATE_HZ) -> int:
    """Return the n whose one-pass triangle traffic takes exactly 1/rate_hz.

    :param bandwidth_gb_s: sustained bandwidth [GB/s]
    :param rate_hz: update rate [Hz]
    :return: the largest n with triangle_bytes(n) · rate ≤ bandwidth
    """
    budget = bandwidth_gb_s * 1e9 / rate_hz             # bytes per update
    m = (-1.0 + math.sqrt(1.0 + 4.0 * budget / 4.0)) / 2.0   # 4 m(m+1) = budget
    n = max(0, int((m - 3) // 2))
    while triangle_bytes(n + 1) <= budget:
        n += 1
    while n > 0 and triangle_bytes(n) > budget:
        n -= 1
    return n
