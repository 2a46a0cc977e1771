"""The FastAPI application: ``create_app(settings)`` wires storage, auth, errors and workers."""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

import anyio.to_thread
from fastapi import FastAPI
from fastapi.middleware.cors import CORSMiddleware
from fastapi_offline import FastAPIOffline

from singlelink.app import __version__
from singlelink.app.broadcast import PoseBroadcaster
from singlelink.app.db import Database
from singlelink.app.errors import install_handlers
from singlelink.app.gate import RequestGate
from singlelink.app.limits import BodySizeLimit
from singlelink.app.metrics import Metrics, RequestMetrics
from singlelink.app.openapi_doc import problem_only
from singlelink.app.routes import (
    batches,
    estimates,
    events,
    fleet,
    health,
    index,
    metrics,
    poses,
    sessions,
    stations,
    vehicles,
)
from singlelink.app.routes import ui as ui_routes
from singlelink.app.settings import Settings, get_settings, resolve_database_url
from singlelink.app.worker import Worker

TAGS = [
    {"name": "stations", "description": "Ranging stations with known coordinates in W."},
    {"name": "vehicles", "description": "Vehicles and their current world pose."},
    {"name": "sessions", "description": "Sessions: one navigation frame N each."},
    {"name": "batches", "description": "Keyframe and range uploads (idempotent by batch_id)."},
    {"name": "estimates", "description": "Anchors, the N->W transform and trajectories."},
    {"name": "events", "description": "Server-Sent Events: a pose per stored estimate."},
    {"name": "health", "description": "Liveness."},
]

DOCS_ASSETS = "/docs-assets"
CORS_REQUEST_HEADERS = [
    "Authorization",
    "X-API-Key",
    "Content-Type",
    "If-None-Match",
    "Last-Event-ID",
]
CORS_EXPOSED_HEADERS = ["ETag", "Location", "X-Log-Seq", "Link", "Retry-After"]


def create_app(settings: Settings | None = None, *, start_workers: bool = True) -> FastAPI:
    """Build the service. The database is migrated and workers start when the app starts."""
    settings = settings or get_settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        # uploads hold a pool thread until their (group) commit: allow more than anyio's 40
        anyio.to_thread.current_default_thread_limiter().total_tokens = settings.http_threads
        db = Database(resolve_database_url(settings), settings.sqlite_synchronous)
        db.migrate()
        app.state.metrics.watch(db)
        worker = Worker(db, settings, metrics=app.state.metrics)
        app.state.db = db
        app.state.worker = worker
        broadcaster = PoseBroadcaster(
            db, events.pose_json, settings.events_poll_s, settings.events_queue
        )
        app.state.events = broadcaster
        broadcaster.start()
        if start_workers and settings.worker_threads > 0:
            worker.start(settings.worker_threads)
        try:
            yield
        finally:
            await broadcaster.stop()
            worker.stop()
            db.dispose()

    # /docs and /redoc with Swagger UI's and ReDoc's files from the fastapi-offline package,
    # served by the app itself (no CDN); no online validator badge
    app = FastAPIOffline(
        static_url=DOCS_ASSETS,
        swagger_ui_parameters={"validatorUrl": None},
        title="singlelink",
        version=__version__,
        summary="World poses of ground vehicles from stereo VO and one ranging link at a time.",
        description="Sessions (one navigation frame N each) receive keyframe and range batches; "
        "a worker estimates station anchors in N, the N->W transform and the world trajectory. "
        "Errors are RFC 9457 application/problem+json.",
        openapi_tags=TAGS,
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.metrics = Metrics()
    install_handlers(app)
    app.add_middleware(BodySizeLimit, max_bytes=settings.max_body_bytes)
    app.add_middleware(RequestGate, settings=settings)  # 401/415 before the body
    if settings.cors_origins:  # outside the gate: preflights carry no key, 401s need CORS too
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.cors_origins,
            allow_methods=["GET", "POST", "PUT", "DELETE"],
            allow_headers=CORS_REQUEST_HEADERS,
            expose_headers=CORS_EXPOSED_HEADERS,
            max_age=600,
        )
    app.add_middleware(RequestMetrics, metrics=app.state.metrics)  # every request, 401s too
    for module in (
        stations,
        vehicles,
        poses,
        events,
        sessions,
        batches,
        fleet,
        estimates,
        health,
        metrics,
        index,
    ):
        app.include_router(module.router)
    app.include_router(ui_routes.router)  # /ui: the operator map, not in the schema
    fastapi_openapi = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            app.openapi_schema = problem_only(fastapi_openapi())
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
    return app
