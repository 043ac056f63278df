"""Test helper: find a replay's node processes and see how far its accelerator has got."""
from __future__ import annotations

from pathlib import Path

from ekf_fpga_slam.accelerator.checkpoint import list_checkpoints, read_header


def children(pid: int) -> list[int]:
    """Return the pids of a process's children."""
    out: list[int] = []
    for task in Path(f'/proc/{pid}/task').iterdir():
        try:
            out += [int(x) for x in (task / 'children').read_text().split()]
        except OSError:
            pass
    return out


def node_pid(replay_pid: int, node: str) -> int | None:
    """Return the pid of a replay's node process (``accelerator_node``, ``softcore_node``)."""
    for child in children(replay_pid):
        try:
            cmd = Path(f'/proc/{child}/cmdline').read_bytes()
        except OSError:
            continue
        if f'ekf_fpga_slam.nodes.{node}'.encode() in cmd:
            return child
    return None


def newest_applied(ck: Path) -> int:
    """Return the seq the newest readable checkpoint in ``ck`` covers (0: none)."""
    for p in list_checkpoints(ck) if ck.is_dir() else []:
        try:
            return read_header(p)[0].last_applied
        except Exception:  # being replaced or deleted under us: look again
            continue
    return 0
