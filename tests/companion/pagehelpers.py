"""Browser helpers for the ground-station page tests: serve an ASGI app on loopback, open a
page in Debian's Chromium through Playwright, and read what the page shows.

Chromium comes from the system (``scripts/bootstrap.sh`` installs Debian's package);
``playwright install`` is never run, it cannot download here. The readers below use the
page's own hooks (``companion/swarm/static/swarm.js``): ``data-uav`` markers with
``data-east`` / ``data-north`` / ``data-state``, numbers in ``data-value``, and
``<body data-updates>`` counting the status documents drawn.
"""

from __future__ import annotations

import shutil
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import uvicorn
from playwright.sync_api import ConsoleMessage, Page, sync_playwright

__all__ = [
    "chromium_path",
    "episode",
    "model_version",
    "number",
    "open_page",
    "round_id",
    "serve_app",
    "skip_reason",
    "uav_positions",
    "uav_states",
    "updates",
    "wait_updates",
]


def chromium_path() -> str | None:
    """The system's Chromium (Debian's ``chromium`` package), or None."""
    return shutil.which("chromium") or shutil.which("chromium-browser")


def skip_reason() -> str | None:
    """Why a browser test cannot run here, or None when it can."""
    if chromium_path() is None:
        return "no chromium on PATH (scripts/bootstrap.sh installs Debian's package)"
    return None


@contextmanager
def serve_app(app: Any, *, timeout_s: float = 10.0) -> Iterator[str]:
    """Serve ``app`` (ASGI) with uvicorn on 127.0.0.1, on a free port, in a thread; yields
    its base URL (``http://127.0.0.1:PORT``) and stops it afterwards."""
    config = uvicorn.Config(app, host="127.0.0.1", port=0, log_level="warning")
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, name="page-server", daemon=True)
    thread.start()
    deadline = time.monotonic() + timeout_s
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            raise RuntimeError("uvicorn did not start")
        time.sleep(0.01)
    port = server.servers[0].sockets[0].getsockname()[1]
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(timeout_s)


@contextmanager
def open_page(url: str, *, timeout_s: float = 10.0) -> Iterator[tuple[Page, list[str]]]:
    """Open ``url`` in a fresh headless Chromium; yields ``(page, console_messages)``.

    ``console_messages`` collects, as ``"<kind>: <text>"``, every console error and
    warning, every uncaught script error (``pageerror: ...``) and every failed request
    (``requestfailed: ...``), as they happen: a page in normal operation leaves it empty.
    """
    executable = chromium_path()
    if executable is None:
        raise RuntimeError(skip_reason())
    messages: list[str] = []

    def on_console(message: ConsoleMessage) -> None:
        if message.type in ("error", "warning"):
            messages.append(f"{message.type}: {message.text} ({message.location.get('url')})")

    with sync_playwright() as playwright:
        # --no-sandbox: the tests run as root, where Chromium's sandbox refuses to start.
        browser = playwright.chromium.launch(executable_path=executable, args=["--no-sandbox"])
        try:
            page = browser.new_page()
            page.set_default_timeout(timeout_s * 1000)
            page.on("console", on_console)
            page.on("pageerror", lambda error: messages.append(f"pageerror: {error}"))
            page.on(
                "requestfailed",
                lambda request: messages.append(
                    f"requestfailed: {request.url} ({request.failure})"
                ),
            )
            page.goto(url)
            yield page, messages
        finally:
            browser.close()


def updates(page: Page) -> int:
    """How many status documents the page has drawn."""
    return int(page.get_attribute("body", "data-updates") or 0)


def wait_updates(page: Page, more_than: int = 0, *, timeout_s: float = 5.0) -> int:
    """Wait until the page has drawn more than ``more_than`` documents; the count."""
    page.wait_for_function(
        "n => Number(document.body.dataset.updates) > n", arg=more_than, timeout=timeout_s * 1000
    )
    return updates(page)


def uav_positions(page: Page) -> dict[int, tuple[float, float]]:
    """Each UAV marker's (east, north), metres, by UAV id."""
    found: list[list[str]] = page.eval_on_selector_all(
        "[data-uav]", "ns => ns.map(n => [n.dataset.uav, n.dataset.east, n.dataset.north])"
    )
    return {int(uav): (float(east), float(north)) for uav, east, north in found}


def uav_states(page: Page) -> dict[int, str]:
    """Each UAV marker's state, by UAV id."""
    found: list[list[str]] = page.eval_on_selector_all(
        "[data-uav]", "ns => ns.map(n => [n.dataset.uav, n.dataset.state])"
    )
    return {int(uav): state for uav, state in found}


def number(page: Page, element_id: str) -> float | None:
    """The number element ``#element_id`` holds (its ``data-value``); None when none."""
    value = page.get_attribute(f"#{element_id}", "data-value")
    return None if value in (None, "") else float(value)


def _integer(page: Page, element_id: str) -> int | None:
    value = number(page, element_id)
    return None if value is None else int(value)


def round_id(page: Page) -> int | None:
    """The open round's id the page shows (``#round-id``)."""
    return _integer(page, "round-id")


def model_version(page: Page) -> int | None:
    """The global model version the page shows (``#model-version``)."""
    return _integer(page, "model-version")


def episode(page: Page) -> int | None:
    """The episode being flown, 0-based as in the status document (``#episode``)."""
    return _integer(page, "episode")
