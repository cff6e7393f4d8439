"""The response bodies of the HTTP service and the OpenAPI fragments its routes share (the
models' names and fields make the OpenAPI description's schemas)."""

from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from fedserver.errors import REFUSALS

__all__ = [
    "BINARY",
    "ERRORS",
    "MAX_INT",
    "ErrorBody",
    "Health",
    "RoundState",
    "Status",
    "UploadResult",
]

MAX_INT = 2**63 - 1
"""Largest version or round number (SQLite's INTEGER)."""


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
    deadline: float = Field(
        description="Unix time, seconds: when the round closes unless every selected client "
        "uploads first (an open round's counts from its first upload with "
        "round_deadline_from first_upload; a closed round's is the one it opened with)."
    )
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


BINARY: dict[str, Any] = {}
"""OpenAPI 3.1 describes a raw binary body by its media type with no schema."""


def _error_responses() -> dict[int | str, dict[str, Any]]:
    by_status: dict[int, list[str]] = {}
    for code, (status, _) in REFUSALS.items():
        by_status.setdefault(status, []).append(code)
    return {
        status: {"model": ErrorBody, "description": ", ".join(codes)}
        for status, codes in sorted(by_status.items())
    }


ERRORS = _error_responses()
"""The refusals' statuses for a route's ``responses``: each with its codes and ``ErrorBody``."""
