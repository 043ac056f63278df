"""``end_to_end``: a synthetic world through the soft-core and the accelerator.

In one process (``SoftCore.run_with(Accelerator.handle)``) and through both node processes
(``ekf-fpga-slam replay``); ``method`` in the record says how it was run.
"""
from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from ekf_fpga_slam.accelerator.config import AcceleratorConfig
from ekf_fpga_slam.accelerator.machine import Accelerator
from ekf_fpga_slam.protocol import Request, Update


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
    import shutil

    exe = [sys.executable, '-m', 'ekf_fpga_slam.cli']
    bag, rec = workdir / 'input', workdir / 'record'
    shutil.rmtree(bag, ignore_errors=True)
    workdir.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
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
    except (OSError, subprocess.SubprocessError) as exc:
        out['error'] = f'replay did not run: {exc}'
        return out
    return _replay(bag, rec, backend, timeout_s, out)


def _replay(bag: Path, rec: Path, backend: str, timeout_s: float,
            out: dict[str, Any]) -> dict[str, Any]:
    """Run ``ekf-fpga-slam replay`` on a bag and add its wall time and real-time factor.

    :param bag: the input bag
    :param rec: the recording (replaced)
    :param backend: accelerator backend
    :param timeout_s: give up after this long
    :param out: the record to fill (``error`` set when the replay did not run)
    :return: ``out``
    """
    import re
    import shutil

    for p in (rec, rec.with_name(rec.name + '.logs')):
        shutil.rmtree(p, ignore_errors=True)
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    domain = str(150 + os.getpid() % 80)
    t0 = time.perf_counter()
    load0 = os.getloadavg()[0]
    try:
        res = subprocess.run([sys.executable, '-m', 'ekf_fpga_slam.cli', 'replay', str(bag),
                              '--record', str(rec), '--backend', backend, '--quiet',
                              '--domain-id', domain, '--timeout', str(timeout_s)],
                             capture_output=True, text=True, timeout=timeout_s + 60,
                             env=env, check=False)
    except (OSError, subprocess.SubprocessError) as exc:
        out['error'] = f'replay did not run: {exc}'
        return out
    out['process_wall_s'] = time.perf_counter() - t0
    out['load_average'] = [load0, os.getloadavg()[0]]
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


#: the real run the bench replays when the datasets are there (``make bench`` runs from the
#: repository, next to ``../shared``)
MRCLAM_DIR = Path('../shared/datasets/MRCLAM_Dataset6')


def end_to_end_mrclam(dataset: Path, workdir: Path, robot: int = 1, duration_s: float = 900.0,
                      backend: str = 'emulate', timeout_s: float = 1800.0) -> dict[str, Any]:
    """Replay a MRCLAM run through both node processes (``convert mrclam``, then ``replay``).

    Known ids, lossless, the converter's params file (float32), ``backend`` accelerator.

    :param dataset: the MRCLAM dataset directory
    :param workdir: where the bag and the recording go (replaced)
    :param robot: robot number (1..5)
    :param duration_s: the first seconds of the run
    :param backend: accelerator backend
    :param timeout_s: give up after this long
    :return: the record (``error`` set when the replay did not run)
    """
    import shutil

    bag, rec = workdir / 'input', workdir / 'record'
    shutil.rmtree(bag, ignore_errors=True)
    workdir.mkdir(parents=True, exist_ok=True)
    out: dict[str, Any] = {'method': f'ekf-fpga-slam convert mrclam {dataset.name} --robot '
                                     f'{robot} --duration {duration_s:g}, then replay (two '
                                     f'node processes, DDS, lossless as fast as possible, '
                                     f'known ids)',
                           'robot': robot, 'duration_s': duration_s, 'backend': backend}
    try:
        res = subprocess.run([sys.executable, '-m', 'ekf_fpga_slam.cli', 'convert', 'mrclam',
                              str(dataset), '--robot', str(robot), '--out', str(bag),
                              '--duration', str(duration_s)], capture_output=True, text=True,
                             timeout=timeout_s, check=False)
    except (OSError, subprocess.SubprocessError) as exc:
        out['error'] = f'convert did not run: {exc}'
        return out
    if res.returncode != 0:
        out['error'] = f'convert failed: {res.stderr.strip()[-1000:]}'
        return out
    return _replay(bag, rec, backend, timeout_s, out)
