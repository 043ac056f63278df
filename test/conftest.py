"""Shared fixtures: isolated DDS domains and the optional real datasets."""
from __future__ import annotations

import itertools
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parent.parent
DATASETS = REPO.parent / 'shared' / 'datasets'
MRCLAM6 = DATASETS / 'MRCLAM_Dataset6'

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp')
os.environ.setdefault('MPLBACKEND', 'Agg')

_domains = itertools.count()


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption('--run-slow', action='store_true', help='run soak and long fuzz tests')


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if config.getoption('--run-slow'):
        return
    skip = pytest.mark.skip(reason='slow: run with --run-slow')
    for item in items:
        if 'slow' in item.keywords:
            item.add_marker(skip)


def new_domain_id() -> int:
    """A ROS_DOMAIN_ID of this test's own (1..100), distinct across tests and parallel runs."""
    return 1 + (os.getpid() * 7 + next(_domains)) % 100


@pytest.fixture
def ros_domain(monkeypatch: pytest.MonkeyPatch, tmp_path_factory: pytest.TempPathFactory
               ) -> Iterator[int]:
    """Put this test on a loopback-only DDS domain of its own, with a ROS_HOME of its own
    (the accelerator's default checkpoints go there, never into ~/.ros)."""
    domain = new_domain_id()
    monkeypatch.setenv('ROS_DOMAIN_ID', str(domain))
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    monkeypatch.setenv('ROS_HOME', str(tmp_path_factory.mktemp('ros_home')))
    yield domain


@pytest.fixture
def mrclam6() -> Path:
    """The MRCLAM Dataset 6 directory; skips when ../shared/datasets is absent."""
    if not (MRCLAM6 / 'Barcodes.dat').is_file():
        pytest.skip(f'needs {MRCLAM6} (not on this machine)')
    return MRCLAM6


def _package_files() -> list[str]:
    """The package's files as a fresh clone would have them (tracked + new, not ignored)."""
    import subprocess

    out = subprocess.run(['git', 'ls-files', '-co', '--exclude-standard'], cwd=REPO,
                         check=True, capture_output=True, text=True).stdout
    return [f for f in out.splitlines() if (REPO / f).is_file()]


@pytest.fixture(scope='session')
def colcon_install(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """`colcon build` of this package in a temporary workspace; returns its install/ dir."""
    import shutil
    import subprocess
    import sys

    ws = tmp_path_factory.mktemp('colcon_ws')
    src = ws / 'src' / 'ekf_fpga_slam'
    for rel in _package_files():
        if rel.startswith('test/'):
            continue
        dst = src / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(REPO / rel, dst)
    colcon = Path(sys.executable).parent / 'colcon'
    env = dict(os.environ, PATH=f'{colcon.parent}:{os.environ.get("PATH", "")}')
    proc = subprocess.run([str(colcon), 'build', '--base-paths', 'src'], cwd=ws, env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f'colcon build failed:\n{proc.stdout}\n{proc.stderr}'
    return ws / 'install'


def per_update(acc: Any) -> Any:
    """Give an emulate Accelerator one covariance pass per update (the paper's schedule).

    :param acc: an :class:`~ekf_fpga_slam.accelerator.machine.Accelerator`, before any
        update was applied
    :return: the same accelerator, its backend built with ``fuse=1`` (other backends: as is)
    """
    from ekf_fpga_slam.accelerator.emulate import EmulateBackend

    if acc.backend.name != 'emulate':
        return acc
    assert acc.backend.pending_updates == 0
    acc.backend = EmulateBackend(acc.store.config, fuse=1)
    return acc
