"""Detection crops: the scene around one detection, cut as training cut its crops.

Training voxelises the points within `preprocess.crop_factor` x the object's diameter of the
object's true centre. At run time the centre is the median of the detection box's points, or a
given one: `EstimatorConfig.fallback` passes the alternatives of `fallback_centres`.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from fcgf6d.bundle import ModelBundle
from fcgf6d.frames import Detection, PreparedScene, SceneCrop, points_in_boxes
from fcgf6d.geometry import sample_indices, voxelize

__all__ = ["crops_of", "cut_crop", "fallback_centres", "in_box_region"]


def cut_crop(
    points_mm: np.ndarray,
    colors: np.ndarray,
    pixels: np.ndarray,
    det: Detection,
    bundle: ModelBundle,
    rng: np.random.Generator,
    centre: np.ndarray | None = None,
) -> SceneCrop | None:
    """The points of (points_mm (N, 3) mm, colors (N, 3), pixels (N, 2)) within crop_factor x
    diameter of `centre` (3,) mm (default: the median of those inside the detection box),
    voxelised at Q (at most V_S voxels) as training voxelised its crops. None for an unknown
    object or fewer than 3 points in the box."""
    pre = bundle.preprocess
    entry = bundle.objects.get(int(det.object_id))
    in_box = points_in_boxes(pixels, [det.bbox])
    if entry is None or in_box.sum() < 3:
        return None
    # The median of the box's points lands near the object when it fills most of its box;
    # background and occluders pull it off (training centred its crops on the true centre);
    # a doubtful pose's fallback crops try other centres.
    if centre is None:
        centre = det.centre_mm if det.centre_mm is not None else np.median(points_mm[in_box], axis=0)
    radius = float(pre.crop_factor) * entry.diameter_mm
    # A slab in depth first (one column, a slightly wider bound: never loses a point of the
    # ball), then the ball test on the few points left: the same points as testing all of them.
    slab = np.flatnonzero(np.abs(points_mm[:, 2] - centre[2]) <= radius * (1.0 + 1e-9))
    inside = slab[((points_mm[slab] - centre) ** 2).sum(1) <= radius**2]
    vox = voxelize(points_mm[inside], pre.voxel_mm, mode="random", rng=rng)
    sel = sample_indices(len(vox.representative), pre.scene_points, rng)
    rows, crop_coords = inside[vox.representative[sel]], vox.coords[sel]
    return SceneCrop(
        int(det.object_id),
        tuple(det.bbox),
        points_mm[rows],
        colors[rows],
        pixels[rows],
        crop_coords,
        in_box[rows],
        np.asarray(centre, np.float64),
    )


def fallback_centres(
    points_mm: np.ndarray,
    pixels: np.ndarray,
    bbox: tuple[float, float, float, float],
    K: np.ndarray,
    diameter_mm: float,
    ray_quantiles: Sequence[float],
    depth_bands: Sequence[tuple[float, float]],
) -> list[np.ndarray]:
    """Alternative crop centres (3,) mm for a detection whose first crop gave a doubtful pose.

    An occluder in front of the object or background behind it pulls the median of the box's
    points off the object; these guesses weigh the box's depths differently:
    - per q in ray_quantiles: on the ray through the box's centre pixel, at the q-quantile of the
      box's depths plus a quarter diameter (the object's centre lies behind its visible surface);
    - per (lo, hi) in depth_bands: the median of the box's points whose depth lies between the
      lo- and hi-quantiles of the box's depths.

    Args:
        points_mm: (N, 3) the full-resolution cloud, mm; pixels: (N, 2) int [row, col].
        bbox: (x, y, w, h) pixels; K: (3, 3) intrinsics; diameter_mm: the object's diameter.
    Returns:
        The centres, rays first, in the order given; none when the box holds fewer than 3 points.
    """
    if points_mm.ndim != 2 or points_mm.shape[1] != 3 or pixels.shape != (len(points_mm), 2):
        raise ValueError(f"points_mm must be (N, 3) and pixels (N, 2), got {points_mm.shape} and {pixels.shape}")
    box_points = points_mm[points_in_boxes(pixels, [bbox])].astype(np.float64)
    if len(box_points) < 3:
        return []
    depths = box_points[:, 2]
    x, y, w, h = bbox
    ray = np.array([(x + w / 2 - K[0, 2]) / K[0, 0], (y + h / 2 - K[1, 2]) / K[1, 1], 1.0])
    centres = [ray * (float(np.quantile(depths, q)) + 0.25 * diameter_mm) for q in ray_quantiles]
    by_depth = box_points[np.argsort(depths, kind="stable")]
    n = len(by_depth)
    for lo, hi in depth_bands:
        first = min(int(lo * n), n - 1)
        centres.append(np.median(by_depth[first : max(int(hi * n), first + 1)], axis=0))
    return centres


def in_box_region(crop: SceneCrop, feats: torch.Tensor) -> tuple[np.ndarray, torch.Tensor, SceneCrop]:
    """The crop's in-box points (C', 3) mm and their features (C', F) of `feats` (C, F): the
    points an object is matched against; and the crop."""
    return crop.points_mm[crop.in_box], feats[torch.as_tensor(np.flatnonzero(crop.in_box), device=feats.device)], crop


def crops_of(scene: PreparedScene, object_id: int, boxes: Sequence[tuple[float, float, float, float]] | None) -> list[int]:
    """Indices into `scene.crops` of the crops made for `object_id` from one of `boxes`."""
    wanted = {tuple(b) for b in boxes or ()}
    return [i for i, c in enumerate(scene.crops) if c.object_id == object_id and c.bbox in wanted]
