"""The HTTP service: a FastAPI (ASGI) app over one ``Coordinator``; docs/fedserver.md.

The routes, the response bodies and the refusal handlers live in ``fedserver.api``, one
concern a module; ``create_app`` puts them together over one ``Service``.

Endpoints (all under ``/v1`` but ``/metrics``; the OpenAPI description is served at
``/openapi.json``, interactive docs at ``/docs`` from packaged assets, no CDN):

- ``GET /health``: liveness and the current version; no token needed.
- ``GET /status``: mode, version, the open round (selected, uploaded, deadline), counters.
- ``GET /rounds/{round_id}``: one round's record (open, aggregated or failed).
- ``GET /model``: the global model (``?version=N`` for an older one, ``?format=f16z`` for
  the compact wire format); ``ETag`` is the body's SHA-256, ``If-None-Match`` gives 304.
- ``POST /updates``: a local update; the body is the model in a wire format, the facts
  about it travel in headers (client, base version, round, experience, idempotency key,
  checksum). 202 accepted, 200 duplicate, 4xx refused with the reason.
- ``GET /metrics``: the counters as Prometheus text; no token needed.

With a tokens file every request except health and metrics needs ``Authorization: Bearer
<token>`` (401 without a known token), and an upload must name the client the token
belongs to (403 otherwise). Every refusal is ``{"error": code, "detail": reason}`` with a
code of ``errors.REFUSALS``, is counted by its code, and never reaches aggregation.

What a client cannot make the server do (the issue "fedserver under attack";
``fedserver.api.uploads``): hold more
than ``max_uploads_per_client`` uploads open (429), have more than
``max_uploads_in_flight`` bodies read or ``max_concurrent_decodes`` decoded at once (the
rest wait, up to ``body_timeout_s``), send a body larger than its model could be (413,
before it is read), take longer than ``body_timeout_s`` to send it (408), or make the
server inflate or widen anything before the safetensors header matched the model.
"""

import asyncio
import time
from collections.abc import AsyncIterator, Callable, Mapping
from contextlib import AbstractAsyncContextManager, asynccontextmanager

from fastapi import FastAPI
from fastapi_offline import FastAPIOffline
from starlette.concurrency import run_in_threadpool

from fedserver.api.metrics import add_metrics_routes
from fedserver.api.model import add_model_routes
from fedserver.api.page import add_page_routes
from fedserver.api.refusals import ApiError, install_refusal_handlers
from fedserver.api.service import Service
from fedserver.api.status import add_status_routes
from fedserver.api.uploads import add_upload_routes
from fedserver.rounds import Coordinator

__all__ = ["ApiError", "create_app"]

_TICK_S = 0.05


def create_app(
    coordinator: Coordinator,
    *,
    tokens: Mapping[str, str] | None = None,
    max_body_bytes: int | None = None,
    clock: Callable[[], float] = time.time,
) -> FastAPI:
    """The service over ``coordinator``. ``tokens``: client id -> bearer token (None: open)."""
    svc = Service(coordinator, tokens=tokens, max_body_bytes=max_body_bytes, clock=clock)
    app = FastAPIOffline(
        title="fedserver",
        version="1",
        summary="Federated averaging of UAV policy weights over lossy links",
        lifespan=_ticking(coordinator, clock),
    )
    app.state.f16z_cache = svc.f16z_cache
    app.state.in_progress = svc.in_progress
    install_refusal_handlers(app, coordinator)
    # In this order: it is the order of the OpenAPI description's paths.
    for add_routes in (add_status_routes, add_model_routes, add_upload_routes, add_metrics_routes):
        add_routes(app, svc)
    add_page_routes(app, svc)  # GET /ui, not in the OpenAPI description
    return app


def _ticking(
    coordinator: Coordinator, clock: Callable[[], float]
) -> Callable[[FastAPI], AbstractAsyncContextManager[None]]:
    """The app's lifespan: ``coordinator.tick`` every ``_TICK_S`` while it serves."""

    @asynccontextmanager
    async def lifespan(_: FastAPI) -> AsyncIterator[None]:
        async def ticker() -> None:
            while True:
                await run_in_threadpool(coordinator.tick, clock())
                await asyncio.sleep(_TICK_S)

        task = asyncio.create_task(ticker())
        try:
            yield
        finally:
            task.cancel()

    return lifespan
