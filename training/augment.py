"""Training augmentations of FCGF6D: colour jitter on object colours and random erasing of scene
points around a point on the object (resampling is done by the dataset at every draw).

Colour jitter treats an (N, 3) RGB array as N pixels of one image: brightness, contrast,
saturation and hue each act per pixel with the channel structure intact. (The reference code
passed a (1, N, 3) tensor to torchvision, which reads it as a 1-channel image, so saturation and
hue did nothing.)
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = [
    "adjust_brightness",
    "adjust_contrast",
    "adjust_hue",
    "adjust_saturation",
    "color_jitter",
    "erase_around",
    "erasing_centre",
]

# ITU-R 601 luma weights, as torchvision's rgb_to_grayscale.
_LUMA = np.array([0.299, 0.587, 0.114], np.float32)


def _check_colors(colors: np.ndarray) -> np.ndarray:
    c = np.asarray(colors, dtype=np.float32)
    if c.ndim != 2 or c.shape[1] != 3:
        raise ValueError(f"colors must have shape (N, 3) RGB in [0, 1], got {c.shape}")
    return c


def adjust_brightness(colors: np.ndarray, factor: float) -> np.ndarray:
    """Scale RGB by `factor` (0 = black, 1 = unchanged). colors: (N, 3) in [0, 1]."""
    return np.clip(_check_colors(colors) * np.float32(factor), 0.0, 1.0)


def adjust_contrast(colors: np.ndarray, factor: float) -> np.ndarray:
    """Blend with the mean grey level of all N points (0 = flat grey, 1 = unchanged)."""
    c = _check_colors(colors)
    mean = np.float32((c @ _LUMA).mean()) if c.shape[0] else np.float32(0.0)
    return np.clip(np.float32(factor) * c + np.float32(1.0 - factor) * mean, 0.0, 1.0)


def adjust_saturation(colors: np.ndarray, factor: float) -> np.ndarray:
    """Blend every point with its own grey value (0 = greyscale, 1 = unchanged)."""
    c = _check_colors(colors)
    grey = (c @ _LUMA)[:, None]
    return np.clip(np.float32(factor) * c + np.float32(1.0 - factor) * grey, 0.0, 1.0)


def adjust_hue(colors: np.ndarray, shift: float) -> np.ndarray:
    """Rotate the hue by `shift` turns (in [-0.5, 0.5]); greys (saturation 0) are unchanged."""
    c = _check_colors(colors)
    if not -0.5 <= shift <= 0.5:
        raise ValueError(f"hue shift must be in [-0.5, 0.5], got {shift}")
    if c.shape[0] == 0:
        return c.copy()
    # OpenCV float HSV: H in [0, 360), S and V in [0, 1]; the (N, 1, 3) image keeps 3 channels.
    hsv = cv2.cvtColor(np.ascontiguousarray(c[:, None, :]), cv2.COLOR_RGB2HSV)
    hsv[..., 0] = np.mod(hsv[..., 0] + np.float32(shift * 360.0), 360.0)
    rgb = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[:, 0, :]
    return np.clip(rgb, 0.0, 1.0)


def color_jitter(
    colors: np.ndarray,
    rng: np.random.Generator,
    brightness: float = 0.2,
    contrast: float = 0.2,
    saturation: float = 0.2,
    hue: float = 0.05,
) -> np.ndarray:
    """Random brightness, contrast, saturation and hue, applied in a random order
    (torchvision's ColorJitter semantics, on points).

    Args:
        colors: (N, 3) float32 RGB in [0, 1].
        rng: generator for the factors and the order.
        brightness / contrast / saturation: factors drawn from [1 - x, 1 + x] (0 disables).
        hue: shift drawn from [-hue, hue] turns (0 disables).
    Returns:
        (N, 3) float32 in [0, 1].
    """
    out = _check_colors(colors).copy()
    ops = []
    if brightness > 0:
        ops.append((adjust_brightness, rng.uniform(max(0.0, 1 - brightness), 1 + brightness)))
    if contrast > 0:
        ops.append((adjust_contrast, rng.uniform(max(0.0, 1 - contrast), 1 + contrast)))
    if saturation > 0:
        ops.append((adjust_saturation, rng.uniform(max(0.0, 1 - saturation), 1 + saturation)))
    if hue > 0:
        ops.append((adjust_hue, rng.uniform(-hue, hue)))
    for k in rng.permutation(len(ops)):
        fn, value = ops[k]
        out = fn(out, value)
    return out.astype(np.float32, copy=False)


def erasing_centre(positives: np.ndarray, scene_points_mm: np.ndarray, rng: np.random.Generator) -> np.ndarray | None:
    """The centre of a random erasing: the scene point matched to a random object point.

    Args:
        positives: (P, 2) int64 [object index, scene index] correspondences.
        scene_points_mm: (N, 3) scene points; the centre is taken from the scene column.
        rng: generator.
    Returns:
        (3,) float32 centre, or None when there is no correspondence.
    """
    pos = np.asarray(positives)
    if pos.ndim != 2 or pos.shape[1] != 2:
        raise ValueError(f"positives must have shape (P, 2), got {pos.shape}")
    if pos.shape[0] == 0:
        return None
    return np.asarray(scene_points_mm, np.float32)[pos[rng.integers(pos.shape[0]), 1]].copy()


def erase_around(points_mm: np.ndarray, centre_mm: np.ndarray, radius_mm: float) -> np.ndarray:
    """Keep-mask of random erasing: False for points within `radius_mm` (rho) of the centre.

    Args:
        points_mm: (N, 3) points; centre_mm: (3,) in the same frame.
    Returns:
        (N,) bool, True where the point is kept.
    """
    pts = np.asarray(points_mm, np.float32)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points_mm must have shape (N, 3), got {pts.shape}")
    centre = np.asarray(centre_mm, np.float32).reshape(-1)
    if centre.shape != (3,):
        raise ValueError(f"centre_mm must have shape (3,), got {np.asarray(centre_mm).shape}")
    if radius_mm < 0:
        raise ValueError(f"radius_mm must be >= 0, got {radius_mm}")
    return ((pts - centre) ** 2).sum(1) > np.float32(radius_mm) ** 2
