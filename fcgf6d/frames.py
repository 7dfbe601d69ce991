"""What the estimator takes and returns: frames, detections, prepared scenes and poses."""

from __future__ import annotations

import threading
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

if TYPE_CHECKING:
    from fcgf6d.pose_request import PoseRequest

__all__ = [
    "ESTIMATE_STAGES",
    "SOLVE_STAGES",
    "Cancelled",
    "Detection",
    "EstimateResult",
    "Frame",
    "PoseResult",
    "PreparedScene",
    "SceneCrop",
    "SceneFeatures",
    "StageTimes",
    "points_in_boxes",
]

# The stages an estimate is timed in (ms), in the order they run; the one list the estimator, the
# service's metrics and response schema, and the benchmarks use. `solve` times SOLVE_STAGES;
# proposals, proposal_crops, refine, look_alikes and fallback appear only where they run.
SOLVE_STAGES = ("proposal_crops", "registration", "refine", "look_alikes", "fallback")
ESTIMATE_STAGES = ("preprocess", "proposals", "network", *SOLVE_STAGES)


class StageTimes:
    """One request's stage timings in ms, added to by the searches of several threads at once."""

    def __init__(self, stages: Iterable[str] = ()) -> None:
        self._ms: dict[str, float] = dict.fromkeys(stages, 0.0)
        self._lock = threading.Lock()

    def add(self, stage: str, ms: float) -> None:
        with self._lock:
            self._ms[stage] = self._ms.get(stage, 0.0) + ms

    def __getitem__(self, stage: str) -> float:
        return self._ms[stage]

    def as_dict(self) -> dict[str, float]:
        with self._lock:
            return dict(self._ms)


class Cancelled(Exception):
    """Raised by `PoseEstimator.solve` when its `should_stop` callback says the caller gave up
    (the request timed out or its client left): the remaining objects are not searched."""


@dataclass(frozen=True)
class Frame:
    """One RGB-D frame. rgb: (H, W, 3) uint8; depth: (H, W) uint16 in depth_scale mm; K: (3, 3)."""

    rgb: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    depth_scale: float = 1.0


@dataclass(frozen=True)
class Detection:
    """A detection prior: scene points outside bbox (x, y, w, h in pixels) are not used.

    centre_mm: (3,) where to centre the object's crop (a detection-free proposal knows it);
    None: the median of the box's points.
    """

    object_id: int
    bbox: tuple[float, float, float, float]
    centre_mm: np.ndarray | None = field(default=None, compare=False)


@dataclass(frozen=True)
class PoseResult:
    object_id: int
    object_name: str
    instance: int
    R: np.ndarray  # (3, 3) float64, model -> camera
    t: np.ndarray  # (3,) float64, mm
    confidence: float
    inliers: int
    evidence: tuple[float, ...] = ()  # the confidence model's input features, for calibration


@dataclass
class PreparedScene:
    """A frame after CPU preprocessing.

    points_mm: (M, 3) float32, one point per occupied voxel of the sampled cloud.
    colors: (M, 3) float32 in [0, 1].
    pixels: (M, 2) int32 [row, col] of each point.
    coords: (M, 3) int32 voxel coordinates.
    depth_mm: (H, W) float32 depth used for refinement and confidence (hole-filled if enabled).
    full_cloud_mm: (P, 3) float32 every depth pixel back-projected, made on first use by ICP.
    has_whole: False when only the crops were prepared (M = 0): every requested object had one.
    crop_source: (points_mm, colors, pixels) of the full-resolution cloud the crops were cut
        from, kept when the estimator cuts more crops (`EstimatorConfig.fallback`, proposals).
    proposals: a request without detections: {object id: its `fcgf6d.proposals.Proposal`s, best
        first}; `crops` holds each object's first-ranked one. None: the request had detections
        (or the checkpoint does not use crops).
    rgb: (H, W, 3) uint8 the frame's image, for the appearance features.
    request: the `fcgf6d.pose_request.PoseRequest` it was prepared for (`PoseEstimator.prepare`).
    """

    points_mm: np.ndarray
    colors: np.ndarray
    pixels: np.ndarray
    coords: np.ndarray
    depth_mm: np.ndarray
    K: np.ndarray
    timings_ms: dict[str, float] = field(default_factory=dict)
    crops: list[SceneCrop] = field(default_factory=list)
    full_cloud_mm: np.ndarray | None = None
    has_whole: bool = True
    crop_source: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    proposals: dict[int, list[Any]] | None = None
    rgb: np.ndarray | None = None
    request: PoseRequest | None = None
    _observation: Any = None

    def observation(self) -> Any:
        """The frame's `fcgf6d.registration.Observation` (image and depth normals) for the
        appearance features, made on first use (None without an image)."""
        if self._observation is None and self.rgb is not None:
            from fcgf6d.registration import Observation, depth_normals

            self._observation = Observation(self.rgb, depth_normals(self.depth_mm, self.K))
        return self._observation

    @property
    def network_points(self) -> int:
        """Points the scene network will see: the whole-scene sample plus every crop."""
        return len(self.points_mm) + sum(len(c.points_mm) for c in self.crops)


@dataclass(frozen=True)
class SceneCrop:
    """The scene around one detection, for checkpoints trained on object crops: its own voxels
    (from the full-resolution cloud, as in training, or from the frame's sample for older
    checkpoints), the network's input for this detection.

    points_mm: (C, 3) float32, one point per voxel; colors: (C, 3) float32 in [0, 1];
    pixels: (C, 2) int32 [row, col]; coords: (C, 3) int32 voxel coordinates;
    in_box: (C,) bool, which of them lie inside the detection box (the points matched).
    centre_mm: (3,) float64, the centre the crop was cut around.
    """

    object_id: int
    bbox: tuple[float, float, float, float]
    points_mm: np.ndarray
    colors: np.ndarray
    pixels: np.ndarray
    coords: np.ndarray
    in_box: np.ndarray
    centre_mm: np.ndarray | None = None


@dataclass
class SceneFeatures:
    """Network features of a prepared frame: the whole scene, and each crop in `scene.crops` order."""

    whole: torch.Tensor
    crops: list[torch.Tensor] = field(default_factory=list)


@dataclass
class EstimateResult:
    poses: list[PoseResult]
    not_found: list[int]
    timings_ms: dict[str, float]


def points_in_boxes(pixels: np.ndarray, boxes: Sequence[tuple[float, float, float, float]]) -> np.ndarray:
    """Boolean mask of `pixels` (N, 2) [row, col] inside any of the (x, y, w, h) boxes."""
    rows, cols = pixels[:, 0], pixels[:, 1]
    inside = np.zeros(len(pixels), bool)
    for x, y, w, h in boxes:
        inside |= (cols >= x) & (cols < x + w) & (rows >= y) & (rows < y + h)
    return inside
