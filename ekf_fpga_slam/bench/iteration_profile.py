"""``emulate_profile_at_1800``: where the time of one iteration goes (cProfile, top entries)."""
from __future__ import annotations

import cProfile
import io
import pstats

from ekf_fpga_slam.bench.iteration import IterationBench


def profile_iteration(backend: str, n: int, top: int = 12) -> list[str]:
    """Profile iterations at n landmarks: where the time goes (cumulative, top entries).

    :param backend: accelerator backend
    :param n: landmarks
    :param top: entries kept
    :return: lines of the pstats table
    """
    b = IterationBench(backend, n, seed=1)
    b.resize(n)
    b.iteration()
    prof = cProfile.Profile()
    prof.enable()
    for _ in range(3):
        b.iteration()
    prof.disable()
    buf = io.StringIO()
    pstats.Stats(prof, stream=buf).sort_stats('tottime').print_stats(top)
    return [ln for ln in buf.getvalue().splitlines() if ln.strip()][-top - 1:]
