"""``memory``: peak RSS of a fresh accelerator process holding n landmarks."""
from __future__ import annotations

import json
import subprocess
import sys
from typing import Any

from ekf_fpga_slam.bench.common import state_dim

_RSS_CHILD = r'''
import json, resource, sys
from ekf_fpga_slam.bench.iteration import IterationBench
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
    cov = float(state_dim(n) ** 2 * 4)
    out.update(backend=backend, covariance_bytes=cov,
               ratio_to_covariance=out['peak_rss_bytes'] / cov, target_ratio=1.3)
    return out
