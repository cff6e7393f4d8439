"""Fixtures shared by the MAVLink flight tests of sim_vehicle."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from missions import Mission, load_mission
from sim_vehicle.mavlink import MavlinkServer


@pytest.fixture()
def mission() -> Mission:
    """The small bundled mission the flight tests fly (a module may define its own)."""
    return load_mission("quick")


@pytest.fixture()
def running() -> Iterator[list[MavlinkServer]]:
    """Servers a test starts; every one is stopped afterwards, pass or fail."""
    servers: list[MavlinkServer] = []
    yield servers
    for server in servers:
        server.stop()
