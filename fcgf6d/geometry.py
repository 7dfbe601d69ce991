"""RGB-D geometry: back-projection, depth hole filling, voxel quantisation, sampling, rigid transforms.

Units are millimetres throughout. Camera frame: x right, y down, z forward (BOP / OpenCV).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

__all__ = [
    "BackProjection",
    "Voxelization",
    "backproject",
    "fill_depth_holes",
    "intrinsics_matrix",
    "random_rotation",
    "rotation_about",
    "sample_indices",
    "transform_points",
    "voxelize",
]


@dataclass(frozen=True)
class BackProjection:
    """Valid depth pixels lifted to 3D.

    points_mm: (N, 3) float32, camera frame, mm.
    colors: (N, 3) float32 RGB in [0, 1] (zeros when no RGB was given).
    pixels: (N, 2) int32 [row, col] of each point in the image.
    """

    points_mm: np.ndarray
    colors: np.ndarray
    pixels: np.ndarray


@dataclass(frozen=True)
class Voxelization:
    """A point cloud quantised to a voxel grid.

    coords: (M, 3) int32 voxel indices floor(p / voxel_mm).
    representative: (M,) int64 index of the input point chosen for each voxel.
    inverse: (N,) int64 voxel index of every input point (coords[inverse] is each point's voxel).
    """

    coords: np.ndarray
    representative: np.ndarray
    inverse: np.ndarray


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """Pinhole intrinsics (3, 3) float64 from focal lengths and principal point in pixels."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)


def _check_intrinsics(K: np.ndarray) -> np.ndarray:
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must have shape (3, 3), got {K.shape}")
    if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError("K must be finite with positive focal lengths")
    return K


def backproject(
    depth: np.ndarray,
    K: np.ndarray,
    depth_scale: float = 1.0,
    rgb: np.ndarray | None = None,
) -> BackProjection:
    """Lift every pixel with a depth measurement to a 3D point in the camera frame.

    Args:
        depth: (H, W) uint16 or float depth in units of `depth_scale` mm; 0 (or non-finite) = none.
        K: (3, 3) intrinsics in pixels.
        depth_scale: millimetres per depth unit (BOP convention).
        rgb: optional (H, W, 3) uint8 RGB image aligned with `depth`.
    """
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"depth must have shape (H, W), got {depth.shape}")
    if rgb is not None and rgb.shape != (*depth.shape, 3):
        raise ValueError(f"rgb must have shape {(*depth.shape, 3)}, got {rgb.shape}")
    if not np.isfinite(depth_scale) or depth_scale <= 0:
        raise ValueError(f"depth_scale must be finite and positive, got {depth_scale}")
    K = _check_intrinsics(K)
    z_all = depth.astype(np.float32) * np.float32(depth_scale)
    valid = np.isfinite(z_all) & (z_all > 0)
    rows, cols = np.nonzero(valid)
    z = z_all[rows, cols]
    x = (cols.astype(np.float32) - np.float32(K[0, 2])) * z / np.float32(K[0, 0])
    y = (rows.astype(np.float32) - np.float32(K[1, 2])) * z / np.float32(K[1, 1])
    points = np.stack([x, y, z], axis=1).astype(np.float32, copy=False)
    if rgb is not None:
        colors = rgb[rows, cols].astype(np.float32) / np.float32(255.0)
    else:
        colors = np.zeros_like(points)
    pixels = np.stack([rows, cols], axis=1).astype(np.int32)
    return BackProjection(points_mm=points, colors=colors, pixels=pixels)


# Kernels of Ku et al., "In Defense of Classical Image Processing: Fast Depth Completion on the
# CPU" (CRV 2018), the hole filling PVN3D and FCGF6D apply to LM-O / YCB-V depth.
_DIAMOND_5 = np.array([[0, 0, 1, 0, 0], [0, 1, 1, 1, 0], [1, 1, 1, 1, 1], [0, 1, 1, 1, 0], [0, 0, 1, 0, 0]], dtype=np.uint8)
_FULL_5 = np.ones((5, 5), np.uint8)
_FULL_7 = np.ones((7, 7), np.uint8)
_FULL_31 = np.ones((31, 31), np.uint8)


def fill_depth_holes(
    depth_mm: np.ndarray,
    max_depth_mm: float = 4000.0,
    extrapolate: bool = False,
    blur: Literal["bilateral", "gaussian", "none"] = "gaussian",
    keep_measured: bool = True,
) -> np.ndarray:
    """Fill holes in a depth map with the fast morphological completion of Ku et al. (2018).

    The work happens in inverted depth (max_depth - z), so that dilation favours the nearer
    surface, as the original does. Steps: diamond dilation (5x5), closing (5x5), small hole fill
    (7x7 dilation applied only to empty pixels), optional extrapolation of the top rows and a large
    hole fill (31x31), a 5x5 median blur to remove outliers the dilations made, then a 5x5 Gaussian
    (or bilateral) blur on the valid pixels. Pixels farther than `max_depth_mm` are treated as empty.

    The completion was made for sparse LiDAR. On dense noisy depth its dilations take the nearest
    value around each pixel, so measured pixels would move toward the camera (by 5-20 mm on the
    project's Kinect-like renders at 0.8-1.5 m) and a foreground object would spread over the
    background around its silhouette. With `keep_measured` (the default), the completion only fills
    the pixels that had no measurement; measured pixels keep their depth exactly.

    Args:
        depth_mm: (H, W) float32 (or any numeric) depth in mm; 0 = no measurement.
        max_depth_mm: depths above this are dropped (and it is the inversion constant).
        extrapolate: also fill the image's top rows and remaining large holes (31x31): off by
            default because it invents surface far from any measurement.
        blur: the final smoothing.
        keep_measured: False returns the completion everywhere, measured pixels included (what
            checkpoints with `measured_depth: smoothed` were trained and measured on).
    Returns:
        (H, W) float32 depth in mm, 0 where nothing could be filled.
    """
    depth = np.asarray(depth_mm, dtype=np.float32)
    if depth.ndim != 2:
        raise ValueError(f"depth_mm must have shape (H, W), got {depth.shape}")
    if max_depth_mm <= 0:
        raise ValueError(f"max_depth_mm must be positive, got {max_depth_mm}")
    depth = np.where(np.isfinite(depth) & (depth <= max_depth_mm), depth, 0.0).astype(np.float32)
    valid = depth > 0.1
    inverted = np.where(valid, max_depth_mm - depth, 0.0).astype(np.float32)

    inverted = cv2.dilate(inverted, _DIAMOND_5)
    inverted = cv2.morphologyEx(inverted, cv2.MORPH_CLOSE, _FULL_5)
    empty = inverted < 0.1
    dilated = cv2.dilate(inverted, _FULL_7)
    inverted[empty] = dilated[empty]

    if extrapolate:
        # Extend the top-most valid value of each column upwards, then fill big holes.
        top_valid = np.argmax(inverted > 0.1, axis=0)
        cols = np.arange(inverted.shape[1])
        has_any = inverted[top_valid, cols] > 0.1
        for col in cols[has_any]:
            inverted[: top_valid[col], col] = inverted[top_valid[col], col]
        empty = inverted < 0.1
        dilated = cv2.dilate(inverted, _FULL_31)
        inverted[empty] = dilated[empty]

    # Median blur needs uint16 or uint8 for 5x5 kernels on float input in OpenCV; depth in mm
    # fits uint16 with sub-mm loss only, which the Gaussian blur smooths over anyway.
    median = cv2.medianBlur(np.round(inverted).astype(np.uint16), 5).astype(np.float32)
    filled_mask = inverted > 0.1
    inverted = np.where(filled_mask, median, 0.0).astype(np.float32)
    filled_mask = inverted > 0.1

    if blur == "gaussian":
        blurred = cv2.GaussianBlur(inverted, (5, 5), 0)
        inverted = np.where(filled_mask, blurred, inverted)
    elif blur == "bilateral":
        blurred = cv2.bilateralFilter(inverted, 5, 1.5, 2.0)
        inverted = np.where(filled_mask, blurred, inverted)

    filled = np.where(inverted > 0.1, max_depth_mm - inverted, 0.0).astype(np.float32)
    # The Gaussian blur mixes in the zero border of holes: drop pixels pulled out of range.
    filled[(filled <= 0) | (filled > max_depth_mm)] = 0.0
    if keep_measured:
        filled[valid] = depth[valid]
    return filled


def voxelize(
    points_mm: np.ndarray,
    voxel_mm: float,
    mode: Literal["random", "first", "mean"] = "random",
    rng: np.random.Generator | None = None,
) -> Voxelization:
    """Quantise points to voxels of `voxel_mm`, one representative point per occupied voxel.

    Args:
        points_mm: (N, 3) float points in mm.
        voxel_mm: voxel edge Q in mm; voxel coordinates are floor(p / Q).
        mode: "random" picks a random point of each voxel (seeded by `rng`), "first" the first
            point in input order, "mean" the point closest to the voxel's mean.
        rng: generator for "random" (a fresh default_rng(0) when omitted, so calls are repeatable).
    """
    points = np.asarray(points_mm)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points_mm must have shape (N, 3), got {points.shape}")
    if not np.isfinite(voxel_mm) or voxel_mm <= 0:
        raise ValueError(f"voxel_mm must be finite and positive, got {voxel_mm}")
    n = points.shape[0]
    if n == 0:
        empty = np.zeros((0,), np.int64)
        return Voxelization(np.zeros((0, 3), np.int32), empty, empty)
    coords_all = np.floor(points / voxel_mm).astype(np.int64)
    # Pack each voxel into one int64 key: a 1-D unique is ~20x faster than unique(axis=0), and
    # the keys sort in the same (lexicographic x, y, z) order.
    low = coords_all.min(axis=0)
    shifted = coords_all - low
    dims = shifted.max(axis=0) + 1
    if int(dims[0]) * int(dims[1]) * int(dims[2]) < 2**62:  # Python ints: the product cannot overflow
        keys = (shifted[:, 0] * dims[1] + shifted[:, 1]) * dims[2] + shifted[:, 2]
        unique_keys, inverse = np.unique(keys, return_inverse=True)
        inverse = inverse.reshape(-1).astype(np.int64)
        coords = np.stack(np.unravel_index(unique_keys, tuple(int(d) for d in dims)), axis=1) + low
    else:  # a huge extent (e.g. a focal length of 0.001 px): packed keys would overflow int64
        coords, inverse = np.unique(coords_all, axis=0, return_inverse=True)
        inverse = inverse.reshape(-1).astype(np.int64)
    m = coords.shape[0]
    if mode == "first":
        order = np.arange(n)
    elif mode == "random":
        rng = rng if rng is not None else np.random.default_rng(0)
        order = rng.permutation(n)
    elif mode == "mean":
        sums = np.zeros((m, 3), np.float64)
        np.add.at(sums, inverse, points)
        counts = np.bincount(inverse, minlength=m)[:, None]
        dist = np.linalg.norm(points - (sums / counts)[inverse], axis=1)
        order = np.lexsort((dist, inverse))
    else:
        raise ValueError(f"mode must be 'random', 'first' or 'mean', got {mode!r}")
    representative = np.full(m, -1, np.int64)
    # Writing in reverse order leaves the first occurrence (in `order`) of each voxel.
    representative[inverse[order[::-1]]] = order[::-1]
    return Voxelization(coords.astype(np.int32), representative, inverse)


def sample_indices(n: int, k: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of min(n, k) distinct items out of n, sorted, drawn with `rng`.

    Returns:
        (min(n, k),) int64.
    """
    if n < 0 or k < 0:
        raise ValueError(f"n and k must be non-negative, got n={n}, k={k}")
    if k >= n:
        return np.arange(n, dtype=np.int64)
    return np.sort(rng.choice(n, size=k, replace=False)).astype(np.int64)


def transform_points(points: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Apply p' = R p + t to (N, 3) points; R (3, 3), t (3,) in the points' units."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {points.shape}")
    R = np.asarray(R)
    t = np.asarray(t).reshape(-1)
    if R.shape != (3, 3) or t.shape != (3,):
        raise ValueError(f"R must be (3, 3) and t (3,), got {R.shape} and {t.shape}")
    return (points @ R.T + t).astype(points.dtype, copy=False)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """Uniform random rotation (3, 3) float64 (normalised Gaussian quaternion)."""
    q = rng.standard_normal(4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotation_about(axis: np.ndarray | list[float], angle_rad: float) -> np.ndarray:
    """Rotation (3, 3) float64 by `angle_rad` about `axis` (3,), any non-zero length."""
    a = np.asarray(axis, np.float64).reshape(3)
    norm = float(np.linalg.norm(a))
    if not norm > 0:
        raise ValueError(f"rotation axis must be non-zero, got {a}")
    R, _ = cv2.Rodrigues(a * (float(angle_rad) / norm))
    return R
