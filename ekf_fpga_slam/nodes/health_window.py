"""Diagnostic levels from a recent window of cumulative counters (no rclpy).

A node's health counters (refused inputs, protocol errors, repairs, …) only grow. Its
``/diagnostics`` level must say whether something is wrong *now*, so it is decided from how
much each counter grew within the last ``diagnostics_window_s`` seconds: after one bad input,
or one normal recovery, the level goes back to OK once the window holds no new event.
"""
from __future__ import annotations

from collections import deque
from collections.abc import Mapping

from ekf_fpga_slam.errors import ConfigError


class RecentCounts:
    """How much monotone counters grew over the last ``window_s`` seconds.

    :param window_s: the window [s], > 0
    :raises ConfigError: if the window is not > 0
    """

    def __init__(self, window_s: float) -> None:
        """Start with no snapshot (everything counted so far is recent)."""
        if not window_s > 0.0:
            raise ConfigError(f'window_s must be > 0, not {window_s!r}')
        self.window_s = float(window_s)
        self._snaps: deque[tuple[float, dict[str, int]]] = deque()

    def update(self, now_s: float, counters: Mapping[str, int]) -> dict[str, int]:
        """Record the counters' values now and return their growth within the window.

        :param now_s: a monotonic time [s], not before the previous call's
        :param counters: name → cumulative value
        :return: name → growth since the newest snapshot at least ``window_s`` old (since
            zero while the first snapshot is younger than the window)
        """
        self._snaps.append((now_s, {k: int(v) for k, v in counters.items()}))
        edge = now_s - self.window_s
        while len(self._snaps) >= 2 and self._snaps[1][0] <= edge:
            self._snaps.popleft()
        t0, base = self._snaps[0]
        if t0 > edge:
            base = {}
        return {k: int(v) - base.get(k, 0) for k, v in counters.items()}
