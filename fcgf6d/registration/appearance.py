"""Appearance evidence of a pose: does the posed model look like the image where it is seen?

Geometry alone cannot tell a small smooth object from any patch of clutter of its size: on real
frames wrong objects given a decoy box fit as well as right ones (`docs/registration.md`). Two
cues that a decoy rarely matches:

- ``colour_agreement``: at the posed model's points that agree with the measured depth, the share
  whose observed chromaticity (r, g) / (r + g + b) is close to the model's own. Chromaticity
  ignores the brightness of the light and of shading; a per-frame white balance was not applied
  because it shifts neutral objects' colours as much as a real camera's cast does.
- ``normal_agreement``: the mean |cos| between the posed model's normals and the depth map's
  normals at those points (a box's flat face against the ape's rounded head).

Both are 0 when no model point agrees with the depth (the geometric features then say why).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["AppearanceEvidence", "appearance_agreement", "chromaticity", "depth_normals"]

# A point's observed and model chromaticities count as the same colour within this L2 distance
# (a rendered object's shading moves its chromaticity by < 0.02; distinct LM-O colours by > 0.1).
CHROMA_TOLERANCE = 0.06


@dataclass(frozen=True)
class AppearanceEvidence:
    colour_agreement: float
    normal_agreement: float


def chromaticity(colors: np.ndarray) -> np.ndarray:
    """(N, 2) float64 (r, g) / (r + g + b) of colors (N, 3) in any positive scale."""
    colors = np.asarray(colors, np.float64)
    return colors[:, :2] / (colors.sum(1, keepdims=True) + 1e-6)


def depth_normals(depth_mm: np.ndarray, K: np.ndarray, step: int = 4) -> np.ndarray:
    """(H, W, 3) float32 unit normals of the depth map's surface (camera frame, facing the camera),
    from central differences `step` pixels each way (one pixel apart, the sensor's depth noise
    swamps the surface's tilt); zero where a pixel or a neighbour has no depth or the neighbours
    jump by more than 5 % of the depth.

    Args:
        depth_mm: (H, W) depth, mm, 0 = none; K: (3, 3) intrinsics; step: >= 1 pixels.
    """
    depth = np.asarray(depth_mm, np.float64)
    if depth.ndim != 2:
        raise ValueError(f"depth_mm must be (H, W), got {depth.shape}")
    if step < 1:
        raise ValueError(f"step must be >= 1, got {step}")
    h, w = depth.shape
    cols, rows = np.meshgrid(np.arange(w), np.arange(h))
    xyz = np.stack([(cols - K[0, 2]) * depth / K[0, 0], (rows - K[1, 2]) * depth / K[1, 1], depth], axis=-1)
    du = np.zeros_like(xyz)
    dv = np.zeros_like(xyz)
    inner_u, inner_v = np.s_[:, step:-step], np.s_[step:-step, :]
    du[inner_u] = xyz[:, 2 * step :] - xyz[:, : -2 * step]
    dv[inner_v] = xyz[2 * step :] - xyz[: -2 * step]
    normals = np.cross(du, dv)
    norm = np.linalg.norm(normals, axis=-1, keepdims=True)
    valid = (depth > 0) & (norm[..., 0] > 1e-9)
    valid[inner_u] &= (depth[:, 2 * step :] > 0) & (depth[:, : -2 * step] > 0) & (np.abs(du[inner_u][..., 2]) < 0.05 * depth[inner_u])
    valid[inner_v] &= (depth[2 * step :] > 0) & (depth[: -2 * step] > 0) & (np.abs(dv[inner_v][..., 2]) < 0.05 * depth[inner_v])
    valid[:step] = valid[-step:] = False
    valid[:, :step] = valid[:, -step:] = False
    normals = np.where(valid[..., None], normals / np.maximum(norm, 1e-12), 0.0)
    # Face the camera: the normal points against the viewing ray.
    flip = (normals * xyz).sum(-1) > 0
    normals[flip] *= -1
    return normals.astype(np.float32)


def appearance_agreement(
    model_colors: np.ndarray,
    model_normals_cam: np.ndarray | None,
    rows: np.ndarray,
    cols: np.ndarray,
    rgb: np.ndarray,
    normal_map: np.ndarray | None,
) -> AppearanceEvidence:
    """Colour and normal agreement at the posed model's depth-agreeing points.

    Args:
        model_colors: (A, 3) colours in [0, 1] of the agreeing model points.
        model_normals_cam: (A, 3) their unit normals in the camera frame, or None.
        rows, cols: (A,) int pixels they project to.
        rgb: (H, W, 3) uint8 image; normal_map: `depth_normals` of the frame's depth, or None.
    """
    if len(rows) == 0:
        return AppearanceEvidence(0.0, 0.0)
    observed = chromaticity(rgb[rows, cols].astype(np.float64) + 1.0)  # +1: black pixels have a colour
    expected = chromaticity(np.asarray(model_colors, np.float64) * 255.0 + 1.0)
    colour = float((np.linalg.norm(observed - expected, axis=1) <= CHROMA_TOLERANCE).mean())
    normal = 0.0
    if model_normals_cam is not None and normal_map is not None:
        measured = normal_map[rows, cols].astype(np.float64)
        has = np.abs(measured).sum(1) > 0
        if has.any():
            normal = float(np.abs((measured[has] * model_normals_cam[has]).sum(1)).mean())
    return AppearanceEvidence(colour, normal)
