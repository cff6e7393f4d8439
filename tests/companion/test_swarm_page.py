"""The ground-station page (companion.swarm.page) in a real browser: Debian's Chromium driven
by Playwright, against the page app served by uvicorn on loopback, over a status document
that a thread keeps changing (UAVs on the move, rounds opening)."""

from __future__ import annotations

import math
import threading
from collections.abc import Iterator
from dataclasses import dataclass

import httpx
import pytest
from fastapi import HTTPException
from pagehelpers import (
    model_version,
    open_page,
    round_id,
    serve_app,
    skip_reason,
    uav_positions,
    uav_states,
    updates,
    wait_updates,
)

from companion.swarm.page import create_page_app
from companion.swarm.status import (
    CurvePoint,
    MapInfo,
    ServerStatus,
    SwarmStatus,
    Tower,
    TrackPoint,
    UavState,
    UavStatus,
)

pytestmark = pytest.mark.skipif(skip_reason() is not None, reason=skip_reason() or "")

N_UAVS = 4
STATES: list[UavState] = ["searching", "arrived", "crashed", "overridden"]
TICK_S = 0.05
TICKS_PER_ROUND = 6  # a round every 0.3 s: several between two polls of the page
SOURCE = TrackPoint(east=60.0, north=55.0, up=0.0)
POLYGON = [(0.0, 0.0), (100.0, 0.0), (100.0, 70.0), (50.0, 100.0), (0.0, 70.0)]


class MovingSwarm:
    """A pretend swarm for the page: UAVs circling the source, a round every few ticks.

    ``advance`` (a thread calls it every ``TICK_S``) moves it on; ``status`` is the
    callable the page app serves, a snapshot taken under the lock.
    """

    def __init__(self, *, polygon: bool, server: bool = True) -> None:
        self._lock = threading.Lock()
        self._tick = 0
        self._tracks: list[list[TrackPoint]] = [[] for _ in range(N_UAVS)]
        self.polygon = polygon
        self.server = server
        self.running = True
        self.unavailable = False  # True: GET /api/status answers 503, as a run restarting
        for _ in range(3):
            self.advance()

    def advance(self) -> None:
        with self._lock:
            self._tick += 1
            for i, track in enumerate(self._tracks):
                angle = self._tick * 0.08 + i * math.tau / N_UAVS
                radius = 35.0 - min(self._tick * 0.05, 25.0)
                east = SOURCE.east + radius * math.cos(angle)
                north = SOURCE.north + radius * math.sin(angle)
                gas = math.exp(-radius / 20.0) if i != 3 else None  # one UAV reads no gas
                track.append(TrackPoint(east=east, north=north, up=10.0, gas=gas))
                del track[:-200]

    def status(self) -> SwarmStatus:
        if self.unavailable:
            raise HTTPException(503, "the swarm is restarting its page")
        with self._lock:
            tick, tracks = self._tick, [list(t) for t in self._tracks]
        rounds = tick // TICKS_PER_ROUND
        uavs = [
            UavStatus(
                id=i + 1,
                state=STATES[i % len(STATES)],
                mode="GUIDED",
                position=track[-1],
                track=track[:-1],
                score=-0.1 * tick,
                distance_to_source=math.dist(
                    (track[-1].east, track[-1].north), (SOURCE.east, SOURCE.north)
                ),
                episodes_done=tick // 20,
                restarts=i // 2,
                model_version=rounds,
            )
            for i, track in enumerate(tracks)
        ]
        server = ServerStatus(
            url="http://127.0.0.1:9",
            up=True,
            mode="sync",
            version=rounds,
            round_id=rounds,
            round_status="open",
            uploaded=[f"uav{i}" for i in range(1, 1 + tick % N_UAVS)],
            accepted=rounds * N_UAVS,
            duplicates=rounds // 3,
            rejected=0,
        )
        area = MapInfo(
            east=(0.0, 100.0),
            north=(0.0, 100.0),
            polygon=POLYGON if self.polygon else None,
            fence_margin=5.0,
            altitude=(5.0, 40.0),
            towers=[Tower(east=20.0, north=30.0, radius=4.0), Tower(east=80, north=20, radius=3)],
            source=SOURCE,
            success_threshold=3.0,
        )
        curve = [
            CurvePoint(episode=k, mean_score=-50.0 + 4 * k, success_rate=min(1.0, k / 10))
            for k in range(tick // 20)
        ]
        return SwarmStatus(
            mission="quick",
            episode=tick // 20,
            episodes=50,
            running=self.running,
            elapsed_s=tick * TICK_S,
            uavs=uavs,
            server=server if self.server else None,
            map=area,
            curve=curve,
        )


@dataclass
class Served:
    url: str
    swarm: MovingSwarm


def _serve(swarm: MovingSwarm) -> Iterator[Served]:
    stop = threading.Event()

    def move() -> None:
        while not stop.wait(TICK_S):
            swarm.advance()

    mover = threading.Thread(target=move, name="moving-swarm", daemon=True)
    mover.start()
    try:
        with serve_app(create_page_app(swarm.status, title="Test swarm")) as url:
            yield Served(url, swarm)
    finally:
        stop.set()
        mover.join()


@pytest.fixture(params=["box", "polygon"])
def served(request: pytest.FixtureRequest) -> Iterator[Served]:
    yield from _serve(MovingSwarm(polygon=request.param == "polygon"))


@pytest.fixture()
def served_box() -> Iterator[Served]:
    yield from _serve(MovingSwarm(polygon=False))


def test_the_page_follows_the_swarm_live(served: Served) -> None:
    with open_page(served.url) as (page, console):
        wait_updates(page)
        before, round_before = uav_positions(page), round_id(page)
        assert round_before is not None
        page.wait_for_function(
            "r => Number(document.getElementById('round-id').dataset.value) > r", arg=round_before
        )
        after, round_after = uav_positions(page), round_id(page)

        assert sorted(before) == sorted(after) == list(range(1, N_UAVS + 1))
        assert all(before[uav] != after[uav] for uav in before), (before, after)
        assert round_after is not None and round_after > round_before
        assert model_version(page) is not None
        assert uav_states(page) == {i + 1: STATES[i] for i in range(N_UAVS)}
        assert page.locator("#uav-rows tr").count() == N_UAVS
        assert page.locator("#map-fence .fence").count() == 1
        assert page.locator("#map-towers circle").count() == 2
        assert page.locator("#source").count() == 1
        assert page.locator("[data-track]").count() >= N_UAVS  # one or more runs of colour
        assert page.locator("#state-legend [data-state]").count() >= len(STATES)
        assert page.text_content("#mission") == "quick"
        assert page.title() == "Test swarm"
        assert console == []


def test_the_status_api_validates_and_is_documented(served_box: Served) -> None:
    app = create_page_app(served_box.swarm.status)

    body = httpx.get(f"{served_box.url}/api/status").json()
    spec = app.openapi()
    with open_page(f"{served_box.url}/docs") as (docs, console):
        shown = docs.locator(".opblock-summary-path").first.text_content()  # Swagger UI, offline
        docs_console = list(console)

    assert len(SwarmStatus.model_validate(body).uavs) == N_UAVS
    answer = spec["paths"]["/api/status"]["get"]
    assert answer["summary"] and answer["description"]
    schema = answer["responses"]["200"]["content"]["application/json"]["schema"]
    assert schema["$ref"].endswith("/SwarmStatus")
    assert {"SwarmStatus", "UavStatus", "MapInfo"} <= set(spec["components"]["schemas"])
    assert shown == "/api/status" and docs_console == []
    index = httpx.get(served_box.url)
    assert "'self'" in index.headers["content-security-policy"]


def test_the_page_backs_off_while_the_status_fails_and_catches_up(served_box: Served) -> None:
    with open_page(served_box.url) as (page, console):
        wait_updates(page)
        served_box.swarm.unavailable = True
        page.wait_for_selector("body[data-connection='retrying']")
        drawn = updates(page)
        served_box.swarm.unavailable = False

        page.wait_for_selector("body[data-connection='live']", timeout=8000)
        wait_updates(page, drawn)
        assert console and all("503" in message for message in console), console


def test_a_finished_run_is_shown_as_finished_and_no_longer_polled(served_box: Served) -> None:
    served_box.swarm.running = False
    served_box.swarm.server = False  # a run without federation: the panel says so
    with open_page(served_box.url) as (page, console):
        page.wait_for_selector("body[data-connection='finished']")
        drawn = updates(page)
        page.wait_for_timeout(1200)

        assert updates(page) == drawn == 1
        assert page.text_content("#run-state") == "finished"
        assert page.text_content("#server-up") == "no server" and round_id(page) is None
        assert console == []
