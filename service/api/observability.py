"""Observability: request ids, structured access logs and Prometheus metrics.

``install_observability(app)`` (called by the app factory) adds:

* a pure-ASGI middleware that takes ``X-Request-ID`` from the request (when it is a sane token:
  1-128 chars of ``[A-Za-z0-9._:-]``; anything else is replaced, so nobody can inject text into our
  logs) or makes a new one, echoes it on the response, and puts it on every log record written while
  the request runs (``record.request_id``, via a context variable and a log-record factory);
* one access-log line per request on logger ``leafgrow.access`` in logfmt:
  ``method=GET route=/api/v1/plants/{plant_id} path=/api/v1/plants/ab12 status=200 duration_ms=3.1
  request_id=... farm_id=...``. Headers are never logged (no Authorization, no keys), the query string
  is never logged, and anything in the path that looks like an API key (``lg_...``) is redacted;
* ``GET /metrics`` (no key; global counts only, no tenant data) in the Prometheus text format:

  - ``leafgrow_http_request_duration_seconds{method,route,status}`` histogram, ``route`` is the route
    *template* (``/api/v1/scans/{scan_id}``), ``unmatched`` for 404s outside any route;
  - ``leafgrow_scans_processed_total{status}`` and ``leafgrow_scans_failed_total`` counters and
    ``leafgrow_scan_stage_duration_seconds{stage}`` histogram, fed by ``observe_scan`` (the pipeline
    calls it when a scan finishes);
  - ``leafgrow_scans_queue_depth{status}`` gauge (queued / processing), read from the database at
    scrape time.

Celery workers are other processes: their ``observe_scan`` calls only show up here when
``PROMETHEUS_MULTIPROC_DIR`` is set for the API and the workers (prometheus_client multiprocess mode,
which this module honours); without it, scrape the workers separately.
"""

from __future__ import annotations

import contextvars
import logging
import os
import re
import time
import uuid
from collections.abc import Iterable
from typing import Any

from fastapi import FastAPI, Request
from fastapi.responses import Response
from prometheus_client import (
    CONTENT_TYPE_LATEST,
    REGISTRY,
    CollectorRegistry,
    Histogram,
    generate_latest,
)
from prometheus_client.core import GaugeMetricFamily
from prometheus_client.registry import Collector

from service.metrics import SCANS_FAILED, SCANS_PROCESSED, STAGE_SECONDS, observe_scan  # noqa: F401

access_log = logging.getLogger("leafgrow.access")
log = logging.getLogger("leafgrow.api")

REQUEST_ID_HEADER = "X-Request-ID"
_REQUEST_ID_OK = re.compile(r"^[A-Za-z0-9._:-]{1,128}$")
_KEYLIKE = re.compile(r"lg_[A-Za-z0-9_-]{6,}")
_SCAN_STATUSES = ("done", "failed")
_QUEUE_STATUSES = ("queued", "processing")

request_id_var: contextvars.ContextVar[str | None] = contextvars.ContextVar(
    "leafgrow_request_id", default=None
)

HTTP_LATENCY = Histogram(
    "leafgrow_http_request_duration_seconds",
    "HTTP request latency by route template",
    ("method", "route", "status"),
    buckets=(0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0),
)
# --- request id on log records ---------------------------------------------------------------------

_factory_installed = False


def _install_record_factory() -> None:
    global _factory_installed
    if _factory_installed:
        return
    previous = logging.getLogRecordFactory()

    def factory(*args: Any, **kwargs: Any) -> logging.LogRecord:
        record = previous(*args, **kwargs)
        rid = request_id_var.get()
        if rid is not None and not hasattr(record, "request_id"):
            record.request_id = rid
        return record

    logging.setLogRecordFactory(factory)
    _factory_installed = True


def _route_template(scope: dict[str, Any], root_path: str = "") -> str:
    """The matched route's full template (with the router prefix), ``<mount>/{path}`` for a mounted app
    (static files), or 'unmatched'."""
    route = scope.get("route")
    tail = getattr(route, "path", None)
    if not isinstance(tail, str):
        mounted = scope.get("root_path", "")
        if isinstance(mounted, str) and len(mounted) > len(root_path) and mounted.startswith(root_path):
            return mounted[len(root_path) :] + "/{path}"
        return "unmatched"
    path = scope.get("path", "")
    if "{" in tail and ":path}" in tail:
        return tail
    # FastAPI >= 0.16x puts the router-local route in the scope: prepend the prefix the path had.
    t_parts = tail.strip("/").split("/") if tail.strip("/") else []
    p_parts = path.strip("/").split("/") if path.strip("/") else []
    if len(p_parts) < len(t_parts):
        return tail
    prefix = p_parts[: len(p_parts) - len(t_parts)]
    return "/" + "/".join([*prefix, *t_parts]) if (prefix or t_parts) else "/"


def _safe_path(path: str) -> str:
    path = _KEYLIKE.sub("lg_[redacted]", path)
    return path if len(path) <= 300 else path[:300] + "..."


class ObservabilityMiddleware:
    """Request id, access log and latency histogram; pure ASGI so streamed uploads stay streamed."""

    def __init__(self, app: Any) -> None:
        self.app = app

    async def __call__(self, scope: dict[str, Any], receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        incoming = None
        for k, v in scope.get("headers", ()):
            if k == b"x-request-id":
                incoming = v.decode("latin-1")
                break
        rid = incoming if incoming and _REQUEST_ID_OK.match(incoming) else uuid.uuid4().hex
        token = request_id_var.set(rid)
        root_path = scope.get("root_path", "")
        status = {"code": 500}
        t0 = time.perf_counter()

        async def send_wrapper(message: dict[str, Any]) -> None:
            if message["type"] == "http.response.start":
                status["code"] = int(message["status"])
                headers = [(k, v) for k, v in message.get("headers", []) if k.lower() != b"x-request-id"]
                headers.append((b"x-request-id", rid.encode("latin-1")))
                message = dict(message, headers=headers)
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            elapsed = time.perf_counter() - t0
            route = _route_template(scope, root_path)
            method = scope.get("method", "?")
            code = status["code"]
            try:
                HTTP_LATENCY.labels(method=method, route=route, status=str(code)).observe(elapsed)
            except Exception:  # noqa: BLE001
                log.exception("latency metric failed")
            farm_id = None
            state = scope.get("state")
            if isinstance(state, dict):
                farm_id = state.get("farm_id")
            client = scope.get("client") or ("-", 0)
            access_log.info(
                "method=%s route=%s path=%s status=%d duration_ms=%.1f request_id=%s farm_id=%s client=%s",
                method, route, _safe_path(scope.get("path", "")), code, elapsed * 1000.0, rid, farm_id or "-",
                client[0],
                extra={"farm_id": farm_id} if farm_id else None,
            )  # fmt: skip
            request_id_var.reset(token)


# --- queue depth, read at scrape time --------------------------------------------------------------


class QueueDepthCollector(Collector):
    def __init__(self, database_url: str) -> None:
        self.database_url = database_url

    def collect(self) -> Iterable[GaugeMetricFamily]:
        from sqlalchemy import func, select

        from service.db.models import Scan
        from service.db.session import get_engine

        g = GaugeMetricFamily(
            "leafgrow_scans_queue_depth", "scans waiting or being processed", labels=["status"]
        )
        counts = dict.fromkeys(_QUEUE_STATUSES, 0)
        up = GaugeMetricFamily("leafgrow_metrics_database_up", "1 when the queue depth could be read")
        try:
            with get_engine(self.database_url).connect() as conn:
                rows = conn.execute(
                    select(Scan.status, func.count())
                    .where(Scan.status.in_(_QUEUE_STATUSES))
                    .group_by(Scan.status)
                ).all()
            for st, n in rows:
                counts[str(st)] = int(n)
            up.add_metric([], 1.0)
        except Exception as exc:  # noqa: BLE001
            log.warning("metrics: cannot read queue depth: %s", type(exc).__name__)
            up.add_metric([], 0.0)
            yield up
            return
        for st, n in counts.items():
            g.add_metric([st], float(n))
        yield g
        yield up


def _global_registry() -> CollectorRegistry:
    if os.environ.get("PROMETHEUS_MULTIPROC_DIR"):
        from prometheus_client import multiprocess

        reg = CollectorRegistry()
        multiprocess.MultiProcessCollector(reg)
        return reg
    return REGISTRY


def install_observability(app: FastAPI) -> None:
    """Add the request-id / access-log / latency middleware and the ``GET /metrics`` endpoint."""
    _install_record_factory()
    app.add_middleware(ObservabilityMiddleware)
    local = CollectorRegistry(auto_describe=False)
    state = getattr(app.state, "leafgrow", None)
    if state is not None:
        local.register(QueueDepthCollector(state.settings.resolved_database_url))

    @app.get(
        "/metrics",
        tags=["health"],
        response_class=Response,
        responses={200: {"description": "Prometheus text format", "content": {"text/plain": {}}}},
    )
    def metrics(request: Request) -> Response:
        """Prometheus metrics (no key needed; global counts only, no farm data)."""
        body = generate_latest(_global_registry()) + generate_latest(local)
        return Response(body, media_type=CONTENT_TYPE_LATEST)


__all__ = ["install_observability", "observe_scan", "request_id_var", "ObservabilityMiddleware"]
