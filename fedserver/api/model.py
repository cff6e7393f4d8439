"""``GET /v1/model``: the global model in a wire format, with ``ETag`` and
``If-None-Match``; f16z bodies of the newest versions asked for are kept."""

from typing import Annotated

from fastapi import Depends, FastAPI, Header, Query
from fastapi.responses import Response

from fedserver.api.refusals import ApiError
from fedserver.api.schema import BINARY, ERRORS, MAX_INT
from fedserver.api.service import Service
from fedserver.codec import checksum
from fedserver.wire import MEDIA_TYPES, WireFormat, encode_wire

__all__ = ["F16Z_CACHE_VERSIONS", "add_model_routes"]

F16Z_CACHE_VERSIONS = 4
"""f16z bodies kept for GET /v1/model?format=f16z (the newest versions asked for)."""


def _f16z_body(svc: Service, v: int) -> bytes:
    """Version ``v`` as f16z, from the cache or encoded (and cached)."""
    with svc.f16z_lock:
        body = svc.f16z_cache.get(v)
        if body is not None:
            svc.f16z_cache.move_to_end(v)
            return body
    coordinator = svc.coordinator
    body = encode_wire(
        coordinator.model(v), "f16z", metadata={**coordinator.metadata, "version": str(v)}
    )
    with svc.f16z_lock:
        svc.f16z_cache[v] = body
        while len(svc.f16z_cache) > F16Z_CACHE_VERSIONS:
            svc.f16z_cache.popitem(last=False)
    return body


def add_model_routes(app: FastAPI, svc: Service) -> None:
    """The global model, the current version or an older one."""
    coordinator = svc.coordinator
    Caller = Annotated[str | None, Depends(svc.caller)]

    @app.get(
        "/v1/model",
        responses={
            **ERRORS,
            200: {
                "content": {m: BINARY for m in MEDIA_TYPES.values()},
                "description": "The model body; headers X-Model-Version, ETag, X-Checksum-Sha256.",
            },
            304: {"description": "If-None-Match matched: the client has this body already."},
        },
        response_class=Response,
    )
    def model(
        _: Caller,
        version: Annotated[int | None, Query(ge=0, le=MAX_INT)] = None,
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
            body = _f16z_body(svc, v)
            digest = checksum(body)
        headers = {"ETag": f'"{digest}"', "X-Model-Version": str(v), "X-Checksum-Sha256": digest}
        if if_none_match is not None and f'"{digest}"' in [
            t.strip() for t in if_none_match.split(",")
        ]:
            return Response(status_code=304, headers=headers)
        if body is None:
            body = coordinator.store.model_path(v).read_bytes()
        return Response(body, media_type=MEDIA_TYPES[format], headers=headers)
