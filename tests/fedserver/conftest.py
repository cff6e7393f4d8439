"""Shared pieces for the live-service tests: small models, tokens, real server processes."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml
from fedhelpers import ServerFactory, small_model

from fedserver.codec import save_file
from fedserver.local import LocalServer


@pytest.fixture()
def init_model(tmp_path: Path) -> Path:
    path = tmp_path / "init.safetensors"
    save_file(path, small_model(), metadata={"format": "test"})
    return path


@pytest.fixture()
def tokens_file(tmp_path: Path) -> Path:
    path = tmp_path / "tokens.yaml"
    path.write_text(yaml.safe_dump({f"uav{i}": f"secret-token-of-uav-{i}" for i in (1, 2, 3)}))
    return path


@pytest.fixture()
def serve(tmp_path: Path, init_model: Path) -> Iterator[ServerFactory]:
    """Start real ``fedserver serve`` processes; all are stopped at the end of the test."""
    started: list[LocalServer] = []

    def start(state: str = "state", **kw: Any) -> LocalServer:
        kw.setdefault("mission", "quick")
        kw.setdefault("init_model", init_model)
        server = LocalServer(tmp_path / state, **kw).start()
        started.append(server)
        return server

    yield start
    for server in started:
        server.stop()
