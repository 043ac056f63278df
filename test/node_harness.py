"""Test helper: both nodes in-process, their real callbacks wired without DDS delivery.

``NodePair`` builds ``AcceleratorNode`` and ``SoftcoreNode`` in a context of their own (the
caller puts the test on a ``ros_domain``) and swaps their publishers for in-memory ones: a
request the soft-core publishes is queued and handed to the accelerator's ``_on_request``
by :meth:`NodePair.drain`, its reply to the soft-core's ``_on_reply``. Inputs go straight
into ``_on_odom`` / ``_on_landmarks``. No executor spins, so nothing is timing dependent
except the input merge timeout (:meth:`NodePair.settle` waits it out).

``freeze`` turns an object graph (the SoftCore, its tables, numpy arrays) into a comparable
value, so tests can assert "the state is exactly as before" bit for bit.
"""
from __future__ import annotations

import dataclasses
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np
import rclpy
from rclpy.context import Context
from rclpy.parameter import Parameter
from rclpy.serialization import deserialize_message

from ekf_fpga_slam.accelerator.machine import Accelerator
from ekf_fpga_slam.nodes.accelerator_node import AcceleratorNode
from ekf_fpga_slam.nodes.softcore_node import SoftcoreNode
from ekf_fpga_slam.parameters import (
    SPEC_BY_NAME,
    P,
    Values,
    accelerator_config,
    initial_pose,
    softcore_config,
)
from ekf_fpga_slam.softcore.core import SoftCore
from msg_adapters.offload import request_to_msg


class FakePub:
    """A publisher stand-in: keeps messages (all, or only the last) or forwards them.

    Serialised messages (what the nodes publish as CDR bytes) are kept deserialised as
    ``msg_type``, the type of the publisher it stands in for.
    """

    def __init__(self, keep_all: bool = False, sink: deque | None = None,
                 msg_type: Any = None) -> None:
        self.keep_all = keep_all
        self.sink = sink
        self.msg_type = msg_type
        self.msgs: list[Any] = []
        self.count = 0

    def publish(self, msg: Any) -> None:
        self.count += 1
        if isinstance(msg, bytes):
            assert self.msg_type is not None, 'bytes published on a publisher of no type'
            msg = deserialize_message(msg, self.msg_type)
        if self.sink is not None:
            self.sink.append(msg)
        elif self.keep_all:
            self.msgs.append(msg)
        else:
            self.msgs[:] = [msg]

    def get_subscription_count(self) -> int:
        return 1


class NodePair:
    def __init__(self, overrides: dict[str, object]) -> None:
        self.context = Context()
        rclpy.init(context=self.context)
        params = [Parameter(k, value=v) for k, v in overrides.items()]
        self.acc = AcceleratorNode(context=self.context, parameter_overrides=params)
        self.sc = SoftcoreNode(context=self.context, parameter_overrides=params)
        assert self.acc.is_active and self.sc.is_active
        self.requests: deque = deque()
        self.replies: deque = deque()
        self._real = (self.sc._pubs, self.acc._pubs)
        self.sc._pubs = {k: FakePub(keep_all=k in ('pose', 'map_to_odom'),
                                    msg_type=p.msg_type) for k, p in self.sc._pubs.items()}
        self.sc._pubs['request'] = FakePub(sink=self.requests,
                                           msg_type=self._real[0]['request'].msg_type)
        self.acc._pubs = {k: FakePub(msg_type=p.msg_type) for k, p in self.acc._pubs.items()}
        self.acc._pubs['reply'] = FakePub(sink=self.replies,
                                          msg_type=self._real[1]['reply'].msg_type)
        self.sc._link_ready = lambda: True  # type: ignore[method-assign]
        # The start-up Reset may already have gone out on the real publisher (the accelerator
        # in this context matched it): hand it over again, as a resend would.
        out = self.core.outstanding
        if out is not None:
            self.requests.append(request_to_msg(out))
        else:
            self.sc._pump()
        self.drain()

    @property
    def core(self) -> Any:
        assert self.sc.core is not None
        return self.sc.core

    @property
    def accelerator(self) -> Any:
        assert self.acc.server is not None
        return self.acc.server.accelerator

    def drain(self, hold_request: bool = False) -> None:
        """Deliver queued requests and replies until none is left."""
        while self.requests or self.replies:
            if self.requests and not hold_request:
                self.acc._on_request(self.requests.popleft())
            elif self.replies:
                self.sc._on_reply(self.replies.popleft())
            else:
                return

    def settle(self) -> None:
        """Release whatever the input merge still holds (its timeout) and drain."""
        self.drain()
        assert self.sc.config is not None
        time.sleep(self.sc.config[P.input_merge_timeout_s] * 1.5)
        self.sc._feed()
        self.drain()

    def accel_state(self) -> tuple:
        a = self.accelerator
        return (freeze(a.mean()), freeze(a.covariance()), a.n_features, a.last_applied)

    def close(self) -> None:
        self.sc._pubs, self.acc._pubs = self._real
        for node in (self.sc, self.acc):
            node.destroy_node()
        rclpy.try_shutdown(context=self.context)


def freeze(obj: Any, depth: int = 0) -> Any:
    """A hashable-ish, ==-comparable value of an object graph (arrays compared bitwise)."""
    if depth > 8:
        return ('deep', type(obj).__name__)
    if isinstance(obj, np.ndarray):
        return ('nd', obj.dtype.str, obj.shape, obj.tobytes())
    if isinstance(obj, bool | int | float | str | bytes | type(None) | np.generic):
        return obj if not isinstance(obj, float) or obj == obj else ('nan',)
    if isinstance(obj, dict):
        return tuple((k, freeze(v, depth + 1)) for k, v in obj.items())
    if isinstance(obj, list | tuple | deque):
        if len(obj) > 64:  # a long log of immutable records: identities, and the tail's values
            return (type(obj).__name__, len(obj), tuple(map(id, obj)),
                    tuple(freeze(v, depth + 1) for v in list(obj)[-4:]))
        return (type(obj).__name__, tuple(freeze(v, depth + 1) for v in obj))
    if isinstance(obj, set | frozenset):
        return ('set', tuple(sorted(freeze(v, depth + 1) for v in obj)))
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return (type(obj).__name__, tuple((f.name, freeze(getattr(obj, f.name), depth + 1))
                                          for f in dataclasses.fields(obj)))
    if callable(obj) and not hasattr(obj, '__dict__'):
        return ('callable', id(obj))
    if hasattr(obj, 'gi_frame'):  # a generator (a task): identity only
        return ('gen', id(obj))
    if hasattr(obj, '__dict__'):
        return (type(obj).__name__, tuple((k, freeze(v, depth + 1))
                                          for k, v in sorted(vars(obj).items())))
    if hasattr(obj, '__slots__'):
        return (type(obj).__name__, tuple((k, freeze(getattr(obj, k, None), depth + 1))
                                          for k in obj.__slots__))
    return ('obj', type(obj).__name__, repr(obj))


def core_state(core: Any) -> Any:
    """The SoftCore's full state, without its diagnostics (counters, last reply's kind)."""
    skip = {'totals', 'last_stats', 'last_reply_kind'}
    return tuple((k, freeze(v)) for k, v in sorted(vars(core).items()) if k not in skip)


def pure_run(log: list[tuple], overrides: dict[str, object]) -> tuple[SoftCore, Accelerator]:
    """Feed a spied input log to a pure SoftCore + Accelerator with the nodes' parameters.

    The requests go through an OffloadServer, as in the accelerator node: it ends each input
    (the host backend's one covariance pass per input), so the rounding is the node's.
    """
    from ekf_fpga_slam.accelerator.server import OffloadServer

    cfg = Values({k: v for k, v in overrides.items() if k in SPEC_BY_NAME})
    core = SoftCore(softcore_config(cfg), epoch=1)
    acfg = accelerator_config(cfg)
    accel = Accelerator(acfg, *initial_pose(cfg))
    server = OffloadServer(accel, acfg.rate_hz)
    for kind, *args in log:
        if kind == 'odom':
            core.on_odom(*args)
        elif kind == 'frame':
            core.on_frame(*args)
        else:
            core.restart()
        core.run_with(server.handle)
    return core, accel


def spy_core(core: Any) -> list[tuple]:
    """Record every input the core accepted (and each restart), in order."""
    log: list[tuple] = []

    def wrap(name: str, kind: str) -> Callable[..., Any]:
        orig = getattr(core, name)

        def call(*args: Any) -> Any:
            out = orig(*args)
            log.append((kind, *args))
            return out
        return call
    core.on_odom = wrap('on_odom', 'odom')
    core.on_frame = wrap('on_frame', 'frame')
    core.restart = wrap('restart', 'restart')
    return log
