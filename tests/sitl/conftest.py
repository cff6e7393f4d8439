"""Fixtures for the tests that fly the real ArduCopter SITL."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from sitlhelpers import ArduSitl, skip_reason


@pytest.fixture()
def sitls(tmp_path: Path) -> Iterator[Callable[..., ArduSitl]]:
    """``sitls(instance=0, sysid=1, speedup=5, ...)`` starts a real SITL (listening, not yet
    connected: the first client is the test's); every one is stopped afterwards."""
    why_not = skip_reason()
    if why_not is not None:
        pytest.skip(why_not)
    started: list[ArduSitl] = []

    def start(**kwargs: Any) -> ArduSitl:
        instance = kwargs.setdefault("instance", len(started))
        sitl = ArduSitl(tmp_path / f"sitl{instance}", **kwargs)
        started.append(sitl)
        return sitl.start()

    yield start
    for sitl in started:
        sitl.stop()
