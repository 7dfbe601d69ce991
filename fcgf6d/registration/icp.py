"""Point-to-plane ICP refinement of a pose against the full-resolution scene, with Open3D."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..optional import open3d

__all__ = ["IcpResult", "refine_icp", "facing_camera"]


class IcpResult(NamedTuple):
    """Refined pose ``p_cam = R @ p_model + t``; fitness = share of the used model points with a
    scene point within the distance; rmse over those, mm."""

    R: np.ndarray  # (3, 3) float64
    t: np.ndarray  # (3,) float64, mm
    fitness: float
    rmse_mm: float


def facing_camera(points_cam: np.ndarray, normals_cam: np.ndarray) -> np.ndarray:
    """(N,) bool: points in front of the camera whose normal points back at it (camera at 0)."""
    return (points_cam[:, 2] > 0) & (np.einsum("ij,ij->i", normals_cam, points_cam) < 0)


def _check(name: str, array: np.ndarray, shape: tuple[int | None, ...]) -> np.ndarray:
    array = np.asarray(array, dtype=np.float64)
    if array.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, array.shape)):
        raise ValueError(f"{name} must have shape {shape} (None: any), got {array.shape}")
    return array


def refine_icp(
    src_points_mm: np.ndarray,
    src_normals: np.ndarray | None,
    scene_points_mm: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    max_distance_mm: float,
    iterations: int = 30,
    normal_radius_mm: float = 6.0,
    robust_kernel_mm: float | None = 2.0,
) -> IcpResult:
    """Point-to-plane ICP from an initial pose.

    Only the model points that face the camera at the initial pose take part when normals are
    given (the back of the object has no scene counterpart and would pull it onto clutter), and
    the scene is cropped to the object's bounding sphere before its normals are estimated.

    Args:
        src_points_mm: (M, 3) object model points, mm.
        src_normals: (M, 3) model normals, or None to use every model point.
        scene_points_mm: (N, 3) scene points in the camera frame, mm (full resolution).
        R: (3, 3) initial rotation; t: (3,) initial translation, mm.
        max_distance_mm: correspondence distance of ICP.
        iterations: ICP iterations at most.
        normal_radius_mm: neighbourhood radius of the scene normal estimate.
        robust_kernel_mm: scale of a Tukey kernel on the point-to-plane residuals (about the depth
            noise), or None for plain least squares. Model points hidden by the model itself still
            face the camera and get matched to the surface in front of them; without the kernel
            they pull a correct pose 0.3 to 1 degree off (at 5 to 10 mm ICP distance).

    Returns:
        ``IcpResult(R, t, fitness, rmse_mm)``; the initial pose with fitness 0 when fewer than 3
        scene points lie near the object.
    """
    src = _check("src_points_mm", src_points_mm, (None, 3))
    scene = _check("scene_points_mm", scene_points_mm, (None, 3))
    rot = _check("R", R, (3, 3))
    trans = _check("t", t, (3,))
    if max_distance_mm <= 0:
        raise ValueError(f"max_distance_mm must be positive, got {max_distance_mm}")
    if robust_kernel_mm is not None and robust_kernel_mm <= 0:
        raise ValueError(f"robust_kernel_mm must be positive or None, got {robust_kernel_mm}")
    posed = src @ rot.T + trans
    if src_normals is not None:
        normals = _check("src_normals", src_normals, (src.shape[0], 3))
        visible = facing_camera(posed, normals @ rot.T)
        if visible.sum() >= 3:
            src, posed = src[visible], posed[visible]
    center = posed.mean(0)
    radius = np.linalg.norm(posed - center, axis=1).max() + max_distance_mm
    near = scene[np.linalg.norm(scene - center, axis=1) < radius]
    if len(near) < 3 or len(src) < 3:
        return IcpResult(rot, trans, 0.0, 0.0)

    o3d = open3d()  # imported here: serving without ICP never loads Open3D
    _reg = o3d.pipelines.registration
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(near))
    target.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=normal_radius_mm, max_nn=30))
    target.orient_normals_towards_camera_location(np.zeros(3))
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src))
    init = np.eye(4)
    init[:3, :3], init[:3, 3] = rot, trans
    result = _reg.registration_icp(
        source,
        target,
        max_distance_mm,
        init,
        _reg.TransformationEstimationPointToPlane(_reg.TukeyLoss(k=robust_kernel_mm))
        if robust_kernel_mm
        else _reg.TransformationEstimationPointToPlane(),
        _reg.ICPConvergenceCriteria(max_iteration=iterations),
    )
    transform = np.asarray(result.transformation, dtype=np.float64)
    return IcpResult(transform[:3, :3].copy(), transform[:3, 3].copy(), float(result.fitness), float(result.inlier_rmse))
