"""The ground-station page of a live swarm: one HTML page, its script and style (no build
step, no CDN, no web font: ground stations have no internet), and ``GET /api/status``,
the ``SwarmStatus`` document the page polls.

``create_page_app`` only serves what ``status()`` returns; the swarm run owns the document
and the server (uvicorn on loopback). ``/docs`` is Swagger UI from packaged assets, as for
fedserver (``fastapi-offline``).
"""

from __future__ import annotations

import html
from collections.abc import Callable
from pathlib import Path

from fastapi import FastAPI
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles
from fastapi_offline import FastAPIOffline

from companion.swarm.status import SwarmStatus

__all__ = ["CONTENT_SECURITY_POLICY", "STATIC_DIR", "create_page_app"]

STATIC_DIR = Path(__file__).parent / "static"
"""The page (``index.html``), its script, style and icon."""

CONTENT_SECURITY_POLICY = "default-src 'self'; img-src 'self' data:; frame-ancestors 'none'"
"""The page loads nothing but its own files and talks to no other host (a browser that is
asked to refuses, and says so in its console)."""

_STATUS_DESCRIPTION = """\
The swarm as the ground station sees it now: the mission and the episode being flown,
every UAV (state, flight mode, position and this episode's track in metres ENU from the
mission origin, score, distance to the source, episodes done, restarts, the model version
it flies), the federation server (up, mode, version, the open round, who uploaded in it,
the counters), the map (area, fence margin, towers and source when simulated) and the
learning curve (mean score per episode). The page polls it about twice a second."""


def create_page_app(
    status: Callable[[], SwarmStatus], *, title: str = "Swarm ground station"
) -> FastAPI:
    """The page app over ``status`` (called once per ``GET /api/status``, from a worker
    thread: it may take a lock, it must not block for long)."""
    app = FastAPIOffline(
        title=title,
        version="1",
        summary="The live swarm's ground-station page and its status document",
    )
    index = (STATIC_DIR / "index.html").read_text(encoding="utf-8")
    page = index.replace("{{title}}", html.escape(title))

    @app.get("/", response_class=HTMLResponse, include_in_schema=False)
    def ground_station() -> HTMLResponse:
        return HTMLResponse(page, headers={"Content-Security-Policy": CONTENT_SECURITY_POLICY})

    @app.get(
        "/api/status",
        response_model=SwarmStatus,
        summary="The live swarm's status",
        description=_STATUS_DESCRIPTION,
        tags=["swarm"],
    )
    def swarm_status() -> SwarmStatus:
        return status()

    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")
    return app
