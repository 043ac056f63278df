"""Playback pacing: which bag message may be published now.

Two policies, both pure:

* lossless (the default): every input is processed exactly once and in order. The
  soft-core acknowledges inputs with a running count (``softcore/processed``); at most a
  window of inputs is unacknowledged at any time. DDS orders messages per topic only, so
  the soft-core merges its input topics by stamp; the window must span several messages of
  every topic, or that merge waits for its timeout.
* real time at a rate R: message k is due at ``t0 + (stamp_k − stamp_0) / R`` on the wall
  clock, as ``ros2 bag play --rate R`` does.
"""
from __future__ import annotations

from dataclasses import dataclass

from ekf_fpga_slam.errors import ConfigError


@dataclass
class LosslessGate:
    """Flow control for lossless playback.

    :ivar window: how many inputs may be unacknowledged at once (≥ 1)
    """

    window: int = 64
    sent: int = 0

    def __post_init__(self) -> None:
        """Validate the window."""
        if self.window < 1:
            raise ConfigError(f'window must be >= 1, not {self.window!r}')

    def may_send(self, topic: str, processed: int) -> bool:
        """Whether the next message, on ``topic``, may be published now.

        :param topic: the next message's topic
        :param processed: inputs the soft-core has acknowledged so far
        :return: True to publish it now
        """
        return self.sent - processed < self.window

    def mark_sent(self, topic: str) -> None:
        """Record that a message on ``topic`` was published.

        :param topic: its topic
        """
        del topic  # one window across topics
        self.sent += 1


@dataclass(frozen=True)
class RealTimeClock:
    """Map bag time to wall time at a playback rate.

    :ivar rate: playback rate, > 0 (1 = real time)
    :ivar bag_start_ns: stamp of the first message
    :ivar wall_start_s: wall (monotonic) time the playback started
    """

    rate: float
    bag_start_ns: int
    wall_start_s: float

    def __post_init__(self) -> None:
        """Validate the rate."""
        if not self.rate > 0.0:
            raise ConfigError(f'rate must be > 0, not {self.rate!r}')

    def due_s(self, stamp_ns: int) -> float:
        """Wall time at which a message stamped ``stamp_ns`` is due.

        :param stamp_ns: bag timestamp [ns]
        :return: monotonic wall time [s]
        """
        return self.wall_start_s + (stamp_ns - self.bag_start_ns) * 1e-9 / self.rate
