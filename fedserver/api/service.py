"""``Service``: what the routes of one app share (the coordinator, the clock, the body limit,
the tokens, the uploads in progress, the upload and decode slots, the f16z cache)."""

import asyncio
import hmac
import threading
from collections import OrderedDict
from collections.abc import Callable, Mapping
from typing import Annotated

from fastapi import Header

from fedserver.api.refusals import ApiError
from fedserver.rounds import Coordinator
from fedserver.wire import max_upload_bytes

__all__ = ["Service"]


class Service:
    """The state behind one app's routes. ``tokens``: client id -> bearer token (None: open)."""

    def __init__(
        self,
        coordinator: Coordinator,
        *,
        tokens: Mapping[str, str] | None,
        max_body_bytes: int | None,
        clock: Callable[[], float],
    ) -> None:
        settings = coordinator.settings
        self.coordinator = coordinator
        self.settings = settings
        self.clock = clock
        self.limit = min(
            max_body_bytes or settings.max_body_bytes, max_upload_bytes(coordinator.layout)
        )
        """Largest upload body, bytes: ``max_body_bytes``, or less if the model is smaller."""
        self.by_token = {tok: client for client, tok in (tokens or {}).items()}
        self.in_progress: dict[str, int] = {}
        """Client -> its uploads being received, waiting or decoded."""
        self.slots = asyncio.Semaphore(settings.max_uploads_in_flight)
        self.decodes = asyncio.Semaphore(settings.max_concurrent_decodes)
        self.f16z_cache: OrderedDict[int, bytes] = OrderedDict()
        """Version -> its f16z body, the newest asked for last."""
        self.f16z_lock = threading.Lock()

    def caller(self, authorization: Annotated[str | None, Header()] = None) -> str | None:
        """The client the bearer token belongs to (None when the server runs open)."""
        if not self.by_token:
            return None
        if authorization is None or not authorization.startswith("Bearer "):
            raise ApiError("unauthorized", "missing bearer token")
        given = authorization.removeprefix("Bearer ").strip()
        for tok, client in self.by_token.items():
            if hmac.compare_digest(tok.encode(), given.encode()):
                return client
        raise ApiError("unauthorized", "unknown token")
