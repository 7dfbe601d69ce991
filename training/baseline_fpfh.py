"""The classic baseline a user would try first: Open3D FPFH features + RANSAC + ICP.

Used by `bench/accuracy.py` on the same frames and model points as the learned estimator.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from fcgf6d.optional import open3d

if TYPE_CHECKING:
    import open3d as o3d

__all__ = ["fpfh_pose"]


def _cloud_with_fpfh(
    points_mm: np.ndarray, voxel_mm: float, outwards: bool
) -> tuple[o3d.geometry.PointCloud, o3d.pipelines.registration.Feature]:
    o3d = open3d()
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points_mm.astype(np.float64)))
    cloud = cloud.voxel_down_sample(voxel_mm)
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.5 * voxel_mm, max_nn=30))
    # FPFH depends on normal signs: scene normals face the camera (origin), model normals face
    # away from the model's centre, so that a visible model surface matches the scene's.
    if outwards:
        cloud.orient_normals_towards_camera_location(np.asarray(cloud.get_center()))
        cloud.normals = o3d.utility.Vector3dVector(-np.asarray(cloud.normals))
    else:
        cloud.orient_normals_towards_camera_location(np.zeros(3))
    fpfh = o3d.pipelines.registration.compute_fpfh_feature(cloud, o3d.geometry.KDTreeSearchParamHybrid(radius=5.0 * voxel_mm, max_nn=100))
    return cloud, fpfh


def fpfh_pose(
    model_points_mm: np.ndarray,
    scene_points_mm: np.ndarray,
    voxel_mm: float,
    max_iterations: int = 100_000,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, float]:
    """Pose of a model in a scene from FPFH matches, Open3D RANSAC and point-to-plane ICP.

    Args:
        model_points_mm: (M, 3) model points, mm (model frame).
        scene_points_mm: (N, 3) scene points, mm (camera frame).
        voxel_mm: down-sampling voxel; FPFH radius 5 voxels, RANSAC inliers 1.5 voxels.
    Returns:
        R (3, 3), t (3,) mm, and the ICP fitness (share of model points with a close scene point).
    """
    if len(model_points_mm) < 10 or len(scene_points_mm) < 10:
        return np.eye(3), np.zeros(3), 0.0
    o3d = open3d()
    o3d.utility.random.seed(seed)
    reg = o3d.pipelines.registration
    source, source_fpfh = _cloud_with_fpfh(model_points_mm, voxel_mm, outwards=True)
    target, target_fpfh = _cloud_with_fpfh(scene_points_mm, voxel_mm, outwards=False)
    distance = 1.5 * voxel_mm
    result = reg.registration_ransac_based_on_feature_matching(
        source,
        target,
        source_fpfh,
        target_fpfh,
        True,
        distance,
        reg.TransformationEstimationPointToPoint(False),
        3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(distance)],
        reg.RANSACConvergenceCriteria(max_iterations, 0.999),
    )
    icp = reg.registration_icp(
        source,
        target,
        2.0 * voxel_mm,
        result.transformation,
        reg.TransformationEstimationPointToPlane(),
        reg.ICPConvergenceCriteria(max_iteration=30),
    )
    T = np.asarray(icp.transformation)
    return T[:3, :3].copy(), T[:3, 3].copy(), float(icp.fitness)
