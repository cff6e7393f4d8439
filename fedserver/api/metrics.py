"""``GET /metrics`` (no token): the coordinator's counters and gauges as Prometheus text,
read at every scrape."""

import time
from collections.abc import Iterator, Mapping

from fastapi import FastAPI
from fastapi.responses import Response
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric

from fedserver.api.schema import BINARY
from fedserver.api.service import Service
from fedserver.errors import REFUSALS
from fedserver.rounds import Coordinator

__all__ = ["add_metrics_routes"]


def add_metrics_routes(app: FastAPI, svc: Service) -> None:
    """The scrape endpoint over its own registry (one per app)."""
    registry = CollectorRegistry(auto_describe=True)
    registry.register(_Metrics(svc.coordinator, svc.in_progress))

    @app.get(
        "/metrics",
        response_class=Response,
        responses={200: {"content": {CONTENT_TYPE_LATEST: BINARY}, "description": "Prometheus"}},
    )
    def metrics() -> Response:
        return Response(generate_latest(registry), media_type=CONTENT_TYPE_LATEST)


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
