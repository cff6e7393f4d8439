"""fedserver's own page (``GET /ui``) in a real browser, Debian's Chromium driven by
Playwright, against a real ``fedserver serve`` process on loopback."""

from __future__ import annotations

import sys
from pathlib import Path

import httpx
import pytest
from fedhelpers import ServerFactory, nudged, small_model, token
from playwright.sync_api import Page

from fedserver.client import FedClient

# The browser helpers are the ground-station page tests' (tests/companion/pagehelpers.py);
# run on its own, this folder is not beside them on the import path.
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "companion"))
from pagehelpers import (
    model_version,
    open_page,
    round_id,
    skip_reason,
    updates,
    wait_updates,
)

pytestmark = pytest.mark.skipif(skip_reason() is not None, reason=skip_reason() or "")


def _wait_value(page: Page, element_id: str, value: str) -> None:
    page.wait_for_function(
        "([id, v]) => document.getElementById(id).dataset.value === v", arg=[element_id, value]
    )


def test_the_page_shows_the_rounds_and_counters_as_they_change(serve: ServerFactory) -> None:
    server = serve(clients=2)
    uav1, uav2 = (FedClient(server.url, f"uav{i}") for i in (1, 2))

    with open_page(f"{server.url}/ui") as (page, console):
        wait_updates(page)
        first = (model_version(page), round_id(page), page.text_content("#round-selected"))
        uav1.upload(nudged(small_model(), 0.01), base_version=0, experience=1.0, round_id=0)
        _wait_value(page, "round-uploaded", "uav1")
        uav2.upload(nudged(small_model(), 0.02), base_version=0, experience=1.0, round_id=0)
        _wait_value(page, "round-id", "1")

        assert first == (0, 0, "uav1, uav2")
        assert model_version(page) == 1
        assert page.text_content("#accepted") == "2"
        assert page.get_attribute("#rounds tr[data-round='0']", "class") == "aggregated"
        assert page.locator("#token-form").is_hidden()
        assert console == []


def test_with_tokens_the_page_asks_for_one_and_keeps_it_out_of_urls(
    serve: ServerFactory, tokens_file: Path
) -> None:
    server = serve(tokens=tokens_file)
    secret = token(2)

    with open_page(f"{server.url}/ui") as (page, console):
        requested: list[str] = []
        page.on("request", lambda request: requested.append(request.url))
        page.wait_for_selector("#token-form", state="visible")
        asked_before_any_request = (updates(page), list(console))
        page.fill("#token", "not-a-token-of-anyone")
        page.click("#token-submit")
        page.wait_for_selector("#auth-message:has-text('refused')")
        refused = list(console)
        page.fill("#token", secret)
        page.click("#token-submit")
        wait_updates(page)
        stored = page.evaluate("() => sessionStorage.getItem('fedserver-token')")
        page.reload()
        wait_updates(page)

        assert asked_before_any_request == (0, [])
        assert refused and all("401" in message for message in refused), refused
        assert console == refused  # nothing went wrong once the right token was given
        assert (model_version(page), round_id(page)) == (0, 0)
        assert page.locator("#token-form").is_hidden()  # the tab kept the token
        assert stored == secret
        assert requested and not any(secret in url for url in requested)
    status = httpx.get(f"{server.url}/v1/status", headers={"Authorization": f"Bearer {secret}"})
    assert status.json()["version"] == 0


def test_the_page_is_not_in_the_openapi_description(serve: ServerFactory) -> None:
    server = serve(clients=1)

    spec = httpx.get(f"{server.url}/openapi.json").json()
    page = httpx.get(f"{server.url}/ui")

    assert page.status_code == 200 and "fed.js" in page.text
    assert "'self'" in page.headers["content-security-policy"]
    assert not any(path.startswith("/ui") for path in spec["paths"])
