"""The app in process (no sockets): its caches stay bounded, and its refusals are the
documented ones."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
from fastapi.testclient import TestClient
from fedhelpers import nudged, small_model

from fedserver.app import create_app
from fedserver.errors import REFUSALS
from fedserver.rounds import Coordinator, Upload
from fedserver.store import Store
from fedserver.wire import decode_wire
from missions import load_mission

DOC = Path(__file__).resolve().parents[2] / "docs" / "fedserver.md"


def test_the_f16z_cache_keeps_only_the_newest_versions_asked_for(tmp_path: Path) -> None:
    fed = load_mission("quick").federation
    coord = Coordinator(
        fed, ["uav1"], Store(tmp_path / "state"), now=1000.0, initial_model=small_model()
    )
    for r in range(19):
        arrays = nudged(coord.global_model, 0.001)
        coord.offer(
            Upload(
                "uav1",
                arrays,
                base_version=r,
                experience=1.0,
                key=f"k{r}",
                checksum="0" * 64,
                round_id=r,
            ),
            now=1001.0 + r,
        )
    assert coord.version == 19
    app = create_app(coord)

    with TestClient(app) as http:
        for v in range(20):
            resp = http.get("/v1/model", params={"version": v, "format": "f16z"})
            back = decode_wire(resp.content, "f16z", max_bytes=1 << 20)
            np.testing.assert_allclose(back["actor.bias"], coord.model(v)["actor.bias"], rtol=1e-3)

    assert sorted(app.state.f16z_cache) == [16, 17, 18, 19]


def documented_refusals() -> dict[str, int]:
    """code -> status from the refusal table of docs/fedserver.md."""
    out: dict[str, int] = {}
    for line in DOC.read_text().splitlines():
        row = re.match(r"\| (\d{3}) \| (`[a-z_]+`(?: / `[a-z_]+`)*) \|", line)
        if row:
            for code in re.findall(r"`([a-z_]+)`", row.group(2)):
                out[code] = int(row.group(1))
    return out


def test_the_docs_list_every_refusal_the_server_answers_with_its_status() -> None:
    documented = documented_refusals()

    assert documented == {code: status for code, (status, _) in REFUSALS.items()}


def test_the_openapi_description_lists_every_refusal_status(tmp_path: Path) -> None:
    fed = load_mission("quick").federation
    coord = Coordinator(
        fed, ["uav1"], Store(tmp_path / "state"), now=1000.0, initial_model=small_model()
    )
    with TestClient(create_app(coord)) as http:
        spec = http.get("/openapi.json").json()

    answers = spec["paths"]["/v1/updates"]["post"]["responses"]
    assert {int(s) for s in answers if s.startswith("4")} == {
        status for status, _ in REFUSALS.values()
    }
