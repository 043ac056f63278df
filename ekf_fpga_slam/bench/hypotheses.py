"""Multi-hypothesis association: the manager's bookkeeping and the accelerator's work per frame.

A synthetic run with unknown ids and clutter (:func:`ekf_fpga_slam.bags.sim.simulate`) goes
through :func:`~ekf_fpga_slam.evaluation.pipeline.drive` with a
:class:`~ekf_fpga_slam.softcore.hypotheses.HypothesisManager` over ONE
:class:`~ekf_fpga_slam.accelerator.machine.Accelerator` of k hypothesis slots, for each k.
Per frame (inputs are frames and odometry; the figures divide by the frames), in CPU
seconds of the driving thread (``time.thread_time``: what other processes on a shared
machine take is not counted; ``elapsed_s_per_frame`` is the wall time):

* ``bookkeeping_s_per_frame``: the manager's own host time, i.e. the run's time less
  the time inside the accelerator's ``handle`` and inside the hypotheses' soft-core methods
  (``on_odom``, ``on_frame``, ``flush``, ``next_request``, ``on_reply``), plus the scoring
  the manager adds to each association (likelihood terms, alternatives): soft-core copies,
  the branching decision, renumbering, scoring (``scoring_s_per_frame`` of it), merging;
  ``copying_s_per_frame`` of it: the soft-core copies taken before each frame that may
  branch (``SoftCore.copy``) and the children made from them;
* ``softcore_s_per_frame``: every soft-core-side second (the k soft-cores and the manager);
* ``emulated_s_per_frame``: the accelerator's emulated time (timing model) summed over every
  reply, the manager's Branch and Drop included, against ``k × emulated_s_per_frame`` of
  k = 1 (the single-hypothesis accelerator);
* ``live_per_frame``: hypotheses alive after a frame, on average; ``copies_per_frame``.

``ekf-fpga-slam bench`` reports :func:`hypotheses_benchmark` as ``hypotheses``.
"""
from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np

from ekf_fpga_slam.accelerator.machine import Accelerator
from ekf_fpga_slam.bags.sim import SimConfig, simulate
from ekf_fpga_slam.evaluation.pipeline import drive
from ekf_fpga_slam.parameters import Values, accelerator_config, initial_pose, softcore_config
from ekf_fpga_slam.protocol import Reply, Request
from ekf_fpga_slam.softcore import hypotheses as mh
from ekf_fpga_slam.softcore.core import SoftCore

#: the clock of every figure: this thread's CPU time, so that other processes on a shared
#: machine do not count (the accelerator's own threads, if any, are not this thread's)
_now = time.thread_time

#: soft-core methods whose time is the hypotheses' own work, not the manager's
CORE_METHODS = ('on_odom', 'on_frame', 'flush', 'next_request', 'on_reply')
#: the manager's scoring, run inside a soft-core's association hook
SCORING = ('frame_terms', 'frame_ll', 'alternatives')


class _Clock:
    """Seconds accumulated by the instrumented calls (outermost calls only)."""

    def __init__(self) -> None:
        self.core = 0.0
        self.scoring = 0.0
        self.copying = 0.0    # soft-core snapshots and children made from them (bookkeeping)
        self.accel = 0.0
        self.depth = 0
        self.calls = 0        # instrumented calls (each costs the wrapper's own time)

    def bookkeeping(self, total: float, overhead: float) -> float:
        """Return the manager's seconds within ``total`` (the wrappers' own cost taken out)."""
        return total - self.accel - self.core + self.scoring - self.calls * overhead


def _timed(fn: Callable[..., Any], clock: _Clock, name: str) -> Callable[..., Any]:
    """Wrap ``fn`` so that its outermost calls add their seconds to ``clock.<name>``."""
    def timed(*a: Any, **kw: Any) -> Any:
        clock.calls += 1
        if clock.depth:
            return fn(*a, **kw)
        clock.depth += 1
        t = _now()
        try:
            return fn(*a, **kw)
        finally:
            setattr(clock, name, getattr(clock, name) + _now() - t)
            clock.depth -= 1
    return timed


@contextmanager
def _instrumented(clock: _Clock) -> Iterator[None]:
    """Time the soft-cores' methods while the block runs."""
    saved = {name: getattr(SoftCore, name) for name in CORE_METHODS}
    copy, child = SoftCore.copy, mh.HypothesisManager._child
    for name, fn in saved.items():
        setattr(SoftCore, name, _timed(fn, clock, 'core'))
    SoftCore.copy = _timed(copy, clock, 'copying')               # type: ignore[method-assign]
    mh.HypothesisManager._child = _timed(child, clock, 'copying')  # type: ignore[method-assign]
    try:
        yield
    finally:
        for name, fn in saved.items():
            setattr(SoftCore, name, fn)
        SoftCore.copy = copy                                      # type: ignore[method-assign]
        mh.HypothesisManager._child = child                       # type: ignore[method-assign]


@contextmanager
def _scoring_timed(clock: _Clock) -> Iterator[None]:
    """Time the manager's scoring functions (called inside the soft-cores' on_reply)."""
    saved = {name: getattr(mh, name) for name in SCORING}

    def timed(fn: Callable[..., Any]) -> Callable[..., Any]:
        def call(*a: Any, **kw: Any) -> Any:
            clock.calls += 1
            t = _now()
            try:
                return fn(*a, **kw)
            finally:
                clock.scoring += _now() - t
        return call

    for name, fn in saved.items():
        setattr(mh, name, timed(fn))
    try:
        yield
    finally:
        for name, fn in saved.items():
            setattr(mh, name, fn)


class _TimedAccelerator:
    """An accelerator whose ``handle`` time is added to the clock (outside the soft-cores)."""

    def __init__(self, acc: Accelerator, clock: _Clock) -> None:
        self.acc, self.clock = acc, clock
        self.max_hypotheses = acc.max_hypotheses

    def handle(self, request: Request) -> Reply:
        self.clock.calls += 1
        t = _now()
        depth, self.clock.depth = self.clock.depth, 1   # not core time, even inside one
        try:
            return self.acc.handle(request)
        finally:
            dt = _now() - t
            self.clock.accel += dt
            self.clock.depth = depth


def wrapper_overhead(calls: int = 20000) -> float:
    """Return the seconds one instrumented call adds (a wrapped no-op against a plain one).

    :param calls: calls timed
    :return: seconds per call, ≥ 0
    """
    def noop() -> None:
        return None

    wrapped = _timed(noop, _Clock(), 'core')
    t = _now()
    for _ in range(calls):
        noop()
    base = _now() - t
    t = _now()
    for _ in range(calls):
        wrapped()
    return max(0.0, (_now() - t - base) / calls)


def run_k(k: int, sim: SimConfig, backend: str = 'emulate', ratio: float = 10.0,
          prune: float = 1e-3) -> dict[str, float]:
    """Run the synthetic world with k hypothesis slots and return the per-frame figures.

    :param k: hypotheses (and slots), ≥ 1
    :param sim: the world
    :param backend: the accelerator backend
    :param ratio: ``MultiConfig.ratio``
    :param prune: ``MultiConfig.prune``
    :return: the figures of the module docstring
    """
    w = simulate(sim)
    data = w.to_input_bag()
    cfg = Values({**w.params(), 'backend': backend, 'capacity': 4 * sim.landmarks + 64})
    acc = Accelerator(accelerator_config(cfg), *initial_pose(cfg), max_hypotheses=k)
    clock = _Clock()
    timed = _TimedAccelerator(acc, clock)
    mgr = mh.HypothesisManager(softcore_config(cfg), timed,
                               mh.MultiConfig(max_hypotheses=k, ratio=ratio, prune=prune),
                               epoch=1)
    frames = len(data.frames)
    live = [0]
    overhead = wrapper_overhead()
    per_frame: list[float] = []
    mark = [0.0, 0.0]                          # time, bookkeeping at the last frame

    def after_frame(_n: int, _stamp: int) -> None:
        live[0] += len(mgr.hypotheses)
        now = _now() - t0
        book_now = clock.bookkeeping(now, overhead)
        per_frame.append(book_now - mark[1])
        mark[:] = [now, book_now]

    with _instrumented(clock), _scoring_timed(clock):
        t0 = _now()
        w0 = time.perf_counter()
        run = drive(mgr, mgr.handle, data, after_frame)
        total = _now() - t0
        elapsed = time.perf_counter() - w0
    soft = total - clock.accel
    book = clock.bookkeeping(total, overhead)
    return {'k': k, 'frames': frames, 'bookkeeping_s_per_frame': book / frames,
            'bookkeeping_s_per_frame_median': float(np.median(per_frame)),
            'scoring_s_per_frame': clock.scoring / frames,
            'copying_s_per_frame': clock.copying / frames,
            'softcore_s_per_frame': soft / frames,
            'elapsed_s_per_frame': elapsed / frames,
            'accelerator_host_s_per_frame': clock.accel / frames,
            'emulated_s_per_frame': run.emulated_s / frames,
            'live_per_frame': live[0] / frames,
            'copies_per_frame': mgr.stats.copies / frames,
            'branches': mgr.stats.branches, 'ambiguous_frames': mgr.stats.ambiguous}


def hypotheses_benchmark(ks: tuple[int, ...] = (1, 2, 4, 8), *, landmarks: int = 60,
                         duration: float = 30.0, seed: int = 0, clutter: float = 0.5,
                         backend: str = 'emulate') -> dict[str, Any]:
    """Return the per-frame figures at each k (see the module docstring).

    :param ks: hypothesis counts (1 is the single-hypothesis reference and always run)
    :param landmarks: landmarks of the world
    :param duration: its length [s]
    :param seed: its seed
    :param clutter: false detections per frame (mean)
    :param backend: the accelerator backend
    :return: {'method', 'world', 'per_k': {k: figures}, 'emulated_over_k_single':
        {k: emulated_s_per_frame[k] / (k × emulated_s_per_frame[1])}}
    """
    sim = SimConfig(landmarks=landmarks, duration=duration, seed=seed, unknown_ids=True,
                    clutter=clutter, miss_rate=0.1)
    per_k = {str(k): run_k(k, sim, backend) for k in sorted({1, *ks})}
    one = per_k['1']['emulated_s_per_frame']
    return {
        'method': f'simulate(landmarks={landmarks}, duration={duration:g}, seed={seed}, '
                  f'unknown_ids, clutter={clutter:g}, miss_rate=0.1), {backend} backend, '
                  f'MultiConfig(ratio=10, prune=1e-3); thread CPU seconds per frame; '
                  f'bookkeeping = all − accelerator handle − soft-core methods + manager '
                  f'scoring',
        'per_k': per_k,
        'emulated_over_k_single': {k: rec['emulated_s_per_frame'] / (int(k) * one)
                                   for k, rec in per_k.items()},
    }


__all__ = ['hypotheses_benchmark', 'run_k']
