"""RANSAC through Open3D's ``registration_ransac_based_on_correspondence`` (the reference)."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from ..optional import open3d
from .config import RegistrationConfig
from .ransac_torch import required_iterations

if TYPE_CHECKING:
    import open3d as o3d

__all__ = ["ransac_open3d"]


def _cloud(points: np.ndarray) -> o3d.geometry.PointCloud:
    o3d = open3d()
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64)))


def ransac_open3d(
    src_points: np.ndarray, dst_points: np.ndarray, pairs: np.ndarray, cfg: RegistrationConfig
) -> tuple[np.ndarray, bool, int]:
    """Open3D RANSAC over the correspondences ``pairs`` between two clouds.

    Open3D (0.17 and later) samples from the correspondences but scores a hypothesis by the
    overlap of the whole clouds: the share of source points with a target point within the
    inlier distance (a KD-tree query per source point), ties broken by RMSE. Its early stop uses
    the correspondence inlier ratio of the best hypothesis. The clouds are passed whole, as the
    FCGF6D reference does.

    Args:
        src_points: (M, 3) float64 object points, mm.
        dst_points: (N, 3) float64 scene points, mm.
        pairs: (K, 2) int64 ``(src index, dst index)``.
        cfg: thresholds, iteration budget, confidence and seed.

    Returns:
        transform: (4, 4) float64 best hypothesis (identity when none passed the checks).
        found: whether any hypothesis passed the checks.
        iterations: hypotheses sampled, estimated from Open3D's stopping rule (not reported by it).
    """
    k = pairs.shape[0]
    if k < 3:
        return np.eye(4), False, 0
    o3d = open3d()  # imported here: the torch backend, the service's, never loads Open3D
    _reg = o3d.pipelines.registration
    o3d.utility.random.seed(cfg.seed)
    result = _reg.registration_ransac_based_on_correspondence(
        _cloud(src_points),
        _cloud(dst_points),
        o3d.utility.Vector2iVector(np.ascontiguousarray(pairs, dtype=np.int32)),
        cfg.inlier_distance_mm,
        _reg.TransformationEstimationPointToPoint(False),
        3,
        [
            _reg.CorrespondenceCheckerBasedOnEdgeLength(cfg.edge_length_ratio),
            _reg.CorrespondenceCheckerBasedOnDistance(cfg.inlier_distance_mm),
        ],
        _reg.RANSACConvergenceCriteria(cfg.max_iterations, cfg.confidence),
    )
    transform = np.asarray(result.transformation, dtype=np.float64)
    if result.fitness <= 0.0:
        return np.eye(4), False, cfg.max_iterations
    moved = src_points[pairs[:, 0]] @ transform[:3, :3].T + transform[:3, 3]
    ratio = float((np.linalg.norm(moved - dst_points[pairs[:, 1]], axis=1) < cfg.inlier_distance_mm).mean())
    needed = required_iterations(ratio, cfg.confidence)
    iterations = cfg.max_iterations if not math.isfinite(needed) else min(cfg.max_iterations, math.ceil(needed))
    return transform, True, iterations
