"""The FastAPI app: state, lifespan, error handlers, routes and middleware wired together.

    app = create_app(Settings(model_store="/models", model="lmo@production"))

The model loads in a background task, so /healthz answers at once and /readyz turns 200 when
the first version is verified, loaded and warmed up. The routes live in `service.routes` (probes, model) and `service.estimate_route` (POST /estimate);
the request path is told in docs/ARCHITECTURE.md ("One request").
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import AsyncIterator

import torch
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import Response
from starlette.exceptions import HTTPException as StarletteHTTPException

from model_store import ModelStore
from service import __version__, estimate_route, routes
from service.admin import AdminGuard
from service.engine import Engine
from service.errors import ApiError, error_body
from service.loader import resolve_device
from service.logging import log_fields
from service.metrics import ServiceMetrics
from service.middleware import BodyLimitMiddleware, RequestContextMiddleware
from service.reloader import Reloader
from service.routes import ServiceState
from service.settings import Settings, admin_token

__all__ = ["create_app"]

log = logging.getLogger("service.app")


def create_app(settings: Settings | None = None, store: ModelStore | None = None) -> FastAPI:
    """Build the service app; the model loads when the app's lifespan starts."""
    settings = settings or Settings()
    store = store or ModelStore(settings.model_store)
    metrics = ServiceMetrics()
    engine = Engine(settings, metrics)
    device = resolve_device(settings.device)  # fail at start, not at the first request
    admin = AdminGuard(admin_token(settings))  # an unreadable token file fails at start too
    reloader = Reloader(store, settings, engine, device)

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        if settings.cpu_threads:
            torch.set_num_threads(settings.cpu_threads)
        engine.start()
        watcher = asyncio.create_task(reloader.run(), name="pose-reloader")
        log.info(
            "service started",
            extra=log_fields(model=settings.model, store=str(store.root), device=str(device), version=__version__),
        )
        try:
            yield
        finally:
            watcher.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await watcher
            await engine.stop()
            log.info("service stopped")

    app = FastAPI(
        title="FCGF6D pose service",
        version=__version__,
        description="6D object poses from one RGB-D frame. Units: mm, camera x right, y down, z forward.",
        lifespan=lifespan,
        # A trailing slash is a 404 naming the endpoint, not a 307 to follow (POST /v1/reload/).
        redirect_slashes=False,
    )
    app.state.service = ServiceState(settings, store, metrics, engine, reloader, admin)
    app.state.settings, app.state.store, app.state.metrics = settings, store, metrics
    app.state.engine, app.state.reloader = engine, reloader
    _error_handlers(app)
    app.include_router(routes.router)
    app.include_router(estimate_route.router)
    # Outermost last: the request context (ids, logs, metrics) wraps the body limit.
    app.add_middleware(
        BodyLimitMiddleware,
        max_bytes=settings.max_body_bytes,
        idle_timeout_s=settings.body_chunk_timeout_s,
        total_timeout_s=settings.upload_timeout_s,
        max_header_bytes=settings.max_header_bytes,
    )
    app.add_middleware(
        RequestContextMiddleware,
        metrics=metrics,
        model_version=lambda: engine.model.version if engine.model is not None else None,
    )
    return app


def _error_handlers(app: FastAPI) -> None:
    """Every error as the API's JSON body (docs/service.md, "Errors")."""

    @app.exception_handler(ApiError)
    async def _api_error(request: Request, exc: ApiError) -> Response:
        return Response(exc.body(), status_code=exc.status, headers=exc.headers, media_type="application/json")

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, exc: RequestValidationError) -> Response:
        problems = "; ".join(f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in exc.errors())
        return Response(error_body("invalid_request", problems), status_code=422, media_type="application/json")

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> Response:
        codes = {404: "not_found", 405: "method_not_allowed"}
        message = {404: f"no endpoint {request.method} {request.url.path}; see /docs"}.get(exc.status_code, str(exc.detail))
        return Response(
            error_body(codes.get(exc.status_code, "http_error"), message),
            status_code=exc.status_code,
            headers=getattr(exc, "headers", None),
            media_type="application/json",
        )

    @app.exception_handler(Exception)
    async def _internal_error(request: Request, exc: Exception) -> Response:
        request_id = getattr(request.state, "request_id", "?")
        log.error("unhandled error", exc_info=exc, extra=log_fields(request_id=request_id, path=request.url.path))
        body = error_body("internal_error", f"the server failed to answer; report request id {request_id}")
        return Response(body, status_code=500, media_type="application/json")
