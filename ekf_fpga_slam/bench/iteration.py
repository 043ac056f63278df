"""One EKF iteration per backend against n, and the largest n that fits the update rate.

``backends``: for ``emulate`` and ``host``, the median wall time of one EKF iteration (a
prediction and one update through ``Accelerator.handle``, with its reply, plus the
soft-core's association query: a spatial-index disc query and the read-back of the
candidates' means and marginals) at each n of the grid, and the largest n that fits 1/14 s,
found by bisection on measured iteration times.
"""
from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ekf_fpga_slam.accelerator.config import AcceleratorConfig
from ekf_fpga_slam.accelerator.machine import Accelerator
from ekf_fpga_slam.bench.common import R_MEAS, RATE_HZ, REPEATS, progress
from ekf_fpga_slam.errors import ConfigError
from ekf_fpga_slam.models import (
    SensorPose,
    inverse_measurement,
    measurement_model,
    motion_model,
)
from ekf_fpga_slam.protocol import Augment, Delete, Predict, Request, Update


class IterationBench:
    """An Accelerator whose map grows and shrinks to n, timed one iteration at a time.

    The map: landmarks uniformly on a square of density 1 per 4 m² around the robot, each
    added with an Augment from a range-bearing observation. One iteration is what the node
    does per frame: a Predict request (its reply carries the association candidates' means
    and marginals), the spatial query that finds those candidates, and ``updates`` Update
    requests (distinct candidates), all with the frame's stamp, through the offload server
    as the accelerator node runs them (both backends apply a frame's downdates in one
    pass when the next stamp comes). That pass may overlap the next request, so the median
    over consecutive iterations is the sustained rate, every pass included.

    :param backend: 'emulate' or 'host'
    :param capacity: landmarks the store is built for
    :param seed: random seed
    :param updates: Update requests per iteration (detections per frame)
    :param fuse: updates whose downdates one covariance pass applies at most (None: the
        backend's default; 1: a pass per update, the comparison's baseline)
    """

    def __init__(self, backend: str, capacity: int, seed: int = 0, updates: int = 1,
                 fuse: int | None = None) -> None:
        """Build the accelerator with an empty map."""
        from ekf_fpga_slam.accelerator.server import OffloadServer
        from ekf_fpga_slam.softcore.spatial import GridIndex

        self.backend = backend
        self.updates = updates
        self.config = AcceleratorConfig(backend=backend, capacity=capacity, rate_hz=RATE_HZ)
        self.accel = Accelerator(self.config, np.zeros(3), np.diag([1e-4, 1e-4, 1e-5]),
                                 accel_epoch=1)
        if fuse is not None:
            self._set_fuse(fuse)
        self.server = OffloadServer(self.accel, RATE_HZ)
        self.frame = 0
        self.rng = np.random.default_rng(seed)
        self.grid = GridIndex(4.0)
        self.positions: list[np.ndarray] = []
        self.seq = 0
        self.radius = 8.0
        self.sensor = SensorPose()
        #: called after every request, as the accelerator node does its checkpoint step
        self.after_request: Callable[[], object] | None = None

    def _set_fuse(self, fuse: int) -> None:
        """Rebuild the emulate backend, or set the host store's bound (its ``fuse``)."""
        from ekf_fpga_slam.accelerator.emulate import EmulateBackend
        from ekf_fpga_slam.accelerator.host import HostBackend

        be = self.accel.backend
        if isinstance(be, HostBackend):
            be.host.fuse = fuse
        elif isinstance(be, EmulateBackend):
            self.accel.backend = EmulateBackend(self.config, fuse=fuse)
        else:
            raise ConfigError(f"fuse applies to the 'emulate' and 'host' backends, "
                              f'not {be.name!r}')

    def _request(self, op: Any, read: tuple[int, ...] = (), marginals: bool = False,
                 stamp_ns: int = 0) -> Any:
        self.seq += 1
        reply = self.server.handle(Request(self.seq, 1, op, read=read, marginals=marginals,
                                           stamp_ns=stamp_ns))
        self.server.take_finished()
        if self.after_request is not None:
            self.after_request()
        if not reply.ok:
            raise ConfigError(f'benchmark request must be applied, not {reply.status.name}: '
                              f'{reply.error}')
        return reply

    @property
    def n(self) -> int:
        """Landmarks in the map."""
        return self.accel.n_features

    def resize(self, n: int) -> None:
        """Grow (Augment) or shrink (Delete the last landmark) the map to n landmarks.

        :param n: target size
        """
        while self.n > n:
            self._request(Delete(self.n - 1))
            self.grid.swap_remove(len(self.positions) - 1)
            self.positions.pop()
        mu_v, _ = self.accel.pose()
        half = math.sqrt(4.0 * max(n, 1)) / 2.0
        while self.n < n:
            xy = self.rng.uniform(-half, half, 2)
            d = xy - mu_v[:2]
            z = np.array([max(float(np.hypot(*d)), 0.5),
                          math.atan2(d[1], d[0]) - float(mu_v[2])])
            inv = inverse_measurement(mu_v, z, self.sensor)
            self._request(Augment(-1, inv.landmark, inv.Gv, inv.Gz, R_MEAS))
            self.positions.append(inv.landmark)
            self.grid.append(inv.landmark)

    def iteration(self) -> float:
        """Run one iteration and return its wall time.

        :return: seconds
        """
        t0 = time.perf_counter()
        self.frame += 1
        stamp = int(self.frame * 1e9 / RATE_HZ)
        mu_v, _ = self.accel.pose()
        cand = self.grid.query_disc(mu_v[:2], self.radius)[:max(32, self.updates)]
        mres = motion_model(mu_v, 0.0, 0.0, 1.0 / RATE_HZ, 0.05, 0.02)   # stand still
        reply = self._request(Predict(mres.mu_v, mres.F, mres.Q),
                              read=tuple(int(i) for i in cand), marginals=True,
                              stamp_ns=stamp)
        pose = reply.mu_v
        for k in range(self.updates):
            i = int(cand[k]) if k < cand.size else int(self.rng.integers(self.n))
            mu_f = reply.mu_f[k] if k < cand.size else self.positions[i]
            meas = measurement_model(pose, mu_f, self.sensor)
            nu = self.rng.normal(0.0, 0.2, 2) * np.sqrt(np.diag(R_MEAS))
            pose = self._request(Update(i, nu, meas.Hv, meas.Hf, R_MEAS), stamp_ns=stamp).mu_v
        return time.perf_counter() - t0

    def measure(self, repeats: int = REPEATS) -> float:
        """Median wall time of ``repeats`` iterations after one warm-up.

        :param repeats: timed iterations
        :return: seconds
        """
        self.iteration()
        return float(np.median([self.iteration() for _ in range(repeats)]))


@dataclass
class Search:
    """Bisection for the largest n whose measured iteration fits 1/rate_hz.

    :ivar measure: (n, repeats) → median seconds of one iteration at n landmarks
    :ivar budget_s: 1/rate_hz
    :ivar limit: the largest n the search may try
    :ivar times: every (n → median seconds) measured
    """

    measure: Callable[[int, int], float]
    budget_s: float
    limit: int
    times: dict[int, float] = field(default_factory=dict)

    def time_at(self, n: int, repeats: int = REPEATS) -> float:
        """Measure (once) the median iteration time at n landmarks.

        :param n: landmarks
        :param repeats: iterations
        :return: seconds
        """
        if n not in self.times:
            self.times[n] = self.measure(n, repeats)
        return self.times[n]

    def max_features(self, tolerance: float = 0.01, repeats: int = REPEATS) -> tuple[int, str]:
        """Bisect between the largest measured n that fits and the smallest that does not.

        :param tolerance: stop when hi − lo ≤ tolerance · lo (and ≥ 1)
        :param repeats: iterations per measured n
        :return: the largest fitting n and a note ('' or why the search stopped)
        """
        fits = sorted(n for n, t in self.times.items() if t <= self.budget_s)
        over = sorted(n for n, t in self.times.items() if t > self.budget_s)
        lo = fits[-1] if fits else 0
        above = [n for n in over if n > lo]
        hi = above[0] if above else None
        while hi is None:                             # extend upwards until one does not fit
            if lo >= self.limit:
                return lo, f'capped at the benchmark capacity {self.limit}'
            nxt = min(self.limit, max(lo + 1, int(lo * 1.25)))
            if self.time_at(nxt, repeats) <= self.budget_s:
                lo = nxt
            else:
                hi = nxt
        if lo == 0 and self.time_at(1, repeats) > self.budget_s:
            return 0, 'not even one landmark fits'
        while hi - lo > max(1, int(tolerance * lo)):
            mid = (lo + hi) // 2
            if self.time_at(mid, repeats) <= self.budget_s:
                lo = mid
            else:
                hi = mid
        return lo, ''


def run_backend(backend: str, grid: tuple[int, ...], limit: int, repeats: int,
                tolerance: float) -> dict[str, Any]:
    """Measure one backend on the grid, then search its max features at 14 Hz.

    :param backend: 'emulate' or 'host'
    :param grid: landmark counts to time
    :param limit: the largest n the search may try
    :param repeats: iterations per point
    :param tolerance: relative bisection tolerance
    :return: the backend's record
    """
    bench = IterationBench(backend, max(limit, max(grid)))

    def measure(n: int, reps: int) -> float:
        bench.resize(n)
        return bench.measure(reps)

    search = Search(measure, 1.0 / RATE_HZ, limit)
    t0 = time.perf_counter()
    for n in grid:
        search.time_at(n, repeats)
        progress(f'{backend}: n={n} iteration {search.times[n] * 1e3:.2f} ms')
    best, note = search.max_features(tolerance, repeats)
    progress(f'{backend}: max features at {RATE_HZ:g} Hz = {best} {note}')
    rec: dict[str, Any] = {
        'iteration_s': {str(n): search.times[n] for n in grid},
        'searched_s': {str(n): t for n, t in sorted(search.times.items())},
        'max_features_at_14hz': best,
        'wall_s': time.perf_counter() - t0,
    }
    if note:
        rec['search_note'] = note
    if backend == 'host':
        host = getattr(bench.accel.backend, 'host', None)
        rec['kernel'] = getattr(host, 'kernel_name', None)
        rec['threads'] = getattr(getattr(host, 'kernel', None), 'threads', None)
    return rec
