"""The largest map that keeps 14 Hz frames of k detections, per backend.

``frames``: for ``emulate`` and ``host`` and k ∈ {1, 4, 8, 16}, the largest n at which one
frame (a prediction with the association read-back and k updates, with one stamp, through
the offload server: :class:`~.iteration.IterationBench` with ``updates=k``) fits 1/14 s,
found by the same bisection on measured frame times as the per-update figure
(:class:`~.iteration.Search`). Both backends apply a frame's downdates in one covariance
pass (up to ``FRAME_FUSE`` detections; a frame of 16 takes two): the host backend's
stacked factors, the emulate backend's frame schedules
(:func:`~ekf_fpga_slam.accelerator.schedule.frame_update_schedule`, one
:func:`~ekf_fpga_slam.accelerator.schedule.frame_pass_schedule` per frame).
"""
from __future__ import annotations

import gc
import math
import time
from collections.abc import Callable
from typing import Any

from ekf_fpga_slam.accelerator.host import FRAME_FUSE
from ekf_fpga_slam.bench.common import RATE_HZ, REPEATS, progress
from ekf_fpga_slam.bench.iteration import IterationBench, Search

#: detections per frame the bench reports
FRAME_SIZES = (1, 4, 8, 16)


def frames_backend(backend: str, sizes: tuple[int, ...], start: int, limit: int,
                   repeats: int = REPEATS, tolerance: float = 0.01,
                   log: Callable[[str], None] = progress,
                   fuse: int | None = None) -> dict[str, Any]:
    """Search the largest map at 14 Hz frames of each size, for one backend.

    :param backend: 'emulate' or 'host'
    :param sizes: detections per frame
    :param start: a map size to try first (the per-update figure)
    :param limit: the largest n the search may try
    :param repeats: frames timed per n (median)
    :param tolerance: relative bisection tolerance
    :param log: progress sink
    :param fuse: detections per covariance pass at most (None: the backend's default, one
        pass per frame; 1: a pass per detection, for comparison)
    :return: {'max_features_at_14hz': {k: n}, 'searched_s': {k: {n: s}}, 'notes': {k: ...}}
    """
    bench = IterationBench(backend, limit, fuse=fuse)

    def measure(n: int, reps: int) -> float:
        bench.resize(n)
        return bench.measure(reps)

    best: dict[str, int] = {}
    searched: dict[str, dict[str, float]] = {}
    notes: dict[str, str] = {}
    for k in sizes:
        bench.updates = k
        search = Search(measure, 1.0 / RATE_HZ, limit)
        for n in sorted({max(1, min(limit, start)),
                         max(1, min(limit, int(start / math.sqrt(k))))}):
            search.time_at(n, repeats)
        n_best, note = search.max_features(tolerance, repeats)
        best[str(k)] = n_best
        searched[str(k)] = {str(n): t for n, t in sorted(search.times.items())}
        if note:
            notes[str(k)] = note
        log(f'{backend}: frames of {k} at {RATE_HZ:g} Hz: max features {n_best} {note}')
    return {'max_features_at_14hz': best, 'searched_s': searched, 'notes': notes}


def frames_benchmark(starts: dict[str, int], limits: dict[str, int],
                     sizes: tuple[int, ...] = FRAME_SIZES, repeats: int = REPEATS,
                     tolerance: float = 0.01) -> dict[str, Any]:
    """Run :func:`frames_backend` for every backend of ``starts``.

    :param starts: backend → the map size to try first
    :param limits: backend → the largest n the search may try
    :param sizes: detections per frame
    :param repeats: frames timed per n
    :param tolerance: relative bisection tolerance
    :return: the ``frames`` section: backend → {k: n}, plus ``method``, ``searched_s``,
        ``notes`` and ``wall_s``
    """
    t0 = time.perf_counter()
    out: dict[str, Any] = {}
    searched: dict[str, Any] = {}
    notes: dict[str, Any] = {}
    for name, start in starts.items():
        rec = frames_backend(name, sizes, start, limits[name], repeats, tolerance)
        gc.collect()                              # free that backend's store now
        out[name] = rec['max_features_at_14hz']
        searched[name] = rec['searched_s']
        if rec['notes']:
            notes[name] = rec['notes']
    out['method'] = (f'largest n whose median frame time fits 1/{RATE_HZ:g} s: a Predict '
                     'with the association read-back, then k Updates of distinct landmarks '
                     "with one stamp, through the offload server (the frame's downdates in "
                     f'passes of up to {FRAME_FUSE} detections: host, stacked factors; '
                     'emulate, frame schedules); bisection on measured times')
    out['searched_s'] = searched
    if notes:
        out['notes'] = notes
    out['wall_s'] = time.perf_counter() - t0
    return out
