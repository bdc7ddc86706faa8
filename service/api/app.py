"""The FastAPI application: ``create_app(settings)``; ``uvicorn service.api.app:app`` for the default."""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI

from service.adapters.storage import make_storage
from service.api.deps import AppState
from service.api.errors import document_errors, install_error_handlers
from service.api.limits import install_body_limits
from service.api.observability import install_observability
from service.api.ratelimit import make_rate_limiter
from service.api.routers import alerts, growth, health, overlay, plants, scans, webhooks
from service.config import Settings, get_settings
from service.usecases.tasks import get_dispatcher, shutdown_dispatcher
from service.web import mount_dashboard

log = logging.getLogger("leafgrow.api")
API_PREFIX = "/api/v1"


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or get_settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        from service.usecases.maintenance import Sweeper

        # Every mode runs the light sweeper (at start, then every LEAFGROW_SWEEP_INTERVAL_S): scans whose
        # worker died and queued scans whose enqueue failed (broker down) are sent again. The embedded
        # pool's queue was in memory, so there everything still queued is sent again at start.
        sweeper = Sweeper(settings, first_older_than_s=None if settings.broker_url else 0).start()
        try:
            yield
        finally:
            sweeper.stop()
            shutdown_dispatcher(settings)  # graceful: finish running tasks

    app = FastAPI(
        title="leafgrow",
        version="0.1.0",
        summary="3D leaf growth monitoring for greenhouse crops",
        lifespan=lifespan,
        docs_url="/docs",
    )
    app.state.leafgrow = AppState(
        settings=settings,
        storage=make_storage(settings),
        dispatcher=get_dispatcher(settings),
        rate_limiter=make_rate_limiter(settings.rate_limit_url or settings.broker_url),
    )
    install_error_handlers(app)
    document_errors(app)
    install_body_limits(app, settings)  # inside the observability layer: a 413 is logged too
    install_observability(app)
    app.include_router(health.router)
    for r in (plants.router, scans.router, growth.router, alerts.router, webhooks.router, overlay.router):
        app.include_router(r, prefix=API_PREFIX)
    mount_dashboard(app)
    return app


def __getattr__(name: str) -> object:
    if name == "app":  # `uvicorn service.api.app:app`
        return create_app()
    raise AttributeError(name)
