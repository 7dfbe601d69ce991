"""The FastAPI app: routes of API.md, JSON errors everywhere, lifespan that loads the model.

    app = create_app(Settings(model_store="/models", model="lmo@production"))

The model loads in a background task, so /healthz answers at once and /readyz turns 200 when
the first version is verified, loaded and warmed up.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import threading
from collections.abc import AsyncIterator

import numpy as np
import torch
from fastapi import FastAPI, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import Response
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect

from fcgf6d.frames import Cancelled
from model_store import ModelStore
from service import __version__
from service.admin import AdminGuard
from service.cost import Admission
from service.decode import decode_estimate
from service.engine import Engine, EstimateOutcome
from service.errors import ApiError, error_body, overloaded
from service.loader import LoadedModel, resolve_device
from service.logging import log_fields
from service.metrics import CONTENT_TYPE_LATEST, ServiceMetrics
from service.middleware import BodyLimitMiddleware, RequestContextMiddleware
from service.multipart import FormPart, is_multipart, read_multipart
from service.reloader import Reloader
from service.schemas import (
    ErrorResponse,
    EstimateResponse,
    HealthResponse,
    ImageInfo,
    ModelInfo,
    ModelRef,
    ObjectInfo,
    ObjectPoints,
    ObjectsResponse,
    Pose,
    ReadyResponse,
    ReloadResponse,
    ReloadStatus,
    Timings,
)
from service.settings import Settings, admin_token

__all__ = ["create_app"]

log = logging.getLogger("service.app")

ERRORS = {status: {"model": ErrorResponse} for status in (400, 408, 413, 415, 422, 503)}
ADMIN_ERRORS = {status: {"model": ErrorResponse} for status in (401, 403, 415)}
ESTIMATE_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["rgb", "depth", "intrinsics"],
                    "properties": {
                        "rgb": {"type": "string", "format": "binary", "description": "PNG or JPEG, H x W x 3, 8-bit"},
                        "depth": {"type": "string", "format": "binary", "description": "16-bit PNG, 0 = none"},
                        "intrinsics": {"type": "string", "description": '{"fx","fy","cx","cy"} or {"K": 3x3}'},
                        "depth_scale": {"type": "number", "default": 1.0, "description": "mm per depth unit"},
                        "objects": {"type": "string", "description": "JSON list of ids or names"},
                        "detections": {"type": "string", "description": 'JSON [{"object_id", "bbox": [x,y,w,h]}]'},
                        "max_instances": {"type": "integer", "default": 1, "minimum": 1},
                        "min_confidence": {"type": "number", "default": 0.0, "minimum": 0, "maximum": 1},
                        "refine": {"type": "boolean", "default": False},
                    },
                }
            }
        },
    }
}


def _model_ref(model: LoadedModel) -> ModelRef:
    return ModelRef(name=model.name, version=model.version)


def _poses(outcome: EstimateOutcome) -> tuple[list[Pose], list[int]]:
    poses, not_found = [], set(outcome.not_found)
    for p in outcome.poses:
        R, t = np.asarray(p.R, np.float64), np.asarray(p.t, np.float64)
        if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
            log.warning("dropping a non-finite pose", extra=log_fields(object_id=p.object_id))
            not_found.add(p.object_id)
            continue
        confidence = float(p.confidence) if math.isfinite(p.confidence) else 0.0
        poses.append(
            Pose(
                object_id=p.object_id,
                object_name=p.object_name,
                instance=p.instance,
                R=R.tolist(),
                t=t.tolist(),
                confidence=min(1.0, max(0.0, confidence)),
                inliers=int(p.inliers),
            )
        )
    found = {p.object_id for p in poses}
    return poses, sorted(not_found - found)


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
    app.state.settings, app.state.store, app.state.metrics = settings, store, metrics
    app.state.engine, app.state.reloader = engine, reloader

    # ------------------------------------------------------------------ errors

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

    # ------------------------------------------------------------------ routes

    @app.api_route("/healthz", response_model=HealthResponse, tags=["probes"], methods=["GET", "HEAD"])
    async def healthz() -> HealthResponse:
        return HealthResponse(status="ok")

    @app.api_route(
        "/readyz", response_model=ReadyResponse, responses={503: {"model": ErrorResponse}}, tags=["probes"], methods=["GET", "HEAD"]
    )
    async def readyz() -> ReadyResponse:
        model = engine.require_model()
        last = reloader.last
        status = ReloadStatus(result=last.result, message=last.public, at=last.at) if last is not None else None
        return ReadyResponse(ready=True, model=_model_ref(model), calibrated=model.calibrated, reload=status)

    @app.api_route("/metrics", tags=["probes"], response_class=Response, methods=["GET", "HEAD"])
    async def metrics_endpoint() -> Response:
        return Response(metrics.render(), media_type=CONTENT_TYPE_LATEST)

    @app.get("/v1/model", response_model=ModelInfo, responses={503: {"model": ErrorResponse}}, tags=["model"])
    async def model_info() -> ModelInfo:
        model = engine.require_model()
        manifest = model.manifest
        return ModelInfo(
            name=model.name,
            version=model.version,
            ref=model.ref,
            created_at=manifest.get("created_at"),
            config=manifest.get("config") or {},
            metrics=manifest.get("metrics") or {},
            device=str(model.bundle.device),
            preprocess=model.bundle.preprocess.model_dump(mode="json"),
            network=model.bundle.network.model_dump(mode="json"),
            confidence=manifest.get("confidence"),
            calibrated=model.calibrated,
            loaded_at=model.loaded_at,
            load_ms=round(model.load_ms, 1),
        )

    @app.get("/v1/objects", response_model=ObjectsResponse, responses={503: {"model": ErrorResponse}}, tags=["model"])
    async def objects() -> ObjectsResponse:
        model = engine.require_model()
        entries = sorted(model.bundle.objects.values(), key=lambda e: e.id)
        return ObjectsResponse(
            objects=[
                ObjectInfo(id=e.id, name=e.name, diameter_mm=e.diameter_mm, symmetric=e.symmetric, num_points=len(e.points_mm))
                for e in entries
            ]
        )

    @app.get(
        "/v1/objects/{object_ref}/points",
        response_model=ObjectPoints,
        responses={404: {"model": ErrorResponse}, 503: {"model": ErrorResponse}},
        tags=["model"],
    )
    async def object_points(object_ref: str, max_points: int = Query(512, ge=1, le=20_000)) -> ObjectPoints:
        """A deterministic, evenly spaced subsample of the object's cached model points (mm)."""
        model = engine.require_model()
        try:
            entry = model.bundle.object_by_ref(object_ref)
        except KeyError as exc:
            raise ApiError(404, "unknown_object", str(exc.args[0])) from None
        points = entry.points_mm.detach().cpu().numpy()
        index = np.unique(np.linspace(0, len(points) - 1, min(max_points, len(points))).astype(np.int64))
        return ObjectPoints(id=entry.id, name=entry.name, diameter_mm=entry.diameter_mm, points_mm=np.round(points[index], 2).tolist())

    @app.post("/v1/reload", response_model=ReloadResponse, responses=ADMIN_ERRORS, tags=["model"])
    async def reload(request: Request) -> ReloadResponse:
        """Check the model store now (also retries a refused version once). Admin: needs
        `Authorization: Bearer <POSE_ADMIN_TOKEN>`; 403 when no token is configured."""
        admin.check(request)
        outcome = await reloader.check(force=True)
        model = engine.model
        return ReloadResponse(result=outcome.result, message=outcome.message, model=_model_ref(model) if model is not None else None)

    @app.post(
        "/estimate",
        response_model=EstimateResponse,
        response_model_exclude_none=True,
        responses=ERRORS,
        openapi_extra=ESTIMATE_BODY,
        tags=["poses"],
    )
    async def estimate(request: Request) -> EstimateResponse:
        """Poses of the requested objects in one RGB-D frame (multipart/form-data, see API.md)."""
        content_type = request.headers.get("content-type")
        if not is_multipart(content_type):
            raise ApiError(
                415,
                "unsupported_media_type",
                f"POST /estimate takes multipart/form-data, got {content_type or 'no Content-Type'}; "
                "send rgb, depth and intrinsics as form parts (curl -F rgb=@rgb.png -F depth=@depth.png ...)",
            )
        if engine.model is None:
            metrics.rejected.labels(reason="not_ready").inc()
            engine.require_model()
        # The body is read in an upload slot, before admission: a slow uploader holds a socket
        # and an upload slot (bounded, timed per chunk), never one of the `queue_size` workers.
        # When no admission slot is free now, refuse before reading the body: shedding is cheap.
        engine.check_capacity()
        with engine.upload_slot():
            try:  # BodyLimitMiddleware bounds its size and pace (408 body_timeout)
                parts = await read_multipart(request.stream(), content_type)
            except ClientDisconnect:
                raise ApiError(400, "client_disconnected", "the client closed the connection before sending the whole body") from None
        with engine.admit():
            cancel = threading.Event()  # set when this request is given up: its work stops
            watcher = asyncio.create_task(_watch_disconnect(request, cancel), name="pose-disconnect")
            try:
                return await asyncio.wait_for(_answer(parts, cancel), settings.request_timeout_s)
            except asyncio.TimeoutError:
                metrics.rejected.labels(reason="request_timeout").inc()
                raise overloaded(
                    f"the request did not finish within {settings.request_timeout_s} s (server busy); retry later",
                    engine.retry_after_s(),
                    code="request_timeout",
                ) from None
            except Cancelled:  # the client left; nobody reads this answer
                raise ApiError(400, "client_disconnected", "the client closed the connection before the answer") from None
            finally:
                cancel.set()
                watcher.cancel()

    async def _watch_disconnect(request: Request, cancel: threading.Event) -> None:
        """Set `cancel` when the client closes the connection (the body is read already, so the
        next ASGI message is http.disconnect, sent when the socket closes)."""
        while not cancel.is_set():
            message = await request.receive()
            if message["type"] == "http.disconnect":
                cancel.set()
                return

    def _admission(model: LoadedModel) -> Admission:
        def resolve(ref: int | str) -> int | None:
            try:
                return model.bundle.object_by_ref(ref).id
            except KeyError:
                return None

        return Admission(
            cost=settings.cost,
            resolve=resolve,
            proposals_of=model.estimator.proposal_crops,
            every_object=sorted(model.bundle.objects),
            fallback_crops=model.estimator.fallback_crops,
            seconds_limit=settings.admission_time_share * settings.request_timeout_s,
            mebibytes_limit=settings.memory_budget_mb,
        )

    async def _answer(parts: dict[str, FormPart], cancel: threading.Event) -> EstimateResponse:
        loop = asyncio.get_running_loop()
        received = loop.time()
        model = engine.require_model()
        decoded = await engine.run_cpu(
            decode_estimate,
            parts,
            max_image_pixels=settings.max_image_pixels,
            max_instances_cap=settings.max_instances,
            max_detections=settings.max_detections,
            max_request_cost=settings.max_request_cost,
            catalogue_size=len(model.bundle.objects),
            admission=_admission(model) if settings.admission_model else None,
        )
        with engine.reserve(decoded.predicted_mb, decoded.predicted_s):
            outcome = await engine.estimate(decoded, cancel)
        poses, not_found = _poses(outcome)
        timings = {"decode": decoded.decode_ms, **outcome.timings_ms}
        if not decoded.refine:
            timings.pop("refine", None)
        timings["total"] = (loop.time() - received) * 1e3  # from the received body: decode included
        metrics.observe_stages(timings)
        for pose in poses:
            metrics.estimates.labels(object=pose.object_name).inc()
        return EstimateResponse(
            model=_model_ref(outcome.model),
            image=ImageInfo(width=decoded.width, height=decoded.height),
            poses=poses,
            not_found=not_found,
            timings_ms=Timings(**{k: round(v, 3) if isinstance(v, float) else v for k, v in timings.items()}),
            calibrated=None if outcome.model.calibrated else False,  # present only when false: calibrated answers are unchanged
        )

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
