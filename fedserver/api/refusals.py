"""``ApiError``, a request the server refuses, and the exception handlers that answer every
refusal (the routes' own, FastAPI's validation errors, the router's 404 and 405) as
``{"error": code, "detail": reason}`` with a code of ``errors.REFUSALS``, counted by code."""

import logging
from collections.abc import Mapping

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException

from fedserver.errors import REFUSALS
from fedserver.rounds import Coordinator

__all__ = ["ApiError", "install_refusal_handlers"]

log = logging.getLogger("fedserver")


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


def install_refusal_handlers(app: FastAPI, coordinator: Coordinator) -> None:
    """Answer ``ApiError``, validation errors and the router's own errors on ``app``."""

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
