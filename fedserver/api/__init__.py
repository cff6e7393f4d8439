"""The pieces of the HTTP service that ``fedserver.app.create_app`` assembles, one concern a
module (the endpoints themselves are listed in ``fedserver.app``):

- ``schema``: the response bodies and shared OpenAPI fragments.
- ``refusals``: ``ApiError`` and the handlers that turn every refusal into
  ``{"error": code, "detail": reason}``.
- ``service``: ``Service``, what the routes share (coordinator, limits, tokens, counters).
- ``status``: ``GET /v1/health``, ``/v1/status`` and ``/v1/rounds/{round_id}``.
- ``model``: ``GET /v1/model`` and its cache of f16z bodies.
- ``uploads``: ``POST /v1/updates``, with the limits on what a client can make it do.
- ``metrics``: ``GET /metrics``, the counters as Prometheus text.

Each route module adds its routes to the app (``add_*_routes(app, svc)``) rather than
including an ``APIRouter``, so the app holds the same route objects, in the same order, as
when one function built them all. None has ``from __future__ import annotations``: FastAPI
reads the handlers' annotations at run time, and they name aliases local to those functions.
"""
