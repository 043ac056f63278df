"""Start node processes and restart one that dies, as launch's ``respawn`` does."""
from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

_PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:
    """In the child: ask Linux to send SIGTERM when the supervisor dies (no orphans)."""
    try:
        ctypes.CDLL('libc.so.6', use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    except OSError:
        pass


@dataclass
class Child:
    """One supervised process.

    :ivar name: short name (also the log file's stem)
    :ivar argv: command line
    :ivar respawn: restart it when it exits while the supervisor runs
    :ivar restarts: restarts so far
    :ivar restart_times: monotonic times of the restarts within the crash-loop window
    """

    name: str
    argv: list[str]
    respawn: bool = True
    restarts: int = 0
    restart_times: deque[float] = field(default_factory=deque)
    proc: subprocess.Popen[bytes] | None = None
    log: IO[bytes] | None = None
    exit_codes: list[int] = field(default_factory=list)


class ProcessSupervisor:
    """Run node processes, log their output, respawn the ones that die.

    :param log_dir: directory for ``<name>.log`` files
    :param env: environment for the children
    :param max_restarts: restarts allowed per child within ``restart_window_s``: one more
        death inside that window is a crash loop, and the supervisor gives up
    :param respawn_delay_s: pause before a restart (launch's ``respawn_delay``)
    :param restart_window_s: the crash-loop window [s]; a child that dies less often is
        restarted however long the run goes on
    """

    def __init__(self, log_dir: Path, env: dict[str, str], max_restarts: int = 5,
                 respawn_delay_s: float = 0.5, restart_window_s: float = 60.0) -> None:
        """Prepare; nothing runs until :meth:`start`."""
        self.log_dir = log_dir
        self.env = env
        self.max_restarts = max_restarts
        self.restart_window_s = restart_window_s
        self.respawn_delay_s = respawn_delay_s
        self.children: dict[str, Child] = {}

    def add(self, name: str, argv: Sequence[str], respawn: bool = True) -> None:
        """Register a child.

        :param name: short name
        :param argv: command line
        :param respawn: restart it when it dies
        """
        self.children[name] = Child(name, list(argv), respawn)

    def _spawn(self, child: Child) -> None:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        if child.log is None:
            child.log = (self.log_dir / f'{child.name}.log').open('ab')
        child.proc = subprocess.Popen(child.argv, env=self.env, stdout=child.log,
                                      stderr=subprocess.STDOUT, start_new_session=True,
                                      preexec_fn=_die_with_parent)

    def start(self) -> None:
        """Start every registered child."""
        for child in self.children.values():
            self._spawn(child)

    def pid(self, name: str) -> int:
        """Return the current pid of a child.

        :param name: child name
        :return: its pid (0 when not running)
        """
        proc = self.children[name].proc
        return proc.pid if proc is not None else 0

    def poll(self) -> list[str]:
        """Respawn children that died.

        :return: the names of the children restarted by this call
        :raises RuntimeError: if a child may not respawn, or died again after
            ``max_restarts`` restarts within ``restart_window_s`` (a crash loop)
        """
        restarted = []
        for child in self.children.values():
            proc = child.proc
            if proc is None or proc.poll() is None:
                continue
            child.exit_codes.append(int(proc.returncode))
            now = time.monotonic()
            recent = child.restart_times
            while recent and now - recent[0] > self.restart_window_s:
                recent.popleft()
            if not child.respawn or len(recent) >= self.max_restarts:
                tail = self.log_tail(child.name)
                why = ('it does not respawn' if not child.respawn else
                       f'{len(recent)} restarts within {self.restart_window_s:g} s, at most '
                       f'{self.max_restarts} allowed: a crash loop')
                raise RuntimeError(f'{child.name} exited with status {proc.returncode} '
                                   f'({why}; {child.restarts} restarts in all); '
                                   f'last log lines:\n{tail}')
            time.sleep(self.respawn_delay_s)
            child.restarts += 1
            recent.append(time.monotonic())
            self._spawn(child)
            restarted.append(child.name)
        return restarted

    def log_tail(self, name: str, lines: int = 20) -> str:
        """Return the last lines of a child's log.

        :param name: child name
        :param lines: how many lines
        :return: the text
        """
        path = self.log_dir / f'{name}.log'
        if not path.exists():
            return ''
        return '\n'.join(path.read_text(errors='replace').splitlines()[-lines:])

    def stop(self, timeout_s: float = 10.0) -> None:
        """Stop every child: SIGINT (a clean ROS shutdown), then SIGTERM, then SIGKILL.

        :param timeout_s: how long to wait after each signal
        """
        running = [c for c in self.children.values() if c.proc and c.proc.poll() is None]
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
            for child in running:
                assert child.proc is not None
                try:
                    os.killpg(child.proc.pid, sig)
                except ProcessLookupError:
                    pass
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline and any(c.proc and c.proc.poll() is None
                                                      for c in running):
                time.sleep(0.05)
            running = [c for c in running if c.proc and c.proc.poll() is None]
            if not running:
                break
        for child in self.children.values():
            if child.log is not None:
                child.log.close()
                child.log = None
