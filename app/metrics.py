"""Prometheus metrics (``prometheus-client``), one registry per app or worker process.

Requests by route template, method and status (a counter, and a histogram of the seconds until
the response starts: a stream's duration is not its latency); batches and rows accepted by kind;
the estimate lag (a stored batch to the stored estimate that first includes it, observed by the
worker that stores it); the sessions waiting for an estimate (read from the database at each
scrape, so it counts every worker's sessions); the workers' busy seconds.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Histogram, generate_latest
from prometheus_client.core import GaugeMetricFamily
from prometheus_client.registry import Collector
from sqlalchemy import func, select

from singlelink.app import models as m
from singlelink.app.db import Database

CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"
UNMATCHED = "<unmatched>"  # requests that reached no route (404, or refused before routing)
LAG_BUCKETS = (0.05, 0.1, 0.25, 0.5, 1.0, 2.0, 5.0, 10.0, 30.0, 60.0, 300.0, float("inf"))


class _Waiting(Collector):
    """``singlelink_sessions_waiting``: sessions whose log is newer than their estimate."""

    def __init__(self, db: Database | None) -> None:
        self.db = db

    def collect(self) -> Iterator[GaugeMetricFamily]:
        gauge = GaugeMetricFamily(
            "singlelink_sessions_waiting",
            "Sessions with log entries newer than their stored estimate.",
        )
        if self.db is not None:
            q = select(func.count()).where(m.Session.estimated_seq < m.Session.log_seq)
            with self.db.read() as s:
                gauge.add_metric([], float(s.scalar(q) or 0))
        yield gauge


class Metrics:
    """The metrics of one process (an app, or a ``singlelink worker`` process)."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.requests = Counter(
            "singlelink_http_requests",
            "HTTP requests by route template, method and status.",
            ["route", "method", "status"],
            registry=r,
        )
        self.latency = Histogram(
            "singlelink_http_request_duration_seconds",
            "Seconds from a request to the start of its response, by route template.",
            ["route", "method"],
            registry=r,
        )
        self.batches = Counter(
            "singlelink_batches_accepted",
            "Batches stored (not replays), by kind.",
            ["kind"],
            registry=r,
        )
        self.rows = Counter(
            "singlelink_rows_accepted",
            "Keyframes, frames or ranges stored (not duplicates), by kind of batch.",
            ["kind"],
            registry=r,
        )
        self.lag = Histogram(
            "singlelink_estimate_lag_seconds",
            "Seconds from a batch being stored to the stored estimate that first includes it.",
            buckets=LAG_BUCKETS,
            registry=r,
        )
        self.busy = Counter(
            "singlelink_worker_busy_seconds",
            "Seconds the estimation workers of this process spent leasing, solving, storing.",
            registry=r,
        )
        self._waiting = _Waiting(None)
        r.register(self._waiting)

    def watch(self, db: Database) -> None:
        """Count the sessions waiting in ``db`` at each scrape."""
        self._waiting.db = db

    def text(self) -> bytes:
        return generate_latest(self.registry)


class RequestMetrics:
    """ASGI middleware counting each HTTP request under its route template."""

    def __init__(self, app: Any, metrics: Metrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = time.perf_counter()
        status = [500]
        timed = [False]

        async def send_wrapper(message: Any) -> None:
            if message["type"] == "http.response.start":
                status[0] = int(message["status"])
                timed[0] = True
                self._observe(scope, time.perf_counter() - started)
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            if not timed[0]:
                self._observe(scope, time.perf_counter() - started)
            route = _template(scope)
            self.metrics.requests.labels(route, scope["method"], str(status[0])).inc()

    def _observe(self, scope: Any, seconds: float) -> None:
        self.metrics.latency.labels(_template(scope), scope["method"]).observe(seconds)


def _template(scope: Any) -> str:
    route = scope.get("route")
    path = getattr(route, "path_format", None) or getattr(route, "path", None)
    return str(path) if path else UNMATCHED
