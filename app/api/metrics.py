"""Prometheus metrics: request counts and latencies per route template, and registry sizes at scrape time.

Uses prometheus_client with one registry per app, so several apps in one process (tests) do not clash.
"""

from __future__ import annotations

import time
from collections.abc import Iterator

from prometheus_client import CollectorRegistry, Counter, Histogram
from prometheus_client.core import GaugeMetricFamily
from prometheus_client.registry import Collector
from sqlalchemy import func, select
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.registry.db import Database
from app.registry.models import JOB_STATES, AssemblyObjectRow, Controller, Job


class RegistryCollector(Collector):
    """Objects, controllers and jobs per state, counted when Prometheus scrapes."""

    def __init__(self, db: Database):
        self.db = db

    def collect(self) -> Iterator[GaugeMetricFamily]:
        with self.db.session() as s:
            jobs = {k: v for k, v in s.execute(select(Job.state, func.count()).group_by(Job.state))}
            n_obj = s.scalar(select(func.count()).select_from(AssemblyObjectRow)) or 0
            n_ctrl = {k: v for k, v in s.execute(select(Controller.kind, func.count()).group_by(Controller.kind))}
        g = GaugeMetricFamily("refit_jobs", "Jobs by state.", labels=["state"])
        for st in JOB_STATES:
            g.add_metric([st], jobs.get(st, 0))
        yield g
        yield GaugeMetricFamily("refit_objects", "Stored assembly objects.", value=n_obj)
        c = GaugeMetricFamily("refit_controllers", "Controllers by kind.", labels=["kind"])
        for kind in ("source", "reconfigured"):
            c.add_metric([kind], n_ctrl.get(kind, 0))
        yield c


class Metrics:
    def __init__(self, db: Database):
        self.registry = CollectorRegistry()
        self.requests = Counter("refit_http_requests", "HTTP requests.", ["method", "route", "status"], registry=self.registry)
        self.latency = Histogram(
            "refit_http_request_duration_seconds", "Request latency.", ["method", "route"], registry=self.registry,
            buckets=(0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10),
        )
        self.registry.register(RegistryCollector(db))


class MetricsMiddleware:
    """Counts every HTTP request by its route template (not the raw path, to bound the label set)."""

    def __init__(self, app: ASGIApp, metrics: Metrics):
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status = 500

        async def send_status(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_status)
        finally:
            matched = scope.get("route")  # path_format: the template without convertors ({object_id}, not {object_id:int})
            route = getattr(matched, "path_format", None) or getattr(matched, "path", "unmatched")
            self.metrics.requests.labels(scope["method"], route, str(status)).inc()
            self.metrics.latency.labels(scope["method"], route).observe(time.perf_counter() - start)
