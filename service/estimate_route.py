"""POST /estimate: admission, the body, the deadline and the answer (the one response builder).

The request path is told in docs/ARCHITECTURE.md ("One request").
"""

from __future__ import annotations

import asyncio
import logging
import math
import threading
from typing import Any

import numpy as np
from fastapi import APIRouter, Request
from starlette.requests import ClientDisconnect

from fcgf6d.frames import Cancelled
from service.cost import Admission
from service.decode import decode_estimate, resolve_detections, resolve_objects
from service.engine import EstimateOutcome
from service.errors import ApiError, overloaded
from service.loader import LoadedModel
from service.logging import log_fields
from service.multipart import FormPart, is_multipart, read_multipart
from service.routes import ServiceState, model_ref, service_state
from service.schemas import ErrorResponse, EstimateResponse, ImageInfo, Pose, Timings

__all__ = ["estimate_response", "router"]

log = logging.getLogger("service.app")

ERRORS: dict[int | str, dict[str, Any]] = {status: {"model": ErrorResponse} for status in (400, 408, 413, 415, 422, 503)}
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


router = APIRouter()


@router.post(
    "/estimate",
    response_model=EstimateResponse,
    response_model_exclude_none=True,
    responses=ERRORS,
    openapi_extra=ESTIMATE_BODY,
    tags=["poses"],
)
async def estimate(request: Request) -> EstimateResponse:
    """Poses of the requested objects in one RGB-D frame (multipart/form-data, see API.md)."""
    state = service_state(request)
    engine, settings = state.engine, state.settings
    content_type = request.headers.get("content-type")
    if content_type is None or not is_multipart(content_type):
        raise ApiError(
            415,
            "unsupported_media_type",
            f"POST /estimate takes multipart/form-data, got {content_type or 'no Content-Type'}; "
            "send rgb, depth and intrinsics as form parts (curl -F rgb=@rgb.png -F depth=@depth.png ...)",
        )
    if engine.model is None:
        state.metrics.rejected.labels(reason="not_ready").inc()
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
            return await asyncio.wait_for(_answer(state, parts, cancel), settings.request_timeout_s)
        except asyncio.TimeoutError:
            state.metrics.rejected.labels(reason="request_timeout").inc()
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


def _admission(state: ServiceState, model: LoadedModel) -> Admission:
    def resolve(ref: int | str) -> int | None:
        try:
            return model.bundle.object_by_ref(ref).id
        except KeyError:
            return None

    settings = state.settings
    return Admission(
        cost=settings.cost,
        resolve=resolve,
        proposals_of=model.estimator.proposal_crops,
        every_object=sorted(model.bundle.objects),
        fallback_crops=model.estimator.fallback_crops,
        seconds_limit=settings.admission_time_share * settings.request_timeout_s,
        mebibytes_limit=settings.memory_budget_mb,
    )


async def _answer(state: ServiceState, parts: dict[str, FormPart], cancel: threading.Event) -> EstimateResponse:
    engine, settings = state.engine, state.settings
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
        admission=_admission(state, model) if settings.admission_model else None,
    )
    # Resolved once against the model that answers (400 unknown_object naming its catalogue),
    # then carried as one PoseRequest through prepare and solve.
    request = model.estimator.request(
        resolve_objects(model.bundle, decoded.objects),
        resolve_detections(model.bundle, decoded.detections),
        decoded.max_instances,
        decoded.min_confidence,
        decoded.refine,
    )
    with engine.reserve(decoded.predicted_mb, decoded.predicted_s):
        outcome = await engine.estimate(model, decoded.frame, request, cancel)
    timings = {"decode": decoded.decode_ms, **outcome.timings_ms}  # the solve reports only the stages that ran
    timings["total"] = (loop.time() - received) * 1e3  # from the received body: decode included
    response = estimate_response(outcome, decoded.width, decoded.height, timings)
    state.metrics.observe_stages(timings)
    for pose in response.poses:
        state.metrics.estimates.labels(object=pose.object_name).inc()
    return response


def estimate_response(outcome: EstimateOutcome, width: int, height: int, timings: dict[str, float]) -> EstimateResponse:
    """The answer to one request: finite poses only (a non-finite one counts as not found),
    confidences clipped to [0, 1], timings rounded, `calibrated` present only when false."""
    poses, not_found = _poses(outcome)
    return EstimateResponse(
        model=model_ref(outcome.model),
        image=ImageInfo(width=width, height=height),
        poses=poses,
        not_found=not_found,
        timings_ms=Timings(**{k: round(v, 3) if isinstance(v, float) else v for k, v in timings.items()}),
        calibrated=None if outcome.model.calibrated else False,  # calibrated answers are unchanged
    )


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
