"""Positive and negative mining for FCGF6D training.

Positives (numpy, in the data pipeline): each object voxel, moved into the camera frame by the
ground-truth pose, is paired with its nearest scene voxel among the voxels of that instance's
visible mask, kept when closer than tau_P. Negatives (torch, in the loss): for every anchor the
candidate with the closest feature, excluding candidates inside the safety radius tau_N around
the anchor's location, searched in chunks so no (A, C, F) broadcast is ever built.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import torch
from scipy.spatial import ConvexHull, QhullError, cKDTree
from scipy.spatial.distance import pdist

__all__ = [
    "SafetyMode",
    "cloud_diameter",
    "hardest_negatives",
    "mine_positives",
    "safety_radii",
    "squared_distances",
]

SafetyMode = Literal["off", "scene", "object"]


def mine_positives(
    object_points_cam: np.ndarray,
    scene_points_mm: np.ndarray,
    instance_mask: np.ndarray,
    tau_p_mm: float,
    max_positives: int,
    rng: np.random.Generator,
) -> np.ndarray:
    """Object/scene voxel correspondences from the ground-truth pose.

    Args:
        object_points_cam: (M, 3) object voxel points already moved by the GT pose, camera frame, mm.
        scene_points_mm: (N, 3) scene voxel points, camera frame, mm.
        instance_mask: (N,) bool, scene voxels on this instance's visible mask.
        tau_p_mm: keep a pair only when its distance is below this.
        max_positives: at most this many pairs, a seeded subsample without replacement.
        rng: generator for the subsample.
    Returns:
        (P, 2) int64 [object index, scene index], sorted by object index; P <= max_positives.
    """
    obj = np.asarray(object_points_cam, dtype=np.float64)
    scene = np.asarray(scene_points_mm, dtype=np.float64)
    mask = np.asarray(instance_mask, dtype=bool)
    if obj.ndim != 2 or obj.shape[1] != 3:
        raise ValueError(f"object_points_cam must have shape (M, 3), got {obj.shape}")
    if scene.ndim != 2 or scene.shape[1] != 3:
        raise ValueError(f"scene_points_mm must have shape (N, 3), got {scene.shape}")
    if mask.shape != (scene.shape[0],):
        raise ValueError(f"instance_mask must have shape ({scene.shape[0]},), got {mask.shape}")
    if tau_p_mm <= 0 or max_positives < 0:
        raise ValueError(f"need tau_p_mm > 0 and max_positives >= 0, got {tau_p_mm}, {max_positives}")
    candidates = np.flatnonzero(mask)
    if candidates.size == 0 or obj.shape[0] == 0 or max_positives == 0:
        return np.zeros((0, 2), np.int64)
    dist, nearest = cKDTree(scene[candidates]).query(obj, k=1)
    keep = np.flatnonzero(dist < tau_p_mm)
    if keep.size > max_positives:
        keep = np.sort(rng.choice(keep, size=max_positives, replace=False))
    return np.stack([keep, candidates[nearest[keep]]], axis=1).astype(np.int64)


def cloud_diameter(points_mm: np.ndarray) -> float:
    """Largest distance between two points of a cloud (mm), exact through its convex hull.

    Args:
        points_mm: (N, 3) float points.
    """
    pts = np.asarray(points_mm, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points_mm must have shape (N, 3), got {pts.shape}")
    if pts.shape[0] < 2:
        return 0.0
    try:
        hull = pts[ConvexHull(pts).vertices]
    except (QhullError, ValueError):  # flat or degenerate clouds: every point may be extreme
        hull = pts
    if hull.shape[0] > 2000:  # rare for real clouds; the bbox diagonal is within sqrt(3) of it
        return float(np.linalg.norm(hull.max(0) - hull.min(0)))
    return float(pdist(hull).max())


def safety_radii(mode: SafetyMode, t_scale: float, object_diameter_mm: float, scene_diameter_mm: float) -> tuple[float, float]:
    """Safety radii (tau_N on the object side, tau_N on the scene side) in mm.

    "off": no exclusion (only the anchor's own location is excluded). "scene": the paper's Fig. 3b,
    each radius proportional to its own cloud's diameter. "object": the paper's choice, both
    radii t_scale x object diameter.
    """
    if t_scale < 0:
        raise ValueError(f"t_scale must be >= 0, got {t_scale}")
    if mode == "off":
        return 0.0, 0.0
    if mode == "scene":
        return t_scale * object_diameter_mm, t_scale * scene_diameter_mm
    if mode == "object":
        return t_scale * object_diameter_mm, t_scale * object_diameter_mm
    raise ValueError(f"safety mode must be 'off', 'scene' or 'object', got {mode!r}")


def squared_distances(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """All squared Euclidean distances through one matrix product (no (A, B, F) broadcast).

    Args:
        a: (A, F), b: (B, F) of the same dtype.
    Returns:
        (A, B) squared distances, clamped at 0.
    """
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[1]:
        raise ValueError(f"need (A, F) and (B, F), got {tuple(a.shape)} and {tuple(b.shape)}")
    d2 = (a * a).sum(1, keepdim=True) + (b * b).sum(1)[None, :] - 2.0 * (a @ b.T)
    return d2.clamp_min_(0.0)


@torch.no_grad()
def hardest_negatives(
    anchor_feats: torch.Tensor,
    candidate_feats: torch.Tensor,
    anchor_points_mm: torch.Tensor,
    candidate_points_mm: torch.Tensor,
    radius_mm: float,
    chunk_elements: int = 1 << 22,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Index of each anchor's hardest negative: the candidate with the closest feature that lies
    farther than `radius_mm` from the anchor (a candidate at the anchor's own location is always
    excluded, also with radius 0).

    Args:
        anchor_feats: (A, F) features; candidate_feats: (C, F).
        anchor_points_mm: (A, 3) anchor locations; candidate_points_mm: (C, 3), same frame.
        radius_mm: safety radius tau_N.
        chunk_elements: at most this many (anchor, candidate) distances are held at once.
    Returns:
        index (A,) int64 into the candidates (0 where none is valid) and valid (A,) bool.
    """
    n_anchor, n_cand = anchor_feats.shape[0], candidate_feats.shape[0]
    if anchor_points_mm.shape != (n_anchor, 3) or candidate_points_mm.shape != (n_cand, 3):
        raise ValueError(
            f"points must be ({n_anchor}, 3) and ({n_cand}, 3), got {tuple(anchor_points_mm.shape)} and {tuple(candidate_points_mm.shape)}"
        )
    device = anchor_feats.device
    index = torch.zeros(n_anchor, dtype=torch.int64, device=device)
    valid = torch.zeros(n_anchor, dtype=torch.bool, device=device)
    if n_anchor == 0 or n_cand == 0:
        return index, valid
    a_feat, c_feat = anchor_feats.float(), candidate_feats.float()
    # Spatial distances in float64 around a common origin: camera coordinates (~1e3 mm) squared
    # in float32 would carry ~0.1 mm^2 of rounding error, enough to miss the anchor itself.
    origin = candidate_points_mm.double().mean(0)
    a_pts = anchor_points_mm.double() - origin
    c_pts = candidate_points_mm.double() - origin
    limit = float(radius_mm) ** 2 + 1e-6
    rows = max(1, chunk_elements // n_cand)
    for start in range(0, n_anchor, rows):
        stop = min(start + rows, n_anchor)
        d2 = squared_distances(a_feat[start:stop], c_feat)
        near = squared_distances(a_pts[start:stop], c_pts) <= limit
        d2.masked_fill_(near, float("inf"))
        best, best_index = d2.min(1)
        index[start:stop] = best_index
        valid[start:stop] = torch.isfinite(best)
    return index, valid
