"""Kinect-like depth sensor model applied to a clean rendered depth map."""

from __future__ import annotations

import cv2
import numpy as np

from training.synth.config import DepthNoiseConfig

__all__ = ["axial_sigma_mm", "depth_edges", "kinect_depth"]


def axial_sigma_mm(z_mm: np.ndarray, cfg: DepthNoiseConfig) -> np.ndarray:
    """Axial noise standard deviation (mm) at depth ``z_mm``: base + quad * z^2."""
    return cfg.axial_base_mm + cfg.axial_quad_per_mm * np.square(z_mm)


def depth_edges(z_mm: np.ndarray, cfg: DepthNoiseConfig) -> np.ndarray:
    """(H, W) bool: pixels whose depth differs from a 4-neighbour by more than the edge threshold.

    ``z_mm`` (H, W) float32 with 0 where nothing was hit; misses count as far background.
    """
    far = np.where(z_mm > 0, z_mm, cfg.max_depth_mm * 2.0).astype(np.float32)
    padded = np.pad(far, 1, mode="edge")
    jump = np.zeros_like(far)
    for dr, dc in ((0, 1), (2, 1), (1, 0), (1, 2)):
        np.maximum(jump, np.abs(far - padded[dr : dr + far.shape[0], dc : dc + far.shape[1]]), out=jump)
    return jump > np.maximum(cfg.edge_min_mm, cfg.edge_rel * far)


def kinect_depth(
    z_mm: np.ndarray, cos_incidence: np.ndarray, cfg: DepthNoiseConfig, rng: np.random.Generator, saturated: np.ndarray | None = None
) -> np.ndarray:
    """Turn clean depth into a Kinect-like measurement.

    Args:
        z_mm: (H, W) float32 clean z-depth in mm, 0 where no surface was hit.
        cos_incidence: (H, W) float32 |cos| of the angle between surface normal and viewing ray.
        cfg: noise parameters.
        rng: random generator (the only source of randomness).
        saturated: (H, W) bool pixels whose image is saturated (specular or white): with
            `saturated_drop_prob` they lose depth, as a structured-light or ToF sensor loses
            them (docs/data.md: 87 % of a real frame's brightest pixels have none).

    Returns:
        (H, W) uint16 depth in whole mm, 0 = no measurement. Dropouts: grazing angles, depth
        edges (and, less often, a ring `edge_ring_px` wide around them), saturated pixels, random
        blobs and single pixels, out of range.
    """
    if z_mm.ndim != 2 or cos_incidence.shape != z_mm.shape:
        raise ValueError(f"z_mm (H, W) and cos_incidence of the same shape expected, got {z_mm.shape}, {cos_incidence.shape}")
    h, w = z_mm.shape
    valid = z_mm > 0
    valid &= cos_incidence > np.cos(np.deg2rad(cfg.grazing_deg))
    edges = depth_edges(z_mm, cfg)
    width = 2 * cfg.edge_ring_px + 1
    ring = cv2.dilate(edges.astype(np.uint8), np.ones((width, width), np.uint8)).astype(bool) & ~edges
    u = rng.random((h, w), dtype=np.float32)
    valid &= ~(edges & (u < cfg.edge_drop_prob))
    valid &= ~(ring & (u < cfg.edge_ring_drop_prob))
    valid &= rng.random((h, w), dtype=np.float32) >= cfg.pixel_dropout_prob
    blob_mask = np.zeros((h, w), np.uint8)
    for _ in range(int(rng.integers(cfg.blobs[0], cfg.blobs[1] + 1))):
        centre = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        axes = tuple(max(1, int(round(a))) for a in rng.uniform(*cfg.blob_radius_px, size=2))
        cv2.ellipse(blob_mask, centre, axes, float(rng.uniform(0, 180)), 0, 360, 1, thickness=-1)
    valid &= blob_mask == 0
    noisy = z_mm + rng.standard_normal((h, w), dtype=np.float32) * axial_sigma_mm(z_mm, cfg).astype(np.float32)
    valid &= (noisy >= cfg.min_depth_mm) & (noisy <= min(cfg.max_depth_mm, 65535.0))
    if saturated is not None and cfg.saturated_drop_prob > 0:
        if saturated.shape != z_mm.shape:
            raise ValueError(f"saturated must be (H, W) = {z_mm.shape}, got {saturated.shape}")
        # Drawn only when used, after every other draw: the default model's depth stays as it was.
        valid &= ~(saturated & (rng.random((h, w), dtype=np.float32) < cfg.saturated_drop_prob))
    return np.where(valid, np.rint(noisy), 0).astype(np.uint16)
