"""Outline evidence of a pose: does the measured surface end where the posed model's outline is?

A small smooth object fits almost any patch of a larger surface (a box face, a table, another
object): inside its outline the depth agrees, so every inside feature says "right". What such a
fit cannot fake is the edge. Around a real object the measured depth just outside its outline
jumps: away, to the background, or nearer, to an occluder. Around a patch cut out of a larger
surface it carries on at the model's depth. ``outline_continuity`` is the share of a thin ring
just outside the projected outline whose measured depth continues the model's depth there (within
the inlier distance). A right pose keeps it low; a fit on clutter drives it towards 1.

Where an object stands on its support the depth is continuous too, but the surface bends: the
table's normal is not the object's side's. With the frame's depth normals (`depth_normals`), a
ring pixel continues the outline only when its measured normal also lies within ``SMOOTH_DEG`` of
the measured normal a few mm inside the outline, so a contact, a crease, does not count.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["NO_EVIDENCE", "RING_INNER_MM", "RING_OUTER_MM", "SMOOTH_DEG", "checked_pose_inputs", "outline_continuity", "pixels_of"]

# The ring starts a little outside the outline (a right pose is a few mm off, and pixels on the
# edge mix both depths) and is a few mm wide: measured on the object's scale, not in pixels.
RING_INNER_MM = 3.0
RING_OUTER_MM = 9.0
NO_EVIDENCE = 0.5  # no ring pixel with a measured depth: neither for nor against the pose
# A surface that carries on smoothly turns by less than this over the ring's few mm; a table under
# an object's side meets it at 45-90 degrees.
SMOOTH_DEG = 30.0


def checked_pose_inputs(
    points_mm: np.ndarray, depth_mm: np.ndarray, K: np.ndarray, tol_mm: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The arguments every check of a posed model against a depth map takes, checked: points
    (N, 3) float64 mm, depth (H, W) as given, K (3, 3) float64; ValueError naming a bad one."""
    points = np.asarray(points_mm, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points_mm must be (N, 3), got {points.shape}")
    depth = np.asarray(depth_mm)
    if depth.ndim != 2:
        raise ValueError(f"depth_mm must be (H, W), got {depth.shape}")
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must be (3, 3), got {K.shape}")
    if tol_mm <= 0:
        raise ValueError(f"tol_mm must be positive, got {tol_mm}")
    return points, depth, K


def pixels_of(cam_mm: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest pixel rows and cols (N,) int64 of camera-frame points cam_mm (N, 3), z > 0."""
    z = cam_mm[:, 2]
    col = np.rint(K[0, 0] * cam_mm[:, 0] / z + K[0, 1] * cam_mm[:, 1] / z + K[0, 2]).astype(np.int64)
    row = np.rint(K[1, 1] * cam_mm[:, 1] / z + K[1, 2]).astype(np.int64)
    return row, col


def outline_continuity(
    points_mm: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    depth_mm: np.ndarray,
    K: np.ndarray,
    tol_mm: float,
    splat_px: int = 3,
    normal_map: np.ndarray | None = None,
) -> float:
    """Share in [0, 1] of the ring around the posed model's outline whose depth continues it.

    Args:
        points_mm: (N, 3) model points, mm.
        R: (3, 3) rotation; t: (3,) translation, mm; ``p_cam = R @ p + t``.
        depth_mm: (H, W) measured depth (z), mm; 0 = no measurement.
        K: (3, 3) camera intrinsics.
        tol_mm: depth difference within which the measured surface counts as continuing the
            model's, mm (the inlier distance).
        splat_px: odd pixel width that closes the gaps between projected model points.
        normal_map: (H, W, 3) the depth map's unit normals (`depth_normals`, 0 where unknown), or
            None for the depth test alone.

    Returns:
        continuous / measured ring pixels; ``NO_EVIDENCE`` when the ring has no measured pixel
        (the model outside the image or in a depth hole).
    """
    points, depth, K = checked_pose_inputs(points_mm, depth_mm, K, tol_mm)
    if normal_map is not None and np.shape(normal_map) != (*depth.shape, 3):
        raise ValueError(f"normal_map must be {(*depth.shape, 3)} like depth_mm, got {np.shape(normal_map)}")
    cam = points @ np.asarray(R, np.float64).T + np.asarray(t, np.float64).reshape(3)
    cam = cam[cam[:, 2] > 1e-6]
    if len(cam) == 0:
        return NO_EVIDENCE
    z = cam[:, 2]
    row, col = pixels_of(cam, K)
    px_per_mm = max(K[0, 0], K[1, 1]) / float(np.median(z))
    inner = max(1, int(np.ceil(RING_INNER_MM * px_per_mm)))
    outer = max(inner + 1, int(np.ceil(RING_OUTER_MM * px_per_mm)))
    pad = outer + splat_px
    h, w = depth.shape
    r0, c0 = max(row.min() - pad, 0), max(col.min() - pad, 0)
    r1, c1 = min(row.max() + pad + 1, h), min(col.max() + pad + 1, w)
    if r0 >= r1 or c0 >= c1:
        return NO_EVIDENCE
    inside = (row >= r0) & (row < r1) & (col >= c0) & (col < c1)
    # The model's depth image over the window, points splatted into a closed silhouette.
    zbuf = np.full((r1 - r0, c1 - c0), np.inf, np.float32)
    np.minimum.at(zbuf, (row[inside] - r0, col[inside] - c0), z[inside].astype(np.float32))
    zbuf = cv2.erode(zbuf, np.ones((splat_px, splat_px), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=np.inf)
    silhouette = np.isfinite(zbuf)
    if not silhouette.any():
        return NO_EVIDENCE
    # Distance to, and label of, the nearest outline pixel; labels number the silhouette's
    # pixels in raster order (1-based). 5x faster than scipy's exact transform, within 0.8 px.
    distance, label = cv2.distanceTransformWithLabels((~silhouette).astype(np.uint8), cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL)
    measured = depth[r0:r1, c0:c1].astype(np.float64)
    ring = (distance > inner) & (distance <= outer) & (measured > 0)
    if not ring.any():
        return NO_EVIDENCE
    model_z = zbuf[silhouette][np.asarray(label, np.int64)[ring] - 1]
    continues = np.abs(measured[ring] - model_z) <= tol_mm
    if normal_map is not None:
        continues &= _smooth_across(silhouette, ring, np.asarray(normal_map[r0:r1, c0:c1], np.float32), inner)
    return float(continues.mean())


def _smooth_across(silhouette: np.ndarray, ring: np.ndarray, normals: np.ndarray, inner_px: int) -> np.ndarray:
    """(ring.sum(),) bool: each ring pixel's measured normal within SMOOTH_DEG of the measured
    normal at the nearest pixel `inner_px` or more inside the outline (edge pixels' normals mix
    both surfaces); False where either normal is unknown."""
    depth_inside = cv2.distanceTransform(silhouette.astype(np.uint8), cv2.DIST_L2, 5)
    band = depth_inside > inner_px
    if not band.any():
        band = silhouette
    _, label = cv2.distanceTransformWithLabels((~band).astype(np.uint8), cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL)
    outside_n = normals[ring]
    inside_n = normals[band][np.asarray(label, np.int64)[ring] - 1]
    return np.abs((outside_n * inside_n).sum(1)) >= np.cos(np.deg2rad(SMOOTH_DEG))
