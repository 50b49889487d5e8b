"""Fixtures every test module shares, the bus cleanup, and the SocketCAN skip.

Helpers (paths, trees, the scripted node) live in :mod:`support`; no test module
imports another. SocketCAN tests (``-m socketcan``) skip themselves where there is
no ``vcan0``, so any ``-m`` expression works on any machine.
"""
from __future__ import annotations

import uuid
from pathlib import Path

import pytest

import support
from runtime.config import ProblemConfig, load_problem_config

VCAN = Path("/sys/class/net/vcan0")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Skip the tests marked ``socketcan`` when this machine has no vcan0."""
    if VCAN.exists():
        return
    skip = pytest.mark.skip(reason="no vcan0 here: run through ../shared/vcan-vm (make test-socketcan)")
    for item in items:
        if "socketcan" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(autouse=True)
def _close_virtual_buses():
    """Shut down every bus a test opened with :func:`support.virtual_bus`."""
    yield
    while support.OPEN_BUSES:
        support.OPEN_BUSES.pop().shutdown()


@pytest.fixture(scope="session")
def problem() -> ProblemConfig:
    """The runtime's view of ``configs/clutch.toml`` (frozen; shared by the session)."""
    return load_problem_config(support.CLUTCH_TOML)


@pytest.fixture
def channel() -> str:
    """A virtual-bus channel name of this test alone."""
    return f"qempc-test-{uuid.uuid4().hex}"


@pytest.fixture(scope="session")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The tiny tree of :func:`support.tiny_tree`, saved once for the session."""
    return support.write_tiny_tree(tmp_path_factory.mktemp("tree") / "tiny.npz")
