"""Pydantic models of the service's JSON answers (API.md), shown in /docs and used by the client."""

from __future__ import annotations

from typing import Any

import numpy as np

from pydantic import BaseModel, ConfigDict, Field

__all__ = [
    "ErrorBody",
    "ErrorResponse",
    "EstimateResponse",
    "HealthResponse",
    "ImageInfo",
    "ModelInfo",
    "ModelRef",
    "ObjectInfo",
    "ObjectPoints",
    "ObjectsResponse",
    "Pose",
    "ReadyResponse",
    "ReloadStatus",
    "ReloadResponse",
    "Timings",
]


class ModelRef(BaseModel):
    name: str = Field(examples=["lmo"])
    version: str = Field(examples=["3"])


class ImageInfo(BaseModel):
    width: int = Field(ge=1, examples=[640])
    height: int = Field(ge=1, examples=[480])


class Pose(BaseModel):
    """One object instance: p_cam = R @ p_model + t (mm, camera x right, y down, z forward)."""

    object_id: int = Field(examples=[5])
    object_name: str = Field(examples=["can"])
    instance: int = Field(ge=0, description="0 for the best instance of this object, then 1, 2, ...")
    R: list[list[float]] = Field(description="3x3 row-major rotation, model -> camera")
    t: list[float] = Field(description="translation, mm")
    confidence: float = Field(ge=0, le=1, description="higher for better poses; see docs/service.md")
    inliers: int = Field(ge=0, description="RANSAC inlier correspondences")

    def rotation(self) -> np.ndarray:
        """R as a (3, 3) float64 array."""
        return np.asarray(self.R, dtype=np.float64).reshape(3, 3)

    def translation(self) -> np.ndarray:
        """t as a (3,) float64 array, mm."""
        return np.asarray(self.t, dtype=np.float64).reshape(3)

    def matrix(self) -> np.ndarray:
        """The (4, 4) float64 model -> camera transform (mm)."""
        out = np.eye(4)
        out[:3, :3], out[:3, 3] = self.rotation(), self.translation()
        return out


class Timings(BaseModel):
    """Stage times in ms. `total` is the server time from the received body to the answer
    (it includes `queue`, the wait for the scene network); `network` is the batch's pass."""

    model_config = ConfigDict(extra="allow")

    decode: float
    preprocess: float
    network: float
    registration: float
    total: float
    refine: float | None = Field(None, description="present when refine was requested")
    look_alikes: float | None = Field(
        None, description="extension: checking reported poses against their turned look-alikes by colour, for objects that have some"
    )
    fallback: float | None = Field(None, description="extension: fallback crops' cut and network pass, when the model falls back")
    proposals: float | None = Field(None, description="extension: ranking each object's proposals, when the request has no detections")
    proposal_crops: float | None = Field(
        None, description="extension: later-ranked proposal crops' cut and network pass, when the request has no detections"
    )
    queue: float | None = Field(None, description="extension: wait for a network pass")
    batch_size: int | None = Field(None, description="extension: frames in this request's network pass")


class EstimateResponse(BaseModel):
    model: ModelRef
    image: ImageInfo
    poses: list[Pose] = Field(description="sorted by object id, then instance")
    not_found: list[int] = Field(description="ids asked for without any pose")
    timings_ms: Timings
    calibrated: bool | None = Field(
        None,
        description="extension: false when the model's confidence is not calibrated (served with --allow-uncalibrated); absent otherwise",
    )


class ErrorBody(BaseModel):
    code: str = Field(examples=["invalid_depth"])
    message: str = Field(examples=["depth must be a 16-bit single-channel (grayscale) PNG; got a 8-bit RGB PNG"])


class ErrorResponse(BaseModel):
    error: ErrorBody


class HealthResponse(BaseModel):
    status: str = Field(examples=["ok"])


class ReloadStatus(BaseModel):
    """The latest model-store check that swapped a version in or failed (paths and error texts
    are in the log and in the admin /v1/reload answer, not here)."""

    result: str = Field(description="success or failure")
    message: str
    at: str = Field(description="when, ISO 8601 UTC")


class ReadyResponse(BaseModel):
    ready: bool
    model: ModelRef | None = None
    calibrated: bool | None = Field(None, description="extension: whether the served version's confidence is calibrated")
    message: str | None = Field(None, description="why the service is not ready (last load error)")
    reload: ReloadStatus | None = Field(None, description="the latest model-store check that did something; a failure keeps the old model")


class ModelInfo(BaseModel):
    name: str
    version: str
    ref: str = Field(description="the reference served, e.g. lmo@production")
    created_at: str | None = None
    config: dict[str, Any] = Field(default_factory=dict, description="the full training config")
    metrics: dict[str, Any] = Field(default_factory=dict, description="metrics recorded at training time")
    device: str
    preprocess: dict[str, Any] = Field(default_factory=dict)
    network: dict[str, Any] = Field(default_factory=dict)
    confidence: dict[str, Any] | None = Field(
        None, description="extension: the calibrated confidence model (threshold, calibration split, ROC AUC); null = uncalibrated"
    )
    calibrated: bool = Field(True, description="extension: whether the confidence is calibrated (false: served with --allow-uncalibrated)")
    loaded_at: str = Field(description="when this version started serving (UTC, ISO 8601)")
    load_ms: float = Field(description="resolve + verify + load + warm-up time")


class ObjectInfo(BaseModel):
    id: int
    name: str
    diameter_mm: float
    symmetric: bool
    num_points: int = Field(description="extension: points in the object's feature cache")


class ObjectsResponse(BaseModel):
    objects: list[ObjectInfo]


class ObjectPoints(BaseModel):
    """Extension: a deterministic subsample of an object's model points, e.g. to draw outlines."""

    id: int
    name: str
    diameter_mm: float
    points_mm: list[list[float]]


class ReloadResponse(BaseModel):
    result: str = Field(description="success, failure or unchanged")
    message: str
    model: ModelRef | None = None
