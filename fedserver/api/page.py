"""``GET /ui``: the server's own page, the open round, the counters and the last rounds as
``GET /v1/status`` and ``GET /v1/rounds/{round_id}`` give them, for a person at the ground
station; its script, style and icon under ``/ui/static`` (packaged, no CDN, no web font).

The page is not API, so neither route is in the OpenAPI description. It asks for a bearer
token when the server has a tokens file (``data-auth`` on its ``<body>`` says so, the only
thing the HTML carries) and keeps it in the browser tab's sessionStorage.
"""

from pathlib import Path

from fastapi import FastAPI
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles

from fedserver.api.service import Service

__all__ = ["CONTENT_SECURITY_POLICY", "STATIC_DIR", "add_page_routes"]

STATIC_DIR = Path(__file__).parent / "static"
"""The page (``index.html``), its script, style and icon."""

CONTENT_SECURITY_POLICY = "default-src 'self'; img-src 'self' data:; frame-ancestors 'none'"
"""The page loads nothing but the server's own files and talks to no other host."""


def add_page_routes(app: FastAPI, svc: Service) -> None:
    """``GET /ui`` and ``/ui/static/...``."""
    auth = "bearer" if svc.by_token else "none"
    page = (STATIC_DIR / "index.html").read_text(encoding="utf-8").replace("{{auth}}", auth)

    @app.get("/ui", response_class=HTMLResponse, include_in_schema=False)
    def ui() -> HTMLResponse:
        return HTMLResponse(page, headers={"Content-Security-Policy": CONTENT_SECURITY_POLICY})

    app.mount("/ui/static", StaticFiles(directory=STATIC_DIR), name="ui-static")
