"""SoftCore.copy: an independent copy between inputs, what restoring a snapshot gives."""
from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np
import pytest

from ekf_fpga_slam.accelerator.config import AcceleratorConfig
from ekf_fpga_slam.accelerator.machine import Accelerator
from ekf_fpga_slam.errors import StateError
from ekf_fpga_slam.evaluation.softcore_world import config_for, make_world
from ekf_fpga_slam.reference import ReferenceAccelerator
from ekf_fpga_slam.softcore.core import SoftCore, _is_value
from ekf_fpga_slam.softcore.local_maps import LocalMapper

WORLD: dict[str, Any] = dict(n_landmarks=40, size=(16.0, 10.0), duration=10.0, miss=0.1,
                             clutter=0.5, close_pairs=4, close_dist=0.1, seed=5)


def _value(x: Any) -> Any:
    """The state as nested tuples of values (arrays by dtype, shape and bytes)."""
    if isinstance(x, np.ndarray):
        return ('array', str(x.dtype), x.shape, x.tobytes())
    if isinstance(x, np.generic):
        return ('scalar', str(x.dtype), x.tobytes())
    if isinstance(x, dict):
        return ('dict', tuple((k, _value(v)) for k, v in x.items()))
    if isinstance(x, list | tuple | deque):
        return (type(x).__name__, tuple(_value(v) for v in x))
    if isinstance(x, set | frozenset):
        return (type(x).__name__, tuple(sorted(x)))
    if hasattr(x, '__dict__') and not callable(x):
        return (type(x).__name__, tuple((k, _value(v)) for k, v in sorted(vars(x).items())
                                        if k not in ('_log_seqs', '_log_blobs')))
    return (type(x).__name__, repr(x))


def _mutables(x: Any, out: dict[int, str], path: str = 'core') -> dict[int, str]:
    """Every array, mutable container and non-value object reachable from ``x``, by id."""
    if isinstance(x, int | float | str | bytes | bool | type(None)) or _is_value(type(x)) \
            or id(x) in out:
        return out
    if not isinstance(x, tuple | frozenset):      # immutable: shared when its members are
        out[id(x)] = path
    if isinstance(x, dict):
        for k, v in x.items():
            _mutables(v, out, f'{path}[{k!r}]')
    elif isinstance(x, list | tuple | deque | set | frozenset):
        for i, v in enumerate(x):
            _mutables(v, out, f'{path}[{i}]')
    elif hasattr(x, '__dict__') and not isinstance(x, np.ndarray):
        for k, v in vars(x).items():
            _mutables(v, out, f'{path}.{k}')
    return out


@pytest.mark.parametrize('local', [False, True])
def test_a_copy_is_the_restored_snapshot_and_shares_nothing_mutable(local: bool) -> None:
    world = make_world(**WORLD)
    over = {'local_maps': LocalMapper(landmarks=12, distance=0.0)} if local else {}
    cfg = config_for(WORLD, **over)
    core = SoftCore(cfg, epoch=1)
    ref = Accelerator(AcceleratorConfig(capacity=160, backend='emulate',
                                        mapping='local' if local else 'global'),
                      cfg.mu_v0, cfg.Sigma_vv0, accel_epoch=1)
    copies: list[tuple[SoftCore, Any]] = []
    for n, ev in enumerate(world.events):
        if ev[0] == 'odom':
            core.on_odom(ev[1], ev[2], ev[3])
        else:
            core.on_frame(ev[1], ev[2], ev[3])
        core.run_with(ref.handle)
        core.take_estimates()
        if n % 23 == 0:
            copy = core.copy()
            restored = SoftCore.from_snapshot(core.snapshot(), cfg)
            assert _value(copy) == _value(restored)
            shared = set(_mutables(copy, {})) & set(_mutables(core, {}))
            assert not shared, [_mutables(core, {})[i] for i in shared]
            copies.append((copy, _value(copy)))
    assert core.totals.frames > 20 and core.totals.new_landmarks > 10
    if local:
        assert core.local is not None and core.local.joins > 2
    for copy, before in copies:        # the original went on: the copies did not change
        assert _value(copy) == before


def test_a_copy_runs_as_the_original() -> None:
    """Two soft-cores on two accelerators in step; halfway one is replaced by its copy."""
    world = make_world(**WORLD)
    cfg = config_for(WORLD)
    runs = [(SoftCore(cfg, epoch=1), ReferenceAccelerator(cfg.mu_v0, cfg.Sigma_vv0))
            for _ in range(2)]
    seen: list[list[Any]] = [[], []]
    half = len(world.events) // 2
    for n, ev in enumerate(world.events):
        if n == half:
            runs[1] = (runs[1][0].copy(), runs[1][1])
        for (core, acc), log in zip(runs, seen, strict=True):
            if ev[0] == 'odom':
                core.on_odom(ev[1], ev[2], ev[3])
            else:
                core.on_frame(ev[1], ev[2], ev[3])
            while (req := core.next_request()) is not None:
                log.append(_value(req))
                core.on_reply(acc.handle(req))
            log.extend(_value(e) for e in core.take_estimates())
    assert len(seen[0]) > 500
    assert seen[0] == seen[1]


def test_a_copy_is_refused_with_an_input_in_progress() -> None:
    core = SoftCore(config_for(WORLD), epoch=1)
    assert not core.between_inputs            # the reset is in flight
    with pytest.raises(StateError, match='copy must be taken between inputs'):
        core.copy()
