"""The probe and model routes: /healthz, /readyz, /metrics, /v1/model, /v1/objects, /v1/reload.

Each reads the app's state (`service.app.create_app` sets it) through `ServiceState`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from fastapi import APIRouter, Depends, Query, Request
from fastapi.responses import Response

from model_store import ModelStore
from service.admin import AdminGuard
from service.engine import Engine
from service.errors import ApiError
from service.loader import LoadedModel
from service.metrics import CONTENT_TYPE_LATEST, ServiceMetrics
from service.reloader import Reloader
from service.schemas import (
    ErrorResponse,
    HealthResponse,
    ModelInfo,
    ModelRef,
    ObjectInfo,
    ObjectPoints,
    ObjectsResponse,
    ReadyResponse,
    ReloadResponse,
    ReloadStatus,
)
from service.settings import Settings

__all__ = ["ServiceState", "model_ref", "router", "service_state"]

ADMIN_ERRORS: dict[int | str, dict[str, Any]] = {status: {"model": ErrorResponse} for status in (401, 403, 415)}
NOT_READY: dict[int | str, dict[str, Any]] = {503: {"model": ErrorResponse}}


@dataclass(frozen=True)
class ServiceState:
    """What the routes share: made once by `create_app`, kept in `app.state.service`."""

    settings: Settings
    store: ModelStore
    metrics: ServiceMetrics
    engine: Engine
    reloader: Reloader
    admin: AdminGuard


def service_state(request: Request) -> ServiceState:
    return request.app.state.service


def model_ref(model: LoadedModel) -> ModelRef:
    return ModelRef(name=model.name, version=model.version)


router = APIRouter()
State = Depends(service_state)


@router.api_route("/healthz", response_model=HealthResponse, tags=["probes"], methods=["GET", "HEAD"])
async def healthz() -> HealthResponse:
    return HealthResponse(status="ok")


@router.api_route("/readyz", response_model=ReadyResponse, responses=NOT_READY, tags=["probes"], methods=["GET", "HEAD"])
async def readyz(state: ServiceState = State) -> ReadyResponse:
    model = state.engine.require_model()
    last = state.reloader.last
    status = ReloadStatus(result=last.result, message=last.public, at=last.at) if last is not None else None
    return ReadyResponse(ready=True, model=model_ref(model), calibrated=model.calibrated, reload=status)


@router.api_route("/metrics", tags=["probes"], response_class=Response, methods=["GET", "HEAD"])
async def metrics_endpoint(state: ServiceState = State) -> Response:
    return Response(state.metrics.render(), media_type=CONTENT_TYPE_LATEST)


@router.get("/v1/model", response_model=ModelInfo, responses=NOT_READY, tags=["model"])
async def model_info(state: ServiceState = State) -> ModelInfo:
    model = state.engine.require_model()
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


@router.get("/v1/objects", response_model=ObjectsResponse, responses=NOT_READY, tags=["model"])
async def objects(state: ServiceState = State) -> ObjectsResponse:
    model = state.engine.require_model()
    entries = sorted(model.bundle.objects.values(), key=lambda e: e.id)
    return ObjectsResponse(
        objects=[
            ObjectInfo(id=e.id, name=e.name, diameter_mm=e.diameter_mm, symmetric=e.symmetric, num_points=len(e.points_mm)) for e in entries
        ]
    )


@router.get(
    "/v1/objects/{object_ref}/points",
    response_model=ObjectPoints,
    responses={404: {"model": ErrorResponse}, **NOT_READY},
    tags=["model"],
)
async def object_points(object_ref: str, max_points: int = Query(512, ge=1, le=20_000), state: ServiceState = State) -> ObjectPoints:
    """A deterministic, evenly spaced subsample of the object's cached model points (mm)."""
    model = state.engine.require_model()
    try:
        entry = model.bundle.object_by_ref(object_ref)
    except KeyError as exc:
        raise ApiError(404, "unknown_object", str(exc.args[0])) from None
    points = entry.points_mm.detach().cpu().numpy()
    index = np.unique(np.linspace(0, len(points) - 1, min(max_points, len(points))).astype(np.int64))
    return ObjectPoints(id=entry.id, name=entry.name, diameter_mm=entry.diameter_mm, points_mm=np.round(points[index], 2).tolist())


@router.post("/v1/reload", response_model=ReloadResponse, responses=ADMIN_ERRORS, tags=["model"])
async def reload(request: Request, state: ServiceState = State) -> ReloadResponse:
    """Check the model store now (also retries a refused version once). Admin: needs
    `Authorization: Bearer <POSE_ADMIN_TOKEN>`; 403 when no token is configured."""
    state.admin.check(request)
    outcome = await state.reloader.check(force=True)
    model = state.engine.model
    return ReloadResponse(result=outcome.result, message=outcome.message, model=model_ref(model) if model is not None else None)
