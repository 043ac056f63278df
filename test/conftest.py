"""Shared fixtures: isolated DDS domains and the optional real datasets."""
from __future__ import annotations

import itertools
import os
from collections.abc import Iterator
from pathlib import Path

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
def ros_domain(monkeypatch: pytest.MonkeyPatch) -> Iterator[int]:
    """Put this test on a loopback-only DDS domain of its own."""
    domain = new_domain_id()
    monkeypatch.setenv('ROS_DOMAIN_ID', str(domain))
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    yield domain


@pytest.fixture
def mrclam6() -> Path:
    """The MRCLAM Dataset 6 directory; skips when ../shared/datasets is absent."""
    if not (MRCLAM6 / 'Barcodes.dat').is_file():
        pytest.skip(f'needs {MRCLAM6} (not on this machine)')
    return MRCLAM6
