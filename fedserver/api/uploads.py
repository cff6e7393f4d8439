"""``POST /v1/updates``: a local update, its body in a wire format and the facts about it in
headers; 202 accepted, 200 duplicate, 4xx refused.

What a client cannot make the server do here: hold more than ``max_uploads_per_client``
uploads open (429), have more than ``max_uploads_in_flight`` bodies read or
``max_concurrent_decodes`` decoded at once (the rest wait, up to ``body_timeout_s``), send a
body larger than its model could be (413, before it is read), take longer than
``body_timeout_s`` to send it (408), or make the server inflate or widen anything before the
safetensors header matched the model."""

import asyncio
import contextlib
import hashlib
import logging
from collections.abc import AsyncIterator, Iterator
from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, FastAPI, Header, Request
from fastapi.responses import JSONResponse, Response
from starlette.concurrency import run_in_threadpool
from starlette.requests import ClientDisconnect

from fedserver.api.refusals import ApiError
from fedserver.api.schema import BINARY, ERRORS, MAX_INT, UploadResult
from fedserver.api.service import Service
from fedserver.errors import refusal_code
from fedserver.rounds import Upload
from fedserver.wire import FORMAT_OF_MEDIA_TYPE, MEDIA_TYPES, WireFormat, decode_wire

__all__ = ["add_upload_routes"]

log = logging.getLogger("fedserver")

RETRY_AFTER_S = 1
"""``Retry-After`` of a 429: seconds."""


class _Dropped(Exception):
    """The client closed the connection in the middle of its body."""

    def __init__(self, received: int) -> None:
        super().__init__(received)
        self.received = received


@dataclass(frozen=True)
class _Declared:
    """What an upload's headers say about it (validated by FastAPI)."""

    client: str
    base_version: int
    experience: float
    key: str
    checksum: str
    round_id: int | None


def add_upload_routes(app: FastAPI, svc: Service) -> None:
    """The upload endpoint; its header bounds come from ``svc.settings``."""
    Caller = Annotated[str | None, Depends(svc.caller)]

    @app.post(
        "/v1/updates",
        response_model=UploadResult,
        status_code=202,
        responses={**ERRORS, 200: {"model": UploadResult, "description": "duplicate"}},
        openapi_extra={
            "requestBody": {
                "required": True,
                "content": {m: BINARY for m in MEDIA_TYPES.values()},
            }
        },
    )
    async def upload(
        request: Request,
        who: Caller,
        x_client_id: Annotated[str, Header(min_length=1, max_length=64)],
        x_base_version: Annotated[int, Header(ge=0, le=MAX_INT)],
        x_experience: Annotated[
            float, Header(gt=0, le=svc.settings.max_experience, allow_inf_nan=False)
        ],
        idempotency_key: Annotated[str, Header(min_length=1, max_length=128)],
        x_checksum_sha256: Annotated[str, Header(pattern="^[0-9a-f]{64}$")],
        content_type: Annotated[str, Header()],
        x_round: Annotated[int | None, Header(ge=0, le=MAX_INT)] = None,
    ) -> Response:
        declared = _Declared(
            client=x_client_id,
            base_version=x_base_version,
            experience=x_experience,
            key=idempotency_key,
            checksum=x_checksum_sha256,
            round_id=x_round,
        )
        fmt = _admit(svc, who, x_client_id, content_type)
        _check_declared_length(request, svc.limit)
        with _counted_upload(svc, x_client_id):
            async with _upload_slot(svc):
                result = await _receive(svc, request, fmt, declared)
        if result is None:
            return Response(status_code=400)  # nobody is there to hear it
        return JSONResponse(
            result.model_dump(), status_code=202 if result.status == "accepted" else 200
        )


def _admit(svc: Service, who: str | None, client: str, content_type: str) -> WireFormat:
    """The wire format of an upload from ``client``, or 403 / 415."""
    if who is not None and who != client:
        raise ApiError("forbidden", f"the token belongs to client {who}, not {client}")
    if client not in svc.coordinator.clients:
        raise ApiError("unknown_client", f"client {client} is not registered")
    fmt = FORMAT_OF_MEDIA_TYPE.get(content_type.split(";")[0].strip())
    if fmt is None:
        raise ApiError(
            "unsupported_format",
            f"content type {content_type!r}; expected one of {list(MEDIA_TYPES.values())}",
        )
    return "f32" if fmt == "f32" else "f16z"


@contextlib.contextmanager
def _counted_upload(svc: Service, client: str) -> Iterator[None]:
    """One more upload of ``client`` in progress while inside; 429 past the per-client cap."""
    busy = svc.in_progress.get(client, 0)
    cap = svc.settings.max_uploads_per_client
    if busy >= cap:
        raise ApiError(
            "too_many_uploads",
            f"client {client} has {busy} uploads in progress; at most "
            f"{cap} at once (federation.server.max_uploads_per_client)",
            headers={"Retry-After": str(RETRY_AFTER_S)},
        )
    svc.in_progress[client] = busy + 1
    try:
        yield
    finally:
        left = svc.in_progress[client] - 1
        if left:
            svc.in_progress[client] = left
        else:
            del svc.in_progress[client]


@contextlib.asynccontextmanager
async def _upload_slot(svc: Service) -> AsyncIterator[None]:
    """One of ``max_uploads_in_flight`` slots while inside; 429 when none frees in time."""
    timeout_s = svc.settings.body_timeout_s
    try:
        await asyncio.wait_for(svc.slots.acquire(), timeout_s)
    except asyncio.TimeoutError:
        raise ApiError(
            "server_busy",
            f"no upload slot freed in {timeout_s:g} s "
            f"({svc.settings.max_uploads_in_flight} uploads in flight)",
            headers={"Retry-After": str(RETRY_AFTER_S)},
        ) from None
    try:
        yield
    finally:
        svc.slots.release()


async def _receive(
    svc: Service, request: Request, fmt: WireFormat, declared: _Declared
) -> UploadResult | None:
    """Read, check, decode and offer the body; None when the client left in the middle."""
    client = declared.client
    try:
        body, digest = await _read_body(request, svc.limit, svc.settings.body_timeout_s)
    except _Dropped as dropped:
        await run_in_threadpool(svc.coordinator.count_refusal, "client_disconnected")
        log.warning(
            "client %s dropped its upload after %d body bytes; nothing counted",
            client,
            dropped.received,
        )
        return None
    if digest != declared.checksum:
        raise ApiError(
            "checksum_mismatch",
            f"client {client}: body SHA-256 differs from X-Checksum-Sha256",
        )
    async with svc.decodes:
        return await run_in_threadpool(_decode_and_offer, svc, body, fmt, declared)


def _decode_and_offer(
    svc: Service, body: bytearray, fmt: WireFormat, declared: _Declared
) -> UploadResult:
    """Decode ``body`` (then free it) and offer the update to the coordinator (a thread)."""
    coordinator = svc.coordinator
    client = declared.client
    try:
        arrays = decode_wire(body, fmt, max_bytes=svc.limit, layout=coordinator.layout)
    except ValueError as err:
        raise ApiError(refusal_code(err), f"client {client}: {err}") from err
    # The decoded arrays are all that is needed now (a view still held somewhere keeps
    # the bytes, which is merely a later free).
    with contextlib.suppress(BufferError):
        body.clear()
    try:
        decision = coordinator.offer(
            Upload(
                client=client,
                arrays=arrays,
                base_version=declared.base_version,
                experience=declared.experience,
                key=declared.key,
                checksum=declared.checksum,
                round_id=declared.round_id,
            ),
            svc.clock(),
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
