"""``ekf-fpga-slam bench``: how fast the accelerator's backends run on this machine.

Everything is measured in the same run, on this machine, never copied from elsewhere:

* ``bandwidth_gb_s``: an in-place float32 pass (x *= 1, one thread per CPU) over an array the
  size of the covariance at 12,000 landmarks, counting the bytes read and written;
* ``bound_features_at_14hz``: the n whose single read + write of the covariance's triangle
  (4·m(m+1)/2 bytes each way in float32) takes 1/14 s at that bandwidth;
* ``backends``: for ``emulate`` and ``host``, the median wall time of one EKF iteration (a
  prediction and one update through ``Accelerator.handle``, with its reply, plus the
  soft-core's association query: a spatial-index disc query and the read-back of the
  candidates' means and marginals) at n ∈ {500, 1000, 1800, 5000, 12000}, and the largest
  n that fits 1/14 s, found by bisection on measured iteration times;
* ``dense_numpy``: the textbook dense float64 EKF (``P = F P Fᵀ + Q``, ``P = (I − KH) P``)
  at n = 1000 for comparison;
* ``end_to_end``: a synthetic 2000-landmark run through the soft-core and the accelerator
  (``method`` says how it was run);
* ``memory``: peak RSS of an accelerator process holding 12,000 landmarks (host backend);
* ``checkpoint_delay``: how much a checkpoint being written delays the replies at 12,000
  landmarks (host backend, the node's background writer: a forked copy-on-write child).

``--quick`` runs a reduced version (small n, small arrays) in seconds, for the tests.
"""
from __future__ import annotations

import argparse
import cProfile
import gc
import io
import json
import math
import os
import platform
import pstats
import subprocess
import sys
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ekf_fpga_slam.accelerator.config import AcceleratorConfig
from ekf_fpga_slam.accelerator.machine import Accelerator
from ekf_fpga_slam.errors import ConfigError
from ekf_fpga_slam.models import (
    SensorPose,
    inverse_measurement,
    measurement_model,
    motion_model,
)
from ekf_fpga_slam.protocol import Augment, Delete, Predict, Request, Update

RATE_HZ = 14.0
PAPER_FPGA_FEATURES = 1800       # Bonato et al., Section 5.1
PAPER_PENTIUM_FEATURES = 572     # Table 6
GRID = (500, 1000, 1800, 5000, 12000)
QUICK_GRID = (50, 100, 200)
R_MEAS = np.diag([0.1 ** 2, 0.01 ** 2])
REPEATS = 5
#: simulated seconds of the node replay (its lossless pacing is slow: keep it bounded)
REPLAY_DURATION_S = 30.0


def _state_dim(n: int) -> int:
    return 3 + 2 * n


# -- the machine ---------------------------------------------------------------------------------
def machine_info() -> dict[str, Any]:
    """Describe the CPU, the cores and the numpy/BLAS build, by introspection only.

    :return: a JSON-able dict
    """
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path('/proc/cpuinfo').read_text(errors='replace').splitlines():
            if line.startswith('model name'):
                cpu = line.split(':', 1)[1].strip()
                break
    except OSError:
        pass
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count() or 1
    info: dict[str, Any] = {
        'cpu_model': cpu, 'cores': os.cpu_count(), 'usable_cpus': usable,
        'platform': platform.platform(), 'python': platform.python_version(),
        'numpy': np.__version__,
    }
    try:
        cfg = np.show_config(mode='dicts')
        deps = cfg.get('Build Dependencies', {}) if isinstance(cfg, dict) else {}
        info['numpy_blas'] = {k: deps.get('blas', {}).get(k) for k in ('name', 'version',
                                                                        'openblas configuration')}
    except (TypeError, AttributeError):  # older numpy: no mode='dicts'
        info['numpy_blas'] = None
    try:
        import scipy

        cfg2 = scipy.show_config(mode='dicts')
        deps2 = cfg2.get('Build Dependencies', {}) if isinstance(cfg2, dict) else {}
        info['scipy'] = scipy.__version__
        info['scipy_blas'] = {k: deps2.get('blas', {}).get(k) for k in ('name', 'version',
                                                                         'openblas configuration')}
    except (ImportError, TypeError, AttributeError):
        info['scipy_blas'] = None
    try:
        mem = next(ln for ln in Path('/proc/meminfo').read_text().splitlines()
                   if ln.startswith('MemTotal'))
        info['mem_total_gb'] = round(int(mem.split()[1]) * 1024 / 1e9, 1)
    except (OSError, StopIteration, ValueError):
        pass
    from ekf_fpga_slam.accelerator.host_kernels import compile_kernel, kernel_unavailable_reason
    info['host_kernel'] = 'c' if compile_kernel() is not None else 'blas'
    if kernel_unavailable_reason():
        info['host_kernel_note'] = kernel_unavailable_reason()
    return info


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
    m = _state_dim(n_landmarks)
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
    m = _state_dim(n)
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


# -- one EKF iteration at n features -----------------------------------------------------------
class IterationBench:
    """An Accelerator whose map grows and shrinks to n, timed one iteration at a time.

    The map: landmarks uniformly on a square of density 1 per 4 m² around the robot, each
    added with an Augment from a range-bearing observation. One iteration is what the node
    does per frame: a Predict request (its reply carries the association candidates' means
    and marginals), the spatial query that finds those candidates, and one Update request.
    The host backend's covariance pass may overlap the next request (whose first read of
    the triangle waits for it), so the median over consecutive iterations is the sustained
    rate, every pass included.

    :param backend: 'emulate' or 'host'
    :param capacity: landmarks the store is built for
    :param seed: random seed
    """

    def __init__(self, backend: str, capacity: int, seed: int = 0) -> None:
        """Build the accelerator with an empty map."""
        from ekf_fpga_slam.softcore.spatial import GridIndex

        self.backend = backend
        self.config = AcceleratorConfig(backend=backend, capacity=capacity, rate_hz=RATE_HZ)
        self.accel = Accelerator(self.config, np.zeros(3), np.diag([1e-4, 1e-4, 1e-5]),
                                 accel_epoch=1)
        self.rng = np.random.default_rng(seed)
        self.grid = GridIndex(4.0)
        self.positions: list[np.ndarray] = []
        self.seq = 0
        self.radius = 8.0
        self.sensor = SensorPose()

    def _request(self, op: Any, read: tuple[int, ...] = (), marginals: bool = False) -> Any:
        self.seq += 1
        reply = self.accel.handle(Request(self.seq, 1, op, read=read, marginals=marginals))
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
        mu_v, _ = self.accel.pose()
        cand = self.grid.query_disc(mu_v[:2], self.radius)[:32]
        mres = motion_model(mu_v, 0.0, 0.0, 1.0 / RATE_HZ, 0.05, 0.02)   # stand still
        reply = self._request(Predict(mres.mu_v, mres.F, mres.Q),
                              read=tuple(int(i) for i in cand), marginals=True)
        i = int(cand[0]) if cand.size else int(self.rng.integers(self.n))
        mu_f = reply.mu_f[0] if cand.size else self.positions[i]
        meas = measurement_model(reply.mu_v, mu_f, self.sensor)
        nu = self.rng.normal(0.0, 0.2, 2) * np.sqrt(np.diag(R_MEAS))
        self._request(Update(i, nu, meas.Hv, meas.Hf, R_MEAS))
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


# -- the textbook dense EKF ----------------------------------------------------------------------
def dense_numpy_iteration(n: int, repeats: int = REPEATS, seed: int = 0) -> float:
    """Median time of one iteration of the plain dense float64 EKF most Python code uses.

    Prediction P = Fx P Fxᵀ + Qx with the full m × m Jacobian, update with a dense H,
    K = P Hᵀ S⁻¹ and P = (I − K H) P.

    :param n: landmarks
    :param repeats: timed iterations
    :param seed: random seed
    :return: seconds
    """
    rng = np.random.default_rng(seed)
    m = _state_dim(n)
    A = rng.normal(0.0, 0.01, (m, m))
    P = A @ A.T + np.eye(m) * 0.1
    mu = rng.normal(0.0, 10.0, m)

    def one() -> float:
        nonlocal P, mu
        t0 = time.perf_counter()
        Fx = np.eye(m)
        Fx[0, 2], Fx[1, 2] = 0.01, -0.01
        Qx = np.zeros((m, m))
        Qx[:3, :3] = np.eye(3) * 1e-4
        P = Fx @ P @ Fx.T + Qx
        i = int(rng.integers(n))
        H = np.zeros((2, m))
        H[:, :3] = [[-0.7, -0.7, 0.0], [0.1, -0.1, -1.0]]
        H[:, 3 + 2 * i:5 + 2 * i] = [[0.7, 0.7], [-0.1, 0.1]]
        S = H @ P @ H.T + R_MEAS
        K = P @ H.T @ np.linalg.inv(S)
        mu = mu + K @ rng.normal(0.0, 0.01, 2)
        P = (np.eye(m) - K @ H) @ P
        return time.perf_counter() - t0

    one()
    return float(np.median([one() for _ in range(repeats)]))


# -- end to end ----------------------------------------------------------------------------------
def lap_duration(landmarks: int, speed: float, seed: int = 0) -> float:
    """Return the simulated seconds one lap of the sim's loop takes at ``speed``.

    :param landmarks: landmarks of the world (the loop grows with them)
    :param speed: forward speed [m/s]
    :param seed: random seed
    :return: seconds
    """
    from ekf_fpga_slam.bags.sim import SimConfig, simulate

    world = simulate(SimConfig(landmarks=landmarks, duration=1.0, seed=seed, speed=speed))
    return float(world.loop_length / speed)


def end_to_end_inprocess(landmarks: int, duration: float, backend: str = 'host',
                         seed: int = 0, speed: float = 1.0) -> dict[str, Any]:
    """Run a synthetic world through the soft-core and the accelerator in one process.

    No DDS: ``SoftCore`` (the node's pure core) talks to ``Accelerator.handle`` directly,
    inputs are fed in stamp order. An update's latency is its request/reply round trip
    plus, for the host backend, the wait for its covariance pass (which otherwise overlaps
    the reply and the next request).

    :param landmarks: landmarks of the simulated world
    :param duration: simulated seconds
    :param backend: accelerator backend
    :param seed: random seed
    :param speed: the robot's forward speed [m/s]
    :return: the end_to_end record
    """
    from ekf_fpga_slam.bags.sim import SimConfig, simulate
    from ekf_fpga_slam.softcore.config import SoftCoreConfig
    from ekf_fpga_slam.softcore.core import SoftCore

    world = simulate(SimConfig(landmarks=landmarks, duration=duration, seed=seed,
                               speed=speed))
    p = world.params()
    sc = SoftCore(SoftCoreConfig(
        range_std=p['range_std'], bearing_std=p['bearing_std'], v_std=p['v_std'],
        omega_std=p['omega_std'], init_x=p['init_x'], init_y=p['init_y'],
        init_yaw=p['init_yaw'], init_pos_std=p['init_pos_std'],
        init_yaw_std=p['init_yaw_std'], max_range=world.config.max_range,
        fov=world.config.fov), epoch=1)
    cap = max(landmarks + landmarks // 4 + 16, 64)
    accel = Accelerator(AcceleratorConfig(backend=backend, capacity=cap), sc.mu_v,
                        sc.Sigma_vv, accel_epoch=1)
    events: list[tuple[int, int, Any]] = [(int(s), 0, (float(v), float(w))) for s, v, w in
                                          zip(world.odom.stamps, world.odom.v,
                                              world.odom.omega, strict=True)]
    events += [(int(f.stamp_ns), 1, f) for f in world.frames]
    events.sort(key=lambda e: (e[0], e[1]))
    update_lat: list[float] = []
    frame_lat: list[float] = []

    host = getattr(accel.backend, 'host', None)

    def handle(req: Request) -> Any:
        t0 = time.perf_counter()
        rep = accel.handle(req)
        if isinstance(req.op, Update):
            if host is not None:
                host.sync()             # count the whole pass, even if it overlaps the reply
            update_lat.append(time.perf_counter() - t0)
        return rep

    t_start = time.perf_counter()
    for stamp, kind, payload in events:
        t0 = time.perf_counter()
        if kind == 0:
            sc.on_odom(stamp, *payload)
        else:
            sc.on_frame(stamp, payload.xy, payload.ids)
        sc.run_with(handle)
        if kind == 1:
            frame_lat.append(time.perf_counter() - t0)
    wall = time.perf_counter() - t_start
    span = (events[-1][0] - events[0][0]) / 1e9 if events else 0.0
    lat = np.array(update_lat) if update_lat else np.zeros(1)
    fl = np.array(frame_lat) if frame_lat else np.zeros(1)
    return {
        'method': 'in-process: SoftCore.run_with(Accelerator.handle) on a simulated world '
                  '(ekf_fpga_slam.bags.sim), no DDS, no node processes',
        'backend': backend,
        'landmarks': int(accel.n_features),
        'world_landmarks': landmarks, 'landmarks_seen': int(world.seen.sum()),
        'speed_m_s': speed,
        'inputs': len(events), 'updates': len(update_lat), 'frames': len(frame_lat),
        'sim_duration_s': span, 'wall_s': wall,
        'real_time_factor': span / wall if wall > 0 else None,
        'update_latency_p50_s': float(np.percentile(lat, 50)),
        'update_latency_p99_s': float(np.percentile(lat, 99)),
        'frame_latency_p99_s': float(np.percentile(fl, 99)),
    }


def end_to_end_replay(landmarks: int, duration: float, workdir: Path, backend: str = 'host',
                      seed: int = 0, timeout_s: float = 1200.0) -> dict[str, Any]:
    """Replay a synthetic bag through both node processes (``ekf-fpga-slam replay``).

    Two subprocesses of the command-line tool: ``sim`` writes the bag, ``replay`` plays it
    losslessly (as fast as the nodes go) through ``softcore_node`` and ``accelerator_node``
    on a DDS domain of its own and reports its wall time and real-time factor.

    :param landmarks: landmarks of the simulated world
    :param duration: simulated seconds
    :param workdir: where the bag and the recording go (replaced)
    :param backend: accelerator backend
    :param seed: random seed
    :param timeout_s: give up after this long
    :return: the record (``error`` set when the replay did not run)
    """
    import re
    import shutil

    exe = [sys.executable, '-m', 'ekf_fpga_slam.cli']
    bag, rec = workdir / 'input', workdir / 'record'
    for p in (bag, rec, workdir / 'record.logs'):
        shutil.rmtree(p, ignore_errors=True)
    workdir.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    domain = str(150 + os.getpid() % 80)
    out: dict[str, Any] = {'method': 'ekf-fpga-slam replay (two node processes, DDS, '
                                     'lossless as fast as possible)',
                           'world_landmarks': landmarks, 'sim_duration_s': duration,
                           'backend': backend}
    try:
        res = subprocess.run([*exe, 'sim', '--out', str(bag), '--landmarks', str(landmarks),
                              '--duration', str(duration), '--seed', str(seed)],
                             capture_output=True, text=True, timeout=timeout_s, env=env,
                             check=False)
        if res.returncode != 0:
            out['error'] = f'sim failed: {res.stderr.strip()[-1000:]}'
            return out
        t0 = time.perf_counter()
        res = subprocess.run([*exe, 'replay', str(bag), '--record', str(rec), '--backend',
                              backend, '--quiet', '--domain-id', domain, '--timeout',
                              str(timeout_s)], capture_output=True, text=True,
                             timeout=timeout_s + 60, env=env, check=False)
        out['process_wall_s'] = time.perf_counter() - t0
    except (OSError, subprocess.SubprocessError) as exc:
        out['error'] = f'replay did not run: {exc}'
        return out
    out['stdout'] = res.stdout.strip()[-500:]
    if res.returncode != 0:
        out['error'] = f'replay failed ({res.returncode}): {res.stderr.strip()[-1000:]}'
        return out
    m = re.search(r'([0-9.]+) s wall, real-time factor ([0-9.]+)', res.stdout)
    if m is None:
        out['error'] = 'replay printed no wall time / real-time factor'
        return out
    out['wall_s'] = float(m.group(1))
    out['real_time_factor'] = float(m.group(2))
    return out


# -- memory --------------------------------------------------------------------------------------
_RSS_CHILD = r'''
import json, resource, sys
from ekf_fpga_slam.bench import IterationBench
n = int(sys.argv[1]); backend = sys.argv[2]
b = IterationBench(backend, n)
b.resize(n)
t = b.measure(3)
peak_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
hwm_kb = next((int(l.split()[1]) for l in open('/proc/self/status')
               if l.startswith('VmHWM')), -1)
print(json.dumps({'n': n, 'peak_rss_bytes': peak_kb * 1024, 'vm_hwm_bytes': hwm_kb * 1024,
                  'iteration_s': t}))
'''


def peak_rss(n: int, backend: str = 'host', timeout_s: float = 900.0) -> dict[str, Any]:
    """Peak RSS of a fresh process holding an accelerator with n landmarks.

    ``peak_rss_bytes`` is the child's ``getrusage(RUSAGE_SELF).ru_maxrss``. Linux carries
    the pre-exec high-water mark of a forked child over the exec, so call this while the
    parent is small (the bench does it first); ``vm_hwm_bytes`` (/proc/self/status VmHWM,
    reset by exec) is the cross-check.

    :param n: landmarks
    :param backend: accelerator backend
    :param timeout_s: give up after this long
    :return: peak_rss_bytes, covariance_bytes (one float32 copy) and their ratio
    """
    res = subprocess.run([sys.executable, '-c', _RSS_CHILD, str(n), backend],
                         capture_output=True, text=True, timeout=timeout_s, check=False)
    if res.returncode != 0:
        return {'n': n, 'error': res.stderr.strip()[-2000:]}
    out: dict[str, Any] = json.loads(res.stdout.strip().splitlines()[-1])
    cov = float(_state_dim(n) ** 2 * 4)
    out.update(backend=backend, covariance_bytes=cov,
               ratio_to_covariance=out['peak_rss_bytes'] / cov, target_ratio=1.3)
    return out


def checkpoint_delay(n: int, workdir: Path, repeats: int = REPEATS) -> dict[str, Any]:
    """Measure the reply delay while a background checkpoint is written at n landmarks.

    The accelerator node sends a reply, then starts the due checkpoint
    (``Accelerator.background_checkpoint``: wait for the pass in flight, fork a writer), and
    handles the next requests while the child writes. The delay of a reply is therefore the
    start call plus what the writer costs the iterations that run meanwhile (copy-on-write
    page copies on the parent's first writes to the covariance, disk and CPU contention):
    ``reply_delay_s`` = start call + (slowest iteration during the write − the median
    iteration without a checkpoint).

    :param n: landmarks (host backend, float32)
    :param workdir: where the checkpoint is written
    :param repeats: iterations for the median without a checkpoint
    :return: the figures, with ``method``
    """
    from ekf_fpga_slam.accelerator.checkpoint import CheckpointDir
    bench = IterationBench('host', n)
    bench.resize(n)
    acc = bench.accel
    acc.checkpoints = CheckpointDir(workdir, keep=1)
    acc.checkpoint_in_background = True
    base = bench.measure(repeats)
    t0 = time.perf_counter()
    acc.background_checkpoint(period_s=1e-9)          # due: requests were handled
    start_s = time.perf_counter() - t0
    during: list[float] = []
    while acc.checkpoints.writing:
        during.append(bench.iteration())
        acc.checkpoints.finish_write()
    write_s = time.perf_counter() - t0
    slowest = max(during) if during else base
    size = sum(p.stat().st_size for p in workdir.glob('checkpoint-*'))
    return {
        'landmarks': n, 'backend': 'host', 'iteration_s': base, 'start_s': start_s,
        'iterations_during_write': len(during), 'slowest_iteration_during_write_s': slowest,
        'median_iteration_during_write_s': float(np.median(during)) if during else base,
        'reply_delay_s': start_s + max(0.0, slowest - base), 'write_s': write_s,
        'file_bytes': size, 'target_s': 0.05,
        'method': 'host backend, float32; one checkpoint by Accelerator.background_checkpoint '
                  '(fork, copy-on-write) while predict+update iterations go on; reply delay = '
                  'start call + slowest iteration during the write − median iteration without',
    }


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


# -- the whole run -------------------------------------------------------------------------------
def scan_extractor_benchmark(scans: int = 200, seed: int = 0) -> dict[str, Any]:
    """Time the pole extractor on 1080-beam scans of the scan simulator's default world.

    :param scans: scans timed (the first ones of the world)
    :param seed: world seed
    :return: median and p99 seconds per scan, beams, scans, detections per scan
    """
    from ekf_fpga_slam.bags.scan_sim import ScanSimConfig, simulate_scans
    from ekf_fpga_slam.bags.sim import SimConfig
    from ekf_fpga_slam.frontend.extractor import PoleExtractor
    cfg = ScanSimConfig()
    duration = scans / SimConfig.rate_hz + 1.0
    sw = simulate_scans(SimConfig(landmarks=300, duration=duration, seed=seed,
                                  max_range=10.0), cfg)
    ex = PoleExtractor()
    times, found = [], []
    for s in sw.scans[:scans]:
        t = time.perf_counter()
        e = ex.extract(s.scan)
        times.append(time.perf_counter() - t)
        found.append(e.xy.shape[0])
    return {'method': 'PoleExtractor.extract (default configuration) on each scan of a '
                      'simulated 300-pole world with walls and clutter, one thread',
            'beams': cfg.beams, 'scans': len(times),
            'median_s': float(np.median(times)), 'p99_s': float(np.percentile(times, 99)),
            'detections_per_scan': float(np.mean(found))}


def _log(msg: str) -> None:
    print(f'[bench] {msg}', file=sys.stderr, flush=True)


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
        _log(f'{backend}: n={n} iteration {search.times[n] * 1e3:.2f} ms')
    best, note = search.max_features(tolerance, repeats)
    _log(f'{backend}: max features at {RATE_HZ:g} Hz = {best} {note}')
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


def run(quick: bool = False, log: Callable[[str], None] = _log,
        replay_dir: Path | None = None) -> dict[str, Any]:
    """Run the benchmark.

    :param quick: the reduced version (seconds)
    :param replay_dir: where to run the node replay for end_to_end (None: in-process only)
    :param log: progress sink
    :return: the bench record (what bench.json holds)
    """
    t_all = time.perf_counter()
    grid = QUICK_GRID if quick else GRID
    repeats = 3 if quick else REPEATS
    out: dict[str, Any] = {'quick': quick, 'rate_hz': RATE_HZ, 'machine': machine_info(),
                           'load_average_start': list(os.getloadavg())}
    mem_n = 300 if quick else 12000          # first, while this process is small
    out['memory'] = peak_rss(mem_n, 'host')
    log(f'peak RSS at {mem_n}: {out["memory"].get("peak_rss_bytes", 0) / 1e9:.2f} GB')
    bw_n = 2000 if quick else 12000
    bw = measure_bandwidth(bw_n, repeats)
    out['bandwidth_gb_s'] = bw['gb_s']
    out['bandwidth'] = {**bw, 'landmarks': bw_n, 'method': 'in-place x *= 1 over a float32 '
                        'array of (3 + 2n)² words, one thread per usable CPU, read + write bytes'}
    bound = bound_features(bw['gb_s'])
    out['bound_features_at_14hz'] = bound
    log(f'bandwidth {bw["gb_s"]:.1f} GB/s → bound {bound} features at {RATE_HZ:g} Hz')
    host_limit = 400 if quick else max(12000, int(bound * 1.1))
    emu_limit = 400 if quick else 12000
    backends: dict[str, Any] = {}
    for name, limit in (('host', host_limit), ('emulate', emu_limit)):
        backends[name] = run_backend(name, grid, limit, repeats, 0.05 if quick else 0.01)
        gc.collect()                              # free that backend's store now
    for rec in backends.values():
        best = rec['max_features_at_14hz']
        rec['achieved_over_bound_features'] = best / bound if bound else None
        rec['achieved_over_bound_bandwidth'] = (triangle_bytes(best) / triangle_bytes(bound)
                                                if bound else None)
        rec['over_paper_fpga_1800'] = best / PAPER_FPGA_FEATURES
        rec['over_paper_pentium_m_572'] = best / PAPER_PENTIUM_FEATURES
    h = backends['host']
    n_big = str(grid[-1])
    if n_big in h['iteration_s']:
        t = h['iteration_s'][n_big]
        h['effective_gb_s_at_max_grid'] = triangle_bytes(int(n_big)) / t / 1e9
        h['fraction_of_bandwidth_at_max_grid'] = h['effective_gb_s_at_max_grid'] / bw['gb_s']
    out['backends'] = backends
    dense_n = 100 if quick else 1000
    dense_s = dense_numpy_iteration(dense_n, repeats)
    ref = min(grid, key=lambda n: abs(n - dense_n))
    out['dense_numpy'] = {
        'landmarks': dense_n, 'iteration_s': dense_s,
        'method': 'float64 textbook: P = Fx P Fxᵀ + Qx, K = P Hᵀ S⁻¹, P = (I − K H) P',
        'host_speedup': dense_s / h['iteration_s'][str(ref)] if str(ref) in h['iteration_s']
        else None,
        'emulate_speedup': dense_s / backends['emulate']['iteration_s'][str(ref)],
        'compared_at': ref,
    }
    log(f'dense numpy at n={dense_n}: {dense_s * 1e3:.1f} ms')
    e2e_n, speed = (60, 5.0) if quick else (2000, 5.0)
    e2e_d = 8.0 if quick else lap_duration(e2e_n, speed)     # one lap: every landmark seen
    inproc = end_to_end_inprocess(e2e_n, e2e_d, 'host', speed=speed)
    e2e: dict[str, Any] = dict(inproc)
    e2e['real_time_factor_source'] = 'in_process'
    if replay_dir is not None:
        rep = end_to_end_replay(e2e_n, REPLAY_DURATION_S, replay_dir, 'host')
        e2e['replay'] = rep
        if 'real_time_factor' in rep:
            e2e['real_time_factor'] = rep['real_time_factor']
            e2e['real_time_factor_in_process'] = inproc['real_time_factor']
            e2e['real_time_factor_source'] = 'replay'
            e2e['method'] = (f"real_time_factor: {rep['method']} on the first "
                             f'{REPLAY_DURATION_S:g} s of the {e2e_n}-landmark world; landmarks '
                             f"and update latencies: {inproc['method']}, one full lap "
                             f'(the nodes do not report per-update wall latency)')
        else:
            e2e['method'] = inproc['method'] + ' (the node replay failed, see replay.error)'
    out['end_to_end'] = e2e
    log(f'end to end: {out["end_to_end"]["landmarks"]} landmarks, RTF '
        f'{out["end_to_end"]["real_time_factor"]:.2f}')
    from ekf_fpga_slam.softcore.assoc_bench import association_benchmark
    sizes = (100, 1000) if quick else (1000, 12000)
    nn = association_benchmark(sizes=sizes, frames=20 if quick else 100)
    out['association'] = {
        'method': 'soft-core association per frame (candidate query, marginal gather, '
                  'gate, nearest neighbour), ~40 candidates per frame at every map size; '
                  'median seconds', 'seconds_per_frame': {str(n): t for n, t in nn.items()}}
    log('association per frame: ' + ', '.join(f'n={n} {t * 1e3:.2f} ms' for n, t in nn.items()))
    out['scan_extractor'] = scan_extractor_benchmark(50 if quick else 500)
    log(f"scan extractor: {out['scan_extractor']['median_s'] * 1e3:.2f} ms per "
        f"{out['scan_extractor']['beams']}-beam scan (median)")
    if not quick:
        out['emulate_profile_at_1800'] = profile_iteration('emulate', 1800)
    import tempfile
    with tempfile.TemporaryDirectory(prefix='ekf-bench-ckpt-') as tmp:
        ck_n = 300 if quick else 12000
        out['checkpoint_delay'] = checkpoint_delay(ck_n, Path(tmp), repeats)
        gc.collect()
    c = out['checkpoint_delay']
    log(f'checkpoint at {ck_n}: reply delay {c["reply_delay_s"] * 1e3:.1f} ms (start '
        f'{c["start_s"] * 1e3:.1f} ms), written in {c["write_s"]:.1f} s')
    out['targets'] = targets(out)
    if quick:
        out['targets_note'] = 'quick run: small n, the targets apply to the full run only'
    out['load_average_end'] = list(os.getloadavg())
    out['wall_s'] = time.perf_counter() - t_all
    return out


def targets(out: dict[str, Any]) -> dict[str, Any]:
    """Check the issue's targets against the measured figures.

    :param out: the bench record
    :return: target → {'value', 'target', 'met'}
    """
    b, e, mem = out['backends'], out['end_to_end'], out.get('memory', {})
    rows: dict[str, Any] = {
        'host_max_features_at_14hz': (b['host']['max_features_at_14hz'], '>= 12000',
                                      b['host']['max_features_at_14hz'] >= 12000),
        'host_fraction_of_bound_features': (b['host']['achieved_over_bound_features'],
                                            '>= 0.7', (b['host']['achieved_over_bound_features']
                                                       or 0) >= 0.7),
        'emulate_max_features_at_14hz': (b['emulate']['max_features_at_14hz'], '>= 1800',
                                         b['emulate']['max_features_at_14hz'] >= 1800),
        'end_to_end_real_time_factor': (e['real_time_factor'], '>= 1',
                                        (e['real_time_factor'] or 0) >= 1),
        'end_to_end_update_p99_s': (e['update_latency_p99_s'], f'< {1 / RATE_HZ:.4f}',
                                    e['update_latency_p99_s'] < 1 / RATE_HZ),
        'peak_rss_over_covariance': (mem.get('ratio_to_covariance'), '<= 1.3',
                                     mem.get('ratio_to_covariance', 99) <= 1.3),
    }
    if 'scan_extractor' in out:
        se = out['scan_extractor']['median_s']
        rows['scan_extractor_s_per_1080_beam_scan'] = (se, '<= 0.002', se <= 0.002)
    ck = out.get('checkpoint_delay')
    if ck is not None:
        rows['checkpoint_reply_delay_s'] = (ck['reply_delay_s'], '< 0.05',
                                            ck['reply_delay_s'] < 0.05)
    return {k: {'value': v, 'target': t, 'met': bool(m)} for k, (v, t, m) in rows.items()}


def format_table(out: dict[str, Any]) -> str:
    """Render the bench record as a plain-text table.

    :param out: the bench record
    :return: the table
    """
    mach = out['machine']
    lines = [f"machine: {mach['cpu_model']}, {mach['cores']} cores, numpy {mach['numpy']}, "
             f"host kernel {mach.get('host_kernel')}",
             f"bandwidth {out['bandwidth_gb_s']:.1f} GB/s → bound "
             f"{out['bound_features_at_14hz']} features at {RATE_HZ:g} Hz", '']
    grid = list(out['backends']['host']['iteration_s'])
    lines.append(f"{'backend':<9}" + ''.join(f'{"n=" + n:>12}' for n in grid)
                 + f"{'max@14Hz':>10}{'/bound':>8}{'/FPGA':>7}")
    for name, rec in out['backends'].items():
        cells = ''.join(f"{rec['iteration_s'][n] * 1e3:>10.2f}ms" for n in grid)
        lines.append(f'{name:<9}{cells}{rec["max_features_at_14hz"]:>10}'
                     f'{rec["achieved_over_bound_features"] or 0:>8.2f}'
                     f'{rec["over_paper_fpga_1800"]:>7.2f}')
    d = out['dense_numpy']
    lines.append(f"dense numpy EKF at n={d['landmarks']}: {d['iteration_s'] * 1e3:.1f} ms "
                 f"(host {d['host_speedup'] or 0:.0f}× faster)")
    e = out['end_to_end']
    lines.append(f"end to end ({e['landmarks']} landmarks): RTF {e['real_time_factor']:.2f}, "
                 f"update p50 {e['update_latency_p50_s'] * 1e3:.2f} ms, "
                 f"p99 {e['update_latency_p99_s'] * 1e3:.2f} ms  [{e['method'][:40]}…]")
    mem = out.get('memory', {})
    if 'peak_rss_bytes' in mem:
        lines.append(f"peak RSS at {mem['n']} landmarks: {mem['peak_rss_bytes'] / 1e9:.2f} GB "
                     f"= {mem['ratio_to_covariance']:.2f} × the float32 covariance")
    ck = out.get('checkpoint_delay')
    if ck is not None:
        lines.append(f"checkpoint at {ck['landmarks']} landmarks: reply delay "
                     f"{ck['reply_delay_s'] * 1e3:.1f} ms (start {ck['start_s'] * 1e3:.1f} ms, "
                     f"slowest iteration {ck['slowest_iteration_during_write_s'] * 1e3:.1f} ms "
                     f"vs {ck['iteration_s'] * 1e3:.1f} ms), {ck['file_bytes'] / 2**20:.0f} MiB "
                     f"written in {ck['write_s']:.1f} s")
    assoc = out.get('association', {}).get('seconds_per_frame', {})
    if assoc:
        lines.append('association per frame: ' + ', '.join(
            f'n={n} {t * 1e3:.2f} ms' for n, t in assoc.items()))
    lines.append('')
    for k, v in out['targets'].items():
        lines.append(f"{'ok  ' if v['met'] else 'MISS'} {k}: {v['value']} (target {v['target']})")
    return '\n'.join(lines)


def write_figure(out: dict[str, Any], path: Path) -> Path:
    """Plot host time of one iteration against n for both backends, beside the paper.

    The paper's points are its real-time limits (1.8k features on the FPGA, 572 on the
    Pentium M, at 1/14 s per iteration); the emulated FPGA's own time per iteration comes from
    the timing model at the paper's platform (4 PEs, j = 8, 70 MHz).

    :param out: the bench result
    :param path: PNG file to write
    :return: the path
    """
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    from ekf_fpga_slam.accelerator.config import AcceleratorConfig
    from ekf_fpga_slam.accelerator.timing import iteration_report

    rate = float(out.get('rate_hz', RATE_HZ))
    fig, ax = plt.subplots(figsize=(7.5, 5.0))
    ns_all: list[int] = []
    for name, style in (('host', 'o-'), ('emulate', 's-')):
        it = out['backends'].get(name, {}).get('iteration_s', {})
        ns = sorted(int(k) for k in it)
        ns_all += ns
        ax.loglog(ns, [it[str(n)] for n in ns], style, label=f'{name} backend (host time)')
    grid = sorted(set(ns_all)) or [500, 1000, 1800, 5000, 12000]
    cfg = AcceleratorConfig()
    ax.loglog(grid, [iteration_report(n, cfg).time_s for n in grid], 'd--',
              label='emulated FPGA, 4 PEs at 70 MHz (timing model)')
    ax.loglog([1800], [1 / rate], 'k*', ms=14, label='paper: FPGA, 1.8k at 14 Hz')
    ax.loglog([572], [1 / rate], 'kP', ms=11, label='paper: Pentium M, 572 at 14 Hz')
    ax.axhline(1 / rate, color='grey', lw=0.8, ls=':')
    ax.set_xlabel('features n')
    ax.set_ylabel('seconds per iteration (prediction + update)')
    ax.set_title(f'one EKF iteration against map size (budget 1/{rate:g} s dotted)')
    ax.grid(True, which='both', alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def cli_bench(args: argparse.Namespace) -> int:
    """``ekf-fpga-slam bench [--out DIR] [--quick] [--json]``.

    :param args: parsed arguments (out, quick, json)
    :return: exit status
    """
    path = Path(args.out)
    path.mkdir(parents=True, exist_ok=True)
    out = run(quick=bool(args.quick), replay_dir=None if args.quick else path / 'replay')
    (path / 'bench.json').write_text(json.dumps(out, indent=2, default=float) + '\n')
    write_figure(out, path / 'iteration_time.png')
    print(json.dumps(out, indent=2, default=float) if args.json else format_table(out))
    return 0
