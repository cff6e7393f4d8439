"""``GET /v1/health`` (no token), ``GET /v1/status`` and ``GET /v1/rounds/{round_id}``."""

from typing import Annotated

from fastapi import Depends, FastAPI, Path

from fedserver.api.refusals import ApiError
from fedserver.api.schema import ERRORS, MAX_INT, Health, RoundState, Status
from fedserver.api.service import Service

__all__ = ["add_status_routes"]


def add_status_routes(app: FastAPI, svc: Service) -> None:
    """Liveness, the service's state and one round's record."""
    coordinator = svc.coordinator
    Caller = Annotated[str | None, Depends(svc.caller)]

    @app.get("/v1/health", response_model=Health)
    def health() -> Health:
        return Health(status="ok", version=coordinator.version)

    @app.get("/v1/status", response_model=Status, responses=ERRORS)
    def status(_: Caller) -> Status:
        return Status.model_validate(coordinator.status(svc.clock()))

    @app.get("/v1/rounds/{round_id}", response_model=RoundState, responses=ERRORS)
    def round_state(round_id: Annotated[int, Path(ge=0, le=MAX_INT)], _: Caller) -> RoundState:
        rec = coordinator.round_info(round_id)
        if rec is None:
            raise ApiError("no_such_round", f"round {round_id} never opened")
        if rec.status == "open":
            current = coordinator.status(svc.clock())["round"]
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
