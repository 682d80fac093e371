"""Fixtures every test file may use; plain helpers (wait_until, free_port, ...) are in tests/fixtures/."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from fixtures.net import free_port as _free_port
from fixtures.net import loopback_config, unique_prefix
from fixtures.netns import two_hosts  # noqa: F401 - a fixture for every multi-host test

from common.bus import BusConfig, MemoryBus, MemoryNetwork


@pytest.fixture
def free_port() -> int:
    return _free_port()


@pytest.fixture
def endpoint(free_port: int) -> str:
    """tcp/127.0.0.1:<a free port>"""
    return f"tcp/127.0.0.1:{free_port}"


@pytest.fixture
def zenoh_config(endpoint: str) -> BusConfig:
    """A bus config listening on `endpoint` (loopback), scouting off, a key prefix of its own; peers join
    with ``loopback_config(connect=[endpoint], prefix=zenoh_config.prefix)``."""
    return loopback_config(listen=[endpoint], prefix=unique_prefix())


@pytest.fixture
def memory_network() -> MemoryNetwork:
    return MemoryNetwork()


@pytest.fixture
def memory_bus(memory_network: MemoryNetwork) -> Iterator[MemoryBus]:
    """An in-memory bus on `memory_network` (more buses join with ``MemoryBus(network=memory_network)``)."""
    bus = MemoryBus(network=memory_network)
    yield bus
    bus.close()


@pytest.fixture
def tmp_store(tmp_path: Path) -> Path:
    """A folder for a labeler store (created on first use by the store)."""
    return tmp_path / "store"
