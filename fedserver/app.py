"""The HTTP service: a FastAPI (ASGI) app over one ``Coordinator``; docs/fedserver.md.

(No ``from __future__ import annotations`` here: FastAPI reads the handlers' annotations
at run time, and they name types local to ``create_app``.)

Endpoints (all under ``/v1``; the OpenAPI description is served at ``/openapi.json``):

- ``GET /health``: liveness and the current version; no token needed.
- ``GET /status``: mode, version, the open round (selected, uploaded, deadline).
- ``GET /rounds/{round_id}``: one round's record (open, aggregated or failed).
- ``GET /model``: the global model (``?version=N`` for an older one, ``?format=f16z`` for
  the compact wire format); ``ETag`` is the body's SHA-256, ``If-None-Match`` gives 304.
- ``POST /updates``: a local update; the body is the model in a wire format, the facts
  about it travel in headers (client, base version, round, experience, idempotency key,
  checksum). 202 accepted, 200 duplicate, 4xx rejected with the reason.

With a tokens file every request except health needs ``Authorization: Bearer <token>``
(401 without a known token), and an upload must name the client the token belongs to
(403 otherwise). Every rejection is logged and never reaches aggregation.
"""

import asyncio
import hmac
import logging
import time
from collections.abc import AsyncIterator, Callable, Mapping
from contextlib import asynccontextmanager
from typing import Annotated, Any

from fastapi import Depends, FastAPI, Header, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, ConfigDict, Field
from starlette.concurrency import run_in_threadpool

from fedserver.codec import checksum
from fedserver.errors import (
    ChecksumMismatch,
    ConflictingUpload,
    IncompatibleUpdate,
    MalformedWeights,
    NotSelected,
    StaleUpdate,
    TooStale,
    UnknownBaseVersion,
    UpdateOutOfBounds,
)
from fedserver.rounds import Coordinator, Upload
from fedserver.wire import FORMAT_OF_MEDIA_TYPE, MEDIA_TYPES, WireFormat, decode_wire, encode_wire

__all__ = ["ApiError", "create_app"]

log = logging.getLogger("fedserver")

_TICK_S = 0.05


class ApiError(Exception):
    """A request the server refuses: HTTP status, a short code and the reason."""

    def __init__(self, status: int, code: str, detail: str) -> None:
        super().__init__(detail)
        self.status = status
        self.code = code
        self.detail = detail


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
    accepted: int
    duplicates: int
    rejected: int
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

_ERRORS: dict[int | str, dict[str, Any]] = {
    code: {"model": ErrorBody, "description": text}
    for code, text in {
        400: "malformed body or headers, checksum mismatch",
        401: "missing or unknown token",
        403: "the token belongs to another client",
        404: "no such round or model version",
        409: "round closed or not open, not selected, unknown base, key reused",
        413: "body too large",
        415: "unknown wire format",
        422: "tensors do not fit the model, non-finite values, update out of bounds",
    }.items()
}


def create_app(
    coordinator: Coordinator,
    *,
    tokens: Mapping[str, str] | None = None,
    max_body_bytes: int | None = None,
    clock: Callable[[], float] = time.time,
) -> FastAPI:
    """The service over ``coordinator``. ``tokens``: client id -> bearer token (None: open)."""
    limit = max_body_bytes or coordinator.settings.max_body_bytes
    by_token = {tok: client for client, tok in (tokens or {}).items()}
    f16z_cache: dict[int, bytes] = {}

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

    app = FastAPI(
        title="fedserver",
        version="1",
        summary="Federated averaging of UAV policy weights over lossy links",
        lifespan=lifespan,
    )

    @app.exception_handler(RequestValidationError)
    async def _bad_request(request: Request, exc: RequestValidationError) -> JSONResponse:
        problems = "; ".join(
            f"{' '.join(str(p) for p in e.get('loc', ()))}: {e.get('msg', '')}"
            for e in exc.errors()
        )
        log.warning("rejected %s %s: bad_request %s", request.method, request.url.path, problems)
        return JSONResponse({"error": "bad_request", "detail": problems}, status_code=400)

    @app.exception_handler(ApiError)
    async def _api_error(request: Request, exc: ApiError) -> JSONResponse:
        if exc.status not in (401, 404):
            log.warning("rejected %s %s: %s %s", request.method, request.url.path, exc.code, exc)
        headers = {"WWW-Authenticate": "Bearer"} if exc.status == 401 else None
        return JSONResponse(
            {"error": exc.code, "detail": exc.detail}, status_code=exc.status, headers=headers
        )

    def caller(authorization: Annotated[str | None, Header()] = None) -> str | None:
        """The client the bearer token belongs to (None when the server runs open)."""
        if not by_token:
            return None
        if authorization is None or not authorization.startswith("Bearer "):
            raise ApiError(401, "unauthorized", "missing bearer token")
        given = authorization.removeprefix("Bearer ").strip()
        for tok, client in by_token.items():
            if hmac.compare_digest(tok.encode(), given.encode()):
                return client
        raise ApiError(401, "unauthorized", "unknown token")

    Caller = Annotated[str | None, Depends(caller)]

    @app.get("/v1/health", response_model=Health)
    def health() -> Health:
        return Health(status="ok", version=coordinator.version)

    @app.get("/v1/status", response_model=Status, responses=_ERRORS)
    def status(_: Caller) -> Status:
        return Status.model_validate(coordinator.status(clock()))

    @app.get("/v1/rounds/{round_id}", response_model=RoundState, responses=_ERRORS)
    def round_state(round_id: int, _: Caller) -> RoundState:
        rec = coordinator.round_info(round_id)
        if rec is None:
            raise ApiError(404, "no_such_round", f"round {round_id} never opened")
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
        version: Annotated[int | None, Query(ge=0)] = None,
        format: Annotated[WireFormat, Query()] = "f32",
        if_none_match: Annotated[str | None, Header()] = None,
    ) -> Response:
        v = coordinator.version if version is None else version
        if v not in coordinator.model_checksums:
            raise ApiError(404, "no_such_version", f"version {v} was never published")
        if format == "f32":
            digest = coordinator.model_checksums[v]
            body: bytes | None = None
        else:
            body = f16z_cache.get(v)
            if body is None:
                body = encode_wire(
                    coordinator.model(v),
                    "f16z",
                    metadata={**coordinator.metadata, "version": str(v)},
                )
                f16z_cache[v] = body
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
        x_base_version: Annotated[int, Header(ge=0)],
        x_experience: Annotated[float, Header(gt=0)],
        idempotency_key: Annotated[str, Header(min_length=1, max_length=128)],
        x_checksum_sha256: Annotated[str, Header(pattern="^[0-9a-f]{64}$")],
        content_type: Annotated[str, Header()],
        x_round: Annotated[int | None, Header(ge=0)] = None,
    ) -> Response:
        client = x_client_id
        if who is not None and who != client:
            raise ApiError(403, "forbidden", f"the token belongs to client {who}, not {client}")
        if client not in coordinator.clients:
            raise ApiError(403, "unknown_client", f"client {client} is not registered")
        fmt = FORMAT_OF_MEDIA_TYPE.get(content_type.split(";")[0].strip())
        if fmt is None:
            raise ApiError(
                415,
                "unsupported_format",
                f"content type {content_type!r}; expected one of {list(MEDIA_TYPES.values())}",
            )
        body = await _read_limited(request, limit)
        if checksum(body) != x_checksum_sha256:
            raise ApiError(
                400,
                "checksum_mismatch",
                f"client {client}: body SHA-256 differs from X-Checksum-Sha256",
            )
        up_fmt: WireFormat = "f32" if fmt == "f32" else "f16z"

        def work() -> UploadResult:
            arrays = decode_wire(body, up_fmt, max_bytes=limit)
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
            return UploadResult(
                status=decision.status,
                client=client,
                round_id=decision.round_id,
                version=decision.version,
                staleness=decision.staleness,
            )

        try:
            result = await run_in_threadpool(work)
        except ValueError as err:
            raise _rejection(err) from err
        return JSONResponse(
            result.model_dump(), status_code=202 if result.status == "accepted" else 200
        )

    return app


def _rejection(err: ValueError) -> ApiError:
    """The HTTP answer for a refused upload."""
    table: list[tuple[type[ValueError], int, str]] = [
        (ChecksumMismatch, 400, "checksum_mismatch"),
        (TooStale, 409, "too_stale"),
        (UpdateOutOfBounds, 422, "update_out_of_bounds"),
        (MalformedWeights, 400, "malformed_weights"),
        (StaleUpdate, 409, "round_closed"),
        (NotSelected, 409, "not_selected"),
        (UnknownBaseVersion, 409, "unknown_base_version"),
        (ConflictingUpload, 409, "key_conflict"),
        (IncompatibleUpdate, 422, "incompatible_update"),
    ]
    for kind, status, code in table:
        if isinstance(err, kind):
            return ApiError(status, code, str(err))
    return ApiError(422, "invalid_update", str(err))


async def _read_limited(request: Request, limit: int) -> bytes:
    """The request body, refusing (413) more than ``limit`` bytes before reading them all."""
    declared = request.headers.get("content-length")
    if declared is not None:
        try:
            size = int(declared)
        except ValueError:
            raise ApiError(400, "bad_content_length", f"Content-Length {declared!r}") from None
        if size > limit:
            raise ApiError(413, "too_large", f"body of {size} bytes exceeds the {limit}-byte limit")
    chunks: list[bytes] = []
    total = 0
    async for chunk in request.stream():
        total += len(chunk)
        if total > limit:
            raise ApiError(413, "too_large", f"body exceeds the {limit}-byte limit")
        chunks.append(chunk)
    return b"".join(chunks)
