"""The soft-core node's requests depend on its inputs alone, not on when they arrive.

A resumed soft-core is fed the inputs after its snapshot again, in a burst, and the
accelerator answers the requests it has already applied from its saved replies only when
they are the same requests. So a pause of wall time in the inputs (a player waiting on a
restart, a loaded machine) must not change what the soft-core sends.
"""
from __future__ import annotations

import time

import pytest
from node_harness import NodePair
from node_inputs import PARAMS, make_inputs

from msg_adapters import clouds
from msg_adapters.geometry import odometry_msg

pytestmark = pytest.mark.ros

#: odometry composed over up to 0.5 s, so motion is pending when the inputs pause
OVERRIDES = {**PARAMS, 'input_merge_timeout_s': 0.001, 'max_predict_period': 0.5}


def _requests(pause_after: int | None) -> list[tuple[float, ...]]:
    """Feed the inputs through both nodes, pausing (wall time) after one of them."""
    pair = NodePair(OVERRIDES)
    sent: list[tuple[float, ...]] = []
    accept = pair.acc._on_request

    def log(msg: object) -> None:
        data = tuple(msg.data)  # type: ignore[attr-defined]
        sent.append(data[:2] + data[3:])  # all but the epoch (each pair starts its own)
        accept(msg)

    pair.acc._on_request = log  # type: ignore[method-assign]
    try:
        for k, ev in enumerate(make_inputs(30).events):
            if ev[0] == 'odom':
                pair.sc._on_odom(odometry_msg(ev[1], ev[2], ev[3]))
            else:
                pair.sc._on_landmarks(clouds.detections_to_cloud(ev[1], 'base_link', ev[2],
                                                                 ev[3]))
            pair.settle()
            if k == pause_after:
                assert pair.core.motion_pending
                time.sleep(0.6)           # longer than max_predict_period
                for _ in range(3):
                    pair.sc._on_tick()
                    pair.drain()
        pair.settle()
        return sent
    finally:
        pair.close()


def test_a_pause_in_the_inputs_does_not_change_the_requests(ros_domain: int) -> None:
    burst = _requests(None)
    events = make_inputs(30).events
    # an odometry message right after a frame: its motion waits for the next frame
    k = next(i for i in range(1, len(events)) if events[i][0] == 'odom'
             and events[i - 1][0] == 'frame')
    assert _requests(k) == burst and len(burst) > 10
