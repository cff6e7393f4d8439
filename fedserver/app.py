"""The HTTP service: a FastAPI (ASGI) app over one ``Coordinator``; docs/fedserver.md.

(No ``from __future__ import annotations`` here: FastAPI reads the handlers' annotations
at run time, and they name types local to ``create_app``.)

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

What a client cannot make the server do (the issue "fedserver under attack"): hold more
than ``max_uploads_per_client`` uploads open (429), have more than
``max_uploads_in_flight`` bodies read or ``max_concurrent_decodes`` decoded at once (the
rest wait, up to ``body_timeout_s``), send a body larger than its model could be (413,
before it is read), take longer than ``body_timeout_s`` to send it (408), or make the
server inflate or widen anything before the safetensors header matched the model.
"""

import asyncio
import contextlib
import hashlib
import hmac
import logging
import threading
import time
from collections import OrderedDict
from collections.abc import AsyncIterator, Callable, Iterator, Mapping
from contextlib import asynccontextmanager
from typing import Annotated, Any

from fastapi import Depends, FastAPI, Header, Path, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from fastapi_offline import FastAPIOffline
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from pydantic import BaseModel, ConfigDict, Field
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect

from fedserver.codec import checksum
from fedserver.errors import REFUSALS, refusal_code
from fedserver.rounds import Coordinator, Upload
from fedserver.wire import (
    FORMAT_OF_MEDIA_TYPE,
    MEDIA_TYPES,
    WireFormat,
    decode_wire,
    encode_wire,
    max_upload_bytes,
)

__all__ = ["ApiError", "create_app"]

log = logging.getLogger("fedserver")

_TICK_S = 0.05
_F16Z_CACHE_VERSIONS = 4
"""f16z bodies kept for GET /v1/model?format=f16z (the newest versions asked for)."""
_MAX_INT = 2**63 - 1
"""Largest version or round number (SQLite's INTEGER)."""
_RETRY_AFTER_S = 1


class ApiError(Exception):
    """A request the server refuses: HTTP status, a short code and the reason."""

    def __init__(
        self,
        code: str,
        detail: str,
        *,
        headers: Mapping[str, str] | None = None,
        counted: bool = False,
    ) -> None:
        super().__init__(detail)
        self.status = REFUSALS[code][0]
        self.code = code
        self.detail = detail
        self.headers = dict(headers or {})
        self.counted = counted
        """True when the coordinator already counted it (a refusal of ``offer``)."""


class _Dropped(Exception):
    """The client closed the connection in the middle of its body."""

    def __init__(self, received: int) -> None:
        super().__init__(received)
        self.received = received


# -- response bodies (they make the OpenAPI description) ----------------------------------


class _Body(BaseModel):
    model_config = ConfigDict(extra="forbid")


class ErrorBody(_Body):
    error: str = Field(description="Short machine-readable code, e.g. round_closed.")
    detail: str = Field(description="What was wrong, naming the field or the peer.")


class Health(_Body):
    status: str
    version: int


class RoundState(_Body):
    round_id: int
    status: str = Field(description="open, aggregated or failed")
    base_version: int = Field(description="The global version the round started from.")
    selected: list[str]
    uploaded: list[str] | None = Field(None, description="Clients accepted so far (open round).")
    opened: float = Field(description="Unix time, seconds.")
    deadline: float = Field(description="Unix time, seconds.")
    deadline_in_s: float | None = None
    quorum: int | None = None
    closed: float | None = None
    new_version: int | None = Field(None, description="The version it published, if any.")
    note: str | None = None


class Status(_Body):
    mode: str = Field(description="sync or async")
    strategy: str
    version: int
    checksum: str = Field(description="SHA-256 of the current model's f32 body.")
    clients: list[str]
    accepted: int = Field(description="Uploads accepted, over the state folder's life.")
    duplicates: int = Field(description="Copies and retries answered as duplicates.")
    rejected: int = Field(description="Refused requests in all.")
    refused: dict[str, int] = Field(
        description="Refused requests by reason (the error codes, and client_disconnected)."
    )
    pending: int = Field(description="Async mode: accepted updates waiting for aggregation.")
    round: RoundState | None


class UploadResult(_Body):
    status: str = Field(description="accepted or duplicate")
    client: str
    round_id: int | None
    version: int = Field(description="The global version after this upload.")
    staleness: int = Field(description="Versions the update's base lags the current model.")


# OpenAPI 3.1 describes a raw binary body by its media type with no schema.
_BINARY: dict[str, Any] = {}


def _error_responses() -> dict[int | str, dict[str, Any]]:
    by_status: dict[int, list[str]] = {}
    for code, (status, _) in REFUSALS.items():
        by_status.setdefault(status, []).append(code)
    return {
        status: {"model": ErrorBody, "description": ", ".join(codes)}
        for status, codes in sorted(by_status.items())
    }


_ERRORS = _error_responses()


def create_app(
    coordinator: Coordinator,
    *,
    tokens: Mapping[str, str] | None = None,
    max_body_bytes: int | None = None,
    clock: Callable[[], float] = time.time,
) -> FastAPI:
    """The service over ``coordinator``. ``tokens``: client id -> bearer token (None: open)."""
    settings = coordinator.settings
    limit = min(max_body_bytes or settings.max_body_bytes, max_upload_bytes(coordinator.layout))
    by_token = {tok: client for client, tok in (tokens or {}).items()}
    f16z_cache: OrderedDict[int, bytes] = OrderedDict()
    f16z_lock = threading.Lock()
    in_progress: dict[str, int] = {}
    slots = asyncio.Semaphore(settings.max_uploads_in_flight)
    decodes = asyncio.Semaphore(settings.max_concurrent_decodes)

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

    app = FastAPIOffline(
        title="fedserver",
        version="1",
        summary="Federated averaging of UAV policy weights over lossy links",
        lifespan=lifespan,
    )
    app.state.f16z_cache = f16z_cache
    app.state.in_progress = in_progress

    async def refuse(request: Request, exc: ApiError) -> JSONResponse:
        if not exc.counted:
            # A ledger write: off the event loop, which must not wait on a commit.
            await run_in_threadpool(coordinator.count_refusal, exc.code)
        if exc.status not in (401, 404):
            log.warning("rejected %s %s: %s %s", request.method, request.url.path, exc.code, exc)
        headers = dict(exc.headers)
        if exc.status == 401:
            headers["WWW-Authenticate"] = "Bearer"
        return JSONResponse(
            {"error": exc.code, "detail": exc.detail}, status_code=exc.status, headers=headers
        )

    @app.exception_handler(RequestValidationError)
    async def _bad_request(request: Request, exc: RequestValidationError) -> JSONResponse:
        problems = "; ".join(
            f"{' '.join(str(p) for p in e.get('loc', ()))}: {e.get('msg', '')}"
            for e in exc.errors()
        )
        return await refuse(request, ApiError("bad_request", problems))

    @app.exception_handler(ApiError)
    async def _api_error(request: Request, exc: ApiError) -> JSONResponse:
        return await refuse(request, exc)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        # The router's own answers (unknown path, wrong method) in the same shape.
        code = {404: "not_found", 405: "method_not_allowed"}.get(exc.status_code, "bad_request")
        detail = f"{request.method} {request.url.path}: {exc.detail}"
        return await refuse(request, ApiError(code, detail, headers=exc.headers))

    def caller(authorization: Annotated[str | None, Header()] = None) -> str | None:
        """The client the bearer token belongs to (None when the server runs open)."""
        if not by_token:
            return None
        if authorization is None or not authorization.startswith("Bearer "):
            raise ApiError("unauthorized", "missing bearer token")
        given = authorization.removeprefix("Bearer ").strip()
        for tok, client in by_token.items():
            if hmac.compare_digest(tok.encode(), given.encode()):
                return client
        raise ApiError("unauthorized", "unknown token")

    Caller = Annotated[str | None, Depends(caller)]

    @app.get("/v1/health", response_model=Health)
    def health() -> Health:
        return Health(status="ok", version=coordinator.version)

    @app.get("/v1/status", response_model=Status, responses=_ERRORS)
    def status(_: Caller) -> Status:
        return Status.model_validate(coordinator.status(clock()))

    @app.get("/v1/rounds/{round_id}", response_model=RoundState, responses=_ERRORS)
    def round_state(round_id: Annotated[int, Path(ge=0, le=_MAX_INT)], _: Caller) -> RoundState:
        rec = coordinator.round_info(round_id)
        if rec is None:
            raise ApiError("no_such_round", f"round {round_id} never opened")
        if rec.status == "open":
            current = coordinator.status(clock())["round"]
            if current is not None and current["round_id"] == round_id:
                return RoundState.model_validate(current)
        return RoundState(
            round_id=rec.round_id,
            status=rec.status,
            base_version=rec.base_version,
            selected=list(rec.selected),
            uploaded=None,
            opened=rec.opened,
            deadline=rec.deadline,
            closed=rec.closed,
            new_version=rec.new_version,
            note=rec.note,
        )

    def f16z_body(v: int) -> bytes:
        with f16z_lock:
            body = f16z_cache.get(v)
            if body is not None:
                f16z_cache.move_to_end(v)
                return body
        body = encode_wire(
            coordinator.model(v), "f16z", metadata={**coordinator.metadata, "version": str(v)}
        )
        with f16z_lock:
            f16z_cache[v] = body
            while len(f16z_cache) > _F16Z_CACHE_VERSIONS:
                f16z_cache.popitem(last=False)
        return body

    @app.get(
        "/v1/model",
        responses={
            **_ERRORS,
            200: {
                "content": {m: _BINARY for m in MEDIA_TYPES.values()},
                "description": "The model body; headers X-Model-Version, ETag, X-Checksum-Sha256.",
            },
            304: {"description": "If-None-Match matched: the client has this body already."},
        },
        response_class=Response,
    )
    def model(
        _: Caller,
        version: Annotated[int | None, Query(ge=0, le=_MAX_INT)] = None,
        format: Annotated[WireFormat, Query()] = "f32",
        if_none_match: Annotated[str | None, Header()] = None,
    ) -> Response:
        v = coordinator.version if version is None else version
        if v not in coordinator.model_checksums:
            raise ApiError("no_such_version", f"version {v} was never published")
        if format == "f32":
            digest = coordinator.model_checksums[v]
            body: bytes | None = None
        else:
            body = f16z_body(v)
            digest = checksum(body)
        headers = {"ETag": f'"{digest}"', "X-Model-Version": str(v), "X-Checksum-Sha256": digest}
        if if_none_match is not None and f'"{digest}"' in [
            t.strip() for t in if_none_match.split(",")
        ]:
            return Response(status_code=304, headers=headers)
        if body is None:
            body = coordinator.store.model_path(v).read_bytes()
        return Response(body, media_type=MEDIA_TYPES[format], headers=headers)

    @app.post(
        "/v1/updates",
        response_model=UploadResult,
        status_code=202,
        responses={**_ERRORS, 200: {"model": UploadResult, "description": "duplicate"}},
        openapi_extra={
            "requestBody": {
                "required": True,
                "content": {m: _BINARY for m in MEDIA_TYPES.values()},
            }
        },
    )
    async def upload(
        request: Request,
        who: Caller,
        x_client_id: Annotated[str, Header(min_length=1, max_length=64)],
        x_base_version: Annotated[int, Header(ge=0, le=_MAX_INT)],
        x_experience: Annotated[
            float, Header(gt=0, le=settings.max_experience, allow_inf_nan=False)
        ],
        idempotency_key: Annotated[str, Header(min_length=1, max_length=128)],
        x_checksum_sha256: Annotated[str, Header(pattern="^[0-9a-f]{64}$")],
        content_type: Annotated[str, Header()],
        x_round: Annotated[int | None, Header(ge=0, le=_MAX_INT)] = None,
    ) -> Response:
        client = x_client_id
        if who is not None and who != client:
            raise ApiError("forbidden", f"the token belongs to client {who}, not {client}")
        if client not in coordinator.clients:
            raise ApiError("unknown_client", f"client {client} is not registered")
        fmt = FORMAT_OF_MEDIA_TYPE.get(content_type.split(";")[0].strip())
        if fmt is None:
            raise ApiError(
                "unsupported_format",
                f"content type {content_type!r}; expected one of {list(MEDIA_TYPES.values())}",
            )
        _check_declared_length(request, limit)
        busy = in_progress.get(client, 0)
        if busy >= settings.max_uploads_per_client:
            raise ApiError(
                "too_many_uploads",
                f"client {client} has {busy} uploads in progress; at most "
                f"{settings.max_uploads_per_client} at once (federation.server."
                "max_uploads_per_client)",
                headers={"Retry-After": str(_RETRY_AFTER_S)},
            )
        in_progress[client] = busy + 1
        try:
            try:
                await asyncio.wait_for(slots.acquire(), settings.body_timeout_s)
            except asyncio.TimeoutError:
                raise ApiError(
                    "server_busy",
                    f"no upload slot freed in {settings.body_timeout_s:g} s "
                    f"({settings.max_uploads_in_flight} uploads in flight)",
                    headers={"Retry-After": str(_RETRY_AFTER_S)},
                ) from None
            try:
                try:
                    body, digest = await _read_body(request, limit, settings.body_timeout_s)
                except _Dropped as dropped:
                    await run_in_threadpool(coordinator.count_refusal, "client_disconnected")
                    log.warning(
                        "client %s dropped its upload after %d body bytes; nothing counted",
                        client,
                        dropped.received,
                    )
                    return Response(status_code=400)  # nobody is there to hear it
                if digest != x_checksum_sha256:
                    raise ApiError(
                        "checksum_mismatch",
                        f"client {client}: body SHA-256 differs from X-Checksum-Sha256",
                    )
                up_fmt: WireFormat = "f32" if fmt == "f32" else "f16z"

                def work() -> UploadResult:
                    try:
                        arrays = decode_wire(
                            body, up_fmt, max_bytes=limit, layout=coordinator.layout
                        )
                    except ValueError as err:
                        raise ApiError(refusal_code(err), f"client {client}: {err}") from err
                    del_body()
                    try:
                        decision = coordinator.offer(
                            Upload(
                                client=client,
                                arrays=arrays,
                                base_version=x_base_version,
                                experience=x_experience,
                                key=idempotency_key,
                                checksum=x_checksum_sha256,
                                round_id=x_round,
                            ),
                            clock(),
                        )
                    except ValueError as err:
                        raise ApiError(refusal_code(err), str(err), counted=True) from err
                    return UploadResult(
                        status=decision.status,
                        client=client,
                        round_id=decision.round_id,
                        version=decision.version,
                        staleness=decision.staleness,
                    )

                def del_body() -> None:
                    # The decoded arrays are all that is needed now (a view still held
                    # somewhere keeps the bytes, which is merely a later free).
                    with contextlib.suppress(BufferError):
                        body.clear()

                async with decodes:
                    result = await run_in_threadpool(work)
            finally:
                slots.release()
        finally:
            left = in_progress[client] - 1
            if left:
                in_progress[client] = left
            else:
                del in_progress[client]
        return JSONResponse(
            result.model_dump(), status_code=202 if result.status == "accepted" else 200
        )

    registry = CollectorRegistry(auto_describe=True)
    registry.register(_Metrics(coordinator, in_progress))

    @app.get(
        "/metrics",
        response_class=Response,
        responses={200: {"content": {CONTENT_TYPE_LATEST: _BINARY}, "description": "Prometheus"}},
    )
    def metrics() -> Response:
        return Response(generate_latest(registry), media_type=CONTENT_TYPE_LATEST)

    return app


class _Metrics:
    """The coordinator's counters and gauges, read at every scrape."""

    def __init__(self, coordinator: Coordinator, in_progress: Mapping[str, int]) -> None:
        self._coordinator = coordinator
        self._in_progress = in_progress

    def collect(self) -> Iterator[Metric]:
        c = self._coordinator
        accepted = CounterMetricFamily(
            "fedserver_uploads_accepted", "Uploads accepted, over the state folder's life."
        )
        accepted.add_metric([], c.accepted)
        yield accepted
        duplicates = CounterMetricFamily(
            "fedserver_uploads_duplicate", "Copies and retries answered as duplicates."
        )
        duplicates.add_metric([], c.duplicates)
        yield duplicates
        refusals = CounterMetricFamily(
            "fedserver_refusals",
            "Refused requests by reason (client_disconnected: the client left mid-body).",
            labels=["reason", "status"],
        )
        seen = c.refusals
        for code, (status, _) in sorted(REFUSALS.items()):
            refusals.add_metric([code, str(status)], seen.get(code, 0))
        refusals.add_metric(["client_disconnected", "none"], seen.get("client_disconnected", 0))
        yield refusals
        version = GaugeMetricFamily("fedserver_model_version", "The current global version.")
        version.add_metric([], c.version)
        yield version
        st = c.status(time.time())
        pending = GaugeMetricFamily(
            "fedserver_pending_updates", "Async mode: accepted updates not yet aggregated."
        )
        pending.add_metric([], st["pending"])
        yield pending
        if st["round"] is not None:
            rnd = GaugeMetricFamily("fedserver_round", "The open synchronous round.")
            rnd.add_metric([], st["round"]["round_id"])
            yield rnd
            up = GaugeMetricFamily("fedserver_round_uploads", "Uploads the open round holds.")
            up.add_metric([], len(st["round"]["uploaded"]))
            yield up
        flight = GaugeMetricFamily(
            "fedserver_uploads_in_progress", "Uploads being received, waiting or decoded."
        )
        flight.add_metric([], sum(self._in_progress.values()))
        yield flight


def _check_declared_length(request: Request, limit: int) -> None:
    """413 before reading a body whose Content-Length is above ``limit``."""
    declared = request.headers.get("content-length")
    if declared is None:
        return
    try:
        size = int(declared)
    except ValueError:
        size = -1
    if size < 0:
        raise ApiError("bad_request", f"Content-Length {declared!r} is not a byte count")
    if size > limit:
        raise ApiError("too_large", f"body of {size} bytes exceeds the {limit}-byte limit")


async def _read_body(request: Request, limit: int, timeout_s: float) -> tuple[bytearray, str]:
    """The request body and its SHA-256: 413 past ``limit`` bytes, 408 when it has not all
    arrived ``timeout_s`` after the first read; ``_Dropped`` if the client leaves."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    body = bytearray()
    digest = hashlib.sha256()
    stream = request.stream()
    try:
        while True:
            remaining = deadline - loop.time()
            try:
                if remaining <= 0:
                    raise asyncio.TimeoutError
                chunk = await asyncio.wait_for(stream.__anext__(), remaining)
            except StopAsyncIteration:
                break
            except asyncio.TimeoutError:
                raise ApiError(
                    "body_timeout",
                    f"the body did not arrive within {timeout_s:g} s ({len(body)} bytes came)",
                    headers={"Connection": "close"},
                ) from None
            if len(body) + len(chunk) > limit:
                raise ApiError(
                    "too_large",
                    f"body exceeds the {limit}-byte limit",
                    headers={"Connection": "close"},
                )
            body += chunk
            digest.update(chunk)
    except ClientDisconnect:
        raise _Dropped(len(body)) from None
    finally:
        await stream.aclose()
    return body, digest.hexdigest()
