"""The raw evidence a pose confidence is built from.

``confidence_features`` (or ``features_from_evidence`` on a ``PoseEvidence``) gives a fixed-order
vector (``FEATURE_NAMES``):

| feature | meaning | a good pose |
|---|---|---|
| ``log_inlier_count`` | log(1 + RANSAC inliers after refit) | high |
| ``inlier_ratio`` | inliers / correspondences | high |
| ``rmse_rel`` | inlier RMSE / inlier distance, in [0, 1] | low |
| ``surface_agreement`` | share of the visible model points whose depth matches the measured depth | high |
| ``free_space_violation`` | share of the visible model points clearly in front of the measured
surface, where the camera sees through them | ~0 |
| ``log_visible_points`` | log(1 + visible model points with a measured depth) | high enough to trust the two shares |
| ``colour_agreement`` | share of the depth-agreeing points whose image chromaticity matches the model's | high |
| ``normal_agreement`` | mean abs cosine between model and depth-map normals at those points | high |
| ``outline_continuity`` | share of a ring just outside the posed outline where the measured surface
carries on at the model's depth (`fcgf6d.registration.outline`) | low |

Occlusion by other objects lowers ``surface_agreement`` but not ``free_space_violation``: a
model point behind the measured surface may be hidden, one in front of it cannot be there.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import minimum_filter
from scipy.spatial import cKDTree

from .appearance import appearance_agreement
from .config import Registration
from .icp import facing_camera
from .outline import NO_EVIDENCE, checked_pose_inputs, outline_continuity, pixels_of

__all__ = [
    "EVIDENCE_REVISION",
    "FEATURE_NAMES",
    "FEATURE_SIGNS",
    "GEOMETRIC_FEATURE_NAMES",
    "Observation",
    "PoseEvidence",
    "confidence_features",
    "features_from_evidence",
    "outline_evidence",
    "point_spacing_mm",
    "pose_evidence",
    "visible_model_points",
    "visible_surface_agreement",
]

FEATURE_NAMES: tuple[str, ...] = (
    "log_inlier_count",
    "inlier_ratio",
    "rmse_rel",
    "surface_agreement",
    "free_space_violation",
    "log_visible_points",
    "colour_agreement",
    "normal_agreement",
    "outline_continuity",
)
# Bumped whenever a feature is added or its definition changes (2: outline_continuity with the
# depth normals): calibration caches of samples are keyed by it, so none outlives its features.
EVIDENCE_REVISION = 2
# The direction in which each feature speaks for a pose (the table above): +1 high, -1 low. A
# calibrated weight of the other sign is an artefact of correlated features, and it extrapolates
# badly (a negative weight on log_visible_points made a pose seen through 9 points confident on a
# real frame), so `ConfidenceModel.fit(monotone=True)` leaves such features out.
FEATURE_SIGNS: dict[str, int] = {
    "log_inlier_count": 1,
    "inlier_ratio": 1,
    "rmse_rel": -1,
    "surface_agreement": 1,
    "free_space_violation": -1,
    "log_visible_points": 1,
    "colour_agreement": 1,
    "normal_agreement": 1,
    "outline_continuity": -1,
}
# The features of checkpoints calibrated before the appearance cues (lmo@1-12); lmo@13-14 use
# the first 8 (no outline).
GEOMETRIC_FEATURE_NAMES: tuple[str, ...] = FEATURE_NAMES[:6]


def point_spacing_mm(points: np.ndarray) -> float:
    """Median distance from each of `points` (N, 3) to its nearest neighbour (0 for N < 2)."""
    if len(points) < 2:
        return 0.0
    spacing, _ = cKDTree(points).query(points, k=2)
    return float(np.median(spacing[:, 1]))


def _splat_size(spacing_mm: float, K: np.ndarray, depth_mm: float) -> int:
    """Odd pixel width (3 to 15) covering the gap between neighbouring model points at a depth."""
    if spacing_mm <= 0:
        return 3
    spacing_px = spacing_mm * max(K[0, 0], K[1, 1]) / depth_mm
    # Random samples leave holes wider than their median neighbour distance: a splat radius a
    # little above it closes them (checked on LM-O models at 2,048 to 8,192 points).
    return int(np.clip(2 * np.ceil(1.2 * spacing_px) + 1, 3, 15))


def visible_surface_agreement(
    points_mm: np.ndarray,
    normals: np.ndarray | None,
    R: np.ndarray,
    t: np.ndarray,
    depth_mm: np.ndarray,
    K: np.ndarray,
    tol_mm: float,
    spacing_mm: float | None = None,
) -> tuple[float, float, int]:
    """How well the posed model agrees with the measured depth image.

    A model point counts as visible when it lies in front of the camera, projects inside the
    image onto a pixel with a measured depth, faces the camera (if normals are given), and is not
    hidden by the model itself (its depth is within ``tol_mm`` of the nearest model depth in a
    pixel neighbourhood as wide as the gap between neighbouring model points, so that the sparse
    points splat into a closed surface).

    Args:
        points_mm: (N, 3) model points, mm.
        normals: (N, 3) model normals, or None.
        R: (3, 3) rotation; t: (3,) translation, mm; ``p_cam = R @ p + t``.
        depth_mm: (H, W) measured depth (z), mm; 0 = no measurement.
        K: (3, 3) camera intrinsics.
        tol_mm: depth tolerance of agreement, mm.
        spacing_mm: `point_spacing_mm(points_mm)`, when the caller has it (a KD-tree per call
            otherwise: most of the cost for 2,048 points).

    Returns:
        agree_ratio: share of visible points with ``|z - depth| <= tol_mm``.
        violation_ratio: share of visible points with ``z < depth - tol_mm`` (free space).
        n_visible: number of visible points (the denominator; both ratios are 0 when it is 0).
    """
    visible = visible_model_points(points_mm, normals, R, t, depth_mm, K, tol_mm, spacing_mm)
    if visible is None:
        return 0.0, 0.0, 0
    _, _, _, z, measured = visible
    agree = np.abs(z - measured) <= tol_mm
    violation = z < measured - tol_mm
    return float(agree.mean()), float(violation.mean()), len(z)


def visible_model_points(
    points_mm: np.ndarray,
    normals: np.ndarray | None,
    R: np.ndarray,
    t: np.ndarray,
    depth_mm: np.ndarray,
    K: np.ndarray,
    tol_mm: float,
    spacing_mm: float | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """The visible model points (see `visible_surface_agreement`, whose arguments these are):
    their indices (V,) into `points_mm`, pixel rows and cols (V,), model depths z (V,) and
    measured depths (V,), mm; None when none is visible."""
    points, depth, K = checked_pose_inputs(points_mm, depth_mm, K, tol_mm)
    R, t = np.asarray(R, dtype=np.float64), np.asarray(t, dtype=np.float64).reshape(3)
    cam = points @ R.T + t
    keep = cam[:, 2] > 1e-6
    if normals is not None:
        normals = np.asarray(normals, dtype=np.float64)
        if normals.shape != points.shape:
            raise ValueError(f"normals must be {points.shape} like points_mm, got {normals.shape}")
        keep &= facing_camera(cam, normals @ R.T)
    index = np.flatnonzero(keep)
    cam = cam[index]
    if len(cam) == 0:
        return None
    z = cam[:, 2]
    row, col = pixels_of(cam, K)
    h, w = depth.shape
    inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    index, col, row, z = index[inside], col[inside], row[inside], z[inside]
    if len(z) == 0:
        return None

    # Self-occlusion: a model z-buffer over the projection's bounding box, each point splatted
    # over the pixels of its share of the surface (median neighbour spacing at median depth).
    r0, c0 = row.min(), col.min()
    zbuf = np.full((row.max() - r0 + 1, col.max() - c0 + 1), np.inf)
    np.minimum.at(zbuf, (row - r0, col - c0), z)
    spacing = point_spacing_mm(points) if spacing_mm is None else spacing_mm
    zbuf = minimum_filter(zbuf, size=_splat_size(spacing, K, float(np.median(z))), mode="constant", cval=np.inf)
    unhidden = z <= zbuf[row - r0, col - c0] + tol_mm
    measured = depth[row, col].astype(np.float64)
    visible = unhidden & (measured > 0)
    if not visible.any():
        return None
    return index[visible], row[visible], col[visible], z[visible], measured[visible]


@dataclass(frozen=True)
class PoseEvidence:
    """Numbers a pose confidence is computed from (see the module docstring)."""

    inlier_count: int
    inlier_ratio: float
    rmse_mm: float
    agree_ratio: float
    violation_ratio: float
    n_visible: int
    colour_agreement: float = 0.0
    normal_agreement: float = 0.0
    outline_continuity: float = NO_EVIDENCE


@dataclass(frozen=True)
class Observation:
    """What a frame offers every pose's appearance check, computed once per frame:
    rgb (H, W, 3) uint8 and the depth map's normals (H, W, 3) float32 (`depth_normals`)."""

    rgb: np.ndarray
    normal_map: np.ndarray


def pose_evidence(
    registration: Registration,
    points_mm: np.ndarray,
    normals: np.ndarray | None,
    R: np.ndarray,
    t: np.ndarray,
    depth_mm: np.ndarray,
    K: np.ndarray,
    tol_mm: float,
    spacing_mm: float | None = None,
    colors: np.ndarray | None = None,
    observation: Observation | None = None,
    outline: bool = True,
) -> PoseEvidence:
    """Registration statistics plus the visible-surface agreement of the final pose, and with
    `colors` and `observation` its appearance agreement (`fcgf6d.registration.appearance`), and
    its outline evidence (`fcgf6d.registration.outline`).

    Args:
        registration: the RANSAC result (inlier statistics).
        points_mm, normals: (N, 3) model points (mm) and normals (or None).
        R, t: final pose (after ICP, if any).
        depth_mm: (H, W) measured depth, mm; K: (3, 3) intrinsics; tol_mm: depth tolerance.
        spacing_mm: the model points' `point_spacing_mm`, if known.
        colors: (N, 3) model colours in [0, 1]; observation: the frame's image and normals.
        outline: compute ``outline_continuity`` (else it keeps its no-evidence value, 0.5).
    """
    spacing = point_spacing_mm(np.asarray(points_mm, np.float64)) if spacing_mm is None else spacing_mm
    visible = visible_model_points(points_mm, normals, R, t, depth_mm, K, tol_mm, spacing)
    R = np.asarray(R, dtype=np.float64)
    outline_share = NO_EVIDENCE
    agree_ratio = violation_ratio = colour = normal = 0.0
    n_visible = 0
    if visible is not None:
        index, rows, cols, z, measured = visible
        agree = np.abs(z - measured) <= tol_mm
        agree_ratio, violation_ratio, n_visible = float(agree.mean()), float((z < measured - tol_mm).mean()), len(z)
        if colors is not None and observation is not None:
            on = index[agree]
            normals_cam = None if normals is None else np.asarray(normals, np.float64)[on] @ R.T
            looks = appearance_agreement(
                np.asarray(colors)[on], normals_cam, rows[agree], cols[agree], observation.rgb, observation.normal_map
            )
            colour, normal = looks.colour_agreement, looks.normal_agreement
        if outline:
            outline_share = _outline_share(points_mm, R, t, depth_mm, K, tol_mm, spacing, z, observation)
    return PoseEvidence(
        inlier_count=registration.inlier_count,
        inlier_ratio=registration.inlier_ratio,
        rmse_mm=registration.rmse_mm,
        agree_ratio=agree_ratio,
        violation_ratio=violation_ratio,
        n_visible=n_visible,
        colour_agreement=colour,
        normal_agreement=normal,
        outline_continuity=outline_share,
    )


def _outline_share(
    points_mm: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    depth_mm: np.ndarray,
    K: np.ndarray,
    tol_mm: float,
    spacing_mm: float,
    visible_z: np.ndarray,
    observation: Observation | None,
) -> float:
    """``outline_continuity`` with the splat of the visible surface's depth (visible_z (V,) mm)."""
    splat = _splat_size(spacing_mm, K, float(np.median(visible_z)))
    normal_map = observation.normal_map if observation is not None else None
    return outline_continuity(points_mm, R, t, depth_mm, K, tol_mm, splat, normal_map)


def outline_evidence(
    points_mm: np.ndarray,
    normals: np.ndarray | None,
    R: np.ndarray,
    t: np.ndarray,
    depth_mm: np.ndarray,
    K: np.ndarray,
    tol_mm: float,
    spacing_mm: float,
    observation: Observation | None = None,
) -> float:
    """The ``outline_continuity`` that `pose_evidence(..., outline=True)` gives the pose (R, t),
    alone: for a pose scored without it whose reported confidence needs it. Arguments as there;
    ``NO_EVIDENCE`` when no model point is visible."""
    visible = visible_model_points(points_mm, normals, R, t, depth_mm, K, tol_mm, spacing_mm)
    if visible is None:
        return NO_EVIDENCE
    return _outline_share(points_mm, np.asarray(R, np.float64), t, depth_mm, K, tol_mm, spacing_mm, visible[3], observation)


def features_from_evidence(evidence: PoseEvidence, inlier_distance_mm: float) -> np.ndarray:
    """(len(FEATURE_NAMES),) float64 feature vector of one pose, in ``FEATURE_NAMES`` order."""
    if inlier_distance_mm <= 0:
        raise ValueError(f"inlier_distance_mm must be positive, got {inlier_distance_mm}")
    return np.array(
        [
            np.log1p(evidence.inlier_count),
            evidence.inlier_ratio,
            min(evidence.rmse_mm / inlier_distance_mm, 1.0),
            evidence.agree_ratio,
            evidence.violation_ratio,
            np.log1p(evidence.n_visible),
            evidence.colour_agreement,
            evidence.normal_agreement,
            evidence.outline_continuity,
        ],
        dtype=np.float64,
    )


def confidence_features(
    registration: Registration,
    points_mm: np.ndarray,
    normals: np.ndarray | None,
    R: np.ndarray,
    t: np.ndarray,
    depth_mm: np.ndarray,
    K: np.ndarray,
    tol_mm: float,
    n_pairs: int | None = None,
    spacing_mm: float | None = None,
    colors: np.ndarray | None = None,
    observation: Observation | None = None,
    outline: bool = True,
) -> np.ndarray:
    """``FEATURE_NAMES``-ordered float64 vector (8,) of one pose: ``pose_evidence`` + features.

    Args:
        registration: the RANSAC result.
        points_mm, normals: (N, 3) model points (mm) and normals (or None).
        R, t: final pose (after ICP, if any).
        depth_mm: (H, W) measured depth, mm; K: (3, 3) intrinsics.
        tol_mm: the inlier distance: depth tolerance of the surface agreement and the scale of
            ``rmse_rel``.
        n_pairs: correspondences the registration was given, when the inlier ratio should be
            taken over another count than ``register`` saw (e.g. pairs filtered before it).
        spacing_mm: the model points' `point_spacing_mm`, if known (saves a KD-tree per pose).
        colors, observation: for the appearance features (0 without them).
        outline: compute ``outline_continuity`` (0.5, no evidence, when False).
    """
    evidence = pose_evidence(registration, points_mm, normals, R, t, depth_mm, K, tol_mm, spacing_mm, colors, observation, outline)
    if n_pairs is not None:
        if n_pairs < registration.inlier_count:
            raise ValueError(f"n_pairs={n_pairs} is below the inlier count {registration.inlier_count}")
        ratio = registration.inlier_count / n_pairs if n_pairs > 0 else 0.0
        evidence = PoseEvidence(**{**evidence.__dict__, "inlier_ratio": ratio})
    return features_from_evidence(evidence, tol_mm)
