"""The machine the benchmark ran on: CPU, cores, memory, the numpy/BLAS build, the host kernel."""
from __future__ import annotations

import os
import platform
from pathlib import Path
from typing import Any

import numpy as np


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
